"""Pure agents over explicit state, and the contract they implement (``base``).

Importing this package registers the built-in agents (``builtin``; their maths is in
``dqn`` and ``reinforce``). See docs/algorithms.md and docs/adding-an-algorithm.md."""

from rlsweep.algos import builtin  # noqa: F401  (registers dqn and reinforce)
