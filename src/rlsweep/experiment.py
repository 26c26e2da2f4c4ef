"""Runs: train a configuration on N seeds, evaluate it in Gymnasium, save the run folder
(its format: ``rlsweep.run_folder``, whose names are importable from here too).
"""

from __future__ import annotations

import datetime
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rlsweep import run_folder
from rlsweep.algos.base import from_dict
from rlsweep.config import BaseConfig, ConfigError, load_toml
from rlsweep.envs import check_env, has_jax_env, task_info
from rlsweep.envs.gym_eval import evaluate, has_gymnasium_twin
from rlsweep.envs.gym_host import check_gym_env
from rlsweep.monitor import Background, ProgressBar, TensorBoardLogger
from rlsweep.run_folder import (  # noqa: F401  (re-exported: part of rlsweep.experiment's API)
    RunResult,
    default_run_name,
    episodes_csv,
    is_finished_run,
    load_run,
    machine_info,
    package_versions,
    read_summary,
)
from rlsweep.storage import atomic_write  # noqa: F401  (re-exported)
from rlsweep.tracking import WandbLogger, WandbSettings


def train(
    config: BaseConfig,
    *,
    progress: bool = False,
    tensorboard: str | Path | None = None,
    should_stop: Callable[[], bool] | None = None,
    evaluate: bool = True,
    chunk_seconds: float = 1.0,
) -> RunResult:
    """Train ``config`` on seeds ``config.seed .. config.seed + config.seeds - 1`` at once.

    One compiled program trains every seed (vmapped on a GPU, one call per seed on a CPU);
    the final greedy policies are then evaluated in ``gymnasium.make(config.env)`` for
    ``config.eval_episodes`` episodes each.
    """
    return train_together(
        [config],
        progress=progress,
        tensorboard=tensorboard,
        should_stop=should_stop,
        evaluate=evaluate,
        chunk_seconds=chunk_seconds,
    )[0]


def engine_for(config: BaseConfig) -> str:
    """The engine that trains ``config``: ``"fused"`` (the whole run compiled around a JAX
    port of the environment) or ``"host"`` (Gymnasium stepped from Python around the same
    agent functions). ``backend = "auto"`` picks fused where a JAX port exists."""
    if config.backend == "fused" or (config.backend == "auto" and has_jax_env(config.env)):
        return "fused"
    return "host"


def check_trainable(config: BaseConfig) -> None:
    """Refuse, with a one-line ConfigError, an environment the chosen engine cannot train."""
    if engine_for(config) == "fused":
        check_env(config.env, config.algo)
    else:
        check_gym_env(config.env, config.algo)


def group_by_program(configs: list[BaseConfig]) -> list[list[int]]:
    """Indices of ``configs`` grouped by static key: each group trains as one program."""
    groups: dict[tuple, list[int]] = {}
    for i, c in enumerate(configs):
        groups.setdefault(c.static_key(), []).append(i)
    return list(groups.values())


def member_slices(configs: list[BaseConfig]) -> list[list[int]]:
    """The members of each configuration in a program of ``train_together``: its seeds,
    one member each, laid end to end in the order of the configurations."""
    out, start = [], 0
    for c in configs:
        out.append(list(range(start, start + c.seeds)))
        start += c.seeds
    return out


def train_together(
    configs: list[BaseConfig],
    *,
    progress: bool = False,
    tensorboard: str | Path | None = None,
    should_stop: Callable[[], bool] | None = None,
    evaluate: bool = True,
    chunk_seconds: float = 1.0,
    description: str | None = None,
    pad_to: int | None = None,
    checkpoint: str | Path | None = None,
    checkpoint_every: float = 60.0,
    fresh: bool = False,
    log: Callable[[str], None] | None = None,
    wandb: WandbSettings | None = None,
    freeze: Callable[[Any], list[int]] | None = None,
    on_chunk: Callable[[Any], None] | None = None,
) -> list[RunResult]:
    """Train several configurations that share their static fields in ONE compiled program
    (members = configurations x seeds) and split the results into one run each.

    ``wandb``: also log every seed to Weights & Biases (``rlsweep.tracking``); it and
    ``tensorboard`` write in a thread of their own beside the next chunk.

    ``checkpoint``: a file the population is saved to every ``checkpoint_every`` seconds
    (between chunks; the host engine's at an episode boundary of every member, see
    ``engine.host``) and resumed from, exactly, when it exists (``fresh``: discard it
    first); removed once training completes.

    ``freeze(info)``: after each chunk, the members (indices into configurations x seeds,
    in order) that stop where they are: tune's pruned trials. ``on_chunk(info)``: one more
    callback after each chunk (the whole population's view).

    A population that would not fit in memory (``engine.population.PopulationTooLarge``:
    its carry, exact from the init's shapes, and its chunk programs' temporaries as XLA
    reports them) trains as programs of as many members as fit, one after another
    (``_train_in_parts``); the log says how it split them."""
    for c in configs:
        c.validate()
        check_trainable(c)
    if wandb is not None:
        wandb.check()
    kw = dict(progress=progress, tensorboard=tensorboard, should_stop=should_stop,
              evaluate=evaluate, chunk_seconds=chunk_seconds, description=description,
              checkpoint=checkpoint, checkpoint_every=checkpoint_every, fresh=fresh, log=log,
              wandb=wandb, on_chunk=on_chunk)  # fmt: skip
    from rlsweep.engine.population import PopulationTooLarge  # as _build_population

    try:
        return _train_program(configs, pad_to=pad_to, freeze=freeze, **kw)
    except PopulationTooLarge as too_large:
        if pad_to is not None or freeze is not None:  # a batch of trials is one program
            raise ConfigError(f"{too_large}: train fewer trials at once (--batch)") from None
        return _train_in_parts(configs, too_large, **kw)


def _train_program(
    configs: list[BaseConfig],
    *,
    progress: bool,
    tensorboard: str | Path | None,
    should_stop: Callable[[], bool] | None,
    evaluate: bool,
    chunk_seconds: float,
    description: str | None,
    pad_to: int | None,
    checkpoint: str | Path | None,
    checkpoint_every: float,
    fresh: bool,
    log: Callable[[str], None] | None,
    wandb: WandbSettings | None,
    freeze: Callable[[Any], list[int]] | None,
    on_chunk: Callable[[Any], None] | None,
) -> list[RunResult]:
    """``train_together`` of a population in one program. Of a population of several
    processes (``engine.distributed``), only the first shows progress, logs to TensorBoard
    and W&B and writes the checkpoint; every process returns the whole results."""
    t_start = time.perf_counter()
    engine, pop = _build_population(configs, pad_to)
    from rlsweep.engine.distributed import is_main  # as _build_population

    if not is_main():
        progress, tensorboard, wandb = False, None, None
    if hasattr(pop, "check_memory"):  # before any writer starts: its carry's bytes
        pop.check_memory()
    slices = member_slices(configs)
    member_seeds = [s for c in configs for s in range(c.seed, c.seed + c.seeds)]
    ckpt_kwargs: dict[str, Any] = {}
    if checkpoint is not None:
        member_cfgs = [c for c in configs for _ in range(c.seeds)]
        ckpt_kwargs = _checkpointing(
            pop, Path(checkpoint), member_cfgs, member_seeds, pad_to, checkpoint_every, fresh, log
        )
    start = None  # a resumed run's TensorBoard writes on from its checkpoint
    if tensorboard is not None and "resume" in ckpt_kwargs:
        start = pop.view(ckpt_kwargs["resume"]["carry"], 0.0)
    callbacks, closers, trackers = _wire_writers(
        pop, configs, slices, member_seeds, progress=progress, description=description,
        tensorboard=tensorboard, wandb=wandb, start=start,
    )  # fmt: skip
    if on_chunk is not None:
        callbacks.insert(0, on_chunk)
    host_s = [0.0]  # what the chunk loop waited for the host between chunks

    def every_chunk(info) -> None:
        t0 = time.perf_counter()
        for cb in callbacks:
            cb(info)
        host_s[0] += time.perf_counter() - t0

    try:
        try:
            res = pop.run(
                on_chunk=every_chunk,
                should_stop=should_stop,
                chunk_seconds=chunk_seconds,
                freeze=freeze,
                **ckpt_kwargs,
            )
        finally:
            for close in closers:
                close()
    except BaseException:
        for wl in trackers:
            wl.finish(failed=True)
        raise
    if checkpoint is not None and res.complete and is_main():
        Path(checkpoint).unlink(missing_ok=True)
    eval_all, eval_time = None, 0.0
    if evaluate and res.complete and max(c.eval_episodes for c in configs) > 0:
        eval_all, eval_time = _evaluate(pop, res, max(c.eval_episodes for c in configs))
    times = dict(eval_time=eval_time, wall_time=time.perf_counter() - t_start)
    results = _split_results(configs, slices, member_seeds, res, pop, engine, eval_all, times,
                             host_s[0])  # fmt: skip
    for wl, r in zip(trackers, results):
        wl.finish(r.summary)
    return results


def _train_in_parts(configs: list[BaseConfig], too_large, **kw) -> list[RunResult]:
    """``train_together`` of a population too large for memory: its members (configurations
    x seeds, in order) in consecutive parts of as many as fit, each part trained as a
    population of its own (a configuration's seeds in a part are one configuration of
    its seeds), then each configuration's parts laid end to end. Members are independent,
    so a member trains the same in any part.

    With a ``checkpoint``, each part checkpoints to ``CHECKPOINT.partK`` and a finished
    part's runs are kept in ``CHECKPOINT.partK.runs/`` until the whole population is done,
    so a stopped population resumes at its part. Stopped, each configuration's result
    holds the seeds trained so far, and is not complete."""
    fit = too_large.fit
    if fit < 1:
        raise ConfigError(f"{too_large}: one member does not fit")
    members = [(i, s) for i, c in enumerate(configs) for s in range(c.seed, c.seed + c.seeds)]
    parts = []
    for a in range(0, len(members), fit):
        part: list[tuple[int, BaseConfig]] = []
        for i, s in members[a : a + fit]:
            if part and part[-1][0] == i:
                part[-1] = (i, part[-1][1].replace(seeds=part[-1][1].seeds + 1))
            else:
                part.append((i, configs[i].replace(seed=s, seeds=1)))
        parts.append(part)
    log = kw["log"] or _stderr
    log(f"{too_large}: training them as {len(parts)} programs of at most {fit} members, "
        "one after another")  # fmt: skip
    checkpoint = kw.pop("checkpoint")
    description = kw.pop("description") or configs[0].label
    pieces: list[list[RunResult]] = [[] for _ in configs]
    kept, programs = [], []
    complete = True
    for k, part in enumerate(parts):
        ckpt = keep = None
        if checkpoint is not None:
            ckpt = Path(checkpoint).with_name(f"{Path(checkpoint).name}.part{k + 1}")
            keep = ckpt.with_name(f"{ckpt.name}.runs")
            kept.append(keep)
        if (
            keep is not None
            and not kw["fresh"]  # fresh: every part trains again
            and all(is_finished_run(keep / str(j)) for j in range(len(part)))
        ):
            results = [load_run(keep / str(j)) for j in range(len(part))]
        else:
            results = train_together(
                [c for _, c in part], checkpoint=ckpt,
                description=f"{description} (part {k + 1} of {len(parts)})", **kw,
            )  # fmt: skip
            if keep is not None and all(r.complete for r in results) and _writes():
                for j, r in enumerate(results):
                    save_run(r, keep / str(j), plot=False)
        for (i, _), r in zip(part, results):
            pieces[i].append(r)
        programs.append(results[0].summary.get("program", {}))
        stop = kw["should_stop"]
        if not all(r.complete for r in results) or (stop is not None and stop()):
            complete = k == len(parts) - 1 and all(r.complete for r in results)
            break
    names = [default_run_name(c) for c in configs]
    steps = sum(p.get("env_steps", 0) for p in programs)
    seconds = sum(p.get("env_steps", 0) / p["env_steps_per_s"] for p in programs
                  if p.get("env_steps_per_s"))  # fmt: skip
    merged = []
    for k, (c, rs) in enumerate(zip(configs, pieces)):
        program = {
            **(programs[0] if programs else {}),
            "members": len(members),
            "programs": len(parts),
            "members_per_program": fit,
            "runs": names,
            "shared_with": [n for j, n in enumerate(names) if j != k],
            "env_steps": steps,
            "env_steps_per_s": steps / seconds if seconds else None,
        }
        merged.append(merge_parts(c, rs, complete, program))
    if complete and _writes():
        for keep in kept:
            shutil.rmtree(keep, ignore_errors=True)
    return merged


def _writes() -> bool:
    """Whether this process writes files: the only one, or the first of a population of
    several processes (``engine.distributed``)."""
    from rlsweep.engine.distributed import is_main  # JAX: only where something trains

    return is_main()


def merge_parts(config: BaseConfig, parts: list[RunResult], complete: bool, program: dict):
    """One configuration's run from its parts (``_train_in_parts``), seeds end to end;
    ``program``: its summary's account of the programs it trained in."""
    names = set.intersection(*(set(r.metrics) for r in parts)) if parts else set()

    def cat(get, empty):
        return np.concatenate([get(r) for r in parts]) if parts else empty

    shape = (0, config.episodes)
    evals = None
    if parts and all(r.eval_returns is not None for r in parts):
        evals = cat(lambda r: r.eval_returns, None)
    r = RunResult(
        config=config,
        seeds=[s for p in parts for s in p.seeds],
        returns=cat(lambda r: r.returns, np.zeros(shape, np.float32)),
        lengths=cat(lambda r: r.lengths, np.zeros(shape, np.int32)),
        end_steps=cat(lambda r: r.end_steps, np.zeros(shape, np.int64)),
        metrics={k: cat(lambda r, k=k: r.metrics[k], None) for k in names},
        params=[x for p in parts for x in p.params],
        eval_returns=evals,
        summary={},
        diverged=cat(lambda r: np.asarray(r.diverged, bool), np.zeros(0, bool)),
    )
    rows = [row for p in parts for row in p.summary.get("per_seed", [])]
    times = {k: sum(p.summary.get(f"{k}_s") or 0.0 for p in parts)
             for k in ("compile_time", "train_time", "eval_time", "wall_time")}  # fmt: skip
    r.summary = summarise(
        r,
        episodes_done=np.array([row["episodes_done"] for row in rows], np.int64),
        total_steps=np.array([row["env_steps"] for row in rows], np.int64),
        complete=complete,
        **times,
    )
    r.summary["program"] = program
    return r


_PREPARING: list = []  # the one thread that compiles programs ahead (``prepare``)


def prepare(configs: list[BaseConfig], pad_to: int | None = None):
    """Start compiling the programs ``train_together(configs, pad_to=pad_to)`` will train,
    in a thread of its own, and return its future (the host engine's compiled steps are
    left to the real call). A caller that trains several programs one after another calls
    it for the next before training the current one, so that the next one's compile
    overlaps this one's training (``seedreport.report.train_configs``, and a sweep's batch
    of several shapes, ``tune``). Nothing is announced and nothing written; an error (a
    configuration the real call will refuse) is left in the future, for the real call to
    raise."""
    if not _PREPARING:
        from concurrent.futures import ThreadPoolExecutor

        _PREPARING.append(ThreadPoolExecutor(1, thread_name_prefix="rlsweep-prepare"))

    def build():
        for c in configs:
            c.validate()
            check_trainable(c)
        if all(engine_for(c) == "fused" for c in configs):
            _build_population(configs, pad_to)[1].prepare()

    return _PREPARING[0].submit(build)


def in_turn(groups: list, next_of: Callable[[Any], tuple | None]):
    """Yield ``(k, group)`` for each of ``groups``, one after the other, the next group's
    programs compiling in a thread of its own while the caller trains this one: before it
    yields group ``k`` it waits for the compile started for it (rather than compile it a
    second time; an error is the real call's to raise) and starts ``prepare(*next_of(
    groups[k + 1]))``, nothing where ``next_of`` gives None (nothing left to train)."""
    ahead = None
    for k, group in enumerate(groups):
        if ahead is not None:
            ahead.exception()
        nxt = next_of(groups[k + 1]) if k + 1 < len(groups) else None
        ahead = prepare(*nxt) if nxt else None
        yield k, group


def _build_population(configs: list[BaseConfig], pad_to: int | None):
    """``(engine, population)`` of the members configurations x seeds, in order."""
    engines = {engine_for(c) for c in configs}
    if len(engines) > 1:
        raise ConfigError("configurations trained together must use one engine (backend)")
    engine = engines.pop()
    member_cfgs = [c for c in configs for _ in range(c.seeds)]
    member_seeds = [s for c in configs for s in range(c.seed, c.seed + c.seeds)]
    # the engine (Flax, Optax: 0.4 s) loads when training, not when a run is only read
    from rlsweep import compile_cache
    from rlsweep.engine.host import HostPopulation
    from rlsweep.engine.population import make_population

    compile_cache.enable()  # a program compiled by an earlier process loads from disk
    if engine == "host":
        return engine, HostPopulation(member_cfgs, member_seeds, pad_to=pad_to)
    return engine, make_population(member_cfgs, member_seeds, pad_to=pad_to)


def _wire_writers(pop, configs, slices, member_seeds, *, progress, description, tensorboard,
                  wandb, start):  # fmt: skip
    """``(callbacks, closers, trackers)``: the progress bar, and TensorBoard and W&B
    writers (one per run) handed each chunk in a thread of their own beside the next
    chunk (``monitor.Background``). ``start``: a resumed run's view at its checkpoint,
    from which TensorBoard writes on."""
    callbacks: list[Callable] = []
    closers: list[Callable] = []
    if progress:
        label = description or (
            configs[0].label
            if len(configs) == 1
            else " + ".join(c.variant for c in configs) + f" · {configs[0].env}"
        )
        bar = ProgressBar(sum(c.episodes * c.seeds for c in configs), label)
        callbacks.append(bar)
        closers.append(bar.close)
    writers: list[Callable] = []
    writer_closers: list[Callable] = []
    if tensorboard is not None:
        for c, idx in zip(configs, slices):
            tb = TensorBoardLogger(
                tensorboard,
                [member_seeds[i] for i in idx],
                default_run_name(c),
                start=None if start is None else start.take(idx),
            )
            writers.append(lambda info, tb=tb, idx=idx: tb(info.take(idx)))
            writer_closers.append(tb.close)
    trackers = []
    if wandb is not None:
        for c, idx in zip(configs, slices):
            wl = WandbLogger(wandb, c, [member_seeds[i] for i in idx], default_run_name(c))
            trackers.append(wl)
            writers.append(lambda info, wl=wl, idx=idx: wl(info.take(idx)))
    if writers:
        background = Background(writers)
        callbacks.append(background)
        closers += [background.close, *writer_closers]
    return callbacks, closers, trackers


def _split_results(configs, slices, member_seeds, res, pop, engine, eval_all, times: dict,
                   host_s: float) -> list[RunResult]:  # fmt: skip
    """One ``RunResult`` per configuration from the population's result, each with its
    summary and what it shared the program with."""
    from rlsweep.engine.population import engine_path  # as _build_population

    names = [default_run_name(c) for c in configs]
    if engine == "host":
        path = {"path": "host", "backend": "cpu", "independent_of_population": False}
    else:
        path = engine_path(pop)
    results = []
    for k, (c, idx) in enumerate(zip(configs, slices)):
        ev = None
        if eval_all is not None and c.eval_episodes > 0:
            ev = eval_all[idx, : c.eval_episodes]
        r = RunResult(
            config=c,
            seeds=[member_seeds[i] for i in idx],
            returns=res.returns[idx],
            lengths=res.lengths[idx],
            end_steps=res.end_steps[idx],
            metrics={m: v[idx] for m, v in res.metrics.items()},
            params=[res.member_params(i) for i in idx],
            eval_returns=ev,
            summary={},
            diverged=res.diverged[idx],
        )
        r.summary = summarise(
            r,
            episodes_done=res.episodes_done[idx],
            total_steps=res.total_steps[idx],
            compile_time=res.compile_time_s,
            train_time=res.train_time_s,
            complete=res.complete,
            **times,
        )
        program_steps = int(res.total_steps.sum())
        r.summary["program"] = {
            "members": pop.size,
            "engine": engine,
            "engine_path": path,
            "shards": res.extra.get("shards", 1),  # programs it ran as (a CPU: one per member)
            "runs": names,
            "shared_with": [n for j, n in enumerate(names) if j != k],
            "env_steps": program_steps,
            "env_steps_per_s": program_steps / res.train_time_s if res.train_time_s else None,
            # seconds the chunk loop waited between chunks for the progress bar and for
            # handing the writers (TensorBoard, W&B) their copy of the chunk
            "host_callbacks_s": host_s,
            # what the program computed beside what its members needed (see
            # docs/scaling.md, "Members that finish early")
            "efficiency": res.extra.get("efficiency"),
        }
        results.append(r)
    return results


def _checkpointing(pop, path: Path, cfgs, seeds, pad_to, every: float, fresh: bool, log):
    """``Population.run`` keywords that save to ``path`` and resume from it."""
    from rlsweep.engine import checkpoint as ckpt  # as _build_population
    from rlsweep.engine.distributed import is_main

    key = ckpt.population_key(cfgs, seeds, pad_to)

    def save(carry, loop) -> None:
        state = {"population": pop.state_dict(carry), "loop": loop}  # every process: gathered
        if is_main():
            ckpt.save(path, key, state)

    out: dict[str, Any] = {"checkpoint_every": every, "checkpoint": save}
    if fresh and is_main():
        path.unlink(missing_ok=True)
    if path.exists():
        state = ckpt.load(path, key)
        carry = pop.load_state_dict(state["population"])
        out["resume"] = {"carry": carry, **state["loop"]}
        info = pop.view(carry, 0.0)
        (log or _stderr)(
            f"resumed from checkpoint {path}: {int(info.episodes_done.sum())} of "
            f"{info.returns.size} member-episodes done (episodes "
            f"{int(info.episodes_done.min())}-{int(info.episodes_done.max())} per seed)"
        )
    return out


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


def efficiency_line(summary: dict) -> str | None:
    """One line on what a run's program computed, or None where it is not measured."""
    e = (summary.get("program") or {}).get("efficiency")
    if not e or e.get("population_efficiency") is None:
        return None
    line = (
        f"population efficiency {e['population_efficiency']:.0%} (useful / computed "
        f"member-steps), core utilisation {e['core_utilisation']:.0%}"
    )
    moved = e.get("members_moved", 0)  # members that changed shards: forced shards only
    return line + f", {moved} member move(s) between shards" if moved else line


def _evaluate(pop, res, episodes: int) -> tuple[np.ndarray | None, float]:
    """Greedy returns after training: in Gymnasium where it has the task, else in the
    JAX environment trained on (``gym_eval.evaluate``); none for the probes."""
    from rlsweep.envs import PROBES  # as _build_population: a run is read without JAX

    env_id = pop.configs[0].env
    if env_id in PROBES:
        return None, 0.0
    t0 = time.perf_counter()
    greedy = pop.greedy_fn()
    params = res.params
    returns = evaluate(env_id, lambda obs: greedy(params, obs), pop.seeds, episodes)
    return returns, time.perf_counter() - t0


def summarise(
    r: RunResult,
    *,
    episodes_done,
    total_steps,
    compile_time: float,
    train_time: float,
    eval_time: float,
    wall_time: float,
    complete: bool,
) -> dict[str, Any]:
    # SciPy's stats (a second of import) load with the first summary, after the training
    from rlsweep.analysis import stats

    cfg = r.config
    info = task_info(cfg.env)
    n_last = min(100, cfg.episodes)
    last = stats.last_mean(r.returns, n_last)
    reg = stats.regret(r.returns, info.g_max) if info.g_max is not None else None
    per_seed = []
    for i, s in enumerate(r.seeds):
        row = {
            "seed": s,
            "episodes_done": int(episodes_done[i]),
            "env_steps": int(total_steps[i]),
            "diverged": bool(r.diverged[i]),
            f"mean_return_last{n_last}": float(last[i]),
            "regret": None if reg is None else float(reg[i]),
        }
        if r.diverged[i]:
            row["diverged_at_episode"] = int(episodes_done[i]) + 1
        if r.eval_returns is not None:
            row["eval_mean_return"] = float(r.eval_returns[i].mean())
            row["eval_std_return"] = _std(r.eval_returns[i])
        per_seed.append(row)
    ok = ~r.diverged  # statistics across seeds leave diverged seeds out, and say so
    env_steps = int(np.sum(total_steps))
    summary: dict[str, Any] = {
        "rlsweep_summary_version": 1,
        "std_ddof": 1,  # every std below is the sample std (ddof=1)
        "config_hash": cfg.config_hash(),
        "algo": cfg.algo,
        "env": cfg.env,
        "variant": cfg.variant,
        "label": cfg.label,
        "precision": cfg.precision,  # the matrix products' (config key precision)
        "seeds": r.seeds,
        "episodes": cfg.episodes,
        "complete": complete,
        "diverged_seeds": [s for s, d in zip(r.seeds, r.diverged) if d],
        "last_n": n_last,
        f"mean_return_last{n_last}": _mean(last[ok]),
        f"std_return_last{n_last}": _std(last[ok]),
        "g_max": info.g_max,
        "mean_regret": None if reg is None else _mean(reg[ok]),
        "std_regret": None if reg is None else _std(reg[ok]),
        "per_seed": per_seed,
        "eval": None
        if r.eval_returns is None
        else {
            "episodes_per_seed": int(r.eval_returns.shape[1]),
            "env": "gymnasium.make" if has_gymnasium_twin(r.config.env) else "jax",
            "mean_return": float(r.eval_returns[ok].mean()) if ok.any() else None,
            "std_return": _std(r.eval_returns[ok].ravel()) if ok.any() else None,
        },
        "env_steps": env_steps,
        "wall_time_s": wall_time,
        "compile_time_s": compile_time,
        "train_time_s": train_time,
        "eval_time_s": eval_time,
        "env_steps_per_s": env_steps / train_time if train_time > 0 else None,
        "finished_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "versions": package_versions(),
        "machine": machine_info(),
    }
    return summary


def _mean(x: np.ndarray) -> float | None:
    return float(np.mean(x)) if len(x) else None


def _std(x: np.ndarray) -> float | None:
    """Sample std across seeds (ddof=1); 0 for one seed."""
    return float(np.std(x, ddof=1)) if len(x) > 1 else (0.0 if len(x) else None)


# ------------------------------------------------------------------------------------------
# Files (the run folder's format is rlsweep.run_folder's)
# ------------------------------------------------------------------------------------------


def save_run(r: RunResult, out: str | Path, *, plot: bool = True) -> Path:
    """``run_folder.save_run`` with the run's learning curve as its ``curve.png``
    (``plot``). Returns the folder's path."""
    return run_folder.save_run(r, out, figure=_curve if plot else None)


def _curve(r: RunResult, path: Path) -> None:
    from rlsweep.analysis.plots import plot_runs  # as ``summarise``'s stats

    plot_runs([r], path, title=r.config.label)


def run_experiment(
    config: BaseConfig,
    out: str | Path | None = None,
    *,
    overwrite: bool = False,
    fresh: bool = False,
    checkpoint_every: float = 60.0,
    **train_kwargs: Any,
) -> RunResult:
    """Train and save. ``out`` defaults to ``runs/<env>_<variant>_<config hash>``.

    A folder that already holds a finished run of the same configuration is reused (nothing
    is retrained); one that holds anything else is refused unless ``overwrite``. Training
    saves ``out/checkpoint`` every ``checkpoint_every`` seconds (0: never); a run of the
    same configuration that was killed or stopped resumes from it exactly, unless
    ``fresh`` or ``overwrite``.
    """
    config.validate()
    check_trainable(config)
    out = Path(out) if out is not None else Path("runs") / default_run_name(config)
    user_overwrite = overwrite
    if out.exists() and any(out.iterdir()) and not overwrite:
        prev = read_summary(out)
        if prev is not None and prev.get("config_hash") == config.config_hash():
            if prev.get("complete"):
                return load_run(out)  # finished already: nothing to train
            overwrite = True  # a stopped run of this same configuration: train it again
        elif prev is None and _same_config_file(out, config):
            overwrite = True  # killed before its summary was written: train it again
    if out.exists() and any(out.iterdir()) and not overwrite:
        if (out / "config.toml").is_file() or (out / "summary.json").is_file():
            raise ConfigError(
                f"--out {str(out)!r} already holds another run; choose another "
                "folder or pass --overwrite"
            )
        raise ConfigError(f"--out {str(out)!r} exists and is not empty; choose another folder")
    fresh = fresh or user_overwrite
    ckpt = out / "checkpoint" if checkpoint_every > 0 else None
    if ckpt is not None and _writes():  # a killed run's folder says what it holds
        atomic_write(out / "config.toml", config.to_toml())
    result = train_together(
        [config], checkpoint=ckpt, checkpoint_every=checkpoint_every, fresh=fresh, **train_kwargs
    )[0]
    if _writes():  # of several processes, the first writes the run folder
        save_run(result, out, plot=result.complete)
    return result


def _same_config_file(path: Path, config: BaseConfig) -> bool:
    try:
        return from_dict(load_toml(path / "config.toml")).config_hash() == config.config_hash()
    except (ConfigError, OSError):
        return False
