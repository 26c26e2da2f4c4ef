"""What the host sees of a population between chunks: plain NumPy, no JAX, so that the
monitor (progress bars, TensorBoard) and the files layer import without the engine."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class ChunkInfo:
    """What the host sees between chunks (NumPy arrays, one row per member)."""

    episodes_done: np.ndarray  # [M]
    total_steps: np.ndarray  # [M]
    returns: np.ndarray  # [M, E] (valid up to episodes_done)
    lengths: np.ndarray
    end_steps: np.ndarray
    metrics: dict[str, np.ndarray]
    diverged: np.ndarray  # [M] bool
    elapsed_s: float  # training wall time so far (compilation excluded)
    cores: int = 1  # cores busy at once, at most (programs side by side, up to the cores)

    def take(self, rows, cores: int = 1) -> ChunkInfo:
        """The rows ``rows`` of every per-member array (members, in that order)."""
        return ChunkInfo(
            self.episodes_done[rows],
            self.total_steps[rows],
            self.returns[rows],
            self.lengths[rows],
            self.end_steps[rows],
            {k: v[rows] for k, v in self.metrics.items()},
            self.diverged[rows],
            self.elapsed_s,
            cores,
        )


def n_members(n: int) -> str:
    """``"1 member"``, ``"5 members"``: a compilation notice's count."""
    return f"{n} member{'s' * (n != 1)}"


# ------------------------------------------------------------------ compilation notices
# The engines announce each compilation they wait for (``compiling``); a progress bar
# listens (``listen``) and shows it with its seconds, so that a terminal is never silent
# while XLA works. A compilation made in the background, while training goes on, is not
# announced.
_listeners: list = []
_lock = threading.Lock()


def listen(fn) -> Callable[[], None]:
    """Call ``fn(what, started)`` when a compilation starts (``started`` its
    ``time.perf_counter``) and ``fn(None, None)`` when none is left running. Returns the
    function that stops listening."""
    with _lock:
        _listeners.append(fn)

    def stop() -> None:
        with _lock:
            if fn in _listeners:
                _listeners.remove(fn)

    return stop


_running: list[tuple[str, float]] = []


@contextlib.contextmanager
def compiling(what: str):
    """Around a compilation the run waits for: ``what`` names it ("the dqn program (3
    members)"). Compilations in threads side by side overlap; listeners hear of the
    first start and of the last end."""
    with _lock:
        _running.append(entry := (what, time.perf_counter()))
        first = len(_running) == 1
        fns = list(_listeners)
    if first:
        for fn in fns:
            fn(what, entry[1])
    try:
        yield
    finally:
        with _lock:
            _running.remove(entry)
            last = not _running
            fns = list(_listeners)
        if last:
            for fn in fns:
                fn(None, None)
