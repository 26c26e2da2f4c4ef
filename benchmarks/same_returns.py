"""Digest of what small preset-shaped runs learn, to compare two commits.

    python benchmarks/same_returns.py            # prints one JSON line; run it at both commits

Trains the report's presets on short budgets through every engine path (the CPU's
member-by-member programs, the vmapped programs (``EngineOptions(unroll=False)``), and the host
engine) and prints, per run, a hash of its returns and trained parameters with its mean
return. A refactor that claims to change nothing must print the same line before and
after.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

RUNS = [
    ("cartpole-dqn-mean", dict(episodes=60, seeds=3)),
    ("acrobot-dqn-max", dict(episodes=6, seeds=2)),
    ("cartpole-reinforce-td0", dict(episodes=80, seeds=3)),
    ("acrobot-reinforce", dict(episodes=10, seeds=2)),
    ("cartpole-dqn-max", dict(episodes=20, seeds=2, backend="host")),
    ("cartpole-reinforce-td0", dict(episodes=30, seeds=2, backend="host")),
]


def digest() -> dict:
    import jax
    import numpy as np

    from rlsweep import from_dict
    from rlsweep.experiment import train_together
    from rlsweep.presets import load_preset

    out = {}
    for name, kw in RUNS:
        cfg = from_dict({**load_preset(name), **kw, "eval_episodes": 0})
        r = train_together([cfg], evaluate=False)[0]
        h = hashlib.sha256(r.returns.tobytes())
        for p in r.params:
            for x in jax.tree.leaves(p):
                h.update(np.asarray(x).tobytes())
        out[f"{name}/{cfg.backend}"] = (h.hexdigest()[:16], round(float(np.nanmean(r.returns)), 3))
    return out


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        from rlsweep.engine.options import EngineOptions, engine_options

        with engine_options(EngineOptions(unroll=sys.argv[2] == "1")):
            print(json.dumps(digest()))
        return
    result = {}
    for unroll in ("1", "0"):  # each path in a fresh process
        line = (
            subprocess.run(
                [sys.executable, __file__, "--child", unroll],
                check=True,
                capture_output=True,
                text=True,
            )
            .stdout.strip()
            .splitlines()[-1]
        )
        result[f"unroll={unroll}"] = json.loads(line)
    print(json.dumps(result, sort_keys=True))


if __name__ == "__main__":
    main()
