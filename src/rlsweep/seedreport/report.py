"""``rlsweep report``: rerun the seed report's grid and write a self-contained HTML report.

The grid is the seed study's eight presets (``rlsweep.presets``: DQN mean / max, REINFORCE with and without
the TD(0) baseline, on CartPole-v1 and Acrobot-v1). Runs live in ``OUT/runs/`` keyed by
their configuration hash: a finished run is reused, so an interrupted report resumes and a
rerun trains only what is missing. Configurations that share their static fields train
together in one compiled program. The page itself is ``rlsweep.seedreport.page``'s, which
reads runs and never trains.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from rlsweep import tune
from rlsweep.algos.base import from_dict
from rlsweep.analysis.plots import plot_parallel_coordinates
from rlsweep.analysis.sequential import Design
from rlsweep.analysis.until_decided import combined, seeds_available, until_decided
from rlsweep.config import ConfigError
from rlsweep.credentials import mask
from rlsweep.experiment import (
    default_run_name,
    efficiency_line,
    group_by_program,
    in_turn,
    is_finished_run,
    load_run,
    save_run,
    train_together,
)
from rlsweep.presets import REPORT_GRID, load_preset
from rlsweep.seedreport import claims as claims_mod
from rlsweep.seedreport.page import ENV_PREFIX, Experiment, write_report
from rlsweep.workers import Shared, open_queue, storage_errors, work

QUICK = dict(episodes=100, seeds=3, hidden_cap=64, eval_episodes=5)

# ``--controls``: each DQN aggregation trained with the other's tuned hyperparameters, so
# that the aggregation's effect can be read at fixed hyperparameters (claims.SEED_CLAIMS
# names them): (the control's suffix, the preset whose fields it takes, its aggregation)
CONTROLS = (
    ("dqn-max-on-mean-hp", "dqn-mean", "max"),
    ("dqn-mean-on-max-hp", "dqn-max", "mean"),
)


def control_presets(envs: list[str]) -> list[tuple[str, dict]]:
    """The control runs' names and fields, for each task of ``envs``."""
    out = []
    for env in envs:
        prefix = ENV_PREFIX[env]
        for suffix, source, aggregation in CONTROLS:
            fields = {**load_preset(f"{prefix}-{source}"), "aggregation": aggregation}
            out.append((f"{prefix}-{suffix}", fields))
    return out


def report_experiments(
    envs: list[str] | None = None,
    episodes: int | None = None,
    seeds: int | None = None,
    quick: bool = False,
    eval_episodes: int | None = None,
    precision: str = "fp32",
    controls: bool = False,
) -> list[Experiment]:
    """The grid's configurations: presets, with the budget overrides (and the matrix
    products' precision) applied. ``controls``: and each DQN aggregation with the other's
    tuned hyperparameters (``CONTROLS``), after the grid."""
    envs = envs or list(ENV_PREFIX)
    for e in envs:
        if e not in ENV_PREFIX:
            raise ConfigError(
                f"--envs: {e!r} is not in the report's grid; choose from: {', '.join(ENV_PREFIX)}"
            )
    out = []
    grid = [(name, load_preset(name)) for name in REPORT_GRID]
    if controls:
        grid += control_presets(envs)
    for name, fields in grid:
        if fields["env"] not in envs:
            continue
        if quick:
            fields.update(
                episodes=QUICK["episodes"],
                seeds=QUICK["seeds"],
                eval_episodes=QUICK["eval_episodes"],
                hidden_dim=min(fields.get("hidden_dim", 128), QUICK["hidden_cap"]),
            )
        if episodes is not None:
            fields["episodes"] = episodes
        if seeds is not None:
            fields["seeds"] = seeds
        if eval_episodes is not None:
            fields["eval_episodes"] = eval_episodes
        if precision != "fp32":
            fields["precision"] = precision
        out.append(Experiment(name, from_dict(fields, source=f"report run {name!r}")))
    return out


def run_report(
    out: str | Path,
    experiments: list[Experiment],
    *,
    band: str = "std",
    progress: bool = True,
    should_stop: Callable[[], bool] | None = None,
    title_note: str = "",
    log: Callable[[str], None] = print,
    sweeps: list[str | Path] | None = None,
    checkpoint_every: float = 60.0,
    fresh: bool = False,
    wandb=None,
    design: Design | None = None,
    budget: float | None = None,
    shared: Shared | None = None,
) -> Path | None:
    """Train what is missing, then write ``OUT/index.html``. Returns its path, or None if
    stopped before every run finished (finished runs are kept; rerun to resume).
    ``wandb``: a ``tracking.WandbSettings`` for the runs trained (reused runs are not
    logged again).

    ``design`` (``report --until-decided``): the experiments hold the design's first look
    of seeds; the claims' rows are then one family tested look by look
    (``analysis.until_decided``), each look training more seeds only for the runs an open
    row reads (``RUN/more/seeds-a-b``, in compiled programs as the grid's runs are), until
    every row is decided or closed, or ``budget`` (seconds) would be overrun. The page
    shows each row as the look that closed it saw it, with its looks.

    ``shared`` (``report --storage``): the grid's programs are a queue that every worker
    given the same grid and ``out`` works (``train_configs``); the worker that finishes
    the last program writes the page, and the others return its path unwritten."""
    if shared is not None and design is not None:
        raise ConfigError(
            "--until-decided with --storage is not built: each look reads the one before, "
            "so run the looks on one machine"
        )
    opts = dict(progress=progress, should_stop=should_stop, log=log,
                checkpoint_every=checkpoint_every, fresh=fresh, wandb=wandb)  # fmt: skip
    trained = train_experiments(out, experiments, shared=shared, **opts)
    if trained is None:
        return None
    runs, meta = trained
    if shared is not None:
        if not shared.last:
            log("every program is done; the worker that finished the last one writes the page")
            return Path(out) / "index.html"
        meta["workers"] = shared.workers
    meta["note"] = title_note
    sequential = None
    if design is not None:
        t0 = time.perf_counter()
        sequential = until_decided(
            runs, claims_mod.sequential_reader(), design,
            lambda items: train_configs(items, **opts) is not None, log=log, budget=budget,
        )  # fmt: skip
        if should_stop is not None and should_stop():
            return None
        runs = {name: combined(r, seeds_available(r)) for name, r in runs.items()}
        meta["training_time_s"] += time.perf_counter() - t0
    fig_dir = Path(out) / "figures"
    sections = [sweep_section(Path(d), fig_dir) for d in sweeps or []]
    return write_report(Path(out), experiments, runs, band=band, meta=meta, sweeps=sections,
                        sequential=sequential)  # fmt: skip


def train_experiments(
    out: str | Path,
    experiments: list[Experiment],
    *,
    progress: bool = True,
    should_stop: Callable[[], bool] | None = None,
    log: Callable[[str], None] = print,
    checkpoint_every: float = 60.0,
    fresh: bool = False,
    wandb=None,
    on_program: Callable[[], Callable] | None = None,
    shared: Shared | None = None,
) -> tuple[dict[str, Any], dict[str, Any]] | None:
    """The finished run of every experiment, by name, and the training's figures: runs
    found in ``OUT/runs/`` are reused, the others trained, one program per shape. None if
    stopped first. ``on_program()``: a fresh chunk callback for each program trained
    (``rlsweep study``'s whole-study progress bar). ``shared``: the programs are shared
    with other workers (``train_configs``)."""
    out = Path(out)
    runs_dir = out / "runs"
    # two experiments of one configuration (a tuned pick equal to the preset) share a run
    unique: dict[str, list[Experiment]] = {}
    for ex in experiments:
        unique.setdefault(default_run_name(ex.config), []).append(ex)
    finished = {name for name in unique if is_finished_run(runs_dir / name)}
    if finished:
        log(f"reusing {len(finished)} finished run(s) from {runs_dir}")
    # a queue is named after all its programs, so that every worker joins the same one
    todo = [name for name in unique if shared is not None or name not in finished]
    t0 = time.perf_counter()
    results = train_configs(
        [(unique[name][0].config, runs_dir / name) for name in todo],
        progress=progress, should_stop=should_stop, log=log,
        checkpoint_every=checkpoint_every, fresh=fresh, wandb=wandb, on_program=on_program,
        shared=shared,
    )  # fmt: skip
    if results is None:
        return None
    trained = dict(zip(todo, results))
    runs: dict[str, Any] = {}
    for name, exs in unique.items():
        run = trained[name] if name in trained else load_run(runs_dir / name)
        for ex in exs:
            runs[ex.name] = run
    reused = sum(len(unique[name]) for name in finished)
    meta = {"training_time_s": time.perf_counter() - t0, "reused": reused}
    return runs, meta


def train_configs(
    items: list[tuple[Any, Path]],
    *,
    progress: bool = True,
    should_stop: Callable[[], bool] | None = None,
    log: Callable[[str], None] = print,
    checkpoint_every: float = 60.0,
    fresh: bool = False,
    wandb=None,
    on_program: Callable[[], Callable] | None = None,
    shared: Shared | None = None,
) -> list[Any] | None:
    """Train each ``(config, folder)``, the configurations that share their static fields
    in one compiled program, each program checkpointed beside its first run's folder;
    the next program compiles in a thread of its own while one trains
    (``experiment.in_turn``). Returns the finished runs in order, or None if stopped first
    (the programs finished are saved; rerun to resume).

    ``shared``: the programs are a queue in ``shared.storage`` (``workers.work``) that
    every worker given the same items works: each program trains once, in whichever
    worker takes it, into the folders every worker must share; a finished folder is not
    trained again. Every worker returns once every program is done."""
    if not items:
        return []
    groups = group_by_program([cfg for cfg, _ in items])
    log(
        f"{'sharing' if shared else 'training'} {len(items)} run(s) in {len(groups)} compiled program(s)"
    )
    opts = dict(progress=progress, should_stop=should_stop, log=log,
                checkpoint_every=checkpoint_every, fresh=fresh, wandb=wandb,
                on_program=on_program)  # fmt: skip
    if shared is None:
        out: list[Any] = [None] * len(items)

        def unfinished(g):  # the next program's configurations still to train
            cfgs = [cfg for cfg, path in (items[i] for i in g) if not is_finished_run(path)]
            return (cfgs,) if cfgs else None

        for _, g in in_turn(groups, unfinished):
            results = _train_program([items[i] for i in g], **opts)
            if results is None:
                return None
            for i, r in zip(g, results):
                out[i] = r
        return out
    tasks = ["+".join(items[i][1].name for i in g) for g in groups]

    def do(task: str) -> bool:
        todo = [items[i] for i in groups[tasks.index(task)] if not is_finished_run(items[i][1])]
        return not todo or _train_program(todo, **opts) is not None

    folder = items[0][1].parent
    folder.mkdir(parents=True, exist_ok=True)
    with storage_errors(shared.storage):
        queue = open_queue(shared.storage, tasks, folder, shared.heartbeat)
        log(f"queue {queue.study_name} in {mask(shared.storage)}")
        last = work(queue, tasks, do, heartbeat=shared.heartbeat, should_stop=should_stop,
                    log=log, claims=folder / f".{queue.study_name}.claims")  # fmt: skip
        if last is None:
            return None
        shared.last = last
        shared.workers = len(
            {t.user_attrs.get("worker") for t in queue.get_trials(states=(TrialState.COMPLETE,))}
        )
    missing = [str(path) for _, path in items if not is_finished_run(path)]
    if missing:
        raise ConfigError(
            f"the queue's programs are done but {missing[0]!r} is not a finished run: every "
            "worker must write one folder they share"
        )
    return [load_run(path) for _, path in items]


def _train_program(
    items: list[tuple[Any, Path]],
    *,
    progress: bool,
    should_stop: Callable[[], bool] | None,
    log: Callable[[str], None],
    checkpoint_every: float,
    fresh: bool,
    wandb,
    on_program: Callable[[], Callable] | None,
) -> list[Any] | None:
    """Train one program's ``(config, folder)`` items and save each run; None if stopped."""
    first = items[0][1]
    checkpoint = first.with_name(f"{first.name}.checkpoint")
    results = train_together(
        [cfg for cfg, _ in items],
        progress=progress,
        should_stop=should_stop,
        checkpoint=checkpoint if checkpoint_every > 0 else None,
        checkpoint_every=checkpoint_every,
        fresh=fresh,
        log=log,
        wandb=wandb,
        on_chunk=on_program() if on_program is not None else None,
    )
    for (_, path), r in zip(items, results):
        save_run(r, path, plot=r.complete)
    prog = results[0].summary.get("program", {})
    line = efficiency_line(results[0].summary)
    log(
        f"  {' + '.join(prog.get('runs', []))}: {prog.get('env_steps', 0):,} env steps "
        f"in {results[0].summary.get('train_time_s', 0):.0f} s" + (f"; {line}" if line else "")
    )
    if not all(r.complete for r in results):
        return None
    if should_stop is not None and should_stop():
        return None
    return results


def sweep_section(folder: Path, fig_dir: Path) -> dict[str, Any]:
    """Parallel-coordinates plot and best configuration of one tune folder (``study.db``)."""

    if not (folder / "study.db").is_file():
        raise ConfigError(f"--with-sweeps: {str(folder)!r} is not a tune folder (no study.db)")
    storage = f"sqlite:///{(folder / 'study.db').resolve()}"
    out = []
    for name in optuna.get_all_study_names(storage):
        study = optuna.load_study(study_name=name, storage=storage)
        complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
        if not complete:
            continue
        space = tune.study_space(study)
        slug = "sweep-" + "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
        plot_parallel_coordinates(study, fig_dir / f"{slug}.png", space)
        out.append(
            {
                "study": name,
                "file": f"figures/{slug}.png",
                "trials": len(complete),
                "best_value": study.best_value,
                "best_params": study.best_trial.params,
            }
        )
    return {"folder": str(folder), "studies": out}
