"""Run folders on disk: ``RunResult`` and the files a run is written as and read back from.

A run folder holds ``config.toml``, ``episodes.csv`` (every episode of every seed, with
its logged metrics), ``params/seed_<s>.npz`` (each seed's policy parameters), ``eval.csv``
(greedy evaluation in Gymnasium, if any), ``curve.png`` and ``summary.json``, written last
(through ``rlsweep.storage``), so a folder with a complete summary is a finished run. This
layer reads and writes files only: training is ``rlsweep.experiment``'s, the analysis of
runs ``rlsweep.analysis``'s, and both import it.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from rlsweep.algos.base import from_dict
from rlsweep.config import BaseConfig, ConfigError, load_toml
from rlsweep.storage import atomic_write


@dataclass
class RunResult:
    """A finished (or stopped) run, in memory. Arrays are [seeds, episodes]."""

    config: BaseConfig
    seeds: list[int]
    returns: np.ndarray
    lengths: np.ndarray
    end_steps: np.ndarray
    metrics: dict[str, np.ndarray]
    params: list[Any]  # one Flax param tree (NumPy leaves) per seed
    eval_returns: np.ndarray | None  # [seeds, eval_episodes] from gymnasium.make
    summary: dict[str, Any]
    path: Path | None = None
    diverged: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    @property
    def complete(self) -> bool:
        return bool(self.summary.get("complete", False))

    def policy(self, seed: int | None = None) -> Callable[[np.ndarray], int]:
        """Greedy policy of one seed as a plain callable: observation -> action."""
        i = 0 if seed is None else self.seeds.index(seed)
        from rlsweep.policy import greedy_policy  # JAX, only where a policy is asked for

        return greedy_policy(self.config, self.params[i])


def package_versions() -> dict[str, str]:

    out = {"python": platform.python_version()}
    for name in ("rlsweep", "jax", "jaxlib", "flax", "optax", "gymnax", "gymnasium", "numpy"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def machine_info() -> dict[str, Any]:
    import jax  # analysis reads run folders without JAX

    dev = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device": dev.device_kind,
        "device_count": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor(),
    }


def default_run_name(config: BaseConfig) -> str:
    variant = config.algorithm.run_name(config)
    env = config.env.replace("/", "_")
    return f"{env}_{variant}_{config.config_hash()}"


def episodes_csv(r: RunResult) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = sorted(r.metrics)
    w.writerow(["seed", "episode", "return", "length", "env_step", *names])
    for i, s in enumerate(r.seeds):
        n = int(r.summary["per_seed"][i]["episodes_done"])
        for e in range(n):
            w.writerow(
                [
                    s,
                    e + 1,
                    repr(float(r.returns[i, e])),
                    int(r.lengths[i, e]),
                    int(r.end_steps[i, e]),
                    *[repr(float(r.metrics[k][i, e])) for k in names],
                ]
            )
    return buf.getvalue()


ARRAY_KEY = "__array__"  # params.npz of an algorithm whose policy parameters are one array


def _flatten(params) -> dict[str, np.ndarray]:
    """One seed's policy parameters as ``params.npz`` entries: a nested dict's paths
    joined by ``/`` (Flax's parameters), or one array."""
    from flax.traverse_util import flatten_dict  # as machine_info

    if not isinstance(params, Mapping):
        if not hasattr(params, "shape"):
            raise TypeError(
                f"policy parameters must be an array or a nested dict of arrays, not "
                f"{type(params).__name__} (Algorithm.policy_params)"
            )
        return {ARRAY_KEY: np.asarray(params)}
    return {"/".join(k): np.asarray(v) for k, v in flatten_dict(params).items()}


def _unflatten(arrays: dict[str, np.ndarray]):
    from flax.traverse_util import unflatten_dict  # as machine_info

    if set(arrays) == {ARRAY_KEY}:
        return arrays[ARRAY_KEY]
    return unflatten_dict({tuple(k.split("/")): v for k, v in arrays.items()})


def save_run(
    r: RunResult, out: str | Path, *, figure: Callable[[RunResult, Path], None] | None = None
) -> Path:
    """Write the run folder (atomically, summary last). Returns its path. ``figure(r,
    path)``: draws ``curve.png`` before the summary (``experiment.save_run`` passes the
    learning curve; this layer draws nothing)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.rglob(".*.tmp*"):  # temporaries of a process killed mid-write
        stale.unlink(missing_ok=True)
    atomic_write(out / "config.toml", r.config.to_toml())
    atomic_write(out / "episodes.csv", episodes_csv(r))
    for s, p in zip(r.seeds, r.params):
        buf = io.BytesIO()
        np.savez(buf, **_flatten(p))
        atomic_write(out / "params" / f"seed_{s}.npz", buf.getvalue())
    if r.eval_returns is not None:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["seed", "episode", "return"])
        for i, s in enumerate(r.seeds):
            for j, g in enumerate(r.eval_returns[i]):
                w.writerow([s, j + 1, repr(float(g))])
        atomic_write(out / "eval.csv", buf.getvalue())
    if figure is not None:
        figure(r, out / "curve.png")
    atomic_write(out / "summary.json", json.dumps(r.summary, indent=2) + "\n")
    r.path = out
    return out


def load_run(path: str | Path, *, params: bool = True) -> RunResult:
    """Read a run folder written by ``save_run`` back into a ``RunResult``
    (``params=False``: without the policy parameters, ``RunResult.params`` empty)."""
    path = Path(path)
    if not (path / "config.toml").is_file():
        raise ConfigError(f"{str(path)!r} is not a run folder (no config.toml)")
    config = from_dict(load_toml(path / "config.toml"), source=str(path / "config.toml"))
    summary = (
        json.loads((path / "summary.json").read_text())
        if (path / "summary.json").is_file()
        else {"complete": False}
    )
    seeds = list(range(config.seed, config.seed + config.seeds))
    n_s, n_e = len(seeds), config.episodes
    returns = np.full((n_s, n_e), np.nan, np.float32)
    lengths = np.zeros((n_s, n_e), np.int32)
    end_steps = np.zeros((n_s, n_e), np.int32)
    metrics: dict[str, np.ndarray] = {}
    with open(path / "episodes.csv", newline="") as f:
        reader = csv.DictReader(f)
        names = [
            k
            for k in reader.fieldnames or []
            if k not in ("seed", "episode", "return", "length", "env_step")
        ]
        metrics = {k: np.full((n_s, n_e), np.nan, np.float32) for k in names}
        for row in reader:
            i, e = seeds.index(int(row["seed"])), int(row["episode"]) - 1
            returns[i, e] = float(row["return"])
            lengths[i, e] = int(row["length"])
            end_steps[i, e] = int(row["env_step"])
            for k in names:
                metrics[k][i, e] = float(row[k])
    policy_params = []
    for s in seeds if params else []:
        with np.load(path / "params" / f"seed_{s}.npz") as z:
            policy_params.append(_unflatten({k: z[k] for k in z.files}))
    eval_returns = None
    if (path / "eval.csv").is_file():
        eval_returns = np.zeros((n_s, config.eval_episodes))
        with open(path / "eval.csv", newline="") as f:
            for row in csv.DictReader(f):
                eval_returns[seeds.index(int(row["seed"])), int(row["episode"]) - 1] = float(
                    row["return"]
                )
    diverged = np.array(
        [bool(p.get("diverged", False)) for p in summary.get("per_seed", [])] or [False] * n_s
    )
    return RunResult(
        config=config,
        seeds=seeds,
        returns=returns,
        lengths=lengths,
        end_steps=end_steps,
        metrics=metrics,
        params=policy_params,
        eval_returns=eval_returns,
        summary=summary,
        path=path,
        diverged=diverged,
    )


def is_finished_run(path: str | Path) -> bool:
    summary = read_summary(Path(path))
    return bool(summary and summary.get("complete"))


def read_summary(path: Path) -> dict | None:
    """A run folder's ``summary.json``, or None if it is missing or damaged."""
    try:
        return json.loads((path / "summary.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
