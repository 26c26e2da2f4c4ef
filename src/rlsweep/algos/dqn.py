"""Dueling DQN as pure functions (docs/algorithms.md, "Dueling DQN").

State is explicit (``DQNState``, ``Replay``). As for every algorithm of the contract
(``rlsweep.algos.base``), ``static`` is the ``Static`` of ``DQNConfig``'s static fields
and ``hp`` the dict of its traced fields as arrays (``hp["aggregation"]``: 0 = mean, 1 = max).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rlsweep.algos.base import Static
from rlsweep.algos.common import ADAM, adam_step_if_finite, crossed, tree_select_members
from rlsweep.networks import DuelingQNetwork, cnn_shape, compute_dtype


def network(static: Static) -> DuelingQNetwork:
    """The Q network of ``static`` (its ``hidden_dim``, ``n_actions`` and ``precision``)."""
    return DuelingQNetwork(
        static.hidden_dim, static.n_actions, dtype=compute_dtype(static.precision),
        obs_shape=cnn_shape(static),
    )  # fmt: skip


class DQNState(struct.PyTreeNode):
    params: dict
    target_params: dict
    opt_state: tuple
    epsilon: jax.Array  # current exploration rate
    n_updates: jax.Array  # gradient updates done (int32)


class Transition(NamedTuple):
    obs: jax.Array  # [..., obs_dim]
    action: jax.Array  # [...] int32 (DQN), or [..., action_dim] float32 (SAC)
    reward: jax.Array  # [...]
    next_obs: jax.Array  # [..., obs_dim] the TRUE next observation (never a reset one)
    terminated: jax.Array  # [...] float32, 1.0 only for a real terminal state


class Replay(struct.PyTreeNode):
    """Uniform circular replay buffer of fixed capacity."""

    data: Transition  # each field [capacity, ...]
    size: jax.Array  # number of valid rows (int32)
    ptr: jax.Array  # next row to write (int32)


def init(key: jax.Array, static: Static, hp: dict) -> DQNState:
    params = network(static).init(key, jnp.zeros((1, static.obs_dim), jnp.float32))
    return DQNState(
        params=params,
        target_params=params,
        opt_state=ADAM.init(params),
        epsilon=jnp.asarray(hp["epsilon_start"], jnp.float32),
        n_updates=jnp.int32(0),
    )


def replay_init(static: Static) -> Replay:
    n, d = static.buffer_size, static.obs_dim
    data = Transition(
        jnp.zeros((n, d), jnp.float32),
        jnp.zeros((n,), jnp.int32),
        jnp.zeros((n,), jnp.float32),
        jnp.zeros((n, d), jnp.float32),
        jnp.zeros((n,), jnp.float32),
    )
    return Replay(data=data, size=jnp.int32(0), ptr=jnp.int32(0))


def replay_add(buf: Replay, t: Transition) -> Replay:
    capacity = buf.data.reward.shape[0]
    data = jax.tree.map(lambda arr, x: arr.at[buf.ptr].set(x), buf.data, t)
    return Replay(data=data, size=jnp.minimum(buf.size + 1, capacity), ptr=(buf.ptr + 1) % capacity)


def replay_sample(buf: Replay, key: jax.Array, batch_size: int) -> Transition:
    """Uniform sample of ``batch_size`` rows (with replacement) from the valid rows."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree.map(lambda arr: arr[idx], buf.data)


@functools.partial(jax.jit, static_argnums=0)
def q_values(static: Static, params, obs: jax.Array, aggregation) -> jax.Array:
    """The Q network's forward pass. A chunk program calls it in several places (acting,
    the target, the online pass under its gradient, Double DQN's choice); jitted, JAX
    traces and lowers it once per shape, and XLA inlines the calls (the same program)."""
    return network(static).apply(params, obs, aggregation)


def act(static: Static, state: DQNState, obs: jax.Array, key: jax.Array, hp: dict) -> jax.Array:
    """Epsilon-greedy action for one observation [obs_dim] -> int32."""
    k_explore, k_action = jax.random.split(key)
    q = q_values(static, state.params, obs[None], hp["aggregation"])[0]
    greedy = jnp.argmax(q).astype(jnp.int32)
    random_action = jax.random.randint(k_action, (), 0, static.n_actions, jnp.int32)
    explore = jax.random.uniform(k_explore) < state.epsilon
    return jnp.where(explore, random_action, greedy)


def greedy_action(static: Static, params, obs: jax.Array, aggregation) -> jax.Array:
    """Greedy actions for a batch of observations [..., obs_dim]."""
    return jnp.argmax(q_values(static, params, obs, aggregation), axis=-1).astype(jnp.int32)


def td_target(
    static: Static, target_params, batch: Transition, gamma, aggregation, double=0, params=None
):
    """``r + gamma (1 - terminated) max_a' Q_target(s', a')`` (the target network uses the
    same aggregation as the online one).

    Double DQN (van Hasselt et al., 2016; ``double`` = 1, with the online ``params``): the
    online network chooses a' and the target network values it,
    ``r + gamma (1 - terminated) Q_target(s', argmax_a' Q_online(s', a'))``. ``double`` is
    a traced flag, so plain and Double DQN members share one program; the extra online
    pass over s' runs only where it is set (a real branch member by member; under vmap
    both run)."""
    q_target = q_values(static, target_params, batch.next_obs, aggregation)  # [B, A]

    def online_choice():
        a = jnp.argmax(q_values(static, params, batch.next_obs, aggregation), axis=-1)
        return jnp.take_along_axis(q_target, a[:, None], axis=1)[:, 0]

    if params is None:
        q_next = q_target.max(axis=-1)
    else:
        q_next = jax.lax.cond(double == 1, online_choice, lambda: q_target.max(axis=-1))
    return batch.reward + gamma * (1.0 - batch.terminated) * q_next


def _td_error_loss(static: Static, params, batch: Transition, target, aggregation):
    q = q_values(static, params, batch.obs, aggregation)  # [B, A]
    q_taken = jnp.take_along_axis(q, batch.action[:, None], axis=1)[:, 0]
    return jnp.mean((q_taken - jax.lax.stop_gradient(target)) ** 2)


def td_loss(static: Static, params, target_params, batch: Transition, gamma, aggregation, double=0):
    """Mean squared TD error against ``td_target`` (no gradient through the target)."""
    target = td_target(static, target_params, batch, gamma, aggregation, double, params)
    return _td_error_loss(static, params, batch, target, aggregation)


def loss_and_grads(
    static: Static, state: DQNState, batch: Transition, hp: dict, double: bool = True
):
    """TD loss of the online network and its gradient. ``double=False``: no member is a
    Double DQN member (``hp["double"]`` is ignored), so the target is plain DQN's without a
    branch (under vmap a branch computes both sides).

    The target network's forward pass comes first, then the online forward and backward
    passes back to back (an optimisation barrier orders them; no value changes): the
    online parameters are still in cache when the backward pass reads them again, and
    XLA does not spread the two forward passes over two threads (docs/scaling.md, "Why
    the CPU code looks the way it does").
    """
    target = td_target(
        static, state.target_params, batch, hp["gamma"], hp["aggregation"], hp["double"],
        state.params if double else None,
    )  # fmt: skip
    params, target = jax.lax.optimization_barrier((state.params, target))
    return jax.value_and_grad(_td_error_loss, argnums=1)(
        static, params, batch, target, hp["aggregation"]
    )


def apply_gradients(state: DQNState, grads, hp: dict, apply: jax.Array):
    """Adam step and epsilon decay where ``apply`` holds and the gradients are finite
    (``adam_step_if_finite``); the target network is left alone. Returns
    ``(state, applied)``."""
    params, opt_state, applied = adam_step_if_finite(
        state.params, state.opt_state, grads, hp["lr"], apply
    )
    decayed = jnp.maximum(state.epsilon * hp["epsilon_decay"], hp["epsilon_min"])
    new = state.replace(
        params=params,
        opt_state=opt_state,
        epsilon=jnp.where(applied, decayed, state.epsilon),
        n_updates=state.n_updates + applied.astype(jnp.int32),
    )
    return new, applied


def copy_due(before: DQNState, after: DQNState, hp: dict) -> jax.Array:
    """Hard target copy every ``target_update`` gradient updates (fires on crossing)."""
    return crossed(before.n_updates, after.n_updates, hp["target_update"])


def update(
    static: Static,
    state: DQNState,
    batch: Transition,
    hp: dict,
    apply: jax.Array | bool = True,
    double: bool = True,
):
    """One gradient step, then the hard target copy (every ``target_update`` updates),
    then ``epsilon <- max(epsilon * decay, epsilon_min)``.

    The step is applied only where ``apply`` holds and the loss and gradients are finite
    (where they are not, the Adam moments are left holding them: the member has
    diverged and is not stepped again; see ``adam_step_if_finite``). Returns
    ``(state, td_loss, applied)``. (The fused engine runs the same pieces at population
    level: see ``update_population``.)
    """
    loss, grads = loss_and_grads(static, state, batch, hp, double)
    new, applied = apply_gradients(state, grads, hp, apply & jnp.isfinite(loss))
    # A real branch for one member (the copy costs nothing on the other steps); under vmap
    # JAX turns it into the per-member select.
    target = jax.lax.cond(copy_due(state, new, hp), lambda: new.params, lambda: new.target_params)
    return new.replace(target_params=target), loss, applied


# ------------------------------------------------------------------------------------------
# The algorithm contract (``rlsweep.algos.base``): DQN as the generic engines drive it
# ------------------------------------------------------------------------------------------


class Agent(struct.PyTreeNode):
    """One member as the contract's engines carry it: the learner and its replay."""

    dqn: DQNState
    replay: Replay
    steps: jax.Array  # environment steps observed (int32)


def agent_init(static: Static, key: jax.Array, hp: dict) -> Agent:
    return Agent(init(key, static, hp), replay_init(static), jnp.int32(0))


def observe(agent: Agent, step) -> Agent:
    """Store the step's transition (its true next observation, termination not truncation)."""
    t = Transition(step.obs, step.action, step.reward, step.next_obs, step.terminated)
    return agent.replace(replay=replay_add(agent.replay, t), steps=agent.steps + 1)


def learn_due(static: Static, agent: Agent, hp: dict) -> jax.Array:
    """One gradient step per ``train_freq`` environment steps, once the buffer holds a batch."""
    return (agent.replay.size >= static.batch_size) & crossed(
        agent.steps - 1, agent.steps, hp["train_freq"]
    )


def learn(static: Static, agent: Agent, key: jax.Array, hp: dict, double: bool = True):
    """``update`` on a minibatch drawn with ``key``. A step that could not be applied (a
    non-finite loss or gradient) reports a NaN loss, so the engine freezes the member.
    ``double=False``: plain DQN's target whatever ``hp["double"]`` (``loss_and_grads``)."""
    batch = replay_sample(agent.replay, key, static.batch_size)
    new, loss, applied = update(static, agent.dqn, batch, hp, double=double)
    return agent.replace(dqn=new), _learn_metrics(loss, applied)


def _learn_metrics(loss, applied) -> dict:
    """The TD loss as ``learn`` reports it: NaN where the update was not applied."""
    return {"losses/td_loss": jnp.where(applied, loss, jnp.nan)}


def update_population(static: Static, states: DQNState, batch: Transition, hp: dict,
                      apply):  # fmt: skip
    """``update`` for a population at once (leaves ``[M, ...]``), applied where ``apply``.
    The branches vmap would turn into per-member selects computed every step are single
    branches over the population: Double DQN's extra pass runs only where some member is
    a Double DQN member, and the target copy (due every ``target_update`` updates) only
    on steps where some member's is due. Returns ``(states, td_loss, applied)``."""

    def loss_grads(double: bool):
        fn = lambda a, b, h: loss_and_grads(static, a, b, h, double)  # noqa: E731
        return lambda: jax.vmap(fn)(states, batch, hp)

    loss, grads = jax.lax.cond(jnp.any(hp["double"] == 1), loss_grads(True), loss_grads(False))
    new, applied = jax.vmap(apply_gradients)(states, grads, hp, apply & jnp.isfinite(loss))
    copy = jax.vmap(copy_due)(states, new, hp)
    target = jax.lax.cond(
        jnp.any(copy),
        lambda: tree_select_members(copy, new.params, new.target_params),
        lambda: new.target_params,
    )
    return new.replace(target_params=target), loss, applied


def learn_population(static: Static, agents: Agent, keys, hp: dict, due):
    """``learn`` for a population at once, where ``due`` (the contract's ``learn_vmapped``;
    ``update_population``)."""
    batch = jax.vmap(lambda r, k: replay_sample(r, k, static.batch_size))(agents.replay, keys)
    new, loss, applied = update_population(static, agents.dqn, batch, hp, due)
    return agents.replace(dqn=new), _learn_metrics(loss, applied)
