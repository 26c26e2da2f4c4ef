"""Workload C in plain PyTorch, written as CleanRL's ``ppo.py`` is: one process per seed.

    python torch_ppo.py --seed 0 --steps 100000 [--threads 1]

``gymnasium.vector.SyncVectorEnv`` of ``num_envs`` CartPole-v1 copies, separate 64-64
tanh actor and critic with orthogonal initialisation, rollouts of ``num_steps``, GAE,
``update_epochs`` epochs of shuffled minibatches, clipped surrogate, Adam (eps 1e-5) with
the learning rate annealed linearly over the run, gradient-norm clipping, per-minibatch
advantage normalisation. Two corrections to CleanRL's script, which rlsweep, SB3 and
rejax make too: a truncated episode's last step bootstraps from the value of its true
final observation, and the rollout's shuffled minibatches are the whole rollout when
``num_minibatches`` is 1. Prints one ``@@RESULT`` JSON line.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import torch
from common import PPO, emit_seed, seed_process_args
from torch import nn


def layer(n_in, n_out, std=2**0.5):
    lin = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(lin.weight, std)
    nn.init.constant_(lin.bias, 0.0)
    return lin


class Agent(nn.Module):
    def __init__(self, obs_dim, n_actions, hidden):
        super().__init__()
        self.critic = nn.Sequential(
            layer(obs_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(),
            layer(hidden, 1, 1.0),
        )  # fmt: skip
        self.actor = nn.Sequential(
            layer(obs_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(),
            layer(hidden, n_actions, 0.01),
        )  # fmt: skip

    def value(self, x):
        return self.critic(x).squeeze(-1)

    def act(self, x, action=None):
        dist = torch.distributions.Categorical(logits=self.actor(x))
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action), dist.entropy(), self.value(x)


def main() -> None:
    args = seed_process_args(100_000)
    hp = PPO
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    e, n = hp["num_envs"], hp["num_steps"]
    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.make("CartPole-v1") for _ in range(e)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,  # final obs in info
    )
    envs = gym.wrappers.vector.RecordEpisodeStatistics(envs)
    d, k = envs.single_observation_space.shape[0], envs.single_action_space.n
    agent = Agent(d, k, hp["hidden_dim"])
    opt = torch.optim.Adam(agent.parameters(), lr=hp["lr"], eps=1e-5)
    batch = e * n
    mb = batch // hp["num_minibatches"]
    iterations = args.steps // batch
    obs_b = torch.zeros((n, e, d))
    act_b = torch.zeros((n, e), dtype=torch.long)
    logp_b, rew_b, val_b, next_val_b = (torch.zeros((n, e)) for _ in range(4))
    term_b, done_b = torch.zeros((n, e)), torch.zeros((n, e))
    returns = []
    t_start = time.time()
    t0 = time.perf_counter()
    obs, _ = envs.reset(seed=args.seed)
    obs = torch.tensor(obs, dtype=torch.float32)
    for it in range(iterations):
        for g in opt.param_groups:
            g["lr"] = (1.0 - it / iterations) * hp["lr"]
        for t in range(n):
            with torch.no_grad():
                action, logp, _, value = agent.act(obs)
            nxt, reward, term, trunc, info = envs.step(action.numpy())
            true_next = nxt.copy()  # an ended copy's true final observation, not its reset
            if "final_obs" in info:
                for i in np.flatnonzero(info["_final_obs"]):
                    true_next[i] = info["final_obs"][i]
            with torch.no_grad():
                next_val_b[t] = agent.value(torch.tensor(true_next, dtype=torch.float32))
            obs_b[t], act_b[t], logp_b[t], val_b[t] = obs, action, logp, value
            rew_b[t] = torch.tensor(reward, dtype=torch.float32)
            term_b[t] = torch.tensor(term, dtype=torch.float32)
            done_b[t] = torch.tensor(np.logical_or(term, trunc), dtype=torch.float32)
            if "episode" in info:
                returns += [float(r) for r, m in zip(info["episode"]["r"], info["_episode"]) if m]
            obs = torch.tensor(nxt, dtype=torch.float32)
        with torch.no_grad():
            delta = rew_b + hp["gamma"] * (1 - term_b) * next_val_b - val_b
            adv = torch.zeros_like(rew_b)
            last = torch.zeros(e)
            for t in reversed(range(n)):
                last = delta[t] + hp["gamma"] * hp["gae_lambda"] * (1 - done_b[t]) * last
                adv[t] = last
            ret = adv + val_b
        b_obs, b_act, b_logp = obs_b.reshape(-1, d), act_b.reshape(-1), logp_b.reshape(-1)
        b_adv, b_ret = adv.reshape(-1), ret.reshape(-1)
        for _ in range(hp["update_epochs"]):
            order = torch.randperm(batch)
            for start in range(0, batch, mb):
                idx = order[start : start + mb]
                _, new_logp, entropy, v = agent.act(b_obs[idx], b_act[idx])
                ratio = (new_logp - b_logp[idx]).exp()
                a = b_adv[idx]
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg = torch.max(
                    -a * ratio, -a * ratio.clamp(1 - hp["clip_coef"], 1 + hp["clip_coef"])
                )
                loss = (
                    pg.mean()
                    - hp["ent_coef"] * entropy.mean()
                    + hp["vf_coef"] * 0.5 * ((v - b_ret[idx]) ** 2).mean()
                )
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), hp["max_grad_norm"])
                opt.step()
    wall = time.perf_counter() - t0
    emit_seed(args.seed, iterations * batch, returns, wall, t_start, torch.get_num_threads())


if __name__ == "__main__":
    main()
