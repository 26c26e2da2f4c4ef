"""Host driver of the fused engine: build a population, compile once, run it in chunks.

A *member* is one (configuration, seed). Members that share every static field (see
``BaseConfig.static_key``) train in one compiled program, vmapped over the member axis,
each with its own traced hyperparameters and its own random stream
``fold_in(root, seed)``. On a CPU, programs of up to ``cpu.UNROLL_MAX`` members compute each
member exactly as it would be computed alone (``engine_path``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from rlsweep.config import BaseConfig, ConfigError
from rlsweep.engine.checkpoint import CheckpointError, leaves_dict, tree_from
from rlsweep.engine.cpu import MAX_THREADS, cores, cpu_shards, shard_bounds, unroll_members
from rlsweep.engine.cpu.threefry import batched_on_cpu, unrolled_threefry
from rlsweep.engine.distributed import fetch
from rlsweep.engine.loop import run_chunks
from rlsweep.engine.options import current as current_options
from rlsweep.engine.step import StepProgram
from rlsweep.envs import check_env, make_jax_env
from rlsweep.progress import ChunkInfo, compiling, n_members

ROOT_SEED = 0x5EED


def member_key(seed: int) -> jax.Array:
    """The random stream of seed ``seed``: the same whatever else trains beside it."""
    return jax.random.fold_in(jax.random.PRNGKey(ROOT_SEED), seed)


@functools.cache
def _member_key_call():
    return jax.jit(member_key)


def member_keys(seeds) -> jax.Array:
    """``member_key`` of each seed, stacked (``uint32[n, 2]``): each seed a call of one
    compiled program, where JAX's eager operations compile a program for each operation
    and each member count, which a process's first population waits for."""
    call = _member_key_call()
    return jax.device_put(np.stack(jax.device_get([call(np.uint32(s)) for s in seeds])))


def stacked_hyper(program, configs) -> dict:
    """The configurations' traced hyperparameters (``Algorithm.hyper``), stacked along a
    leading member axis on the host, then placed on the device: no compile."""
    hps = [program.hyper(c) for c in configs]
    return jax.device_put(jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *hps))


_PROGRAMS: dict[tuple, tuple] = {}  # compiled programs, oldest first
_AHEAD: dict[tuple, Any] = {}  # chunk programs compiling beside their init (futures)
_AHEAD_POOL: list[ThreadPoolExecutor] = []
_SPECS: dict[tuple, Any] = {}  # carry shapes (jax.eval_shape of an init), by program


class PopulationTooLarge(Exception):
    """A population that needs more memory than its devices have free: ``per_member``
    bytes a member (its carry, exact from the init's shapes, and where compiled the chunk
    programs' temporaries as XLA reports them) against ``available`` bytes."""

    def __init__(self, members: int, per_member: float, available: int, where: str):
        self.members, self.per_member, self.available = members, per_member, available
        super().__init__(
            f"{members} members need {_size(members * per_member)} ({_size(per_member)} "
            f"each), more than the {_size(available)} free on {where}"
        )

    @property
    def fit(self) -> int:
        """The most members a program of this shape may hold."""
        return int(self.available // self.per_member)


def _size(n: float) -> str:
    return f"{n / 1e9:.2f} GB" if n >= 1e9 else f"{n / 1e6:.2f} MB"


def tree_bytes(tree) -> int:
    """The bytes of a tree's leaves (arrays or ``jax.ShapeDtypeStruct``)."""
    return sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def available_bytes() -> tuple[int, str] | None:
    """The memory a population may fill, and where: the free bytes of the first local
    accelerator times the devices its members shard over (``member_devices``), or on a
    CPU the host's available memory (``MemAvailable``, times the processes of a
    population of several); None where neither is known."""
    dev = jax.local_devices()[0]
    if dev.platform != "cpu":
        stats = dev.memory_stats() or {}
        if "bytes_limit" not in stats:
            return None
        n = member_devices()
        free = int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
        return free * n, f"{n} {dev.platform.upper()} device{'s' * (n > 1)}"
    try:
        with open("/proc/meminfo") as f:
            kb = next(int(line.split()[1]) for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration, ValueError):
        return None
    hosts = jax.process_count()  # a population of several processes: each holds its share
    return kb * 1024 * hosts, "this host" if hosts == 1 else f"{hosts} hosts like this one"


def init_members(init, keys, hp):
    """``init`` of each member, one member after another (``lax.map``), not vmapped.

    Vmapped, an init that takes a QR decomposition (PPO's orthogonal weights) hands LAPACK
    a batch of matrices, one per member, and jaxlib's CPU kernel splits a batch worth
    splitting into tasks on XLA's intra-op thread pool, then waits for them. When the
    pool's threads are all in such waits (several layers' decompositions run side by
    side), none is left to run the tasks: the process hangs (seen on jaxlib 0.10.2 on this
    2-core machine, in PPO inits). One matrix at a time runs inline. Members' random draws
    are the same either way; an init runs once."""
    return jax.lax.map(lambda x: init(*x), (keys, hp))


def member_devices() -> int:
    """The devices a program's members are sharded over: ``EngineOptions.devices``, else
    every local accelerator, and on a CPU one (a CPU population runs as one program per
    member in threads, ``cpu.cpu_shards``). In a population of several processes
    (``engine.distributed``), every process's devices."""
    if jax.process_count() > 1:
        have = jax.device_count()
        forced = current_options().devices
        if forced is not None and forced != have:
            raise ConfigError(
                f"--devices {forced}: a population of {jax.process_count()} processes spans "
                f"all their {have} devices"
            )
        return have
    have = jax.local_device_count()
    forced = current_options().devices
    if forced is not None:
        if forced > have:
            raise ConfigError(
                f"--devices {forced}: this process sees {have} {jax.default_backend()} "
                f"device{'s' * (have != 1)}"
            )
        return forced
    return 1 if jax.default_backend() == "cpu" else have


def member_mesh(devices: int) -> NamedSharding:
    """Every leaf's member axis (the first) split over the first ``devices`` local
    devices (every process's, in a population of several): each device holds and trains
    ``members / devices`` of them."""
    pool = jax.devices() if jax.process_count() > 1 else jax.local_devices()
    return NamedSharding(Mesh(np.array(pool[:devices]), ("members",)), P("members"))


def static_for(cfg: BaseConfig, spaces):
    """The static facts of ``cfg``'s algorithm on an environment's spaces: ``spaces`` is
    a ``JaxEnv`` or the host engine's ``GymEnvInfo`` (both ``envs.spaces.ActionFacts``
    with ``obs_dim`` and ``obs_shape``)."""
    bounds = spaces.bounds if spaces.action_dim else None
    return cfg.algorithm.static(
        cfg, spaces.obs_dim, spaces.n_actions, spaces.action_dim, spaces.obs_shape, bounds
    )


def program_for(cfg: BaseConfig, env, spaces):
    """The step program of ``cfg``'s algorithm on ``spaces`` (``static_for``; their
    ``time_limit`` caps ``max_steps``). ``env`` is the JAX environment (None for the host
    engine, which uses the program's static facts and functions, never ``chunk``)."""
    max_steps = min(cfg.max_steps, spaces.time_limit or cfg.max_steps)
    # the algorithm sees the episode limit the engine applies
    static = static_for(cfg.replace(max_steps=max_steps), spaces)
    return StepProgram(cfg.algorithm, env, static, cfg, max_steps)


def program_key(cfg: BaseConfig, program) -> tuple:
    """What fixes ``cfg``'s compiled program: its static fields, with the episode budget
    replaced by what the budget changes in the program (``StepProgram.shape_key``: the
    log's capacity, and whether the probe is compiled in), so that budgets of one capacity
    share a program."""
    return tuple(
        ("episodes", program.shape_key) if isinstance(f, tuple) and f[0] == "episodes" else f
        for f in cfg.static_key()
    )


def build_program(cfg: BaseConfig):
    env = make_jax_env(cfg.env)
    return program_for(cfg, env, env)


@dataclass
class PopulationResult:
    configs: list[BaseConfig]
    seeds: list[int]
    returns: np.ndarray  # [M, E]
    lengths: np.ndarray  # [M, E]
    end_steps: np.ndarray  # [M, E]
    metrics: dict[str, np.ndarray]  # name -> [M, E]
    episodes_done: np.ndarray  # [M]
    total_steps: np.ndarray  # [M]
    diverged: np.ndarray  # [M]
    params: Any  # policy parameters, leaves [M, ...] (NumPy)
    compile_time_s: float
    train_time_s: float
    complete: bool
    chunks: int = 0
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_info(
        cls,
        info: ChunkInfo,
        configs,
        seeds,
        params,
        *,
        compile_time_s: float,
        complete: bool,
        chunks: int,
        extra: dict | None = None,
    ) -> PopulationResult:
        """The result of a population from its last ``ChunkInfo`` (either engine)."""
        return cls(
            configs=configs,
            seeds=seeds,
            returns=info.returns,
            lengths=info.lengths,
            end_steps=info.end_steps,
            metrics=info.metrics,
            episodes_done=info.episodes_done,
            total_steps=info.total_steps,
            diverged=info.diverged,
            params=params,
            compile_time_s=compile_time_s,
            train_time_s=info.elapsed_s,
            complete=complete,
            chunks=chunks,
            extra=extra or {},
        )

    def member_params(self, i: int):
        return jax.tree.map(lambda x: x[i], self.params)


def check_members(configs: Sequence[BaseConfig], seeds: Sequence[int]) -> None:
    """What every population asks of its members: one seed each, at least one member, the
    same static fields, each configuration valid."""
    if len(configs) != len(seeds) or not configs:
        raise ValueError("need one seed per config, and at least one member")
    key0 = configs[0].static_key()
    for c in configs[1:]:
        if c.static_key() != key0:
            raise ConfigError(
                "members of one population must share every static field "
                "(hidden_dim, batch_size, buffer_size, episodes, env, ...)"
            )
    for c in configs:
        c.validate()


def padded_members(program, configs, seeds, pad_to: int | None):
    """``(padded_size, hp, keys)``: the members' stacked traced hyperparameters and random
    keys, with frozen phantom copies of the last member up to ``pad_to``."""
    n_phantom = max(0, (pad_to or 0) - len(configs))
    all_cfgs = list(configs) + [configs[-1]] * n_phantom
    all_seeds = [int(s) for s in seeds] + [int(seeds[-1])] * n_phantom
    return len(all_cfgs), stacked_hyper(program, all_cfgs), member_keys(all_seeds)


def view_leaves(carry):
    """What a view reads of a program's carry (``slot_info`` makes it a ``ChunkInfo``)."""
    return carry.episode, carry.total_steps, carry.log, carry.diverged


def slot_info(fetched, elapsed: float, episodes: int) -> ChunkInfo:
    """Every slot's ``ChunkInfo`` from ``fetch(view_leaves(carry))``: the log's first
    ``episodes`` rows (the members' budget; the rest of its capacity is never written)."""
    episode, total_steps, log, diverged = fetched
    rows = lambda x: np.asarray(x)[:, :episodes]  # noqa: E731
    return ChunkInfo(
        np.asarray(episode),
        np.asarray(total_steps),
        rows(log.ret),
        rows(log.length),
        rows(log.end_step),
        {k: rows(v) for k, v in log.metrics.items()},
        np.asarray(diverged),
        elapsed,
    )


class FusedLoop:
    """``engine.loop.Engine``'s chunk methods for the fused populations: a chunk is a
    number of environment steps, scaled after each chunk so that the next lasts about
    ``chunk_seconds``, and the loop counts what the programs computed (``Efficiency``)."""

    def run(self, **kwargs) -> PopulationResult:
        """Train until every member has spent its episode budget (``loop.run_chunks``)."""
        return run_chunks(self, **kwargs)

    def loop_start(self, loop: dict, initial_budget: int | None):
        first = self.configs[0].algorithm.steps_per_chunk
        eff = Efficiency()
        if "efficiency" in loop:
            eff.load(loop["efficiency"])
        return int(loop.get("budget", 0)) or initial_budget or first, eff

    def chunk(self, carry, budget: int, chunk_seconds: float, eff):
        parts = getattr(self, "parts", [self])
        self.compile(carry)  # a repacked program's first chunk: compiling is not training
        t0 = time.perf_counter()
        before = self.slot_steps(carry)
        carry = self.advance(carry, budget)
        active = self.active(carry)
        seconds = time.perf_counter() - t0
        eff.add(parts, before, self.slot_steps(carry))
        return carry, seconds, active

    @staticmethod
    def next_budget(budget: int, seconds: float, chunk_seconds: float) -> int:
        """Aim the next chunk at ``chunk_seconds``; chunk boundaries never change results."""
        scale = chunk_seconds / max(seconds, 1e-3)
        return int(np.clip(budget * min(max(scale, 0.25), 4.0), 1, 1_000_000))

    @staticmethod
    def loop_state(budget: int, eff) -> dict:
        return {"budget": budget, "efficiency": eff.state()}

    def finish(self, carry, complete: bool) -> None:
        pass


class Population(FusedLoop):
    """Members sharing one compiled program. ``configs[i]`` trains with seed ``seeds[i]``."""

    def __init__(
        self, configs: Sequence[BaseConfig], seeds: Sequence[int], pad_to: int | None = None
    ):
        """``pad_to``: add frozen phantom members up to this many, so that populations of
        varying size (a sweep's shape groups) reuse one compiled program."""
        check_members(configs, seeds)
        check_env(configs[0].env, configs[0].algo)
        self.configs, self.seeds = list(configs), [int(s) for s in seeds]
        self.program = build_program(self.configs[0])
        # on several devices the member axis is sharded: padded with phantom members to a
        # multiple of the devices (at most devices - 1 of them), and vmapped (a program
        # that writes members out one by one would gather each member's rows)
        self.devices = member_devices()
        self.sharding = None
        if self.devices > 1:
            n = max(len(self.configs), pad_to or 0)
            pad_to = -(-n // self.devices) * self.devices
            if unroll_members(pad_to):
                raise ConfigError(
                    "several devices shard the vmapped program: EngineOptions(unroll=False)"
                )
            self.sharding = member_mesh(self.devices)
        self.padded_size, self.hp, self.keys = padded_members(self.program, configs, seeds, pad_to)
        phantom = np.arange(self.padded_size) >= len(self.configs)
        self._has_phantoms = bool(phantom.any())
        self._phantom = jax.device_put(phantom)
        # members of one population share their episode budget (a static field)
        self._budget = jax.device_put(
            np.full((self.padded_size,), self.configs[0].episodes, np.int32)
        )
        if self.sharding is not None:  # each device builds and keeps only its own members
            self.hp, self.keys, self._phantom, self._budget = jax.device_put(
                fetch((self.hp, self.keys, self._phantom, self._budget)), self.sharding
            )
        # Programs are cached by (algorithm, program key, members, backend, the engine
        # options that shape a program; not the count of shards, which only says how many
        # programs run side by side): a sweep that trains batch after batch of the same
        # shapes compiles once, and an algorithm registered again under its name (a
        # notebook's edited agent) compiles afresh.
        self._cache_key = (
            self.configs[0].algorithm,
            program_key(self.configs[0], self.program),
            self.padded_size,
            jax.default_backend(),
            self.devices,
            dataclasses.replace(current_options(), shards=None),
        )
        cached = _PROGRAMS.get(self._cache_key)
        if cached is not None:
            self.program, self._init, self._chunk = cached
        else:
            init = functools.partial(init_members, self.program.init)
            if self.sharding is not None:  # every device initialises its own members
                spec = self.sharding.spec
                init = jax.shard_map(
                    init, mesh=self.sharding.mesh, in_specs=(spec, spec), out_specs=spec
                )
            else:  # its random draws' hashes computed together (one device's program)
                init = batched_on_cpu(init)
            self._init = jax.jit(init)
            self._chunk = None
        self.compile_time_s = 0.0
        self.floor = 0  # a chunk stops once no more than this many members are active

    @property
    def size(self) -> int:
        return len(self.configs)

    def init(self, compile_chunk: bool = True):
        """The members' initial carry. ``compile_chunk``: start compiling the chunk program
        beside the init, for the training that follows (``_compile_ahead``); False where
        only the initial state is wanted (a look at the parameters), which then costs the
        init's compile alone."""
        what = f"{self.program.algorithm.name}'s init ({n_members(self.padded_size)})"
        if compile_chunk:
            self._compile_ahead()
        # compiled at its first call, with Threefry lowered as the chunks lower it: the
        # same draws, compiled faster (docs/benchmarks.md, "Compilation")
        with compiling(what), unrolled_threefry():
            carry = self._init(self.keys, self.hp)
        # the budget is set here, not compiled into the init (``programs._counters``)
        return self.phantoms_frozen(carry).replace(episode_budget=self._budget)

    def phantoms_frozen(self, carry):
        """``carry`` with this population's phantom members frozen (never active, never
        reported); ``carry`` itself where it has none."""
        if not self._has_phantoms:
            return carry
        return carry.replace(diverged=carry.diverged | self._phantom)

    def carry_spec(self):
        """The carry's shapes and dtypes (``jax.eval_shape`` of the init: nothing is
        allocated or compiled)."""
        spec = _SPECS.get(self._cache_key)
        if spec is None:
            spec = _SPECS[self._cache_key] = jax.eval_shape(self._init, self.keys, self.hp)
            while len(_SPECS) > 16:
                _SPECS.pop(next(iter(_SPECS)))
        return spec

    def temp_bytes(self) -> int:
        """The compiled chunk program's temporaries (XLA's memory analysis; 0 where it
        gives none)."""
        analysis = self._chunk.memory_analysis() if self._chunk is not None else None
        return int(getattr(analysis, "temp_size_in_bytes", 0) or 0)

    def _compile_ahead(self) -> None:
        """Start compiling the chunk program in a thread of its own, from the carry's
        shapes (``jax.eval_shape`` of the init), so that it compiles while the init
        compiles and runs, on the cores the init's compile leaves free (docs/benchmarks.md,
        "Compilation")."""
        key = self._cache_key
        if self._chunk is not None or key in _PROGRAMS or key in _AHEAD:
            return
        spec = self.carry_spec()
        if not _AHEAD_POOL:
            _AHEAD_POOL.append(ThreadPoolExecutor(1, thread_name_prefix="rlsweep-ahead"))
        _AHEAD[key] = _AHEAD_POOL[0].submit(self._compile_now, spec, False)

    def compile(self, carry, announce: bool = True) -> float:
        """Compile the chunk program ahead of time; returns the seconds it took.
        ``announce``: tell a progress bar (``progress.compiling``); False for a compile in
        the background while the run trains."""
        ahead = _AHEAD.get(self._cache_key)
        if ahead is not None:  # compiling beside the init: wait for it (or its error)
            what = f"the {self.program.algorithm.name} program ({n_members(self.padded_size)})"
            waits = announce and not ahead.done()
            try:
                with compiling(what) if waits else contextlib.nullcontext():
                    ahead.result()
            finally:
                _AHEAD.pop(self._cache_key, None)
        return self._compile_now(carry, announce)

    def _compile_now(self, carry, announce: bool) -> float:
        if self._chunk is None and self._cache_key in _PROGRAMS:  # compiled meanwhile
            self.program, self._init, self._chunk = _PROGRAMS[self._cache_key]
        if self._chunk is None:
            t0 = time.perf_counter()
            what = f"the {self.program.algorithm.name} program ({n_members(self.padded_size)})"
            placed = {}
            if self.sharding is not None:  # the carry stays sharded; scalars replicated
                one = NamedSharding(self.sharding.mesh, P())
                placed = dict(in_shardings=(self.sharding, self.sharding, one, one),
                              out_shardings=self.sharding)  # fmt: skip
            with compiling(what) if announce else contextlib.nullcontext(), unrolled_threefry():
                lowered = jax.jit(self.program.chunk, donate_argnums=(0,), **placed).lower(
                    carry, self.hp, np.int32(1), np.int32(0)
                )
            self._chunk = lowered.compile()
            self.compile_time_s = time.perf_counter() - t0
            _PROGRAMS[self._cache_key] = (self.program, self._init, self._chunk)
            while len(_PROGRAMS) > 16:
                _PROGRAMS.pop(next(iter(_PROGRAMS)))
        return self.compile_time_s

    def advance(self, carry, budget: int):
        """One chunk: up to ``budget`` environment steps. Consumes carry."""
        self.compile(carry)
        if self.sharding is not None:  # a resumed or shrunk carry: placed on the mesh
            carry = jax.device_put(carry, self.sharding)
            return self._chunk(carry, self.hp, np.int32(budget), np.int32(self.floor))
        return self._chunk(carry, self.hp, np.int32(budget), np.int32(self.floor))

    def view(self, carry, elapsed: float) -> ChunkInfo:
        return self.slot_view(carry, elapsed).take(np.arange(self.size))

    def slot_view(self, carry, elapsed: float = 0.0) -> ChunkInfo:
        """``view`` of every slot of the program, phantoms included."""
        return slot_info(fetch(view_leaves(carry)), elapsed, self.configs[0].episodes)

    def slot_steps(self, carry) -> list[np.ndarray]:
        """Environment steps of every slot, one array per program (here one)."""
        return [np.asarray(fetch(carry.total_steps))]

    def skips_idle(self) -> bool:
        """Whether a slot with no update due computes no update: on the member-by-member
        DQN path a finished member then costs almost nothing."""
        return _skips_idle(self)

    def active(self, carry) -> bool:
        return bool(np.any(fetch(self.program.active_slots(carry))))

    def rebalance(self, carry, eff: Efficiency):
        return carry  # one program: nothing to balance

    def freeze(self, carry, members: Sequence[int]):
        """Stop ``members`` where they are: frozen like a diverged member."""
        return carry.replace(diverged=carry.diverged.at[jnp.asarray(members)].set(True))

    def policy_params(self, carry):
        """The real members' policy parameters, as NumPy arrays [members, ...]."""
        params = fetch(self.program.policy_params(carry))
        return jax.tree.map(lambda x: np.asarray(x)[: self.size], params)

    def result(self, carry, elapsed: float, complete: bool, chunks: int) -> PopulationResult:
        return _result(self, self.view(carry, elapsed), self.policy_params(carry), complete, chunks)

    def greedy_fn(self):
        """``(params [M,...], obs [M, N, obs_dim]) -> actions [M, N]``, jitted."""
        return self.greedy_fn_for(jax.tree.map(lambda x: x[: self.size], self.hp))

    def greedy_fn_for(self, hp):
        greedy = jax.vmap(self.program.greedy(self.program.static))
        return jax.jit(lambda params, obs: greedy(params, obs, hp))


def _info_arrays(info: ChunkInfo) -> dict:
    """``info``'s per-member arrays (not its clock or core count), for a checkpoint."""
    d = dataclasses.asdict(info)
    del d["elapsed_s"], d["cores"]
    return d


def _skips_idle(part) -> bool:
    """Whether a slot with no update due computes none (``StepProgram.unrolled_step``)."""
    return (
        part.program.algorithm.hints.unroll_on_cpu
        and current_options().skip_idle
        and unroll_members(part.padded_size)
    )


class Efficiency:
    """What a population's programs computed, chunk by chunk (the run summary's
    ``program.efficiency``; see docs/scaling.md).

    - *useful* member-steps: environment steps of members still training;
    - *computed* member-steps: the slots' steps that ran an update: on the vmapped path
      every slot of a program for as long as its loop runs (the longest member's steps in
      the chunk), finished and phantom slots included; on the member-by-member DQN path
      only the active members' steps, since a slot with no update due skips it;
    - *capacity*: per chunk, what the cores could have done in the time the chunk took:
      the busiest program's computed steps on every core the programs could use (one
      per program, up to the machine's cores), or all the programs' computed steps
      where more programs than cores share them.

    ``population_efficiency`` = useful / computed, ``core_utilisation`` = useful /
    capacity (the figure that sets wall time).
    """

    def __init__(self):
        self.useful = self.computed = self.capacity = 0
        self.rebalances = self.moved = self.shrinks = 0

    def add(self, parts, before: list[np.ndarray], after: list[np.ndarray]) -> None:
        busiest, total = 0, 0
        for part, b, a in zip(parts, before, after):
            d = (a - b).astype(np.int64)
            useful = int(d.sum())
            if not useful:
                continue  # a program with nothing left to do returns at once
            computed = useful if part.skips_idle() else int(d.max()) * part.padded_size
            self.useful += useful
            self.computed += computed
            busiest, total = max(busiest, computed), total + computed
        self.capacity += max(busiest * min(len(parts), cores()), total)

    FIELDS = ("useful", "computed", "capacity", "rebalances", "moved", "shrinks")

    def state(self) -> dict:
        return {k: int(getattr(self, k)) for k in self.FIELDS}

    def load(self, state: dict) -> None:
        for k in self.FIELDS:
            setattr(self, k, int(state.get(k, 0)))

    def summary(self) -> dict:
        ratio = lambda a, b: round(a / b, 4) if b else None  # noqa: E731
        return {
            "useful_member_steps": self.useful,
            "computed_member_steps": self.computed,
            "population_efficiency": ratio(self.useful, self.computed),
            "core_utilisation": ratio(self.useful, self.capacity),
            "rebalances": self.rebalances,
            "members_moved": self.moved,
            "programs_shrunk": self.shrinks,
        }


def _result(pop, info, params, complete: bool, chunks: int, extra=None) -> PopulationResult:
    return PopulationResult.from_info(
        info,
        pop.configs,
        pop.seeds,
        params,
        compile_time_s=pop.compile_time_s,
        complete=complete,
        chunks=chunks,
        extra=extra,
    )


def engine_path(pop) -> dict:
    """Which code path trains ``pop`` and what it promises (recorded in summary.json).

    On a CPU, programs of up to ``cpu.UNROLL_MAX`` members write each member's update out
    one by one: a member computes exactly what it would
    alone, so its results are bit-identical whatever its population (tested over the full
    budget). Vmapped programs (GPUs, larger CPU programs) batch members into one kernel
    whose rounding can depend on the batch; there a member's results are a draw from the
    same distribution, not the same draw."""
    sizes = getattr(pop, "initial_sizes", None) or [pop.padded_size]
    unrolled = pop.program.members_apart(sizes)
    return {
        "path": "fused, members written out one by one" if unrolled else "fused, vmapped",
        "backend": jax.default_backend(),
        "devices": max(getattr(p, "devices", 1) for p in getattr(pop, "parts", [pop])),
        "independent_of_population": unrolled,
    }


def _threads(programs: int) -> ThreadPoolExecutor:
    """The threads that call ``programs`` programs side by side (one each, up to
    ``cpu.MAX_THREADS``)."""
    return ThreadPoolExecutor(min(programs, MAX_THREADS), thread_name_prefix="rlsweep-shard")


def make_population(configs, seeds, pad_to: int | None = None):
    """The fused engine's population (``ShardedPopulation``): on a CPU one program per
    member, all of them one compiled executable; on a GPU one vmapped program of them
    all, which shrinks as members finish."""
    total = max(len(configs), pad_to or 0)
    return ShardedPopulation(configs, seeds, pad_to=pad_to, shards=cpu_shards(total))


class ShardedPopulation(FusedLoop):
    """A population split into ``shards`` programs that run side by side, each called
    from a thread of its own (up to ``cpu.MAX_THREADS``), between the same chunk
    boundaries.

    Why: XLA's CPU backend runs the small operations of an RL step one after another on
    one core, so one program uses one core however many members it holds. Separate calls
    from separate threads (JAX releases the GIL while they run) use them all. On a CPU the
    engine makes one program per member (``cpu.cpu_shards``): every member runs the same
    compiled program, so a population compiles what one member does, and the OS shares
    the cores among the calls. Members are independent, so a member's results do not
    depend on its shard (tested). On a GPU there is one shard, vmapped.

    ``EngineOptions(shards=K)`` forces K shards of several members each (tests and
    benchmarks compare the layouts): they split as evenly as they go (5 -> 3 + 2), one
    program per distinct size, or with ``pad_to`` (a sweep's batches of varying size)
    padded with phantoms to one size so that they share one program.

    Members finish at different times (DQN episodes end when they end). A shard whose
    members have all finished returns at once. Between chunks, ``rebalance`` moves
    members still training from the busiest of several-member shards into the slots of
    finished members of the idlest one, so that every core keeps work while there is
    work for it; slots are swapped, programs keep their shapes and nothing recompiles.
    That is for shards on the member-by-member path, where a finished member costs
    nothing and a member computes the same in any program. A vmapped DQN program (a GPU)
    computes every slot every step, so it shrinks instead: its chunk stops when half its
    slots are still active (``floor``), the finished members' results are kept on the
    host (``retired``) and the others go on in a program of the next power of two down
    (the compiled-program cache holds each size). ``owner`` says which member each slot
    holds (-1: a phantom).
    """

    def __init__(self, configs, seeds, pad_to: int | None = None, shards: int = 2):
        check_members(configs, seeds)
        self.configs, self.seeds = list(configs), [int(s) for s in seeds]
        n = len(self.configs)
        bounds = shard_bounds(n, shards, pad_to)
        self.parts = [
            Population(self.configs[a:b], self.seeds[a:b], pad_to=pad) for a, b, pad in bounds
        ]
        self.owner = [
            np.array(list(range(a, b)) + [-1] * (p.padded_size - p.size))
            for (a, b, _), p in zip(bounds, self.parts)
        ]
        first = {}
        for p in self.parts:  # parts of one size share one program and one init
            q = first.setdefault(p.padded_size, p)
            p.program, p._init = q.program, q._init
        self.program = self.parts[0].program
        self.padded_size = sum(p.padded_size for p in self.parts)
        self.initial_sizes = [p.padded_size for p in self.parts]  # before any repacking
        self._pool = _threads(len(self.parts))
        self._compile_s = 0.0
        # members that have left the programs: (owners, their ChunkInfo rows, params rows)
        self.retired: list[tuple[np.ndarray, ChunkInfo, Any]] = []
        for p in self.parts:
            p.floor = p.padded_size // 2 if self._shrinks(p) else 0
        self._background: ThreadPoolExecutor | None = None  # ahead-of-time compiles
        self._precompiling: dict[tuple, Any] = {}
        self._temporaries_checked = False

    @staticmethod
    def _shrinks(p) -> bool:
        """Whether shard ``p`` shrinks as its members finish (see the class docstring).
        Members that learn together (``StepProgram.waits``) shrink only into a program
        where they still do: they finish in the same round, and on a CPU the program of 16
        or fewer members written out one by one takes long to compile, in a background
        thread that competes with the training (5x slower at 2 shards of 20, measured)."""
        if not current_options().repack or p.skips_idle():
            return False
        size = p.padded_size
        target = 1 << (max(size // 2, 1) - 1).bit_length()
        if target % p.devices:  # a program on the mesh keeps a multiple of its devices
            return False
        return not p.program.waits(size) or p.program.waits(target)

    @property
    def size(self) -> int:
        return len(self.configs)

    @property
    def compile_time_s(self) -> float:
        return self._compile_s

    def prepare(self) -> None:
        """Compile this population's programs without training it and without announcing
        it, so that a population of the same shapes made later (``Population``'s program
        cache) starts at once: a grid compiles its next program in a background thread
        while the current one trains (``experiment.prepare``). On a CPU the init runs once
        for one shard (one member: its compiled call is what the later run finds); on
        another backend, where a shard holds every member, it is compiled ahead of time
        only (it then loads from the persistent compilation cache)."""
        done = set()
        for p in self.parts:
            if p._cache_key in done or p._chunk is not None:
                continue
            done.add(p._cache_key)
            with unrolled_threefry():
                if jax.default_backend() == "cpu":
                    jax.block_until_ready(p._init(p.keys, p.hp))
                else:
                    p._init.lower(p.keys, p.hp).compile()
            p._compile_now(p.carry_spec(), announce=False)

    def check_memory(self, temporaries: bool = False) -> None:
        """Raise ``PopulationTooLarge`` where the population would not fit in memory: its
        carry (exact, from the init's shapes) and, with ``temporaries``, every shard's
        compiled chunk program's temporaries (the shards run side by side)."""
        free = available_bytes()
        if free is None:
            return
        need = sum(tree_bytes(p.carry_spec()) + tree_bytes(p.hp) for p in self.parts)
        if temporaries:
            need += sum(p.temp_bytes() for p in self.parts)
        if need > free[0]:
            raise PopulationTooLarge(self.size, need / self.padded_size, *free)

    def init(self, compile_chunk: bool = True):
        """Every shard's members; shards of one size share one compiled init
        (``compile_chunk``: as ``Population.init``)."""
        self.check_memory()
        by_size: dict[int, Any] = {}
        for p in self.parts:
            p._init = by_size.setdefault(p.padded_size, p._init)
        return [p.init(compile_chunk) for p in self.parts]

    def compile(self, carry) -> float:
        """Compile each distinct shard program once, side by side in the shard threads
        (wall seconds; the other shards of a size find the program in the cache)."""
        todo = {}
        for p, c in zip(self.parts, carry):
            if p._chunk is None:
                todo.setdefault(p.padded_size, (p, c))
        if todo:
            t0 = time.perf_counter()
            sizes = " and ".join(str(n) for n in todo)
            name = self.configs[0].algo
            count = n_members(next(iter(todo))) if len(todo) == 1 else f"{sizes} members"
            what = f"the {name} program{'s' * (len(todo) > 1)} ({count})"
            with compiling(what):  # one notice for the programs compiled side by side
                list(self._pool.map(lambda pc: pc[0].compile(pc[1]), todo.values()))
                for p, c in zip(self.parts, carry):
                    p.compile(c)
            self._compile_s += time.perf_counter() - t0
        if not self._temporaries_checked:  # the first chunk's programs, all compiled now
            self._temporaries_checked = True
            self.check_memory(temporaries=True)
        for k, (p, c) in enumerate(zip(self.parts, carry)):
            if p.floor > 0:
                self._precompile(k, c, 1 << (p.floor - 1).bit_length())
        return self._compile_s

    def _precompile(self, k: int, carry, size: int) -> None:
        """Compile the program a shrink of shard ``k`` will most likely want (``size``
        slots) in a background thread while the shard trains, so that the shrink finds it
        in the cache instead of stalling the run (on a GPU the host compiles while the
        device trains)."""
        key = (program_key(self.configs[0], self.program), size)
        if key in self._precompiling:
            return
        members = [int(m) for m in self.owner[k] if m >= 0][:size]
        pop = Population(
            [self.configs[m] for m in members], [self.seeds[m] for m in members], pad_to=size
        )
        if pop._chunk is not None:  # in the cache already
            self._precompiling[key] = None
            return
        spec = jax.tree.map(lambda x: jax.ShapeDtypeStruct((size,) + x.shape[1:], x.dtype), carry)
        if self._background is None:
            self._background = ThreadPoolExecutor(1, thread_name_prefix="rlsweep-compile")
        self._precompiling[key] = self._background.submit(pop.compile, spec, announce=False)

    def advance(self, carry, budget: int):
        self.compile(carry)

        def one(p, c):
            out = p.advance(c, budget)
            jax.block_until_ready(out)
            return out

        return list(self._pool.map(one, self.parts, carry))

    def _member_rows(self) -> np.ndarray:
        """Row of each member in the shards' slots laid end to end, then the retired
        members' rows."""
        flat = np.concatenate(self.owner + [r[0] for r in self.retired])
        rows = np.empty(self.size, dtype=np.int64)
        real = flat >= 0
        rows[flat[real]] = np.flatnonzero(real)
        return rows

    def view(self, carry, elapsed: float) -> ChunkInfo:
        fetched = fetch([view_leaves(c) for c in carry])  # one transfer
        views = [slot_info(f, elapsed, self.configs[0].episodes) for f in fetched]
        views += [r[1] for r in self.retired]
        cat = lambda xs: np.concatenate(xs)  # noqa: E731
        slots = ChunkInfo(
            cat([v.episodes_done for v in views]),
            cat([v.total_steps for v in views]),
            cat([v.returns for v in views]),
            cat([v.lengths for v in views]),
            cat([v.end_steps for v in views]),
            {k: cat([v.metrics[k] for v in views]) for k in views[0].metrics},
            cat([v.diverged for v in views]),
            elapsed,
        )
        return slots.take(self._member_rows(), cores=min(len(self.parts), cores()))

    def slot_steps(self, carry) -> list[np.ndarray]:
        return [np.asarray(x) for x in fetch([c.total_steps for c in carry])]

    def active(self, carry) -> bool:
        return any(a.any() for a in self._active_slots(carry))

    def _active_slots(self, carry) -> list[np.ndarray]:
        """Which slots of each shard still train, fetched in one transfer."""
        got = fetch([p.program.active_slots(c) for p, c in zip(self.parts, carry)])
        return [np.asarray(a) for a in got]

    def rebalance(self, carry, eff: Efficiency):
        """Swap slots so that the shards' counts of members still training differ by at
        most one (where the idler shard has a finished slot to give). A swapped member
        takes its whole carry and its hyperparameters along; both shards keep their
        compiled programs. Returns the new carry (the old one is consumed).
        Vmapped DQN shards shrink first (``_shrink``). ``EngineOptions(repack=False)``
        turns both off."""
        if not current_options().repack:
            return carry
        active = self._active_slots(carry)
        carry = list(carry)
        for k, (p, a) in enumerate(zip(self.parts, active)):
            if self._shrinks(p) and p.padded_size > 1 and 0 < a.sum() <= p.floor:
                carry[k] = self._shrink(k, carry[k], a)
                active[k] = np.asarray(fetch(self.parts[k].program.active_slots(carry[k])))
                eff.shrinks += 1
        # swaps only between member-by-member shards (see the class docstring)
        movable = [k for k, p in enumerate(self.parts) if p.skips_idle()]
        swaps = [
            ((movable[i], s), (movable[j], t))
            for (i, s), (j, t) in plan_swaps([active[k] for k in movable])
        ]
        if not swaps:
            return carry
        # slot (part, index) <- slot (part, index), applied to carry, hp and owner at once
        hps = [p.hp for p in self.parts]
        for (i, s), (j, t) in swaps:
            carry[i], carry[j] = _swap_rows(carry[i], s, carry[j], t)
            hps[i], hps[j] = _swap_rows(hps[i], s, hps[j], t)
            self.owner[i][s], self.owner[j][t] = self.owner[j][t], self.owner[i][s]
        for p, h in zip(self.parts, hps):
            p.hp = h
        eff.rebalances += 1
        eff.moved += len(swaps)
        return carry

    def freeze(self, carry, members: Sequence[int]):
        """Stop ``members`` where they are (``Population.freeze``), in whichever shard
        holds them; a retired member has finished already."""
        carry = list(carry)
        for k, (p, owner) in enumerate(zip(self.parts, self.owner)):
            slots = np.flatnonzero(np.isin(owner, np.asarray(members)))
            if slots.size:
                carry[k] = p.freeze(carry[k], slots)
        return carry

    def _shrink(self, k: int, carry, active: np.ndarray):
        """Shard ``k`` without its finished members: they retire to the host and the
        active ones go on in a program of the next power of two of their count."""
        p, owner = self.parts[k], self.owner[k]
        keep = np.flatnonzero(active)
        gone = np.flatnonzero(~active & (owner >= 0))
        if gone.size:
            params = jax.tree.map(np.asarray, fetch(p.program.policy_params(carry)))
            self.retired.append(
                (
                    owner[gone],
                    p.slot_view(carry).take(gone),
                    jax.tree.map(lambda x: x[gone], params),
                )
            )
        size = 1 << (len(keep) - 1).bit_length()
        pending = self._precompiling.get((program_key(self.configs[0], self.program), size))
        if pending is not None:
            t0 = time.perf_counter()
            pending.result()  # compiled ahead of time; wait for the rest, if any
            self._compile_s += time.perf_counter() - t0
        members = owner[keep]
        new = Population(
            [self.configs[m] for m in members], [self.seeds[m] for m in members], pad_to=size
        )
        rows = jnp.asarray(np.concatenate([keep, np.full(size - len(keep), keep[-1])]))
        carry = jax.tree.map(lambda x: x[rows], carry)
        carry = new.phantoms_frozen(carry)
        new.floor = size // 2 if self._shrinks(new) else 0
        self.parts[k] = new
        self.owner[k] = np.concatenate([members, np.full(size - len(keep), -1)])
        return carry

    def state_dict(self, carry) -> dict:
        """The population between chunks as plain arrays (``engine.checkpoint``)."""
        return {
            "parts": {
                str(k): {
                    "owner": self.owner[k],
                    "floor": p.floor,
                    "carry": leaves_dict(c),
                }
                for k, (p, c) in enumerate(zip(self.parts, carry))
            },
            "retired": {
                str(k): {"owner": o, "info": _info_arrays(v), "params": leaves_dict(pr)}
                for k, (o, v, pr) in enumerate(self.retired)
            },
        }

    def load_state_dict(self, state: dict):
        """The carry of ``state_dict``'s population, with this population's layout (shards,
        slots, hyperparameters, retired members) set to match it."""
        parts, owners, carry = [], [], []
        for k in sorted(state["parts"], key=int):
            d = state["parts"][k]
            owner = np.asarray(d["owner"]).astype(np.int64)
            real = owner[owner >= 0]
            if real.size == 0 or real.max() >= self.size:
                raise CheckpointError("checkpoint: a shard holds no known member")
            # phantom slots take a real member's hyperparameters: they are frozen
            slots = [int(m) if m >= 0 else int(real[0]) for m in owner]
            devices = member_devices()
            if len(slots) % devices:
                raise CheckpointError(
                    f"checkpoint: a program of {len(slots)} slots does not split over "
                    f"{devices} devices; resume with --devices set to a divisor of "
                    f"{len(slots)}, or pass --fresh"
                )
            p = Population([self.configs[m] for m in slots], [self.seeds[m] for m in slots])
            template = p.init()
            carry.append(tree_from(template, d["carry"], f"checkpoint shard {k}"))
            p.floor = int(d["floor"])
            parts.append(p)
            owners.append(owner)
        retired = []
        for k in sorted(state["retired"], key=int):
            d = state["retired"][k]
            info = ChunkInfo(**jax.tree.map(np.asarray, d["info"]), elapsed_s=0.0)
            owner = np.asarray(d["owner"]).astype(np.int64)
            n = len(owner)
            ref = jax.tree.map(
                lambda x: np.zeros((n,) + x.shape[1:], x.dtype),  # noqa: B023
                fetch(parts[0].program.policy_params(carry[0])),
            )
            retired.append((owner, info, tree_from(ref, d["params"], "checkpoint retired")))
        seen = np.concatenate(owners + [r[0] for r in retired])
        if sorted(seen[seen >= 0].tolist()) != list(range(self.size)):
            raise CheckpointError("checkpoint: its slots do not hold each member exactly once")
        self.parts, self.owner, self.retired = parts, owners, retired
        self.program = parts[0].program
        if min(len(parts), MAX_THREADS) != self._pool._max_workers:
            self._pool = _threads(len(parts))
        return [jax.tree.map(jnp.asarray, c) for c in carry]

    def result(self, carry, elapsed: float, complete: bool, chunks: int) -> PopulationResult:
        parts = [
            jax.tree.map(np.asarray, fetch(p.program.policy_params(c)))
            for p, c in zip(self.parts, carry)
        ] + [r[2] for r in self.retired]
        rows = self._member_rows()
        params = jax.tree.map(lambda *xs: np.concatenate(xs)[rows], *parts)
        info = self.view(carry, elapsed)
        return _result(self, info, params, complete, chunks, {"shards": len(self.parts)})

    def greedy_fn(self):
        return self.parts[0].greedy_fn_for(stacked_hyper(self.program, self.configs))


def plan_swaps(active: list[np.ndarray]) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Swaps ``((shard, slot), (shard, slot))`` that even out the shards' counts of active
    slots: while the busiest shard has at least two more than the idlest shard that has an
    inactive slot, one of its active slots trades places with that inactive slot."""
    active = [a.astype(bool).copy() for a in active]
    swaps = []
    if len(active) < 2:
        return swaps
    while True:
        counts = [int(a.sum()) for a in active]
        i = int(np.argmax(counts))
        free = [j for j, a in enumerate(active) if (~a).any()]
        if not free:
            return swaps
        j = min(free, key=lambda j: counts[j])
        if counts[i] - counts[j] <= 1:
            return swaps
        s = int(np.flatnonzero(active[i])[-1])
        t = int(np.flatnonzero(~active[j])[0])
        active[i][s], active[j][t] = False, True
        swaps.append(((i, s), (j, t)))


def _swap_rows(tree_a, s: int, tree_b, t: int):
    """Row ``s`` of every leaf of ``tree_a`` traded with row ``t`` of ``tree_b``, in NumPy:
    swaps happen between the CPU's member-by-member shards, where a carry is host memory,
    and JAX's eager indexing would compile a small program per leaf and slot (seconds of
    compiling at a run's first swap)."""
    leaves_a, treedef = jax.tree.flatten(tree_a)
    out_a, out_b = (
        [np.array(x) for x in fetch(leaves)] for leaves in (leaves_a, jax.tree.leaves(tree_b))
    )
    for a, b in zip(out_a, out_b):
        a[s], b[t] = b[t].copy(), a[s].copy()
    unflat = lambda leaves: jax.tree.unflatten(treedef, [jnp.asarray(x) for x in leaves])  # noqa: E731
    return unflat(out_a), unflat(out_b)
