"""Monte-Carlo REINFORCE with an optional TD(0) value baseline, as pure functions.

As docs/algorithms.md states it: one policy update per finished episode from the whole trajectory,
advantage ``G_t`` or ``G_t - V(s_t)`` (V held fixed), standardised with the unbiased std
when the episode has more than one step, loss ``-sum_t log pi(a_t|s_t) adv_t``; the value
network is trained after EVERY environment step by TD(0) on that single transition.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rlsweep.algos.base import Static
from rlsweep.algos.common import ADAM, adam_step, all_finite, tree_select_members
from rlsweep.networks import cnn_shape, compute_dtype, policy_network, value_network

ADV_EPS = 1e-8


def has_baseline(static: Static) -> bool:
    """Whether ``static`` trains the TD(0) value baseline (``baseline="td0"``)."""
    return static.baseline == "td0"


def buckets(static: Static) -> tuple[int, ...]:
    """The policy update's padded lengths for episodes of at most ``static.max_steps``."""
    return update_buckets(static.max_steps)


def _policy(static: Static):
    dtype = compute_dtype(static.precision)
    return policy_network(static.hidden_dim, static.n_actions, dtype, cnn_shape(static))


def _value(static: Static):
    return value_network(static.hidden_dim, compute_dtype(static.precision), cnn_shape(static))


def update_buckets(max_steps: int) -> tuple[int, ...]:
    """Padded lengths of a policy update: 16, 32, 64, ... below ``max_steps``, then
    ``max_steps``; an episode's update runs at the first that holds it (padded steps add
    exact zeros)."""
    out, b = [], 16
    while b < max_steps:
        out.append(b)
        b *= 2
    return (*out, max_steps)


class ReinforceState(struct.PyTreeNode):
    policy_params: dict
    policy_opt: tuple
    value_params: dict | None  # None without a baseline
    value_opt: tuple | None


class Trajectory(NamedTuple):
    """One episode padded to a fixed length T; ``mask`` is 1 on the real steps."""

    obs: jax.Array  # [T, obs_dim]
    action: jax.Array  # [T] int32
    reward: jax.Array  # [T]
    mask: jax.Array  # [T] float32


def init(key: jax.Array, static: Static) -> ReinforceState:
    k_pi, k_v = jax.random.split(key)
    dummy = jnp.zeros((1, static.obs_dim), jnp.float32)
    pi = _policy(static).init(k_pi, dummy)
    if not has_baseline(static):
        return ReinforceState(pi, ADAM.init(pi), None, None)
    v = _value(static).init(k_v, dummy)
    return ReinforceState(pi, ADAM.init(pi), v, ADAM.init(v))


def logits(static: Static, params, obs: jax.Array) -> jax.Array:
    return _policy(static).apply(params, obs)


def act(static: Static, state: ReinforceState, obs: jax.Array, key) -> jax.Array:
    """Sample a ~ pi(.|obs) for one observation [obs_dim]."""
    return sample(logits(static, state.policy_params, obs), key)


def sample(logits_: jax.Array, key) -> jax.Array:
    """a ~ Categorical(softmax(logits)) for one observation's logits [n_actions]."""
    return jax.random.categorical(key, logits_).astype(jnp.int32)


def greedy_action(static: Static, params, obs: jax.Array) -> jax.Array:
    return jnp.argmax(logits(static, params, obs), axis=-1).astype(jnp.int32)


def value(static: Static, params, obs: jax.Array) -> jax.Array:
    return _value(static).apply(params, obs)[..., 0]


def td0_update(
    static: Static,
    state: ReinforceState,
    obs,
    reward,
    next_obs,
    terminated,
    hp: dict,
    applied: jax.Array | None = None,
):
    """TD(0) on one transition: target ``r + gamma V(s') (1 - terminated)``, squared error.

    ``next_obs`` is the true next observation; truncation is not termination, so it
    bootstraps (the seed's listing zeroes it there, which the engines do for
    ``static.td0_truncation == "zero"`` by passing ``terminated`` true at the time limit; see
    docs/algorithms.md). Where
    ``applied`` is False the value network and its Adam state are left as they were.
    """
    v_next = value(static, state.value_params, next_obs)
    target = jax.lax.stop_gradient(reward + hp["gamma"] * v_next * (1.0 - terminated))

    def loss_fn(p):
        return (value(static, p, obs) - target) ** 2

    loss, grads = jax.value_and_grad(loss_fn)(state.value_params)
    v_params, v_opt = adam_step(state.value_params, state.value_opt, grads, hp["lr_value"], applied)
    return state.replace(value_params=v_params, value_opt=v_opt), loss


def discounted_returns(rewards: jax.Array, gamma) -> jax.Array:
    """``G_t = r_t + gamma G_{t+1}``, computed backwards; rewards past the end must be 0."""

    def body(g_next, r):
        g = r + gamma * g_next
        return g, g

    _, returns = jax.lax.scan(body, jnp.zeros((), rewards.dtype), rewards, reverse=True)
    return returns


def masked_moments(x: jax.Array, mask: jax.Array):
    """``(n, mean, var)`` of ``x`` over the masked steps, var unbiased (ddof=1)."""
    n = mask.sum()
    mean = (x * mask).sum() / jnp.maximum(n, 1.0)
    var = (((x - mean) * mask) ** 2).sum() / jnp.maximum(n - 1.0, 1.0)
    return n, mean, var


def standardise(adv: jax.Array, mask: jax.Array) -> jax.Array:
    """``(adv - mean) / (std + 1e-8)`` over the masked steps, unbiased std (ddof=1),
    applied only when the episode has more than one step."""
    n, mean, var = masked_moments(adv, mask)
    normed = (adv - mean) / (jnp.sqrt(var) + ADV_EPS)
    return jnp.where(n > 1, normed, adv) * mask


def raw_advantages(static: Static, value_params, traj: Trajectory, gamma):
    """``(adv, G, V)`` before standardisation: ``adv = G_t - V(s_t)`` with V held fixed,
    or ``G_t`` (and V None) when ``value_params`` is None."""
    returns = discounted_returns(traj.reward * traj.mask, gamma)
    if value_params is None:
        return returns, returns, None
    v = jax.lax.stop_gradient(value(static, value_params, traj.obs))
    return returns - v, returns, v


def advantages(static: Static, state: ReinforceState, traj: Trajectory, gamma):
    raw, returns, _ = raw_advantages(
        static, state.value_params if has_baseline(static) else None, traj, gamma
    )
    return standardise(raw, traj.mask), returns


def policy_loss(static: Static, params, traj: Trajectory, adv: jax.Array):
    logp = jax.nn.log_softmax(logits(static, params, traj.obs))
    logp_taken = jnp.take_along_axis(logp, traj.action[:, None], axis=1)[:, 0]
    return -(logp_taken * adv * traj.mask).sum()


def policy_update(static: Static, state: ReinforceState, traj: Trajectory, hp: dict):
    """One Adam step on ``-sum_t log pi(a_t|s_t) adv_t``. Returns (state, loss, diagnostics):
    the advantages' mean and std (ddof=1) before standardisation, the policy's mean
    entropy over the episode, the gradient's global L2 norm and, with the baseline,
    ``V(s_0)``."""
    raw, _, v = raw_advantages(
        static, state.value_params if has_baseline(static) else None, traj, hp["gamma"]
    )
    adv = standardise(raw, traj.mask)
    loss, grads = jax.value_and_grad(policy_loss, argnums=1)(static, state.policy_params, traj, adv)
    pi, pi_opt = adam_step(state.policy_params, state.policy_opt, grads, hp["lr_policy"])
    diag = episode_diagnostics(static, state.policy_params, traj, raw, grads)
    if has_baseline(static):
        diag["diagnostics/v_start"] = v[0]
    return state.replace(policy_params=pi, policy_opt=pi_opt), loss, diag


DIAGNOSTICS = (
    "diagnostics/adv_mean",
    "diagnostics/adv_std",
    "diagnostics/entropy",
    "diagnostics/grad_norm",
)


def episode_diagnostics(static, params, traj: Trajectory, raw_adv, grads) -> dict:
    n, mean, var = masked_moments(raw_adv, traj.mask)
    logp = jax.nn.log_softmax(logits(static, params, traj.obs))
    entropy = (-(jnp.exp(logp) * logp).sum(-1) * traj.mask).sum() / jnp.maximum(n, 1.0)
    norm = jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree.leaves(grads)))
    return {
        "diagnostics/adv_mean": mean,
        "diagnostics/adv_std": jnp.sqrt(var),
        "diagnostics/entropy": entropy,
        "diagnostics/grad_norm": norm,
    }


# The probe's columns, in ``gradient_variances``' order: standardised variances (as training
# standardises), raw variances and raw signal-to-noise ratios, each with / without V.
GRAD_VAR_METRICS = (
    "diagnostics/grad_var_baseline",
    "diagnostics/grad_var_no_baseline",
    "diagnostics/grad_var_raw_baseline",
    "diagnostics/grad_var_raw_no_baseline",
    "diagnostics/grad_snr_raw_baseline",
    "diagnostics/grad_snr_raw_no_baseline",
)


def gradient_variances(static: Static, state: ReinforceState, trajs: Trajectory, gamma):
    """The per-episode policy-gradient estimate with the learned baseline and without it,
    for the same frozen policy and the same K episodes ``trajs`` [K, T], measured two ways.

    *Raw* (``G_t - V(s_t)`` against ``G_t``, unstandardised): the estimator the baseline
    theory is about. Its variance is the trace of the covariance over the episodes,
    ``sum_i Var_k(g_k,i)`` (ddof=1), and its signal-to-noise ratio is
    ``||mean_k g_k||^2 / sum_i Var_k(g_k,i)``.

    *Standardised* (each episode's advantages standardised, as training does): the
    estimator training uses. Standardising subtracts each episode's mean advantage, which
    is itself a constant baseline, so the "no baseline" arm of this pair already has one:
    it measures what ``V(s_t)`` adds beyond that, and can read either way when the raw
    variance falls.

    Returns a dict keyed by ``GRAD_VAR_METRICS``."""

    def grad_of(traj, with_baseline: bool, standardised: bool):
        v_params = state.value_params if with_baseline else None
        raw, _, _ = raw_advantages(static, v_params, traj, gamma)
        adv = standardise(raw, traj.mask) if standardised else raw * traj.mask
        g = jax.grad(policy_loss, argnums=1)(static, state.policy_params, traj, adv)
        return jnp.concatenate([x.ravel() for x in jax.tree.leaves(g)])

    def moments(with_baseline: bool, standardised: bool):
        g = jax.vmap(lambda t: grad_of(t, with_baseline, standardised))(trajs)  # [K, P]
        var = g.var(axis=0, ddof=1).sum()
        return var, jnp.sum(g.mean(axis=0) ** 2) / var

    var_b, _ = moments(True, True)
    var_n, _ = moments(False, True)
    raw_b, snr_b = moments(True, False)
    raw_n, snr_n = moments(False, False)
    values = (var_b, var_n, raw_b, raw_n, snr_b, snr_n)
    return dict(zip(GRAD_VAR_METRICS, values))


# ------------------------------------------------------------------------------------------
# The agent of the generic cycle (``engine.step.StepProgram``, ``engine.host``): one member,
# its learner and the episode so far. ``observe`` stores each step and takes the TD(0) step
# on it; ``learn`` is due once the episode has ended and makes the policy update from the
# whole episode, padded to its own length's bucket.
# ------------------------------------------------------------------------------------------


class Agent(struct.PyTreeNode):
    learner: ReinforceState
    obs: jax.Array  # [T, obs_dim] the episode's observations (rows past ``t``: stale)
    action: jax.Array  # [T] int32
    reward: jax.Array  # [T] float32
    t: jax.Array  # int32: steps of the episode so far
    v_loss_sum: jax.Array  # float32: the episode's TD(0) losses, summed
    ended: jax.Array  # bool: the last step observed ended the episode


def learn_metrics(static: Static) -> tuple[str, ...]:
    """What ``learn`` returns, in the order the engines log it."""
    value = ("losses/value_loss",) if has_baseline(static) else ()
    v_start = ("diagnostics/v_start",) if has_baseline(static) else ()
    return ("losses/policy_loss", *value, *DIAGNOSTICS, *v_start)


def agent_init(static: Static, key) -> Agent:
    t, d = static.max_steps, static.obs_dim
    return Agent(
        init(key, static),
        jnp.zeros((t, d), jnp.float32),
        jnp.zeros((t,), jnp.int32),
        jnp.zeros((t,), jnp.float32),
        jnp.int32(0),
        jnp.float32(0.0),
        jnp.bool_(False),
    )


def observe(static: Static, agent: Agent, step, hp: dict) -> Agent:
    """Store the step; with the baseline, TD(0) on this single transition. Where
    ``step.valid`` is False (a vmapped member that did not step) the agent is left as it
    was: the mask goes into the TD(0) Adam step and the one trajectory row written, not
    over the whole agent."""
    valid = step.valid
    learner, v_loss = agent.learner, jnp.float32(0.0)
    if has_baseline(static):
        # the seed listing's variant also stops the bootstrap at the time limit
        stop = step.done if static.td0_truncation == "zero" else step.terminated
        learner, v_loss = td0_update(
            static, learner, step.obs, step.reward, step.next_obs, stop, hp, applied=valid
        )
    t, ended = agent.t, step.done > 0
    if valid is None:
        row = lambda buf, x: buf.at[t].set(x)  # noqa: E731
        steps = jnp.int32(1)
    else:
        row = lambda buf, x: buf.at[t].set(jnp.where(valid, x, buf[t]))  # noqa: E731
        steps, ended = valid.astype(jnp.int32), jnp.where(valid, ended, agent.ended)
        v_loss = jnp.where(valid, v_loss, 0.0)
    return Agent(
        learner,
        row(agent.obs, step.obs),
        row(agent.action, step.action),
        row(agent.reward, step.reward),
        t + steps,
        agent.v_loss_sum + v_loss,
        ended,
    )


def episode(agent: Agent, n: int) -> Trajectory:
    """The episode's first ``n`` (static) rows, zero past its length."""
    mask = (jnp.arange(n) < agent.t).astype(jnp.float32)
    return Trajectory(
        agent.obs[:n] * mask[:, None],
        agent.action[:n] * mask.astype(jnp.int32),
        agent.reward[:n] * mask,
        mask,
    )


def _learned(static, agent: Agent, learner, loss, diag) -> tuple[Agent, dict]:
    """The agent after its policy update (a fresh episode) and the update's metrics. A
    value network gone non-finite makes the loss NaN, so the engines see the update as
    not finite (they check the metrics and the policy)."""
    metrics = {"losses/policy_loss": loss, **diag}
    if has_baseline(static):
        ok = all_finite(learner.value_params)
        metrics["losses/policy_loss"] = jnp.where(ok, loss, jnp.nan)
        metrics["losses/value_loss"] = agent.v_loss_sum / jnp.maximum(agent.t, 1)
    fresh = agent.replace(
        learner=learner, t=jnp.int32(0), v_loss_sum=jnp.float32(0.0), ended=jnp.bool_(False)
    )
    return fresh, metrics


def learn(static: Static, agent: Agent, hp: dict) -> tuple[Agent, dict]:
    """The policy update of one member's finished episode, at its own length's bucket:
    what it computes does not depend on any other member."""

    def at(n):
        return lambda a: policy_update(static, a.learner, episode(a, n), hp)

    branch = jnp.searchsorted(jnp.asarray(buckets(static)), agent.t)
    learner, loss, diag = jax.lax.switch(branch, [at(n) for n in buckets(static)], agent)
    return _learned(static, agent, learner, loss, diag)


def learn_population(static: Static, agents: Agent, hp, due) -> tuple[Agent, dict]:
    """``learn`` of a whole population (leading member axis) at once, at the bucket of the
    longest episode among the members ``due`` (one branch, not one per bucket, which vmap
    of ``learn``'s switch would run); the others come back as they were."""

    def at(n):
        return lambda a: jax.vmap(lambda x, h: policy_update(static, x.learner, episode(x, n), h))(
            a, hp
        )

    longest = jnp.max(jnp.where(due, agents.t, 0))
    branch = jnp.searchsorted(jnp.asarray(buckets(static)), longest)
    learner, loss, diag = jax.lax.switch(branch, [at(n) for n in buckets(static)], agents)
    new, metrics = jax.vmap(lambda a, lr, x, d: _learned(static, a, lr, x, d))(
        agents, learner, loss, diag
    )
    return tree_select_members(due, new, agents), metrics
