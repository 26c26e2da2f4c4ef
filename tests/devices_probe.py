"""Run by ``tests/test_devices.py`` in a process of its own, with 4 simulated CPU devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``, which must be set before JAX
starts): trains each algorithm named on the command line on one device and with its
members sharded over 4, and counts each sharded chunk program's collectives; ``--resume
ALGO``: also stops ALGO's sharded run after a chunk and resumes its checkpoint on another
device count. Prints one JSON object."""

from __future__ import annotations

import json
import re
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from rlsweep import make_config
from rlsweep.engine.checkpoint import CheckpointError
from rlsweep.engine.options import EngineOptions, engine_options
from rlsweep.engine.population import Population
from rlsweep.experiment import train_together

# 20 episodes: more than a first chunk, so that a run stopped after it has more to do
SMALL = dict(episodes=20, hidden_dim=16, eval_episodes=0, seeds=6)
CONFIGS = {
    "dqn": lambda: make_config("dqn", env="CartPole-v1", batch_size=8, buffer_size=500, **SMALL),
    "reinforce": lambda: make_config("reinforce", env="CartPole-v1", baseline="td0", **SMALL),
    "ppo": lambda: make_config("ppo", env="CartPole-v1", **SMALL),
    "sac": lambda: make_config("sac", env="Pendulum-v1", max_steps=50, batch_size=8, **SMALL),
}
COLLECTIVES = ("all-reduce", "all-gather", "all-to-all", "collective-permute", "reduce-scatter")


def on(devices: int):
    return engine_options(EngineOptions(unroll=False, shards=1, devices=devices))


class StopAfter:
    def __init__(self, n: int):
        self.n, self.calls = n, 0

    def __call__(self) -> bool:
        self.calls += 1
        return self.calls > self.n


def train(cfg, devices: int, **kw):
    with on(devices):
        return train_together([cfg], evaluate=False, chunk_seconds=0.05, **kw)[0]


def same(a, b) -> dict:
    diff = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)), initial=0.0))
               for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)))  # fmt: skip
    return {
        "returns": bool(np.array_equal(a.returns, b.returns)),
        "lengths": bool(np.array_equal(a.lengths, b.lengths)),
        "end_steps": bool(np.array_equal(a.end_steps, b.end_steps)),
        "params_max_abs_diff": diff,
        "devices": b.summary["program"]["engine_path"]["devices"],
    }


def collectives(cfg) -> dict:
    """The sharded chunk program's collectives, from its optimised HLO: op -> shapes."""
    with on(4):
        pop = Population([cfg] * cfg.seeds, list(range(cfg.seeds)))
        pop.compile(pop.init())
        text = pop._chunk.as_text()
    found: dict[str, list[str]] = {}
    for op in COLLECTIVES:
        # "%name = pred[] all-reduce(...)": the result's type before the op
        found[op] = re.findall(rf"= (\S+) {op}(?:-start)?\(", text)
    return found


def main() -> None:
    args = sys.argv[1:]
    resume = args[args.index("--resume") + 1] if "--resume" in args else None
    out = {"local_devices": jax.local_device_count()}
    for algo in [a for a in args if a in CONFIGS]:
        t0 = time.perf_counter()
        cfg = CONFIGS[algo]()
        alone = train(cfg, 1)
        out[algo] = same(alone, train(cfg, 4))
        out[algo]["collectives"] = collectives(cfg)
        if algo == resume:  # stopped on 4 devices, refused on 3, resumed on 2
            with tempfile.TemporaryDirectory() as tmp:
                kw = dict(checkpoint=Path(tmp) / "pop.checkpoint", checkpoint_every=1e9)
                first = train(cfg, 4, should_stop=StopAfter(1), **kw)
                try:
                    train(cfg, 3, **kw)
                    refused = ""
                except CheckpointError as e:
                    refused = str(e)
                r = train(cfg, 2, **kw)
                out["resumed"] = {**same(alone, r), "stopped_first": not first.complete,
                                  "complete": r.complete, "refused": refused}  # fmt: skip
        out[algo]["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
