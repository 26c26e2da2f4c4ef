"""How the engine's programs are lowered to XLA on a CPU: one choice that differs from JAX's.

JAX lowers the Threefry hash behind every ``jax.random`` call (``fold_in``, ``split``,
``uniform``, ``randint``) to a rolled five-iteration ``while`` loop on a CPU, where every
other backend gets the same twenty rounds written out. The rolled loop compiles a little
faster, but XLA's CPU runtime pays for each iteration: a condition and a handful of tiny
operations, each dispatched on its own. A DQN member draws from about seven Threefry
calls per environment step (its step keys, epsilon-greedy, the minibatch indices), so
with 3 members in a program the loops were about 900 of the 2,000 operations the
runtime dispatched per step. Lowered unrolled, as on a GPU, the steps run faster and
compile no slower (docs/scaling.md, "Why the CPU code looks the way it does").

The values are the same, bit for bit: the same rounds in the same order (tested against
JAX's own lowering). The choice is scoped: ``unrolled_threefry()`` swaps JAX's CPU rule
for its generic one only while a program of the engine is being lowered, and puts it
back after, so code around rlsweep in the same process lowers as JAX chose. If a JAX
version moves the internals this relies on, the engine falls back to JAX's lowering
(slower, same values). ``EngineOptions(unrolled_threefry=False)`` keeps JAX's lowering.

Unrolled, each hash is a kernel of about 450 operations that XLA compiles on its own, so
a program that draws many (an init: one per weight and bias) also has its independent
hashes computed in one call (``batched_on_cpu``, ``cpu.threefry_batch``).
"""

from __future__ import annotations

import contextlib
import threading

import jax

from rlsweep.engine.options import current

_lock = threading.Lock()
_depth = 0  # programs being lowered right now (the shards lower side by side)
_saved = None  # JAX's CPU rule while ours is in place


def _threefry_cpu_rule():
    """(table, primitive, generic rule entry), or None if JAX's internals moved."""
    try:
        from jax._src.interpreters import mlir  # JAX's private lowering table: no public API sets a
        from jax._src.random import (
            threefry2x32 as tf,
        )  # primitive's CPU rule (a moved internal gives None)

        entry = mlir.LoweringRuleEntry(tf._threefry2x32_lowering_rule, False)
        return mlir._platform_specific_lowerings["cpu"], tf.threefry2x32_p, entry
    except (ImportError, AttributeError, KeyError, TypeError):
        return None


def available() -> bool:
    """Whether ``unrolled_threefry`` will change anything in this process."""
    return current().unrolled_threefry and _threefry_cpu_rule() is not None


def batched_on_cpu(fn):
    """``fn`` with its independent Threefry hashes computed together
    (``threefry_batch.batch_threefry``) where they are lowered unrolled: on a CPU, unless
    ``EngineOptions(unrolled_threefry=False)``. The same values; fewer kernels to compile
    (docs/benchmarks.md, "Compilation")."""
    if jax.default_backend() != "cpu" or not available():
        return fn
    from rlsweep.engine.cpu.threefry_batch import batch_threefry

    return batch_threefry(fn)


@contextlib.contextmanager
def unrolled_threefry():
    """Lower Threefry unrolled on the CPU inside this block (see the module docstring)."""
    global _depth, _saved
    found = _threefry_cpu_rule() if available() else None
    if found is None:
        yield
        return
    table, prim, entry = found
    with _lock:
        if _depth == 0:
            _saved = table.get(prim)
            table[prim] = entry
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                if _saved is None:
                    table.pop(prim, None)
                else:
                    table[prim] = _saved
                _saved = None
