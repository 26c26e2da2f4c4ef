"""An independent PyTorch cross-check of REINFORCE on Acrobot-v1, to compare with rlsweep's
JAX implementation of the presets ``acrobot-reinforce`` (no baseline) and
``acrobot-reinforce-td0`` (TD(0) value baseline).

Runs ``torch_reference.py --algo reinforce --env Acrobot-v1`` (the real
``gymnasium.make("Acrobot-v1")``) for seeds 0..N-1 of each preset, 500 episodes a seed, one
process at a time with one torch thread (pinned to CPU 1 with ``taskset`` when it exists),
and writes one JSON per (preset, seed) under ``--out``: ``<preset>/seed<k>.json`` with the
per-episode returns and lengths. Pairs whose JSON already exists are skipped, so a killed
run resumes where it stopped. At the end it prints a table per preset: the seeds, the mean
and std over seeds of the last-100-episode mean return, the mean regret (the sum over all
episodes of 0 - G_e, i.e. minus the sum of returns) and the number of "stuck" seeds (all of
their last 100 episodes ran the full 500 steps).

It needs torch, gymnasium and numpy (not rlsweep), e.g. in their own venv:

    python3.11 -m venv /tmp/torchref
    /tmp/torchref/bin/pip install torch==2.13.0 'gymnasium>=1.0,<1.4' numpy
    nohup /tmp/torchref/bin/python benchmarks/peers/acrobot_crosscheck.py \\
        --out /tmp/acrobot_crosscheck > /tmp/acrobot_crosscheck.log 2>&1 &

``--summary-only`` prints the tables from the JSON already written, without running.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ENV = "Acrobot-v1"
LAST = 100  # the "last-100 return" column
MAX_LEN = 500  # Acrobot-v1's time limit: an episode this long never reached the goal

# rlsweep's src/rlsweep/presets/acrobot-reinforce.toml and acrobot-reinforce-td0.toml
PRESETS = {
    "acrobot-reinforce": dict(baseline="none", hidden_dim=256, lr_policy=0.001076),
    "acrobot-reinforce-td0": dict(
        baseline="td0", hidden_dim=256, lr_policy=0.0009832, lr_value=0.003149
    ),
}


def seed_cmd(preset: str, seed: int, episodes: int, out: Path) -> list[str]:
    hp = PRESETS[preset]
    cmd = [
        sys.executable,
        str(HERE / "torch_reference.py"),
        "--algo",
        "reinforce",
        "--env",
        ENV,
        "--seed",
        str(seed),
        "--episodes",
        str(episodes),
        "--threads",
        "1",
        "--baseline",
        hp["baseline"],
        "--hidden-dim",
        str(hp["hidden_dim"]),
        "--lr-policy",
        str(hp["lr_policy"]),
        "--returns-out",
        str(out),
    ]
    if "lr_value" in hp:
        cmd += ["--lr-value", str(hp["lr_value"])]
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", "1", *cmd]
    return cmd


def seed_path(out_dir: Path, preset: str, seed: int) -> Path:
    return out_dir / preset / f"seed{seed}.json"


def run_all(out_dir: Path, seeds: int, episodes: int, presets: list[str]) -> None:
    todo = [(p, s) for p in presets for s in range(seeds)]
    for i, (preset, seed) in enumerate(todo, 1):
        path = seed_path(out_dir, preset, seed)
        if path.exists():
            print(f"[{i}/{len(todo)}] {preset} seed {seed}: exists, skipped", flush=True)
            continue
        cmd = seed_cmd(preset, seed, episodes, path)
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        dt = time.perf_counter() - t0
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-4000:]}")
        row = json.loads(path.read_text())
        print(
            f"[{i}/{len(todo)}] {preset} seed {seed}: {dt:.1f} s (train {row['wall_s']:.1f} s), "
            f"{row['steps']} steps, last-{LAST} {statistics.fmean(row['returns'][-LAST:]):.1f}",
            flush=True,
        )


def summarize(out_dir: Path, seeds: int, presets: list[str]) -> None:
    for preset in presets:
        rows = [
            json.loads(seed_path(out_dir, preset, s).read_text())
            for s in range(seeds)
            if seed_path(out_dir, preset, s).exists()
        ]
        print(f"\n{preset} ({ENV}, PyTorch reference, {out_dir / preset})")
        if not rows:
            print("  no seeds finished")
            continue
        last = [statistics.fmean(r["returns"][-LAST:]) for r in rows]
        regret = [-sum(r["returns"]) for r in rows]  # sum over episodes of (0 - G_e)
        stuck = sum(all(n >= MAX_LEN for n in r["lengths"][-LAST:]) for r in rows)
        std = statistics.stdev(last) if len(last) > 1 else float("nan")
        print(f"  {'seeds':>5} {'last100 mean':>13} {'last100 std':>12} {'mean regret':>12} stuck")
        print(
            f"  {len(rows):>5} {statistics.fmean(last):>13.2f} {std:>12.2f} "
            f"{statistics.fmean(regret):>12.1f} {stuck:>5}"
        )
        print("  per seed (seed: last100, regret, episodes):")
        for r, m, g in zip(rows, last, regret):
            print(f"    {r['seed']:>3}: {m:8.2f} {g:10.1f} {r['episodes']:>5}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/acrobot_crosscheck"))
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--preset", choices=sorted(PRESETS), action="append", help="repeatable")
    ap.add_argument("--summary-only", action="store_true", help="only print the tables")
    args = ap.parse_args()
    presets = args.preset or list(PRESETS)
    if not args.summary_only:
        run_all(args.out, args.seeds, args.episodes, presets)
    summarize(args.out, args.seeds, presets)


if __name__ == "__main__":
    main()
