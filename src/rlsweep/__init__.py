"""rlsweep: train, compare and tune RL agents on many seeds and configurations at once.

Python API::

    import rlsweep
    cfg = rlsweep.make_config("dqn", aggregation="max", env="CartPole-v1", seeds=5)
    result = rlsweep.train(cfg)              # arrays: result.returns [seeds, episodes]
    rlsweep.save_run(result, "runs/dqn-max")
    run = rlsweep.load_run("runs/dqn-max")   # the same, read back from disk
    act = run.policy(seed=0)                 # observation -> action, for any Gymnasium loop
"""

from rlsweep.config import (
    BaseConfig,
    ConfigError,
    DQNConfig,
    ReinforceConfig,
    from_dict,
    load_toml,
    make_config,
)
from rlsweep.experiment import RunResult, load_run, run_experiment, save_run, train

__version__ = "0.1.0"

__all__ = [
    "BaseConfig",
    "ConfigError",
    "DQNConfig",
    "ReinforceConfig",
    "RunResult",
    "from_dict",
    "load_run",
    "load_toml",
    "make_config",
    "run_experiment",
    "save_run",
    "train",
]
