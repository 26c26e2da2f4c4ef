"""The plain PyTorch reference: the seed report's listings written as the straightforward
program a student would run, one process per seed.

    python torch_reference.py --algo dqn --seed 0 --steps 50000 [--threads 1]
    python torch_reference.py --algo reinforce --seed 0 --episodes 300 [--threads 1]

Gymnasium's CartPole-v1 stepped from Python, torch.nn modules on the CPU, one update per
environment step (DQN) / one TD(0) step per environment step and one policy step per
episode (REINFORCE), a NumPy replay buffer. Same networks and hyperparameters as the
rlsweep presets (see common.py). Prints one ``@@RESULT`` JSON line.
"""

from __future__ import annotations

import argparse
import time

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
    def __init__(self, state_dim: int, action_dim: int):
        hp = REINFORCE
        self.gamma = hp["gamma"]
        self.policy_net = PolicyNetwork(state_dim, action_dim, hp["hidden_dim"])
        self.policy_optimizer = optim.Adam(self.policy_net.parameters(), lr=hp["lr_policy"])
        self.value_net = ValueNetwork(state_dim, hp["hidden_dim"])
        self.value_optimizer = optim.Adam(self.value_net.parameters(), lr=hp["lr_value"])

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

    def train(self, env, num_episodes: int, seed: int) -> tuple[list[float], int]:
        episode_returns, steps = [], 0
        for episode in range(num_episodes):
            state, _ = env.reset(seed=seed if episode == 0 else None)
            states, rewards, log_probs = [], [], []
            episode_return = 0.0
            for _ in range(MAX_STEPS):
                action, log_prob = self.select_action(state)
                next_state, reward, terminated, truncated, _ = env.step(action)
                steps += 1
                states.append(state)
                rewards.append(reward)
                log_probs.append(log_prob)
                self._update_baseline_td0(state, reward, next_state, terminated)
                state = next_state
                episode_return += reward
                if terminated or truncated:
                    break
            self._update_policy(states, rewards, log_probs)
            episode_returns.append(episode_return)
        return episode_returns, steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", choices=("dqn", "reinforce"), required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=50_000, help="DQN environment steps")
    ap.add_argument("--episodes", type=int, default=300, help="REINFORCE episodes")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    env = gym.make("CartPole-v1")
    env.action_space.seed(args.seed)
    obs_dim, n_actions = env.observation_space.shape[0], env.action_space.n
    t_start = time.time()
    t0 = time.perf_counter()
    if args.algo == "dqn":
        returns = DuelingDQNAgent(obs_dim, n_actions).train_steps(env, args.steps, args.seed)
        steps = args.steps
    else:
        returns, steps = REINFORCEAgent(obs_dim, n_actions).train(env, args.episodes, args.seed)
    wall = time.perf_counter() - t0
    emit_seed(args.seed, steps, returns, wall, t_start, torch.get_num_threads())


if __name__ == "__main__":
    main()
