"""JAX environments for the fused engine: gymnax ports and probe environments.

The engine needs three things from an environment, all pure and jittable:

    reset(key) -> (obs, state)
    step(key, state, action) -> (next_obs, next_state, reward, terminated)

``step`` never resets and never truncates: the engine counts steps itself, truncates at
``max_steps`` and keeps the true final observation for bootstrapping (docs/algorithms.md,
"Truncation and termination").
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class JaxEnv:
    """A pure environment: functions plus the facts the engine and the reports need."""

    env_id: str
    obs_dim: int
    n_actions: int
    reset: Callable[[jax.Array], tuple[jax.Array, Any]]
    step: Callable[[jax.Array, Any, jax.Array], tuple[jax.Array, Any, jax.Array, jax.Array]]
    time_limit: int  # the task's own episode limit (Gymnasium's max_episode_steps)


def _gymnax_env(env_id: str, cls_path: str) -> JaxEnv:

    module_name, cls_name = cls_path.rsplit(".", 1)
    env = getattr(importlib.import_module(module_name), cls_name)()
    params = env.default_params
    time_limit = int(params.max_steps_in_episode)

    def reset(key):
        obs, state = env.reset_env(key, params)
        return obs.astype(jnp.float32), state

    def step(key, state, action):
        # gymnax >= 1.0: step_env returns `terminated` only; the time limit is separate
        # (is_truncated), and we apply our own, so the state's `time` is just a counter.
        obs, state, reward, terminated, _ = env.step_env(key, state, action, params)
        return obs.astype(jnp.float32), state, reward.astype(jnp.float32), terminated

    return JaxEnv(env_id, int(env.obs_shape[0]), int(env.num_actions), reset, step, time_limit)


# --- probe environments (analytic answers, for tests) -------------------------------------
# Each has obs_dim 1 and observation = the step index within the episode.


def _probe(
    env_id: str, n_actions: int, length: int, reward_fn: Callable[[jax.Array, jax.Array], jax.Array]
) -> JaxEnv:
    """An episode of exactly ``length`` steps; reward_fn(t, action) gives the reward."""

    def reset(key):
        del key
        return jnp.zeros((1,), jnp.float32), jnp.int32(0)

    def step(key, t, action):
        del key
        reward = reward_fn(t, action).astype(jnp.float32)
        t_next = t + 1
        return (jnp.full((1,), t_next, jnp.float32), t_next, reward, t_next >= length)

    return JaxEnv(env_id, 1, n_actions, reset, step, time_limit=10_000)


PROBES: dict[str, Callable[[], JaxEnv]] = {
    # one step, reward 1, terminates: Q(0, a) = 1 for all a, V(0) = 1.
    "probe/OneStepConstant-v0": lambda: _probe(
        "probe/OneStepConstant-v0", 2, 1, lambda t, a: jnp.ones(())
    ),
    # two steps, reward only on the last: Q(0, a) = gamma, Q(1, a) = 1.
    "probe/TwoStepDiscount-v0": lambda: _probe(
        "probe/TwoStepDiscount-v0", 2, 2, lambda t, a: (t == 1).astype(jnp.float32)
    ),
    # one step, reward 1 for action 1 and 0 for action 0: Q(0, a) = a.
    "probe/ActionReward-v0": lambda: _probe(
        "probe/ActionReward-v0", 2, 1, lambda t, a: (a == 1).astype(jnp.float32)
    ),
    # never terminates, obs = t: used to check truncation and bootstrapping.
    "probe/Counter-v0": lambda: _probe("probe/Counter-v0", 2, 1_000_000, lambda t, a: jnp.ones(())),
}

GYMNAX_PORTS: dict[str, str] = {
    "CartPole-v1": "gymnax.environments.classic_control.cartpole.CartPole",
    "Acrobot-v1": "gymnax.environments.classic_control.acrobot.Acrobot",
}


def has_jax_env(env_id: str) -> bool:
    return env_id in GYMNAX_PORTS or env_id in PROBES


def make_jax_env(env_id: str) -> JaxEnv:
    if env_id in PROBES:
        return PROBES[env_id]()
    if env_id in GYMNAX_PORTS:
        return _gymnax_env(env_id, GYMNAX_PORTS[env_id])
    known = ", ".join(sorted(GYMNAX_PORTS) + sorted(PROBES))
    raise KeyError(f"no JAX port of {env_id!r}; ported: {known}")
