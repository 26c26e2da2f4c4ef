"""Stable-Baselines3 PPO on CartPole-v1 (workload C), one process per seed.

    python sb3_ppo.py --seed 0 --steps 100000 [--threads 1]

SB3's ``PPO("MlpPolicy")`` on a ``DummyVecEnv`` of ``num_envs`` copies with workload C's
values; ``net_arch`` 64-64 with tanh (SB3's default activation) and separate actor and
critic (SB3's default for MlpPolicy). SB3 bootstraps a truncated episode from its final
observation, as rlsweep does. Prints one ``@@RESULT`` JSON line.
"""

from __future__ import annotations

import time

import torch
from common import PPO, emit_seed, seed_process_args
from stable_baselines3 import PPO as SB3PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecMonitor


def main() -> None:
    args = seed_process_args(100_000)
    hp = PPO
    env = VecMonitor(make_vec_env("CartPole-v1", n_envs=hp["num_envs"], seed=args.seed))
    total = hp["lr"]
    model = SB3PPO(
        "MlpPolicy",
        env,
        learning_rate=lambda remaining: remaining * total,  # linear to 0, as rlsweep
        n_steps=hp["num_steps"],
        batch_size=hp["num_envs"] * hp["num_steps"] // hp["num_minibatches"],
        n_epochs=hp["update_epochs"],
        gamma=hp["gamma"],
        gae_lambda=hp["gae_lambda"],
        clip_range=hp["clip_coef"],
        ent_coef=hp["ent_coef"],
        vf_coef=hp["vf_coef"],
        max_grad_norm=hp["max_grad_norm"],
        policy_kwargs=dict(net_arch=[hp["hidden_dim"]] * 2, activation_fn=torch.nn.Tanh),
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    returns: list[float] = []

    from stable_baselines3.common.callbacks import BaseCallback

    class Returns(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    returns.append(float(info["episode"]["r"]))
            return True

    t_start = time.time()
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=Returns(), progress_bar=False)
    wall = time.perf_counter() - t0
    emit_seed(args.seed, int(model.num_timesteps), returns, wall, t_start, torch.get_num_threads())


if __name__ == "__main__":
    main()
