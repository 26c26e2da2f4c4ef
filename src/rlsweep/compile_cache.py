"""JAX's persistent compilation cache for rlsweep's programs.

A fused program takes seconds to tens of seconds to compile on a 2-core CPU
(docs/benchmarks.md, "Compilation"), and the same program is
compiled again by every process that trains it: a rerun, a resumed run, a study's
throughput probe and then its training, each worker of a sweep, each test process. JAX
can keep compiled executables on disk, keyed by the lowered program, the compile options,
the backend and the JAX version; a hit loads in a few seconds. Results are unchanged: the
executable is the one XLA produced for that very program (tested:
``test_compile_cache.py``).

- Default folder: ``$XDG_CACHE_HOME/rlsweep/xla`` (``~/.cache/rlsweep/xla``), at most
  ``MAX_BYTES`` (least recently used entries are evicted; the ``filelock`` package guards
  it against concurrent workers). Only compilations over a second are kept.
- ``RLSWEEP_COMPILE_CACHE=DIR`` moves it; ``RLSWEEP_COMPILE_CACHE=0`` turns it off.
- A ``jax_compilation_cache_dir`` the user set before training is left alone.
- Nothing turns it on at import: ``enable()`` is called by ``experiment.train_together``,
  through which every command and API call trains.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

MAX_BYTES = 2 * 1024**3
_OFF = {"0", "off", "false", "no", "none"}


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "rlsweep" / "xla"


def enable() -> str | None:
    """Turn the cache on (see the module docstring); returns its folder, or None if off."""
    setting = os.environ.get("RLSWEEP_COMPILE_CACHE", "").strip()
    if setting.lower() in _OFF:
        return None
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current  # the user's own choice
    path = Path(setting) if setting else default_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home: compile every time, as without the cache
    if not os.access(path, os.W_OK):
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    try:
        import filelock  # noqa: F401  (JAX needs it to bound the cache)

        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    except ImportError:
        pass
    return str(path)
