"""Run configuration: one typed dataclass per algorithm, validated before any work starts.

Every field is declared either *static* (it sets array shapes or loop structure, so members
that differ in it need separate compiled programs) or *traced* (a number fed to the compiled
program as data, so members of one vmapped population may differ in it). See
``static_key`` and ``traced_values``.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import importlib
import json
import math
import os
import sys
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import tomli_w


class ConfigError(ValueError):
    """A configuration value that cannot be used. The message is one line for the user."""


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__


def import_env_module(name: str, *, what: str | None = None) -> None:
    """Import a module that registers Gymnasium environments (``--env-module NAME``) or
    algorithms (``--algo-module NAME``).

    The current directory is searched too, as ``python -m`` does, so a module beside the
    run folders imports from the ``rlsweep`` command. ``what`` names the module in the
    one-line error (default ``--env-module NAME``)."""
    what = what or f"--env-module {name!r}"
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"{what} is not a module name")
    if "" not in sys.path and os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    try:
        importlib.import_module(name.strip())
    except Exception as e:  # an import can fail in any way; the user gets one line
        raise ConfigError(f"{what} cannot be imported: {_one_line(e)}") from None


def import_env_modules(
    names: Iterable[str] | None, *, recorded: bool = False, field: str = "env_modules"
) -> None:
    """``import_env_module`` for each name, in order (``None`` or empty: nothing).

    ``recorded``: the names come from a configuration's ``field`` (``env_modules`` or
    ``algo_modules``), and the error says so."""
    option = "--algo-module" if field == "algo_modules" else "--env-module"
    for name in names or ():
        what = f"{field}: module {name!r}" if recorded else f"{option} {name!r}"
        import_env_module(name, what=what)


def import_algo_modules(names: Iterable[str] | None, *, recorded: bool = False) -> None:
    """Import modules that register algorithms (``--algo-module``, ``algo_modules``)."""
    import_env_modules(names, recorded=recorded, field="algo_modules")


def field_type(f: dataclasses.Field) -> str:
    """A config field's type as a name (``"int"``, ``"float"``, ...), whether or not its
    module uses ``from __future__ import annotations``."""
    return f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))


def config_field(
    default: Any,
    kind: str,
    help: str,
    *,
    choices: tuple | None = None,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> Any:
    """A configuration field: ``kind`` is ``"static"`` (shapes or loop structure: one
    compiled program per value) or ``"traced"`` (a number members of one program may
    differ in); ``choices`` or a range (``low``/``high``, open with ``*_open``) is checked
    by ``validate`` with a one-line error. Every field becomes a CLI option."""
    if kind not in ("static", "traced"):
        raise ValueError(f"config_field: kind must be 'static' or 'traced', not {kind!r}")
    return field(
        default=default,
        metadata=dict(
            kind=kind,
            help=help,
            choices=choices,
            low=low,
            high=high,
            low_open=low_open,
            high_open=high_open,
        ),
    )


_f = config_field  # the built-in configurations' fields


@dataclass(frozen=True)
class BaseConfig:
    """Fields shared by every algorithm."""

    algo: ClassVar[str] = ""

    env: str = _f("CartPole-v1", "static", "Gymnasium environment id")
    seeds: int = _f(5, "static", "number of seeds (independent members)", low=1)
    seed: int = _f(0, "static", "first seed; the run uses seeds seed, seed+1, ...", low=0)
    episodes: int = _f(500, "static", "training episodes per seed", low=1)
    max_steps: int = _f(500, "static", "step limit per episode (truncation)", low=1)
    hidden_dim: int = _f(128, "static", "hidden layer width H", low=2)
    gamma: float = _f(0.99, "traced", "discount factor", low=0.0, high=1.0, low_open=True)
    eval_episodes: int = _f(
        20,
        "static",
        "greedy evaluation episodes per seed after training, in Gymnasium (in the JAX "
        "environment where Gymnasium has no such task; 0 disables)",
        low=0,
    )
    backend: str = _f(
        "auto",
        "static",
        "engine: fused (the whole run compiled, JAX port of the env needed), host (a "
        "Gymnasium vector env stepped from Python around the same agent functions), or auto "
        "(fused where a port exists)",
        choices=("auto", "fused", "host"),
    )
    # Left out of config.toml and the config hash at its default (older runs keep their
    # hash); any other value is another program and another run.
    precision: str = field(
        default="fp32",
        metadata=dict(
            kind="static",
            help="matrix products: fp32, or bf16 (bfloat16 inputs, float32 accumulation, "
            "forward and backward; parameters, Adam, targets and replay stay float32)",
            choices=("fp32", "bf16"),
            omit_default=True,
        ),
    )
    # Left out of config.toml and the config hash at its default, as precision.
    torso: str = field(
        default="mlp",
        metadata=dict(
            kind="static",
            help="what the networks see first: mlp (the observation as a flat vector) or cnn "
            "(a 3x3 convolution of 16 channels and a ReLU over an image-like observation, "
            "H x W or H x W x C, flattened into the dense layers: MinAtar's DQN torso)",
            choices=("mlp", "cnn"),
            omit_default=True,
        ),
    )
    # Recorded, not tuned: modules imported before the environment is made, so that the run
    # folder's config.toml reruns and evaluates a user's environment without --env-module.
    # Left out of config.toml and the config hash when empty (older runs keep their hash).
    env_modules: tuple[str, ...] = field(
        default=(),
        metadata=dict(
            kind="meta",
            help="modules that register the environment (--env-module)",
            omit_default=True,
        ),
    )

    # Recorded likewise: modules that register the algorithm (--algo-module).
    algo_modules: tuple[str, ...] = field(
        default=(),
        metadata=dict(
            kind="meta",
            help="modules that register the algorithm (--algo-module)",
            omit_default=True,
        ),
    )

    def __post_init__(self) -> None:
        for name in ("env_modules", "algo_modules"):
            if isinstance(getattr(self, name), list):  # TOML and JSON give lists
                object.__setattr__(self, name, tuple(getattr(self, name)))

    # ----------------------------------------------------------------------------------
    @classmethod
    def fields(cls) -> list[dataclasses.Field]:
        return [f for f in dataclasses.fields(cls)]

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    def validate(self) -> BaseConfig:
        """Check every field's type and range; raise ConfigError with a one-line message."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            _check_field(f, value)
        self._validate_extra()
        import_env_modules(self.env_modules, recorded=True)
        return self

    # The ``Algorithm`` registered with this class (``rlsweep.algos.base.register`` sets it).
    registered: ClassVar[Any] = None

    @property
    def algorithm(self) -> Any:
        """The registered ``Algorithm`` of this configuration."""
        if type(self).registered is None:
            raise ConfigError(f"{type(self).__name__} is the config of no registered algorithm")
        return type(self).registered

    @classmethod
    def from_values(
        cls, data: dict[str, Any], *, source: str = "configuration", elsewhere=None
    ) -> BaseConfig:
        """Build and validate a ``cls`` from a flat mapping of its fields (no ``algo``):
        an unknown key is a one-line error with the nearest name (or, from
        ``elsewhere(key)``, the algorithm it belongs to); a TOML or JSON int where a float
        is meant (``lr = 1``) is taken as a float. The module of a user's algorithm is
        recorded in ``algo_modules``, so that its run folder reloads in a new process."""
        data, names = dict(data), cls.field_names()
        home = type(cls.registered).__module__ if cls.registered is not None else "rlsweep"
        if "algo_modules" not in data and home.split(".")[0] not in ("rlsweep", "__main__"):
            data["algo_modules"] = [home]
        for key in data:
            if key not in names:
                hint = difflib.get_close_matches(key, names, n=1)
                other = elsewhere(key) if elsewhere and not hint else None
                msg = f"{source}: unknown key {key!r} for algo {cls.algo!r}"
                if hint:
                    msg += f"; did you mean {hint[0]!r}?"
                elif other:
                    msg += f" (it belongs to algo {other!r})"
                raise ConfigError(msg)
        for f in dataclasses.fields(cls):
            value = data.get(f.name)
            if field_type(f) == "float" and isinstance(value, int) and not isinstance(value, bool):
                data[f.name] = float(value)
        return cls(**data).validate()

    def _validate_extra(self) -> None:
        pass

    def static_key(self) -> tuple:
        """Fields that fix the compiled program; members sharing it can share one program."""
        return (self.algo,) + tuple(
            (f.name, getattr(self, f.name))
            for f in dataclasses.fields(self)
            if f.metadata["kind"] == "static" and f.name not in ("seeds", "seed", "eval_episodes")
        )

    def traced_values(self) -> dict[str, int | float]:
        """Traced fields as numbers: a float field gives a float; an int field, a flag
        (0 or 1) and a choice field (the index of its value) give an int, so that the
        program's arrays take their dtype from this declaration."""
        out: dict[str, int | float] = {}
        for f in dataclasses.fields(self):
            if f.metadata["kind"] != "traced":
                continue
            value = getattr(self, f.name)
            choices = f.metadata.get("choices")
            out[f.name] = (
                choices.index(value)
                if choices
                else (float(value) if field_type(f) == "float" else int(value))
            )
        return out

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"algo": self.algo}
        d.update(dataclasses.asdict(self))
        for f in dataclasses.fields(self):
            if f.metadata.get("omit_default") and d[f.name] == f.default:
                del d[f.name]  # a field added later: older runs keep their hash
        for name in ("env_modules", "algo_modules"):
            if name in d:
                d[name] = list(d[name])
        return d

    def to_toml(self) -> str:
        return tomli_w.dumps(self.to_dict())

    def config_hash(self) -> str:
        """Stable hash of the resolved configuration (used to key finished runs)."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:12]

    def replace(self, **changes: Any) -> BaseConfig:
        data = {**self.to_dict(), **changes}
        data.pop("algo")
        return type(self).from_values(data)

    @property
    def variant(self) -> str:
        """A short name of the agent this configuration trains (labels, plots)."""
        return self.algo

    @property
    def label(self) -> str:
        return f"{self.variant} · {self.env}"


@dataclass(frozen=True)
class DQNConfig(BaseConfig):
    """Dueling DQN (docs/algorithms.md). The seed study's tuned values are shipped as presets."""

    algo: ClassVar[str] = "dqn"

    aggregation: str = _f(
        "mean",
        "traced",
        "advantage aggregation: mean (Type-1) or max (Type-2)",
        choices=("mean", "max"),
    )
    lr: float = _f(1e-3, "traced", "Adam learning rate", low=0.0, low_open=True)
    batch_size: int = _f(64, "static", "minibatch size", low=1)
    buffer_size: int = _f(10_000, "static", "replay buffer capacity", low=1)
    epsilon_start: float = _f(1.0, "traced", "initial exploration rate", low=0.0, high=1.0)
    epsilon_min: float = _f(0.01, "traced", "exploration floor", low=0.0, high=1.0)
    epsilon_decay: float = _f(
        0.995,
        "traced",
        "epsilon multiplier after every gradient update",
        low=0.0,
        high=1.0,
        low_open=True,
    )
    target_update: int = _f(
        10, "traced", "hard target copy every this many gradient updates", low=1
    )
    train_freq: int = _f(
        1, "traced", "one gradient update every this many environment steps (the report: 1)", low=1
    )
    # Left out of config.toml and the hash while false, so that earlier runs keep theirs.
    double: bool = field(
        default=False,
        metadata=dict(
            kind="traced",
            help="Double DQN's target: the online network picks the next action, the target "
            "network values it",
            omit_default=True,
        ),
    )

    def _validate_extra(self) -> None:
        if self.batch_size > self.buffer_size:
            raise ConfigError(
                f"batch_size={self.batch_size} is larger than buffer_size="
                f"{self.buffer_size}; batch_size must be <= buffer_size"
            )
        if self.epsilon_min > self.epsilon_start:
            raise ConfigError(
                f"epsilon_min={self.epsilon_min} is above epsilon_start="
                f"{self.epsilon_start}; need epsilon_min <= epsilon_start"
            )

    @property
    def variant(self) -> str:
        return f"{'Double DQN' if self.double else 'DQN'} ({self.aggregation})"


@dataclass(frozen=True)
class ReinforceConfig(BaseConfig):
    """Monte-Carlo REINFORCE, optionally with a TD(0)-trained value baseline."""

    algo: ClassVar[str] = "reinforce"

    baseline: str = _f(
        "none",
        "static",
        "value baseline: none or td0 (V trained by TD(0) after every step)",
        choices=("none", "td0"),
    )
    lr_policy: float = _f(
        1e-3, "traced", "Adam learning rate of the policy", low=0.0, low_open=True
    )
    lr_value: float = _f(
        1e-3, "traced", "Adam learning rate of the value baseline", low=0.0, low_open=True
    )
    td0_truncation: str = _f(
        "bootstrap",
        "static",
        "TD(0) target at the time limit: bootstrap from V(s_T) (the default) or zero it, as the "
        "seed report's listing does",
        choices=("bootstrap", "zero"),
    )
    grad_var_every: int = _f(
        50,
        "static",
        "with the baseline: every this many episodes, measure the policy gradient's "
        "variance with and without the baseline on frozen-policy rollouts (0: never; "
        "fused engine only)",
        low=0,
    )
    grad_var_episodes: int = _f(8, "static", "rollouts per gradient-variance measurement", low=2)

    @property
    def variant(self) -> str:
        return "REINFORCE + TD(0) baseline" if self.baseline == "td0" else "REINFORCE"


@dataclass(frozen=True)
class PPOConfig(BaseConfig):
    """PPO with the clipped surrogate (Schulman et al., 2017), discrete or continuous
    (Gaussian) actions. The defaults are rl-baselines3-zoo's CartPole-v1 settings
    (docs/algorithms.md)."""

    algo: ClassVar[str] = "ppo"

    hidden_dim: int = _f(64, "static", "hidden layer width H (actor and critic: H-H tanh)", low=2)
    gamma: float = _f(0.98, "traced", "discount factor", low=0.0, high=1.0, low_open=True)
    num_envs: int = _f(8, "static", "environment copies per seed, stepped together", low=1)
    num_steps: int = _f(32, "static", "rollout length per environment copy", low=1)
    num_minibatches: int = _f(
        1, "static", "minibatches per epoch (they split num_envs * num_steps)", low=1
    )
    update_epochs: int = _f(20, "static", "epochs over each rollout", low=1)
    lr: float = _f(1e-3, "traced", "Adam learning rate (eps 1e-5)", low=0.0, low_open=True)
    anneal_lr: bool = _f(True, "traced", "anneal the learning rate linearly to 0 over anneal_steps")
    anneal_steps: int = _f(
        100_000,
        "traced",
        "environment steps per seed over which the learning rate falls to 0",
        low=1,
    )
    gae_lambda: float = _f(0.8, "traced", "GAE lambda", low=0.0, high=1.0)
    clip_coef: float = _f(0.2, "traced", "surrogate clip range epsilon", low=0.0, low_open=True)
    clip_vloss: bool = _f(False, "traced", "clip the value loss as the surrogate is clipped")
    ent_coef: float = _f(0.0, "traced", "entropy bonus coefficient", low=0.0)
    vf_coef: float = _f(0.5, "traced", "value loss coefficient", low=0.0)
    max_grad_norm: float = _f(
        0.5, "traced", "clip the gradient's global norm to this", low=0.0, low_open=True
    )
    norm_adv: bool = _f(True, "traced", "normalise the advantages per minibatch")

    def _validate_extra(self) -> None:
        batch = self.num_envs * self.num_steps
        if batch % self.num_minibatches:
            raise ConfigError(
                f"num_minibatches={self.num_minibatches} does not divide the rollout of "
                f"num_envs * num_steps = {batch} transitions"
            )

    @property
    def variant(self) -> str:
        return "PPO"


@dataclass(frozen=True)
class SACConfig(BaseConfig):
    """Soft Actor-Critic for continuous actions (docs/algorithms.md), CleanRL's defaults."""

    algo: ClassVar[str] = "sac"

    hidden_dim: int = _f(256, "static", "hidden layer width H (actor and critics: H-H ReLU)", low=2)
    gamma: float = _f(0.99, "traced", "discount factor", low=0.0, high=1.0, low_open=True)
    lr_q: float = _f(
        1e-3, "traced", "critics' (and the temperature's) Adam rate", low=0.0, low_open=True
    )
    lr_policy: float = _f(3e-4, "traced", "actor's Adam learning rate", low=0.0, low_open=True)
    batch_size: int = _f(256, "static", "minibatch size", low=1)
    buffer_size: int = _f(100_000, "static", "replay buffer capacity", low=1)
    tau: float = _f(0.005, "traced", "Polyak step of the target critics", low=0.0, high=1.0)
    learning_starts: int = _f(
        5000, "traced", "environment steps of uniform random actions before learning", low=1
    )
    alpha: float = _f(
        0.2, "traced", "entropy temperature (its start with autotune)", low=0.0, low_open=True
    )
    autotune: bool = _f(True, "traced", "learn the temperature towards entropy -action_dim")

    def _validate_extra(self) -> None:
        if self.batch_size > self.buffer_size:
            raise ConfigError(
                f"batch_size={self.batch_size} is larger than buffer_size={self.buffer_size}"
            )

    @property
    def variant(self) -> str:
        return "SAC"


def _check_field(f: dataclasses.Field, value: Any) -> None:
    name, md = f.name, f.metadata
    ftype = field_type(f)
    if ftype == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{name}={value!r} is not true or false")
    elif ftype == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name}={value!r} is not an integer")
    elif ftype == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}={value!r} is not a number")
        if not math.isfinite(value):
            raise ConfigError(f"{name}={value!r} must be a finite number")
    elif ftype == "str" and not isinstance(value, str):
        raise ConfigError(f"{name}={value!r} is not a string")
    elif ftype.startswith("tuple[str") and not (
        isinstance(value, tuple) and all(isinstance(v, str) and v.strip() for v in value)
    ):
        raise ConfigError(f"{name}={value!r} is not a list of module names")
    if md.get("choices") and value not in md["choices"]:
        allowed = ", ".join(md["choices"])
        raise ConfigError(f"{name}={value!r} is not allowed; choose one of: {allowed}")
    low, high = md.get("low"), md.get("high")
    if low is not None and (value < low or (md.get("low_open") and value == low)):
        op = ">" if md.get("low_open") else ">="
        rng = f"{op} {low}" if high is None else _range_text(md)
        raise ConfigError(f"{name}={value!r} is out of range; must be {rng}")
    if high is not None and (value > high or (md.get("high_open") and value == high)):
        raise ConfigError(f"{name}={value!r} is out of range; must be {_range_text(md)}")


def _range_text(md: dict) -> str:
    lo = "<" if md.get("low_open") else "<="
    hi = "<" if md.get("high_open") else "<="
    return f"{md['low']} {lo} value {hi} {md['high']}"


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML config file into a flat dict (a ``[config]`` table is also accepted)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} does not exist") from None
    except OSError as e:
        raise ConfigError(f"cannot read config file {str(path)!r}: {e.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {str(path)!r} is not valid TOML: {e}") from None
    if "config" in data and isinstance(data["config"], dict):
        data = data["config"]
    for key, value in data.items():
        if isinstance(value, dict):
            raise ConfigError(
                f"config file {str(path)!r}: unexpected table [{key}]; write keys at the top level"
            )
    return data
