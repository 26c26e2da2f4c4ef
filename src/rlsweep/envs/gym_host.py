"""Gymnasium environments for the host engine: checks, facts, and user modules.

The host engine (``rlsweep.engine.host.HostPopulation``) trains rlsweep's agents on any
registered Gymnasium environment whose observation space is a 1-D ``Box`` and whose action
space is ``Discrete``. ``check_gym_env`` refuses the others with a one-line
``ConfigError`` before any work starts, and returns what the engine needs to know.

Environments of the user's own package are registered by importing it: ``--env-module
mypkg.envs`` (``import_env_modules``), or Gymnasium's ``"mypkg.envs:MyEnv-v0"`` id syntax,
which imports ``mypkg.envs`` first and keeps the module in the run's ``config.toml``.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

from rlsweep.algos.base import get_algorithm
from rlsweep.config import ConfigError, _one_line, import_env_module, import_env_modules

__all__ = ["GymEnvInfo", "check_gym_env", "import_env_module", "import_env_modules"]

NEEDS = "rlsweep's agents need a Discrete action space and a 1-D Box observation space"


@dataclass(frozen=True)
class GymEnvInfo:
    """What the host engine needs to know about a Gymnasium environment."""

    env_id: str
    obs_dim: int
    n_actions: int
    action_start: int  # Discrete(n, start=s): the agent's action index a is env action a + s
    time_limit: int | None  # the spec's max_episode_steps (None: no limit of its own)


def _split_module(env_id: str) -> tuple[str | None, str]:
    """Gymnasium's ``"module:EnvName-v0"`` syntax: import ``module``, then look up the id."""
    if ":" in env_id:
        module, _, name = env_id.partition(":")
        return module, name
    return None, env_id


def _space_name(space) -> str:
    return type(space).__name__


def check_gym_env(env_id: str, algo: str | None = None) -> GymEnvInfo:
    """Refuse, with a one-line ConfigError, what the host engine cannot train.

    The environment must be registered (a did-you-mean hint otherwise), constructible, and
    have a 1-D ``Box`` observation space and a ``Discrete`` action space. Returns its
    ``GymEnvInfo``. ``algo`` (a registered algorithm's name) is checked when given; every
    agent needs these spaces.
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
    try:
        env = gymnasium.make(env_id)
    except Exception as e:
        raise ConfigError(f"env={env_id!r} cannot be created: {_one_line(e)}") from None
    try:
        obs_space, act_space = env.observation_space, env.action_space
        spec_limit = env.spec.max_episode_steps if env.spec is not None else None
    finally:
        env.close()

    if not isinstance(act_space, spaces.Discrete):
        kind = (
            "a continuous (Box)"
            if isinstance(act_space, spaces.Box)
            else f"a {_space_name(act_space)}"
        )
        raise ConfigError(f"env={env_id!r} has {kind} action space; {NEEDS}")
    if not isinstance(obs_space, spaces.Box):
        raise ConfigError(
            f"env={env_id!r} has a {_space_name(obs_space)} observation space; {NEEDS}"
        )
    if len(obs_space.shape) != 1 or obs_space.shape[0] < 1:
        kind = "image" if len(obs_space.shape) in (2, 3) else f"{len(obs_space.shape)}-D"
        raise ConfigError(
            f"env={env_id!r} has {kind} observations (Box of shape {tuple(obs_space.shape)}); "
            f"{NEEDS}"
        )
    if int(act_space.n) < 1:
        raise ConfigError(f"env={env_id!r} has an empty Discrete action space; {NEEDS}")
    return GymEnvInfo(
        env_id=env_id,
        obs_dim=int(obs_space.shape[0]),
        n_actions=int(act_space.n),
        action_start=int(act_space.start),
        time_limit=None if spec_limit is None else int(spec_limit),
    )


def env_dims(env_id: str) -> tuple[int, int]:
    """``(obs_dim, n_actions)`` of an environment: its JAX port where there is one, else
    the Gymnasium spaces (checked by ``check_gym_env``)."""
    from rlsweep.envs.jax_envs import has_jax_env, make_jax_env  # JAX: not at --help

    if has_jax_env(env_id):
        env = make_jax_env(env_id)
        return env.obs_dim, env.n_actions
    info = check_gym_env(env_id)
    return info.obs_dim, info.n_actions


def action_start(env_id: str) -> int:
    """Offset from the agent's action index to the environment's action (0 almost always)."""
    from rlsweep.envs.jax_envs import has_jax_env  # as env_dims

    if has_jax_env(env_id):
        return 0
    return check_gym_env(env_id).action_start
