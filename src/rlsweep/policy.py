"""Trained agents as plain callables for any Gymnasium loop."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rlsweep.config import BaseConfig
from rlsweep.envs.gym_host import action_dim, action_start, env_dims, obs_shape


def greedy_policy(config: BaseConfig, params: Any) -> Callable[[np.ndarray], int]:
    """``policy(obs) -> action``: the greedy action of one seed's trained network, in the
    environment's own action labels (``Discrete(n, start=s)``: the network's index + s), so
    it can be passed to ``env.step`` as it is.

    Works on a single observation [obs_dim] (returns an int) or a batch [N, obs_dim]
    (returns an int array); for continuous actions, float32 ``[action_dim]`` (``[N,
    action_dim]``), unclipped. Knows nothing about the population used in training.
    """

    obs_dim, n_actions = env_dims(config.env)  # the JAX port's, or Gymnasium's spaces
    algo = config.algorithm
    dim = action_dim(config.env)
    static = algo.static(config, obs_dim, n_actions, dim, obs_shape(config.env))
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
