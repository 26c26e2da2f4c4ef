"""A JAX environment of your own, trained on the fused engine (docs/adding-an-environment.md).

    rlsweep train --env-module line_walk --env LineWalk-v0 --algo dqn --seeds 5 --episodes 100

A walk along a line of ``CELLS`` cells: each episode starts on one of the left half's
cells, action 1 moves right and action 0 left (the wall at cell 0 holds), every step
costs 0.01 and reaching the last cell pays 1 and ends the episode; at most 50 steps. The
observation is the cell, one-hot. A greedy agent walks right: from cell ``c`` its return
is ``1 - 0.01 * (CELLS - 1 - c - 1)``.

Importing the module registers the task (``rlsweep.envs.register``); ``--env-module``
imports it before training, and the run's ``config.toml`` keeps the module's name, so the
folder reruns, resumes and evaluates in a new process without the option.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rlsweep.envs import JaxEnv, register

CELLS = 8
TIME_LIMIT = 50


def _obs(cell):
    return jax.nn.one_hot(cell, CELLS, dtype=jnp.float32)


def reset(key):
    """``(obs, state)``: the state is the cell, an int32."""
    cell = jax.random.randint(key, (), 0, CELLS // 2, dtype=jnp.int32)
    return _obs(cell), cell


def step(key, cell, action):
    """``(next_obs, next_state, reward, terminated)``; never resets, never truncates (the
    engine counts the steps and ends an episode at ``time_limit``)."""
    del key  # deterministic
    cell = jnp.clip(cell + 2 * action - 1, 0, CELLS - 1)
    at_goal = cell == CELLS - 1
    reward = jnp.where(at_goal, 1.0, -0.01).astype(jnp.float32)
    return _obs(cell), cell, reward, at_goal


def make() -> JaxEnv:
    return JaxEnv("LineWalk-v0", CELLS, 2, reset, step, time_limit=TIME_LIMIT)


register("LineWalk-v0", make)
