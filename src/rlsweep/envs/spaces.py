"""What the engines need to know about an environment's action space, for both engines:
``ActionFacts`` (the properties of ``JaxEnv`` and ``GymEnvInfo``) and the one-line refusal
of an action space an algorithm does not act in (``check_action_space``)."""

from __future__ import annotations

import math

from rlsweep.config import ConfigError


class ActionFacts:
    """Properties over ``n_actions`` (a ``Discrete`` space's size, 0 for a ``Box``),
    ``action_shape`` and ``action_bounds`` (a ``Box``'s shape and flattened ``(low,
    high)``), the fields of the environment facts that mix this in."""

    n_actions: int
    action_shape: tuple[int, ...]
    action_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None

    @property
    def discrete(self) -> bool:
        return self.n_actions > 0

    @property
    def action_dim(self) -> int:
        """The size of a continuous action (0 for a Discrete action space)."""
        return 0 if self.discrete else int(math.prod(self.action_shape))

    @property
    def bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """A continuous action's ``(low, high)``, flattened (default: [-1, 1] each)."""
        if self.action_bounds is not None:
            return self.action_bounds
        return ((-1.0,) * self.action_dim, (1.0,) * self.action_dim)

    def space_name(self) -> str:
        return f"Discrete({self.n_actions})" if self.discrete else f"Box{self.action_shape}"


def check_action_space(env_id: str, facts: ActionFacts, algo: str | None) -> None:
    """A one-line ConfigError where the algorithm ``algo`` (a registered name) does not act
    in the environment's action space (``Algorithm.action_spaces``; without ``algo``,
    continuous actions are refused), naming the algorithms that do."""
    from rlsweep.algos.base import algorithm_names, get_algorithm

    kind = "discrete" if facts.discrete else "continuous"
    if algo is None:
        takes, who = ("discrete",), "this agent"
    else:
        takes, who = get_algorithm(algo).action_spaces, repr(algo)
    if kind in takes:
        return
    others = [n for n in algorithm_names() if kind in get_algorithm(n).action_spaces]
    names = ", ".join(others[:-1]) + " and " + others[-1] if len(others) > 1 else "".join(others)
    can = f" ({names} {'take' if len(others) > 1 else 'takes'} it)" if others else ""
    if kind == "continuous":
        raise ConfigError(
            f"env={env_id!r} has a continuous (Box) action space, shape "
            f"{facts.action_shape}; {who} needs a Discrete one{can}"
        )
    raise ConfigError(
        f"env={env_id!r} has a {facts.space_name()} action space; {who} needs a Box{can}"
    )
