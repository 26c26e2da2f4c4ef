"""Environments: JAX ports for the fused engine, facts about tasks, Gymnasium checks.

The facts about tasks (``task_info``) import no JAX, so that reading runs
(``rlsweep compare``, the report's analysis) starts in a second; the ports
(``make_jax_env`` and the rest of ``jax_envs``) load JAX on first use.
"""

from __future__ import annotations

from dataclasses import dataclass

from rlsweep.config import ConfigError

_PORTS = ("GYMNAX_PORTS", "PROBES", "JaxEnv", "has_jax_env", "make_jax_env")


def __getattr__(name: str):
    if name in _PORTS:
        from rlsweep.envs import jax_envs

        return getattr(jax_envs, name)
    raise AttributeError(f"module 'rlsweep.envs' has no attribute {name!r}")


@dataclass(frozen=True)
class TaskInfo:
    """What the statistics need to know about a task."""

    g_max: float | None  # best return the task allows (regret = sum_e g_max - G_e)
    threshold: float | None  # "solved" level of the 100-episode moving average
    g_min: float | None = None  # worst return of a full-length episode (for plot limits)


TASKS: dict[str, TaskInfo] = {
    "CartPole-v1": TaskInfo(g_max=500.0, threshold=475.0, g_min=0.0),
    "Acrobot-v1": TaskInfo(g_max=0.0, threshold=-100.0, g_min=-500.0),
}


def task_info(env_id: str) -> TaskInfo:
    return TASKS.get(env_id, TaskInfo(None, None))


def check_env(env_id: str) -> None:
    """Refuse, with a one-line ConfigError, an environment the engine cannot train."""
    from rlsweep.envs.jax_envs import GYMNAX_PORTS, has_jax_env

    if has_jax_env(env_id):
        return
    import gymnasium

    ported = ", ".join(sorted(GYMNAX_PORTS))
    if env_id not in gymnasium.registry:
        import difflib

        hint = difflib.get_close_matches(env_id, list(gymnasium.registry), n=1)
        extra = f"; did you mean {hint[0]!r}?" if hint else ""
        raise ConfigError(f"env={env_id!r} is not a registered Gymnasium environment{extra}")
    raise ConfigError(f"env={env_id!r} has no JAX port; the fused engine trains: {ported}")


__all__ = [
    "GYMNAX_PORTS",
    "PROBES",
    "JaxEnv",
    "TaskInfo",
    "TASKS",
    "check_env",
    "has_jax_env",
    "make_jax_env",
    "task_info",
]
