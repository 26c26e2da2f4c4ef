"""The seed report's tuned configurations (docs/seed-report.md), addressable by name."""

from __future__ import annotations

import difflib
from importlib import resources
from typing import Any

from rlsweep.config import ConfigError, load_toml

# The report's grid, in the order of its figures: (preset, environment, family).
REPORT_GRID = [
    "cartpole-dqn-mean",
    "cartpole-dqn-max",
    "cartpole-reinforce",
    "cartpole-reinforce-td0",
    "acrobot-dqn-mean",
    "acrobot-dqn-max",
    "acrobot-reinforce",
    "acrobot-reinforce-td0",
]


def preset_names() -> list[str]:
    files = resources.files(__name__).iterdir()
    return sorted(f.name[: -len(".toml")] for f in files if f.name.endswith(".toml"))


def load_preset(name: str) -> dict[str, Any]:
    """The preset's fields as a flat dict (an ``algo`` key included)."""
    names = preset_names()
    if name not in names:
        hint = difflib.get_close_matches(name, names, n=1)
        extra = f"; did you mean {hint[0]!r}?" if hint else f"; known: {', '.join(names)}"
        raise ConfigError(f"unknown preset {name!r}{extra}")
    with resources.as_file(resources.files(__name__) / f"{name}.toml") as path:
        return load_toml(path)


def preset_description(name: str) -> str:
    text = (resources.files(__name__) / f"{name}.toml").read_text()
    first = text.splitlines()[0] if text else ""
    return first.lstrip("# ").strip()
