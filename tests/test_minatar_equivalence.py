"""gymnax's MinAtar games against the ``minatar`` package (Young and Tian's reference):
Breakout, SpaceInvaders, Freeway and Asterix, stepped through rlsweep's JAX environment.

For every game, seeded rollouts of the JAX environment (a policy that mixes random actions
with a simple useful one, so that rewards and deaths occur) give states; each state is
copied into a ``minatar.environments.<game>.Env`` (field by field: the two keep the same
game state under the same names), both step with the same action (gymnax's minimal action
set mapped to MinAtar's full one), and the next observation (10 x 10 x C), the reward and
the termination must agree exactly. Where a step draws randomness (Asterix spawning an
entity, Freeway re-drawing the cars' speeds when the chicken scores), MinAtar's draw is
replaced by the values gymnax drew with the same key, so those steps are compared too.

What is not compared: the reset distributions (gymnax's keys against MinAtar's
``RandomState``), sticky actions (``minatar.Environment`` repeats the last action with
probability 0.1 by default; gymnax has none, and neither has rlsweep), and Seaquest.
"""

from __future__ import annotations

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

GAMES = {
    "Breakout-MinAtar": "breakout",
    "SpaceInvaders-MinAtar": "space_invaders",
    "Freeway-MinAtar": "freeway",
    "Asterix-MinAtar": "asterix",
}


def _to_minatar(game: str, state, params, ref) -> None:
    """Copy gymnax's game state into MinAtar's ``Env`` ``ref``."""
    fields = {k: np.asarray(getattr(state, k)) for k in state.__dataclass_fields__}
    for k, v in fields.items():
        if k == "time":  # gymnax's step counter; MinAtar's Freeway counts down instead
            continue
        if k == "entities":  # gymnax: [x, y, lr, gold, filled]; MinAtar: [x, y, lr, gold]
            ref.entities = [
                [int(e[0]), int(e[1]), bool(e[2]), bool(e[3])] if e[4] else None for e in v
            ]
        elif k == "cars":  # gymnax: an array [8, 4]; MinAtar: a list of [x, y, timer, speed]
            ref.cars = [[int(x) for x in row] for row in v]
        else:
            old = getattr(ref, k)  # every other field has MinAtar's name
            if isinstance(old, np.ndarray):
                setattr(ref, k, v.astype(old.dtype))
            elif isinstance(old, bool | np.bool_):
                setattr(ref, k, bool(v))
            else:
                setattr(ref, k, int(v))
    if game == "freeway":
        ref.terminate_timer = int(params.max_steps_in_episode) - int(fields["time"])
    if game == "asterix":
        ref.ramping = bool(params.ramping)


@jax.jit
def _freeway_draws(key):
    """The speeds and directions gymnax's Freeway draws with ``key`` when the chicken
    scores."""
    key_speed, key_dirs = jax.random.split(key)
    speeds = jax.random.randint(key_speed, shape=(8,), minval=1, maxval=6)
    return speeds, jax.random.choice(key_dirs, jnp.array([-1, 1]), shape=(8,))


def _gymnax_draws(game: str, key, state, ref) -> None:
    """Make MinAtar's random draws of this step the ones gymnax makes with ``key``."""
    if game == "asterix":
        from gymnax.environments.minatar.asterix import spawn_entity

        entity, slot = (np.asarray(x) for x in jax.jit(spawn_entity)(key, state))

        def spawn():
            if entity[4]:
                ref.entities[int(slot)] = [int(entity[0]), int(slot) + 1, bool(entity[2]),
                                           bool(entity[3])]  # fmt: skip

        ref._spawn_entity = spawn
    elif game == "freeway":
        speeds, dirs = (np.asarray(x) for x in _freeway_draws(key))

        def randomize(initialize=False):
            for car, s in zip(ref.cars, speeds * dirs):
                car[2:4] = [abs(int(s)), int(s)]

        ref._randomize_cars = randomize


def _useful_action(game: str, ref, rng) -> int:
    """An action of gymnax's minimal set that keeps an episode going or scores."""
    if game == "breakout":  # ['n', 'l', 'r']: follow the ball
        return 0 if ref.ball_x == ref.pos else (1 if ref.ball_x < ref.pos else 2)
    if game == "freeway":  # ['n', 'u', 'd']: cross
        return 1
    return int(rng.integers(4 if game == "space_invaders" else 5))


@pytest.mark.parametrize("env_id", list(GAMES))
def test_minatar_games_step_as_the_minatar_package(env_id):
    pytest.importorskip("minatar")
    import gymnax

    from rlsweep.envs.jax_envs import make_jax_env

    game = GAMES[env_id]
    gx, params = gymnax.make(env_id)
    env = make_jax_env(env_id)
    assert env.obs_shape == tuple(gx.obs_shape) and env.n_actions == gx.num_actions
    ref = importlib.import_module(f"minatar.environments.{game}").Env()
    step, reset = jax.jit(env.step), jax.jit(env.reset)
    rng, key = np.random.default_rng(0), jax.random.PRNGKey(0)
    seen = {"steps": 0, "reward": 0.0, "terminal": 0, "random": 0}
    for _ in range(10):
        key, k = jax.random.split(key)
        obs, state = reset(k)
        for _ in range(300):
            _to_minatar(game, state, params, ref)
            np.testing.assert_array_equal(np.asarray(obs).reshape(env.obs_shape), ref.state())
            useful = rng.random() < 0.8
            a = _useful_action(game, ref, rng) if useful else int(rng.integers(env.n_actions))
            key, k = jax.random.split(key)
            drew = (game == "asterix" and ref.spawn_timer == 0) or (
                game == "freeway" and ref.pos == 1 and a == 1 and ref.move_timer == 0
            )
            _gymnax_draws(game, k, state, ref)
            r_ref, done_ref = ref.act(int(gx.action_set[a]))
            obs, state, reward, terminated = step(k, state, a)
            np.testing.assert_array_equal(np.asarray(obs).reshape(env.obs_shape), ref.state())
            assert float(reward) == r_ref and bool(terminated) == bool(done_ref)
            seen["steps"] += 1
            seen["reward"] += r_ref
            seen["random"] += drew
            if done_ref:
                seen["terminal"] += 1
                break
    assert seen["reward"] >= 5, seen
    if game != "freeway":  # a chicken is never hit out; its episodes end at the time limit
        assert seen["terminal"] >= 3, seen
    if game in ("asterix", "freeway"):
        assert seen["random"] >= 5, seen  # the steps that draw were compared too
