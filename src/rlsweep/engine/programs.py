"""The compiled programs: one member's training written once, vmapped over a population.

Each program exposes ``init(member_key, hp) -> carry`` (one member) and
``chunk(carry, hp, budget) -> carry`` (the whole population, already batched): a bounded
``while_loop`` that advances every member, stops early when no member is left active, and
returns to the host so it can report progress, save and stop between chunks.

Members whose episode budget is spent (or whose training diverged) are frozen: their
carry is selected unchanged while the others go on.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rlsweep.algos import dqn, reinforce
from rlsweep.algos.common import all_finite, crossed, tree_select, tree_select_members
from rlsweep.engine import cpu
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
# Dueling DQN: every member steps asynchronously (auto-reset), one update per step.
# ------------------------------------------------------------------------------------------


class DQNCarry(struct.PyTreeNode):
    agent: dqn.DQNState
    replay: dqn.Replay
    env_state: Any
    obs: jax.Array
    action: jax.Array  # int32: the action for `obs`, chosen at the end of the previous step
    ep_return: jax.Array
    ep_length: jax.Array
    loss_sum: jax.Array
    loss_count: jax.Array
    episode: jax.Array  # episodes finished
    total_steps: jax.Array  # environment steps taken
    diverged: jax.Array  # bool: a non-finite loss was seen; the member is frozen
    step_key: jax.Array
    reset_key: jax.Array
    log: EpisodeLog


class DQNProgram:
    metric_names = ("losses/td_loss", "charts/epsilon")

    def __init__(self, env: JaxEnv, static: dqn.DQNStatic, n_episodes: int, max_steps: int):
        self.env, self.static = env, static
        self.n_episodes, self.max_steps = n_episodes, max_steps

    @staticmethod
    def hyper(cfg) -> dqn.DQNHyper:
        return dqn.hyper(cfg.traced_values())

    def init(self, member_key, hp: dqn.DQNHyper) -> DQNCarry:
        k_params, k_step, k_reset = _keys(member_key)
        obs, env_state = self.env.reset(jax.random.fold_in(k_reset, 0))
        agent = dqn.init(k_params, self.static, hp)
        k_act = self.member_keys(k_step, jnp.int32(0))[0]
        return DQNCarry(
            agent=agent,
            replay=dqn.replay_init(self.static),
            env_state=env_state,
            obs=obs,
            action=dqn.act(self.static, agent, obs, k_act, hp),
            ep_return=jnp.float32(0),
            ep_length=jnp.int32(0),
            loss_sum=jnp.float32(0),
            loss_count=jnp.int32(0),
            **_counters(k_step, k_reset, _log_init(self.n_episodes, self.metric_names)),
        )

    def active(self, c: DQNCarry) -> jax.Array:
        return (c.episode < self.n_episodes) & ~c.diverged

    member_keys = staticmethod(step_keys)  # (act, env, sample) keys of a member's step

    def member_act(self, c: DQNCarry, hp: dqn.DQNHyper):
        """Take the carried action, step the environment, store the transition, sample a
        minibatch."""
        static, env = self.static, self.env
        active = self.active(c)
        _, k_env, k_sample = self.member_keys(c.step_key, c.total_steps)
        next_obs, env_state, reward, terminated = env.step(k_env, c.env_state, c.action)
        transition = dqn.Transition(
            c.obs, c.action, reward, next_obs, terminated.astype(jnp.float32)
        )
        replay = _masked_add(c.replay, transition, active)
        total_steps = c.total_steps + 1
        # One gradient step per train_freq environment steps, once the buffer holds a batch.
        do_update = (
            active
            & (replay.size >= static.batch_size)
            & crossed(c.total_steps, total_steps, hp.train_freq)
        )
        batch = dqn.replay_sample(replay, k_sample, static.batch_size)
        step = _Step(active, next_obs, env_state, reward, terminated, do_update)
        return c.replace(replay=replay), batch, step

    def population_update(self, agents: dqn.DQNState, batches, hp, do_update):
        """``dqn.update`` for the whole population. The target copy, due only every
        ``target_update`` updates, sits behind one scalar (not per-member) cond, so it
        costs nothing on the other steps; a per-member cond under vmap would run both
        branches every step. So does Double DQN's extra pass (``dqn.td_target``): it runs
        only on steps where some member of the program is a Double DQN member."""

        def loss_grads(double: bool):
            return jax.vmap(lambda a, b, h: dqn.loss_and_grads(self.static, a, b, h, double))(
                agents, batches, hp
            )

        loss, grads = jax.lax.cond(
            jnp.any(hp.double == 1), lambda: loss_grads(True), lambda: loss_grads(False)
        )
        new, applied = jax.vmap(dqn.apply_gradients)(
            agents, grads, hp, do_update & jnp.isfinite(loss)
        )
        copy = jax.vmap(dqn.copy_due)(agents, new, hp)
        target = jax.lax.cond(
            jnp.any(copy),
            lambda: tree_select_members(copy, new.params, new.target_params),
            lambda: new.target_params,
        )
        return new.replace(target_params=target), loss, applied

    def episode_end(self, c: DQNCarry, s: _Step):
        """Whether this step ends the episode (truncation is not termination), and the
        first observation and state of the next one."""
        done = s.terminated | (c.ep_length + 1 >= self.max_steps)
        reset_obs, reset_state = self.env.reset(jax.random.fold_in(c.reset_key, c.episode + 1))
        return done, reset_obs, reset_state

    def next_act_inputs(self, c: DQNCarry, s: _Step):
        """The observation and the act key of this member's next environment step (what
        ``member_finish`` will put in the carry), known before the update: the next action
        can be chosen as soon as the member's new parameters exist."""
        done, reset_obs, _ = self.episode_end(c, s)
        obs = jnp.where(s.active, jnp.where(done, reset_obs, s.next_obs), c.obs)
        k_act = self.member_keys(c.step_key, c.total_steps + s.active.astype(jnp.int32))[0]
        return obs, k_act

    def member_finish(self, c: DQNCarry, s: _Step, epsilon, loss, applied, next_action) -> DQNCarry:
        """Bookkeeping after the update: episode records, auto-reset, frozen members."""
        ep_length = c.ep_length + 1
        done, reset_obs, reset_state = self.episode_end(c, s)
        total_steps = c.total_steps + 1
        diverged = c.diverged | (s.do_update & ~applied)
        loss_sum = c.loss_sum + jnp.where(applied, loss, 0.0)
        loss_count = c.loss_count + applied.astype(jnp.int32)
        ep_return = c.ep_return + s.reward
        record = done & s.active
        log = _log_write(
            c.log,
            c.episode,
            record,
            ep_return,
            ep_length,
            total_steps,
            {
                "losses/td_loss": loss_sum / jnp.maximum(loss_count, 1),
                "charts/epsilon": epsilon,
            },
        )
        # Frozen members keep their carry. The agent, replay and log writes are already
        # masked (do_update and record include `active`), so only the small per-episode
        # fields are selected here: no extra pass over parameters or buffers.
        small = dict(
            env_state=tree_select(done, reset_state, s.env_state),
            obs=jnp.where(done, reset_obs, s.next_obs),
            ep_return=jnp.where(done, 0.0, ep_return),
            ep_length=jnp.where(done, 0, ep_length),
            loss_sum=jnp.where(done, 0.0, loss_sum),
            loss_count=jnp.where(done, 0, loss_count),
            episode=c.episode + record.astype(jnp.int32),
            total_steps=total_steps,
            action=next_action,
        )
        small = tree_select(s.active, small, {k: getattr(c, k) for k in small})
        return c.replace(diverged=diverged, log=log, **small)

    def population_step(self, c: DQNCarry, hp: dqn.DQNHyper) -> DQNCarry:
        """One environment step of every member: act (the carried action), update, choose
        the next action with the new parameters, bookkeeping."""
        c, batches, s = jax.vmap(self.member_act)(c, hp)
        agent, loss, applied = self.population_update(c.agent, batches, hp, s.do_update)
        obs, k_act = jax.vmap(self.next_act_inputs)(c, s)
        action = jax.vmap(lambda a, o, k, h: dqn.act(self.static, a, o, k, h))(
            agent, obs, k_act, hp
        )
        c = jax.vmap(self.member_finish)(c, s, agent.epsilon, loss, applied, action)
        return c.replace(agent=agent)

    def unrolled_step(self, c: DQNCarry, agents: list, hps: list, hp: dqn.DQNHyper):
        """``population_step`` with the agents as a list, one per member, the update
        (``dqn.update``) and the choice of the next action written out member by member
        (``c.agent`` is None here).

        Same arithmetic as the vmapped step. On a CPU it is faster: XLA runs the batched
        products of a vmapped update at about half the rate of the same products one by
        one, and each member's target copy is a real branch, taken only when due.

        The members' updates are chained (``cpu.one_by_one``): member ``i + 1``'s update
        starts once member ``i``'s new parameters exist, so each runs start to finish on
        one core with its parameters in cache.

        Acting is software-pipelined: a member's next action (a forward pass of one
        observation, which reads every parameter for a few thousand FLOPs) is chosen right
        after its update, while the new parameters are still in cache, and waits in the
        carry for the next step. Same values as acting at the start of the next step: the
        same parameters, epsilon, observation and key (tested against the plain loop).
        The figures of each choice: docs/scaling.md, "Why the CPU code looks the way it
        does".
        """
        static = self.static
        c, batches, s = jax.vmap(self.member_act)(c, hp)
        next_obs, next_k_act = jax.vmap(self.next_act_inputs)(c, s)

        def member(i, a, batch, h):
            if not cpu.SKIP_IDLE:
                b, loss, applied = dqn.update(static, a, batch, h, s.do_update[i])
                return b, loss, applied, dqn.act(static, b, next_obs[i], next_k_act[i], h)
            return jax.lax.cond(
                s.do_update[i],
                lambda a, batch: _update_act(static, a, batch, h, next_obs[i], next_k_act[i]),
                lambda a, batch: _act_only(
                    static, a, h, next_obs[i], next_k_act[i], s.active[i], c.action[i]
                ),
                a,
                batch,
            )

        outs = one_by_one(member, len(agents), agents, batches, hps, chain=True)
        new, losses, oks, actions = (list(x) for x in zip(*outs))
        eps = jnp.stack([a.epsilon for a in new])
        c = jax.vmap(self.member_finish)(
            c, s, eps, jnp.stack(losses), jnp.stack(oks), jnp.stack(actions)
        )
        return c, new

    def chunk(self, carry: DQNCarry, hp: dqn.DQNHyper, budget: jax.Array, floor=0) -> DQNCarry:
        """Advance every member by up to ``budget`` environment steps (traced), and stop as
        soon as no more than ``floor`` members are active (the host repacks the program
        then: a point fixed by the members' own steps, not by the clock)."""
        n = carry.episode.shape[0]
        if not unroll_members(n):
            return bounded_loop(self.population_step, self.active, carry, hp, budget, floor)

        return cpu.loop_as_list(self.unrolled_step, self.active, carry, hp, budget, floor)

    def policy_params(self, carry: DQNCarry):
        return carry.agent.params

    @staticmethod
    def greedy(static: dqn.DQNStatic):
        return lambda params, obs, hp: dqn.greedy_action(static, params, obs, hp.aggregation)


def _update_act(static, agent, batch, hp, obs, key):
    b, loss, applied = dqn.update(static, agent, batch, hp, jnp.bool_(True))
    return b, loss, applied, dqn.act(static, b, obs, key, hp)


def _act_only(static, agent, hp, obs, key, active, old_action):
    """A step without an update: the next action (only an active member needs one)."""
    action = jax.lax.cond(active, lambda: dqn.act(static, agent, obs, key, hp), lambda: old_action)
    return agent, jnp.float32(0), jnp.bool_(False), action


class _Step(NamedTuple):
    """What one DQN member's environment step hands to the update and the bookkeeping."""

    active: jax.Array
    next_obs: jax.Array
    env_state: Any
    reward: jax.Array
    terminated: jax.Array
    do_update: jax.Array


def _masked_add(buf: dqn.Replay, t: dqn.Transition, valid) -> dqn.Replay:
    """``replay_add`` that writes nothing when ``valid`` is False (frozen members)."""
    capacity = buf.data.reward.shape[0]
    data = jax.tree.map(
        lambda arr, x: arr.at[buf.ptr].set(jnp.where(valid, x, arr[buf.ptr])), buf.data, t
    )
    inc = valid.astype(jnp.int32)
    return dqn.Replay(
        data=data, size=jnp.minimum(buf.size + inc, capacity), ptr=(buf.ptr + inc) % capacity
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
        stop once no more than ``floor`` members are active (as ``DQNProgram.chunk``)."""
        return bounded_loop(self.round, self.active, carry, hp, budget, floor)

    def policy_params(self, carry: ReinforceCarry):
        return carry.agent.policy_params

    @staticmethod
    def greedy(static: reinforce.ReinforceStatic):
        return lambda params, obs, hp: reinforce.greedy_action(static, params, obs)
