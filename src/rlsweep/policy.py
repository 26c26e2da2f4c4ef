"""Trained agents as plain callables for any Gymnasium loop."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rlsweep.config import BaseConfig
from rlsweep.envs.gym_host import action_start, env_dims


def greedy_policy(config: BaseConfig, params: Any) -> Callable[[np.ndarray], int]:
    """``policy(obs) -> action``: the greedy action of one seed's trained network, in the
    environment's own action labels (``Discrete(n, start=s)``: the network's index + s), so
    it can be passed to ``env.step`` as it is.

    Works on a single observation [obs_dim] (returns an int) or a batch [N, obs_dim]
    (returns an int array); for continuous actions, float32 ``[action_dim]`` (``[N,
    action_dim]``), unclipped. Knows nothing about the population used in training.
    """

    from rlsweep.envs.jax_envs import has_jax_env, make_jax_env

    obs_dim, n_actions = env_dims(config.env)  # the JAX port's, or Gymnasium's spaces
    algo = config.algorithm
    env = make_jax_env(config.env) if has_jax_env(config.env) else None
    dim = env.action_dim if env is not None else 0
    static = algo.static(
        config, obs_dim, n_actions, dim, env and env.obs_shape, env.bounds if dim else None
    )
    hp = algo.hyper(config)
    fn = jax.jit(lambda p, o: algo.greedy(static, p, o, hp))
    params = jax.tree.map(jnp.asarray, params)
    start = action_start(config.env)

    def policy(obs: np.ndarray):
        obs = np.asarray(obs, np.float32)
        if dim:
            out = np.asarray(fn(params, obs[None] if obs.ndim == 1 else obs))
            return out[0] if obs.ndim == 1 else out
        if obs.ndim == 1:
            return int(fn(params, obs[None])[0]) + start
        return np.asarray(fn(params, obs)) + start

    return policy
