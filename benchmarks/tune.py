"""Trials per hour of ``rlsweep tune`` for batch sizes 1, 4 and 16, with and without
pruning, on the same budget.

    python benchmarks/tune.py [--algo reinforce|dqn] [--trials 16] [--episodes 30]
                              [--seeds 2] [--batches 1 4 16] [--pruners none median]

Every row runs the same study budget in a fresh SQLite study, with TPE seeded identically:
REINFORCE + TD(0) on CartPole-v1 (``--algo reinforce``), or the seed's DQN sweep at its
sizes (``--algo dqn``: the cartpole-dqn-mean preset, the seed study's space over
batch_size, epsilon_decay, hidden_dim 64-512, lr and target_update). The table shows wall
time (compilation included: that is what a user waits for), trials per hour, the ratio to
batch 1 without pruning, the trials pruned and the best regret found, all measured in this
one run.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

import jax

# every row pays its own compilations: no program loaded from an earlier row or run
os.environ.setdefault("RLSWEEP_COMPILE_CACHE", "0")
from optuna.trial import TrialState

from rlsweep import from_dict, make_config, tune
from rlsweep.engine import population
from rlsweep.presets import load_preset


def base_config(algo: str, episodes: int, seeds: int):
    common = dict(episodes=episodes, seeds=seeds, eval_episodes=0, seed=tune.TUNING_SEED_BASE)
    if algo == "dqn":
        return from_dict({**load_preset("cartpole-dqn-mean"), **common})
    return make_config("reinforce", baseline="td0", **common)


def sweep_arguments(doc: str, episodes: int) -> argparse.ArgumentParser:
    """The options of a sweep benchmark (this one and pruning.py): the sweep and its size."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--algo", choices=("reinforce", "dqn"), default="reinforce")
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--episodes", type=int, default=episodes)
    ap.add_argument("--seeds", type=int, default=2)
    return ap


def machine() -> str:
    return (
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"JAX {jax.__version__} on {jax.default_backend()}"
    )


def main() -> None:
    ap = sweep_arguments(__doc__, episodes=30)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--pruners", nargs="+", default=["none"], choices=tune.PRUNERS)
    args = ap.parse_args()
    base = base_config(args.algo, args.episodes, args.seeds)
    print(
        f"{machine()}; study: {args.trials} trials of {base.label}, {args.episodes} episodes "
        f"x {args.seeds} seeds"
    )
    rows = []
    for pruner in args.pruners:
        for batch in args.batches:
            population._PROGRAMS.clear()  # every row pays its own compilations
            with tempfile.TemporaryDirectory() as d:
                t0 = time.perf_counter()
                study = tune.run_study(
                    base,
                    trials=args.trials,
                    batch=batch,
                    storage=f"sqlite:///{d}/s.db",
                    log=lambda s: None,
                    pruner=pruner,
                )
                dt = time.perf_counter() - t0
            states = [t.state for t in study.trials if not t.user_attrs.get("surplus")]
            n = sum(s in (TrialState.COMPLETE, TrialState.PRUNED) for s in states)
            pruned = states.count(TrialState.PRUNED)
            rows.append((pruner, batch, n, pruned, dt, n / dt * 3600, study.best_value))
            print(f"  done: pruner {pruner}, batch {batch}: {dt:.1f} s", flush=True)
    base_rate = rows[0][5]
    print(
        f"{'pruner':>8}{'batch':>6}{'trials':>8}{'pruned':>8}{'wall s':>9}{'trials/hour':>13}"
        f"{'vs first':>10}{'best regret':>13}"
    )
    for pruner, batch, n, pruned, dt, rate, best in rows:
        print(
            f"{pruner:>8}{batch:>6}{n:>8}{pruned:>8}{dt:>9.1f}{rate:>13,.0f}"
            f"{rate / base_rate:>9.2f}x{best:>13,.0f}"
        )


if __name__ == "__main__":
    main()
