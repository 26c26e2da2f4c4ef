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

Keys: ``(k_act, k_env, k_learn) = split(fold_in(step_key, t), 3)`` at member step ``t``
(``t`` counts the steps of every lane),
with the parameter, step and reset streams of ``programs._keys``: the host engine draws
the same keys (``engine.host``), so both engines give a member the same random stream.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from rlsweep.algos.base import Rollouts, Step
from rlsweep.algos.common import all_finite, tree_select, tree_select_members
from rlsweep.engine import cpu
from rlsweep.engine.cpu import learns_by_member, one_by_one, unroll_members
from rlsweep.engine.options import current as current_options
from rlsweep.engine.programs import (
    EpisodeLog,
    _counters,
    _keys,
    _log_init,
    bounded_loop,
    frozen_rollouts,
    step_keys,
)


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


class StepCarry(struct.PyTreeNode):
    agent: Any
    env_state: Any  # leaves [E, ...]: one state per environment copy (lane)
    obs: jax.Array  # [E, obs_dim]
    ep_return: jax.Array  # [E] float32
    ep_length: jax.Array  # [E] int32
    metric_sum: jax.Array  # [K] float32, the learn metrics summed since the last episode end
    metric_count: jax.Array  # int32: updates since the last episode end
    started: jax.Array  # int32: episodes started (resets drawn), over the lanes
    episode: jax.Array
    total_steps: jax.Array  # int32: environment steps, over the lanes
    diverged: jax.Array
    step_key: jax.Array
    reset_key: jax.Array
    log: EpisodeLog


def learn_population(algorithm, static, agents, keys, hp, due, by_member=None):
    """``algorithm.learn`` for the members ``due`` (others keep their agent). Returns the
    agents, the metrics ``[M, K]`` (in ``algorithm.learn_metrics`` order), which members learned
    and which of those diverged (a non-finite metric or policy parameter).

    ``by_member`` (default: on a CPU, for an algorithm that does not set
    ``unroll_on_cpu``): one member after another (``lax.map``), each behind its own branch,
    so a member's update is the same computation in any population (bit for bit: a seed's
    results do not depend on its population) and a member not due (or finished) costs
    nothing. Otherwise (GPUs; an ``unroll_on_cpu`` algorithm where it is not written out,
    as past ``UNROLL_MAX`` members or on the host, whose agents stay stacked: a map would
    slice each member's whole agent, its replay buffer, every step): vmapped, one batched
    update behind ONE branch taken when any member is due, which is what fills a GPU."""
    names = algorithm.learn_metrics(static)
    m = due.shape[0]
    if by_member is None:
        by_member = learns_by_member() and not algorithm.hints.unroll_on_cpu

    def checked(new, metrics):
        values = _stacked(metrics, names)
        return new, values, _finite(algorithm, new, values)

    if by_member:

        def one(x):
            agent, key, h, d = x

            def run(agent):
                new, values, finite = learn_member(algorithm, static, agent, key, h)
                return new, values, finite, ~finite

            def skip(agent):
                return agent, jnp.zeros((len(names),), jnp.float32), False, False

            return jax.lax.cond(d, run, skip, agent)

        def run_members(agents):
            return jax.lax.map(one, (agents, keys, hp, due))

    else:

        def run_members(agents):
            new, values, finite = jax.vmap(checked)(
                *algorithm.learn_vmapped(static, agents, keys, hp, due)
            )
            keep = due & finite
            if not algorithm.hints.freezes_itself:
                new = tree_select_members(finite, new, agents)
            return new, values, keep, due & ~finite

    def skip(agents):
        return agents, jnp.zeros((m, len(names)), jnp.float32), due & False, due & False

    return jax.lax.cond(jnp.any(due), run_members, skip, agents)


def learn_member(algorithm, static, agent, key, h):
    """One member's ``learn``: ``(agent, metrics [K], finite)``. A member whose update is
    not finite keeps the agent it had (an algorithm that ``freezes_itself`` sees to that
    in ``learn``)."""
    new, metrics = algorithm.learn(static, agent, key, h)
    values = _stacked(metrics, algorithm.learn_metrics(static))
    finite = _finite(algorithm, new, values)
    return (
        (new if algorithm.hints.freezes_itself else tree_select(finite, new, agent)),
        values,
        finite,
    )


def _finite(algorithm, agent, values) -> jax.Array:
    """Whether an update is finite: its metrics, and its policy parameters unless the
    algorithm ``freezes_itself`` (then its metrics say so, and checking the parameters
    would be one more pass over them per update)."""
    if algorithm.hints.freezes_itself:
        return all_finite(values)
    return all_finite(algorithm.policy_params(agent)) & all_finite(values)


def _stacked(metrics: dict, names) -> jax.Array:
    """``metrics``' scalars ``[K]`` as float32, in the order of ``names``."""
    if not names:
        return jnp.zeros((0,), jnp.float32)
    return jnp.stack([jnp.asarray(metrics[n], jnp.float32) for n in names])


def episode_values(algorithm, static, agent, hp) -> jax.Array:
    """``at_episode_end``'s metrics ``[K]`` (in ``algorithm.episode_metrics`` order)."""
    return _stacked(algorithm.at_episode_end(static, agent, hp), algorithm.episode_metrics)


def lane_functions(algorithm, static, lanes: int | None):
    """``(act, observe)`` of one member over its lanes: ``obs [E, obs_dim] -> actions
    [E]`` and a ``Step`` of ``[E, ...]`` leaves. An algorithm of one environment per member
    (``lanes`` None) sees its single lane without the axis."""
    if lanes is not None:
        return (
            lambda a, o, k, h: algorithm.act(static, a, o, k, h),
            lambda a, s, h: algorithm.observe(static, a, s, h),
        )
    return (
        lambda a, o, k, h: algorithm.act(static, a, o[0], k, h)[None],
        lambda a, s, h: algorithm.observe(static, a, jax.tree.map(lambda x: x[0], s), h),
    )


def lane_keys(key, lanes: int | None):
    """The environment-step keys of a member's lanes (one lane: the key itself)."""
    return key[None] if lanes is None else jax.random.split(key, lanes)


class StepProgram:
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
        self.n_episodes, self.max_steps = cfg.episodes, max_steps
        self.learn_names = algorithm.learn_metrics(static)
        self.metric_names = self.learn_names + tuple(algorithm.episode_metrics)
        # the probe's metrics (``Algorithm.probe_plan``), with a JAX environment only
        names, self.probe_every, self.probe_rollouts = algorithm.probe_plan(static)
        self.probe_names = tuple(names) if env is not None and self.probe_every else ()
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
                k_step, k_reset, _log_init(self.n_episodes, self.metric_names, self.probe_names)
            ),
        )

    def active(self, c: StepCarry) -> jax.Array:
        return (c.episode < self.n_episodes) & ~c.diverged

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

    def waits(self, m: int) -> bool:
        """Whether the members of a program of ``m`` slots learn together
        (``EngineHints.learns_together``): where their learning is vmapped."""
        algo = self.algorithm
        if not algo.hints.learns_together:
            return False
        return not (unroll_members(m) if algo.hints.unroll_on_cpu else learns_by_member())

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

    def _chunk_together(self, carry: StepCarry, hp, budget, floor) -> StepCarry:
        """``chunk`` for members that learn together, in rounds: the members step until
        every active one waits to learn (``population_step(together=True)``), then they
        learn in one batch (``_learn_together``). ``budget`` counts steps; a chunk ends
        between rounds, with no member waiting (there members can be moved between
        programs, saved or stopped). No branch over the agents per step: on a CPU a
        branch copies what it passes through."""

        def stepping(state):
            _, c = state
            return jnp.any(jax.vmap(self.active)(c) & ~self._due(c, hp))

        def step(state):
            i, c = state
            return i + 1, self.population_step(c, hp, together=True)

        def round_(state):
            i, c = jax.lax.while_loop(stepping, step, state)
            # a round counts one step at least (a ``learn`` that left ``learn_due`` true,
            # against the contract, would otherwise never end the chunk)
            return jnp.maximum(i, state[0] + 1), self._learn_together(c, hp)

        def more(state):
            i, c = state
            return (i < budget) & (jnp.sum(jax.vmap(self.active)(c)) > floor)

        return jax.lax.while_loop(more, round_, (jnp.int32(0), carry))[1]

    def _learn_together(self, c: StepCarry, hp) -> StepCarry:
        """The update of the waiting members: one batched ``learn_population`` on the
        learn keys of the step each fell due on (its last). Each update's metrics (and
        ``at_episode_end``'s, of the agent it leaves) go to the log rows of the episodes
        that ended on that step, as if it had run there; a member whose update diverged is
        frozen with the agent it had, and those episodes are taken out of its log again,
        as a step whose update diverges records none."""
        algo, static = self.algorithm, self.static
        pending = self._due(c, hp)
        k_learn = jax.vmap(step_keys)(c.step_key, c.total_steps - self.n_lanes)[2]
        agent, values, learned, bad = learn_population(algo, static, c.agent, k_learn, hp, pending)
        at_end = jax.vmap(lambda a, h: episode_values(algo, static, a, h))(agent, hp)
        rows = jax.vmap(self._rows)(c)
        out = jax.vmap(self._learned)(c.replace(agent=agent), rows, values, learned, bad, at_end)
        # the probe's ``before``: the episode count of the members that learned as it was
        # before the episodes of the step they fell due on
        n = jnp.sum(rows < self.n_episodes, axis=1).astype(c.episode.dtype)
        before = out.replace(episode=out.episode - jnp.where(learned, n, 0))
        return self._probe_if(jnp.any(learned), before, out, agent, hp)

    def _rows(self, c: StepCarry) -> jax.Array:
        """``[E]`` the log rows of the episodes that ended on a member's last step (the
        log's size where none): the last ``E`` rows whose end step is its step count."""
        rows = c.episode - self.n_lanes + jnp.arange(self.n_lanes)
        ok = (rows >= 0) & (c.log.end_step[jnp.maximum(rows, 0)] == c.total_steps)
        return jnp.where(ok & (c.total_steps > 0), rows, self.n_episodes)

    def _learned(self, c: StepCarry, rows, values, learned, bad, at_end) -> StepCarry:
        """One member's bookkeeping after an update it waited for (``_learn_together``;
        ``rows``: ``_rows``)."""
        recorded = rows < self.n_episodes
        ended = jnp.any(recorded)
        s = c.metric_sum + jnp.where(learned, values, 0.0)
        count = c.metric_count + learned.astype(jnp.int32)
        mean = jnp.where(count > 0, s / jnp.maximum(count, 1), jnp.nan)
        mean = jnp.concatenate([mean, at_end])
        write = jnp.where(learned & recorded, rows, self.n_episodes)
        log = c.log
        metrics = dict(log.metrics)
        for j, name in enumerate(self.metric_names):
            metrics[name] = metrics[name].at[write].set(mean[j], mode="drop")
        clear = jnp.where(bad & recorded, rows, self.n_episodes)  # back to ``_log_init``'s
        log = EpisodeLog(
            log.ret.at[clear].set(0.0, mode="drop"),
            log.length.at[clear].set(0, mode="drop"),
            log.end_step.at[clear].set(0, mode="drop"),
            {
                k: v.at[clear].set(jnp.nan if k in self.probe_names else 0.0, mode="drop")
                for k, v in metrics.items()
            },
        )
        reset = learned & ended
        return c.replace(
            metric_sum=jnp.where(reset, 0.0, s),
            metric_count=jnp.where(reset, 0, count),
            episode=c.episode - jnp.where(bad, jnp.sum(recorded), 0).astype(c.episode.dtype),
            total_steps=c.total_steps - jnp.where(bad, self.n_lanes, 0),
            diverged=c.diverged | bad,
            log=log,
        )

    def unrolled_step(self, c: StepCarry, agents: list, action, hps: list, hp):
        """``population_step`` with the agents as a list, one per member (``c.agent`` is
        None; ``cpu.loop_as_list``), each member's observe, learn and next action written
        out on its own (``cpu.one_by_one``), member ``i + 1``'s chained behind member
        ``i``'s. ``action [M, E]``: this step's actions, chosen at the end of the previous
        step (``first_actions`` at a chunk's start). Same values as the vmapped step
        (DQN: returns bit for bit, parameters to float32 rounding, tests/test_seeds.py) and
        as the plain act-step-observe-learn loop (tests/test_dqn.py).

        On a CPU this is what makes the generic cycle as fast as a tuned program:

        - no member's agent (a replay buffer, say) is sliced out of a stacked array or
          stacked back every step;
        - a frozen member's observe and a member's learn are real branches: a member not
          due costs nothing, and observe writes into the agent in place;
        - each member runs start to finish on one core with its parameters in cache;
        - acting is software-pipelined: a member's next action (a forward pass that reads
          every parameter for a few thousand FLOPs) is chosen right after its update,
          while the new parameters are still in cache. It is the action the next step
          would choose: the same agent, observation (after any reset) and key."""
        algo, static = self.algorithm, self.static
        n, names = len(agents), self.learn_names
        active = jax.vmap(self.active)(c)
        _, k_env, k_learn = jax.vmap(step_keys)(c.step_key, c.total_steps)
        next_obs, env_state, reward, done, step = self._env_step(c, action, k_env)
        resets = jax.lax.cond(  # an episode's reset only where one ends
            jnp.any(done), lambda: jax.vmap(self._resets)(c, done), lambda: (next_obs, env_state)
        )
        obs_after = jnp.where(done[..., None], resets[0], next_obs)
        k_next = jax.vmap(step_keys)(c.step_key, c.total_steps + self.n_lanes)[0]

        def member(i, agent, h):
            s = jax.tree.map(lambda x: x[i], step)
            if algo.hints.freezes_itself:
                agent = self._observe(agent, s, h)
            else:
                agent = jax.lax.cond(
                    active[i], lambda a: self._observe(a, s, h), lambda a: a, agent
                )
            due = active[i] & algo.learn_due(static, agent, h)

            def act(agent):
                return self._act(agent, obs_after[i], k_next[i], h)

            def run(agent):  # learn, then choose the next action (a frozen member's unused)
                new, values, finite = learn_member(algo, static, agent, k_learn[i], h)
                return new, values, finite, ~finite, act(new)

            def skip(agent):  # only a member still active needs its next action
                nxt = jax.lax.cond(active[i], act, lambda a: action[i], agent)
                return agent, jnp.zeros((len(names),), jnp.float32), False, False, nxt

            if current_options().skip_idle:
                agent, values, learned, bad, nxt = jax.lax.cond(due, run, skip, agent)
            else:  # every slot's update computed, kept where due: the tests' reference
                # in a branch taken every step (a traced True), as the skipping path's,
                # so XLA fuses and rounds the update alike: the same values bit for bit
                new, values, finite, _, nxt = jax.lax.cond(due | ~due, run, skip, agent)
                agent = tree_select(due, new, agent)
                learned, bad = due & finite, due & ~finite
                nxt = jnp.where(due, nxt, skip(agent)[-1])
            return agent, values, learned, bad, episode_values(algo, static, agent, h), nxt

        outs = one_by_one(member, n, agents, hps, chain=True)
        new = [o[0] for o in outs]
        values, learned, bad, at_end, nxt = (jnp.stack(x) for x in list(zip(*outs))[1:])
        out = self._finish_all(c, active, next_obs, env_state, reward, done, values,
                               learned, bad, at_end, resets)  # fmt: skip
        return self._probe_if_ended(c, out, done, new, hps), new, nxt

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
        of the log pass through the branch: a branch copies what it passes through."""
        names = self.probe_names
        if not names:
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

    def first_actions(self, c: StepCarry, agents: list, hps: list):
        """The actions of a chunk's first step, member by member (``unrolled_step``)."""
        k_act = jax.vmap(step_keys)(c.step_key, c.total_steps)[0]
        act = lambda i, a, h: self._act(a, c.obs[i], k_act[i], h)  # noqa: E731
        return jnp.stack(one_by_one(act, len(agents), agents, hps))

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
        record = done & active & ~bad & (index < self.n_episodes)
        count = s.metric_count
        mean = jnp.where(count > 0, s.metric_sum / jnp.maximum(count, 1), jnp.nan)
        mean = jnp.concatenate([mean, at_end])
        log = _log_write_lanes(c.log, jnp.where(record, index, self.n_episodes), s.ep_return,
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


# ------------------------------------------------------------------------------------------
# The host engine's functions of a generic algorithm (engine.host.HostPopulation)
# ------------------------------------------------------------------------------------------


@functools.cache
def host_functions(algorithm, static, lanes):
    """(act, observe_act, learn_act, cycle) of a generic algorithm for the host engine
    (``engine.host``): the fused ``StepProgram``'s act, observe and population learn, with
    the same keys. ``act`` starts a run (or a resumed one); then each step is one call of
    ``observe_act``, and a second, ``learn_act``, only where a member is due to learn;
    after two steps in a row where one was, ``cycle`` does both in one call.
    (One call that learns behind a branch costs more on a CPU: the branch copies every
    leaf of the agents that it passes through; docs/scaling.md, "The host's cycle".)
    What the host computed of a step travels as one array (``unpack``: each array
    passed costs a transfer). Observations and every ``Step`` leaf carry a lane axis,
    ``[M, E, ...]`` (``E = 1`` where the algorithm says ``num_envs`` None)."""
    act_lanes, observe_lanes = lane_functions(algorithm, static, lanes)

    def act_all(agents, obs, member_step_keys, total_steps, hp):
        def one(agent, o, sk, t, h):
            k_act, _k_env, k_learn = step_keys(sk, t)
            return act_lanes(agent, o, k_act, h), k_learn

        return jax.vmap(one)(agents, obs, member_step_keys, total_steps, hp)

    def next_act(agents, obs, act_obs, stepped, member_step_keys, total_steps, hp):
        """The actions on the next observations (``act_obs``: the reset's where an episode
        ended) of the members that stepped, and their learn keys."""
        total_steps = total_steps + stepped.astype(total_steps.dtype) * obs.shape[1]
        obs = jnp.where(stepped[:, None, None], act_obs, obs)
        return act_all(agents, obs, member_step_keys, total_steps, hp)

    def episode_info(agents, hp, *flags):
        at_end = jax.vmap(lambda a, h: episode_values(algorithm, static, a, h))(agents, hp)
        return jnp.concatenate([at_end.astype(jnp.float32), jnp.stack(flags, 1)], 1)

    def unpack(packed):
        """``HostPopulation._packed``'s one array ``[M, E, 3D + 4]``: observation, next observation,
        the observation to act on next, reward, terminated, done, valid (per member)."""
        d = (packed.shape[-1] - 4) // 3
        obs, next_obs, act_obs = (packed[..., i * d : (i + 1) * d] for i in range(3))
        reward, terminated, done, valid = (packed[..., 3 * d + i] for i in range(4))
        return obs, next_obs, act_obs, reward, terminated, done, valid[:, 0] > 0

    def observe_act(agents, packed, action, total_steps, member_step_keys, hp):
        """Observe the step, and act on the next observations as if no member learned.
        Returns the agents, ``[M, J + 1]`` float32 (episode metrics, due: one transfer),
        the actions and their learn keys. Where a member is due, ``learn_act`` follows."""
        obs, next_obs, act_obs, reward, terminated, done, valid = unpack(packed)
        step = Step(obs, action, reward, next_obs, terminated, done)
        observed = jax.vmap(observe_lanes)(agents, step, hp)
        if not algorithm.hints.freezes_itself:  # where a member is valid; a leaf kept stays kept
            observed = jax.tree.map(
                lambda new, old: old if new is old else tree_select_members(valid, new, old),
                observed,
                agents,
            )
        due = valid & jax.vmap(lambda a, h: algorithm.learn_due(static, a, h))(observed, hp)
        actions, k_next = next_act(observed, obs, act_obs, valid, member_step_keys, total_steps, hp)
        return observed, episode_info(observed, hp, due.astype(jnp.float32)), actions, k_next

    def learn_act(agents, due, k_learn, packed, total_steps, member_step_keys, hp):
        """Learn where ``due``, then act on the next observations of the members that
        stepped (a member whose update diverged is frozen). Returns the agents, ``[M, K +
        J + 2]`` float32 (learn metrics, episode metrics, learned, diverged), the actions
        and their learn keys."""
        obs, _, act_obs, _, _, _, valid = unpack(packed)
        agents, values, learned, bad = learn_population(algorithm, static, agents, k_learn, hp, due)
        stepped = valid & ~bad
        actions, k_next = next_act(agents, obs, act_obs, stepped, member_step_keys, total_steps, hp)
        info = episode_info(agents, hp, learned.astype(jnp.float32), bad.astype(jnp.float32))
        return agents, jnp.concatenate([values.astype(jnp.float32), info], 1), actions, k_next

    def cycle(agents, packed, action, total_steps, member_step_keys, hp, k_learn):
        """``observe_act`` and ``learn_act`` in one call, the learning behind a branch: for
        the steps after two where a member was due (DQN's every step), where the second
        call would cost more than the branch. Returns what ``learn_act`` does."""
        agents, info, _, _ = observe_act(agents, packed, action, total_steps, member_step_keys, hp)
        return learn_act(
            agents, info[:, -1] > 0, k_learn, packed, total_steps, member_step_keys, hp
        )

    return (
        jax.jit(act_all),
        ChangedLeaves(observe_act),
        ChangedLeaves(learn_act),
        ChangedLeaves(cycle),
    )


class ChangedLeaves:
    """``fn(agents, *rest) -> (agents, *outs)`` jitted so that only the leaves of the agents
    that ``fn`` changes cross back: those are donated and returned, the others (a leaf
    ``fn`` returns as it got it, as the parameters an observe leaves alone) are passed in
    read-only and reused. Each leaf returned from a compiled call costs microseconds on a
    CPU, more than its arithmetic in a host step (docs/scaling.md, "The host's cycle").
    Which leaves change is found by tracing ``fn`` once per agent structure."""

    def __init__(self, fn):
        self.fn, self._compiled = fn, {}

    def _split(self, agents, rest):
        leaves, treedef = jax.tree.flatten(agents)
        key = treedef  # which leaves change follows from the structure, not the shapes
        if key not in self._compiled:
            changed = []

            def probe(leaves, *rest):
                new, *_ = self.fn(treedef.unflatten(leaves), *rest)
                out = jax.tree.leaves(new)
                changed.extend(a is not b for a, b in zip(out, leaves))
                return new

            jax.eval_shape(probe, leaves, *rest)
            changed = tuple(changed)

            def split_fn(moved, kept, *rest):
                agents = treedef.unflatten(_merged(changed, moved, kept))
                new, *outs = self.fn(agents, *rest)
                return [x for x, c in zip(jax.tree.leaves(new), changed) if c], *outs

            self._compiled[key] = changed, jax.jit(split_fn, donate_argnums=(0,))
        changed, jitted = self._compiled[key]
        moved = [x for x, c in zip(leaves, changed) if c]
        kept = [x for x, c in zip(leaves, changed) if not c]
        return treedef, changed, jitted, moved, kept

    def lower(self, agents, *rest):
        _, _, jitted, moved, kept = self._split(agents, rest)
        return jitted.lower(moved, kept, *rest)

    def __call__(self, agents, *rest):
        treedef, changed, jitted, moved, kept = self._split(agents, rest)
        new, *outs = jitted(moved, kept, *rest)
        return treedef.unflatten(_merged(changed, new, kept)), *outs


def _merged(changed, moved, kept) -> list:
    """The leaves in order: from ``moved`` where ``changed``, else from ``kept``."""
    it_m, it_k = iter(moved), iter(kept)
    return [next(it_m) if c else next(it_k) for c in changed]
