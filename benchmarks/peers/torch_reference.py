"""The plain PyTorch reference: the seed report's listings written as the straightforward
program a student would run, one process per seed.

    python torch_reference.py --algo dqn --seed 0 --steps 50000 [--threads 1]
    python torch_reference.py --algo reinforce --seed 0 --episodes 300 [--threads 1]
    python torch_reference.py --algo reinforce --env Acrobot-v1 --baseline none \
        --hidden-dim 256 --lr-policy 0.001076 --episodes 500 --returns-out seed0.json

Gymnasium's CartPole-v1 (or ``--env``) stepped from Python, torch.nn modules on the CPU, one update per
environment step (DQN) / one TD(0) step per environment step and one policy step per
episode (REINFORCE), a NumPy replay buffer. Same networks and hyperparameters as the
rlsweep presets (see common.py); REINFORCE's baseline (``td0`` or ``none``: the bare
discounted return), width and learning rates can be overridden. Prints one ``@@RESULT``
JSON line; ``--returns-out`` also writes the per-episode returns and lengths (REINFORCE).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
from common import DQN, MAX_STEPS, REINFORCE, emit_seed


# ---------------------------------------------------------------- Dueling DQN (Listings 1-2)
class DuelingDQN(nn.Module):
    def __init__(self, state_dim: int, action_dim: int, hidden_dim: int):
        super().__init__()
        self.feature = nn.Sequential(
            nn.Linear(state_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(),
        )
        self.value_stream = nn.Sequential(
            nn.Linear(hidden_dim, hidden_dim // 2), nn.ReLU(), nn.Linear(hidden_dim // 2, 1)
        )
        self.advantage_stream = nn.Sequential(
            nn.Linear(hidden_dim, hidden_dim // 2),
            nn.ReLU(),
            nn.Linear(hidden_dim // 2, action_dim),
        )

    def forward(self, state):
        features = self.feature(state)
        value = self.value_stream(features)
        advantages = self.advantage_stream(features)
        return value + (advantages - advantages.mean(dim=1, keepdim=True))  # Type-1 (mean)


class ReplayBuffer:
    """Circular NumPy buffer, uniform sampling with replacement (as rlsweep's)."""

    def __init__(self, capacity: int, obs_dim: int):
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.dones = np.zeros(capacity, np.float32)
        self.capacity, self.ptr, self.size = capacity, 0, 0

    def push(self, s, a, r, s2, done):
        i = self.ptr
        self.obs[i], self.actions[i], self.rewards[i] = s, a, r
        self.next_obs[i], self.dones[i] = s2, done
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int):
        idx = np.random.randint(0, self.size, size=batch_size)
        return (
            self.obs[idx],
            self.actions[idx],
            self.rewards[idx],
            self.next_obs[idx],
            self.dones[idx],
        )

    def __len__(self):
        return self.size


class DuelingDQNAgent:
    def __init__(self, state_dim: int, action_dim: int):
        hp = DQN
        self.action_dim = action_dim
        self.gamma = hp["gamma"]
        self.epsilon = hp["epsilon_start"]
        self.epsilon_min, self.epsilon_decay = hp["epsilon_min"], hp["epsilon_decay"]
        self.batch_size, self.target_update = hp["batch_size"], hp["target_update"]
        self.update_count = 0
        self.policy_net = DuelingDQN(state_dim, action_dim, hp["hidden_dim"])
        self.target_net = DuelingDQN(state_dim, action_dim, hp["hidden_dim"])
        self.target_net.load_state_dict(self.policy_net.state_dict())
        self.target_net.eval()
        self.optimizer = optim.Adam(self.policy_net.parameters(), lr=hp["lr"])
        self.buffer = ReplayBuffer(hp["buffer_size"], state_dim)

    def select_action(self, state):
        if np.random.rand() < self.epsilon:
            return np.random.randint(self.action_dim)
        state = torch.FloatTensor(state).unsqueeze(0)
        with torch.no_grad():
            q_values = self.policy_net(state)
        return q_values.argmax().item()

    def update(self):
        if len(self.buffer) < self.batch_size:
            return 0.0
        states, actions, rewards, next_states, dones = self.buffer.sample(self.batch_size)
        states = torch.from_numpy(states)
        actions = torch.from_numpy(actions)
        rewards = torch.from_numpy(rewards)
        next_states = torch.from_numpy(next_states)
        dones = torch.from_numpy(dones)
        q_values = self.policy_net(states).gather(1, actions.unsqueeze(1))
        with torch.no_grad():
            next_q_values = self.target_net(next_states).max(1)[0]
        target_q_values = rewards + (1 - dones) * self.gamma * next_q_values
        loss = F.mse_loss(q_values.squeeze(1), target_q_values)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.update_count += 1
        if self.update_count % self.target_update == 0:
            self.target_net.load_state_dict(self.policy_net.state_dict())
        self.epsilon = max(self.epsilon * self.epsilon_decay, self.epsilon_min)
        return loss.item()

    def train_steps(self, env, total_steps: int, seed: int) -> list[float]:
        """Train for exactly ``total_steps`` environment steps (a cut-off episode at the
        end is not recorded)."""
        episode_returns = []
        state, _ = env.reset(seed=seed)
        episode_return = 0.0
        for _ in range(total_steps):
            action = self.select_action(state)
            next_state, reward, terminated, truncated, _ = env.step(action)
            # the TRUE next state; only termination stops the bootstrap
            self.buffer.push(state, action, reward, next_state, terminated)
            state = next_state
            episode_return += reward
            self.update()
            if terminated or truncated:
                episode_returns.append(episode_return)
                state, _ = env.reset()
                episode_return = 0.0
        return episode_returns


# ------------------------------------------------------------- REINFORCE + TD(0) (Listing 3)
class PolicyNetwork(nn.Module):
    def __init__(self, state_dim: int, action_dim: int, hidden_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, action_dim),
        )

    def forward(self, state):
        return torch.distributions.Categorical(logits=self.net(state))


class ValueNetwork(nn.Module):
    def __init__(self, state_dim: int, hidden_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, 1),
        )

    def forward(self, state):
        return self.net(state)


class REINFORCEAgent:
    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        baseline: str = "td0",
        hidden_dim: int = REINFORCE["hidden_dim"],
        lr_policy: float = REINFORCE["lr_policy"],
        lr_value: float = REINFORCE["lr_value"],
    ):
        if baseline not in ("td0", "none"):
            raise ValueError(f"unknown baseline {baseline!r}")
        self.gamma = REINFORCE["gamma"]
        self.baseline = baseline
        self.policy_net = PolicyNetwork(state_dim, action_dim, hidden_dim)
        self.policy_optimizer = optim.Adam(self.policy_net.parameters(), lr=lr_policy)
        self.value_net = self.value_optimizer = None
        if baseline == "td0":
            self.value_net = ValueNetwork(state_dim, hidden_dim)
            self.value_optimizer = optim.Adam(self.value_net.parameters(), lr=lr_value)

    def _update_baseline_td0(self, state, reward, next_state, terminated):
        state_tensor = torch.FloatTensor(state).unsqueeze(0)
        next_state_tensor = torch.FloatTensor(next_state).unsqueeze(0)
        with torch.no_grad():
            # rlsweep's semantics: only termination zeroes the bootstrap (the listing
            # also zeroes it on truncation)
            next_value = 0.0 if terminated else self.value_net(next_state_tensor)
        td_target = torch.tensor([[reward]], dtype=torch.float32) + self.gamma * next_value
        current_value = self.value_net(state_tensor)
        value_loss = F.mse_loss(current_value, td_target)
        self.value_optimizer.zero_grad()
        value_loss.backward()
        self.value_optimizer.step()

    def calculate_returns(self, rewards):
        returns, R = [], 0.0
        for r in reversed(rewards):
            R = r + self.gamma * R
            returns.insert(0, R)
        return torch.tensor(returns, dtype=torch.float32)

    def _update_policy(self, states, rewards, log_probs):
        returns = self.calculate_returns(rewards)
        if self.value_net is None:  # no baseline: the advantage is G_t itself
            advantages = returns
        else:
            states = torch.FloatTensor(np.array(states))
            with torch.no_grad():
                state_values = self.value_net(states).squeeze(-1)
            advantages = returns - state_values
        if len(advantages) > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        policy_loss = 0
        for log_prob, advantage in zip(log_probs, advantages):
            policy_loss -= log_prob * advantage
        self.policy_optimizer.zero_grad()
        policy_loss.backward()
        self.policy_optimizer.step()

    def select_action(self, state):
        dist = self.policy_net(torch.FloatTensor(state))
        action = dist.sample()
        return action.item(), dist.log_prob(action)

    def train(self, env, num_episodes: int, seed: int) -> tuple[list[float], list[int], int]:
        """Returns the episodes' returns, their lengths and the total environment steps."""
        episode_returns, episode_lengths, steps = [], [], 0
        for episode in range(num_episodes):
            state, _ = env.reset(seed=seed if episode == 0 else None)
            states, rewards, log_probs = [], [], []
            episode_return = 0.0
            length = 0
            for _ in range(MAX_STEPS):
                action, log_prob = self.select_action(state)
                next_state, reward, terminated, truncated, _ = env.step(action)
                steps += 1
                length += 1
                states.append(state)
                rewards.append(reward)
                log_probs.append(log_prob)
                if self.value_net is not None:
                    self._update_baseline_td0(state, reward, next_state, terminated)
                state = next_state
                episode_return += reward
                if terminated or truncated:
                    break
            self._update_policy(states, rewards, log_probs)
            episode_returns.append(episode_return)
            episode_lengths.append(length)
        return episode_returns, episode_lengths, steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", choices=("dqn", "reinforce"), required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=50_000, help="DQN environment steps")
    ap.add_argument("--episodes", type=int, default=300, help="REINFORCE episodes")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--env", default="CartPole-v1", help="Gymnasium environment id")
    rf = ap.add_argument_group("REINFORCE (defaults: common.REINFORCE)")
    rf.add_argument("--baseline", choices=("td0", "none"), default="td0")
    rf.add_argument("--hidden-dim", type=int, default=REINFORCE["hidden_dim"])
    rf.add_argument("--lr-policy", type=float, default=REINFORCE["lr_policy"])
    rf.add_argument("--lr-value", type=float, default=REINFORCE["lr_value"])
    rf.add_argument(
        "--returns-out", type=Path, help="write the per-episode returns and lengths as JSON"
    )
    args = ap.parse_args()
    if args.returns_out is not None and args.algo != "reinforce":
        ap.error("--returns-out is only supported with --algo reinforce")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    env = gym.make(args.env)
    env.action_space.seed(args.seed)
    obs_dim, n_actions = env.observation_space.shape[0], env.action_space.n
    t_start = time.time()
    t0 = time.perf_counter()
    if args.algo == "dqn":
        returns = DuelingDQNAgent(obs_dim, n_actions).train_steps(env, args.steps, args.seed)
        steps = args.steps
    else:
        agent = REINFORCEAgent(
            obs_dim,
            n_actions,
            baseline=args.baseline,
            hidden_dim=args.hidden_dim,
            lr_policy=args.lr_policy,
            lr_value=args.lr_value,
        )
        returns, lengths, steps = agent.train(env, args.episodes, args.seed)
    wall = time.perf_counter() - t0
    if args.returns_out is not None:
        row = dict(
            seed=args.seed,
            env=args.env,
            baseline=args.baseline,
            hidden_dim=args.hidden_dim,
            lr_policy=args.lr_policy,
            lr_value=args.lr_value if args.baseline == "td0" else None,  # unused: none
            episodes=len(returns),
            returns=[float(r) for r in returns],
            lengths=lengths,
            steps=steps,
            wall_s=wall,
        )
        args.returns_out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.returns_out.with_name(args.returns_out.name + ".tmp")
        tmp.write_text(json.dumps(row))
        tmp.replace(args.returns_out)  # atomic: a killed run leaves no partial JSON
    emit_seed(args.seed, steps, returns, wall, t_start, torch.get_num_threads())


if __name__ == "__main__":
    main()
