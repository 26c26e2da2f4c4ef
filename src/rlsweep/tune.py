"""Hyperparameter sweeps with Optuna: regret objective, batched trials, many workers.

A *batch* of K trials is asked from Optuna at once (ask-and-tell), grouped by their
shape-setting hyperparameters (hidden_dim, batch_size), and every group trains in ONE
compiled, vmapped program whose members are trials x seeds (the next group's program
compiling in a thread of its own while one trains); each trial is then told its
objective: the regret ``sum_e (G_max - G_e)`` averaged over seeds (docs/guide.md, "Tune").

Storage is an Optuna RDB URL: an SQLite file by default (nothing to set up), or
``postgresql://...`` so that any number of workers on any number of machines run the same
study. Every worker stops once the study holds the number of complete trials asked for.

Workers that die: a dead worker's trial is failed and enqueued once more by another worker
(``rlsweep.workers``, its heartbeats). A trial stopped by Ctrl-C / SIGTERM is likewise
failed and enqueued again.

Trial checkpoints (``checkpoint_dir``): each program of trials saves its whole state there
every ``checkpoint_every`` seconds and at a stop, in a file named after its members
(``group_checkpoint``). The retry of a killed or stopped trial asks for the same
parameters, so the same program finds its file and resumes from it, exactly, instead of
from episode 0. With several machines this needs a folder they share; elsewhere a retry
that lands on another machine, or with other trials beside it, starts afresh.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
import tomllib
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
import optuna
import tomli_w
from optuna.trial import TrialState

from rlsweep.algos.base import Param, from_dict
from rlsweep.analysis import stats
from rlsweep.config import BaseConfig, ConfigError, field_type
from rlsweep.envs import task_info
from rlsweep.experiment import group_by_program, in_turn, member_slices, train_together
from rlsweep.storage import atomic_write
from rlsweep.tracking import log_trial
from rlsweep.workers import (
    HEARTBEAT_S,
    WORKER,
    Heartbeat,
    beat,
    experimental_ok,
    fail_stale,
    opening,
    rdb_storage,
    requeue,
    tell,
)

TUNING_SEED_BASE = 10_000  # tuning seeds 10000, 10001, ... never overlap report seeds 0..


# Trials trained at once when --batch is not given (tune and study), from
# benchmarks/tune.py on a 2-core CPU (docs/benchmarks.md, "Tuning throughput"): DQN batch
# 4 ran 1.24x the trials per hour of batch 1 at 60 episodes (trials of one shape share a
# program and its compilation), but 0.80x at 20 episodes, where compiling the batch's
# programs of several member counts outweighs the training; so below CPU_BATCH_EPISODES
# (between the two budgets measured) DQN keeps batch 1. REINFORCE keeps batch 1 on a CPU:
# its batches of 4 and 16 ran 0.51x and 0.55x at 100 episodes, their programs of several
# members taking longer to compile than the training saves. On an accelerator, where a
# program of 16 trials' members costs about what one does, 16 (not measured until a GPU
# is lent: benchmarks/gpu_tune.sh).
CPU_BATCH = {"dqn": 4}
CPU_BATCH_EPISODES = 50


def default_batch(algo: str, episodes: int | None = None) -> int:
    """``--batch``'s default for trials of ``algo`` at ``episodes`` each (None: long)."""

    if jax.default_backend() != "cpu":
        return 16
    if episodes is not None and episodes < CPU_BATCH_EPISODES:
        return 1
    return CPU_BATCH.get(algo, 1)


def search_space(base: BaseConfig, overrides: dict[str, Any] | None = None) -> list[Param]:
    """The algorithm's default space for ``base`` (``Algorithm.space``; the seed study's
    for the built-in agents), with overrides from a TOML table: ``name = {low = .., high = .., log =
    true}``, ``name = {choices = [..]}``, or ``name = value`` to fix a value (then it is
    not searched). Int fields are searched over ints."""
    space = {p.name: p for p in base.algorithm.search_space(base)}
    ints = {f.name for f in base.fields() if field_type(f) == "int"}
    for name, spec in (overrides or {}).items():
        if name not in base.field_names() or name in ("algo", "env", "seeds", "seed"):
            raise ConfigError(f"search space: {name!r} is not a hyperparameter of {base.algo!r}")
        if not isinstance(spec, dict):
            space.pop(name, None)  # fixed: set on the base config instead
            continue
        unknown = set(spec) - {"low", "high", "log", "choices"}
        if unknown:
            raise ConfigError(
                f"search space: {name}: unknown key(s) {sorted(unknown)}; use "
                "low/high/log or choices"
            )
        if "choices" in spec:
            if not isinstance(spec["choices"], list) or not spec["choices"]:
                raise ConfigError(f"search space: {name}.choices must be a non-empty list")
            space[name] = Param(name, choices=tuple(spec["choices"]))
        else:
            try:
                low, high = float(spec["low"]), float(spec["high"])
            except (KeyError, TypeError, ValueError):
                raise ConfigError(f"search space: {name} needs numeric low and high") from None
            if not low < high or (spec.get("log") and low <= 0):
                raise ConfigError(
                    f"search space: {name}: need 0 < low < high for a log axis, "
                    f"low < high otherwise (got {low}, {high})"
                )
            space[name] = Param(name, low, high, bool(spec.get("log", False)), integer=name in ints)
    return list(space.values())


def load_space_file(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """A TOML file: top-level keys fix values of the base config; tables are axes."""
    data = load_toml_tables(path)
    fixed = {k: v for k, v in data.items() if not isinstance(v, dict)}
    return fixed, data


def load_toml_tables(path: str | Path) -> dict[str, Any]:

    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"search-space file {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"search-space file {str(path)!r} is not valid TOML: {e}") from None


def trial_config(base: BaseConfig, params: dict[str, Any]) -> BaseConfig:
    return base.replace(**params)


def objective_g_max(env_id: str) -> float:
    """The G_max of tune's regret: the task's best return, or 0 where none is known
    (Pendulum-v1, MinAtar, a user's task). Every trial of a study trains the same
    episodes, so regret against any constant ranks trials alike (it differs from the true
    regret by ``episodes x (G_max - 0)``): minimising it is maximising the returns summed
    over training."""
    g_max = task_info(env_id).g_max
    return 0.0 if g_max is None else float(g_max)


def objective_of(run) -> tuple[float | None, dict[str, Any], str | None]:
    """(objective, user attributes, failure reason) of a finished trial run."""
    reg = stats.regret(run.returns, objective_g_max(run.config.env))
    n_last = min(100, run.config.episodes)
    last = stats.last_mean(run.returns, n_last)
    attrs = {
        "seeds": run.seeds,
        "regret_per_seed": [float(x) for x in reg],
        f"mean_return_last{n_last}": float(np.mean(last)),
        "mean_return_last_per_seed": [float(x) for x in last],
        "env_steps": int(run.summary.get("env_steps", 0)),
        "wall_time_s": float(run.summary.get("wall_time_s", 0.0)),
        "program_members": int((run.summary.get("program") or {}).get("members", 0)),
    }
    if np.any(run.diverged):
        bad = [s for s, d in zip(run.seeds, run.diverged) if d]
        per = {p["seed"]: p.get("diverged_at_episode") for p in run.summary["per_seed"]}
        where = ", ".join(f"seed {s} at episode {per.get(s)}" for s in bad)
        return None, attrs, f"training diverged (non-finite loss or parameters): {where}"
    value = float(np.mean(reg))
    if not math.isfinite(value):
        return None, attrs, "non-finite regret"
    return value, attrs, None


def default_study_name(base: BaseConfig) -> str:
    """``<algo>-<variant>-<env>`` (``dqn-mean-CartPole-v1``): the variant part of the
    run names (``Algorithm.run_name``)."""
    return f"{base.algorithm.run_name(base)}-{base.env}"


def trial_seeded_tpe(seed: int, **kwargs):
    """Optuna's TPESampler, its random draws for trial n seeded with (``seed``, n).

    A plain seeded TPESampler seeds its generator once per process: a resumed sweep, or a
    second worker on the same storage, draws again the points the first process drew
    (every random start-up trial repeated). Seeded by the trial's number instead (each
    number is taken once in a storage), no two trials share a draw, and a sweep stopped
    and resumed asks the same points as one run through."""

    class TrialSeededTPE(optuna.samplers.TPESampler):
        def before_trial(self, study, trial) -> None:
            super().before_trial(study, trial)
            state = np.random.SeedSequence([seed, trial.number]).generate_state(2)
            # TPE's own draws, and its start-up trials' (Optuna's private generators: if a
            # version moves them, sweeps still run, seeded once per process, and
            # tests/test_tune.py's resumed-sweep test fails)
            for owner, s in ((self, state[0]), (getattr(self, "_random_sampler", None), state[1])):
                rng = getattr(getattr(owner, "_rng", None), "rng", None)
                if rng is not None:
                    rng.seed(int(s))

    return TrialSeededTPE(seed=seed, **kwargs)


def open_study(
    storage: str,
    name: str,
    sampler_seed: int,
    batch: int,
    heartbeat: int = HEARTBEAT_S,
    pruner=None,
):

    with experimental_ok():
        # constant_liar: trials asked together (a batch, or other workers' running trials)
        # are spread out instead of all landing on the same promising point.
        sampler = trial_seeded_tpe(sampler_seed, constant_liar=batch > 1, n_startup_trials=10)
    with opening(storage):
        return optuna.create_study(
            study_name=name,
            storage=rdb_storage(storage, heartbeat),
            sampler=sampler,
            pruner=pruner,
            direction="minimize",
            load_if_exists=True,
        )


def _counts(study) -> tuple[int, list[int]]:
    """(finished trials: complete or pruned, numbers of the finished and running ones). A
    pruned trial counts against ``--trials`` as in Optuna's ``n_trials``; a surplus trial
    (asked, then not wanted) does not."""

    trials = [
        t
        for t in study.get_trials(
            deepcopy=False, states=(TrialState.COMPLETE, TrialState.RUNNING, TrialState.PRUNED)
        )
        if not (t.state == TrialState.PRUNED and t.user_attrs.get("surplus"))
    ]
    done = sum(t.state != TrialState.RUNNING for t in trials)
    return done, sorted(t.number for t in trials)


PRUNERS = ("none", "median", "hyperband")
REPORTS_PER_TRIAL = 10  # intermediate regrets a trial reports over its budget


def report_interval(episodes: int) -> int:
    """Episodes between a trial's intermediate reports (``_Pruning``)."""
    return max(1, episodes // REPORTS_PER_TRIAL)


def make_pruner(name: str, episodes: int):
    """Optuna's pruner for ``--pruner``; steps are episodes (every seed of the trial past
    them), values the regret projected from those first episodes (``_Pruning``).

    - ``median``: stop a trial whose projected regret is worse than the median of the
      complete trials' at the same episode, once 5 trials are complete and after the
      first fifth of the budget (RL Zoo's MedianPruner settings, in episodes);
    - ``hyperband``: Hyperband over the episode budget, from one report interval up.
    """

    if name == "none":
        return optuna.pruners.NopPruner()
    if name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=episodes // 5)
    if name == "hyperband":
        return optuna.pruners.HyperbandPruner(
            min_resource=report_interval(episodes), max_resource=episodes, reduction_factor=3
        )
    raise ConfigError(f"--pruner {name!r}: choose from {', '.join(PRUNERS)}")


class _Pruning:
    """``freeze`` for ``train_together``: at every chunk boundary, each trial of a program
    reports, at each report milestone its seeds have all passed (``report_interval``), its
    regret projected to the whole budget at its pace so far (mean regret per episode of
    the first ``step`` episodes x the budget, averaged over seeds: at the last episode,
    the objective itself), and asks its pruner; a pruned trial is told PRUNED at once and
    its members are frozen where they are.

    Projected, not cumulative: Optuna's pruners compare a trial's best value over its
    steps with the others' at the current step, and a cumulative regret is best at the
    first step, so no trial would ever be pruned."""

    def __init__(self, study, trials, configs, log):

        self.study, self.trials, self.log = study, trials, log
        self.members = member_slices(configs)
        self.configs = configs
        self.reported = [0] * len(trials)
        self.pruned: set[int] = set()

    def __call__(self, info) -> list[int]:

        out = []
        for k, (t, cfg, idx) in enumerate(zip(self.trials, self.configs, self.members)):
            if k in self.pruned:
                continue
            every, g_max = report_interval(cfg.episodes), objective_g_max(cfg.env)
            reached = int(np.min(info.episodes_done[idx]))
            if np.any(info.diverged[idx]):
                continue  # a diverged trial fails at the end; nothing to report
            step = self.reported[k]
            try:
                while step + every <= min(reached, cfg.episodes):
                    step += every
                    regret = np.mean(np.sum(g_max - info.returns[idx, :step], axis=1))
                    t.report(float(regret * cfg.episodes / step), step)
            except optuna.exceptions.UpdateFinishedTrialError:
                self.pruned.add(k)  # failed meanwhile by another worker (tell says so)
                continue
            if step == self.reported[k]:
                continue
            self.reported[k] = step
            if step < cfg.episodes and t.should_prune():
                self.pruned.add(k)
                t.set_user_attr("pruned_at_episode", step)
                t.set_user_attr("env_steps", int(np.sum(info.total_steps[idx])))
                if tell(self.study, t, self.log, state=TrialState.PRUNED):
                    self.log(f"trial {t.number}: pruned at episode {step} ({t.params})")
                out += idx
        return out


def run_study(
    base: BaseConfig,
    *,
    trials: int,
    batch: int = 1,
    storage: str,
    study_name: str | None = None,
    space: list[Param] | None = None,
    sampler_seed: int = 0,
    enqueue: list[dict[str, Any]] | None = None,
    progress: bool = False,
    should_stop: Callable[[], bool] | None = None,
    log: Callable[[str], None] = print,
    max_failures: int | None = None,
    heartbeat: int = HEARTBEAT_S,
    checkpoint_dir: str | Path | None = None,
    checkpoint_every: float = 60.0,
    fresh: bool = False,
    wandb=None,
    pruner: str = "none",
    wait: bool = True,
    chunk_seconds: float = 1.0,
    on_program: Callable[[], Callable] | None = None,
):
    """Run (or resume, or join) a study until it holds ``trials`` finished trials
    (complete or pruned).

    ``pruner``: ``none``, ``median`` or ``hyperband`` (``make_pruner``): trials report
    their projected regret at chunk boundaries (``_Pruning``) and a pruned trial stops
    there. ``wait``: when
    the trials still missing are all running in other workers, wait for them (default) or
    return (``study`` takes the next trial of another sweep instead).

    ``wandb``: a ``tracking.WandbSettings``; each trial this worker finishes becomes one
    W&B run (its parameters and regret).

    Gives up (returns) after ``max_failures`` failed trials in this call (default
    ``max(10, trials)``): a search space where everything diverges is reported, not looped.
    ``checkpoint_dir``: where running trials checkpoint (module docstring); ``fresh``
    discards the checkpoints found there first.
    """

    if trials < 1 or batch < 1:
        raise ConfigError("--trials and --batch must be >= 1")
    base.validate()
    if wandb is not None:
        wandb.check()
    space = space if space is not None else search_space(base)
    name = study_name or default_study_name(base)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = open_study(
        storage, name, sampler_seed, batch, heartbeat, make_pruner(pruner, base.episodes)
    )
    study.set_user_attr("base_config", base.to_dict())
    for params in enqueue or []:
        study.enqueue_trial(params, skip_if_exists=True)
    max_failures = max(10, trials) if max_failures is None else max_failures
    failures, waiting, beatless = 0, False, {}
    if checkpoint_dir is not None and checkpoint_every > 0:
        checkpoint_dir = Path(checkpoint_dir)
        checkpoint_dir.mkdir(parents=True, exist_ok=True)
        if fresh:
            for f in checkpoint_dir.glob("*.ckpt"):
                f.unlink()
        saving = {"dir": checkpoint_dir, "every": checkpoint_every}
    else:
        saving = None
    while True:
        if should_stop is not None and should_stop():
            break
        if failures >= max_failures:
            log(f"giving up after {failures} failed trial(s)")
            break
        # running trials of workers that died: FAIL, and enqueued again
        fail_stale(study, beatless, 3 * heartbeat)
        done, _ = _counts(study)
        if done >= trials:
            break
        with warnings.catch_warnings():  # the heartbeat is ours (Heartbeat), not optimize's
            warnings.filterwarnings("ignore", message="Heartbeat of storage")
            asked = []
            for _ in range(batch):
                asked.append(study.ask())
                beat(study, asked[-1])  # at once: a trial that never beat is not stale
                asked[-1].set_user_attr("worker", WORKER)
        wanted = []
        for t in asked:
            # A trial is wanted if fewer than `trials` complete-or-running trials precede it
            # (numbers are assigned atomically by the storage, so workers agree).
            _, live = _counts(study)
            ahead = sum(n < t.number for n in live)
            if ahead < trials and len(wanted) < trials - done:
                wanted.append(t)
            else:
                t.set_user_attr("surplus", True)
                study.tell(t, state=TrialState.PRUNED)
        if not wanted:  # other workers hold the remaining trials: wait for them
            if not wait:
                break
            if not waiting:
                log(
                    f"waiting for trials running in other workers (a dead worker's trial is "
                    f"retried after {3 * heartbeat} s without a heartbeat)"
                )
            waiting = True
            time.sleep(min(1.0, heartbeat))
            continue
        waiting = False
        configs = []
        for t in wanted:
            params = {p.name: p.suggest(t) for p in space}
            cfg = trial_config(base, params)
            configs.append(cfg)
        t0 = time.perf_counter()
        with Heartbeat(study, wanted, heartbeat):
            failures += _train_and_tell(
                study, wanted, configs, progress, should_stop, log, saving, wandb,
                chunk_seconds, on_program,
            )  # fmt: skip
        log(f"batch of {len(wanted)} trial(s) in {time.perf_counter() - t0:.1f} s")
    return study


def padded_members(members: int) -> int:
    """The members a program of trials is padded to: the next power of two, so that groups
    of varying size reuse a handful of compiled programs over a study instead of one per
    size (the study's throughput probe pads the same way)."""
    return 1 << (members - 1).bit_length()


def group_checkpoint(folder: Path, configs: list[BaseConfig], pad_to: int) -> Path:
    """The checkpoint file of a program of trials: named after its members, so the retry of
    the same trials finds it (and a program of other trials never does)."""
    blob = json.dumps({"configs": [c.config_hash() for c in configs], "pad_to": pad_to})
    return folder / f"{hashlib.sha256(blob.encode()).hexdigest()[:16]}.ckpt"


def _train_and_tell(
    study, wanted, configs, progress, should_stop, log, saving=None, wandb=None, chunk_s=1.0,
    on_program=None,
) -> int:  # fmt: skip
    """Train the wanted trials (one program per shape group, the next group's compiling
    in a thread of its own while one trains: ``experiment.in_turn``) and tell each its
    result; returns how many failed. ``saving``: ``{"dir", "every"}`` for trial
    checkpoints."""

    def members(group):
        cfgs = [configs[i] for i in group]
        return cfgs, padded_members(sum(c.seeds for c in cfgs))

    def stopped(t):  # Ctrl-C / SIGTERM: restart it cleanly next time
        t.set_user_attr("fail_reason", "stopped before the end")
        if tell(study, t, log, state=TrialState.FAIL):
            requeue(study, study.get_trials(deepcopy=False)[t.number], "stopped")

    def stopping() -> bool:
        return should_stop is not None and should_stop()

    failures = 0
    groups = group_by_program(configs)
    for g, group in in_turn(groups, lambda nxt: None if stopping() else members(nxt)):
        if g > 0 and stopping():
            for i in group:  # a group not started: nothing to compile, train or save
                stopped(wanted[i])
            continue
        cfgs, pad_to = members(group)
        ckpt = {}
        if saving is not None:
            ckpt = dict(
                checkpoint=group_checkpoint(saving["dir"], cfgs, pad_to),
                checkpoint_every=saving["every"],
                log=lambda msg, trials=[wanted[i].number for i in group]: log(
                    f"trial(s) {', '.join(map(str, trials))}: {msg}"
                ),
            )
        pruning = _Pruning(study, [wanted[i] for i in group], cfgs, log)
        results = train_together(
            cfgs,
            progress=progress,
            evaluate=False,
            should_stop=should_stop,
            pad_to=pad_to,
            freeze=pruning,
            chunk_seconds=chunk_s,
            on_chunk=on_program() if on_program is not None else None,
            **ckpt,
        )
        for k, (i, run) in enumerate(zip(group, results)):
            t = wanted[i]
            if k in pruning.pruned:  # told PRUNED when it was stopped
                continue
            if not run.complete:
                stopped(t)
                continue
            value, attrs, reason = objective_of(run)
            for k, v in attrs.items():
                t.set_user_attr(k, v)
            t.set_user_attr("group_size", len(group))
            if reason is not None:
                t.set_user_attr("fail_reason", reason)
                failures += 1
                if tell(study, t, log, state=TrialState.FAIL):
                    log(f"trial {t.number}: FAILED: {reason}")
            elif tell(study, t, log, value):
                log(f"trial {t.number}: regret {value:,.0f}  {t.params}")
                if wandb is not None:
                    log_trial(
                        wandb, study.study_name, t.number, t.params, {"regret": value, **attrs}
                    )
    return failures


def study_space(study) -> list[Param] | None:
    """The axes a stored study searched: its base configuration's space, restricted to the
    parameters its trials carry (None when the study was not made by rlsweep)."""
    base = study.user_attrs.get("base_config")
    if not base:
        return None
    seen = {k for t in study.get_trials(deepcopy=False) for k in t.params}
    return [p for p in search_space(from_dict(base)) if p.name in seen]


def best_config(study, base: BaseConfig) -> BaseConfig:
    return trial_config(base, study.best_trial.params)


def export_preset(cfg: BaseConfig, path: str | Path, note: str = "") -> None:
    """Write ``cfg`` as a preset TOML that ``rlsweep train --config`` accepts."""
    d = cfg.to_dict()
    for k in ("seeds", "seed"):  # a preset describes the configuration, not the seeds
        d.pop(k, None)
    header = f"# {note}\n" if note else ""

    atomic_write(Path(path), header + tomli_w.dumps(d))


def load_base(args_config: dict[str, Any]) -> BaseConfig:
    """The base configuration of a study, with tuning seeds by default."""
    data = dict(args_config)
    data.setdefault("seed", TUNING_SEED_BASE)
    return from_dict(data)


__all__ = [
    "Param",
    "TUNING_SEED_BASE",
    "best_config",
    "export_preset",
    "load_base",
    "load_space_file",
    "run_study",
    "search_space",
]
