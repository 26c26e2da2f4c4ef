"""Trials per hour of ``rlsweep tune`` for batch sizes 1, 4 and 16, on the same budget.

    python benchmarks/tune.py [--trials 16] [--episodes 30] [--seeds 2]

Every batch size runs the same study budget (REINFORCE + TD(0) on CartPole-v1, SPEC
section 4's search space, TPE seeded identically) in a fresh SQLite study; the table shows
wall time (compilation included: that is what a user waits for), trials per hour and the
ratio to batch 1, all measured in this one run.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

import jax

from rlsweep import tune
from rlsweep.config import make_config
from rlsweep.engine import population


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16])
    args = ap.parse_args()
    base = make_config(
        "reinforce",
        baseline="td0",
        episodes=args.episodes,
        seeds=args.seeds,
        eval_episodes=0,
        seed=tune.TUNING_SEED_BASE,
    )
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"JAX {jax.__version__} on {jax.default_backend()}; study: {args.trials} trials of "
        f"{base.label}, {args.episodes} episodes x {args.seeds} seeds"
    )
    rows = []
    for batch in args.batches:
        population._PROGRAMS.clear()  # every batch size pays its own compilations
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            study = tune.run_study(
                base,
                trials=args.trials,
                batch=batch,
                storage=f"sqlite:///{d}/s.db",
                log=lambda s: None,
            )
            dt = time.perf_counter() - t0
        n = len([t for t in study.trials if t.state.name == "COMPLETE"])
        rows.append((batch, n, dt, n / dt * 3600))
    base_rate = rows[0][3]
    print(f"{'batch':>6}{'trials':>8}{'wall s':>9}{'trials/hour':>13}{'vs batch 1':>12}")
    for batch, n, dt, rate in rows:
        print(f"{batch:>6}{n:>8}{dt:>9.1f}{rate:>13,.0f}{rate / base_rate:>11.2f}x")


if __name__ == "__main__":
    main()
