"""Whole runs on a CPU in the engine's layout (one program per member) against one shard
per core (``EngineOptions(shards=cores)``: each shard's members written out in one
program), side by side, each run in a fresh process with an empty compilation cache.

    python benchmarks/layouts.py [--runs dqn:5:100 reinforce:5:300 ...] [--repeats 1]

A run is ``algo:seeds:episodes`` on CartPole-v1 with benchmarks/throughput.py's
configurations. Prints, per run and layout, the chunk programs' compile seconds, the
training seconds, env steps per second, the ratio of the two layouts' steps per second
and whether the returns are the same bit for bit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile

RUNS = ["dqn:5:100", "dqn:20:60", "reinforce:5:300", "reinforce:20:300", "reinforce:64:300",
        "ppo:5:100"]  # fmt: skip


def child(run: str, layout: str) -> dict:
    sys.path.insert(0, os.path.dirname(__file__))
    from throughput import KWARGS

    from rlsweep import make_config
    from rlsweep.engine.cpu import cores
    from rlsweep.engine.options import EngineOptions, engine_options
    from rlsweep.experiment import train_together

    algo, seeds, episodes = run.split(":")
    cfg = make_config(algo, seeds=int(seeds), episodes=int(episodes), eval_episodes=0,
                      **KWARGS[algo])  # fmt: skip
    options = EngineOptions(shards=cores()) if layout == "per-core" else EngineOptions()
    with engine_options(options):
        (r,) = train_together([cfg], evaluate=False)
    s = r.summary
    return {
        "compile_s": s["compile_time_s"],
        "train_s": s["train_time_s"],
        "steps_per_s": s["env_steps_per_s"],
        "returns": hashlib.sha256(r.returns.tobytes()).hexdigest()[:16],
    }


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        print(json.dumps(child(sys.argv[2], sys.argv[3])))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", default=RUNS)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    print(f"{'run':<18}{'layout':<18}{'compile s':>10}{'train s':>9}{'steps/s':>10}"
          f"{'ratio':>7}  same returns")  # fmt: skip
    for run in args.runs:
        for _ in range(args.repeats):
            out = {}
            for layout in ("per-core", "per-member"):  # alternating, a fresh cache each
                with tempfile.TemporaryDirectory() as cache:
                    env = dict(os.environ, XDG_CACHE_HOME=cache)
                    line = subprocess.run(
                        [sys.executable, __file__, "--child", run, layout],
                        check=True, capture_output=True, text=True, env=env,
                    ).stdout.strip().splitlines()[-1]  # fmt: skip
                out[layout] = json.loads(line)
            a, b = out["per-core"], out["per-member"]
            for layout, r in out.items():
                ratio = f"{b['steps_per_s'] / a['steps_per_s']:.2f}" if r is b else ""
                same = ("yes" if a["returns"] == b["returns"] else "no") if r is b else ""
                print(f"{run:<18}{layout:<18}{r['compile_s']:>10.1f}{r['train_s']:>9.1f}"
                      f"{r['steps_per_s']:>10,.0f}{ratio:>7}  {same}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
