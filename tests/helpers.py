"""What several test files need: the leaves of a pytree as arrays, the command line as a
subprocess (``cli``, ``run_cli``), a wait for the chunk programs compiling in the
background (``finish_compiles_ahead``), and the PostgreSQL server the sweep tests share (pytest's default import
mode puts this folder on ``sys.path``: ``from helpers import ...``)."""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import numpy as np

POSTGRES = os.environ.get(
    "RLSWEEP_TEST_POSTGRES", "postgresql://postgres:rlsweep@127.0.0.1:5432/rlsweep_test"
)


def leaves(tree) -> list[np.ndarray]:
    """Every leaf of ``tree`` as a NumPy array, in JAX's order."""
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def finish_compiles_ahead() -> None:
    """Wait for every chunk program compiling beside an earlier test's init
    (``engine.population._AHEAD``), so that nothing lowers or compiles in the background
    while a test looks at the process's lowering rules or compile cache."""
    from rlsweep.engine import population

    for ahead in list(population._AHEAD.values()):
        ahead.result()


def cli(*args: str) -> list[str]:
    """``rlsweep ARGS`` as a subprocess command, with this interpreter."""
    return [sys.executable, "-m", "rlsweep.cli", *args]


def run_cli(cwd, *args: str) -> subprocess.CompletedProcess:
    """``rlsweep ARGS`` run in a fresh process from folder ``cwd`` (so a module there
    imports as the ``rlsweep`` command finds it), its output captured; a non-empty
    ``PYTHONPATH`` (a checkout other than the installed one) is passed on, an empty one
    dropped."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if os.environ.get("PYTHONPATH"):
        env["PYTHONPATH"] = os.environ["PYTHONPATH"]
    return subprocess.run(cli(*args), cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def postgres_unreachable() -> str | None:
    """None where ``POSTGRES`` accepts a connection, else why not (a skip reason)."""
    try:
        import sqlalchemy

        sqlalchemy.create_engine(POSTGRES).connect().close()
        return None
    except Exception as e:  # noqa: BLE001  (any failure means: skip)
        return f"PostgreSQL not reachable at {POSTGRES} ({type(e).__name__}); .ci/run starts one"
