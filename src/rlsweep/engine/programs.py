"""The compiled programs: one member's training written once, vmapped over a population.

Each program exposes ``init(member_key, hp) -> carry`` (one member) and
``chunk(carry, hp, budget) -> carry`` (the whole population, already batched): a bounded
``while_loop`` that advances every member, stops early when no member is left active, and
returns to the host so it can report progress, save and stop between chunks.

Members whose episode budget is spent (or whose training diverged) are frozen: their
carry is selected unchanged while the others go on.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rlsweep.algos import reinforce
from rlsweep.algos.common import all_finite, tree_select_members
from rlsweep.engine.cpu import one_by_one, unroll_members
from rlsweep.envs.jax_envs import JaxEnv


class EpisodeLog(NamedTuple):
    """Per-episode records of one member, preallocated to the episode budget E."""

    ret: jax.Array  # [E] float32 undiscounted return
    length: jax.Array  # [E] int32
    end_step: jax.Array  # [E] int32 member's environment step at which it ended
    metrics: dict  # name -> [E] float32, e.g. losses/td_loss (mean over the episode)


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


def _log_write(log: EpisodeLog, index, record, ret, length, end_step, metrics) -> EpisodeLog:
    """Write row ``index`` only where ``record``; otherwise leave the log as it was."""
    n = log.ret.shape[0]
    i = jnp.minimum(index, n - 1)

    def put(arr, value):
        return arr.at[i].set(jnp.where(record, value.astype(arr.dtype), arr[i]))

    return EpisodeLog(
        put(log.ret, ret),
        put(log.length, length),
        put(log.end_step, end_step),
        {k: put(v, metrics[k]) if k in metrics else v for k, v in log.metrics.items()},
    )


def _counters(k_step, k_reset, log: EpisodeLog) -> dict:
    """The bookkeeping every program's member starts with: no episode finished, no step
    taken, not diverged, its step and reset streams, an empty log."""
    return dict(
        episode=jnp.int32(0),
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
    (for DQN the third samples the minibatch). Every program and host driver draws them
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


# ------------------------------------------------------------------------------------------
# REINFORCE: episode-synchronous rounds.
#
# A round runs one episode of every active member (one while loop over the step index with
# a per-member mask: it lasts as long as the longest episode, shorter ones idle), with the
# TD(0) value update inside every step, then ONE policy update per member from the padded
# trajectory. The update is not under a per-step cond (which vmap would turn into
# computing both branches every step). It runs at a padded length picked by a
# ``lax.switch`` over power-of-two buckets so short episodes do not pay for 500 steps: on a
# CPU member by member, each at its own length's bucket (so what it computes does not
# depend on the other members); vmapped elsewhere, at the longest active episode's.
# ------------------------------------------------------------------------------------------


GRAD_VAR_METRICS = ("diagnostics/grad_var_baseline", "diagnostics/grad_var_no_baseline")


class ReinforceCarry(struct.PyTreeNode):
    agent: reinforce.ReinforceState
    episode: jax.Array
    total_steps: jax.Array
    diverged: jax.Array
    step_key: jax.Array
    reset_key: jax.Array
    log: EpisodeLog


class ReinforceProgram:
    budget_unit = "rounds"  # a chunk's budget: rounds of one episode per member

    def __init__(
        self,
        env: JaxEnv,
        static: reinforce.ReinforceStatic,
        n_episodes: int,
        max_steps: int,
        grad_var_every: int = 0,
        grad_var_episodes: int = 8,
    ):
        self.env, self.static = env, static
        self.n_episodes, self.max_steps = n_episodes, max_steps
        self.metric_names = (
            ("losses/policy_loss",)
            + (("losses/value_loss",) if static.baseline else ())
            + reinforce.DIAGNOSTICS
            + (("diagnostics/v_start",) if static.baseline else ())
        )
        # the gradient-variance probe needs the baseline and a JAX environment
        self.grad_var_every = grad_var_every if static.baseline and env is not None else 0
        self.grad_var_episodes = grad_var_episodes
        self.sparse_metrics = GRAD_VAR_METRICS if self.grad_var_every else ()
        buckets, b = [], 16
        while b < max_steps:
            buckets.append(b)
            b *= 2
        self.buckets = tuple(buckets) + (max_steps,)

    @staticmethod
    def hyper(cfg) -> reinforce.ReinforceHyper:
        return reinforce.ReinforceHyper(
            lr_policy=jnp.float32(cfg.lr_policy),
            lr_value=jnp.float32(cfg.lr_value),
            gamma=jnp.float32(cfg.gamma),
        )

    def init(self, member_key, hp) -> ReinforceCarry:
        del hp
        k_params, k_step, k_reset = _keys(member_key)
        log = _log_init(self.n_episodes, self.metric_names, self.sparse_metrics)
        return ReinforceCarry(
            agent=reinforce.init(k_params, self.static), **_counters(k_step, k_reset, log)
        )

    def active(self, c: ReinforceCarry) -> jax.Array:
        return (c.episode < self.n_episodes) & ~c.diverged

    def run_episodes(self, carry: ReinforceCarry, hp):
        """One episode of every active member: from its reset, act, step, record the
        transition and (with the baseline) a TD(0) step on it, until it terminates or
        reaches ``max_steps``. Returns the members with their new value networks and step
        counts, the padded trajectories ``[M, T]``, the lengths and the TD losses' sums.

        Written at population level: one while loop over the step index, which every
        member's episode shares, with a ``running`` mask per member. The vmap of a
        per-member loop computes the same values, but vmap turns the per-member loop
        condition into a select of every member's whole loop state after every step: the
        value network with its Adam moments and the padded trajectory, a pass over about
        0.2 MB per member and step (H=128) that falls out of cache as the population
        grows. Here the mask is applied only where it matters: fused into the TD(0) Adam
        step (``applied``) and on the one trajectory row each step writes
        (docs/scaling.md, "Why the CPU code looks the way it does").
        """
        static, env, T = self.static, self.env, self.max_steps
        M = carry.episode.shape[0]
        running0 = jax.vmap(self.active)(carry)
        obs0, env_state0 = jax.vmap(env.reset)(
            jax.vmap(jax.random.fold_in)(carry.reset_key, carry.episode)
        )
        traj0 = reinforce.Trajectory(
            jnp.zeros((M, T, static.obs_dim), jnp.float32),
            jnp.zeros((M, T), jnp.int32),
            jnp.zeros((M, T), jnp.float32),
            jnp.zeros((M, T), jnp.float32),
        )

        def cond(s):
            t, running = s[0], s[1]
            return (t < T) & jnp.any(running)

        def body(s):
            t, running, obs, env_state, agent, traj, total, v_loss_sum = s
            keys = jax.vmap(lambda k, n: jax.random.split(jax.random.fold_in(k, n)))(
                carry.step_key, total
            )
            action = self._act(agent, obs, keys[:, 0])
            next_obs, env_state, reward, terminated = jax.vmap(env.step)(
                keys[:, 1], env_state, action
            )

            def row(buf, x):  # row t of every member; untouched (zero) where not running
                r = running.reshape((M,) + (1,) * (x.ndim - 1))
                return buf.at[:, t].set(jnp.where(r, x, jnp.zeros_like(x)))

            traj = reinforce.Trajectory(
                row(traj.obs, obs),
                row(traj.action, action),
                row(traj.reward, reward),
                row(traj.mask, jnp.ones((M,), jnp.float32)),
            )
            done = terminated | (t + 1 >= T)
            if static.baseline:  # TD(0) on this single transition, after every step
                # the seed listing's variant also stops the bootstrap at the time limit
                stop = done if static.zero_at_truncation else terminated
                agent, v_loss = jax.vmap(
                    lambda a, o, r, n, d, h, u: reinforce.td0_update(
                        static, a, o, r, n, d, h, applied=u
                    )
                )(agent, obs, reward, next_obs, stop.astype(jnp.float32), hp, running)
                v_loss_sum = v_loss_sum + jnp.where(running, v_loss, 0.0)
            step = running.astype(jnp.int32)
            return (
                t + 1,
                running & ~done,
                next_obs,
                env_state,
                agent,
                traj,
                total + step,
                v_loss_sum,
            )

        init = (
            jnp.int32(0),
            running0,
            obs0,
            env_state0,
            carry.agent,
            traj0,
            carry.total_steps,
            jnp.zeros((M,), jnp.float32),
        )
        out = jax.lax.while_loop(cond, body, init)
        _, _, _, _, agent, traj, total, v_loss_sum = out
        length = total - carry.total_steps  # the steps each member ran in this episode
        return carry.replace(agent=agent, total_steps=total), traj, length, v_loss_sum

    def _act(self, agents, obs, keys):
        """Every member's action. The logits are vmapped; the sample is drawn member by
        member on a CPU (``unroll_members``): it is a Gumbel draw, ``log(-log(u))``, and XLA's CPU
        code for a transcendental over an array of M elements rounds some elements
        differently for different M, so one vmapped draw would make a member's actions
        depend on its population's size. The logits' matrix products do not."""
        static = self.static
        if not unroll_members(obs.shape[0]):
            return jax.vmap(lambda a, o, k: reinforce.act(static, a, o, k))(agents, obs, keys)
        logits = jax.vmap(lambda a, o: reinforce.logits(static, a.policy_params, o))(agents, obs)
        draws = one_by_one(lambda _, lg, k: reinforce.sample(lg, k), obs.shape[0], logits, keys)
        return jnp.stack(draws)

    def _update_all(self, agents, trajs, hp, n: int):
        """Policy update of every member on the first ``n`` (static) steps."""
        short = jax.tree.map(lambda x: x[:, :n], trajs)
        return jax.vmap(lambda a, t, h: reinforce.policy_update(self.static, a, t, h))(
            agents, short, hp
        )

    def _update_one(self, agent, traj, hp, length):
        """One member's policy update, padded to its own length's bucket: what it computes
        does not depend on the other members' episodes."""
        branch = jnp.searchsorted(jnp.asarray(self.buckets), length)

        def at(n):
            return lambda a, t, h: reinforce.policy_update(
                self.static, a, jax.tree.map(lambda x: x[:n], t), h
            )

        return jax.lax.switch(branch, [at(n) for n in self.buckets], agent, traj, hp)

    def _update(self, agents, trajs, hp, length, active):
        """Every member's policy update: member by member at its own bucket on a CPU
        (``unroll_members``), else vmapped at the bucket of the longest active episode."""
        m = length.shape[0]
        if unroll_members(m):
            outs = one_by_one(lambda _, *a: self._update_one(*a), m, agents, trajs, hp, length)
            return jax.tree.map(lambda *xs: jnp.stack(xs), *outs)
        longest = jnp.max(jnp.where(active, length, 0))
        branch = jnp.searchsorted(jnp.asarray(self.buckets), longest)
        branches = [lambda a, t, h, n=n: self._update_all(a, t, h, n) for n in self.buckets]
        return jax.lax.switch(branch, branches, agents, trajs, hp)

    def round(self, carry: ReinforceCarry, hp) -> ReinforceCarry:
        active = jax.vmap(self.active)(carry)
        after, trajs, length, v_loss_sum = self.run_episodes(carry, hp)
        agent_new, p_loss, diag = self._update(after.agent, trajs, hp, length, active)

        def finish(c, a_new, p_loss, diag, length, v_loss_sum, traj, active):
            finite = jnp.isfinite(p_loss) & all_finite(a_new.policy_params)
            if self.static.baseline:
                finite &= jnp.isfinite(v_loss_sum) & all_finite(a_new.value_params)
            ok = active & finite
            metrics = {"losses/policy_loss": p_loss, **diag}
            if self.static.baseline:
                metrics["losses/value_loss"] = v_loss_sum / jnp.maximum(length, 1)
            log = _log_write(
                c.log,
                c.episode,
                ok,
                (traj.reward * traj.mask).sum(),
                length,
                c.total_steps,
                metrics,
            )
            new = c.replace(
                agent=a_new,
                episode=c.episode + ok.astype(jnp.int32),
                log=log,
                diverged=c.diverged | (active & ~finite),
            )
            return new

        done = jax.vmap(finish)(after, agent_new, p_loss, diag, length, v_loss_sum, trajs, active)
        # A diverged member keeps the state it had before the bad episode.
        newly_diverged = done.diverged & ~carry.diverged
        out = tree_select_members(
            active & ~newly_diverged, done, carry.replace(diverged=done.diverged)
        )
        if not self.grad_var_every:
            return out
        # Members' rounds are synchronous, so one scalar predicate serves them all: a real
        # branch, not a select of both, under the population-level loop.
        k = self.grad_var_every
        due = active & (out.episode > carry.episode) & (out.episode % k == 0)
        return jax.lax.cond(jnp.any(due), lambda c: self.probe(c, due, hp), lambda c: c, out)

    def probe(self, carry: ReinforceCarry, due: jax.Array, hp) -> ReinforceCarry:
        """The gradient-variance measurement of ``reinforce.gradient_variances`` for the
        members in ``due``: ``grad_var_episodes`` rollouts of each member's frozen policy
        (their own random stream, so training draws exactly what it would without them),
        written to the log at the episode just finished. Training state is untouched."""
        static, env, T, K = self.static, self.env, self.max_steps, self.grad_var_episodes
        M = carry.episode.shape[0]
        keys = jax.vmap(lambda k, e: jax.random.split(jax.random.fold_in(k, 2**30 + e), K))(
            carry.reset_key, carry.episode
        )  # [M, K]
        obs, env_state = jax.vmap(jax.vmap(env.reset))(keys)
        traj0 = reinforce.Trajectory(
            jnp.zeros((M, K, T, static.obs_dim), jnp.float32),
            jnp.zeros((M, K, T), jnp.int32),
            jnp.zeros((M, K, T), jnp.float32),
            jnp.zeros((M, K, T), jnp.float32),
        )
        running0 = jnp.broadcast_to(due[:, None], (M, K))

        def cond(s):
            return (s[0] < T) & jnp.any(s[1])

        def body(s):
            t, running, obs, env_state, traj = s
            ks = jax.vmap(jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, t))))(keys)
            action = jax.vmap(
                lambda a, o, k: jax.vmap(lambda o1, k1: reinforce.act(static, a, o1, k1))(o, k)
            )(carry.agent, obs, ks[:, :, 0])
            next_obs, env_state, reward, terminated = jax.vmap(jax.vmap(env.step))(
                ks[:, :, 1], env_state, action
            )
            r = running.astype(jnp.float32)
            traj = reinforce.Trajectory(
                traj.obs.at[:, :, t].set(obs * r[..., None]),
                traj.action.at[:, :, t].set(action * running),
                traj.reward.at[:, :, t].set(reward * r),
                traj.mask.at[:, :, t].set(r),
            )
            return t + 1, running & ~terminated, next_obs, env_state, traj

        traj = jax.lax.while_loop(cond, body, (jnp.int32(0), running0, obs, env_state, traj0))[-1]
        with_b, without = jax.vmap(lambda a, tr, g: reinforce.gradient_variances(static, a, tr, g))(
            carry.agent, traj, hp.gamma
        )
        log = carry.log
        i = jnp.maximum(carry.episode - 1, 0)

        def put(arr, v):
            rows = jnp.arange(M)
            return arr.at[rows, i].set(jnp.where(due, v, arr[rows, i]))

        metrics = dict(log.metrics)
        for k, v in zip(GRAD_VAR_METRICS, (with_b, without)):
            metrics[k] = put(metrics[k], v)
        return carry.replace(log=log._replace(metrics=metrics))

    def chunk(self, carry: ReinforceCarry, hp, budget: jax.Array, floor=0) -> ReinforceCarry:
        """Advance by up to ``budget`` rounds (one episode per active member each), and
        stop once no more than ``floor`` members are active (as ``StepProgram.chunk``)."""
        return bounded_loop(self.round, self.active, carry, hp, budget, floor)

    def policy_params(self, carry: ReinforceCarry):
        return carry.agent.policy_params

    @staticmethod
    def greedy(static: reinforce.ReinforceStatic):
        return lambda params, obs, hp: reinforce.greedy_action(static, params, obs)
