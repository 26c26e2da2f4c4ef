"""rejax 0.1.3 PPO on gymnax's CartPole-v1 (workload C), all seeds in one jit.

    python rejax_ppo.py --seeds 5 --steps 100000 [--env Breakout-MinAtar|Pendulum-v1]

Workload C's rollout, epochs, minibatches and coefficients, with 64-64 tanh networks
(rejax's ``DiscretePolicy`` and ``VNetwork``). Where rejax 0.1.3 differs and cannot be
told otherwise: a constant learning rate (no anneal), ``optax.clip`` (each gradient
element clipped to +-max_grad_norm, not the global norm), the value loss always clipped,
separate Adam optimisers for actor and critic, Flax's default initialisation, and a time
limit treated as a termination (no bootstrap). None of these changes the work per step.
The gymnax 1.0.1 shim and the episode statistics are ``rejax_dqn.EpisodeStats``'s; the
last-20 column reads every copy's last 20 episodes and keeps the 20 that ended last.
Prints one ``@@RESULT`` JSON line.
"""

from __future__ import annotations

import argparse
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from common import LAST_N, emit, ppo_settings
from flax import struct
from gymnax import make as gymnax_make
from rejax import PPO as RejaxPPO
from rejax_dqn import EpisodeStats, train_seeds


class TimedStatsState(struct.PyTreeNode):
    inner: Any
    clock: jax.Array  # int32: steps this copy has taken
    ends: jax.Array  # [LAST_N] the clock at which each recent episode ended


class TimedStats(EpisodeStats):
    """``EpisodeStats`` with the step at which each recent episode ended, so that the
    copies' recent episodes can be put in one order."""

    def reset(self, key, params=None):
        obs, inner = super().reset(key, params)
        return obs, TimedStatsState(inner, jnp.int32(0), jnp.zeros((LAST_N,), jnp.int32))

    def step(self, key, state, action, params=None):
        obs, inner, reward, done, info = super().step(key, state.inner, action, params)
        slot = state.inner.finished % LAST_N
        ends = jnp.where(done, state.ends.at[slot].set(state.clock + 1), state.ends)
        return obs, TimedStatsState(inner, state.clock + 1, ends), reward, done, info


def make_algo(steps: int, env_id: str = "CartPole-v1") -> RejaxPPO:
    hp = ppo_settings(env_id)
    env, env_params = gymnax_make(env_id)
    algo = RejaxPPO.create(
        env=TimedStats(env),
        env_params=env_params,
        agent_kwargs={"activation": "tanh", "hidden_layer_sizes": (hp["hidden_dim"],) * 2},
        num_envs=hp["num_envs"],
        num_steps=hp["num_steps"],
        num_minibatches=hp["num_minibatches"],
        num_epochs=hp["update_epochs"],
        learning_rate=hp["lr"],
        gamma=hp["gamma"],
        gae_lambda=hp["gae_lambda"],
        clip_eps=hp["clip_coef"],
        ent_coef=hp["ent_coef"],
        vf_coef=hp["vf_coef"],
        max_grad_norm=hp["max_grad_norm"],
        total_timesteps=steps,
        eval_freq=steps,
        skip_initial_evaluation=True,
    )
    return algo.replace(eval_callback=lambda algo, ts, rng: jnp.float32(0))


def last20(stats, seeds: int, envs: int) -> list[float | None]:
    recent = np.asarray(stats.inner.recent).reshape(seeds, envs, LAST_N)
    ends = np.asarray(stats.ends).reshape(seeds, envs, LAST_N)
    finished = np.asarray(stats.inner.finished).reshape(seeds, envs)
    out = []
    for s in range(seeds):
        pairs = [
            (ends[s, e, j], recent[s, e, j])
            for e in range(envs)
            for j in range(min(int(finished[s, e]), LAST_N))
        ]
        pairs.sort()
        out.append(float(np.mean([r for _, r in pairs[-LAST_N:]])) if pairs else None)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--env", default="CartPole-v1")
    args = ap.parse_args()
    ts, compile_s, wall = train_seeds(make_algo(args.steps, args.env), args.seeds)
    stats = jax.device_get(ts.env_state)
    per_seed = last20(stats, args.seeds, ppo_settings(args.env)["num_envs"])
    valid = [x for x in per_seed if x is not None]
    emit(
        dict(
            seeds=args.seeds,
            steps=int(np.sum(np.asarray(jax.device_get(ts.global_step)))),
            episodes=int(np.asarray(stats.inner.finished).sum()),
            wall_s=wall,
            compile_s=compile_s,
            last20=float(np.mean(valid)) if valid else None,
            last20_per_seed=per_seed,
        )
    )


if __name__ == "__main__":
    main()
