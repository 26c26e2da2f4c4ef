"""What several test files need: the leaves of a pytree as arrays, the command line as a
subprocess, and the PostgreSQL server the sweep tests share (pytest's default import
mode puts this folder on ``sys.path``: ``from helpers import ...``)."""

from __future__ import annotations

import os
import sys

import jax
import numpy as np

POSTGRES = os.environ.get(
    "RLSWEEP_TEST_POSTGRES", "postgresql://postgres:rlsweep@127.0.0.1:5432/rlsweep_test"
)


def leaves(tree) -> list[np.ndarray]:
    """Every leaf of ``tree`` as a NumPy array, in JAX's order."""
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def cli(*args: str) -> list[str]:
    """``rlsweep ARGS`` as a subprocess command, with this interpreter."""
    return [sys.executable, "-m", "rlsweep.cli", *args]


def postgres_unreachable() -> str | None:
    """None where ``POSTGRES`` accepts a connection, else why not (a skip reason)."""
    try:
        import sqlalchemy

        sqlalchemy.create_engine(POSTGRES).connect().close()
        return None
    except Exception as e:  # noqa: BLE001  (any failure means: skip)
        return f"PostgreSQL not reachable at {POSTGRES} ({type(e).__name__}); .ci/run starts one"
