"""Trained agents as plain callables for any Gymnasium loop."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rlsweep.config import BaseConfig
from rlsweep.engine.population import static_for
from rlsweep.envs.gym_host import env_facts


def greedy_policy(config: BaseConfig, params: Any) -> Callable[[np.ndarray], int]:
    """``policy(obs) -> action``: the greedy action of one seed's trained network, in the
    environment's own action labels (``Discrete(n, start=s)``: the network's index + s), so
    it can be passed to ``env.step`` as it is.

    Works on a single observation (flat or of its own shape; returns an int) or a batch
    with leading axes (``[..., obs_dim]`` or ``[..., *obs_shape]``; an int array of the
    leading shape); for continuous actions, float32 ``[action_dim]`` (``[N,
    action_dim]``), unclipped. Knows nothing about the population used in training.
    """

    env = env_facts(config.env)  # the JAX environment's spaces, or Gymnasium's
    algo, dim = config.algorithm, env.action_dim
    static = static_for(config, env)
    hp = algo.hyper(config)
    fn = jax.jit(lambda p, o: algo.greedy(static, p, o, hp))
    params = jax.tree.map(jnp.asarray, params)
    start = getattr(env, "action_start", 0)

    shape = tuple(env.obs_shape or (env.obs_dim,))

    def policy(obs: np.ndarray):
        obs = np.asarray(obs, np.float32)
        one = obs.shape in (shape, (env.obs_dim,))  # one observation, flat or its own shape
        if obs.shape[-1] != env.obs_dim or one:  # observations of their own shape: flattened
            lead = () if one else obs.shape[: obs.ndim - len(shape)]
            obs = obs.reshape((*lead, env.obs_dim))
        out = np.asarray(fn(params, obs[None] if one else obs))
        if not dim:
            out = out + start
        if one:
            return out[0] if dim else int(out[0])
        return out

    return policy
