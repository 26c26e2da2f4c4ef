"""Greedy evaluation of trained policies: in the real Gymnasium environment where
Gymnasium has the task, else in the JAX environment the run trained on (MinAtar, bsuite,
a user's own)."""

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
    space = envs[0][0].action_space
    if isinstance(space, gymnasium.spaces.Box):  # continuous: clipped to the box

        def env_action(a):
            return np.clip(np.asarray(a, np.float32).reshape(space.shape), space.low, space.high)

    else:
        env_action = int
    obs = np.zeros((m, n, obs_dim), np.float32)
    for i, s in enumerate(member_seeds):
        for j in range(n):
            o, _ = envs[i][j].reset(seed=eval_seed(s, j))
            obs[i, j] = np.ravel(o)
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
                o, r, term, trunc, _ = envs[i][j].step(env_action(actions[i, j]))
                returns[i, j] += r
                obs[i, j] = np.ravel(o)
                if term or trunc or (max_steps is not None and steps >= max_steps):
                    running[i, j] = False
    for row in envs:
        for e in row:
            e.close()
    return returns


def has_gymnasium_twin(env_id: str) -> bool:
    """Whether Gymnasium registers ``env_id`` (``"module:Env-v0"``: the id after the colon)."""
    import gymnasium

    return env_id.rpartition(":")[2] in gymnasium.registry


def evaluate_jax(
    env_id: str,
    policy: Callable[[np.ndarray], np.ndarray],
    member_seeds: list[int],
    episodes: int,
    max_steps: int | None = None,
) -> np.ndarray:
    """``evaluate_gymnasium`` in the JAX environment ``make_jax_env(env_id)``: episode
    ``j`` of seed ``s`` starts from key ``PRNGKey(eval_seed(s, j))`` and ends where it
    terminates or at the task's time limit (or ``max_steps``). Every member and episode
    steps in one jitted call per time step; ``policy`` is called on the host, as there."""
    import jax

    from rlsweep.envs.jax_envs import make_jax_env

    env = make_jax_env(env_id)
    limit = min(env.time_limit, max_steps or env.time_limit)
    m, n = len(member_seeds), episodes
    seeds = np.array([[eval_seed(s, j) for j in range(n)] for s in member_seeds])
    keys = jax.vmap(jax.vmap(lambda s: jax.random.split(jax.random.PRNGKey(s))))(seeds)
    k_reset, k_step = keys[:, :, 0], keys[:, :, 1]
    obs, state = jax.jit(jax.vmap(jax.vmap(env.reset)))(k_reset)
    step_keys = jax.jit(jax.vmap(jax.vmap(jax.random.fold_in, (0, None)), (0, None)))
    step = jax.jit(jax.vmap(jax.vmap(env.step)))
    returns = np.zeros((m, n), np.float64)
    running = np.ones((m, n), bool)
    dtype, shape = (np.int32, ()) if env.discrete else (np.float32, (env.action_dim,))
    for t in range(limit):
        actions = np.asarray(policy(np.asarray(obs)), dtype).reshape((m, n, *shape))
        obs, state, reward, terminated = step(step_keys(k_step, t), state, actions)
        returns += np.where(running, np.asarray(reward, np.float64), 0.0)
        running &= ~np.asarray(terminated, bool)
        if not running.any():
            break
    return returns


def evaluate(
    env_id: str,
    policy: Callable[[np.ndarray], np.ndarray],
    member_seeds: list[int],
    episodes: int,
    max_steps: int | None = None,
) -> np.ndarray:
    """Greedy returns [M, N]: in Gymnasium where it has the task, else in the JAX
    environment (``evaluate_jax``)."""
    fn = evaluate_gymnasium if has_gymnasium_twin(env_id) else evaluate_jax
    return fn(env_id, policy, member_seeds, episodes, max_steps=max_steps)
