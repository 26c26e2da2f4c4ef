"""rlsweep: train, compare and tune RL agents on many seeds and configurations at once.

Python API::

    import rlsweep
    cfg = rlsweep.make_config("dqn", aggregation="max", env="CartPole-v1", seeds=5)
    result = rlsweep.train(cfg)              # arrays: result.returns [seeds, episodes]
    rlsweep.save_run(result, "runs/dqn-max")
    run = rlsweep.load_run("runs/dqn-max")   # the same, read back from disk
    act = run.policy(seed=0)                 # observation -> action, for any Gymnasium loop
    df = rlsweep.load_runs("runs")           # every episode of every run, for pandas
"""

import rlsweep.algos  # noqa: F401  (registers the built-in algorithms)
from rlsweep._version import __version__  # noqa: F401  (rlsweep.__version__)
from rlsweep.algos.base import (
    Algorithm,
    EngineHints,
    Param,
    Static,
    Step,
    from_dict,
    make_config,
    register,
)
from rlsweep.config import (
    BaseConfig,
    ConfigError,
    DQNConfig,
    ReinforceConfig,
    config_field,
    load_toml,
)

# Training and run folders load JAX; they are imported on first use, so that the registry
# and the command line's `--help` do not wait for it.
_EXPERIMENT = ("RunResult", "load_run", "run_experiment", "save_run", "train")


def __getattr__(name: str):
    if name in _EXPERIMENT:
        from rlsweep import experiment  # JAX loads here, on first use (see above)

        return getattr(experiment, name)
    if name == "load_runs":
        from rlsweep.analysis.runs import load_runs  # as experiment, on first use

        return load_runs
    raise AttributeError(f"module 'rlsweep' has no attribute {name!r}")


__all__ = [
    "Algorithm",
    "EngineHints",
    "Param",
    "Static",
    "Step",
    "register",
    "BaseConfig",
    "ConfigError",
    "DQNConfig",
    "ReinforceConfig",
    "config_field",
    "RunResult",
    "from_dict",
    "load_run",
    "load_runs",
    "load_toml",
    "make_config",
    "run_experiment",
    "save_run",
    "train",
]
