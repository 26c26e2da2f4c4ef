"""Weights & Biases tracking (``pip install 'rlsweep[wandb]'``; never a hard dependency).

``rlsweep train|tune|report ... --wandb PROJECT [--wandb-entity E] [--wandb-group G]``:

- ``train`` and ``report``: one W&B run per seed, grouped by rlsweep run (the group is
  the run's folder name unless ``--wandb-group`` names one), holding the resolved
  configuration, every episode's metrics under TensorBoard's keys
  (``charts/episodic_return``, ``charts/episodic_length``, ``charts/episode``,
  ``losses/...``) against ``env_step``, and the seed's final summary (last-100 mean,
  regret, Gymnasium evaluation). Episodes are logged from the host, like the TensorBoard
  events, in the writers' thread (``monitor.Background``) beside the next chunk: the
  chunk loop does not wait on W&B (``benchmarks/tracking.py`` measures what it costs).
- ``tune``: one W&B run per finished trial (group: the study), its parameters as the
  run's config and its regret in the summary, so that W&B's parallel-coordinates panel
  draws the sweep.
- ``WANDB_MODE=offline`` writes the runs under ``./wandb`` (or ``$WANDB_DIR``) with no
  account or network; ``wandb sync DIR`` uploads them later. ``read_offline_run`` reads
  such a folder back without W&B.
- A resumed run (after a kill) starts new W&B runs that log every episode again from the
  first; the killed process's runs stay as W&B left them (crashed).
"""

from __future__ import annotations

import dataclasses
import json
import os
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np

from rlsweep.config import ConfigError

OFFLINE_MODES = ("offline", "dryrun", "disabled")
_CHECKED: set = set()  # settings (with the W&B mode and key) already checked


@dataclasses.dataclass(frozen=True)
class WandbSettings:
    project: str
    entity: str | None = None
    group: str | None = None

    def check(self) -> None:
        """Fail now, in one line, if W&B is missing or cannot log in (before training)."""
        key = (self, os.environ.get("WANDB_MODE", ""), os.environ.get("WANDB_API_KEY"))
        if key not in _CHECKED:
            self._check()
            _CHECKED.add(key)

    def _check(self) -> None:
        if not self.project or "/" in self.project:
            raise ConfigError(f"--wandb {self.project!r}: give a W&B project name")
        try:
            import wandb  # the optional wandb extra; the CLI imports this module
        except ImportError:
            raise ConfigError(
                "--wandb needs the wandb package: pip install 'rlsweep[wandb]'"
            ) from None
        if os.environ.get("WANDB_MODE", "").lower() in OFFLINE_MODES:
            return
        try:
            ok = wandb.login(relogin=False, verify=True, timeout=30)
        except Exception as e:
            ok, why = False, (str(e).splitlines() or [type(e).__name__])[0]
        else:
            why = "login refused"
        if not ok:
            raise ConfigError(
                f"--wandb: cannot log in to W&B ({why}); run `wandb login`, or set "
                "WANDB_MODE=offline to write the runs locally and `wandb sync` them later"
            )


def _init(settings: WandbSettings, **kw):
    import wandb  # as _check

    # W&B reads its environment once per process; read WANDB_DIR and WANDB_MODE at every
    # run instead, so that they mean the same in a long-lived process (a notebook, tests)
    env = {"dir": os.environ.get("WANDB_DIR"), "mode": os.environ.get("WANDB_MODE")}
    return wandb.init(
        project=settings.project,
        entity=settings.entity,
        **{k: v for k, v in env.items() if v},
        reinit="create_new",  # several runs open at once: one per seed
        settings=wandb.Settings(silent=True, console="off"),
        **kw,
    )


class WandbLogger:
    """One W&B run per seed of an rlsweep run; called between chunks like
    ``monitor.TensorBoardLogger`` (same keys, same ``env_step`` axis)."""

    def __init__(
        self, settings: WandbSettings, config, seeds: list[int], run_name: str, *, job="train"
    ):
        base = {**config.to_dict(), "rlsweep_run": run_name, "config_hash": config.config_hash()}
        self.seconds = 0.0  # time spent in W&B calls (benchmarks/tracking.py reports it)
        t0 = time.perf_counter()
        self.runs = []
        for s in seeds:
            run = _init(
                settings,
                group=settings.group or run_name,
                name=f"{run_name}/seed_{s}",
                job_type=job,
                config={**base, "seed": s},
            )
            run.define_metric("env_step")
            run.define_metric("*", step_metric="env_step")
            self.runs.append(run)
        self.written = np.zeros(len(seeds), dtype=np.int64)
        self.seconds += time.perf_counter() - t0

    def __call__(self, info) -> None:
        t0 = time.perf_counter()
        for m, run in enumerate(self.runs):
            for e in range(int(self.written[m]), int(info.episodes_done[m])):
                row = {
                    "env_step": int(info.end_steps[m, e]),
                    "charts/episodic_return": float(info.returns[m, e]),
                    "charts/episodic_length": int(info.lengths[m, e]),
                    "charts/episode": e + 1,
                }
                row.update({k: float(v[m, e]) for k, v in info.metrics.items()})
                run.log(row)
            self.written[m] = info.episodes_done[m]
        self.seconds += time.perf_counter() - t0

    def finish(self, summary: dict | None = None, *, failed: bool = False) -> None:
        """Write each seed's summary (``summary``: the run's summary.json) and close."""
        t0 = time.perf_counter()
        per_seed = (summary or {}).get("per_seed", [])
        for m, run in enumerate(self.runs):
            if m < len(per_seed):
                run.summary.update({k: v for k, v in per_seed[m].items() if v is not None})
            if summary is not None:
                run.summary["complete"] = bool(summary.get("complete"))
            run.finish(exit_code=1 if failed else 0)
        self.runs = []
        self.seconds += time.perf_counter() - t0


def log_trial(settings: WandbSettings, study_name: str, number: int, params: dict, attrs: dict):
    """One W&B run for a finished tuning trial: its parameters as config, its regret and
    the other trial attributes as summary."""
    run = _init(
        settings,
        group=settings.group or study_name,
        name=f"{study_name}/trial_{number}",
        job_type="tune",
        config={**params, "trial": number, "study": study_name},
    )
    run.summary.update({k: v for k, v in attrs.items() if v is not None})
    run.finish()


# ------------------------------------------------------------------------------------------
# Reading offline runs back (no W&B needed): W&B's LevelDB-style log of Record protobufs
# ------------------------------------------------------------------------------------------

_BLOCK = 32768
_HEADER = 7  # b":W&B", magic 0xBEE1 (little-endian), version


def _records(path: Path) -> list[bytes]:
    data = path.read_bytes()
    if data[:4] != b":W&B":
        raise ValueError(f"{path} is not a W&B run file")
    out, pending, pos = [], b"", _HEADER
    while pos + 7 <= len(data):
        left = _BLOCK - pos % _BLOCK
        if left < 7:  # a block's tail too short for a header is padding
            pos += left
            continue
        _crc, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        if kind == 0 and length == 0:
            pos += left
            continue
        body = data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind == 1:  # full
            out.append(body)
        elif kind == 2:  # first
            pending = body
        elif kind == 3:  # middle
            pending += body
        elif kind == 4:  # last
            out.append(pending + body)
            pending = b""
    return out


def read_offline_run(folder: str | Path) -> dict[str, Any]:
    """An offline W&B run folder (``wandb/offline-run-*``) as ``{"name", "group",
    "job_type", "config", "history": [row dicts], "summary"}``."""

    from wandb.proto import wandb_internal_pb2 as pb  # as _check (the wandb extra)

    folder = Path(folder)
    files = sorted(folder.glob("run-*.wandb"))
    if not files:
        raise FileNotFoundError(f"no run-*.wandb file in {folder}")
    out: dict[str, Any] = {"config": {}, "history": [], "summary": {}}
    for blob in _records(files[0]):
        r = pb.Record()
        r.ParseFromString(blob)
        kind = r.WhichOneof("record_type")
        if kind == "run":
            out.update(name=r.run.display_name, group=r.run.run_group, job_type=r.run.job_type)
            for item in r.run.config.update:
                out["config"][item.key] = json.loads(item.value_json)
        elif kind == "config":
            for item in r.config.update:
                out["config"][item.key] = json.loads(item.value_json)
        elif kind == "history":
            row = {}
            for item in r.history.item:
                key = item.key or "/".join(item.nested_key)
                row[key] = json.loads(item.value_json)
            out["history"].append(row)
        elif kind == "summary":
            for item in r.summary.update:
                key = item.key or "/".join(item.nested_key)
                out["summary"][key] = json.loads(item.value_json)
    out["config"].pop("_wandb", None)
    return out


__all__ = ["WandbLogger", "WandbSettings", "log_trial", "read_offline_run"]
