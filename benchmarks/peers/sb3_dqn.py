"""Stable-Baselines3 DQN on CartPole-v1, one process per seed: the closest SB3 configuration
to workload A (SB3 has no dueling head; see README.md for every difference).

    python sb3_dqn.py --seed 0 --steps 50000 [--threads 1]

Prints one ``@@RESULT`` JSON line.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from common import DQN, emit_seed, epsilon_decay_steps
from stable_baselines3 import DQN as SB3DQN
from stable_baselines3.common.monitor import Monitor


def make_model(env, seed: int, steps: int) -> SB3DQN:
    hp = DQN
    return SB3DQN(
        "MlpPolicy",
        env,
        learning_rate=hp["lr"],
        buffer_size=hp["buffer_size"],
        learning_starts=hp["batch_size"],
        batch_size=hp["batch_size"],
        gamma=hp["gamma"],
        train_freq=1,
        gradient_steps=1,
        target_update_interval=hp["target_update"],
        tau=1.0,  # hard copy
        # linear 1.0 -> 0.01 over the steps 0.9962**n takes to reach 0.01
        exploration_initial_eps=hp["epsilon_start"],
        exploration_final_eps=hp["epsilon_min"],
        exploration_fraction=min(1.0, epsilon_decay_steps() / steps),
        # SB3 defaults kept (they differ from the rlsweep preset): Huber loss,
        # max_grad_norm=10, handle_timeout_termination=True in the replay buffer.
        policy_kwargs=dict(net_arch=[256, 256]),
        seed=seed,
        device="cpu",
        verbose=0,
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=50_000)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    monitor = Monitor(gym.make("CartPole-v1"))
    model = make_model(monitor, args.seed, args.steps)
    t_start = time.time()
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.steps, progress_bar=False)
    wall = time.perf_counter() - t0
    returns = monitor.get_episode_rewards()
    emit_seed(args.seed, int(model.num_timesteps), returns, wall, t_start, torch.get_num_threads())


if __name__ == "__main__":
    main()
