"""The host engine's speed: Gymnasium's own CartPole-v1 stepped from Python around the
agents' compiled functions, for each built-in agent, side by side in one run.

    python benchmarks/host.py [--seeds 5] [--episodes 100] [--rounds 3] [--rows ...]

Rows: DQN (hidden 64, batch 32), PPO (one environment per seed, rollouts of 128),
REINFORCE without and with the TD(0) baseline. Each trains ``--seeds`` seeds in one
population through ``engine.host`` and reports environment steps per second of training
(compilation excluded, all seeds together) and the mean return over all episodes (equal
in every round: the runs are deterministic). Rounds alternate the rows; the table shows
the median. To compare two commits, run it at each in the same session
(``PYTHONPATH=<other checkout>/src``), alternating.
"""

from __future__ import annotations

import argparse
import statistics

from rlsweep import make_config
from rlsweep.engine.host import HostPopulation

ROWS = {
    "dqn": ("dqn", dict(hidden_dim=64, batch_size=32)),
    "ppo": ("ppo", dict(num_steps=128)),
    "reinforce-none": ("reinforce", dict(baseline="none")),
    "reinforce-td0": ("reinforce", dict(baseline="td0")),
}


def measure(row: str, seeds: int, episodes: int) -> tuple[float, float]:
    algo, kw = ROWS[row]
    cfg = make_config(
        algo, env="CartPole-v1", backend="host", seeds=seeds, episodes=episodes,
        eval_episodes=0, **kw,
    )  # fmt: skip
    res = HostPopulation([cfg] * seeds, list(range(seeds))).run(chunk_seconds=5.0)
    return float(res.total_steps.sum()) / res.train_time_s, float(res.returns.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    args = ap.parse_args()
    rates: dict = {r: [] for r in args.rows}
    returns: dict = {}
    for _ in range(args.rounds):
        for row in args.rows:
            rate, ret = measure(row, args.seeds, args.episodes)
            rates[row].append(rate)
            returns[row] = ret
    print(f"host engine, CartPole-v1, {args.seeds} seeds x {args.episodes} episodes, "
          f"median of {args.rounds} rounds")  # fmt: skip
    print("| agent | env steps/s | rounds | mean return |")
    print("|---|---:|---|---:|")
    for row in args.rows:
        runs = ", ".join(f"{r:,.0f}" for r in rates[row])
        print(f"| {row} | {statistics.median(rates[row]):,.0f} | {runs} | {returns[row]:.2f} |")


if __name__ == "__main__":
    main()
