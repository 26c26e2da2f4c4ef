"""Trained agents as plain callables for any Gymnasium loop."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from rlsweep.config import BaseConfig, DQNConfig


def greedy_policy(config: BaseConfig, params: Any) -> Callable[[np.ndarray], int]:
    """``policy(obs) -> action``: the greedy action of one seed's trained network, in the
    environment's own action labels (``Discrete(n, start=s)``: the network's index + s), so
    it can be passed to ``env.step`` as it is.

    Works on a single observation [obs_dim] (returns an int) or a batch [N, obs_dim]
    (returns an int array). Knows nothing about the population used in training.
    """
    import jax
    import jax.numpy as jnp

    from rlsweep.algos import dqn, reinforce
    from rlsweep.envs.gym_host import action_start, env_dims
    from rlsweep.networks import AGGREGATIONS

    obs_dim, n_actions = env_dims(config.env)  # the JAX port's, or Gymnasium's spaces
    if isinstance(config, DQNConfig):
        static = dqn.DQNStatic(
            obs_dim, n_actions, config.hidden_dim, config.batch_size, config.buffer_size
        )
        code = AGGREGATIONS.index(config.aggregation)
        fn = jax.jit(lambda p, o: dqn.greedy_action(static, p, o, code))
    else:
        static = reinforce.ReinforceStatic(
            obs_dim, n_actions, config.hidden_dim, config.baseline == "td0"
        )
        fn = jax.jit(lambda p, o: reinforce.greedy_action(static, p, o))
    params = jax.tree.map(jnp.asarray, params)
    start = action_start(config.env)

    def policy(obs: np.ndarray):
        obs = np.asarray(obs, np.float32)
        if obs.ndim == 1:
            return int(fn(params, obs[None])[0]) + start
        return np.asarray(fn(params, obs)) + start

    return policy
