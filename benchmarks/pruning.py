"""Does pruning pay? The same sweep re-run R times (sampler seeds 0..R-1) with and without
``--pruner median``: trials per hour, and whether the best configuration found is as good.

    python benchmarks/pruning.py [--reruns 5] [--trials 16] [--episodes 100] [--seeds 2]
                                 [--algo reinforce|dqn] [--pruner median]

Each re-run is one study of ``--trials`` finished trials (complete or pruned) in a fresh
SQLite file, run in this process, one after the other (never beside another job). Per
condition: wall time (compilation included), trials per hour, trials pruned, and the best
trial's regret on the tuning seeds. The last lines compare the conditions over the
re-runs with rlsweep's own machinery (``stats.compare_means``: the permutation test of
Welch's t and the interval that inverts it): the best regret (pruned minus not), and the
trials per hour.
"""

from __future__ import annotations

import os
import tempfile
import time

# every row pays its own compilations: no program loaded from an earlier row or run
os.environ.setdefault("RLSWEEP_COMPILE_CACHE", "0")
import numpy as np
from optuna.trial import TrialState
from tune import base_config, machine, sweep_arguments  # benchmarks/tune.py: the same sweeps

from rlsweep import tune
from rlsweep.analysis import stats
from rlsweep.engine import population


def one(base, trials: int, pruner: str, seed: int) -> tuple[float, int, float]:
    population._PROGRAMS.clear()  # every study pays its own compilations
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        study = tune.run_study(
            base,
            trials=trials,
            storage=f"sqlite:///{d}/s.db",
            log=lambda s: None,
            pruner=pruner,
            sampler_seed=seed,
        )
        dt = time.perf_counter() - t0
    states = [t.state for t in study.trials if not t.user_attrs.get("surplus")]
    return dt, states.count(TrialState.PRUNED), study.best_value


def main() -> None:
    ap = sweep_arguments(__doc__, episodes=100)
    ap.add_argument("--reruns", type=int, default=5)
    ap.add_argument("--pruner", default="median", choices=tune.PRUNERS[1:])
    args = ap.parse_args()
    base = base_config(args.algo, args.episodes, args.seeds)
    print(
        f"{machine()}; sweep: {args.trials} trials of {base.label}, {args.episodes} episodes "
        f"x {args.seeds} seeds, {args.reruns} re-runs"
    )
    res: dict[str, list[tuple[float, int, float]]] = {"none": [], args.pruner: []}
    for seed in range(args.reruns):  # alternate, so that drift in the machine hits both
        for pruner in res:
            res[pruner].append(one(base, args.trials, pruner, seed))
            print(f"  done: pruner {pruner}, re-run {seed}: {res[pruner][-1][0]:.1f} s", flush=True)
    print(
        f"{'pruner':>8}{'re-run':>8}{'wall s':>9}{'trials/hour':>13}{'pruned':>8}{'best regret':>13}"
    )
    for pruner, rows in res.items():
        for seed, (dt, pruned, best) in enumerate(rows):
            rate = args.trials / dt * 3600
            print(f"{pruner:>8}{seed:>8}{dt:>9.1f}{rate:>13,.0f}{pruned:>8}{best:>13,.0f}")
    rate = {p: np.array([args.trials / r[0] * 3600 for r in rows]) for p, rows in res.items()}
    best = {p: np.array([r[2] for r in rows]) for p, rows in res.items()}
    for name, x in (("trials/hour", rate), ("best regret", best)):
        t = stats.compare_means(x[args.pruner], x["none"], name)
        ci = "–" if t.ci is None else f"[{t.ci[0]:,.0f}, {t.ci[1]:,.0f}]"
        print(
            f"{name}: {args.pruner} {x[args.pruner].mean():,.0f} vs none {x['none'].mean():,.0f}"
            f"; difference {t.estimate:,.0f} {ci}, p = {t.p if t.p is not None else float('nan'):.3g}"
            f" ({t.note or t.test})"
        )


if __name__ == "__main__":
    main()
