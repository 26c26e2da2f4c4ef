"""JAX environments for the fused engine: every gymnax task, a user's own, and probes.

The engine needs three things from an environment, all pure and jittable:

    reset(key) -> (obs, state)
    step(key, state, action) -> (next_obs, next_state, reward, terminated)

``step`` never resets and never truncates: the engine counts steps itself, truncates at
``max_steps`` and keeps the true final observation for bootstrapping (docs/algorithms.md,
"Truncation and termination").
"""

from __future__ import annotations

import functools
import importlib.machinery
import importlib.util
import math
import sys
import threading
import types
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rlsweep.envs.spaces import ActionFacts


@dataclass(frozen=True)
class JaxEnv(ActionFacts):
    """A pure environment: functions plus the facts the engine and the reports need.

    Observations reach the agents as float32 vectors of ``obs_dim``: a gymnax task's
    observation of any shape is flattened (``obs_shape`` keeps its own shape), a
    ``Discrete`` observation one-hot encoded. ``n_actions`` is the size of a ``Discrete``
    action space; a continuous (``Box``) one has ``n_actions == 0`` and its shape in
    ``action_shape``."""

    env_id: str
    obs_dim: int
    n_actions: int
    reset: Callable[[jax.Array], tuple[jax.Array, Any]]
    step: Callable[[jax.Array, Any, jax.Array], tuple[jax.Array, Any, jax.Array, jax.Array]]
    time_limit: int  # the task's own episode limit (Gymnasium's max_episode_steps)
    obs_shape: tuple[int, ...] | None = None  # None: (obs_dim,)
    action_shape: tuple[int, ...] = ()  # a continuous action's shape
    action_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None  # (low, high)


def from_gymnax(env_id: str, env, params=None) -> JaxEnv:
    """The engine's view of a gymnax ``Environment`` (its ``default_params`` unless
    ``params`` is given): ``reset_env`` and ``step_env``, which neither reset nor truncate
    (gymnax 1.0 reports the time limit apart, as ``is_truncated``; the engine applies its
    own at ``time_limit``), observations flattened to float32 (``JaxEnv``)."""
    spaces = _gymnax().environments.spaces

    params = env.default_params if params is None else params
    time_limit = int(params.max_steps_in_episode)
    obs_space, act_space = env.observation_space(params), env.action_space(params)
    if isinstance(obs_space, spaces.Discrete):
        n_obs, shape = int(obs_space.n), ()

        def as_vector(obs):
            return jax.nn.one_hot(obs, n_obs, dtype=jnp.float32)

        obs_dim = n_obs
    else:
        shape = tuple(int(d) for d in obs_space.shape)
        obs_dim = int(math.prod(shape))

        def as_vector(obs):
            return jnp.reshape(obs.astype(jnp.float32), (obs_dim,))

    if isinstance(act_space, spaces.Discrete):
        n_actions, action_shape = int(act_space.n), ()

        def as_action(a):
            return a

    else:
        n_actions, action_shape = 0, tuple(int(d) for d in act_space.shape)
        low = jnp.broadcast_to(jnp.asarray(act_space.low, jnp.float32), action_shape)
        high = jnp.broadcast_to(jnp.asarray(act_space.high, jnp.float32), action_shape)

        def as_action(a):
            return jnp.clip(jnp.reshape(a, action_shape), low, high)

    def reset(key):
        obs, state = env.reset_env(key, params)
        return as_vector(obs), state

    def step(key, state, action):
        obs, state, reward, terminated, _ = env.step_env(key, state, as_action(action), params)
        return as_vector(obs), state, jnp.asarray(reward, jnp.float32), terminated

    bounds = None
    if not n_actions:
        bounds = tuple(tuple(float(v) for v in np.ravel(b)) for b in (low, high))
    return JaxEnv(
        env_id, obs_dim, n_actions, reset, step, time_limit, shape or (obs_dim,), action_shape,
        bounds,
    )  # fmt: skip


def _gymnasium_continuous_mountain_car(env):
    """gymnax 1.0.1's MountainCarContinuous-v0 with Gymnasium's ``step``, the reference:
    gymnax stops a car moving left at the goal, Gymnasium at the left wall
    (``position == min_position``), which is where the car meets a wall; everything else
    is the same (tests/test_env_equivalence.py steps both)."""

    class Fixed(type(env)):
        def step_env(self, key, state, action, params):
            force = jnp.clip(action, params.min_action, params.max_action)
            velocity = (
                state.velocity + force * params.power - jnp.cos(3 * state.position) * params.gravity
            )
            velocity = jnp.clip(velocity, -params.max_speed, params.max_speed)
            position = jnp.clip(state.position + velocity, params.min_position, params.max_position)
            velocity = jnp.where((position == params.min_position) & (velocity < 0), 0.0, velocity)
            done = (position >= params.goal_position) & (velocity >= params.goal_velocity)
            reward = 100.0 * done - 0.1 * action**2
            state = state.replace(
                position=position.squeeze(), velocity=velocity.squeeze(), time=state.time + 1
            )
            obs = jnp.array([state.position, state.velocity]).squeeze()
            return obs, state, reward.squeeze(), done.squeeze(), {}

    return Fixed()


# gymnax tasks whose step differs from their Gymnasium reference by accident
_GYMNASIUM_STEP = {"MountainCarContinuous-v0": _gymnasium_continuous_mountain_car}


# what gymnax's environment modules import at their top for their ``render`` functions
_RENDERING = ("seaborn", "matplotlib.pyplot")


def _gymnax():
    """The gymnax package, imported with its rendering libraries left to load at their
    first use. Its Pong and Catch modules import seaborn (and with it SciPy's stats and
    pandas) and pyplot at the top for their ``render`` functions, which costs a process
    that trains and draws nothing about 1.5 s of its start (docs/benchmarks.md, "The
    first lines of a cold `rlsweep train`"). Each stands in ``sys.modules`` as a
    ``_Deferred`` module until an attribute is read from it, which imports the real one:
    gymnax's ``render`` and rlsweep's own figures get the real modules."""
    if "gymnax" not in sys.modules:
        for name in _RENDERING:
            if name not in sys.modules and _installed(name):
                _Deferred(name)
    import gymnax

    return gymnax


def _installed(name: str) -> bool:
    try:  # a submodule's spec imports its package
        return importlib.util.find_spec(name) is not None
    except ImportError:
        return False


class _Deferred(types.ModuleType):
    """A module's stand-in in ``sys.modules`` until an attribute is read from it: the read
    imports the real module, which takes its place there, and every later read through
    the stand-in is the real module's. (Python's ``importlib.util.LazyLoader`` loads its
    module at the next ``import`` statement of it, which reads ``__spec__``; the stand-in
    holds a spec of its own.)"""

    _lock = threading.RLock()

    def __init__(self, name: str):
        super().__init__(name)
        self.__spec__ = importlib.machinery.ModuleSpec(name, None)
        sys.modules[name] = self
        parent, _, child = name.rpartition(".")
        if parent:  # as an import sets it: ``matplotlib.pyplot`` read from ``matplotlib``
            setattr(sys.modules[parent], child, self)

    def __getattr__(self, attr: str):  # only for what the stand-in itself does not hold
        name = self.__name__
        with _Deferred._lock:
            if sys.modules.get(name) is self:
                del sys.modules[name]
                try:
                    importlib.import_module(name)
                except BaseException:  # a later read tries again (and says why again)
                    sys.modules[name] = self
                    raise
        return getattr(sys.modules[name], attr)


@functools.cache  # pure, and made per program and per check: Brax's takes about a second
def _gymnax_env(env_id: str) -> JaxEnv:
    gymnax = _gymnax()

    env, params = gymnax.make(env_id)
    if env_id in _GYMNASIUM_STEP:
        env = _GYMNASIUM_STEP[env_id](env)
    return from_gymnax(env_id, env, params)


# --- probe environments (analytic answers, for tests) -------------------------------------
# Each has obs_dim 1 and observation = the step index within the episode.


def _probe(
    env_id: str, n_actions: int, length: int, reward_fn: Callable[[jax.Array, jax.Array], jax.Array]
) -> JaxEnv:
    """An episode of exactly ``length`` steps; reward_fn(t, action) gives the reward."""

    def reset(key):
        del key
        return jnp.zeros((1,), jnp.float32), jnp.int32(0)

    def step(key, t, action):
        del key
        reward = reward_fn(t, action).astype(jnp.float32)
        t_next = t + 1
        return (jnp.full((1,), t_next, jnp.float32), t_next, reward, t_next >= length)

    return JaxEnv(env_id, 1, n_actions, reset, step, time_limit=10_000)


PROBES: dict[str, Callable[[], JaxEnv]] = {
    # one step, reward 1, terminates: Q(0, a) = 1 for all a, V(0) = 1.
    "probe/OneStepConstant-v0": lambda: _probe(
        "probe/OneStepConstant-v0", 2, 1, lambda t, a: jnp.ones(())
    ),
    # two steps, reward only on the last: Q(0, a) = gamma, Q(1, a) = 1.
    "probe/TwoStepDiscount-v0": lambda: _probe(
        "probe/TwoStepDiscount-v0", 2, 2, lambda t, a: (t == 1).astype(jnp.float32)
    ),
    # one step, reward 1 for action 1 and 0 for action 0: Q(0, a) = a.
    "probe/ActionReward-v0": lambda: _probe(
        "probe/ActionReward-v0", 2, 1, lambda t, a: (a == 1).astype(jnp.float32)
    ),
    # never terminates, obs = t: used to check truncation and bootstrapping.
    "probe/Counter-v0": lambda: _probe("probe/Counter-v0", 2, 1_000_000, lambda t, a: jnp.ones(())),
}


@functools.cache
def gymnax_ids() -> tuple[str, ...]:
    """Every environment gymnax registers, by its gymnax id (the classic-control tasks
    share Gymnasium's: CartPole-v1, Acrobot-v1, MountainCar-v0, Pendulum-v1, ...).
    Importing gymnax takes seconds, so it happens at the first question."""
    return tuple(_gymnax().registered_envs)


BRAX_PREFIX = "brax/"  # Brax's tasks, by "brax/<name>" ("brax/hopper"), with rlsweep[brax]
BRAX_TIME_LIMIT = 1000  # brax.envs.create's default episode_length


@functools.cache
def brax_names() -> tuple[str, ...]:
    """The environments Brax registers (none without the ``brax`` extra)."""
    try:
        from brax import envs
    except ImportError:
        return ()
    return tuple(sorted(envs._envs))


def from_brax(env_id: str, env) -> JaxEnv:
    """The engine's view of a raw Brax environment (no episode or auto-reset wrapper):
    ``reset`` and ``step`` on its ``State``, ``done`` as termination (Brax's raw tasks
    end only where the body falls; the engine truncates at ``BRAX_TIME_LIMIT``, Brax's
    default episode length), actions clipped to Brax's [-1, 1]."""
    dim = int(env.action_size)

    def reset(key):
        state = env.reset(key)
        return jnp.asarray(state.obs, jnp.float32), state

    def step(key, state, action):
        del key  # Brax's physics is deterministic
        new = env.step(state, jnp.clip(jnp.reshape(action, (dim,)), -1.0, 1.0))
        obs, reward = jnp.asarray(new.obs, jnp.float32), jnp.asarray(new.reward, jnp.float32)
        return obs, new, reward, jnp.asarray(new.done) > 0

    obs_dim = int(env.observation_size)
    return JaxEnv(env_id, obs_dim, 0, reset, step, BRAX_TIME_LIMIT, (obs_dim,), (dim,))


@functools.cache  # as _gymnax_env
def _brax_env(env_id: str) -> JaxEnv:
    from brax import envs

    return from_brax(env_id, envs.get_environment(env_id[len(BRAX_PREFIX) :]))


# a user's own JAX environments (``register``), by id
REGISTERED: dict[str, Callable[[], Any]] = {}


def register(env_id: str, make: Callable[[], Any]) -> None:
    """Register a JAX environment for the fused engine under ``env_id``.

    ``make()`` returns a ``JaxEnv`` (the protocol at the top of this module), a gymnax
    ``Environment`` (its default parameters) or a gymnax ``(environment, params)`` pair.
    Register from a module that ``--env-module`` imports (the run's ``config.toml``
    keeps it, so the folder reruns in a new process)."""
    if not isinstance(env_id, str) or not env_id.strip():
        raise ValueError(f"register: {env_id!r} is not an environment id")
    if not callable(make):
        raise TypeError(f"register({env_id!r}, make): make must be callable")
    REGISTERED[env_id] = make


def fused_ids() -> list[str]:
    """The ids the fused engine trains: gymnax's, Brax's (with the extra), the registered
    ones, the probes."""
    brax = [BRAX_PREFIX + n for n in brax_names()]
    return sorted(gymnax_ids()) + brax + sorted(REGISTERED) + sorted(PROBES)


def _is_brax(env_id: str) -> bool:
    return env_id.startswith(BRAX_PREFIX) and env_id[len(BRAX_PREFIX) :] in brax_names()


def has_jax_env(env_id: str) -> bool:
    return env_id in REGISTERED or env_id in PROBES or env_id in gymnax_ids() or _is_brax(env_id)


def _registered(env_id: str) -> JaxEnv:
    made = REGISTERED[env_id]()
    if isinstance(made, JaxEnv):
        return made
    env, params = made if isinstance(made, tuple) else (made, None)
    if not (hasattr(env, "reset_env") and hasattr(env, "step_env")):
        raise TypeError(
            f"the environment registered as {env_id!r} is neither a JaxEnv nor a gymnax "
            f"Environment (got {type(env).__name__})"
        )
    return from_gymnax(env_id, env, params)


def make_jax_env(env_id: str) -> JaxEnv:
    if env_id in PROBES:
        return PROBES[env_id]()
    if env_id in REGISTERED:
        return _registered(env_id)
    if env_id in gymnax_ids():
        return _gymnax_env(env_id)
    if _is_brax(env_id):
        return _brax_env(env_id)
    raise KeyError(f"no JAX environment {env_id!r}; the fused engine trains: {fused_ids()}")
