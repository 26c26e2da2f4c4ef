"""The host engine's lanes: PPO on Gymnasium's own CartPole-v1, one environment per seed
against several, side by side in one run.

    python benchmarks/host_lanes.py [--seeds 5] [--episodes 120] [--rounds 2]

Each row trains PPO (hidden 64, 4 epochs, 4 minibatches, rollouts of 256 transitions
per member: 1 copy x 256 steps, 4 x 64 or 8 x 32) through ``engine.host``, where Python
steps the environments and one compiled call (observe, act) serves every member's lanes
per population step, a second where the rollouts are full and the members learn. Prints environment steps per second of training
(compilation excluded, all seeds together) and the mean return of each seed's last 20
episodes; rounds alternate the rows, and the table shows the median.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np

from rlsweep import make_config
from rlsweep.engine.host import HostPopulation

ROWS = [(1, 256), (4, 64), (8, 32)]  # (num_envs, num_steps): 256 transitions a rollout


def measure(lanes: int, steps: int, seeds: int, episodes: int) -> tuple[float, float]:
    cfg = make_config(
        "ppo", env="CartPole-v1", backend="host", num_envs=lanes, num_steps=steps,
        update_epochs=4, num_minibatches=4, seeds=seeds, episodes=episodes, eval_episodes=0,
    )  # fmt: skip
    res = HostPopulation([cfg] * seeds, list(range(seeds))).run(chunk_seconds=2.0)
    return float(res.total_steps.sum()) / res.train_time_s, float(res.returns[:, -20:].mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=120)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    rates: dict = {r: [] for r in ROWS}
    last: dict = {r: [] for r in ROWS}
    for _ in range(args.rounds):
        for row in ROWS:
            rate, ret = measure(*row, args.seeds, args.episodes)
            rates[row].append(rate)
            last[row].append(ret)
    base = statistics.median(rates[ROWS[0]])
    print(f"PPO, host engine, CartPole-v1, {args.seeds} seeds x {args.episodes} episodes, "
          f"median of {args.rounds} rounds")  # fmt: skip
    print("| num_envs x num_steps | env steps/s | vs 1 copy | last-20 return |")
    print("|---|---:|---:|---:|")
    for row in ROWS:
        r = statistics.median(rates[row])
        print(f"| {row[0]} x {row[1]} | {r:,.0f} | {r / base:.2f}x | "
              f"{np.mean(last[row]):.1f} |")  # fmt: skip


if __name__ == "__main__":
    main()
