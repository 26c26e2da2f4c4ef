"""Every finished run under some folders, as one table (``rlsweep runs``) or as one
long-format table of every episode (``rlsweep.load_runs``), for pandas.

A run folder is one with ``config.toml`` and a complete ``summary.json``; report folders
(``reports/seed/runs/...``), tune folders and plain ``runs/`` folders are all searched,
at any depth. The numbers are the ones ``rlsweep compare`` and the report print:
diverged seeds are left out of every statistic (and counted in ``diverged``).
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from rlsweep.analysis.compare import run_metrics
from rlsweep.config import ConfigError, load_toml
from rlsweep.run_folder import load_run

COLUMNS = (
    "id",
    "algo",
    "variant",
    "env",
    "precision",
    "seeds",
    "diverged",
    "episodes",
    "last100",
    "iqm",
    "regret",
    "steps_per_s",
    "date",
    "path",
)
EPISODE_COLUMNS = ("seed", "episode", "return", "length", "env_step")


def find_runs(dirs: Iterable[str | Path]) -> list[Path]:
    """Finished run folders at or under ``dirs``, sorted by path. A folder that does not
    exist is an error; one that holds no run is not."""
    found: set[Path] = set()
    for d in dirs:
        d = Path(d)
        if not d.is_dir():
            raise ConfigError(f"{str(d)!r} is not a folder")
        for summary in [d / "summary.json", *d.rglob("summary.json")]:
            folder = summary.parent
            if folder in found or not (folder / "config.toml").is_file():
                continue
            try:
                complete = json.loads(summary.read_text()).get("complete")
            except (OSError, json.JSONDecodeError):
                continue  # half-written by a killed process, or not ours
            if complete:
                found.add(folder)
    return sorted(found)


def _date(path: Path, summary: dict) -> str:
    when = summary.get("finished_at")
    if when:
        return str(when)
    mtime = (path / "summary.json").stat().st_mtime  # runs written before finished_at
    return dt.datetime.fromtimestamp(mtime, dt.UTC).isoformat(timespec="seconds")


def run_row(path: str | Path) -> dict[str, Any]:
    """One row of ``rlsweep runs``: the run's identity and its headline numbers."""
    run = load_run(path, params=False)
    m = run_metrics(run, Path(path).name)
    s = run.summary
    program = s.get("program") or {}
    return {
        "id": Path(path).name,
        "algo": run.config.algo,
        "variant": run.config.variant,
        "env": run.config.env,
        "precision": run.config.precision,  # fp32 for runs written before the key existed
        "seeds": len(run.seeds),
        "diverged": len(m.diverged),
        "episodes": run.config.episodes,
        "last100": float(m.final.mean()) if len(m.final) else math.nan,
        "iqm": float(m.iqm),
        "regret": float(m.regret.mean()) if m.regret is not None and len(m.regret) else math.nan,
        "steps_per_s": program.get("env_steps_per_s") or s.get("env_steps_per_s"),
        "date": _date(Path(path), s),
        "path": str(path),
    }


def runs_table(dirs: Iterable[str | Path], sort: str = "path") -> list[dict[str, Any]]:
    """``run_row`` of every finished run under ``dirs``, sorted by column ``sort``."""
    if sort not in COLUMNS:
        raise ConfigError(f"--sort {sort!r}: choose one of {', '.join(COLUMNS)}")
    rows = [run_row(p) for p in find_runs(dirs)]

    def key(r):
        v = r[sort]
        missing = v is None or (isinstance(v, float) and math.isnan(v))
        return (missing, v if not missing else 0)

    return sorted(rows, key=key)


def format_table(rows: list[dict[str, Any]]) -> str:
    """The rows as an aligned text table (``rlsweep runs``)."""
    shown = [c for c in COLUMNS if c != "path"]

    def cell(c, v):
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return "–"
        if c == "steps_per_s":
            return f"{v:,.0f}"
        if c == "regret":
            return f"{v:,.0f}"
        if isinstance(v, float):
            return f"{v:.1f}"
        if c == "date":
            return str(v)[:16].replace("T", " ")
        return str(v)

    head = {"last100": "last-100 mean", "steps_per_s": "steps/s"}
    table = [[head.get(c, c) for c in shown]] + [[cell(c, r[c]) for c in shown] for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(shown))]
    numeric = {"seeds", "diverged", "episodes", "last100", "iqm", "regret", "steps_per_s"}
    lines = []
    for row in table:
        parts = [v.rjust(w) if c in numeric else v.ljust(w) for v, w, c in zip(row, widths, shown)]
        lines.append("  ".join(parts).rstrip())
    return "\n".join(lines)


def load_runs(*dirs: str | Path, numpy: bool = False):
    """Every episode of every seed of every finished run under ``dirs``, in long format:
    one row per (run, seed, episode), with the columns ``run`` (the folder name),
    ``path``, every configuration key (``algo``, ``env``, ``lr``...; empty where a run's
    algorithm has no such key), ``seed``, ``episode``, ``return``, ``length``,
    ``env_step``, each per-episode metric (``losses/td_loss``...) and ``diverged`` (the
    seed diverged: its later episodes are missing).

    Returns a pandas DataFrame (``pip install pandas``), or with ``numpy=True`` a dict of
    equal-length NumPy columns that needs no pandas."""

    paths = find_runs(dirs or (".",))
    columns: dict[str, list] = {}
    n = 0

    def add(name: str, values: list, fill=None):
        col = columns.setdefault(name, [fill] * n)
        col.extend(values)

    for path in paths:
        cfg = load_toml(path / "config.toml")
        summary = json.loads((path / "summary.json").read_text())
        diverged = {p["seed"]: bool(p.get("diverged")) for p in summary.get("per_seed", [])}
        with open(path / "episodes.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        k = len(rows)
        if not k:
            continue
        fields = list(rows[0])
        add("run", [path.name] * k)
        add("path", [str(path)] * k)
        for key, v in cfg.items():
            if key in ("seed", "seeds") or isinstance(v, (list, dict)):
                continue  # the seed is per row; lists (algo_modules) are not columns
            add(key, [v] * k)
        for name in fields:
            conv = int if name in ("seed", "episode", "length", "env_step") else float
            add(name, [conv(r[name]) for r in rows])
        add("diverged", [diverged.get(int(r["seed"]), False) for r in rows])
        n += k
        for col in columns.values():  # keys this run lacks: empty
            col.extend([None] * (n - len(col)))
    if numpy:
        return {k: _as_array(v) for k, v in columns.items()}
    try:
        import pandas as pd  # pandas only for the DataFrame; `rlsweep runs` reads without it
    except ImportError:
        raise ConfigError(
            "load_runs needs pandas (pip install pandas), or pass numpy=True"
        ) from None
    return pd.DataFrame({k: _as_array(v) for k, v in columns.items()})


def _as_array(values: list) -> np.ndarray:
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        if all(isinstance(v, int) for v in present) and len(present) == len(values):
            return np.asarray(values, np.int64)
        return np.asarray([np.nan if v is None else v for v in values], np.float64)
    if present and all(isinstance(v, bool) for v in present) and len(present) == len(values):
        return np.asarray(values, bool)
    return np.asarray(values, object)


__all__ = ["COLUMNS", "find_runs", "format_table", "load_runs", "run_row", "runs_table"]
