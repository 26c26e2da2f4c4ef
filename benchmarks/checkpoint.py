"""What checkpoints cost, and what they save: size, write time, and the time to finish
after a kill.

    python benchmarks/checkpoint.py [--cost-only] [--resume-only] [--at 0.6]

1. **Cost** (``--cost-only``): the largest program of the report, Acrobot-v1 DQN mean + max
   (presets, 5 seeds each: 10 members, hidden 512, batch 128, replay 100,000), and the
   CartPole-v1 one. Each program's population is built and saved as ``rlsweep train``
   saves it (``Population.state_dict`` then ``engine.checkpoint.save``: Flax msgpack,
   atomic write with fsync), and loaded back, three times. Prints the file size, the save
   and load times, and the share of training time that a save every 60 s costs
   (save time / 60 s: the chunk loop stops for nothing else).
2. **Resume** (``--resume-only``): a real ``rlsweep train`` (the report's CartPole-v1 DQN
   mean preset, 5 seeds, 200 episodes, ``--checkpoint-every 5``) is run to the end once,
   timed as a user times it (the whole process, start-up and compilation included). A
   second one is SIGKILLed at ``--at`` (default 0.6) of that time, and rerun: the rerun's
   wall time against the full one, with the share of member-episodes its checkpoint had
   already done. The rerun's episodes.csv is compared with the uninterrupted run's.

Run nothing else meanwhile: the machine's two cores are the measurement.
"""

from __future__ import annotations

import argparse
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def cost(rows: list[list[str]]) -> None:
    import jax

    from rlsweep import from_dict
    from rlsweep.engine import checkpoint as ckpt
    from rlsweep.engine.population import make_population
    from rlsweep.presets import load_preset

    for env in ("acrobot", "cartpole"):
        cfgs = [from_dict(load_preset(f"{env}-dqn-{agg}")) for agg in ("mean", "max")]
        members = [c for c in cfgs for _ in range(c.seeds)]
        seeds = [s for c in cfgs for s in range(c.seed, c.seed + c.seeds)]
        pop = make_population(members, seeds)
        carry = jax.block_until_ready(pop.init())
        key = ckpt.population_key(members, seeds, None)
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "checkpoint"
            saves, loads = [], []
            for _ in range(3):
                t0 = time.perf_counter()
                ckpt.save(path, key, {"population": pop.state_dict(carry), "loop": {}})
                saves.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                jax.block_until_ready(pop.load_state_dict(ckpt.load(path, key)["population"]))
                loads.append(time.perf_counter() - t0)
            size = path.stat().st_size
        save = min(saves)
        rows.append(
            [
                f"{env} DQN program ({len(members)} members, hidden {cfgs[0].hidden_dim})",
                f"{size / 2**20:,.1f} MiB",
                f"{save:.2f} s",
                f"{min(loads):.2f} s",
                f"{100 * save / 60:.2f}%",
            ]
        )


TRAIN = [
    "train", "--preset", "cartpole-dqn-mean", "--episodes", "200", "--eval-episodes", "0",
    "--quiet", "--checkpoint-every", "5",
]  # fmt: skip


def _cmd(out: Path) -> list[str]:
    return [sys.executable, "-m", "rlsweep.cli", *TRAIN, "--out", str(out)]


def resume(at: float, rows: list[list[str]]) -> None:
    d = Path(tempfile.mkdtemp())
    try:
        t0 = time.perf_counter()
        subprocess.run(_cmd(d / "whole"), check=True, capture_output=True)
        full = time.perf_counter() - t0
        proc = subprocess.Popen(_cmd(d / "killed"), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        time.sleep(at * full)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        t0 = time.perf_counter()
        done = subprocess.run(_cmd(d / "killed"), capture_output=True, text=True)
        rest = time.perf_counter() - t0
        assert done.returncode == 0, done.stderr
        m = re.search(r"(\d+) of (\d+) member-episodes done", done.stderr)
        share = int(m.group(1)) / int(m.group(2)) if m else 0.0
        same = (d / "whole" / "episodes.csv").read_text() == (
            d / "killed" / "episodes.csv"
        ).read_text()
        rows.append(
            [
                f"CartPole-v1 DQN, 5 seeds x 200 episodes, killed at {at:.0%} of the time",
                f"{full:.1f} s",
                f"{share:.0%}",
                f"{rest:.1f} s ({rest / full:.0%})",
                "yes" if same else "NO",
            ]
        )
    finally:
        shutil.rmtree(d, ignore_errors=True)


def table(header: list[str], rows: list[list[str]]) -> None:
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        print("| " + " | ".join(r) + " |")
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cost-only", action="store_true")
    ap.add_argument("--resume-only", action="store_true")
    ap.add_argument("--at", type=float, default=0.6, help="kill at this share of the time")
    args = ap.parse_args()
    if not args.resume_only:
        rows: list[list[str]] = []
        cost(rows)
        header = ["program", "checkpoint", "save", "load", "cost at one save / 60 s"]
        table(header, rows)
    if not args.cost_only:
        rows = []
        resume(args.at, rows)
        header = ["run", "uninterrupted", "done at the kill", "rerun to the end", "same episodes"]
        table(header, rows)


if __name__ == "__main__":
    main()
