"""Environments: JAX ports for the fused engine, facts about tasks, Gymnasium checks.

The facts about tasks (``task_info``) import no JAX, so that reading runs
(``rlsweep compare``, the report's analysis) starts in a second; the ports
(``make_jax_env`` and the rest of ``jax_envs``) load JAX on first use.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
from dataclasses import dataclass

from rlsweep.config import ConfigError, _one_line
from rlsweep.envs.spaces import check_action_space

_PORTS = ("PROBES", "JaxEnv", "fused_ids", "gymnax_ids", "has_jax_env", "make_jax_env", "register")


def __getattr__(name: str):
    if name in _PORTS:
        from rlsweep.envs import jax_envs  # the ports load JAX and gymnax; task facts do not

        return getattr(jax_envs, name)
    raise AttributeError(f"module 'rlsweep.envs' has no attribute {name!r}")


@dataclass(frozen=True)
class TaskInfo:
    """What rlsweep knows of a task without building it: the statistics' scale, and the
    shapes and episode lengths a cost estimate assumes before anything has trained."""

    g_max: float | None  # best return the task allows (regret = sum_e g_max - G_e)
    threshold: float | None  # "solved" level of the 100-episode moving average
    g_min: float | None = None  # worst return of a full-length episode (for plot limits)
    short: str | None = None  # a short name (presets and run names: "cartpole-dqn-mean")
    obs_dim: int | None = None
    n_actions: int | None = None
    # mean episode length of a learning agent over a run: CartPole-v1's lengthen to 500,
    # Acrobot-v1's shorten from 500; the seed study's tuned runs averaged 200-300 on both
    typical_length: int | None = None


TASKS: dict[str, TaskInfo] = {
    "CartPole-v1": TaskInfo(500.0, 475.0, 0.0, "cartpole", 4, 2, typical_length=250),
    "Acrobot-v1": TaskInfo(0.0, -100.0, -500.0, "acrobot", 6, 3, typical_length=250),
    # Gymnasium's reward threshold; the best return depends on the start state
    "MountainCar-v0": TaskInfo(None, -110.0, -200.0, "mountaincar", 2, 3, typical_length=200),
}


# What a user told this process about a task (``describe_task``), by id.
_GIVEN: dict[str, dict[str, float]] = {}


def describe_task(
    env_id: str,
    *,
    threshold: float | None = None,
    return_range: tuple[float, float] | None = None,
) -> None:
    """Tell this process what rlsweep cannot know of a task: its "solved" ``threshold``
    (of the 100-episode moving average: episodes to threshold) and ``return_range =
    (G_min, G_max)``, the worst and best return of an episode (regret, and the spread
    normalised by the range). The command line's ``--threshold`` and ``--return-range``;
    a value given here replaces rlsweep's own."""
    given = {}
    if threshold is not None:
        if not math.isfinite(threshold):
            raise ConfigError(f"--threshold {threshold}: give a finite return")
        given["threshold"] = float(threshold)
    if return_range is not None:
        low, high = (float(x) for x in return_range)
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ConfigError(
                f"--return-range {low:g} {high:g}: give the worst and the best return of an "
                "episode, finite, worst first"
            )
        given.update(g_min=low, g_max=high)
    _GIVEN.setdefault(env_id, {}).update(given)


@functools.cache
def _gymnasium_threshold(env_id: str) -> float | None:
    """The reward threshold Gymnasium's registry gives ``env_id`` (None where it gives
    none, or has no such id)."""
    import gymnasium

    try:
        t = gymnasium.spec(env_id).reward_threshold
    except Exception:  # not a registered id (a gymnax task's, one of a module not imported)
        return None
    return None if t is None else float(t)


def task_info(env_id: str) -> TaskInfo:
    """What rlsweep knows of a task: its own table (``TASKS``), else Gymnasium's reward
    threshold for the id; with what ``describe_task`` was told on top."""
    info = TASKS.get(env_id) or TaskInfo(None, _gymnasium_threshold(env_id))
    given = _GIVEN.get(env_id)
    return dataclasses.replace(info, **given) if given else info


def check_env(env_id: str, algo: str | None = None) -> None:
    """Refuse, with a one-line ConfigError, an environment the fused engine cannot train:
    one it has no JAX environment for (every gymnax task is one, and any registered with
    ``rlsweep.envs.register``), one that cannot be built, and an action space the
    algorithm ``algo`` (a registered name) does not act in (``Algorithm.action_spaces``;
    without ``algo``, continuous actions are refused)."""
    from rlsweep.envs.jax_envs import gymnax_ids, has_jax_env, make_jax_env  # as __getattr__

    if has_jax_env(env_id):
        try:
            env = make_jax_env(env_id)
        except Exception as e:  # a gymnax task that downloads its data, a user's bug
            raise ConfigError(f"env={env_id!r} cannot be created: {_one_line(e)}") from None
        check_action_space(env_id, env, algo)
        return
    import gymnasium  # Gymnasium only for an id that has no port

    if env_id not in gymnasium.registry:
        hint = difflib.get_close_matches(env_id, list(gymnasium.registry) + list(gymnax_ids()), n=1)
        extra = f"; did you mean {hint[0]!r}?" if hint else ""
        raise ConfigError(f"env={env_id!r} is neither a gymnax nor a Gymnasium environment{extra}")
    raise ConfigError(
        f"env={env_id!r} has no JAX environment, so the fused engine cannot train it "
        "(the host engine can: backend 'auto' or 'host'); the fused engine trains every "
        "gymnax task and those registered with rlsweep.envs.register"
    )


__all__ = [
    "PROBES",
    "JaxEnv",
    "TaskInfo",
    "TASKS",
    "check_env",
    "describe_task",
    "fused_ids",
    "gymnax_ids",
    "has_jax_env",
    "make_jax_env",
    "register",
    "task_info",
]
