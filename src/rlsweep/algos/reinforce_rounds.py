"""REINFORCE's own programs: episode-synchronous rounds where its members are vmapped,
and its host step.

On a CPU, where members are written out one by one, REINFORCE trains on the generic
cycle like every other algorithm (``reinforce.Agent``, ``engine.step.StepProgram``), bit
for bit what these rounds compute there. Vmapped (a GPU, or more than ``cpu.UNROLL_MAX``
members per shard) the cycle would run the whole population's policy update whenever
any member's episode ends; ``ReinforceProgram`` runs one episode of every active member
per round and then ONE batched update (``builtin.Reinforce.program`` chooses). Built from
the engine's shared pieces (``engine.programs``: log, keys, chunk loop).

The host driver (``ReinforceHostDriver``): on the generic host cycle REINFORCE ran at
half this driver's speed (docs/scaling.md, "REINFORCE on the generic cycle"), so it keeps
its own step. ``engine.host.HostPopulation`` knows no algorithm: it steps the Gymnasium
environments, keeps the episode counters and the log, and asks this driver to set up,
compile and run each population step: the TD(0) value update after every step
(vmapped, masked to the members that stepped), and on steps where at least one member's
episode ended (decided in Python, so it costs nothing on the other steps) one vmapped,
masked policy update from the trajectories, padded to ``max_steps`` or to a shorter
bucket that holds the episode (``policy_buckets``; padded steps add exact zeros). Each
member's bucket is its own episode's, so which members finish on the same step does not
change its update. What the driver keeps beyond the common counters lives in
``state.own`` and is saved in host checkpoints with the rest. Its agents are the bare
learners (``reinforce.ReinforceState``), as the rounds'.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rlsweep.algos import reinforce
from rlsweep.algos.common import all_finite, tree_select_members
from rlsweep.algos.reinforce import GRAD_VAR_METRICS
from rlsweep.engine.cpu import one_by_one, unroll_members
from rlsweep.engine.host import HostState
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


def policy_buckets(max_steps: int) -> tuple[int, ...]:
    """Padded lengths of the REINFORCE policy update: 32, 128, 512, ... below ``max_steps``,
    then ``max_steps``. Fewer than the fused engine's (powers of two): on the host each
    bucket is a separate compilation (about a second), and a call costs about the same
    at 32 and 128 steps."""
    out, b = [], 32
    while b < max_steps:
        out.append(b)
        b *= 4
    return tuple(out) + (max_steps,)


class ReinforceHostDriver:
    """Trajectory buffers; TD(0) every step, the policy update at each episode's end."""

    def init(self, pop, state: HostState) -> None:
        m, t, d = pop.padded_size, pop.max_steps, pop.program.static.obs_dim
        state.own = {
            "traj_obs": np.zeros((m, t, d), np.float32),
            "traj_action": np.zeros((m, t), np.int32),
            "traj_reward": np.zeros((m, t), np.float32),
            "v_loss_sum": np.zeros(m, np.float64),
            # with the baseline, the agents at the start of each member's episode (what a
            # member whose update diverges goes back to); without it nothing changes
            # during an episode, so the current agents serve
            "snapshot": jax.tree.map(jnp.copy, state.agents)
            if pop.program.static.baseline
            else None,
        }
        self.buckets = policy_buckets(pop.max_steps)

    def compile(self, pop, state: HostState) -> None:
        m, static = pop.padded_size, pop.program.static
        valid, zeros_f = np.zeros(m, bool), np.zeros(m, np.float32)
        act, td0, _ = _rf_functions(static)
        act_args = (_rf_acting(state.agents), state.obs, state.step_keys, state.total_steps)
        pop._aot("act", act, act_args)
        if static.baseline:
            vstate = _rf_value(state.agents)
            td0_args = (vstate, state.obs, zeros_f, state.obs, zeros_f, valid, pop.hp)
            pop._aot("td0", td0, td0_args)

    def _policy_update(self, pop, n: int, args):
        """The masked policy update on trajectories padded to ``n`` steps (compiled once per
        bucket, on first use; that time counts as compile time)."""
        policy = _rf_functions(pop.program.static)[2]
        pop._aot(("policy", n), policy, args)
        return policy(*args)

    def step(self, pop, state: HostState) -> None:
        static = pop.program.static
        active = pop._active(state)
        actions = np.asarray(
            _rf_functions(static)[0](
                _rf_acting(state.agents), state.obs, state.step_keys, state.total_steps
            )
        )
        next_obs, reward, terminated, ended = pop._step_envs(state, actions, active)
        idx, own = np.flatnonzero(active), state.own
        t = state.ep_length[idx]
        own["traj_obs"][idx, t] = state.obs[idx]
        own["traj_action"][idx, t] = actions[idx]
        own["traj_reward"][idx, t] = reward[idx]
        if static.baseline:  # TD(0) on this single transition, after every step
            stop = ended.astype(np.float32) if static.zero_at_truncation else terminated
            vstate, v_loss = _rf_functions(static)[1](
                _rf_value(state.agents), state.obs, reward, next_obs, stop, active, pop.hp
            )
            state.agents = state.agents.replace(
                value_params=vstate.value_params, value_opt=vstate.value_opt
            )
            own["v_loss_sum"] += np.asarray(v_loss)
        state.steps += 1
        state.total_steps += active
        state.ep_length += active
        state.ep_return += np.where(active, reward, 0.0)
        state.obs = next_obs
        finished = active & ended
        if finished.any():
            self._finish(pop, state, finished)

    def _finish(self, pop, state: HostState, finished: np.ndarray) -> None:
        """The policy updates of the members whose episode ended on this step: one masked
        update per trajectory bucket, each member padded to its own episode's bucket."""
        buckets = np.asarray(self.buckets)
        bucket = buckets[np.searchsorted(buckets, state.ep_length)]
        for n in np.unique(bucket[finished]):
            self._update(pop, state, finished & (bucket == n), int(n))

    def _update(self, pop, state: HostState, finished: np.ndarray, n: int) -> None:
        mask = (np.arange(n)[None, :] < state.ep_length[:, None]) & finished[:, None]
        mask = mask.astype(np.float32)
        own = state.own
        reward = own["traj_reward"][:, :n] * mask
        args = (
            state.agents, own["snapshot"], own["traj_obs"][:, :n], own["traj_action"][:, :n],
            reward, mask, finished, own["v_loss_sum"].astype(np.float32), pop.hp,
        )  # fmt: skip
        state.agents, own["snapshot"], p_loss, diag, ok = self._policy_update(pop, n, args)
        p_loss, ok = np.asarray(p_loss), np.asarray(ok)
        diag = {k: np.asarray(v) for k, v in diag.items()}
        for i in np.flatnonzero(finished):
            if ok[i]:
                e = state.episode[i]
                pop._log(state, i, e)
                state.log_metrics["losses/policy_loss"][i, e] = p_loss[i]
                for k, v in diag.items():
                    state.log_metrics[k][i, e] = v[i]
                if "losses/value_loss" in state.log_metrics:
                    state.log_metrics["losses/value_loss"][i, e] = own["v_loss_sum"][i] / max(
                        state.ep_length[i], 1
                    )
                state.episode[i] += 1
            else:  # diverged: the episode is not logged, the member is frozen
                state.diverged[i] = True
            state.ep_length[i] = 0
            state.ep_return[i] = 0.0
            own["v_loss_sum"][i] = 0.0
            if ok[i] and state.episode[i] < pop.n_episodes:
                pop._reset(state, i)


# ------------------------------------------------------------------------------------------
# The compiled per-step functions, built once per static shape (so populations of the same
# shapes share their compilations). Each is vmapped over the members.
# ------------------------------------------------------------------------------------------


@functools.cache
def _rf_functions(static: reinforce.ReinforceStatic):
    """(act, td0, policy) for REINFORCE."""

    def act_all(agents, obs, step_keys, total_steps):
        def one(agent, o, sk, t):
            k_act, _k_env = jax.random.split(jax.random.fold_in(sk, t))
            return reinforce.act(static, agent, o, k_act)

        return jax.vmap(one)(agents, obs, step_keys, total_steps)

    def td0_all(vstate, obs, reward, next_obs, terminated, valid, hp):
        """``vstate``: the agents with only their value network and its optimiser."""
        # members that did not step keep their value network: the mask is fused into the
        # Adam step (``applied``), not a select over the network afterwards
        new, loss = jax.vmap(
            lambda a, o, r, n, d, h, u: reinforce.td0_update(static, a, o, r, n, d, h, applied=u)
        )(vstate, obs, reward, next_obs, terminated, hp, valid)
        return new, jnp.where(valid, loss, 0.0)

    def policy_all(agents, snapshot, obs, action, reward, mask, finished, v_loss_sum, hp):
        traj = reinforce.Trajectory(obs, action, reward, mask)
        new, p_loss, diag = jax.vmap(lambda a, t, h: reinforce.policy_update(static, a, t, h))(
            agents, traj, hp
        )

        def finite_one(a, loss, v_sum):
            ok = jnp.isfinite(loss) & all_finite(a.policy_params)
            if static.baseline:
                ok &= jnp.isfinite(v_sum) & all_finite(a.value_params)
            return ok

        finite = jax.vmap(finite_one)(new, p_loss, v_loss_sum)
        ok = finished & finite
        # A member whose update is not finite goes back to its state from before the
        # episode (as the fused engine does) and is frozen by the host. Without a baseline
        # nothing changed during the episode, so that state is the current one
        # (``snapshot`` is None).
        if snapshot is not None:
            agents = tree_select_members(finished & ~finite, snapshot, agents)
        agents = tree_select_members(ok, new, agents)
        if snapshot is not None:
            snapshot = tree_select_members(ok, agents, snapshot)
        return agents, snapshot, p_loss, diag, ok

    return (
        jax.jit(act_all),
        jax.jit(td0_all, donate_argnums=(0,)),
        jax.jit(policy_all, donate_argnums=(0, 1)),
    )


def _rf_acting(agents: reinforce.ReinforceState) -> reinforce.ReinforceState:
    """What ``reinforce.act`` reads: the policy parameters."""
    return agents.replace(policy_opt=None, value_params=None, value_opt=None)


def _rf_value(agents: reinforce.ReinforceState) -> reinforce.ReinforceState:
    """What ``reinforce.td0_update`` reads and writes: the value network and its Adam."""
    return agents.replace(policy_params=None, policy_opt=None)
