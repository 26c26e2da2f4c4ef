"""Pure agents: ``init``, ``act``, ``update`` over explicit state (see docs/algorithms.md)."""
