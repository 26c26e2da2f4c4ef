"""REINFORCE's own program: episode-synchronous rounds where its members are vmapped.

On a CPU, where members are written out one by one, REINFORCE trains on the generic
cycle like every other algorithm (``reinforce.Agent``, ``engine.step.StepProgram``), bit
for bit what these rounds compute there, and so it does on the host engine. Vmapped (a
GPU, or more than ``cpu.UNROLL_MAX`` members per shard) the cycle runs the whole
population's policy update whenever any member's episode ends, which is nearly every
step in a large population: 5.2x slower than these rounds at 40 members on a 2-core CPU
(docs/scaling.md, "REINFORCE on the generic cycle"). ``ReinforceProgram`` runs one
episode of every active member per round and then ONE batched update
(``builtin.Reinforce.program`` chooses). Built from the engine's shared pieces
(``engine.programs``: log, keys, chunk loop).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from rlsweep.algos import reinforce
from rlsweep.algos.common import all_finite, tree_select_members
from rlsweep.algos.reinforce import GRAD_VAR_METRICS
from rlsweep.engine.cpu import one_by_one, unroll_members
from rlsweep.engine.programs import (
    EpisodeLog,
    _counters,
    _keys,
    _log_init,
    _log_write,
    bounded_loop,
    frozen_rollouts,
)
from rlsweep.envs.jax_envs import JaxEnv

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
    first_budget = 4  # a first chunk of 4 rounds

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
        self.metric_names = reinforce.learn_metrics(static)
        # the gradient-variance probe needs the baseline and a JAX environment
        self.grad_var_every = grad_var_every if static.baseline and env is not None else 0
        self.grad_var_episodes = grad_var_episodes
        self.sparse_metrics = GRAD_VAR_METRICS if self.grad_var_every else ()
        self.buckets = reinforce.update_buckets(max_steps)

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
        running0 = jnp.broadcast_to(due[:, None], (M, K))
        act = jax.vmap(
            lambda a, o, k: jax.vmap(lambda o1, k1: reinforce.act(static, a, o1, k1))(o, k)
        )
        traj = reinforce.Trajectory(
            *frozen_rollouts(lambda o, k: act(carry.agent, o, k), env, keys, running0, T)
        )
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
