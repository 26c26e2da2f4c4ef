"""When a cold ``rlsweep train`` shows its first progress line.

    python benchmarks/first_lines.py [--algos dqn,reinforce,ppo] [--rounds 2]
                                     [--baseline OTHER/src]

Starts ``rlsweep train --algo A --seeds 5 --episodes 30 --eval-episodes 0`` on CartPole-v1
in fresh processes, each with an empty compilation cache, and reads its stderr as it comes:
seconds from the start to the progress bar's first line, to the bar's first "compiling",
and to the exit. ``--baseline``: a second checkout's ``src`` folder (``git worktree add``),
run as ``PYTHONPATH`` beside this one, the two alternated in every round. Prints every run
and the medians side by side.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1] / "src"


def timed(algo: str, src: Path) -> tuple[float, float, float]:
    """(first bar line, first "compiling", exit) seconds of one cold run."""
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, PYTHONPATH=str(src), RLSWEEP_COMPILE_CACHE=f"{d}/cache")
        argv = [sys.executable, "-m", "rlsweep.cli", "train", "--algo", algo, "--seeds", "5",
                "--episodes", "30", "--eval-episodes", "0", "--out", f"{d}/run"]  # fmt: skip
        t0 = time.perf_counter()
        p = subprocess.Popen(
            argv, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, env=env, cwd=d
        )
        first = compiling = float("nan")
        seen = b""
        while chunk := p.stderr.read1(4096):
            now = time.perf_counter() - t0
            seen += chunk
            if math.isnan(first) and b"|" in seen:  # the bar's first line
                first = now
            if math.isnan(compiling) and b"compiling" in seen:
                compiling = now
        if p.wait() != 0:
            raise SystemExit(f"{algo} at {src} failed:\n{seen.decode(errors='replace')[-2000:]}")
        return first, compiling, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--algos", default="dqn,reinforce,ppo")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--baseline", type=Path, help="another checkout's src folder")
    args = ap.parse_args()
    sides = {"this": HERE} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    runs: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
    for r in range(args.rounds):
        for algo in args.algos.split(","):
            order = list(sides.items())
            for side, src in order if r % 2 == 0 else order[::-1]:
                t = timed(algo, src)
                runs.setdefault((algo, side), []).append(t)
                print(f"  round {r + 1} {algo:9s} {side:8s} first line {t[0]:5.1f} s, "
                      f"compiling {t[1]:5.1f} s, exit {t[2]:5.1f} s", flush=True)  # fmt: skip
    print(
        f"\n{'algorithm':10s} {'checkout':9s} {'first line s':>13s} {'compiling s':>12s} {'exit s':>7s}"
    )
    for (algo, side), ts in runs.items():
        med = [statistics.median(t[i] for t in ts) for i in range(3)]
        print(f"{algo:10s} {side:9s} {med[0]:13.1f} {med[1]:12.1f} {med[2]:7.1f}")


if __name__ == "__main__":
    main()
