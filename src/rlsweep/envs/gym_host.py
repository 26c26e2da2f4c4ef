"""Gymnasium environments for the host engine: checks, facts, and user modules.

The host engine (``rlsweep.engine.host.HostPopulation``) trains rlsweep's agents on any
registered Gymnasium environment whose observation space is a ``Box`` (of any shape; the
agents see it flattened) and whose action space is ``Discrete`` or a ``Box`` (continuous
actions, for the algorithms that take them: PPO and SAC on Gymnasium's MuJoCo tasks).
``check_gym_env`` refuses the others with a one-line ``ConfigError`` before any work
starts, and returns what the engine needs to know.

Environments of the user's own package are registered by importing it: ``--env-module
mypkg.envs`` (``import_env_modules``), or Gymnasium's ``"mypkg.envs:MyEnv-v0"`` id syntax,
which imports ``mypkg.envs`` first and keeps the module in the run's ``config.toml``.
"""

from __future__ import annotations

import difflib
import functools
import math
import warnings
from dataclasses import dataclass

import numpy as np

from rlsweep.algos.base import get_algorithm
from rlsweep.config import ConfigError, _one_line, import_env_module, import_env_modules
from rlsweep.envs.spaces import ActionFacts, check_action_space

__all__ = ["GymEnvInfo", "check_gym_env", "import_env_module", "import_env_modules"]

NEEDS = "rlsweep's agents need a Box observation space and a Discrete or Box action space"


@dataclass(frozen=True)
class GymEnvInfo(ActionFacts):
    """What the host engine needs to know about a Gymnasium environment (the action facts
    as ``JaxEnv``'s: ``n_actions`` 0 for a ``Box`` action space)."""

    env_id: str
    obs_dim: int
    n_actions: int
    action_start: int  # Discrete(n, start=s): the agent's action index a is env action a + s
    time_limit: int | None  # the spec's max_episode_steps (None: no limit of its own)
    obs_shape: tuple[int, ...] = ()
    action_shape: tuple[int, ...] = ()  # a Box action's shape
    action_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None  # (low, high)


def _split_module(env_id: str) -> tuple[str | None, str]:
    """Gymnasium's ``"module:EnvName-v0"`` syntax: import ``module``, then look up the id."""
    if ":" in env_id:
        module, _, name = env_id.partition(":")
        return module, name
    return None, env_id


def _space_name(space) -> str:
    return type(space).__name__


@functools.cache
def _mujoco_warnings_as_python() -> None:
    """MuJoCo's warnings (a deprecated attribute in a task's model file, say) as Python
    warnings, each shown once, instead of a line on stdout for every environment made
    and a MUJOCO_LOG.TXT written into the working directory."""
    try:
        import mujoco
    except ImportError:  # gymnasium.make says what to install
        return
    mujoco.set_mju_user_warning(lambda msg: warnings.warn(f"MuJoCo: {msg.strip()}", stacklevel=2))


def check_gym_env(env_id: str, algo: str | None = None) -> GymEnvInfo:
    """Refuse, with a one-line ConfigError, what the host engine cannot train.

    The environment must be registered (a did-you-mean hint otherwise), constructible, and
    have a ``Box`` observation space and a ``Discrete`` or bounded ``Box`` action space.
    Returns its ``GymEnvInfo``. ``algo`` (a registered algorithm's name), when given, must
    act in that action space (``Algorithm.action_spaces``).
    """
    import gymnasium  # the CLI imports this module for --env-module before any
    from gymnasium import spaces  # environment is made; Gymnasium loads with the first

    if algo is not None:
        get_algorithm(algo)  # a one-line error for an unknown one
    if not isinstance(env_id, str) or not env_id:
        raise ConfigError(f"env={env_id!r} is not a Gymnasium environment id")
    if env_id.startswith("brax/"):  # no JAX environment of that name (jax_envs.brax_names)
        raise ConfigError(
            f"env={env_id!r} is not a Brax task here; Brax's tasks need the brax extra "
            "(pip install 'rlsweep[brax]'), and then train as brax/<name>"
        )
    module, name = _split_module(env_id)
    if module is not None:
        import_env_module(module, what=f"env={env_id!r}: module {module!r}")
    if name not in gymnasium.registry:
        hint = difflib.get_close_matches(name, list(gymnasium.registry), n=1, cutoff=0.75)
        extra = f"; did you mean {hint[0]!r}?" if hint else ""
        if module is None and not hint:
            extra = "; register it with gymnasium.register in a module given to --env-module"
        raise ConfigError(f"env={env_id!r} is not a registered Gymnasium environment{extra}")
    if "mujoco" in str(gymnasium.spec(env_id).entry_point):
        _mujoco_warnings_as_python()
    try:
        env = gymnasium.make(env_id)
    except Exception as e:
        raise ConfigError(f"env={env_id!r} cannot be created: {_one_line(e)}") from None
    try:
        obs_space, act_space = env.observation_space, env.action_space
        spec_limit = env.spec.max_episode_steps if env.spec is not None else None
    finally:
        env.close()

    if not isinstance(obs_space, spaces.Box):
        raise ConfigError(
            f"env={env_id!r} has a {_space_name(obs_space)} observation space; {NEEDS}"
        )
    obs_shape = tuple(int(d) for d in obs_space.shape)
    if math.prod(obs_shape) < 1:
        raise ConfigError(f"env={env_id!r} has an empty observation space {obs_shape}; {NEEDS}")
    if isinstance(act_space, spaces.Discrete):
        if int(act_space.n) < 1:
            raise ConfigError(f"env={env_id!r} has an empty Discrete action space; {NEEDS}")
        n, start, shape, bounds = int(act_space.n), int(act_space.start), (), None
    elif isinstance(act_space, spaces.Box):
        shape = tuple(int(d) for d in act_space.shape)
        low, high = (
            np.broadcast_to(b, shape).astype(np.float64) for b in (act_space.low, act_space.high)
        )
        if math.prod(shape) < 1 or not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ConfigError(
                f"env={env_id!r} has a Box action space of shape {shape} with bounds "
                f"[{low.min()}, {high.max()}]; rlsweep's continuous agents need a bounded box"
            )
        n, start, bounds = 0, 0, tuple(tuple(float(v) for v in b.ravel()) for b in (low, high))
    else:
        raise ConfigError(f"env={env_id!r} has a {_space_name(act_space)} action space; {NEEDS}")
    info = GymEnvInfo(
        env_id=env_id,
        obs_dim=math.prod(obs_shape),
        n_actions=n,
        action_start=start,
        time_limit=None if spec_limit is None else int(spec_limit),
        obs_shape=obs_shape,
        action_shape=shape,
        action_bounds=bounds,
    )
    if algo is not None:  # whether it acts in this action space
        check_action_space(env_id, info, algo)
    return info


def env_facts(env_id: str):
    """The environment's spaces as the agents see them: its ``JaxEnv`` where it has a JAX
    environment, else its ``GymEnvInfo`` (``check_gym_env``); both are ``ActionFacts``
    with ``obs_dim`` and ``obs_shape``."""
    from rlsweep.envs.jax_envs import has_jax_env, make_jax_env  # JAX: not at --help

    return make_jax_env(env_id) if has_jax_env(env_id) else check_gym_env(env_id)
