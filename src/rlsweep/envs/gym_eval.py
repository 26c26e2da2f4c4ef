"""Greedy evaluation of trained policies in the real Gymnasium environment."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

EVAL_SEED_BASE = 1_000_000  # evaluation episodes never reuse training seeds


def eval_seed(member_seed: int, episode: int) -> int:
    return EVAL_SEED_BASE + 1000 * member_seed + episode


def evaluate_gymnasium(
    env_id: str,
    policy: Callable[[np.ndarray], np.ndarray],
    member_seeds: list[int],
    episodes: int,
    max_steps: int | None = None,
) -> np.ndarray:
    """Run ``episodes`` greedy episodes per member in ``gymnasium.make(env_id)``.

    ``policy(obs [M, N, obs_dim]) -> actions [M, N]`` acts for every member and episode at
    once (one call per time step). Returns undiscounted returns [M, N].
    """
    import gymnasium  # as gym_host.check_gym_env

    m, n = len(member_seeds), episodes
    envs = [[gymnasium.make(env_id) for _ in range(n)] for _ in range(m)]
    obs_dim = int(np.prod(envs[0][0].observation_space.shape))
    obs = np.zeros((m, n, obs_dim), np.float32)
    for i, s in enumerate(member_seeds):
        for j in range(n):
            o, _ = envs[i][j].reset(seed=eval_seed(s, j))
            obs[i, j] = o
    returns = np.zeros((m, n), np.float64)
    running = np.ones((m, n), bool)
    steps = 0
    while running.any():
        actions = np.asarray(policy(obs))
        steps += 1
        for i in range(m):
            for j in range(n):
                if not running[i, j]:
                    continue
                o, r, term, trunc, _ = envs[i][j].step(int(actions[i, j]))
                returns[i, j] += r
                obs[i, j] = o
                if term or trunc or (max_steps is not None and steps >= max_steps):
                    running[i, j] = False
    for row in envs:
        for e in row:
            e.close()
    return returns
