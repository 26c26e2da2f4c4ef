"""The package's layers point downward only (issue 14): run storage and the analysis of
runs import nothing that trains or orchestrates, wherever the import sits (function-local
imports included)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "rlsweep"
ABOVE = ("rlsweep.experiment", "rlsweep.report", "rlsweep.study", "rlsweep.tune",
         "rlsweep.cli", "rlsweep.engine", "rlsweep.tracking", "rlsweep.monitor")  # fmt: skip
LOWER = [
    "storage.py",
    "run_folder.py",
    *sorted(f"analysis/{p.name}" for p in (SRC / "analysis").glob("*.py")),
]


def imported(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


@pytest.mark.parametrize("name", LOWER)
def test_storage_and_analysis_import_nothing_that_trains(name):
    path = SRC / name
    names = imported(path)
    up = sorted(n for n in names if any(n == a or n.startswith(a + ".") for a in ABOVE))
    assert not up, f"{path.relative_to(SRC)} imports {up}"


def test_the_check_sees_an_upward_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from rlsweep.experiment import train_together\n")
    assert "rlsweep.experiment" in imported(bad)
