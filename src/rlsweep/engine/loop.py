"""The chunk loop, one for both engines.

A population trains in chunks; between two chunks the host shows progress, lets a sweep
freeze pruned members, moves members between programs, saves a checkpoint and stops
cleanly when asked. Chunk boundaries never change results. An engine is anything with
the methods of ``Engine``: the fused engine's ``Population`` and ``ShardedPopulation``
(chunks of a number of environment steps, aimed at ``chunk_seconds``) and the host
engine's ``HostPopulation`` (chunks of ``chunk_seconds`` of Python stepping).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from rlsweep.engine.distributed import agree
from rlsweep.progress import ChunkInfo


class Engine(Protocol):
    """What ``run_chunks`` asks of a population."""

    def init(self) -> Any: ...

    def chunk(self, carry, budget, chunk_seconds: float, efficiency) -> tuple[Any, float, bool]:
        """One chunk from ``carry``: the new carry, its training seconds (compilation
        excluded) and whether any member is still training."""

    def active(self, carry) -> bool: ...

    def view(self, carry, elapsed: float) -> ChunkInfo: ...

    def freeze(self, carry, members: Sequence[int]) -> Any: ...

    def rebalance(self, carry, efficiency) -> Any: ...

    def loop_start(self, loop: dict, initial_budget: int | None) -> tuple[Any, Any]:
        """``(budget, efficiency)`` of the first chunk, from a checkpoint's ``loop``."""

    def next_budget(self, budget, seconds: float, chunk_seconds: float) -> Any: ...

    def loop_state(self, budget, efficiency) -> dict:
        """What a checkpoint keeps of the loop beside its clock and chunk count."""

    def finish(self, carry, complete: bool) -> None: ...

    def result(self, carry, elapsed: float, complete: bool, chunks: int): ...


def run_chunks(
    pop: Engine,
    *,
    on_chunk: Callable[[ChunkInfo], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    chunk_seconds: float = 1.0,
    initial_budget: int | None = None,
    carry=None,
    checkpoint: Callable[[Any, dict], None] | None = None,
    checkpoint_every: float = 60.0,
    resume: dict | None = None,
    freeze: Callable[[ChunkInfo], Sequence[int]] | None = None,
):
    """Train ``pop`` until every member has spent its episode budget, or ``should_stop``.

    ``on_chunk(info)`` sees the population after each chunk; ``freeze(info)``, called
    after it with the same view, names members that stop where they are (a pruned
    trial), like a diverged member. ``checkpoint(carry, loop)`` is called between chunks
    every ``checkpoint_every`` seconds and at a stop, with the carry and the loop's
    counters; ``resume`` is such a ``loop`` dict with the restored ``carry`` in it."""
    loop = dict(resume or {})
    if resume is not None:
        carry = loop.pop("carry")
    if carry is None:
        carry = pop.init()
    budget, eff = pop.loop_start(loop, initial_budget)
    elapsed, chunks, complete = float(loop.get("elapsed", 0.0)), int(loop.get("chunks", 0)), False
    last_save = time.perf_counter()
    try:
        while True:
            carry, seconds, active = pop.chunk(carry, budget, chunk_seconds, eff)
            elapsed += seconds
            chunks += 1
            if on_chunk is not None or freeze is not None:
                info = pop.view(carry, elapsed)
                if on_chunk is not None:
                    on_chunk(info)
                stopped = list(freeze(info)) if freeze is not None else []
                if stopped:
                    carry = pop.freeze(carry, stopped)
                    active = pop.active(carry)
            if not active:
                complete = True
                break
            stop = should_stop is not None and should_stop()
            # members move between programs so that no core idles while another has work
            carry = pop.rebalance(carry, eff)
            budget = pop.next_budget(budget, seconds, chunk_seconds)
            due = stop or time.perf_counter() - last_save >= checkpoint_every
            budget, stop, due = agree(budget, stop, due)  # the processes of one population
            if checkpoint is not None and due:  # a stop saves too: the rerun resumes here
                state = {"elapsed": elapsed, "chunks": chunks, **pop.loop_state(budget, eff)}
                checkpoint(carry, state)
                last_save = time.perf_counter()
            if stop:
                break
    finally:
        pop.finish(carry, complete)
    res = pop.result(carry, elapsed, complete, chunks)
    if eff is not None:
        res.extra["efficiency"] = eff.summary()
    return res
