"""``rlsweep study``: the seed report's whole study in one command.

1. **Sweeps.** One Optuna study per experiment of the report's grid (the algorithms'
   search spaces, the regret objective, TPE seeded), on tuning seeds 10000.. that never
   overlap the report's seeds 0.. . All eight live in one storage (``OUT/sweeps/study.db``,
   or ``--storage postgresql://...``, where any number of workers on any number of
   machines share them: each worker takes the next trial of whichever sweep still needs
   one).
2. **Picks.** Each sweep's best trial, applied to the experiment's preset.
3. **Finals.** The presets and the picks, trained on the report's seeds, and one HTML
   report: figures 1-4 for both, figures 5-12 (the sweeps' parallel coordinates, numbered
   as in the seed report, as PNG and as Optuna's interactive plotly figure), the picks
   beside the seed's, each pick compared with its preset, and the seed's conclusions
   checked for both.

Every piece is an ordinary one: the studies open with ``rlsweep tune-plot`` or
``optuna-dashboard``, the runs with ``load_run``, and a rerun reuses finished trials and
runs, so an interrupted study resumes.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.trial import TrialState
from tqdm.auto import tqdm

from rlsweep import tune
from rlsweep.algos.base import Param
from rlsweep.analysis import compare, stats
from rlsweep.analysis.plots import parallel_coordinates_figure, plot_parallel_coordinates
from rlsweep.config import BaseConfig, ConfigError
from rlsweep.credentials import mask
from rlsweep.envs import task_info
from rlsweep.experiment import (
    default_run_name,
    group_by_program,
    is_finished_run,
    read_summary,
    train_together,
)
from rlsweep.seedreport.page import Experiment, write_report
from rlsweep.seedreport.report import train_experiments
from rlsweep.storage import atomic_write
from rlsweep.tune import padded_members
from rlsweep.workers import Shared

QUICK_STUDY = dict(trials=4, tune_seeds=2, tune_episodes=50)
FULL_STUDY = dict(trials=16, tune_seeds=3)


# Mean episode length the estimate assumes where the study has trained nothing like it yet
# (``TaskInfo.typical_length``, else this); ``EpisodeLengths`` replaces it with what
# finished trials and runs show.
DEFAULT_LENGTH = 250


@dataclass
class Sweep:
    experiment: Experiment  # the preset at the report's budget
    base: BaseConfig  # what a trial trains: the preset on tuning seeds, at the tuning budget
    space: list[Param]
    name: str  # the Optuna study's name
    batch: int

    @property
    def tuned_name(self) -> str:
        return f"{self.experiment.name}-tuned"


def sweeps_for(
    experiments: list[Experiment],
    *,
    tune_seeds: int,
    tune_episodes: int | None,
    hidden_cap: int | None = None,
    batch: int | None = None,
    suffix: str = "",
    prefix: str | None = None,
    fixed_shape: bool = False,
) -> list[Sweep]:
    """One sweep per experiment: the preset on tuning seeds, searched over its
    algorithm's space (``hidden_cap``: only network widths up to it). ``fixed_shape``
    (``--quick``): the axes that set a program's shape (``SHAPE_AXES``) stay the preset's,
    so that every trial of a sweep runs in one compiled program: at budgets this small,
    compiling one program per searched width costs more than the training."""
    out = []
    for ex in experiments:
        base = ex.config.replace(
            seed=tune.TUNING_SEED_BASE,
            seeds=tune_seeds,
            episodes=tune_episodes or ex.config.episodes,
            eval_episodes=0,
        )
        overrides: dict[str, Any] = {}
        if hidden_cap is not None:
            for p in tune.search_space(base):
                if p.name == "hidden_dim" and p.choices is not None:
                    overrides["hidden_dim"] = {
                        "choices": [c for c in p.choices if c <= hidden_cap] or [hidden_cap]
                    }
        if fixed_shape:
            searched = {p.name for p in tune.search_space(base)}
            overrides.update({n: getattr(base, n) for n in SHAPE_AXES if n in searched})
        space = tune.search_space(base, overrides)
        k = batch if batch is not None else tune.default_batch(base.algo, base.episodes)
        name = (f"{prefix}-" if prefix else "") + ex.name + suffix
        out.append(Sweep(ex, base, space, name, k))
    return out


# ------------------------------------------------------------------------------------------
# The cost, before spending it
# ------------------------------------------------------------------------------------------


def _step_cost(cfg: BaseConfig, hidden: int, batch: int) -> float:
    """Relative cost of an environment step at (hidden, batch): the rows of the step's
    matrix products times the network's parameters, plus a fixed overhead the size of the
    smallest shape's (latency: small shapes do not run proportionally faster). DQN:
    acting's row and the update's batch rows through the online and target networks,
    forward and backward, every ``train_freq`` steps. REINFORCE + TD(0): the value
    network's forward, backward and Adam step every step, so the parameters alone (a
    full CartPole-v1 study here: widths 128, 256 and 512 trained at about 18k, 5.6k and
    0.8k steps/s; this model says 3.3x and 12.4x slower, so it still flatters 512, whose
    update no longer fits the cache). Everything else (REINFORCE without a baseline: one
    forward pass a step and a batched update an episode): the preset's rate, 1."""
    n = task_dims(cfg.env)
    params = lambda h: n[0] * h + h * h + h * (n[1] + 1)  # noqa: E731
    if cfg.algo != "dqn":
        return params(hidden) + params(64) if getattr(cfg, "baseline", "") == "td0" else 1.0
    rows = lambda b: (3 * b + b) / max(cfg.train_freq, 1) + 1  # noqa: E731
    return rows(batch) * params(hidden) + rows(32) * params(64)


def task_dims(env: str) -> tuple[int, int]:
    """Observation size and actions of ``env`` (``envs.TASKS``; else a guess of 8 and 4)."""
    t = task_info(env)
    return (t.obs_dim or 8, t.n_actions or 4)


def _shape_speedup(sw: Sweep) -> float:
    """How much faster than the preset's shape a trial of the sweep runs, on average over
    the shapes its space can reach (1 where it searches none)."""
    b = sw.base
    h, n = b.hidden_dim, getattr(b, "batch_size", 0)
    mean = _mean_over_space(
        sw, lambda pt: _step_cost(b, pt.get("hidden_dim", h), pt.get("batch_size", n))
    )
    return _step_cost(b, h, n) / mean


SHAPE_AXES = ("hidden_dim", "batch_size")  # searched static fields that set array shapes


def _shape_axes(sweep: Sweep) -> list[Param]:
    """The searched axes that set a program's shape."""
    return [p for p in sweep.space if p.choices is not None and p.name in SHAPE_AXES]


def _mean_over_space(sweep: Sweep, fn: Callable[[dict], float]) -> float:
    """``fn``'s mean over the space's shape axes, uniformly (TPE's random start)."""
    points = [{}]
    for p in _shape_axes(sweep):
        points = [{**pt, p.name: c} for pt in points for c in p.choices]
    return float(np.mean([fn(pt) for pt in points]))


PROBE_EPISODES = 1000  # the throughput cache's key: a shape's rate, whatever its budget


def measure_rate(
    cfg: BaseConfig, pad_to: int | None = None, chunks: int = 4
) -> tuple[float, float]:
    """Environment steps per second of ``cfg``'s program on this machine, and the seconds
    its compilation took: its first few chunks, the first left out of the rate (it pays
    the first calls of the host's small helpers). The probe trains the very program a
    sweep's batch of trials trains (same budget, same padded members), so the compiled
    program is reused by the sweep that follows (in this process, and through
    ``rlsweep.compile_cache`` in the next): the probe's compile is not paid twice."""
    seen: list[tuple[float, float]] = []  # (training seconds, env steps) after each chunk

    def on_chunk(info) -> None:
        seen.append((info.elapsed_s, float(np.sum(info.total_steps))))

    probe = cfg.replace(eval_episodes=0)
    res = train_together(
        [probe], evaluate=False, should_stop=lambda: len(seen) >= chunks, chunk_seconds=0.5,
        progress=False, pad_to=pad_to, on_chunk=on_chunk,
    )[0]  # fmt: skip
    (t0, s0), (t1, s1) = seen[0] if len(seen) > 1 else (0.0, 0.0), seen[-1]
    rate = (s1 - s0) / (t1 - t0) if t1 > t0 and s1 > s0 else math.nan
    return rate, float(res.summary.get("compile_time_s") or 0.0)


@dataclass(frozen=True)
class Length:
    steps: float  # mean environment steps per episode
    source: str  # where the figure comes from, for the table


class EpisodeLengths:
    """Mean episode lengths learned from what the study has trained already (a resumed
    study, or a worker joining others): a sweep's from its finished trials, a final run's
    from finished runs of the same task, algorithm, variant and budget in the study's
    ``runs`` folder (the preset beside its pick share all four), else from its sweep's
    trials (a shorter budget), else the task's typical length. Empty (``EpisodeLengths()``),
    everything is assumed."""

    def __init__(self) -> None:
        self.trials: dict[str, list[tuple[int, int]]] = {}  # sweep -> (env steps, episodes)
        self.by_kind: dict[tuple, list[tuple[int, int]]] = {}  # sweeps' trials, by kind
        self.runs: dict[tuple, list[tuple[int, int]]] = {}  # (kind, episodes) -> runs

    @staticmethod
    def _kind(cfg: BaseConfig) -> tuple:
        return (cfg.env, cfg.algo, cfg.variant)

    @classmethod
    def learn(cls, runs_dir: Path, sweeps: list[Sweep], studies: list) -> EpisodeLengths:

        self = cls()
        for sw, st in zip(sweeps, studies):
            for t in st.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
                steps, seeds = t.user_attrs.get("env_steps"), t.user_attrs.get("seeds")
                if steps and seeds:
                    row = (int(steps), len(seeds) * sw.base.episodes)
                    self.trials.setdefault(sw.name, []).append(row)
                    self.by_kind.setdefault(self._kind(sw.base), []).append(row)
        for summary_file in sorted(Path(runs_dir).glob("*/summary.json")):
            s = read_summary(summary_file.parent)
            if not (isinstance(s, dict) and s.get("complete")):
                continue
            try:
                kind = (s["env"], s["algo"], s["variant"])
                row = (
                    sum(int(p["env_steps"]) for p in s["per_seed"]),
                    sum(int(p["episodes_done"]) for p in s["per_seed"]),
                )
            except (ValueError, KeyError, TypeError):
                continue  # a foreign summary teaches nothing
            self.runs.setdefault((kind, int(s["episodes"])), []).append(row)
        return self

    @staticmethod
    def _mean(rows: list[tuple[int, int]], what: str) -> Length | None:
        episodes = sum(e for _, e in rows)
        if episodes <= 0:  # no rows, or none with an episode
            return None
        return Length(sum(s for s, _ in rows) / episodes, f"{len(rows)} {what}")

    def assumed(self, cfg: BaseConfig) -> Length:
        return Length(float(task_info(cfg.env).typical_length or DEFAULT_LENGTH), "assumed")

    def sweep(self, sw: Sweep) -> Length:
        return self._mean(self.trials.get(sw.name, []), "trials") or self.assumed(sw.base)

    def final(self, cfg: BaseConfig) -> Length:
        kind = self._kind(cfg)
        return (
            self._mean(self.runs.get((kind, cfg.episodes), []), "runs")
            or self._mean(self.by_kind.get(kind, []), "trials (sweep budget)")
            or self.assumed(cfg)
        )


@dataclass
class Cost:
    label: str
    trials: int
    members: int  # per program
    env_steps: float
    steps_per_s: float
    compile_s: float = 0.0  # one compilation of the program shape
    shapes: int = 1  # program shapes the trials can take (a sweep's searched widths)
    compiled: int = 0  # of those, compiled already (by the probe that measured the rate)
    length: Length = Length(float(DEFAULT_LENGTH), "assumed")  # steps per episode used

    @property
    def compiles(self) -> int:
        """Compilations still to pay: one per shape the trials reach (at most one a
        trial), less the one the probe compiled."""
        return max(min(self.trials, self.shapes) - self.compiled, 0)

    @property
    def seconds(self) -> float:
        return self.env_steps / self.steps_per_s + self.compiles * self.compile_s


def estimate(
    sweeps: list[Sweep],
    finals: list[Experiment],
    trials: int,
    cache: Path,
    log: Callable[[str], None] = print,
    lengths: EpisodeLengths | None = None,
) -> list[Cost]:
    """The study's cost, program shape by program shape: throughput and compile time
    measured here (``measure_rate``), once per sweep's program shape, and cached in
    ``cache``; searched shapes scaled by their FLOPs (``_step_cost``); the finals,
    one row per program, from the measured rate of the same shape at the nearest member
    count (probed only if no sweep measured that shape); and episode lengths from
    ``lengths`` (what the study trained already; the task's typical length where nothing)."""
    rates: dict[str, list[float]] = json.loads(cache.read_text()) if cache.is_file() else {}
    measured: set[str] = set()
    lengths = lengths or EpisodeLengths()

    def shape(cfg: BaseConfig) -> str:
        return str(cfg.replace(episodes=PROBE_EPISODES).static_key())

    def entry(value) -> tuple[float, float]:
        """(steps/s, compile s); a cache entry of one number has no compile time."""
        return (float(value), 0.0) if isinstance(value, (int, float)) else tuple(value)

    def rate(cfg: BaseConfig, pad_to: int | None = None) -> tuple[float, float, int]:
        """(steps/s, compile s, 1 if this call's probe compiled the program else 0)."""
        key = f"{shape(cfg)}|{cfg.seeds}"
        if key not in rates:
            rates[key] = list(measure_rate(cfg, pad_to))
            measured.add(key)
            return (*entry(rates[key]), 1)
        return (*entry(rates[key]), 0)

    def nearest(cfg: BaseConfig, members: int) -> tuple[float, float] | None:
        """The rate measured for ``cfg``'s shape at the member count nearest ``members``."""
        want = shape(cfg)
        found = [
            (abs(int(k.rsplit("|", 1)[1]) - members), k)
            for k in rates
            if k.rsplit("|", 1)[0] == want
        ]
        return entry(rates[min(found)[1]]) if found else None

    t0 = time.perf_counter()
    out = []
    for sw in sweeps:
        members = sw.base.seeds * sw.batch
        r, compile_s, fresh = rate(sw.base.replace(seeds=members), padded_members(members))
        length = lengths.sweep(sw)
        steps_per_trial = sw.base.seeds * sw.base.episodes * length.steps
        r *= _shape_speedup(sw)
        shapes = int(np.prod([len(p.choices) for p in _shape_axes(sw)]))
        out.append(
            Cost(
                f"sweep {sw.name}", trials, members, trials * steps_per_trial, r, compile_s,
                shapes=shapes, compiled=fresh, length=length,
            )
        )  # fmt: skip
    configs = [ex.config for ex in finals]
    for group in group_by_program(configs):
        cfgs = [configs[i] for i in group]
        members = sum(c.seeds for c in cfgs)
        per = [lengths.final(c) for c in cfgs]
        steps = sum(c.seeds * c.episodes * n.steps for c, n in zip(cfgs, per))
        sources = " + ".join(dict.fromkeys(n.source for n in per))
        length = Length(steps / sum(c.seeds * c.episodes for c in cfgs), sources)
        known = nearest(cfgs[0], members)
        r, compile_s = known if known else rate(cfgs[0].replace(seeds=members))[:2]
        label = f"final {finals[group[0]].name}" + (f" +{len(group) - 1}" if group[1:] else "")
        out.append(Cost(label, 1, members, steps, r, compile_s, length=length))
    if measured:
        atomic_write(cache, json.dumps(rates, indent=1) + "\n")
        log(f"measured {len(measured)} program shape(s) in {time.perf_counter() - t0:.0f} s")
    return out


def format_estimate(costs: list[Cost]) -> str:
    guessed = any(c.length.source == "assumed" for c in costs)
    lines = [
        "study cost estimate on this machine (throughput and compilation measured per program "
        "shape; steps per episode from the trials and runs finished so far"
        + (
            f", else ~{DEFAULT_LENGTH} assumed, so expect a factor of 2 either way):"
            if guessed
            else "):"
        ),
        f"  {'':34} {'trials':>6} {'members':>7} {'steps/ep':>8} {'env steps':>10} "
        f"{'steps/s':>8} {'time':>8}  steps/ep from",
    ]
    for c in costs:
        lines.append(
            f"  {c.label:34} {c.trials:>6} {c.members:>7} {c.length.steps:>8.0f} "
            f"{c.env_steps / 1e6:>9.1f}M {c.steps_per_s:>8,.0f} {_clock(c.seconds):>8}  "
            f"{c.length.source}"
        )
    total = sum(c.seconds for c in costs)
    steps = sum(c.env_steps for c in costs)
    lines.append(
        f"  {'total':34} {'':>6} {'':>7} {'':>8} {steps / 1e6:>9.1f}M {'':>8} {_clock(total):>8}"
    )
    return "\n".join(lines)


def _clock(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


# ------------------------------------------------------------------------------------------
# Progress over the whole study
# ------------------------------------------------------------------------------------------


class StudyProgress:
    """One bar for the whole study, in member-episodes (a pruned or diverged member's
    remaining episodes count as done), with tqdm's time left from the study's own rate."""

    def __init__(self, total: int, enabled: bool = True):
        self.bar = tqdm(
            total=total, desc="study", unit="ep", disable=not enabled, file=sys.stderr,
            dynamic_ncols=True, smoothing=0.05,
        )  # fmt: skip

    def advance(self, n: int) -> None:
        self.bar.update(min(n, self.bar.total - self.bar.n))

    def program(self) -> Callable:
        """A chunk callback for one program: adds what the program did since its last
        chunk."""
        last = [0]

        def on_chunk(info) -> None:
            n_ep = info.returns.shape[1]
            stopped = info.diverged & (info.episodes_done < n_ep)
            done = int(np.where(stopped, n_ep, info.episodes_done).sum())
            self.advance(done - last[0])
            last[0] = done

        return on_chunk

    def close(self) -> None:
        self.bar.close()


# ------------------------------------------------------------------------------------------
# The study
# ------------------------------------------------------------------------------------------


def _open(sw: Sweep, storage: str, sampler_seed: int):
    """The sweep's Optuna study; refuses one made for another base configuration (the
    same name in a storage shared with another study)."""

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = tune.open_study(storage, sw.name, sampler_seed, sw.batch)
    held = study.user_attrs.get("base_config")
    if held is not None and held != sw.base.to_dict():
        diff = sorted(
            k for k in set(held) | set(sw.base.to_dict()) if held.get(k) != sw.base.to_dict().get(k)
        )
        raise ConfigError(
            f"study {sw.name!r} in {mask(storage)} was made for another base configuration "
            f"(differs in {', '.join(diff)}); use another --out or --storage"
        )
    return study


def finished_trials(study) -> int:

    return tune._counts(study)[0]


def run_sweeps(
    sweeps: list[Sweep],
    *,
    trials: int,
    storage: str,
    pruner: str = "none",
    sampler_seed: int = 0,
    checkpoint_dir: Path | None = None,
    checkpoint_every: float = 60.0,
    fresh: bool = False,
    should_stop: Callable[[], bool] | None = None,
    log: Callable[[str], None] = print,
    progress: StudyProgress | None = None,
) -> bool:
    """Run every sweep until each holds ``trials`` finished trials; True when they all do.
    A worker takes trials of the first sweep that still has some to hand out, so several
    workers on one storage spread over the sweeps, and waits only when every missing
    trial is running elsewhere."""
    studies = [_open(sw, storage, sampler_seed) for sw in sweeps]
    waiting = False
    while True:
        if should_stop is not None and should_stop():
            return False
        missing = [finished_trials(st) < trials for st in studies]
        if not any(missing):
            return True
        before = sum(finished_trials(st) for st in studies)
        for sw, need in zip(sweeps, missing):
            if not need:
                continue
            tune.run_study(
                sw.base,
                trials=trials,
                batch=sw.batch,
                storage=storage,
                study_name=sw.name,
                space=sw.space,
                sampler_seed=sampler_seed,
                should_stop=should_stop,
                log=lambda m, n=sw.name: log(f"[{n}] {m}"),
                checkpoint_dir=checkpoint_dir / sw.name if checkpoint_dir else None,
                checkpoint_every=checkpoint_every,
                fresh=fresh,
                pruner=pruner,
                wait=False,
                on_program=progress.program if progress is not None else None,
            )
            if should_stop is not None and should_stop():
                return False
        if sum(finished_trials(st) for st in studies) == before:
            if not waiting:
                log("waiting for trials running in other workers")
            waiting = True
            time.sleep(1.0)
        else:
            waiting = False


def tuned_experiments(sweeps: list[Sweep], storage: str, sampler_seed: int = 0) -> list[Experiment]:
    """Each sweep's best configuration on the experiment's final budget and seeds."""
    out = []
    for sw in sweeps:
        study = _open(sw, storage, sampler_seed)
        try:
            best = study.best_trial
        except ValueError:
            raise ConfigError(f"sweep {sw.name!r} has no complete trial") from None
        out.append(Experiment(sw.tuned_name, sw.experiment.config.replace(**best.params)))
    return out


# The seed report's figure of each sweep
SWEEP_FIGURES = {
    "cartpole-dqn-mean": 5,
    "cartpole-dqn-max": 6,
    "acrobot-dqn-mean": 7,
    "acrobot-dqn-max": 8,
    "cartpole-reinforce": 9,
    "cartpole-reinforce-td0": 10,
    "acrobot-reinforce": 11,
    "acrobot-reinforce-td0": 12,
}


def sweep_summaries(sweeps: list[Sweep], storage: str, fig_dir: Path) -> list[dict[str, Any]]:
    """Figures 5-12 and the best trial of each sweep: a PNG, an interactive plotly figure
    (Optuna's ``plot_parallel_coordinate``; the page loads plotly.js from its own folder),
    and the seed's values beside the pick."""

    out = []
    order = sorted(sweeps, key=lambda sw: SWEEP_FIGURES.get(sw.experiment.name, 99))
    for k, sw in enumerate(order):
        number = SWEEP_FIGURES.get(sw.experiment.name, 5 + k)
        study = _open(sw, storage, 0)
        states = [t.state for t in study.get_trials(deepcopy=False)]
        complete = states.count(TrialState.COMPLETE)
        slug = "sweep-" + "".join(c if c.isalnum() or c in "-_" else "_" for c in sw.name)
        png = plot_parallel_coordinates(
            study, fig_dir / f"{slug}.png", sw.space,
            title=f"Figure {number}: {sw.experiment.config.label}, {complete} trials",
        )  # fmt: skip
        fig = parallel_coordinates_figure(study, sw.space)
        best = study.best_trial
        seed_values = {p.name: getattr(sw.experiment.config, p.name) for p in sw.space}
        out.append(
            {
                "figure": number,
                "study": sw.name,
                "experiment": sw.experiment.name,
                "label": sw.experiment.config.label,
                "file": f"figures/{png.name}",
                "plotly": fig.to_json(),
                "div": f"pc-{k}",
                "trials": complete,
                "pruned": states.count(TrialState.PRUNED),
                "best_value": study.best_value,
                "best_trial": best.number,
                "best_params": best.params,
                "seed_params": seed_values,
                "tuning": f"{sw.base.seeds} tuning seeds x {sw.base.episodes} episodes",
            }
        )
    return out


def picks_compared(pairs: list[tuple[str, Any, Any]]) -> list[dict[str, Any]]:
    """Each pick against its preset (``compare_pair``: the permutation test and the
    interval of the difference), on regret and on final performance."""
    rows = []
    for name, tuned, preset in pairs:
        a, b = compare.run_metrics(tuned, f"{name}-tuned"), compare.run_metrics(preset, name)
        for metric in ("regret", "final"):
            t = compare.compare_pair(a, b, metric)
            if not t.decided:
                t.power_at(stats.ALPHA)
            rows.append(
                {
                    "experiment": name,
                    "metric": t.metric,
                    "test": t.test,
                    "n": list(t.n),
                    "estimate": t.estimate,
                    "ci": t.ci,
                    "p": t.p,
                    "reading": compare.reading(t, "the pick", "the seed's", metric),
                    "verdict": t.note
                    if t.note.startswith("too few")
                    else "better"
                    if t.direction > 0
                    else "worse"
                    if t.direction < 0
                    else "no difference detected",
                }
            )
    return rows


def _finals_to_train(out, sweeps, experiments, storage, done, trials) -> list[Experiment]:
    """The final runs not yet on disk: the presets, and the picks (a sweep not finished
    yet stands in with its preset's configuration, the shape the estimate needs)."""
    todo = []
    for sw, ex, d in zip(sweeps, experiments, done):
        pick = Experiment(sw.tuned_name, ex.config)
        if d >= trials:
            pick = tuned_experiments([sw], storage)[0]
        for e in (ex, pick):
            if not is_finished_run(Path(out) / "runs" / default_run_name(e.config)):
                todo.append(e)
    return todo


def run(
    out: str | Path,
    experiments: list[Experiment],
    *,
    trials: int,
    tune_seeds: int,
    tune_episodes: int | None = None,
    hidden_cap: int | None = None,
    fixed_shape: bool = False,
    batch: int | None = None,
    pruner: str = "none",
    storage: str | None = None,
    sampler_seed: int = 0,
    sweeps_only: bool = False,
    estimate_cost: bool = True,
    band: str = "std",
    progress: bool = True,
    should_stop: Callable[[], bool] | None = None,
    log: Callable[[str], None] = print,
    checkpoint_every: float = 60.0,
    fresh: bool = False,
    note: str = "",
    suffix: str = "",
    prefix: str | None = None,
    shared: Shared | None = None,
) -> Path | None:
    """The whole study (module docstring) in ``out``; returns the report's path, ``out``
    itself after the sweeps with ``sweeps_only``, or None if stopped first (rerun to
    resume: finished trials and runs are reused). ``shared``: the final runs' programs
    are shared by every worker of the study (``report.train_configs``); the worker that
    finishes the last writes the page, and the others return its path unwritten."""
    if trials < 1 or tune_seeds < 1 or (batch is not None and batch < 1):
        raise ConfigError("--trials, --tune-seeds and --batch must be >= 1")
    if tune_episodes is not None and tune_episodes < 1:
        raise ConfigError(f"--tune-episodes {tune_episodes} is out of range; must be >= 1")
    out = Path(out)
    (out / "sweeps").mkdir(parents=True, exist_ok=True)
    storage = storage or f"sqlite:///{(out / 'sweeps' / 'study.db').resolve()}"
    sweeps = sweeps_for(
        experiments, tune_seeds=tune_seeds, tune_episodes=tune_episodes,
        hidden_cap=hidden_cap, batch=batch, suffix=suffix, prefix=prefix,
        fixed_shape=fixed_shape,
    )  # fmt: skip
    # a study of another configuration is refused here, before anything trains
    studies = [_open(sw, storage, sampler_seed) for sw in sweeps]
    done = [min(finished_trials(st), trials) for st in studies]
    finals = (
        [] if sweeps_only else _finals_to_train(out, sweeps, experiments, storage, done, trials)
    )
    if estimate_cost and (finals or min(done) < trials):
        log(format_estimate(_costs(out, sweeps, studies, done, finals, trials, log)))
    total = sum((trials - d) * sw.base.seeds * sw.base.episodes for sw, d in zip(sweeps, done))
    total += sum(ex.config.seeds * ex.config.episodes for ex in finals)
    bar = StudyProgress(total, enabled=progress and total > 0)
    if progress and total > 0:  # lines above the bar, not through it
        log = bar.bar.write
    try:
        finished = run_sweeps(
            sweeps, trials=trials, storage=storage, pruner=pruner, sampler_seed=sampler_seed,
            checkpoint_dir=out / "sweeps" / "checkpoints", checkpoint_every=checkpoint_every,
            fresh=fresh, should_stop=should_stop, log=log, progress=bar,
        )  # fmt: skip
        if not finished:
            return None
        if sweeps_only:
            log(f"sweeps complete: {trials} trials each in {mask(storage)}")
            return out
        tuned = tuned_experiments(sweeps, storage, sampler_seed)
        grid = experiments + tuned
        trained = train_experiments(
            out, grid, progress=False, should_stop=should_stop, log=log,
            checkpoint_every=checkpoint_every, fresh=fresh, on_program=bar.program,
            shared=shared,
        )  # fmt: skip
    finally:
        bar.close()
    if trained is None:
        return None
    runs, meta = trained
    if shared is not None:
        if not shared.last:
            log("every program is done; the worker that finished the last one writes the page")
            return out / "index.html"
        meta["workers"] = shared.workers
    meta["note"] = note
    info = _study_info(out, sweeps, experiments, runs, storage, trials, pruner, sampler_seed)
    return write_report(out, grid, runs, band=band, meta=meta, study=info)


def _costs(out: Path, sweeps, studies, done, finals, trials: int, log) -> list[Cost]:
    """The estimated cost of what is left: each unfinished sweep's trials, then the
    finals, at the throughput measured on this machine (``estimate``)."""
    todo = [(sw, trials - d) for sw, d in zip(sweeps, done) if d < trials]
    lengths = EpisodeLengths.learn(out / "runs", sweeps, studies)
    costs = estimate(
        [sw for sw, _ in todo], finals, 1, out / "throughput.json", log, lengths=lengths
    )
    for c, (_, n) in zip(costs, todo):
        c.trials, c.env_steps = n, c.env_steps * n
    return costs


def _study_info(out: Path, sweeps, experiments, runs, storage: str, trials: int, pruner: str,
                sampler_seed: int) -> dict[str, Any]:  # fmt: skip
    """The page's study section: the sweeps' summaries and figures, each pick against its
    preset, and how the sweeps ran."""
    return {
        "sweeps": sweep_summaries(sweeps, storage, out / "figures"),
        "picks": picks_compared(
            [(ex.name, runs[f"{ex.name}-tuned"], runs[ex.name]) for ex in experiments]
        ),
        "trials": trials,
        "pruner": pruner,
        "storage": mask(storage),
        "note": f"{trials} trials per sweep, pruner {pruner}, TPE seeded with {sampler_seed}.",
    }
