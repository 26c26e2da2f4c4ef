"""What a run at another episode budget compiles after a first run.

    python benchmarks/budgets.py [--algos dqn,reinforce,ppo] [--budgets 40,60,12]
                                 [--seeds 5]

For each algorithm (its defaults on CartPole-v1, ``--seeds`` seeds, no evaluation), one
``rlsweep train`` process per budget, one after the other, sharing a persistent
compilation cache that starts empty, as a user's quick looks at one configuration do.
Prints each process's wall seconds and the compile seconds its ``summary.json`` records
(loads from the persistent cache included). Runs ``python -m rlsweep.cli`` with this
interpreter: set ``PYTHONPATH`` to another checkout's ``src`` to measure that commit.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def train(algo: str, episodes: int, seeds: int, cache: Path, out: Path) -> tuple[float, float]:
    """(wall seconds, compile seconds) of one ``rlsweep train`` process."""
    env = {**os.environ, "RLSWEEP_COMPILE_CACHE": str(cache)}
    cmd = [sys.executable, "-m", "rlsweep.cli", "train", "--algo", algo, "--env",
           "CartPole-v1", "--seeds", str(seeds), "--episodes", str(episodes),
           "--eval-episodes", "0", "--out", str(out), "--quiet"]  # fmt: skip
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    return wall, float(json.loads((out / "summary.json").read_text())["compile_time_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algos", default="dqn,reinforce,ppo")
    ap.add_argument("--budgets", default="40,60,12")
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    budgets = [int(b) for b in args.budgets.split(",")]
    print("| algorithm | " + " | ".join(f"{b} episodes: wall s, compile s" for b in budgets) + " |")
    print("|---|" + "---:|" * len(budgets))
    for algo in args.algos.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            cells = []
            for k, b in enumerate(budgets):
                wall, compile_s = train(
                    algo, b, args.seeds, Path(tmp) / "cache", Path(tmp) / str(k)
                )
                cells.append(f"{wall:.1f}, {compile_s:.1f}")
            print(f"| {algo} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
