"""PPO on Breakout-MinAtar (gymnax), the MLP torso against the CNN one, side by side.

    python benchmarks/minatar.py [--episodes 3000] [--seeds 2]

Both train the same PPO (8 copies x 128 steps, 4 epochs of 4 minibatches, lr 2.5e-4 not
annealed, gamma 0.99, GAE lambda 0.95, entropy bonus 0.01, H = 64) on the flattened
10x10x4 observation (``--torso mlp``) or on its 3x3 convolution (``--torso cnn``), and
print, per torso, the mean return of the first and the last 100 episodes of each seed,
the greedy evaluation (10 episodes per seed, in the JAX environment) and the wall time.
"""

from __future__ import annotations

import argparse
import os
import time

from rlsweep import make_config, train

PPO = dict(
    hidden_dim=64, num_envs=8, num_steps=128, update_epochs=4, num_minibatches=4, lr=2.5e-4,
    anneal_lr=False, gamma=0.99, gae_lambda=0.95, ent_coef=0.01,
)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=3000)
    ap.add_argument("--seeds", type=int, default=2)
    args = ap.parse_args()
    print(f"{os.cpu_count()} cores; {args.episodes} episodes x {args.seeds} seeds")
    print(
        f"{'torso':<6}{'first 100':>11}{'last 100 per seed':>22}{'greedy':>8}{'steps':>9}{'s':>6}"
    )
    for torso in ("mlp", "cnn"):
        t0 = time.perf_counter()
        r = train(
            make_config(
                "ppo",
                env="Breakout-MinAtar",
                torso=torso,
                episodes=args.episodes,
                seeds=args.seeds,
                eval_episodes=10,
                **PPO,
            )  # fmt: skip
        )
        last = " ".join(f"{x:.2f}" for x in r.returns[:, -100:].mean(axis=1))
        print(
            f"{torso:<6}{r.returns[:, :100].mean():>11.2f}{last:>22}"
            f"{r.summary['eval']['mean_return']:>8.2f}{int(r.summary['env_steps']):>9,}"
            f"{time.perf_counter() - t0:>6.0f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
