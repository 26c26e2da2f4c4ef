"""gymnax's classic-control ports against Gymnasium's reference envs: CartPole-v1,
Acrobot-v1 and MountainCar-v0 (the one-step dynamics, time limits and resets; the float64
formula check for the first two).

What is checked, per task:

* one-step dynamics: states are collected from real ``gymnasium.make(id)`` rollouts (seeded,
  resetting on episode end); every state is stepped with EVERY action both in Gymnasium
  (``env.unwrapped.state = ...``) and in the port (one ``jax.jit(jax.vmap(step))`` call over
  all of them). Observations must agree within 1e-5 (absolute), rewards and termination
  exactly, except for transitions whose next state lies within 1e-6 of a termination
  threshold (float32 vs float64 may legitimately disagree there): those are counted,
  excluded from the reward/termination comparison only, and must be < 1% of the total.
  Besides random-action rollouts, each task gets rollouts of a simple seeded policy (CartPole:
  drive the cart off the track; Acrobot: energy pumping) so that the x threshold and the
  Acrobot goal, which random actions never reach, are in the comparison too;
* the same port code under ``jax.enable_x64`` reproduces Gymnasium to ~1e-9 on states drawn
  over the whole state box (including Acrobot's velocity clipping and angle wrapping);
* time limit: Gymnasium truncates at exactly step 500 (never terminating under a policy that
  cannot fail), ``JaxEnv.time_limit == 500``, and the port run from the same start state
  under the same policy does not terminate (nor reset) before or after step 500, so the
  engine's own truncation at ``time_limit`` is what ends the episode;
* reset: 2000 port resets lie in Gymnasium's reset box, spread over it like Gymnasium's own
  resets do, and their observations follow Gymnasium's observation formula.

Gymnasium's state types (gymnasium 1.x): CartPole keeps a float64 ndarray of 4
(x, x_dot, theta, theta_dot); Acrobot a float32 ndarray of 4 after reset and a float64
ndarray of 4 (theta1, theta2, dtheta1, dtheta2) after a step. Each collected state is rounded
to float32 once, and both sides start from exactly these values (Gymnasium gets them as a
float64 ndarray), so only the arithmetic precision differs.
"""

from __future__ import annotations

import math

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlsweep.envs.jax_envs import make_jax_env

OBS_ATOL = 1e-5  # one-step observations, float32 port vs float64 reference
THRESHOLD_EPS = 1e-6  # "near a termination threshold"
MAX_NEAR_FRACTION = 0.01
TIME_LIMIT = 500

CARTPOLE_X_THRESHOLD = 2.4
CARTPOLE_THETA_THRESHOLD = 12 * 2 * math.pi / 360

# gymnax EnvState field order == Gymnasium's state vector order
FIELDS = {
    "CartPole-v1": ("x", "x_dot", "theta", "theta_dot"),
    "Acrobot-v1": ("joint_angle1", "joint_angle2", "velocity_1", "velocity_2"),
    "MountainCar-v0": ("position", "velocity"),
}
MOUNTAINCAR_GOAL = 0.5


# --- helpers ------------------------------------------------------------------------------


def _random_policy(env, rng, episode):
    return int(env.action_space.sample())


def _cartpole_drive_off_policy(env, rng, episode):
    """Balance the pole while driving the cart to x = +-3 (alternating), 20% random actions.

    Random CartPole episodes always end by the pole angle (the cart never gets near
    |x| = 2.4), so without these rollouts the x threshold would go untested.
    """
    if rng.random() < 0.2:
        return int(env.action_space.sample())
    x, x_dot, theta, theta_dot = env.unwrapped.state
    target = 3.0 if episode % 2 == 0 else -3.0
    return int(theta + 0.5 * theta_dot + 0.05 * (x - target) + 0.1 * x_dot > 0)


def _acrobot_pumping_policy(env, rng, episode):
    """Torque along the second joint's velocity (energy pumping), 30% random actions.

    Random actions essentially never swing Acrobot up (0 terminations in thousands of
    steps), so without these rollouts the termination comparison would only ever see
    ``False``; this policy reaches the goal every ~100-300 steps.
    """
    if rng.random() < 0.3:
        return int(env.action_space.sample())
    return 2 if env.unwrapped.state[3] > 0 else 0


def _mountaincar_pumping_policy(env, rng, episode):
    """Push along the velocity (energy pumping), 20% random actions: random actions never
    reach the flag in 200 steps, this policy does in about 100-150."""
    if rng.random() < 0.2:
        return int(env.action_space.sample())
    return 2 if env.unwrapped.state[1] >= 0 else 0


def _collect_states(env_id: str, n: int, policy, seed: int):
    """States visited by a real Gymnasium rollout (pre-step states, never terminal)."""
    env = gym.make(env_id)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    states, times, n_terminated = [], [], 0
    t = episode = 0
    while len(states) < n:
        states.append(np.array(env.unwrapped.state, dtype=np.float64))
        times.append(t)
        _, _, terminated, truncated, _ = env.step(policy(env, rng, episode))
        t += 1
        if terminated or truncated:
            n_terminated += int(terminated)
            env.reset()
            t = 0
            episode += 1
    env.close()
    return np.stack(states), np.asarray(times, np.int32), n_terminated


def _gym_step_all(env_id: str, states32: np.ndarray, n_actions: int):
    """Step Gymnasium's reference dynamics from every state with every action."""
    env = gym.make(env_id)
    env.reset(seed=0)
    u = env.unwrapped
    n = len(states32)
    obs = np.empty((n, n_actions, u.observation_space.shape[0]), np.float32)
    rew = np.empty((n, n_actions), np.float64)
    term = np.empty((n, n_actions), bool)
    next_state = np.empty((n, n_actions, states32.shape[1]), np.float64)
    for i, s in enumerate(states32):
        for a in range(n_actions):
            u.state = s.astype(np.float64)  # a fresh float64 ndarray, as gymnasium keeps it
            if hasattr(u, "steps_beyond_terminated"):  # CartPole: "pole has not fallen yet"
                u.steps_beyond_terminated = None
            o, r, te, tr, _ = u.step(a)
            assert tr is False  # the unwrapped env never truncates; TimeLimit does
            obs[i, a], rew[i, a], term[i, a] = o, r, te
            next_state[i, a] = np.asarray(u.state, np.float64)
    env.close()
    return obs, rew, term, next_state


def _state_class(jenv):
    _, s0 = jenv.reset(jax.random.PRNGKey(0))
    return type(s0)


def _make_port_state(jenv, env_id: str, states32: np.ndarray, times: np.ndarray):
    cls = _state_class(jenv)
    states32 = np.asarray(states32, np.float32)
    fields = {f: jnp.asarray(states32[..., j]) for j, f in enumerate(FIELDS[env_id])}
    return cls(**fields, time=jnp.asarray(times, jnp.int32))


def _port_step_all(jenv, env_id: str, states32: np.ndarray, times: np.ndarray):
    """Step the port from every state with every action, in one jit(vmap) call."""
    n, n_act = len(states32), jenv.n_actions
    batch = _make_port_state(
        jenv, env_id, np.repeat(states32, n_act, axis=0), np.repeat(times, n_act)
    )
    for f in FIELDS[env_id]:
        assert getattr(batch, f).dtype == jnp.float32
    actions = jnp.asarray(np.tile(np.arange(n_act), n), jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(1), n * n_act)
    obs, ns, rew, term = jax.jit(jax.vmap(jenv.step))(keys, batch, actions)
    next_state = np.stack([np.asarray(getattr(ns, f), np.float64) for f in FIELDS[env_id]], axis=-1)
    return (
        np.asarray(obs).reshape(n, n_act, -1),
        np.asarray(rew).reshape(n, n_act),
        np.asarray(term).reshape(n, n_act),
        next_state.reshape(n, n_act, len(FIELDS[env_id])),
        np.asarray(ns.time).reshape(n, n_act),
    )


def _near_threshold(env_id: str, next_state: np.ndarray) -> np.ndarray:
    """Next states within THRESHOLD_EPS of a termination threshold."""
    if env_id == "CartPole-v1":
        x, theta = next_state[..., 0], next_state[..., 2]
        return (np.abs(np.abs(x) - CARTPOLE_X_THRESHOLD) < THRESHOLD_EPS) | (
            np.abs(np.abs(theta) - CARTPOLE_THETA_THRESHOLD) < THRESHOLD_EPS
        )
    if env_id == "MountainCar-v0":
        return np.abs(next_state[..., 0] - MOUNTAINCAR_GOAL) < THRESHOLD_EPS
    a1, a2 = next_state[..., 0], next_state[..., 1]
    height = -np.cos(a1) - np.cos(a1 + a2)
    return np.abs(height - 1.0) < THRESHOLD_EPS


# --- one-step dynamics --------------------------------------------------------------------

# (env_id, [(policy, n_states, seed)], min terminating transitions among those compared)
DYNAMICS_CASES = [
    ("CartPole-v1", [(_random_policy, 3000, 0), (_cartpole_drive_off_policy, 2000, 1)], 100),
    ("Acrobot-v1", [(_random_policy, 2000, 0), (_acrobot_pumping_policy, 2000, 1)], 30),
    ("MountainCar-v0", [(_random_policy, 2000, 0), (_mountaincar_pumping_policy, 2000, 1)], 10),
]


@pytest.mark.parametrize(
    "env_id,rollouts,min_terminal", DYNAMICS_CASES, ids=[c[0] for c in DYNAMICS_CASES]
)
def test_one_step_dynamics_match_gymnasium(env_id, rollouts, min_terminal):
    jenv = make_jax_env(env_id)
    gym_env = gym.make(env_id)
    n_actions = int(gym_env.action_space.n)
    assert jenv.n_actions == n_actions
    assert jenv.obs_dim == gym_env.observation_space.shape[0]
    gym_env.close()

    collected = [_collect_states(env_id, n, pol, seed) for pol, n, seed in rollouts]
    states = np.concatenate([c[0] for c in collected])
    times = np.concatenate([c[1] for c in collected])
    states32 = states.astype(np.float32)
    n_random = rollouts[0][1]
    assert rollouts[0][0] is _random_policy and n_random >= 1000

    g_obs, g_rew, g_term, g_next = _gym_step_all(env_id, states32, n_actions)
    p_obs, p_rew, p_term, p_next, p_time = _port_step_all(jenv, env_id, states32, times)

    assert p_obs.dtype == np.float32 and p_rew.dtype == np.float32
    assert p_obs.shape == g_obs.shape
    np.testing.assert_array_equal(p_time, np.broadcast_to(times[:, None] + 1, p_time.shape))

    # observations: every transition, near-threshold ones included
    obs_err = np.abs(p_obs.astype(np.float64) - g_obs.astype(np.float64))
    max_err = float(obs_err.max())
    worst = np.unravel_index(int(obs_err.argmax()), obs_err.shape)
    assert max_err < OBS_ATOL, (
        f"{env_id}: max |obs_port - obs_gym| = {max_err:.3g} at state {states32[worst[0]]!r}, "
        f"action {worst[1]}, obs component {worst[2]}"
    )

    # rewards and termination: exactly, away from the thresholds
    near = _near_threshold(env_id, g_next) | _near_threshold(env_id, p_next)
    n_total = near.size
    n_near = int(near.sum())
    assert n_near < MAX_NEAR_FRACTION * n_total, f"{env_id}: {n_near}/{n_total} near a threshold"
    keep = ~near
    assert int(keep.sum()) >= 1000 * n_actions

    bad_term = np.argwhere((p_term != g_term) & keep)
    assert len(bad_term) == 0, (
        f"{env_id}: termination differs on {len(bad_term)} transitions, first: state "
        f"{states32[bad_term[0][0]]!r}, action {bad_term[0][1]}, gym {g_term[tuple(bad_term[0])]}"
    )
    bad_rew = np.argwhere((p_rew.astype(np.float64) != g_rew) & keep)
    assert len(bad_rew) == 0, (
        f"{env_id}: reward differs on {len(bad_rew)} transitions, first: state "
        f"{states32[bad_rew[0][0]]!r}, action {bad_rew[0][1]}: port "
        f"{p_rew[tuple(bad_rew[0])]} vs gym {g_rew[tuple(bad_rew[0])]}"
    )

    # the comparison must have seen both outcomes, or "termination agrees" says little
    n_term = int((g_term & keep).sum())
    assert min_terminal <= n_term < int(keep.sum())
    if env_id == "Acrobot-v1":
        assert set(np.unique(g_rew[keep])) == {-1.0, 0.0}
    elif env_id == "MountainCar-v0":
        assert set(np.unique(g_rew[keep])) == {-1.0}
        # the left wall stops the car: some compared steps hit it
        assert int((g_next[..., 0] == -1.2).sum()) >= 5
    else:
        assert set(np.unique(g_rew[keep])) == {1.0}  # every collected state is non-terminal
        # both thresholds, on both sides, decide some of the compared terminations
        x, theta = g_next[..., 0], g_next[..., 2]
        for side in (-1, 1):
            assert int((keep & (side * x > CARTPOLE_X_THRESHOLD)).sum()) >= 10
            assert int((keep & (side * theta > CARTPOLE_THETA_THRESHOLD)).sum()) >= 10

    print(
        f"\n{env_id}: {len(states)} states x {n_actions} actions = {n_total} transitions, "
        f"{sum(c[2] for c in collected)} episode ends by termination in the rollouts, "
        f"{n_term} terminating transitions compared, max obs err {max_err:.3g} "
        f"(per component {obs_err.max(axis=(0, 1))}), {n_near} near-threshold excluded"
    )


# Uniform boxes over (and for CartPole's velocities, beyond) everything an episode visits;
# for Acrobot they reach the velocity bounds, so clipping and angle wrapping get exercised.
STATE_BOX = {
    "CartPole-v1": np.array([2.4, 3.0, CARTPOLE_THETA_THRESHOLD, 3.5]),
    "Acrobot-v1": np.array([math.pi, math.pi, 4 * math.pi, 9 * math.pi]),
}


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_dynamics_formulas_match_gymnasium_in_float64_on_the_whole_state_box(env_id):
    """The same port code run in float64 reproduces Gymnasium to ~1e-9, anywhere.

    This separates "same equations" from "float32 is close enough": with float64 inputs,
    any formula difference (a constant, the integrator, the velocity clipping, the angle
    wrapping, a threshold) shows up far above 1e-9.
    """
    n = 3000
    box = STATE_BOX[env_id]
    rng = np.random.default_rng(11)
    states = rng.uniform(-box, box, size=(n, 4))
    jenv = make_jax_env(env_id)
    n_act = jenv.n_actions
    g_obs, g_rew, g_term, g_next = _gym_step_all(env_id, states, n_act)

    with jax.enable_x64(True):
        cls = _state_class(jenv)
        S = np.repeat(states, n_act, axis=0)
        batch = cls(
            **{f: jnp.asarray(S[:, j], jnp.float64) for j, f in enumerate(FIELDS[env_id])},
            time=jnp.zeros(n * n_act, jnp.int32),
        )
        actions = jnp.asarray(np.tile(np.arange(n_act), n), jnp.int32)
        keys = jax.random.split(jax.random.PRNGKey(1), n * n_act)
        _, ns, p_rew, p_term = jax.jit(jax.vmap(jenv.step))(keys, batch, actions)
        assert all(getattr(ns, f).dtype == jnp.float64 for f in FIELDS[env_id])
        p_next = np.stack([np.asarray(getattr(ns, f)) for f in FIELDS[env_id]], axis=-1)
    p_next = p_next.reshape(n, n_act, 4)
    p_rew, p_term = np.asarray(p_rew).reshape(n, n_act), np.asarray(p_term).reshape(n, n_act)

    diff = p_next - g_next
    if env_id == "Acrobot-v1":
        # angles are wrapped to [-pi, pi]; exactly at the edge gymnasium keeps +pi where
        # gymnax maps it to -pi (the same angle): only there compare modulo 2 pi
        edge = np.abs(g_next[..., :2]) > math.pi - 1e-9
        diff[..., :2] = np.where(
            edge, (diff[..., :2] + math.pi) % (2 * math.pi) - math.pi, diff[..., :2]
        )
        speed_clipped = np.isclose(
            np.abs(g_next[..., 2:]), [4 * math.pi, 9 * math.pi], rtol=0, atol=1e-12
        )
        assert speed_clipped[..., 0].sum() > 100 and speed_clipped[..., 1].sum() > 100
        # angles that crossed +-pi during the step (so were wrapped)
        before, after = states[:, None, :2], g_next[..., :2]
        crossed = (
            (np.abs(before) > math.pi / 2)
            & (np.abs(after) > math.pi / 2)
            & (np.sign(before) != np.sign(after))
        )
        assert crossed.sum() > 100
    max_diff = float(np.abs(diff).max())
    assert max_diff < 1e-9, f"{env_id}: float64 port vs gymnasium next state differ by {max_diff}"

    near = _near_threshold(env_id, g_next)  # float64 both sides: should essentially never
    assert near.sum() <= 2
    np.testing.assert_array_equal(p_term[~near], g_term[~near])
    np.testing.assert_array_equal(p_rew[~near], g_rew[~near])
    assert 0 < g_term.sum() < g_term.size
    print(
        f"\n{env_id}: float64 port vs gymnasium on {n} x {n_act} box states: "
        f"max next-state diff {max_diff:.3g}, {int(g_term.sum())} terminating"
    )


# --- time limit / truncation --------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_time_limit_is_500_in_gymnasium_and_port(env_id):
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == TIME_LIMIT
    assert gym.spec(env_id).max_episode_steps == TIME_LIMIT
    env.close()
    assert make_jax_env(env_id).time_limit == TIME_LIMIT


def _cartpole_upright_np(s):
    """A feedback policy that keeps CartPole upright and centred for 500+ steps."""
    return int(s[2] + 0.5 * s[3] + 0.05 * s[0] + 0.1 * s[1] > 0)


def _cartpole_upright_jax(state):
    return (state.theta + 0.5 * state.theta_dot + 0.05 * state.x + 0.1 * state.x_dot > 0).astype(
        jnp.int32
    )


# (env_id, gymnasium policy(state) -> action, port policy(state) -> action, reset seed)
TRUNCATION_CASES = [
    # zero torque from a small-angle start: Acrobot only swings, never reaches the goal
    ("Acrobot-v1", lambda s: 1, lambda st: jnp.int32(1), 7),
    ("CartPole-v1", _cartpole_upright_np, _cartpole_upright_jax, 3),
]


@pytest.mark.parametrize(
    "env_id,gym_policy,port_policy,seed", TRUNCATION_CASES, ids=[c[0] for c in TRUNCATION_CASES]
)
def test_truncation_at_500_and_port_does_not_terminate(env_id, gym_policy, port_policy, seed):
    env = gym.make(env_id)
    env.reset(seed=seed)
    s0 = np.array(env.unwrapped.state)
    gym_obs, first_truncation, step_reward = [], None, 1.0 if env_id == "CartPole-v1" else -1.0
    for t in range(1, TIME_LIMIT + 100):
        obs, reward, terminated, truncated, _ = env.step(gym_policy(env.unwrapped.state))
        assert not terminated, f"{env_id}: Gymnasium terminated at step {t}"
        assert reward == step_reward
        gym_obs.append(obs)
        if truncated:
            first_truncation = t
            break
    env.close()
    assert first_truncation == TIME_LIMIT

    # the port, from the same start state under the same policy, for 600 steps
    jenv = make_jax_env(env_id)
    n_steps = TIME_LIMIT + 100
    start = _make_port_state(jenv, env_id, s0.astype(np.float32), np.int32(0))

    def body(state, key):
        obs, state, reward, terminated = jenv.step(key, state, port_policy(state))
        return state, (obs, reward, terminated)

    keys = jax.random.split(jax.random.PRNGKey(5), n_steps)
    final, (p_obs, p_rew, p_term) = jax.jit(lambda s, k: jax.lax.scan(body, s, k))(start, keys)
    p_term = np.asarray(p_term)
    assert not p_term[:TIME_LIMIT].any(), (
        f"{env_id}: port terminated at step {int(np.argmax(p_term)) + 1}, within {TIME_LIMIT}"
    )
    # the adapter neither truncates nor resets: still running, counter past the limit
    assert not p_term.any()
    assert int(final.time) == n_steps
    np.testing.assert_array_equal(np.asarray(p_rew), np.full(n_steps, step_reward, np.float32))

    if env_id == "Acrobot-v1":
        # open-loop small oscillations: the two trajectories stay together for all 500 steps
        traj_err = np.abs(np.asarray(p_obs[:TIME_LIMIT]) - np.stack(gym_obs)).max()
        print(f"\nAcrobot zero-torque 500-step trajectory: max obs err {traj_err:.3g}")
        assert traj_err < 1e-3


# --- reset distribution -------------------------------------------------------------------

RESET_BOUND = {"CartPole-v1": 0.05, "Acrobot-v1": 0.1}


def _gym_obs_formula(env_id: str, s: np.ndarray) -> np.ndarray:
    """Gymnasium's observation of state s (cartpole.py: the state; acrobot.py: _get_ob)."""
    if env_id == "CartPole-v1":
        return np.array(s, dtype=np.float32)
    return np.array(
        [math.cos(s[0]), math.sin(s[0]), math.cos(s[1]), math.sin(s[1]), s[2], s[3]],
        dtype=np.float32,
    )


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_reset_distribution_matches_gymnasium(env_id):
    n = 2000
    bound = RESET_BOUND[env_id]
    jenv = make_jax_env(env_id)
    keys = jax.random.split(jax.random.PRNGKey(2024), n)
    p_obs, p_state = jax.jit(jax.vmap(jenv.reset))(keys)
    p_obs = np.asarray(p_obs)
    P = np.stack([np.asarray(getattr(p_state, f)) for f in FIELDS[env_id]], axis=1)
    assert P.dtype == np.float32 and p_obs.dtype == np.float32
    assert p_obs.shape == (n, jenv.obs_dim)
    np.testing.assert_array_equal(np.asarray(p_state.time), np.zeros(n))
    assert np.all(np.abs(P) <= bound)
    assert len(np.unique(P[:, 0])) > 0.99 * n  # different keys give different states

    # Gymnasium's own resets (one seeded env, reset repeatedly)
    env = gym.make(env_id)
    env.reset(seed=2024)
    G = [np.array(env.unwrapped.state, np.float64)]
    for _ in range(n - 1):
        env.reset()
        G.append(np.array(env.unwrapped.state, np.float64))
    G = np.stack(G)
    # the reference formula, checked against what Gymnasium really returns
    o, _ = env.reset()
    np.testing.assert_array_equal(o, _gym_obs_formula(env_id, env.unwrapped.state))
    if env_id == "Acrobot-v1":
        np.testing.assert_allclose(o, env.unwrapped._get_ob(), rtol=0, atol=1e-7)
    env.close()
    assert np.all(np.abs(G) <= bound)

    # both uniform on [-bound, bound]^4: deciles close to the uniform ones and to each other
    q = np.linspace(0.1, 0.9, 9)
    uniform_q = -bound + 2 * bound * q
    pq, gq = np.quantile(P, q, axis=0), np.quantile(G, q, axis=0)  # (9, 4)
    assert np.abs(pq - uniform_q[:, None]).max() < 0.1 * bound
    assert np.abs(pq - gq).max() < 0.15 * bound  # two samples: ~3 sigma of the noise
    assert np.all(P.min(axis=0) < -0.95 * bound) and np.all(P.max(axis=0) > 0.95 * bound)

    # the port's reset observation follows Gymnasium's observation formula
    expected = np.stack([_gym_obs_formula(env_id, s) for s in P.astype(np.float64)])
    np.testing.assert_allclose(p_obs, expected, rtol=0, atol=1e-6)


def test_mountaincar_time_limit_and_reset_match_gymnasium():
    """MountainCar-v0: Gymnasium's limit of 200 steps is the port's ``time_limit``, and the
    port's resets follow Gymnasium's: position uniform on [-0.6, -0.4], velocity 0, the
    observation the state."""
    env_id = "MountainCar-v0"
    jenv = make_jax_env(env_id)
    assert gym.spec(env_id).max_episode_steps == 200 == jenv.time_limit
    n = 2000
    p_obs, p_state = jax.jit(jax.vmap(jenv.reset))(jax.random.split(jax.random.PRNGKey(3), n))
    pos, vel = np.asarray(p_state.position), np.asarray(p_state.velocity)
    np.testing.assert_array_equal(np.asarray(p_obs), np.stack([pos, vel], axis=1))
    np.testing.assert_array_equal(vel, np.zeros(n))
    assert pos.min() >= -0.6 and pos.max() <= -0.4
    env = gym.make(env_id)
    env.reset(seed=3)
    g = [env.unwrapped.state[0]] + [env.reset()[0][0] for _ in range(n - 1)]
    env.close()
    q = np.linspace(0.1, 0.9, 9)
    assert np.abs(np.quantile(pos, q) - np.quantile(g, q)).max() < 0.015  # 0.2-wide box


# --- the continuous classic-control tasks ---------------------------------------------

CONTINUOUS = {
    # env id: (state fields, state box (low, high), time limit)
    "Pendulum-v1": (("theta", "theta_dot"), ([-math.pi, -8.0], [math.pi, 8.0]), 200),
    "MountainCarContinuous-v0": (("position", "velocity"), ([-1.2, -0.07], [0.6, 0.07]), 999),
}


@pytest.mark.parametrize("env_id", sorted(CONTINUOUS))
def test_continuous_ports_step_as_gymnasium_does(env_id):
    """Pendulum-v1 and MountainCarContinuous-v0: from 2,000 states drawn over the state
    box, with actions drawn over the action box, the port's observation agrees within
    1e-5, its reward within 1e-4, its termination exactly away from the goal; the time
    limits are Gymnasium's. (gymnax's MountainCarContinuous stops a car at the goal where
    Gymnasium stops it at the left wall; rlsweep steps it as Gymnasium does, and the
    states at the wall here check that.) An action beyond the box acts as its bound."""
    fields, (low, high), limit = CONTINUOUS[env_id]
    jenv = make_jax_env(env_id)
    assert jenv.time_limit == limit == gym.spec(env_id).max_episode_steps
    rng = np.random.default_rng(5)
    n = 2000
    states = rng.uniform(low, high, size=(n, 2)).astype(np.float32)
    bound = float(gym.make(env_id).action_space.high[0])
    actions = rng.uniform(-bound, bound, size=(n, 1)).astype(np.float32)

    env = gym.make(env_id)
    env.reset(seed=0)
    u = env.unwrapped
    g_obs, g_rew, g_term = [], [], []
    for s, a in zip(states, actions):
        u.state = s.astype(np.float64)
        o, r, te, tr, _ = u.step(a)
        g_obs.append(o), g_rew.append(r), g_term.append(te)
    env.close()
    g_obs, g_rew, g_term = np.array(g_obs, np.float64), np.array(g_rew), np.array(g_term)

    cls = _state_class(jenv)
    _, s0 = jenv.reset(jax.random.PRNGKey(0))
    extra = {f: jnp.zeros(n, jnp.float32) for f in ("last_u",) if hasattr(s0, f)}
    batch = cls(**{f: jnp.asarray(states[:, j]) for j, f in enumerate(fields)}, **extra,
                time=jnp.zeros(n, jnp.int32))  # fmt: skip
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    p_obs, _, p_rew, p_term = jax.jit(jax.vmap(jenv.step))(keys, batch, jnp.asarray(actions))
    p_obs, p_rew, p_term = np.asarray(p_obs), np.asarray(p_rew), np.asarray(p_term)
    assert p_obs.dtype == np.float32 and p_obs.shape == g_obs.shape
    np.testing.assert_allclose(p_obs, g_obs, rtol=0, atol=1e-5)
    np.testing.assert_allclose(p_rew, g_rew, rtol=1e-4, atol=1e-4)
    away = np.abs(g_obs[:, 0] - 0.45) > 1e-5 if env_id.startswith("Mountain") else slice(None)
    np.testing.assert_array_equal(p_term[away], g_term[away])
    if env_id.startswith("Mountain"):
        assert 0 < int(g_term.sum()) < n  # the goal, reached from some states
        assert int(np.isclose(g_obs[:, 0], -1.2, atol=1e-6).sum()) >= 20  # and the left wall
    wide = jax.jit(jax.vmap(jenv.step))(keys, batch, jnp.asarray(3.0 * np.sign(actions)))
    edge = jax.jit(jax.vmap(jenv.step))(keys, batch, jnp.asarray(bound * np.sign(actions)))
    np.testing.assert_array_equal(np.asarray(wide[0]), np.asarray(edge[0]))
