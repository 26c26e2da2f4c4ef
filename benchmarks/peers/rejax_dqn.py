"""rejax 0.1.3 DQN with its dueling network on gymnax's CartPole-v1, all seeds in one jit.

    python rejax_dqn.py --seeds 5 --steps 50000 [--net rejax|spec] [--env Breakout-MinAtar]

One seed: ``jax.jit(algo.train)(key)``; several: ``jax.jit(jax.vmap(algo.train))(keys)``,
the way rejax's README trains many seeds. Compiled ahead of time
(``jit(...).lower(...).compile()``), so the wall time counts only the compiled call.

Two shims live here (site-packages is never patched):

* gymnax 1.0.1's ``Environment.step`` returns ``(obs, state, reward, terminated,
  truncated, info)``; rejax 0.1.3 unpacks gymnax 0.x's five values
  ``(obs, state, reward, done, info)``. ``EpisodeStats`` returns the five values with
  ``done = terminated | truncated`` (what gymnax 0.x's CartPole reported, and what rejax
  was written for: a truncation at step 500 is treated as a termination).
* rejax's ``DQN.create_agent`` passes ``hidden_layer_sizes=(64, 64)`` and then
  ``**agent_kwargs``, so giving ``hidden_layer_sizes`` in ``agent_kwargs`` raises "got
  multiple values for keyword argument". The 256-256 dueling agent is set with
  ``algo.replace(agent=...)`` after ``DQN.create`` instead.

``EpisodeStats`` also keeps, in the environment state, the running episode return and a
ring buffer of the last 20 finished episodes' returns, read from the final train state.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from common import DQN, LAST_N, emit, epsilon_decay_steps
from flax import linen as nn
from flax import struct
from gymnax import make as gymnax_make
from rejax import DQN as RejaxDQN
from rejax.networks import DuelingQNetwork, EpsilonGreedyPolicy


class EpisodeStatsState(struct.PyTreeNode):
    env_state: Any
    ep_return: jax.Array  # return of the episode under way
    recent: jax.Array  # [LAST_N] returns of the last finished episodes (ring buffer)
    finished: jax.Array  # int32: episodes finished so far


class EpisodeStats:
    """gymnax 1.0.1 environment -> rejax's (gymnax 0.x) step signature, plus episode
    returns kept in the state."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        if name.startswith("__") or name == "_env":  # copy/deepcopy probe before __init__
            raise AttributeError(name)
        return getattr(self._env, name)

    def reset(self, key, params=None):
        obs, state = self._env.reset(key, params)
        return obs, EpisodeStatsState(
            env_state=state,
            ep_return=jnp.float32(0),
            recent=jnp.zeros((LAST_N,), jnp.float32),
            finished=jnp.int32(0),
        )

    def step(self, key, state: EpisodeStatsState, action, params=None):
        obs, env_state, reward, terminated, truncated, info = self._env.step(
            key, state.env_state, action, params
        )
        done = jnp.logical_or(terminated, truncated)
        ret = state.ep_return + reward
        recent = jnp.where(done, state.recent.at[state.finished % LAST_N].set(ret), state.recent)
        new = EpisodeStatsState(
            env_state=env_state,
            ep_return=jnp.where(done, 0.0, ret),
            recent=recent,
            finished=state.finished + done.astype(jnp.int32),
        )
        return obs, new, reward, done, info


class SpecDuelingQNetwork(nn.Module):
    """Workload A's dueling network (rlsweep's) with rejax's interface:
    torso obs->H->ReLU->H->ReLU; value H->H/2->ReLU->1; advantage H->H/2->ReLU->|A|.
    Flax's default initialisation, as rejax's own networks. Used with ``--net spec``."""

    hidden_layer_sizes: tuple[int, ...]
    activation: Any
    action_dim: int

    @nn.compact
    def __call__(self, obs):
        x = obs.reshape((obs.shape[0], -1))
        for size in self.hidden_layer_sizes:
            x = self.activation(nn.Dense(size)(x))
        half = self.hidden_layer_sizes[-1] // 2
        value = nn.Dense(1)(self.activation(nn.Dense(half)(x)))
        adv = nn.Dense(self.action_dim)(self.activation(nn.Dense(half)(x)))
        return value + adv - jnp.mean(adv, axis=-1, keepdims=True)

    def take(self, obs, action):
        return jnp.take_along_axis(self(obs), action[:, None], axis=1).squeeze(1)


def make_algo(steps: int, net: str = "rejax", env_id: str = "CartPole-v1") -> RejaxDQN:
    hp = DQN
    env, env_params = gymnax_make(env_id)
    algo = RejaxDQN.create(
        env=EpisodeStats(env),
        env_params=env_params,
        agent="DuelingQNetwork",
        agent_kwargs={"activation": "relu"},
        ddqn=False,
        num_envs=1,
        total_timesteps=steps,
        learning_rate=hp["lr"],
        gamma=hp["gamma"],
        buffer_size=hp["buffer_size"],
        fill_buffer=hp["batch_size"],
        batch_size=hp["batch_size"],
        num_epochs=1,  # one gradient step per environment step
        target_update_freq=hp["target_update"],
        polyak=0.0,  # hard copy
        eps_start=hp["epsilon_start"],
        eps_end=hp["epsilon_min"],
        exploration_fraction=min(1.0, epsilon_decay_steps() / steps),
        eval_freq=steps,
        skip_initial_evaluation=True,
    )
    n_actions = env.action_space(env_params).n
    qnet = DuelingQNetwork if net == "rejax" else SpecDuelingQNetwork
    agent = EpsilonGreedyPolicy(qnet)(
        hidden_layer_sizes=(hp["hidden_dim"],) * 2, activation=nn.relu, action_dim=n_actions
    )
    # no evaluation during training: the one at the end of the single eval period is a no-op
    return algo.replace(agent=agent, eval_callback=lambda algo, ts, rng: jnp.float32(0))


def train_seeds(algo, seeds: int):
    """rejax's way to train seeds: ``jit(train)`` for one, ``jit(vmap(train))`` for
    several, compiled ahead of time. Returns (final train state, compile s, wall s)."""
    keys = jnp.stack([jax.random.PRNGKey(s) for s in range(seeds)])
    if seeds == 1:
        fn, arg = jax.jit(algo.train), keys[0]
    else:
        fn, arg = jax.jit(jax.vmap(algo.train)), keys
    t0 = time.perf_counter()
    compiled = fn.lower(arg).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ts, _ = compiled(arg)
    jax.block_until_ready(ts)
    return ts, compile_s, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--steps", type=int, default=50_000)
    ap.add_argument(
        "--net",
        choices=("rejax", "spec"),
        default="rejax",
        help="rejax's DuelingQNetwork, or workload A's network (128-wide streams)",
    )
    ap.add_argument("--env", default="CartPole-v1")
    args = ap.parse_args()
    algo = make_algo(args.steps, args.net, args.env)
    ts, compile_s, wall = train_seeds(algo, args.seeds)
    stats = jax.device_get(ts.env_state)
    recent = np.asarray(stats.recent).reshape(args.seeds, LAST_N)
    finished = np.asarray(stats.finished).reshape(args.seeds)
    per_seed = [
        float(recent[i, : min(int(finished[i]), LAST_N)].mean()) if finished[i] else None
        for i in range(args.seeds)
    ]
    valid = [x for x in per_seed if x is not None]
    steps = int(np.sum(np.asarray(jax.device_get(ts.global_step))))
    emit(
        dict(
            seeds=args.seeds,
            net=args.net,
            steps=steps,
            episodes=int(finished.sum()),
            wall_s=wall,
            compile_s=compile_s,
            last20=float(np.mean(valid)) if valid else None,
            last20_per_seed=per_seed,
        )
    )


if __name__ == "__main__":
    main()
