"""Host engine: any Gymnasium environment, stepped from Python around the same agent code.

``HostPopulation(configs, seeds)`` has the public interface of
``rlsweep.engine.population.Population`` (``run``, ``greedy_fn``, ``configs``, ``seeds``,
``size``, ``compile_time_s``, ``program``) and returns the same ``PopulationResult``, for
environments without a JAX port (any registered Gymnasium environment with a 1-D ``Box``
observation space and a ``Discrete`` action space, see ``rlsweep.envs.gym_host``).

The members (configuration x seed) step together: one ``gymnasium.make`` environment per
member, all stepped in one Python loop, and per environment step ONE jitted, vmapped act
call and ONE jitted, vmapped update call for the whole population. The agents are the
fused engine's own functions (``rlsweep.algos.dqn``, ``rlsweep.algos.reinforce`` and
``DQNProgram.population_update``, the fused engine's population-level ``dqn.update``):
there is no second implementation of them.

- **DQN**: per-member replay buffers (vmapped, the fused engine's masked add), epsilon-greedy
  act, then the update with its ``apply`` mask: members that are done, or whose buffer
  holds fewer than ``batch_size`` transitions, or whose step is not a ``train_freq`` step,
  do not update.
- **REINFORCE**: the TD(0) value update after every step (vmapped, masked to the members
  that stepped), and on steps where at least one member's episode ended (decided in Python,
  so it costs nothing on the other steps) one vmapped, masked policy update from the
  trajectories, padded to ``max_steps`` or to a shorter bucket that holds the episode
  (``policy_buckets``; padded steps add exact zeros). Each member's bucket is its own
  episode's, so which members finish on the same step does not change its update.

Checkpoints (``run(checkpoint=...)``): Gymnasium environments cannot be saved in general,
so a checkpoint is taken where none of their state matters: every member at an episode
boundary. When one is due the engine *drains*: a member that ends an episode waits (it
neither acts nor learns, so its results do not change) until every member has ended its
current one; then the whole ``HostState`` is saved (arrays only) with each environment's
random generator (``np_random``), and the waiting members reset and go on. A resume makes
fresh environments, restores their generators and resets them: what the uninterrupted
run's resets give, so the resumed run is exact (tested). An environment that keeps other
state across episodes, or draws from a generator of its own, resumes with that state new.

Truncation: an episode ends when Gymnasium says ``terminated`` or ``truncated``, or at
``T_max = min(config.max_steps, spec.max_episode_steps)``; only ``terminated`` is stored as
termination, and the stored next observation is always the one the step returned (each
member's environment is reset by the engine itself, after the transition is stored).

Random streams: member ``seed`` uses ``member_key(seed)`` split by
``rlsweep.engine.programs._keys`` exactly as in the fused engine (parameters, per-step
keys ``fold_in(step_key, t)``); the environment is seeded once, at its first reset, with
a 31-bit integer drawn from ``fold_in(reset_key, 0)`` (the key of the fused engine's first
reset), and later resets continue Gymnasium's own generator. A run is reproducible. A seed's
random stream does not depend on which other members share its population, but the
vmapped act and update calls may round differently for other population sizes
(docs/algorithms.md, "What a seed's results depend on").
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rlsweep.algos import dqn, reinforce
from rlsweep.algos.base import Step
from rlsweep.algos.common import all_finite, crossed, tree_select
from rlsweep.config import BaseConfig
from rlsweep.engine.population import (
    ChunkInfo,
    PopulationResult,
    check_members,
    member_key,
    padded_members,
    program_for,
)
from rlsweep.engine.programs import (
    DQNProgram,
    _keys,
    _masked_add,
    tree_select_members,
)
from rlsweep.engine.step import StepProgram, learn_population, step_keys
from rlsweep.envs.gym_host import GymEnvInfo, check_gym_env

ENV_SEED_HIGH = 2**31 - 1


def env_seed(seed: int) -> int:
    """The Gymnasium seed of member ``seed``'s environment (its first ``reset``)."""
    return int(_env_seeds(jnp.stack([member_key(int(seed))]))[0])


@jax.jit
def _env_seeds_jit(keys: jax.Array) -> jax.Array:
    def one(k):
        return jax.random.randint(jax.random.fold_in(_keys(k)[2], 0), (), 0, ENV_SEED_HIGH)

    return jax.vmap(one)(keys)


def _env_seeds(keys: jax.Array) -> np.ndarray:
    return np.asarray(_env_seeds_jit(keys), dtype=np.int64)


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


def build_host_program(cfg: BaseConfig, info: GymEnvInfo):
    """The fused engine's program object for ``cfg``, without a JAX environment.

    The host engine uses its ``static``, ``hyper``, ``greedy``, ``metric_names`` (and for
    DQN ``population_update``, for REINFORCE ``buckets``); it never calls ``chunk``.
    """
    return program_for(cfg, None, info.obs_dim, info.n_actions, info.time_limit)


@dataclass
class HostState:
    """Everything a host population carries between steps and chunks."""

    envs: list  # one gymnasium env per member
    agents: Any  # DQNState / ReinforceState, leaves [M, ...] (device)
    step_keys: jax.Array  # [M]
    obs: np.ndarray  # [M, obs_dim] float32, the current observation of each member
    episode: np.ndarray  # [M] int32, episodes finished
    total_steps: np.ndarray  # [M] int32
    ep_length: np.ndarray  # [M] int32
    ep_return: np.ndarray  # [M] float64
    diverged: np.ndarray  # [M] bool
    log_ret: np.ndarray  # [M, E] float32
    log_length: np.ndarray  # [M, E] int32
    log_end: np.ndarray  # [M, E] int32
    log_metrics: dict[str, np.ndarray]  # name -> [M, E] float32
    # DQN
    replay: Any = None
    loss_sum: np.ndarray | None = None
    loss_count: np.ndarray | None = None
    # REINFORCE
    snapshot: Any = None  # agents at the start of each member's episode (divergence)
    traj_obs: np.ndarray | None = None  # [M, T, obs_dim]
    traj_action: np.ndarray | None = None  # [M, T]
    traj_reward: np.ndarray | None = None  # [M, T]
    v_loss_sum: np.ndarray | None = None  # [M]
    # any other algorithm (the generic step contract)
    metric_sum: np.ndarray | None = None  # [M, K] this episode's learn metrics, summed
    metric_count: np.ndarray | None = None  # [M] updates in this episode
    # at an episode boundary, its reset deferred until a checkpoint is saved (``drain``)
    held: np.ndarray | None = None  # [M] bool
    draining: bool = False
    closed: bool = False
    steps: int = 0  # population steps taken (calls of the act function)

    def close(self) -> None:
        if not self.closed:
            for e in self.envs:
                e.close()
            self.closed = True


class HostPopulation:
    """Members sharing one set of compiled agent functions, stepped in Gymnasium from the
    host. ``configs[i]`` trains with seed ``seeds[i]``. Same interface as ``Population``."""

    def __init__(
        self, configs: Sequence[BaseConfig], seeds: Sequence[int], pad_to: int | None = None
    ):
        """``pad_to``: add frozen phantom members up to this many (as ``Population``), so
        that populations of varying size reuse the same compiled functions. Phantoms never
        step an environment (none is made for them) and are never reported."""
        check_members(configs, seeds)
        self.env_info = check_gym_env(configs[0].env, configs[0].algo)
        self.configs, self.seeds = list(configs), [int(s) for s in seeds]
        self.program = build_host_program(self.configs[0], self.env_info)
        self.algorithm = self.configs[0].algorithm
        self.is_dqn = isinstance(self.program, DQNProgram)
        self.generic = isinstance(self.program, StepProgram)
        self._step = (
            self._generic_step if self.generic else self._dqn_step if self.is_dqn else self._rf_step
        )
        self.max_steps = self.program.max_steps
        self.n_episodes = self.program.n_episodes
        self.padded_size, self.hp, self.keys = padded_members(self.program, configs, seeds, pad_to)
        self.env_seeds = [int(s) for s in _env_seeds(self.keys)][: self.size]
        self.buckets = policy_buckets(self.max_steps)
        self.compile_time_s = 0.0
        self._compiled: dict[Any, Any] = {}

    @property
    def size(self) -> int:
        return len(self.configs)

    # ---------------------------------------------------------------- compiled functions
    def _aot(self, name, fn, args) -> None:
        """Compile the jitted ``fn`` for ``args`` ahead of time, once per population; the
        seconds count as compile time, not training time. (The functions are shared by
        every population of the same shapes, so a second one finds them compiled.)"""
        if name not in self._compiled:
            t0 = time.perf_counter()
            fn.lower(*args).compile()
            self.compile_time_s += time.perf_counter() - t0
            self._compiled[name] = fn

    # ----------------------------------------------------------------------------- init
    def init(self) -> HostState:
        """Fresh members: parameters, replay buffers / trajectory buffers, environments."""
        import gymnasium

        m, e, d = self.padded_size, self.n_episodes, self.program.static.obs_dim
        t0 = time.perf_counter()
        # jit gives every output leaf its own buffer (dqn.init's target network is its
        # online network), so the compiled updates can donate them
        agents, member_step_keys = _init_fn(self.algorithm, self.program.static)(self.keys, self.hp)
        self.compile_time_s += time.perf_counter() - t0  # nearly all of it is compilation
        envs = [gymnasium.make(self.configs[0].env) for _ in range(self.size)]
        obs = np.zeros((m, d), np.float32)
        for i, env in enumerate(envs):
            o, _ = env.reset(seed=self.env_seeds[i])
            obs[i] = _flat(o)
        names = self.program.metric_names
        state = HostState(
            envs=envs,
            agents=agents,
            step_keys=member_step_keys,
            obs=obs,
            episode=np.zeros(m, np.int32),
            total_steps=np.zeros(m, np.int32),
            ep_length=np.zeros(m, np.int32),
            ep_return=np.zeros(m, np.float64),
            diverged=np.arange(m) >= self.size,  # phantoms are frozen from the start
            log_ret=np.zeros((m, e), np.float32),
            log_length=np.zeros((m, e), np.int32),
            log_end=np.zeros((m, e), np.int32),
            log_metrics={k: np.zeros((m, e), np.float32) for k in names},
            held=np.zeros(m, bool),
        )
        if self.generic:
            state.metric_sum = np.zeros((m, len(names)), np.float64)
            state.metric_count = np.zeros(m, np.int64)
        elif self.is_dqn:
            empty = dqn.replay_init(self.program.static)
            state.replay = jax.tree.map(lambda x: jnp.zeros((m,) + x.shape, x.dtype), empty)
            state.loss_sum = np.zeros(m, np.float64)
            state.loss_count = np.zeros(m, np.int64)
        else:
            t = self.max_steps
            if self.program.static.baseline:
                state.snapshot = jax.tree.map(jnp.copy, agents)
            state.traj_obs = np.zeros((m, t, d), np.float32)
            state.traj_action = np.zeros((m, t), np.int32)
            state.traj_reward = np.zeros((m, t), np.float32)
            state.v_loss_sum = np.zeros(m, np.float64)
        return state

    def compile(self, state: HostState) -> float:
        """Compile the per-step functions ahead of time; returns the seconds so far."""
        m = self.padded_size
        valid = np.zeros(m, bool)
        zeros_f = np.zeros(m, np.float32)
        static = self.program.static
        if self.generic:
            act, learn = _step_functions(self.algorithm, static)
            act_args = (state.agents, state.obs, state.step_keys, state.total_steps, self.hp)
            self._aot("act", act, act_args)
            _, k_learn = jax.eval_shape(act, *act_args)
            learn_args = (
                state.agents, state.obs, np.zeros(m, np.int32), zeros_f, state.obs, zeros_f,
                zeros_f, valid, k_learn, self.hp,
            )  # fmt: skip
            self._aot("learn", learn, learn_args)
        elif self.is_dqn:
            act, update = _dqn_functions(static)
            act_args = (
                _dqn_acting(state.agents),
                state.obs,
                state.step_keys,
                state.total_steps,
                self.hp,
            )
            self._aot("act", act, act_args)
            _, k_sample = jax.eval_shape(act, *act_args)
            update_args = (
                state.agents, state.replay, state.obs, np.zeros(m, np.int32), zeros_f,
                state.obs, zeros_f, valid, k_sample, state.total_steps, self.hp,
            )  # fmt: skip
            self._aot("update", update, update_args)
        else:
            act, td0, _ = _rf_functions(static)
            act_args = (_rf_acting(state.agents), state.obs, state.step_keys, state.total_steps)
            self._aot("act", act, act_args)
            if static.baseline:
                vstate = _rf_value(state.agents)
                td0_args = (vstate, state.obs, zeros_f, state.obs, zeros_f, valid, self.hp)
                self._aot("td0", td0, td0_args)
        return self.compile_time_s

    def _policy_update(self, n: int, args):
        """The masked policy update on trajectories padded to ``n`` steps (compiled once per
        bucket, on first use; that time counts as compile time)."""
        policy = _rf_functions(self.program.static)[2]
        self._aot(("policy", n), policy, args)
        return policy(*args)

    # ------------------------------------------------------------------------- stepping
    def _unfinished(self, state: HostState) -> np.ndarray:
        return (state.episode < self.n_episodes) & ~state.diverged

    def _active(self, state: HostState) -> np.ndarray:
        return self._unfinished(state) & ~state.held

    def _reset(self, state: HostState, i: int) -> None:
        if state.draining:  # wait at the episode boundary until the checkpoint is saved
            state.held[i] = True
            return
        o, _ = state.envs[i].reset()
        state.obs[i] = _flat(o)

    def drain(self, state: HostState) -> None:
        """Step until every member is at an episode boundary: the members that end an
        episode wait, unreset, for the others. Nothing a member computes changes."""
        state.draining = True
        try:
            while self._active(state).any():
                self._step(state)
        finally:
            state.draining = False

    def release(self, state: HostState) -> None:
        """Reset the members that waited at their episode boundary; they go on."""
        for i in np.flatnonzero(state.held):
            state.held[i] = False
            self._reset(state, i)

    def _step_envs(self, state: HostState, actions: np.ndarray, active: np.ndarray):
        """Step every active member's environment once. Returns next_obs (the TRUE next
        observation), reward, terminated, end-of-episode (float32/bool arrays [M])."""
        m = self.padded_size
        start = self.env_info.action_start
        next_obs = state.obs.copy()
        reward = np.zeros(m, np.float32)
        terminated = np.zeros(m, np.float32)
        ended = np.zeros(m, bool)
        for i in np.flatnonzero(active):
            o, r, term, trunc, _ = state.envs[i].step(int(actions[i]) + start)
            next_obs[i] = _flat(o)
            reward[i] = r
            terminated[i] = float(bool(term))
            length = state.ep_length[i] + 1
            ended[i] = bool(term) or bool(trunc) or length >= self.max_steps
        return next_obs, reward, terminated, ended

    def _dqn_step(self, state: HostState) -> None:
        act, update = _dqn_functions(self.program.static)
        active = self._active(state)
        actions_dev, k_sample = act(
            _dqn_acting(state.agents), state.obs, state.step_keys, state.total_steps, self.hp
        )
        actions = np.asarray(actions_dev)
        next_obs, reward, terminated, ended = self._step_envs(state, actions, active)
        state.agents, state.replay, out = update(
            state.agents, state.replay, state.obs, actions_dev, reward, next_obs, terminated,
            active, k_sample, state.total_steps, self.hp,
        )  # fmt: skip
        loss, applied, do_update, epsilon = jax.device_get(out)
        state.steps += 1
        state.diverged |= do_update & ~applied
        state.loss_sum += np.where(applied, loss, 0.0)
        state.loss_count += applied
        state.total_steps += active
        state.ep_length += active
        state.ep_return += np.where(active, reward, 0.0)
        state.obs = next_obs
        for i in np.flatnonzero(active & ended):
            e = state.episode[i]
            self._log(state, i, e)
            state.log_metrics["losses/td_loss"][i, e] = state.loss_sum[i] / max(
                state.loss_count[i], 1
            )
            state.log_metrics["charts/epsilon"][i, e] = epsilon[i]
            state.episode[i] += 1
            state.ep_length[i] = 0
            state.ep_return[i] = 0.0
            state.loss_sum[i] = 0.0
            state.loss_count[i] = 0
            if state.episode[i] < self.n_episodes:
                self._reset(state, i)

    def _generic_step(self, state: HostState) -> None:
        """One step of every active member of a generic algorithm: act, step the
        environments, observe and (where due) learn; the fused ``StepProgram``'s cycle."""
        act, learn = _step_functions(self.algorithm, self.program.static)
        active = self._active(state)
        actions_dev, k_learn = act(
            state.agents, state.obs, state.step_keys, state.total_steps, self.hp
        )
        actions = np.asarray(actions_dev)
        next_obs, reward, terminated, ended = self._step_envs(state, actions, active)
        state.agents, values, learned, bad = learn(
            state.agents, state.obs, actions_dev, reward, next_obs, terminated,
            ended.astype(np.float32), active, k_learn, self.hp,
        )  # fmt: skip
        values, learned, bad = (np.asarray(x) for x in jax.device_get((values, learned, bad)))
        state.steps += 1
        state.diverged |= bad
        stepped = active & ~bad  # a member whose update diverged is frozen as it was
        state.metric_sum += np.where(learned[:, None], values, 0.0)
        state.metric_count += learned
        state.total_steps += stepped
        state.ep_length += stepped
        state.ep_return += np.where(stepped, reward, 0.0)
        state.obs = np.where(stepped[:, None], next_obs, state.obs)
        for i in np.flatnonzero(stepped & ended):
            e = state.episode[i]
            self._log(state, i, e)
            n = state.metric_count[i]
            for k, name in enumerate(self.program.metric_names):
                state.log_metrics[name][i, e] = state.metric_sum[i, k] / n if n else np.nan
            state.episode[i] += 1
            state.ep_length[i] = 0
            state.ep_return[i] = 0.0
            state.metric_sum[i] = 0.0
            state.metric_count[i] = 0
            if state.episode[i] < self.n_episodes:
                self._reset(state, i)

    def _rf_step(self, state: HostState) -> None:
        static = self.program.static
        active = self._active(state)
        actions = np.asarray(
            _rf_functions(static)[0](
                _rf_acting(state.agents), state.obs, state.step_keys, state.total_steps
            )
        )
        next_obs, reward, terminated, ended = self._step_envs(state, actions, active)
        idx = np.flatnonzero(active)
        t = state.ep_length[idx]
        state.traj_obs[idx, t] = state.obs[idx]
        state.traj_action[idx, t] = actions[idx]
        state.traj_reward[idx, t] = reward[idx]
        if static.baseline:  # TD(0) on this single transition, after every step
            stop = ended.astype(np.float32) if static.zero_at_truncation else terminated
            vstate, v_loss = _rf_functions(static)[1](
                _rf_value(state.agents), state.obs, reward, next_obs, stop, active, self.hp
            )
            state.agents = state.agents.replace(
                value_params=vstate.value_params, value_opt=vstate.value_opt
            )
            state.v_loss_sum += np.asarray(v_loss)
        state.steps += 1
        state.total_steps += active
        state.ep_length += active
        state.ep_return += np.where(active, reward, 0.0)
        state.obs = next_obs
        finished = active & ended
        if finished.any():
            self._rf_finish(state, finished)

    def _rf_finish(self, state: HostState, finished: np.ndarray) -> None:
        """The policy updates of the members whose episode ended on this step: one masked
        update per trajectory bucket, each member padded to its own episode's bucket."""
        buckets = np.asarray(self.buckets)
        own = buckets[np.searchsorted(buckets, state.ep_length)]
        for n in np.unique(own[finished]):
            self._rf_update(state, finished & (own == n), int(n))

    def _rf_update(self, state: HostState, finished: np.ndarray, n: int) -> None:
        mask = (np.arange(n)[None, :] < state.ep_length[:, None]) & finished[:, None]
        mask = mask.astype(np.float32)
        reward = state.traj_reward[:, :n] * mask
        args = (
            state.agents, state.snapshot, state.traj_obs[:, :n], state.traj_action[:, :n], reward,
            mask, finished, state.v_loss_sum.astype(np.float32), self.hp,
        )  # fmt: skip
        state.agents, state.snapshot, p_loss, diag, ok = self._policy_update(n, args)
        p_loss, ok = np.asarray(p_loss), np.asarray(ok)
        diag = {k: np.asarray(v) for k, v in diag.items()}
        for i in np.flatnonzero(finished):
            if ok[i]:
                e = state.episode[i]
                self._log(state, i, e)
                state.log_metrics["losses/policy_loss"][i, e] = p_loss[i]
                for k, v in diag.items():
                    state.log_metrics[k][i, e] = v[i]
                if "losses/value_loss" in state.log_metrics:
                    state.log_metrics["losses/value_loss"][i, e] = state.v_loss_sum[i] / max(
                        state.ep_length[i], 1
                    )
                state.episode[i] += 1
            else:  # diverged: the episode is not logged, the member is frozen
                state.diverged[i] = True
            state.ep_length[i] = 0
            state.ep_return[i] = 0.0
            state.v_loss_sum[i] = 0.0
            if ok[i] and state.episode[i] < self.n_episodes:
                self._reset(state, i)

    def _log(self, state: HostState, i: int, e: int) -> None:
        state.log_ret[i, e] = state.ep_return[i]
        state.log_length[i, e] = state.ep_length[i]
        state.log_end[i, e] = state.total_steps[i]

    def advance(self, state: HostState, budget: int | None, seconds: float) -> None:
        """One chunk: until ``budget`` population steps (if given) or ``seconds`` have
        passed, or no member is left active. Chunk boundaries never change results."""
        t0 = time.perf_counter()
        n = 0
        while self._active(state).any():
            self._step(state)
            n += 1
            if budget is not None:
                if n >= budget:
                    break
            elif time.perf_counter() - t0 >= seconds:
                break

    # ------------------------------------------------------------------------------ run
    def view(self, state: HostState, elapsed: float) -> ChunkInfo:
        n = self.size  # phantom members are never reported
        return ChunkInfo(
            state.episode[:n].copy(),
            state.total_steps[:n].copy(),
            state.log_ret[:n].copy(),
            state.log_length[:n].copy(),
            state.log_end[:n].copy(),
            {k: v[:n].copy() for k, v in state.log_metrics.items()},
            state.diverged[:n].copy(),
            elapsed,
        )

    def run(
        self,
        *,
        on_chunk: Callable[[ChunkInfo], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
        chunk_seconds: float = 1.0,
        initial_budget: int | None = None,
        carry: HostState | None = None,
        checkpoint: Callable[[HostState, dict], None] | None = None,
        checkpoint_every: float = 60.0,
        resume: dict | None = None,
    ) -> PopulationResult:
        """Train until every member has spent its episode budget (or ``should_stop``).

        Chunks last about ``chunk_seconds``; ``initial_budget`` (environment steps of the
        population) sets the length of the first one. ``on_chunk`` sees a ``ChunkInfo``
        after each chunk, as with ``Population.run``. ``checkpoint(state, loop)`` is called
        every ``checkpoint_every`` seconds and at a stop, with every member drained to an
        episode boundary (``state_dict``); ``resume`` is such a ``loop`` dict with the
        restored ``carry`` in it (``load_state_dict``).
        """
        loop = dict(resume or {})
        if resume is not None:
            carry = loop.pop("carry")
        state = carry if carry is not None else self.init()
        self.compile(state)
        elapsed, chunks, complete = (
            float(loop.get("elapsed", 0.0)),
            int(loop.get("chunks", 0)),
            False,
        )
        budget = initial_budget
        last_save = time.perf_counter()

        def timed(fn, *args) -> None:
            nonlocal elapsed
            t0, c0 = time.perf_counter(), self.compile_time_s
            fn(*args)
            # first-use compilation of a policy-update bucket is not training time
            elapsed += time.perf_counter() - t0 - (self.compile_time_s - c0)

        try:
            while True:
                timed(self.advance, state, budget, chunk_seconds)
                chunks += 1
                if on_chunk is not None:
                    on_chunk(self.view(state, elapsed))
                if not self._active(state).any():
                    complete = True
                    break
                stop = should_stop is not None and should_stop()
                due = stop or time.perf_counter() - last_save >= checkpoint_every
                if checkpoint is not None and due:
                    timed(self.drain, state)
                    if not self._unfinished(state).any():  # the drain finished them all
                        complete = True
                        break
                    checkpoint(state, {"elapsed": elapsed, "chunks": chunks})
                    self.release(state)
                    last_save = time.perf_counter()
                if stop:
                    break
                budget = None
        finally:
            if complete:
                state.close()
        return self.result(state, elapsed, complete, chunks)

    # ----------------------------------------------------------------------- checkpoints
    _ARRAYS = (
        "obs", "episode", "total_steps", "ep_length", "ep_return", "diverged", "log_ret",
        "log_length", "log_end", "loss_sum", "loss_count", "traj_obs", "traj_action",
        "traj_reward", "v_loss_sum", "metric_sum", "metric_count",
    )  # fmt: skip

    def _saved_parts(self, state: HostState):
        """What a checkpoint holds of ``state``, as one pytree: the agents and keys, the
        replay or trajectory buffers, the counters and the episode log."""
        arrays = {k: getattr(state, k) for k in self._ARRAYS if getattr(state, k) is not None}
        return (state.agents, state.step_keys, state.replay, state.snapshot, arrays,
                state.log_metrics)  # fmt: skip

    def state_dict(self, state: HostState) -> dict:
        """A drained population (``drain``) as plain arrays, with each environment's random
        generator state (``engine.checkpoint``)."""
        from rlsweep.engine.checkpoint import leaves_dict

        if self._active(state).any():
            raise RuntimeError("a host population is saved only when drained")
        return {
            "state": leaves_dict(self._saved_parts(state)),
            "env_rng": json.dumps([_rng_state(e) for e in state.envs]),
            "steps": state.steps,
        }

    def load_state_dict(self, saved: dict) -> HostState:
        """Fresh environments and the saved state: every unfinished member's environment
        gets its saved generator back and is reset, as the uninterrupted run resets it."""
        from rlsweep.engine.checkpoint import CheckpointError, tree_from

        state = self.init()
        parts = tree_from(self._saved_parts(state), saved["state"], "checkpoint")
        agents, keys, replay, snapshot, arrays, metrics = parts
        state.agents, state.step_keys = jax.tree.map(jnp.asarray, (agents, keys))
        state.replay, state.snapshot = jax.tree.map(jnp.asarray, (replay, snapshot))
        for k, x in arrays.items():
            setattr(state, k, x.copy())
        state.log_metrics = {k: x.copy() for k, x in metrics.items()}
        rng = json.loads(saved["env_rng"])
        if len(rng) != len(state.envs):
            raise CheckpointError("checkpoint: another number of environments")
        for env, r in zip(state.envs, rng):
            _set_rng_state(env, r)
        state.steps = int(saved["steps"])
        state.held = self._unfinished(state)
        state.held[self.size :] = False
        self.release(state)
        return state

    def result(
        self, state: HostState, elapsed: float, complete: bool, chunks: int
    ) -> PopulationResult:
        info = self.view(state, elapsed)
        agents = state.agents
        params = jax.device_get(self.algorithm.policy_params(agents))
        params = jax.tree.map(lambda x: np.asarray(x)[: self.size], params)
        return PopulationResult.from_info(
            info,
            self.configs,
            self.seeds,
            params,
            compile_time_s=self.compile_time_s,
            complete=complete,
            chunks=chunks,
            extra={
                "backend": "host",
                "env_seeds": list(self.env_seeds),
                "max_steps": self.max_steps,
                "population_steps": state.steps,
            },
        )

    def greedy_fn(self):
        """``(params [M,...], obs [M, N, obs_dim]) -> actions [M, N]``, jitted.

        The actions are the environment's (``Discrete(n, start)``: index + start), so the
        function can drive ``rlsweep.envs.gym_eval.evaluate_gymnasium`` directly."""
        greedy = jax.vmap(self.program.greedy(self.program.static))
        hp = jax.tree.map(lambda x: x[: self.size], self.hp)
        start = self.env_info.action_start
        return jax.jit(lambda params, obs: greedy(params, obs, hp) + start)


# ------------------------------------------------------------------------------------------
# The compiled per-step functions, built once per static shape (so populations of the same
# shapes share their compilations). Each is vmapped over the members.
# ------------------------------------------------------------------------------------------


@functools.cache
def _init_fn(algorithm, static):
    """Members' initial agents and step keys, from their member keys (as the fused
    engine's ``init``: ``_keys`` gives the parameter and step streams)."""

    def init_all(keys, hp):
        def one(k, h):
            k_params, k_step, _ = _keys(k)
            return algorithm.init(static, k_params, h), k_step

        return jax.vmap(one)(keys, hp)

    return jax.jit(init_all)


@functools.cache
def _step_functions(algorithm, static):
    """(act, learn) of a generic algorithm: the fused ``StepProgram``'s act, and its
    observe and population learn, with the same keys."""

    def act_all(agents, obs, member_step_keys, total_steps, hp):
        def one(agent, o, sk, t, h):
            k_act, _k_env, k_learn = step_keys(sk, t)
            return algorithm.act(static, agent, o, k_act, h), k_learn

        return jax.vmap(one)(agents, obs, member_step_keys, total_steps, hp)

    def learn_all(agents, obs, action, reward, next_obs, terminated, done, valid, k_learn, hp):
        step = Step(obs, action, reward, next_obs, terminated, done)
        observed = jax.vmap(lambda a, s, h: algorithm.observe(static, a, s, h))(agents, step, hp)
        agents = jax.vmap(tree_select)(valid, observed, agents)
        due = valid & jax.vmap(lambda a, h: algorithm.learn_due(static, a, h))(agents, hp)
        return learn_population(algorithm, static, agents, k_learn, hp, due)

    return jax.jit(act_all), jax.jit(learn_all, donate_argnums=(0,))


@functools.cache
def _dqn_functions(static: dqn.DQNStatic):
    """(act, update) for DQN: ``dqn.act`` and the fused engine's population update."""
    program = DQNProgram(None, static, 0, 0)  # for population_update, which needs static

    def act_all(agents, obs, step_keys, total_steps, hp):
        def one(agent, o, sk, t, h):
            # the fused engine's split of the step key: action, (environment), minibatch
            k_act, _k_env, k_sample = jax.random.split(jax.random.fold_in(sk, t), 3)
            return dqn.act(static, agent, o, k_act, h), k_sample

        return jax.vmap(one)(agents, obs, step_keys, total_steps, hp)

    def update_all(
        agents, replay, obs, action, reward, next_obs, terminated, valid, k_sample,
        total_steps, hp,
    ):  # fmt: skip
        # as DQNProgram.member_act: store (masked), decide, sample; then the update
        t = dqn.Transition(obs, action, reward, next_obs, terminated)
        replay = jax.vmap(_masked_add)(replay, t, valid)
        do_update = (
            valid
            & (replay.size >= static.batch_size)
            & crossed(total_steps, total_steps + 1, hp.train_freq)
        )
        batch = jax.vmap(lambda r, k: dqn.replay_sample(r, k, static.batch_size))(replay, k_sample)
        agents, loss, applied = program.population_update(agents, batch, hp, do_update)
        return agents, replay, (loss, applied, do_update, agents.epsilon)

    return jax.jit(act_all), jax.jit(update_all, donate_argnums=(0, 1))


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


def _dqn_acting(agents: dqn.DQNState) -> dqn.DQNState:
    """What ``dqn.act`` reads (online parameters, epsilon): fewer arrays to pass per step."""
    return agents.replace(target_params=None, opt_state=None)


def _rf_acting(agents: reinforce.ReinforceState) -> reinforce.ReinforceState:
    """What ``reinforce.act`` reads: the policy parameters."""
    return agents.replace(policy_opt=None, value_params=None, value_opt=None)


def _rf_value(agents: reinforce.ReinforceState) -> reinforce.ReinforceState:
    """What ``reinforce.td0_update`` reads and writes: the value network and its Adam."""
    return agents.replace(policy_params=None, policy_opt=None)


def _rng_state(env) -> dict | None:
    """The state of an environment's ``np_random`` (JSON-able; None: it has none)."""
    g = getattr(env.unwrapped, "_np_random", None)
    return None if g is None else g.bit_generator.state


def _set_rng_state(env, state: dict | None) -> None:
    if state is not None:
        env.unwrapped.np_random.bit_generator.state = state


def _flat(obs) -> np.ndarray:
    return np.asarray(obs, dtype=np.float32).reshape(-1)
