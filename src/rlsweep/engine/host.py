"""Host engine: any Gymnasium environment, stepped from Python around the same agent code.

``HostPopulation(configs, seeds)`` has the public interface of
``rlsweep.engine.population.Population`` (``run``, ``greedy_fn``, ``configs``, ``seeds``,
``size``, ``compile_time_s``, ``program``) and returns the same ``PopulationResult``, for
environments without a JAX port (any registered Gymnasium environment with a ``Box``
observation space, flattened for the agents, and a ``Discrete`` or bounded ``Box`` action
space, see ``rlsweep.envs.gym_host``). A continuous action is clipped to the box before
the environment steps, as the fused engine's JAX environments clip theirs; the agent
keeps the action it drew.

The members (configuration x seed) step together: one ``gymnasium.make`` environment per
member (per lane), all stepped in one Python loop. This module knows no algorithm: it
steps the environments, keeps the episode counters, the log, resets and checkpoints, and
runs the fused ``StepProgram``'s cycle over the algorithm's lanes (``num_envs``
environments per member), with the same keys, in one compiled call per step (observe,
then act on the next observations) and a second only where a member is due to learn
(``engine.host_step.host_functions``). The agents are the fused engine's own functions: there
is no second implementation of them.

Checkpoints (``run(checkpoint=...)``): Gymnasium environments cannot be saved in general,
so each lane keeps how its current episode began and the actions since, and a resume
replays them (``HostPopulation``'s docstring).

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
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from rlsweep.config import BaseConfig
from rlsweep.engine.checkpoint import CheckpointError, leaves_dict, tree_from
from rlsweep.engine.cpu.threefry import batched_on_cpu, unrolled_threefry
from rlsweep.engine.host_step import host_functions
from rlsweep.engine.loop import run_chunks
from rlsweep.engine.population import (
    ChunkInfo,
    PopulationResult,
    check_members,
    init_members,
    padded_members,
    program_for,
)
from rlsweep.engine.programs import _keys
from rlsweep.envs.gym_host import GymEnvInfo, check_gym_env
from rlsweep.progress import compiling, n_members

ENV_SEED_HIGH = 2**31 - 1


@functools.partial(jax.jit, static_argnums=1)
def _env_seeds_jit(keys: jax.Array, lanes: int) -> jax.Array:
    def one(k, lane):
        return jax.random.randint(jax.random.fold_in(_keys(k)[2], lane), (), 0, ENV_SEED_HIGH)

    lane = jnp.arange(lanes, dtype=jnp.int32)
    return jax.vmap(lambda k: jax.vmap(lambda n: one(k, n))(lane))(keys)


def _env_seeds(keys: jax.Array, lanes: int = 1) -> np.ndarray:
    """``[M, lanes]``: lane ``l``'s seed from ``fold_in(reset_key, l)``, the key of the
    fused engine's ``l``-th reset (lane ``l`` starts episode ``l`` there too)."""
    return np.asarray(_env_seeds_jit(keys, lanes), dtype=np.int64)


def build_host_program(cfg: BaseConfig, info: GymEnvInfo):
    """The algorithm's generic step program for ``cfg``, without a JAX environment. The
    host engine uses its ``static``, ``hyper``, ``greedy``, lanes and metric names; never
    ``chunk``."""
    return program_for(cfg, None, info)


@dataclass
class HostState:
    """Everything a host population carries between steps and chunks."""

    envs: list  # one gymnasium env per lane, member by member
    agents: Any  # the algorithm's agent state, leaves [M, ...] (device)
    step_keys: jax.Array  # [M]
    obs: np.ndarray  # [M, E, obs_dim] float32, the current observation of each lane
    episode: np.ndarray  # [M] int32, episodes finished
    total_steps: np.ndarray  # [M] int32
    ep_length: np.ndarray  # [M, E] int32
    ep_return: np.ndarray  # [M, E] float64
    diverged: np.ndarray  # [M] bool
    log_ret: np.ndarray  # [M, E] float32
    log_length: np.ndarray  # [M, E] int32
    log_end: np.ndarray  # [M, E] int32
    log_metrics: dict[str, np.ndarray]  # name -> [M, E] float32
    # the learn metrics' sums and counts over each member's current episode, by name;
    # saved in checkpoints with the rest
    own: dict = field(default_factory=dict)
    # per environment, how its episode began and the actions since
    replay: list = field(default_factory=list)
    # the actions the last call chose for the next step, and their learn keys (None: act
    # first, as at the start and after a resume)
    pending: Any = None
    # steps in a row on which a member learned (``_step``: two or more, and the next step
    # is likely to learn too, as DQN's every step, so it takes ``cycle``)
    learn_streak: int = 0
    closed: bool = False
    steps: int = 0  # population steps taken (calls of the act function)

    def close(self) -> None:
        if not self.closed:
            for e in self.envs:
                e.close()
            self.closed = True


class HostPopulation:
    """Members sharing one set of compiled agent functions, stepped in Gymnasium from the
    host. ``configs[i]`` trains with seed ``seeds[i]``. Same interface as ``Population``.

    Each member steps ``E = algorithm.num_envs(cfg)`` Gymnasium environments (one where
    the algorithm says None), and every population step is ``engine.step.StepProgram``'s:
    act on the ``[M, E]`` observations, step each lane, observe the ``Step`` and learn
    where due, with the same keys (``engine.host_step.host_functions``). As in the fused
    program, every lane resets on its own, a member's lanes fill its one episode log in
    the order they end (lanes in index order within a step), ``total_steps`` counts the
    steps of every lane, and lane ``l`` is seeded from ``fold_in(reset_key, l)``.

    Checkpoints are taken where the members stand, between any two steps. Each lane keeps
    how its current episode began (the seed of its first reset, or its generator's state
    before a later one) and the actions taken since; a resume resets a fresh environment
    the same way and replays the actions, then checks that it arrives at the saved
    observation. That is exact for an environment whose dynamics draw only on its
    ``np_random``; one that does not is refused with a one-line ``CheckpointError``.
    """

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
        self.max_steps = self.program.max_steps
        self.n_episodes = self.configs[0].episodes
        self.padded_size, self.hp, self.keys = padded_members(self.program, configs, seeds, pad_to)
        self.lanes, self.n_lanes = self.program.lanes, self.program.n_lanes
        self.lane_seeds = _env_seeds(self.keys, self.n_lanes)[: self.size].tolist()
        # a member's environment seed; with lanes, every lane's
        one = [lane[0] for lane in self.lane_seeds]
        self.env_seeds = self.lane_seeds if self.lanes is not None else one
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
            what = f"the {self.algorithm.name} host step ({n_members(self.padded_size)})"
            # Threefry lowered as the fused programs lower it (engine.cpu.threefry)
            with compiling(what), unrolled_threefry():
                fn.lower(*args).compile()
            self.compile_time_s += time.perf_counter() - t0
            self._compiled[name] = fn

    def _functions(self):
        return host_functions(self.algorithm, self.program.static, self.lanes)

    # ----------------------------------------------------------------------------- init
    def init(self) -> HostState:
        """Fresh members: parameters, step keys, zero counters, an empty log, and ``E``
        environments each, reset with their seeds."""

        m, n, d, e = self.padded_size, self.n_episodes, self.program.static.obs_dim, self.n_lanes
        t0 = time.perf_counter()
        # jit gives every output leaf its own buffer (an agent's init may return one array
        # twice, as DQN's target network is its online network), so updates can donate them
        what = f"{self.algorithm.name}'s init ({n_members(m)})"
        with compiling(what), unrolled_threefry():  # compiled at its first call
            agents, member_step_keys = _init_fn(self.algorithm, self.program.static)(
                self.keys, self.hp
            )
        self.compile_time_s += time.perf_counter() - t0  # nearly all of it is compilation
        k = len(self.program.learn_names)
        state = HostState(
            envs=[gymnasium.make(self.configs[0].env) for _ in range(self.size * e)],
            agents=agents,
            step_keys=member_step_keys,
            obs=np.zeros((m, e, d), np.float32),
            episode=np.zeros(m, np.int32),
            total_steps=np.zeros(m, np.int32),
            ep_length=np.zeros((m, e), np.int32),
            ep_return=np.zeros((m, e), np.float64),
            diverged=np.arange(m) >= self.size,  # phantoms are frozen from the start
            log_ret=np.zeros((m, n), np.float32),
            log_length=np.zeros((m, n), np.int32),
            log_end=np.zeros((m, n), np.int32),
            log_metrics={name: np.zeros((m, n), np.float32) for name in self.program.metric_names},
            own={"metric_sum": np.zeros((m, k), np.float64), "metric_count": np.zeros(m, np.int64)},
            replay=[],
        )
        for j, env in enumerate(state.envs):
            seed = self.lane_seeds[j // e][j % e]
            o, _ = env.reset(seed=seed)
            state.obs[j // e, j % e] = _flat(o)
            state.replay.append({"seed": seed, "actions": []})
        return state

    def compile(self, state: HostState) -> float:
        m, e = self.padded_size, self.n_lanes
        act, observe_act, learn_act, _ = self._functions()
        act_args = (state.agents, state.obs, state.step_keys, state.total_steps, self.hp)
        self._aot("act", act, act_args)
        actions, k_learn = jax.eval_shape(act, *act_args)
        zeros = np.zeros((m, e), np.float32)
        packed = self._packed(state, state.obs, zeros, zeros, zeros, np.zeros(m, bool))
        rest = (state.total_steps, state.step_keys, self.hp)
        self._aot("observe_act", observe_act, (state.agents, packed, actions, *rest))
        learn_args = (state.agents, np.zeros(m, bool), k_learn, packed, *rest)
        self._aot("learn_act", learn_act, learn_args)
        return self.compile_time_s

    @staticmethod
    def _packed(state, next_obs, reward, terminated, done, valid, act_obs=None):
        """A step as ``engine.host_step.host_functions`` takes it: one float32 array ``[M, E,
        3D + 4]`` (observation, next observation, the one to act on, reward, terminated,
        done, valid)."""
        act_obs = next_obs if act_obs is None else act_obs
        d = state.obs.shape[-1]
        out = np.empty(state.obs.shape[:-1] + (3 * d + 4,), np.float32)
        for j, x in enumerate((state.obs, next_obs, act_obs)):
            out[..., j * d : (j + 1) * d] = x
        for j, x in enumerate((reward, terminated, done, valid[:, None])):
            out[..., 3 * d + j] = x
        return out

    def _reset_lane(self, state: HostState, i: int, lane: int, obs: np.ndarray) -> None:
        k = i * self.n_lanes + lane
        env = state.envs[k]
        state.replay[k] = {"rng": _rng_state(env), "actions": []}
        o, _ = env.reset()
        obs[i, lane] = _flat(o)

    def _step(self, state: HostState) -> None:
        """One step of every active member: step its lanes with the actions chosen last and
        reset the lanes whose episode ended; observe and act on the next observations, and
        where a member is due, learn and act again (``engine.host_step.host_functions``); then
        ``StepProgram._finish``'s bookkeeping."""
        act, observe_act, learn_act, cycle = self._functions()
        active = self._active(state)
        e, n, k = self.n_lanes, self.n_episodes, len(self.program.learn_names)
        if state.pending is None:
            acts, k_learn = act(
                state.agents, state.obs, state.step_keys, state.total_steps, self.hp
            )
            state.pending = acts, np.asarray(acts), k_learn
        actions_dev, actions, k_learn = state.pending
        next_obs, reward, terminated, done = self._step_envs(state, actions, active)
        # a member resets the lanes that ended while its episode budget lasts (one whose
        # update diverges on this step is frozen, so what its lanes hold no longer matters)
        act_obs, ending = next_obs, active & done.any(axis=1)
        if ending.any():
            act_obs = next_obs.copy()
            for i in np.flatnonzero(ending):
                if state.episode[i] + done[i].sum() < n:
                    for lane in np.flatnonzero(done[i]):
                        self._reset_lane(state, i, lane, act_obs)
        packed = self._packed(state, next_obs, reward, terminated, done, active, act_obs)
        rest = (state.total_steps, state.step_keys, self.hp)
        full = state.learn_streak >= 2  # whether ``info`` is ``learn_act``'s
        if full:  # likely due again (DQN learns every step): one call
            cycle_args = (state.agents, packed, actions_dev, *rest, k_learn)
            self._aot("cycle", cycle, cycle_args)  # compiled at its first use
            state.agents, info, actions_dev, k_next = cycle(*cycle_args)
        else:
            state.agents, info, actions_dev, k_next = observe_act(
                state.agents, packed, actions_dev, *rest
            )
            due = np.asarray(info)[:, -1] > 0
            if due.any():
                full = True
                state.agents, info, actions_dev, k_next = learn_act(
                    state.agents, due, k_learn, packed, *rest
                )
        info = np.asarray(info)
        if full:
            values, at_end = info[:, :k], info[:, k:-2]
            learned, bad = info[:, -2] > 0, info[:, -1] > 0
        else:
            values, at_end = np.zeros((len(info), k), np.float32), info[:, :-1]
            learned = bad = np.zeros(len(info), bool)
        state.learn_streak = state.learn_streak + 1 if (learned | bad).any() else 0
        state.pending = actions_dev, np.asarray(actions_dev), k_next
        state.steps += 1
        state.diverged |= bad
        stepped = active & ~bad  # a member whose update diverged is frozen as it was
        own = state.own
        if learned.any():
            own["metric_sum"] += np.where(learned[:, None], values, 0.0)
            own["metric_count"] += learned
        state.total_steps += stepped * e
        state.ep_length += stepped[:, None]
        state.ep_return += np.where(stepped[:, None], reward, 0.0)
        state.obs = np.where(stepped[:, None, None], act_obs, state.obs)
        for i in np.flatnonzero(stepped & done.any(axis=1)):
            c = own["metric_count"][i]
            mean = own["metric_sum"][i] / c if c else np.full(k, np.nan)
            mean = np.concatenate([mean, at_end[i]])
            ended = False
            for lane in np.flatnonzero(done[i]):
                ep = state.episode[i]
                if ep < n:
                    state.log_ret[i, ep] = state.ep_return[i, lane]
                    state.log_length[i, ep] = state.ep_length[i, lane]
                    state.log_end[i, ep] = state.total_steps[i]
                    for name, x in zip(self.program.metric_names, mean):
                        state.log_metrics[name][i, ep] = x
                    state.episode[i] += 1
                    ended = True
                state.ep_length[i, lane], state.ep_return[i, lane] = 0, 0.0
            if ended:
                own["metric_sum"][i], own["metric_count"][i] = 0.0, 0

    def state_dict(self, state: HostState) -> dict:
        """The population where it stands, with each lane's episode start and actions."""
        return {
            "state": leaves_dict(self._saved_parts(state)),
            "env_replay": json.dumps(state.replay),
            "steps": state.steps,
        }

    def load_state_dict(self, saved: dict) -> HostState:
        """Fresh environments and the saved state; each unfinished member's lanes reset as
        their episodes began and replay the actions taken since (class docstring)."""
        if "env_replay" not in saved:  # "env_rng": an older host checkpoint's format
            what = "an earlier rlsweep's" if "env_rng" in saved else "not a"
            raise CheckpointError(
                f"checkpoint: {what} host checkpoint, which this engine cannot resume; "
                "pass --fresh to start over"
            )
        state = self.init()
        parts = tree_from(self._saved_parts(state), saved["state"], "checkpoint")
        agents, keys, own, arrays, metrics = parts
        state.agents, state.step_keys = jax.tree.map(jnp.asarray, (agents, keys))
        state.own = jax.tree.map(np.copy, own)
        for k, x in arrays.items():
            setattr(state, k, x.copy())
        state.log_metrics = {k: x.copy() for k, x in metrics.items()}
        state.steps = int(saved["steps"])
        replay = json.loads(saved["env_replay"])
        if len(replay) != len(state.envs):
            raise CheckpointError("checkpoint: another number of environments")
        e, unfinished = self.n_lanes, self._active(state)
        for k, (env, r) in enumerate(zip(state.envs, replay)):
            i, lane = divmod(k, e)
            if not unfinished[i]:
                continue
            if "seed" in r:
                o, _ = env.reset(seed=r["seed"])
            else:
                _set_rng_state(env, r["rng"])
                o, _ = env.reset()
            for a in r["actions"]:
                o = env.step(a if self.env_info.discrete else self._env_action(a))[0]
            if not np.array_equal(_flat(o), state.obs[i, lane]):
                raise CheckpointError(
                    f"checkpoint: {self.configs[0].env} does not replay to the saved state "
                    "(it draws randomness outside its np_random); pass --fresh to start over"
                )
        state.replay = replay
        return state

    # ------------------------------------------------------------------------- stepping
    def _active(self, state: HostState) -> np.ndarray:
        """The members still training: episodes left, not diverged (nor frozen)."""
        return (state.episode < self.n_episodes) & ~state.diverged

    def _step_envs(self, state: HostState, actions: np.ndarray, active: np.ndarray):
        """Step every active member's environments once with ``actions [M, E]`` (member
        ``i``'s lane ``l`` is environment ``i * E + l``). Returns next_obs (the TRUE next
        observation), reward, terminated and end-of-episode, ``[M, E, ...]``
        (float32/bool), and records each action in ``state.replay``."""
        e = self.n_lanes
        next_obs = state.obs.copy()
        shape = actions.shape[:2]
        reward = np.zeros(shape, np.float32)
        terminated = np.zeros(shape, np.float32)
        ended = np.zeros(shape, bool)
        for i in np.flatnonzero(active):
            for lane in range(e):
                k, a = i * e + lane, self._env_action(actions[i, lane])
                o, r, term, trunc, _ = state.envs[k].step(a)
                state.replay[k]["actions"].append(a if self.env_info.discrete else a.tolist())
                next_obs[i, lane], reward[i, lane] = _flat(o), r
                terminated[i, lane] = float(bool(term))
                ended[i, lane] = (
                    bool(term) or bool(trunc) or state.ep_length[i, lane] + 1 >= self.max_steps
                )
        return next_obs, reward, terminated, ended

    def _env_action(self, a: np.ndarray):
        """The environment's action for the agent's: ``Discrete(n, start)``'s index +
        start, or a continuous action clipped to the box, float32 in the box's shape."""
        info = self.env_info
        if info.discrete:
            return int(a) + info.action_start
        return np.clip(np.asarray(a, np.float32), *self._bounds).reshape(info.action_shape)

    @functools.cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return tuple(np.asarray(b, np.float32) for b in self.env_info.bounds)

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

    def run(self, **kwargs) -> PopulationResult:
        """Train until every member has spent its episode budget (``loop.run_chunks``).
        A chunk lasts ``chunk_seconds`` of stepping; ``initial_budget`` (population steps)
        sets the length of the first one."""
        return run_chunks(self, **kwargs)

    # The chunk methods of ``engine.loop.Engine``.
    def loop_start(self, loop: dict, initial_budget: int | None):
        return initial_budget, None

    def chunk(self, state: HostState, budget: int | None, chunk_seconds: float, eff):
        if not self._compiled:
            self.compile(state)
        t0, c0 = time.perf_counter(), self.compile_time_s
        self.advance(state, budget, chunk_seconds)
        # first-use compilation of a policy-update bucket is not training time
        seconds = time.perf_counter() - t0 - (self.compile_time_s - c0)
        return state, seconds, self.active(state)

    def active(self, state: HostState) -> bool:
        return bool(self._active(state).any())

    def freeze(self, state: HostState, members) -> HostState:
        for i in members:
            state.diverged[i] = True  # frozen: never stepped again
        return state

    def rebalance(self, state: HostState, eff) -> HostState:
        return state  # one process steps every member

    @staticmethod
    def next_budget(budget, seconds: float, chunk_seconds: float) -> None:
        return None  # after the first chunk, chunks are timed

    @staticmethod
    def loop_state(budget, eff) -> dict:
        return {}

    def finish(self, state: HostState, complete: bool) -> None:
        if complete:
            state.close()

    # ----------------------------------------------------------------------- checkpoints
    _ARRAYS = (
        "obs", "episode", "total_steps", "ep_length", "ep_return", "diverged", "log_ret",
        "log_length", "log_end",
    )  # fmt: skip

    def _saved_parts(self, state: HostState):
        """What a checkpoint holds of ``state``, as one pytree: the agents and keys, the
        learn-metric sums, the counters and the log."""
        arrays = {k: getattr(state, k) for k in self._ARRAYS}
        return state.agents, state.step_keys, state.own, arrays, state.log_metrics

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

        The actions are the environment's (``Discrete(n, start)``: index + start; a
        continuous action unclipped, ``[M, N, action_dim]``), so the function can drive
        ``rlsweep.envs.gym_eval.evaluate_gymnasium`` directly."""
        greedy = jax.vmap(self.program.greedy(self.program.static))
        hp = jax.tree.map(lambda x: x[: self.size], self.hp)
        start = self.env_info.action_start  # 0 for a Box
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

        return init_members(one, keys, hp)

    return jax.jit(batched_on_cpu(init_all))


def _rng_state(env) -> dict | None:
    """The state of an environment's ``np_random`` (JSON-able; None: it has none)."""
    g = getattr(env.unwrapped, "_np_random", None)
    return None if g is None else g.bit_generator.state


def _set_rng_state(env, state: dict | None) -> None:
    if state is not None:
        env.unwrapped.np_random.bit_generator.state = state


def _flat(obs) -> np.ndarray:
    return np.asarray(obs, dtype=np.float32).reshape(-1)
