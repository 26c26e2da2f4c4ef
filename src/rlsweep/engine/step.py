"""The generic fused program: any ``Algorithm`` (``rlsweep.algos.base``) compiled whole.

Every member steps asynchronously (auto-reset, as DQN's program): per environment step
of the population,

1. act: ``algorithm.act`` on every member's observation(s) (key ``k_act``);
2. step: the JAX environment, each of a member's lanes (``Algorithm.num_envs``; key
   ``k_env``, split over the lanes); an episode ends at termination or at ``max_steps``
   (truncation is not termination);
3. observe: ``algorithm.observe`` with the ``Step`` (frozen members keep their agent);
4. learn: ``learn_population``, for the active members whose ``learn_due`` holds (key
   ``k_learn``); the new agent is kept for the members due whose update is finite, and a
   member whose update is not finite is frozen (``diverged``) with the agent it had;
5. bookkeeping: returns, lengths, the episode log, the mean of each learn metric over the
   updates since the member's previous episode ended (NaN with none), the
   ``at_episode_end`` metrics of the agent as this step leaves it, auto-reset.

Where the learning is vmapped, an algorithm that ``learns_together`` moves step 4 out of
the step: its members step in rounds until every active one is due, then learn in one
batch (``StepProgram._chunk_together``), with the same keys and the same log.

This module holds the program and its vmapped path; the CPU's member-by-member path is
``step_unrolled.UnrolledSteps``, the rounds of members that learn together
``step_together.LearnTogether`` (both mixed into ``StepProgram``); the per-member pieces
every path and the host engine share are in ``cycle``, the host's compiled calls in
``host_step``.

Keys: ``(k_act, k_env, k_learn) = split(fold_in(step_key, t), 3)`` at member step ``t``
(``t`` counts the steps of every lane),
with the parameter, step and reset streams of ``programs._keys``: the host engine draws
the same keys (``engine.host``), so both engines give a member the same random stream.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from rlsweep.algos.base import Rollouts, Step
from rlsweep.algos.common import tree_select
from rlsweep.engine import cpu
from rlsweep.engine.cpu import learns_by_member, unroll_members
from rlsweep.engine.cycle import episode_values, lane_functions, lane_keys, learn_population
from rlsweep.engine.programs import (
    EpisodeLog,
    StepCarry,
    _counters,
    _keys,
    _log_init,
    bounded_loop,
    frozen_rollouts,
    log_capacity,
    step_keys,
)
from rlsweep.engine.step_together import LearnTogether
from rlsweep.engine.step_unrolled import UnrolledSteps


def _log_write_lanes(log: EpisodeLog, index, ret, length, end_step, metrics) -> EpisodeLog:
    """Write lane ``l``'s episode at row ``index[l]``; rows past the log are dropped."""

    def put(arr, value):
        value = jnp.broadcast_to(value, index.shape).astype(arr.dtype)
        return arr.at[index].set(value, mode="drop")

    return EpisodeLog(
        put(log.ret, ret),
        put(log.length, length),
        put(log.end_step, end_step),
        {k: put(v, metrics[k]) if k in metrics else v for k, v in log.metrics.items()},
    )


class StepProgram(UnrolledSteps, LearnTogether):
    """The fused program of any ``Algorithm`` (DQN's, PPO's, a user's).
    Acting and the environment are vmapped over the members; learning runs member by
    member on a CPU (``learn_population``), so there a member's results are the same
    whatever its population (``members_apart``; tested for PPO bit for bit), and on a GPU
    they are a draw from the same distribution.

    A member steps ``E = algorithm.num_envs(cfg)`` copies of the environment (lanes; one
    when the algorithm says None). Every lane auto-resets on its own; the episodes of a
    member's lanes fill its one episode log in the order they end (lanes in index order
    within a step), up to the episode budget; ``total_steps`` counts the steps of every
    lane. The reset keys are ``fold_in(reset_key, n)`` for the member's ``n``-th episode
    started (lane ``l`` starts episode ``l``), so one lane is the single-environment
    program exactly."""

    def members_apart(self, sizes) -> bool:
        """Whether a member computes what it would alone in programs of ``sizes`` members
        (``engine_path``)."""
        if self.algorithm.hints.unroll_on_cpu:
            return all(unroll_members(n) for n in sizes)
        return learns_by_member()

    def __init__(self, algorithm, env, static, cfg, max_steps: int):
        self.algorithm, self.env, self.static = algorithm, env, static
        # the episode log's rows; each member's budget is in its carry (``episode_budget``)
        self.capacity, self.max_steps = log_capacity(cfg.episodes), max_steps
        self.learn_names = algorithm.learn_metrics(static)
        self.metric_names = self.learn_names + tuple(algorithm.episode_metrics)
        # the probe's metrics (``Algorithm.probe_plan``), with a JAX environment only
        names, self.probe_every, self.probe_rollouts = algorithm.probe_plan(static)
        self.probe_names = tuple(names) if env is not None and self.probe_every else ()
        # A run shorter than the probe's period never falls due, so its program leaves the
        # probe out (the probe's columns stay NaN, as they would): a short run compiles
        # faster. What the episode budget changes in the program: ``shape_key``.
        self.probes = bool(self.probe_names) and self.probe_every <= cfg.episodes
        self.shape_key = (self.capacity, self.probes)
        self.lanes = algorithm.num_envs(cfg)
        self.n_lanes = self.lanes or 1
        self._act, self._observe = lane_functions(algorithm, static, self.lanes)

    def hyper(self, cfg):
        return self.algorithm.hyper(cfg)

    def _reset(self, reset_key, first):
        keys = jax.vmap(lambda n: jax.random.fold_in(reset_key, n))(first)
        return jax.vmap(self.env.reset)(keys)

    def init(self, member_key, hp) -> StepCarry:
        k_params, k_step, k_reset = _keys(member_key)
        e = self.n_lanes
        obs, env_state = self._reset(k_reset, jnp.arange(e, dtype=jnp.int32))
        return StepCarry(
            agent=self.algorithm.init(self.static, k_params, hp),
            env_state=env_state,
            obs=obs,
            ep_return=jnp.zeros((e,), jnp.float32),
            ep_length=jnp.zeros((e,), jnp.int32),
            metric_sum=jnp.zeros((len(self.learn_names),), jnp.float32),
            metric_count=jnp.int32(0),
            started=jnp.int32(e),
            **_counters(
                k_step, k_reset, _log_init(self.capacity, self.metric_names, self.probe_names)
            ),
        )

    def active(self, c: StepCarry) -> jax.Array:
        return (c.episode < c.episode_budget) & ~c.diverged

    @functools.cached_property
    def active_slots(self):
        """``active`` of every slot of a carry, jitted: the host asks after every chunk,
        for every program, and an eager ``vmap`` over the carry costs milliseconds."""
        return jax.jit(jax.vmap(self.active))

    def _env_step(self, c: StepCarry, action, k_env):
        """Every member's lanes stepped with ``action [M, E]``: the next observations,
        states, rewards, which lanes end their episode here (termination, or truncation at
        ``max_steps``) and the ``Step`` that ``observe`` receives."""
        k_lanes = jax.vmap(lambda k: lane_keys(k, self.lanes))(k_env)
        next_obs, env_state, reward, terminated = jax.vmap(jax.vmap(self.env.step))(
            k_lanes, c.env_state, action
        )
        done = terminated | (c.ep_length + 1 >= self.max_steps)
        step = Step(c.obs, action, reward, next_obs, terminated.astype(jnp.float32),
                    done.astype(jnp.float32))  # fmt: skip
        return next_obs, env_state, reward, done, step

    def _due(self, c: StepCarry, hp) -> jax.Array:
        """Which members are due to learn, as their agents stand (``learn_due``)."""
        due = jax.vmap(lambda a, h: self.algorithm.learn_due(self.static, a, h))(c.agent, hp)
        return due & ~c.diverged

    def population_step(self, c: StepCarry, hp, together: bool = False) -> StepCarry:
        """One environment step of every active member. ``together`` (``waits``): a member
        due to learn waits, without stepping (``_chunk_together``)."""
        algo, static = self.algorithm, self.static
        active = jax.vmap(self.active)(c)
        stepping = active & ~self._due(c, hp) if together else active
        k_act, k_env, k_learn = jax.vmap(step_keys)(c.step_key, c.total_steps)
        action = jax.vmap(self._act)(c.agent, c.obs, k_act, hp)  # [M, E]
        next_obs, env_state, reward, done, step = self._env_step(c, action, k_env)
        if algo.hints.masks_observe:  # the algorithm leaves a member that did not step alone
            step = step._replace(valid=jnp.broadcast_to(stepping[:, None], done.shape))
        agent = jax.vmap(self._observe)(c.agent, step, hp)
        if not (algo.hints.freezes_itself or algo.hints.masks_observe):
            agent = jax.vmap(tree_select)(stepping, agent, c.agent)
        due = stepping & jax.vmap(lambda a, h: algo.learn_due(static, a, h))(agent, hp)
        if together:  # the members due wait: their update comes with the others'
            values = jnp.zeros(due.shape + (len(self.learn_names),), jnp.float32)
            learned = bad = due & False
        else:
            agent, values, learned, bad = learn_population(algo, static, agent, k_learn, hp, due)
        at_end = jax.vmap(lambda a, h: episode_values(algo, static, a, h))(agent, hp)
        out = self._finish_all(c.replace(agent=agent), stepping, next_obs, env_state, reward,
                               done, values, learned, bad, at_end,
                               keep=due if together else None)  # fmt: skip
        # a member now waiting is probed after its update (``_learn_together``)
        before = c if not together else c.replace(episode=jnp.where(due, out.episode, c.episode))
        return self._probe_if_ended(before, out, done, out.agent, hp)

    def _finish_all(self, c: StepCarry, active, next_obs, env_state, reward, done, values,
                    learned, bad, at_end, resets=None, keep=None) -> StepCarry:  # fmt: skip
        """Every member's ``_finish``; in a step where no lane's episode ends and no
        update diverged, only what such a step changes (``_stepped``): the episode log,
        the resets and the per-episode metrics are left alone behind one branch, the same
        values with a fraction of the operations (XLA's CPU runtime pays per operation).
        The agents stay out of the branch (neither side changes them): a branch copies
        what it passes through."""
        agent = c.agent

        def full(c):
            k = jnp.zeros_like(active) if keep is None else keep
            return jax.vmap(self._finish)(c, active, next_obs, env_state, reward, done,
                                          values, learned, bad, at_end, resets, k)  # fmt: skip

        def fast(c):  # ``_finish`` of members none of whose lanes ends its episode here
            def one(c, active, next_obs, env_state, reward, values, learned):
                stepped = self._stepped(c, next_obs, env_state, reward, values, learned)
                return tree_select(active, stepped, c).replace(log=c.log)

            return jax.vmap(one)(c, active, next_obs, env_state, reward, values, learned)

        out = jax.lax.cond(jnp.any(done) | jnp.any(bad), full, fast, c.replace(agent=None))
        return out.replace(agent=agent)

    def _stepped(self, c: StepCarry, next_obs, env_state, reward, values, learned):
        """One member's carry one step on, before any episode's end: the new observations
        and states, returns, lengths, step count and learn-metric sums."""
        return c.replace(
            env_state=env_state,
            obs=next_obs,
            ep_return=c.ep_return + reward,
            ep_length=c.ep_length + 1,
            metric_sum=c.metric_sum + jnp.where(learned, values, 0.0),
            metric_count=c.metric_count + learned.astype(jnp.int32),
            total_steps=c.total_steps + self.n_lanes,
        )

    def _probe_if_ended(self, before: StepCarry, after: StepCarry, done, agents, hp):
        """``_probe``, behind a branch taken only where an episode ended (the probe falls
        due at an episode's end)."""
        return self._probe_if(jnp.any(done), before, after, agents, hp)

    def _probe_if(self, pred, before: StepCarry, after: StepCarry, agents, hp):
        """``_probe`` behind a branch taken where ``pred`` holds. Only the probe's columns
        of the log pass through the branch: a branch copies what it passes through. A
        program without the probe (``probes``: a run shorter than its period) returns
        ``after``."""
        names = self.probe_names
        if not self.probes:
            return after

        def probe(columns):
            metrics = self._probe(before, after, agents, hp).log.metrics
            return {k: metrics[k] for k in names}

        columns = {k: after.log.metrics[k] for k in names}
        columns = jax.lax.cond(pred, probe, lambda m: m, columns)
        metrics = {**after.log.metrics, **columns}
        return after.replace(log=after.log._replace(metrics=metrics))

    def _probe(self, before: StepCarry, after: StepCarry, agents, hp) -> StepCarry:
        """The probe (``Algorithm.probe_plan``) of the members whose episode count has
        just reached a multiple of ``probe_every``, written to the log at that episode.
        ``agents``/``hp``: stacked (vmapped, behind one branch taken when any member is
        due), or lists (``unrolled_step``: member by member, each behind its own)."""
        every, names = self.probe_every, self.probe_names
        due = after.episode // every > before.episode // every
        nan = jnp.full((len(names),), jnp.nan, jnp.float32)

        def one(agent, reset_key, episode, h):
            r = self._rollouts(agent, reset_key, episode, h)
            out = self.algorithm.probe(self.static, agent, r, h)
            return jnp.stack([jnp.asarray(out[n], jnp.float32) for n in names])

        if isinstance(agents, list):
            values = jnp.stack([
                jax.lax.cond(due[i], lambda a, i=i: one(a, after.reset_key[i],
                             after.episode[i], hp[i]), lambda a: nan, agent)
                for i, agent in enumerate(agents)
            ])  # fmt: skip
        else:
            values = jax.lax.cond(
                jnp.any(due),
                lambda a: jax.vmap(one)(a, after.reset_key, after.episode, hp),
                lambda a: jnp.broadcast_to(nan, (due.shape[0], len(names))),
                agents,
            )
        row = (after.episode // every) * every - 1
        put = jax.vmap(lambda arr, v, d, i: arr.at[i].set(jnp.where(d, v, arr[i])))
        metrics = dict(after.log.metrics)
        for j, name in enumerate(names):
            metrics[name] = put(metrics[name], values[:, j], due, row)
        return after.replace(log=after.log._replace(metrics=metrics))

    def _rollouts(self, agent, reset_key, episode, h) -> Rollouts:
        """``probe_rollouts`` episodes of one member's frozen policy
        (``programs.frozen_rollouts``), on keys of their own: ``fold_in(reset_key, 2**30 +
        episode)``, split per rollout."""
        k = self.probe_rollouts
        keys = jax.random.split(jax.random.fold_in(reset_key, 2**30 + episode), k)[None]
        act = jax.vmap(jax.vmap(lambda o, kk: self._act(agent, o[None], kk, h)[0]))
        out = frozen_rollouts(act, self.env, keys, jnp.ones((1, k), bool), self.max_steps)
        return Rollouts(*(x[0] for x in out))

    def _resets(self, c: StepCarry, done):
        """The first observation and state of the episode each lane ending here starts."""
        rank = jnp.cumsum(done.astype(jnp.int32)) - 1  # of each ending lane, this step
        return self._reset(c.reset_key, c.started + rank)

    def _finish(self, c: StepCarry, active, next_obs, env_state, reward, done, values,
                learned, bad, at_end, resets=None, keep=False) -> StepCarry:  # fmt: skip
        """One member's bookkeeping after its step: records, auto-reset (``resets``:
        ``_resets``' result, where the caller has it), freezing. ``keep``: the member waits
        to learn, so the learn metrics' sums stay for the update it waits for."""
        s = self._stepped(c, next_obs, env_state, reward, values, learned)
        rank = jnp.cumsum(done.astype(jnp.int32)) - 1  # of each ending lane, this step
        index = c.episode + rank
        record = done & active & ~bad & (index < c.episode_budget)
        count = s.metric_count
        mean = jnp.where(count > 0, s.metric_sum / jnp.maximum(count, 1), jnp.nan)
        mean = jnp.concatenate([mean, at_end])
        log = _log_write_lanes(c.log, jnp.where(record, index, self.capacity), s.ep_return,
                               s.ep_length, s.total_steps, dict(zip(self.metric_names, mean)))  # fmt: skip
        reset_obs, reset_state = self._resets(c, done) if resets is None else resets
        ended = jnp.any(record)
        new = s.replace(
            env_state=jax.vmap(tree_select)(done, reset_state, env_state),
            obs=jnp.where(done[:, None], reset_obs, next_obs),
            ep_return=jnp.where(done, 0.0, s.ep_return),
            ep_length=jnp.where(done, 0, s.ep_length),
            metric_sum=jnp.where(ended & ~keep, 0.0, s.metric_sum),
            metric_count=jnp.where(ended & ~keep, 0, count),
            started=c.started + jnp.sum(done.astype(jnp.int32)),
            episode=c.episode + jnp.sum(record.astype(jnp.int32)),
        )
        # the log is written where ``record`` holds (active and not diverged) and left out
        # of the select: selecting it whole would copy every member's log every step
        out = tree_select(active & ~bad, new, c)
        return out.replace(diverged=c.diverged | bad, log=log)

    def chunk(self, carry: StepCarry, hp, budget: jax.Array, floor=0) -> StepCarry:
        """Up to ``budget`` environment steps of the population, stopping once no more than
        ``floor`` members are active (the host repacks the program then: a point fixed by
        the members' own steps, not by the clock)."""
        if self.algorithm.hints.unroll_on_cpu and unroll_members(carry.episode.shape[0]):
            return cpu.loop_as_list(self.unrolled_step, self.first_actions, self.active, carry,
                                    hp, budget, floor)  # fmt: skip
        if self.waits(carry.episode.shape[0]):
            return self._chunk_together(carry, hp, budget, floor)
        return bounded_loop(self.population_step, self.active, carry, hp, budget, floor)

    def policy_params(self, carry: StepCarry):
        return self.algorithm.policy_params(carry.agent)

    def greedy(self, static):
        return lambda params, obs, hp: self.algorithm.greedy(static, params, obs, hp)
