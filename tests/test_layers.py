"""The package's layers point downward only: run storage and the analysis of runs import
nothing that trains or orchestrates, wherever the import sits (function-local imports
included); no module imports another that imports it back; the algorithms import no
engine; the engine reads no environment variable; the general tool imports nothing of
the seed study."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "rlsweep"
ABOVE = ("rlsweep.experiment", "rlsweep.seedreport.report", "rlsweep.seedreport.study",
         "rlsweep.tune", "rlsweep.cli", "rlsweep.engine", "rlsweep.tracking",
         "rlsweep.monitor")  # fmt: skip
LOWER = [
    "storage.py",
    "run_folder.py",
    *sorted(f"analysis/{p.name}" for p in (SRC / "analysis").glob("*.py")),
    "seedreport/claims.py",
    "seedreport/page.py",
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


def _modules() -> dict[str, Path]:
    out = {}
    for path in SRC.rglob("*.py"):
        parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the rlsweep modules it imports anywhere (function-local imports
    included). ``from pkg import sub`` names ``pkg.sub``; a module's own parent packages
    are not edges (importing a submodule has run them already)."""
    mods = _modules()
    graph = {}
    for name, path in mods.items():
        out = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                out |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                subs = {f"{node.module}.{a.name}" for a in node.names} & mods.keys()
                out |= subs | ({node.module} if len(subs) < len(node.names) else set())
        graph[name] = {m for m in out & mods.keys() if m != name and not name.startswith(m + ".")}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles_even_through_function_local_imports():
    assert cycles(import_graph()) == []
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_algorithms_do_not_import_the_engine():
    """The engine builds the step program around an algorithm; an algorithm knows none of
    the engine's strategies."""
    graph = import_graph()
    algos = [m for m in graph if m.startswith("rlsweep.algos")]
    assert len(algos) >= 5
    up = {m: sorted(d for d in graph[m] if d.startswith("rlsweep.engine")) for m in algos}
    assert not any(up.values()), up


def test_the_engine_reads_no_environment_variable():
    """The engine's choices are ``EngineOptions`` values, never the environment."""
    readers = []
    for path in sorted((SRC / "engine").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr in ("environ", "getenv"):
                readers.append(f"{path.relative_to(SRC)}:{node.lineno}")
    assert not readers, readers


def test_the_general_tool_imports_nothing_of_the_seed_study():
    """Train, compare, tune, runs and the engines know no seed study; only the command
    line (its ``report`` and ``study`` subcommands) and the seed study itself import it."""
    graph = import_graph()
    general = [m for m in graph if not m.startswith("rlsweep.seedreport") and m != "rlsweep.cli"]
    assert "rlsweep.tune" in general and "rlsweep.experiment" in general
    up = {m: sorted(d for d in graph[m] if d.startswith("rlsweep.seedreport")) for m in general}
    assert not any(up.values()), {m: d for m, d in up.items() if d}
