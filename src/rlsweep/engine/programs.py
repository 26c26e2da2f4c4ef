"""What every compiled program shares: the episode log, the key streams, the chunk loop.

A program (``engine.step.StepProgram``, for any algorithm of the contract) exposes
``init(member_key, hp) -> carry`` (one member) and
``chunk(carry, hp, budget) -> carry`` (the whole population, already batched): a bounded
``while_loop`` that advances every member, stops early when no member is left active, and
returns to the host so it can report progress, save and stop between chunks.

Members whose episode budget is spent (or whose training diverged) are frozen: their
carry is selected unchanged while the others go on. A member's budget is a number in its
carry, not a shape: the episode log holds ``log_capacity(episodes)`` rows, so runs of 10
and of 40 episodes train one compiled program (where both reach a probe, or neither:
``StepProgram.shape_key``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


def log_capacity(episodes: int) -> int:
    """The rows of a program's episode log for a budget of ``episodes``: the next power of
    two, and at least 64. Every budget up to 64 shares one program, and a longer one
    shares it with every budget up to twice its size, for a log at most twice as long."""
    return max(64, 1 << (int(episodes) - 1).bit_length())


class EpisodeLog(NamedTuple):
    """Per-episode records of one member, preallocated to the log's capacity (the rows
    past the member's budget are never written)."""

    ret: jax.Array  # [C] float32 undiscounted return (C: the capacity)
    length: jax.Array  # [C] int32
    end_step: jax.Array  # [C] int32 member's environment step at which it ended
    metrics: dict  # name -> [C] float32, e.g. losses/td_loss (mean over the episode)


class StepCarry(struct.PyTreeNode):
    agent: Any
    env_state: Any  # leaves [E, ...]: one state per environment copy (lane)
    obs: jax.Array  # [E, obs_dim]
    ep_return: jax.Array  # [E] float32
    ep_length: jax.Array  # [E] int32
    metric_sum: jax.Array  # [K] float32, the learn metrics summed since the last episode end
    metric_count: jax.Array  # int32: updates since the last episode end
    started: jax.Array  # int32: episodes started (resets drawn), over the lanes
    episode: jax.Array  # int32: episodes recorded
    episode_budget: jax.Array  # int32: the episodes the member trains (set by the population)
    total_steps: jax.Array  # int32: environment steps, over the lanes
    diverged: jax.Array
    step_key: jax.Array
    reset_key: jax.Array
    log: EpisodeLog


def _log_init(
    n_episodes: int, metric_names: tuple[str, ...], sparse: tuple[str, ...] = ()
) -> EpisodeLog:
    """``sparse`` metrics are written at some episodes only and read NaN elsewhere."""
    return EpisodeLog(
        jnp.zeros((n_episodes,), jnp.float32),
        jnp.zeros((n_episodes,), jnp.int32),
        jnp.zeros((n_episodes,), jnp.int32),
        {
            k: jnp.full((n_episodes,), jnp.nan if k in sparse else 0.0, jnp.float32)
            for k in metric_names + sparse
        },
    )


def _counters(k_step, k_reset, log: EpisodeLog) -> dict:
    """The bookkeeping every program's member starts with: no episode finished, no step
    taken, not diverged, its step and reset streams, an empty log. Its episode budget is
    0 (nothing to train) until the population sets it: the budget is not part of the
    compiled init, so one init serves every budget."""
    return dict(
        episode=jnp.int32(0),
        episode_budget=jnp.int32(0),
        total_steps=jnp.int32(0),
        diverged=jnp.bool_(False),
        step_key=k_step,
        reset_key=k_reset,
        log=log,
    )


def bounded_loop(step, active, carry, hp, budget, floor):
    """``carry = step(carry, hp)`` up to ``budget`` times (traced), stopping as soon as no
    more than ``floor`` members are ``active``: the loop of every program's chunk."""

    def cond(state):
        i, c = state
        return (i < budget) & (jnp.sum(jax.vmap(active)(c)) > floor)

    def body(state):
        i, c = state
        return i + 1, step(c, hp)

    return jax.lax.while_loop(cond, body, (jnp.int32(0), carry))[1]


def step_keys(step_key, t):
    """The three keys of a member's environment step ``t``: ``(k_act, k_env, k_learn)``
    (for DQN the third samples the minibatch). Every program and the host engine draw them
    so, so both engines give a member the same stream."""
    k = jax.random.split(jax.random.fold_in(step_key, t), 3)
    return k[0], k[1], k[2]


def _keys(member_key):
    """Independent streams of one member: parameters, per-step randomness, resets."""
    return (
        jax.random.fold_in(member_key, 0),
        jax.random.fold_in(member_key, 1),
        jax.random.fold_in(member_key, 2),
    )


def frozen_rollouts(act, env, keys, running, t_max: int):
    """Episodes of frozen policies for a probe, each until it terminates or reaches
    ``t_max``: ``keys [M, K]`` (one per rollout; at step ``t`` ``split(fold_in(k, t))``
    gives the action's and the environment's keys, so training's streams are untouched),
    ``running [M, K]`` the rollouts to run (the others stay zero) and ``act(obs [M, K,
    obs_dim], keys [M, K]) -> [M, K]`` the members' policies. Returns ``(obs, action,
    reward, mask)``, each ``[M, K, t_max, ...]``, zero past each rollout's end. One loop
    over the step index for all of them (a vmap of per-member loops would select every
    member's whole loop state after each step)."""
    obs, state = jax.vmap(jax.vmap(env.reset))(keys)
    m, k = keys.shape[:2]
    zeros = jnp.zeros((m, k, t_max), jnp.float32)
    traj0 = (jnp.zeros((m, k, t_max, obs.shape[-1]), jnp.float32),
             jnp.zeros((m, k, t_max), jnp.int32), zeros, zeros)  # fmt: skip

    def body(s):
        t, running, obs, state, (o_buf, a_buf, r_buf, m_buf) = s
        ks = jax.vmap(jax.vmap(lambda x: jax.random.split(jax.random.fold_in(x, t))))(keys)
        action = act(obs, ks[:, :, 0])
        nxt, state, reward, terminated = jax.vmap(jax.vmap(env.step))(ks[:, :, 1], state, action)
        r = running.astype(jnp.float32)
        traj = (
            o_buf.at[:, :, t].set(obs * r[..., None]),
            a_buf.at[:, :, t].set(action * running),
            r_buf.at[:, :, t].set(reward * r),
            m_buf.at[:, :, t].set(r),
        )
        return t + 1, running & ~terminated, nxt, state, traj

    init = (jnp.int32(0), running, obs, state, traj0)
    return jax.lax.while_loop(lambda s: (s[0] < t_max) & jnp.any(s[1]), body, init)[-1]
