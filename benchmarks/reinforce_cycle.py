"""REINFORCE's vmapped members learning together, against learning apart, full runs.

    python benchmarks/reinforce_cycle.py [--presets cartpole-reinforce-td0 ...]
        [--populations 40] [--episodes 0] [--repeats 2]

Where its members are vmapped (more than 16 per shard on a CPU, a GPU) REINFORCE sets
``EngineHints.learns_together``: a member whose episode has ended waits, without stepping,
until every active member's has, and one batched policy update serves them all (its
retired episode rounds' schedule, on the generic cycle). Without it (``Apart``) the
vmapped cycle runs the whole population's update whenever any member's episode ends.
This script trains each preset (its own budget unless ``--episodes``) both ways,
alternating repeat by repeat so the machine's drift hits both, and prints the training
seconds (compilation excluded) of each. At 16 members or fewer per shard on a CPU both
are the same program (members written out one by one), so the default is 40 (2 shards
of 20).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform

import jax
import numpy as np

from rlsweep import from_dict
from rlsweep.algos import builtin
from rlsweep.algos.base import register
from rlsweep.experiment import train_together
from rlsweep.presets import load_preset

PRESETS = [
    "cartpole-reinforce", "cartpole-reinforce-td0", "acrobot-reinforce", "acrobot-reinforce-td0",
]  # fmt: skip


class Apart(builtin.Reinforce):
    """REINFORCE whose vmapped members learn whenever any member's episode ends."""

    hints = dataclasses.replace(builtin.Reinforce.hints, learns_together=False)


def train(algo, name: str, members: int, episodes: int):
    register(algo)
    kw = {"episodes": episodes} if episodes else {}
    cfg = from_dict({**load_preset(name), "eval_episodes": 0, "seeds": members, **kw})
    (run,) = train_together([cfg], evaluate=False)
    return run.summary["train_time_s"], run.returns


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=PRESETS)
    ap.add_argument("--populations", type=int, nargs="+", default=[40])
    ap.add_argument("--episodes", type=int, default=0, help="0: the preset's")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    together, apart = builtin.Reinforce(), Apart()
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} {jax.default_backend()}; training seconds per repeat"
    )
    print("| preset | members | together s | apart s | apart / together | same returns |")
    print("|---|---:|---:|---:|---:|---|")
    try:
        for name in args.presets:
            for m in args.populations:
                t_s, a_s, same = [], [], True
                for _ in range(args.repeats):
                    t, t_ret = train(together, name, m, args.episodes)
                    t_s.append(t)
                    t, a_ret = train(apart, name, m, args.episodes)
                    a_s.append(t)
                    same &= bool(np.array_equal(t_ret, a_ret))
                print(
                    f"| {name} | {m} | {', '.join(f'{x:.1f}' for x in t_s)} | "
                    f"{', '.join(f'{x:.1f}' for x in a_s)} | {sum(a_s) / sum(t_s):.2f}x | "
                    f"{'yes' if same else 'no'} |",
                    flush=True,
                )
    finally:
        register(builtin.Reinforce())


if __name__ == "__main__":
    main()
