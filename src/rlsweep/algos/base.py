"""The algorithm contract: what an agent gives the engines, the CLI, tune and the report.

An algorithm is an ``Algorithm`` subclass registered by name (``register``). Its
configuration is a ``BaseConfig`` subclass whose fields say, once, which values are
*static* (shapes, loop structure: one compiled program per distinct value) and which are
*traced* (numbers that may differ between the members of one program). From that
declaration the contract builds ``static(cfg, obs_dim, n_actions)`` (a hashable ``Static``
of the static fields) and ``hyper(cfg)`` (the traced fields as arrays: int32 for ints,
flags and choices, float32 for floats), so an agent never lists its fields twice.

The agent itself is five pure JAX functions over explicit state, each for ONE member (the
engines vmap them over the population):

- ``init(static, key, hp) -> agent``: parameters, optimiser state, buffers;
- ``act(static, agent, obs, key, hp) -> action`` (an int32 index into a Discrete action
  space, or float32 ``[static.action_dim]`` in a continuous one: ``action_spaces`` says
  which the agent takes);
- ``observe(static, agent, step, hp) -> agent``: take one ``Step`` (store a transition,
  extend a rollout or a trajectory);
- ``learn_due(static, agent, hp) -> bool`` and ``learn(static, agent, key, hp) ->
  (agent, metrics)``: the engine runs ``learn`` only for the members due (on a CPU one
  member after another, each behind its own branch, so a member's update does not depend
  on its population; on a GPU vmapped behind one branch). So an expensive update (a
  replay minibatch, PPO's epochs over a rollout, a REINFORCE episode) costs nothing on the
  steps nobody learns. ``metrics`` (scalars named in ``metrics``) are logged per episode
  as their mean over the updates since the member's previous episode ended;
- ``greedy(static, params, obs, hp) -> action`` on ``policy_params(agent)``, which is
  what a run saves (``params.npz``) and evaluates.

``at_episode_end(static, agent, hp) -> metrics`` (optional; scalars named in
``episode_metrics``) reads the agent after the step that ends an episode and logs that
value for the episode: DQN's exploration rate, say, which is a property of the agent,
not a mean over updates.

Both engines drive these functions through the same act, step, observe, learn cycle with
the same keys (``engine.step.StepProgram`` compiles it whole around a JAX environment;
``engine.host`` steps Gymnasium environments from Python around the same functions). A
member whose update is not finite is frozen (diverged), as for the built-in agents.

``num_envs(cfg)`` gives a member several environment copies (lanes): ``act`` and
``observe`` then see a leading ``[E]`` axis. PPO (``algos/ppo.py``) and DQN
(``algos/dqn.py``) and REINFORCE train on the contract alone in both engines; what an
algorithm promises the engine so that it may train it faster is one optional value,
``hints = EngineHints(...)`` (DQN: written out on a CPU, freezes itself, and its own
``learn_vmapped``; REINFORCE: written out on a CPU, learns together and
masks observe where its members are vmapped). Optional: ``learn_metrics(static)`` where
what ``learn`` returns depends on the configuration, and ``probe_plan``/``probe`` for
measurements on rollouts of the frozen policy every so many episodes (REINFORCE's
gradient variances).
See docs/adding-an-algorithm.md for a complete agent in one file.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

from rlsweep.config import BaseConfig, ConfigError, field_type, import_algo_modules

# Run-level static fields: they do not shape an agent, so they stay out of ``Static``
# (``max_steps`` stays in: the longest episode a program sees, a trajectory buffer's length).
RUN_FIELDS = ("env", "seeds", "seed", "episodes", "eval_episodes", "backend")


class Static(Mapping):
    """The static facts of one program, with attribute access (``static.hidden_dim``):
    ``obs_dim``, ``n_actions`` and the agent's static config fields. Hashable, so jitted
    functions can be cached per shape."""

    def __init__(self, **values: Any):
        object.__setattr__(self, "_values", dict(values))

    def __getattr__(self, name: str) -> Any:
        try:
            return self._values[name]
        except KeyError:
            raise AttributeError(name) from None

    def __setattr__(self, name, value):
        raise AttributeError("Static is immutable")

    def __getitem__(self, k: str) -> Any:
        return self._values[k]

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __hash__(self) -> int:
        return hash(tuple(sorted(self._values.items())))

    def __eq__(self, other) -> bool:
        return isinstance(other, Static) and self._values == other._values

    def __repr__(self) -> str:
        return "Static(" + ", ".join(f"{k}={v!r}" for k, v in self._values.items()) + ")"


class Rollouts(NamedTuple):
    """``K`` episodes of a member's frozen policy, padded to ``T`` steps, as ``probe``
    receives them; ``mask`` is 1 on the real steps."""

    obs: Any  # [K, T, obs_dim]
    action: Any  # [K, T] int32
    reward: Any  # [K, T] float32
    mask: Any  # [K, T] float32


class Step(NamedTuple):
    """One environment step of one member, as ``observe`` receives it."""

    obs: Any  # [obs_dim] float32, the observation the action was chosen on
    action: Any  # int32
    reward: Any  # float32
    next_obs: Any  # [obs_dim] the step's true next observation (before any reset)
    terminated: Any  # float32 1.0 at a terminal state (not at a time limit)
    done: Any  # float32 1.0 when the episode ends here (terminated, truncated or T_max)
    # None, or (for an algorithm that sets ``masks_observe``) bool: False where the member
    # did not step (frozen, or waiting to learn) and ``observe`` must leave its agent as is
    valid: Any = None


@dataclass(frozen=True)
class Param:
    """One axis of a search space: ``choices`` (categorical) or ``low``/``high`` (``log``
    for a log axis). An int config field is searched over ints."""

    name: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: tuple | None = None
    integer: bool = False

    def suggest(self, trial):
        if self.choices is not None:
            return trial.suggest_categorical(self.name, list(self.choices))
        if self.integer and all(float(v).is_integer() for v in (self.low, self.high)):
            return trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log)
        return trial.suggest_float(self.name, float(self.low), float(self.high), log=self.log)


@dataclasses.dataclass(frozen=True)
class EngineHints:
    """What an algorithm promises the engine so that it may train it faster; each is off
    by default, and off is always correct (docs/adding-an-algorithm.md, "Engine hints").

    - ``unroll_on_cpu``: on a CPU, the fused program writes the members out one by one
      (``StepProgram.unrolled_step``; compile time grows with the count of members).
    - ``freezes_itself``: ``observe`` never changes the policy, and ``learn`` keeps the
      policy parameters where its update is not finite and then reports a non-finite
      metric (so ``metrics`` must not be empty): the engine lets a frozen member observe,
      freezes a diverged one on what ``learn`` returned instead of holding on to the
      agent it had (a copy of the agent, its replay buffer say, every step), and reads
      divergence off the metrics alone (not off a pass over the parameters per update).
    - ``learns_together``: where the engine vmaps the members' learning (a GPU; past
      ``cpu.UNROLL_MAX`` members per shard for an ``unroll_on_cpu`` algorithm), a member
      due to learn waits, without stepping, until every active member is due; then they
      all learn in ONE batched update. For an update that falls due at different steps
      per member (REINFORCE's episode ends), which vmapped would otherwise run for the
      whole population whenever any member is due. ``learn`` must leave ``learn_due``
      false. The update's metrics are logged with the episodes that ended on the step it
      fell due, as if it had run there (``engine.step.StepProgram.waits``).
    - ``masks_observe``: ``observe`` reads ``Step.valid`` and leaves the agent as it was
      where it is False, so a vmapped engine passes the mask in instead of selecting the
      whole agent (its buffers, its optimiser state) after every step; without it
      ``valid`` is None.
    """

    unroll_on_cpu: bool = False
    freezes_itself: bool = False
    learns_together: bool = False
    masks_observe: bool = False


class Algorithm:
    """The contract. Subclass it, set ``name`` and ``config`` (and ``metrics``, ``space``),
    write the five functions, and ``register`` an instance. See the module docstring."""

    name: ClassVar[str] = ""
    config: ClassVar[type[BaseConfig]]
    metrics: ClassVar[tuple[str, ...]] = ()  # what ``learn`` returns, logged per episode
    episode_metrics: ClassVar[tuple[str, ...]] = ()  # what ``at_episode_end`` returns
    space: ClassVar[tuple[Param, ...]] = ()  # tune's default search space
    steps_per_chunk: ClassVar[int] = 256  # a fused chunk's first budget (environment steps)
    hints: ClassVar[EngineHints] = EngineHints()  # what it promises the engine (all optional)
    # the action spaces it acts in: "discrete" (``act`` returns an int32 index) and/or
    # "continuous" (a Box: ``act`` returns float32 ``[static.action_dim]``, which the
    # engine clips to the box's bounds when it steps the environment)
    action_spaces: ClassVar[tuple[str, ...]] = ("discrete",)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        stray = [f.name for f in dataclasses.fields(EngineHints) if f.name in vars(cls)]
        if stray:
            raise TypeError(
                f"{cls.__name__}: {', '.join(stray)} belong in "
                f"hints = EngineHints({', '.join(f'{n}=...' for n in stray)})"
            )

    # ------------------------------------------------------------- from a configuration
    def static(
        self,
        cfg: BaseConfig,
        obs_dim: int,
        n_actions: int,
        action_dim: int = 0,
        obs_shape: tuple[int, ...] | None = None,
        action_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
    ) -> Static:
        """What sets the program's shapes and structure: the static fields (not the run's)
        and the task's dimensions: ``n_actions`` of a Discrete action space, or 0 and
        ``action_dim`` and ``action_low``/``action_high`` (tuples, [-1, 1] by default;
        present only then) of a continuous one; ``obs_shape`` (present
        only with ``torso = "cnn"``), the observation's own shape before the engine
        flattens it. The engine passes ``cfg`` with ``max_steps`` bounded by the task's
        time limit: the longest episode the program will see."""
        values = {
            f.name: getattr(cfg, f.name)
            for f in dataclasses.fields(cfg)
            if f.metadata["kind"] == "static" and f.name not in RUN_FIELDS
        }
        if action_dim:
            values["action_dim"] = int(action_dim)
            low, high = action_bounds or ((-1.0,) * action_dim, (1.0,) * action_dim)
            values["action_low"], values["action_high"] = tuple(low), tuple(high)
        if getattr(cfg, "torso", "mlp") == "cnn":
            shape = tuple(int(d) for d in (obs_shape or (obs_dim,)))
            if len(shape) not in (2, 3):
                raise ConfigError(
                    f"torso='cnn' needs an image-like observation (H x W or H x W x C); "
                    f"env={cfg.env!r} gives shape {shape}"
                )
            values["obs_shape"] = shape
        return Static(obs_dim=obs_dim, n_actions=n_actions, **values)

    def hyper(self, cfg: BaseConfig) -> dict:
        """The traced fields as NumPy arrays (int32 for ints, flags and choices, else
        float32): the engine stacks the members' on the host and places them on the
        device, where JAX arrays made here would compile small programs of their own."""
        import numpy as np  # NumPy and JAX load when a program is built, not at `import`

        return {
            k: np.asarray(v, np.int32 if isinstance(v, int) else np.float32)
            for k, v in cfg.traced_values().items()
        }

    def search_space(self, cfg: BaseConfig) -> list[Param]:
        """Tune's default space for ``cfg`` (int fields searched over ints)."""
        ints = {f.name for f in dataclasses.fields(cfg) if field_type(f) == "int"}
        return [dataclasses.replace(p, integer=p.name in ints) for p in self.space]

    def run_name(self, cfg: BaseConfig) -> str:
        """The variant part of a run folder's default name."""
        return self.name

    def family(self, cfg: BaseConfig) -> str:
        """The report's grouping of runs (figures per family)."""
        return self.name

    def num_envs(self, cfg: BaseConfig) -> int | None:
        """Environment copies (lanes) per member. None: one, and ``act``/``observe`` see
        it without a lane axis; an int E: ``act`` gets ``obs [E, obs_dim]`` and returns
        ``[E]`` actions, ``observe`` a ``Step`` of ``[E, ...]`` leaves."""
        return None

    # ---------------------------------------------------------------- the agent (JAX)
    def init(self, static: Static, key, hp):
        raise NotImplementedError

    def act(self, static: Static, agent, obs, key, hp):
        raise NotImplementedError

    def observe(self, static: Static, agent, step: Step, hp):
        return agent

    def learn_due(self, static: Static, agent, hp):
        import jax.numpy as jnp  # JAX loads when a program is built, not at `import`

        return jnp.bool_(True)

    def learn(self, static: Static, agent, key, hp):
        return agent, {}

    def learn_metrics(self, static: Static) -> tuple[str, ...]:
        """The names of what ``learn`` returns for programs of ``static`` (default:
        ``metrics``; REINFORCE's depend on its baseline)."""
        return tuple(self.metrics)

    def probe_plan(self, static: Static) -> tuple[tuple[str, ...], int, int]:
        """``(names, every, rollouts)``: after a member's every ``every``-th episode (0:
        never) the fused engine rolls out ``rollouts`` episodes of its frozen policy
        (``act``, keys of their own, so training draws what it would without them) and
        logs what ``probe`` returns at that episode, NaN at the others. The host engine,
        whose environments are not JAX functions, does not probe."""
        return (), 0, 0

    def probe(self, static: Static, agent, rollouts: Rollouts, hp) -> dict:
        """Measurements on ``rollouts`` (``probe_plan``), scalars by name."""
        return {}

    def learn_vmapped(self, static: Static, agents, keys, hp, due):
        """``learn`` of a whole population at once (a GPU's path): ``agents``, ``keys``,
        ``hp`` and ``due [M]`` carry a leading member axis; the members not ``due`` come
        back as they were. Override where a batched form saves work that vmap cannot see
        (a branch that no member takes, which vmap computes anyway)."""
        import jax  # as hyper

        from rlsweep.algos.common import tree_select_members  # JAX loads with a program

        new, metrics = jax.vmap(lambda a, k, h: self.learn(static, a, k, h))(agents, keys, hp)
        return tree_select_members(due, new, agents), metrics

    def at_episode_end(self, static: Static, agent, hp) -> dict:
        return {}

    def greedy(self, static: Static, params, obs, hp):
        raise NotImplementedError

    def policy_params(self, agent):
        """What a run saves and evaluates: ``agent.params`` or ``agent["params"]``."""
        return agent["params"] if isinstance(agent, Mapping) else agent.params


# ------------------------------------------------------------------------------ registry
# name -> Algorithm. The built-in agents register on `import rlsweep`; a user's module
# registers its own (--algo-module). Every list of algorithms reads this.
ALGORITHMS: dict[str, Algorithm] = {}


def register(algorithm: Algorithm) -> Algorithm:
    """Make ``algorithm`` known by its name to the CLI, configs, tune and the report.
    Registering a name again replaces the entry (a module imported twice)."""
    if not isinstance(algorithm, Algorithm):
        raise ConfigError(f"register: {algorithm!r} is not an rlsweep Algorithm instance")
    if not algorithm.name or not isinstance(algorithm.name, str):
        raise ConfigError(f"register: {type(algorithm).__name__} has no name")
    cfg = getattr(algorithm, "config", None)
    if not (isinstance(cfg, type) and issubclass(cfg, BaseConfig)):
        raise ConfigError(f"register: {algorithm.name!r} has no BaseConfig subclass as config")
    if cfg.algo != algorithm.name:
        raise ConfigError(
            f"register: {algorithm.name!r}'s config class says algo={cfg.algo!r}; "
            "set its ClassVar algo to the algorithm's name"
        )
    ALGORITHMS[algorithm.name] = algorithm
    cfg.registered = algorithm  # ``BaseConfig.algorithm``
    return algorithm


def algorithm_names() -> list[str]:
    return list(ALGORITHMS)


def get_algorithm(name: str) -> Algorithm:
    """The registered algorithm ``name``, or a one-line ConfigError naming the others."""
    if name not in ALGORITHMS:
        hint = difflib.get_close_matches(str(name), list(ALGORITHMS), n=1)
        extra = f"; did you mean {hint[0]!r}?" if hint else ""
        raise ConfigError(
            f"algo={name!r} is not allowed; choose one of: {', '.join(ALGORITHMS)}{extra}"
            " (or register one with --algo-module)"
        )
    return ALGORITHMS[name]


def from_dict(data: dict[str, Any], *, source: str = "configuration") -> BaseConfig:
    """Build and validate a config from a flat mapping with an ``algo`` key
    (``BaseConfig.from_values`` of the algorithm's config class)."""
    data = dict(data)
    algo = data.pop("algo", None)
    modules = data.get("algo_modules")
    if modules:  # a user's algorithm registers on import; a list of names is checked here
        if isinstance(modules, str) or not all(isinstance(m, str) for m in modules):
            raise ConfigError(f"algo_modules={modules!r} is not a list of module names")
        import_algo_modules(modules, recorded=True)
    if algo is None:
        raise ConfigError(
            f"{source}: missing 'algo'; choose one of: {', '.join(algorithm_names())}"
        )
    algorithm = get_algorithm(algo)

    def elsewhere(key: str) -> str | None:
        return next((n for n, a in ALGORITHMS.items() if key in a.config.field_names()), None)

    return algorithm.config.from_values(data, source=source, elsewhere=elsewhere)


def make_config(algo: str | None = None, **kwargs: Any) -> BaseConfig:
    """Python API: ``make_config("dqn", aggregation="max", lr=3e-3)``."""
    if algo is not None:
        kwargs["algo"] = algo
    return from_dict(kwargs)
