"""How the engine lays a population out where more than one layout computes the same thing.

The defaults are what the engine measured fastest on each backend (docs/scaling.md, "Why
the CPU code looks the way it does"); benchmarks and tests set other values to compare
the layouts side by side or to check that they agree::

    from rlsweep.engine.options import EngineOptions, engine_options

    with engine_options(EngineOptions(unroll=False)):   # the vmapped programs, as on a GPU
        ...

The options are process-wide while the block runs (shards compile in threads of their
own, which must see them), and they are part of every compiled program's cache key, so a
program compiled under one value is never reused under another.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading


@dataclasses.dataclass(frozen=True)
class EngineOptions:
    """``unroll``: write the members of a program out one by one (True) or vmap them
    (False); None: on a CPU up to ``cpu.UNROLL_MAX`` members, never elsewhere.
    ``shards``: programs a population runs as on a CPU, each from a thread of its own;
    None: one per member.
    ``unrolled_threefry``: lower Threefry unrolled on a CPU, as on a GPU (the same values,
    ``engine.cpu.threefry``); False keeps JAX's rolled loop.
    ``devices``: local devices a vmapped program's members are sharded over (a 1-D mesh
    over the member axis, ``population.member_devices``); None: every local accelerator,
    and on a CPU one (its shards in threads are the CPU's way to use its cores).

    Two more exist as the reference the tests hold the engine to, bit for bit:
    ``skip_idle`` False computes every written-out member's update every step and masks
    it (a member with none due otherwise computes none); ``repack`` False keeps every
    member in its first slot (otherwise shards rebalance, and vmapped programs shrink, as
    members finish)."""

    unroll: bool | None = None
    shards: int | None = None
    unrolled_threefry: bool = True
    skip_idle: bool = True
    repack: bool = True
    devices: int | None = None

    def __post_init__(self):
        for name in ("shards", "devices"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"EngineOptions.{name} must be a positive integer, got {value!r}")


_lock = threading.Lock()
_current = EngineOptions()


def current() -> EngineOptions:
    """The options in force."""
    return _current


@contextlib.contextmanager
def engine_options(options: EngineOptions):
    """Train with ``options`` inside this block; the previous options come back after."""
    global _current
    if not isinstance(options, EngineOptions):
        raise TypeError(f"engine_options takes an EngineOptions, got {type(options).__name__}")
    with _lock:
        saved, _current = _current, options
    try:
        yield options
    finally:
        with _lock:
            _current = saved
