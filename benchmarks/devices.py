"""Member-steps per second with a population's members sharded over 1, 2, 4, ... local
devices (``EngineOptions(devices=D)``): the scaling across the GPUs of one machine.

    python benchmarks/devices.py [--members 64] [--algos dqn ppo] [--seconds 20]

For each algorithm, one population of ``--members`` members (DQN H256 B64, the report's
CartPole preset shape; PPO its defaults) trains for about ``--seconds`` seconds at every
device count up to the machine's (powers of two); the table gives the environment
steps per second of all members together, the speed-up over one device and the scaling
efficiency (speed-up / devices), and the compile seconds. On a CPU it needs simulated
devices (``XLA_FLAGS=--xla_force_host_platform_device_count=4``) and measures only that it
runs: simulated devices share the same cores.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from rlsweep import make_config
from rlsweep.engine.options import EngineOptions, engine_options
from rlsweep.experiment import train_together

SHAPES = {
    "dqn": dict(hidden_dim=256, batch_size=64, lr=0.003181, epsilon_decay=0.9962),
    "ppo": {},
}


def rate(algo: str, members: int, devices: int, seconds: float) -> tuple[float, float]:
    """(env steps per second after the first chunk, compile seconds) of one population."""
    cfg = make_config(algo, env="CartPole-v1", episodes=100_000, eval_episodes=0,
                      seeds=members, **SHAPES[algo])  # fmt: skip
    seen: list[tuple[float, float]] = []
    start = [0.0]

    def on_chunk(info) -> None:
        if not seen:
            start[0] = time.perf_counter()
        seen.append((time.perf_counter() - start[0], float(np.sum(info.total_steps))))

    def stop() -> bool:
        return bool(seen) and seen[-1][0] > seconds

    with engine_options(EngineOptions(unroll=False, shards=1, devices=devices)):
        res = train_together([cfg], evaluate=False, should_stop=stop, chunk_seconds=2.0,
                             on_chunk=on_chunk)[0]  # fmt: skip
    (t0, s0), (t1, s1) = seen[0], seen[-1]
    return (s1 - s0) / (t1 - t0) if t1 > t0 else float("nan"), res.summary["compile_time_s"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--members", type=int, default=64)
    ap.add_argument("--algos", nargs="+", default=["dqn", "ppo"], choices=list(SHAPES))
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    have = jax.local_device_count()
    counts = [d for d in (1, 2, 4, 8, 16) if d <= have]
    print(f"{have} x {jax.devices()[0].device_kind} ({jax.default_backend()}), "
          f"{args.members} members")  # fmt: skip
    print(f"{'algo':<5} {'devices':>7} {'env steps/s':>12} {'speed-up':>8} "
          f"{'efficiency':>10} {'compile s':>9}")  # fmt: skip
    for algo in args.algos:
        base = None
        for d in counts:
            r, c = rate(algo, args.members, d, args.seconds)
            base = base or r
            print(f"{algo:<5} {d:>7} {r:>12,.0f} {r / base:>8.2f} {r / base / d:>10.2f} "
                  f"{c:>9.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
