"""Fewer Threefry hashes in a program: the independent ones computed in one call.

Every ``jax.random`` call (``split``, ``fold_in``, ``uniform``, ``randint``, a network's
initialiser) lowers to its own Threefry hash, and unrolled (``cpu.threefry``) XLA
compiles each hash as a kernel of about 450 operations of its own: about a tenth of a
second of a CPU's compile each. An init draws one per weight and bias, 24 to 36 for the
built-in algorithms, none of them depending on another. Threefry is elementwise over its
four inputs (two key words, two counter words), so hashes that do not depend on one
another can be computed by one call over their inputs laid end to end, and sliced apart
after: the same bits, one kernel.

``batch_threefry(fn)`` traces ``fn`` and rewrites its program so:

1. the key operations (``random_split``, ``random_fold_in``, ``random_bits`` on key arrays,
   ``random_wrap``/``random_unwrap``) are expanded into the hashes JAX's own lowering
   emits for them (``jax._src.random.prng``'s lowering rules: the same functions of the
   same key data), nested jitted functions are inlined (XLA inlines them too);
2. the operations are ordered so that every hash waits until no other operation can run,
   and the hashes then ready run as one call (a list schedule: as few calls as the chains
   of hashes are long), behind a branch that is always taken, so that XLA computes it
   once rather than fusing a copy of it into every slice's consumer. Loops and branches
   (``while``, ``cond``, ``scan``) are rewritten inside, each body on its own.
3. inside the call, the hashes that draw from one key with the row-major counters
   (every ``random_bits`` and ``random_split``) get their counters and keys generated from
   one iota, instead of laid end to end from arrays the program would compute first (a
   small kernel each); the call returns both of the hash's output words as one array,
   hashing its inputs twice, so that XLA compiles one kernel for it, not one per word
   with every round written out in each (the kernel counts and compile times:
   docs/benchmarks.md, "Compilation").

The program computes the same values, bit for bit (integer operations, reordered only
where nothing depends on the order; tested for every built-in algorithm's init and for
loops, branches, nested calls and typed keys). The engine rewrites its inits
(``threefry.batched_on_cpu``) and, in a chunk program written out member by member, each
member's ``learn`` (``StepProgram.unrolled_step``): there DQN's minibatch draw
(``randint``: a key split, then two draws) is otherwise fused by XLA into one kernel that
computes all three hashes per index, the program's slowest kernel to compile. Not the
rest of a step: its other hashes hang on one another or sit in different branches, and
the whole step rewritten compiled no faster. Where JAX's modules this relies on are
missing, ``batch_threefry`` returns ``fn`` unchanged. The compile times are in
docs/benchmarks.md, "Compilation".
"""

from __future__ import annotations

import functools
import heapq
import math

import jax
import jax.numpy as jnp
import numpy as np

try:  # JAX's private tracing machinery: a moved module turns the rewrite off
    from jax._src import core
    from jax._src import linear_util as lu
    from jax._src.api_util import debug_info as _debug_info
    from jax._src.interpreters import partial_eval as pe
    from jax._src.random import prng
    from jax._src.random.threefry2x32 import threefry2x32_p

    _AVAILABLE = True
except ImportError:  # pragma: no cover  (another JAX version)
    _AVAILABLE = False

_KEY_OPS = ("random_split", "random_fold_in", "random_bits")
_LOOPS = ("while", "cond", "scan")


def batch_threefry(fn):
    """``fn`` with its independent Threefry hashes computed together (module docstring);
    ``fn`` itself where JAX's internals are not as this module expects."""
    if not _AVAILABLE:
        return fn

    @functools.wraps(fn)
    def wrapped(*args):
        flat, tree = jax.tree.flatten(args)
        closed, out_shape = jax.make_jaxpr(lambda *xs: fn(*tree.unflatten(xs)),
                                           return_shape=True)(*flat)  # fmt: skip
        out = _scheduled(_flattened(closed), flat)
        return jax.tree.unflatten(jax.tree.structure(out_shape), out)

    return wrapped


def hash_counts(fn, *args) -> tuple[int, int]:
    """``(key operations and hashes in fn's program as JAX writes it, hashes once
    batched)``, counted in every nested jaxpr (tests and benchmarks/init_hashes.py)."""
    closed = jax.make_jaxpr(fn)(*args)
    final = _rewrite(closed)
    return _count(closed.jaxpr, _KEY_OPS + ("threefry2x32",)), _count(
        final.jaxpr, ("threefry2x32",)
    )


def equations(jaxpr):
    """Every equation of ``jaxpr`` and of every jaxpr nested in it (loop and branch
    bodies, nested calls)."""
    for e in jaxpr.eqns:
        yield e
        for p in e.params.values():
            for q in p if isinstance(p, tuple) else (p,):
                if isinstance(q, core.ClosedJaxpr):
                    yield from equations(q.jaxpr)


def _count(jaxpr, names) -> int:
    """Equations named ``names`` in ``jaxpr`` and every jaxpr nested in it."""
    return sum(e.primitive.name in names for e in equations(jaxpr))


class _Raw:
    """A key array held as its key data (``uint32[..., 2]`` for Threefry), so that the key
    operations on it expand into hashes; ``impl``: its PRNG implementation."""

    __slots__ = ("data", "impl")

    def __init__(self, data, impl):
        self.data, self.impl = data, impl


def _key(x):
    """A value as the program's own operations take it: key data wrapped back."""
    return prng.random_wrap(x.data, impl=x.impl) if isinstance(x, _Raw) else x


def _data(x):
    """Key data (``_Raw``) of a key array or of a ``_Raw``."""
    if isinstance(x, _Raw):
        return x
    return _Raw(prng.random_unwrap(x), x.dtype._impl)


def _trace(f, avals) -> core.ClosedJaxpr:
    """``f`` traced over ``avals`` (exact, weak types included) to a closed jaxpr."""
    dbg = _debug_info("batch_threefry", f, tuple(avals), {})
    jaxpr, _, consts = pe.trace_to_jaxpr_dynamic(lu.wrap_init(f, debug_info=dbg), avals)
    return core.ClosedJaxpr(jaxpr, consts)


def _rewrite(closed: core.ClosedJaxpr) -> core.ClosedJaxpr:
    """A loop's or branch's body rewritten whole (steps 1 and 2), its signature kept."""
    avals = [v.aval for v in closed.jaxpr.invars]
    flat = _flattened(closed)
    return _trace(lambda *xs: _scheduled(flat, xs), avals)


def _flattened(closed: core.ClosedJaxpr) -> core.ClosedJaxpr:
    """Step 1: key operations expanded, jitted calls inlined, bodies rewritten."""
    avals = [v.aval for v in closed.jaxpr.invars]
    # key arrays leave it wrapped (a loop may carry typed keys)
    return _trace(lambda *xs: [_key(x) for x in _expand(closed.jaxpr, closed.consts, xs)], avals)


def _bound(jaxpr, consts, args):
    """``(env, read)``: ``jaxpr``'s constants and inputs bound to values, and the reader of
    a variable's value (a literal's own) for an evaluation of its equations."""
    env: dict = dict(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))

    def read(v):
        return v.val if isinstance(v, core.Literal) else env[v]

    return env, read


def _expand(jaxpr, consts, args) -> list:
    env, read = _bound(jaxpr, consts, args)
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        with eqn.ctx.manager:
            outs = _expand_one(eqn, ins)
        for v, x in zip(eqn.outvars, outs):
            if not isinstance(v, core.DropVar):
                env[v] = x
    return [read(v) for v in jaxpr.outvars]


def _expand_one(eqn, ins) -> list:
    """One equation of step 1: its outputs (key arrays as ``_Raw`` where expanded)."""
    name, params = eqn.primitive.name, eqn.params
    if name == "jit":
        return _expand(params["jaxpr"].jaxpr, params["jaxpr"].consts, ins)
    if name == "random_wrap":
        return [_Raw(ins[0], params["impl"])]
    if name == "random_unwrap":
        return [_data(ins[0]).data]
    if name in _KEY_OPS:
        return [_key_op(eqn, ins)]
    if name in _LOOPS:
        params = _rewritten_params(name, params)
    outs = eqn.primitive.bind(*map(_key, ins), **eqn.primitive.get_bind_params(params))
    return outs if eqn.primitive.multiple_results else [outs]


def _key_op(eqn, ins):
    """A key operation on key data, as JAX's lowering rule computes it
    (``prng.random_split_lowering`` and its siblings), its nested calls inlined."""
    name, params = eqn.primitive.name, eqn.params
    keys = _data(ins[0])
    impl = keys.impl
    ndim = keys.data.ndim - len(impl.key_shape)
    if name == "random_split":
        shape = params["shape"]
        f = prng.iterated_vmap_unary(ndim, lambda k: impl.split(k, shape))
        args = [keys.data]
    elif name == "random_fold_in":
        msgs = ins[1]
        f = prng.iterated_vmap_binary_bcast(eqn.invars[0].aval.shape, np.shape(msgs),
                                            impl.fold_in)  # fmt: skip
        args = [keys.data, msgs]
    else:
        width, shape = params["bit_width"], params["shape"]
        f = prng.iterated_vmap_unary(ndim, lambda k: impl.random_bits(k, width, shape))
        args = [keys.data]
    avals = [jax.typeof(keys.data), *(v.aval for v in eqn.invars[1:])]
    expansion = _trace(lambda *xs: [f(*xs)], avals)
    (out,) = _expand(expansion.jaxpr, expansion.consts, args)
    return out if name == "random_bits" else _Raw(out, impl)


def _rewritten_params(name: str, params: dict) -> dict:
    if name == "while":
        return dict(params, cond_jaxpr=_rewrite(params["cond_jaxpr"]),
                    body_jaxpr=_rewrite(params["body_jaxpr"]))  # fmt: skip
    if name == "cond":
        return dict(params, branches=tuple(_rewrite(b) for b in params["branches"]))
    return dict(params, jaxpr=_rewrite(params["jaxpr"]))


def _scheduled(closed: core.ClosedJaxpr, args) -> list:
    """Step 2: ``closed`` (flattened) evaluated with its ready hashes run together."""
    jaxpr = closed.jaxpr
    eqns = jaxpr.eqns
    made = {v: i for i, e in enumerate(eqns) for v in e.outvars}
    users: list[list[int]] = [[] for _ in eqns]
    waiting = [0] * len(eqns)
    last_effect = None
    for i, e in enumerate(eqns):
        deps = {made[v] for v in e.invars if not isinstance(v, core.Literal) and v in made}
        if e.effects:  # effects keep their order
            if last_effect is not None:
                deps.add(last_effect)
            last_effect = i
        waiting[i] = len(deps)
        for d in deps:
            users[d].append(i)
    env, read = _bound(jaxpr, closed.consts, args)
    counters = {v: (w, e.params["shape"]) for e in eqns if e.primitive.name == "iota_2x32_shape"
                for w, v in enumerate(e.outvars)}  # fmt: skip
    ready: list[int] = []
    hashes: list[int] = []

    def release(i):
        for j in users[i]:
            waiting[j] -= 1
            if waiting[j] == 0:
                if eqns[j].primitive is threefry2x32_p:
                    hashes.append(j)
                else:
                    heapq.heappush(ready, j)

    for i in range(len(eqns)):
        if waiting[i] == 0:
            (hashes.append if eqns[i].primitive is threefry2x32_p else ready.append)(i)
    heapq.heapify(ready)
    while ready or hashes:
        if ready:
            i = heapq.heappop(ready)
            e = eqns[i]
            with e.ctx.manager:
                outs = e.primitive.bind(
                    *[read(v) for v in e.invars], **e.primitive.get_bind_params(e.params)
                )
            if not e.primitive.multiple_results:
                outs = [outs]
            for v, x in zip(e.outvars, outs):
                env[v] = x
            release(i)
        else:
            group, hashes[:] = sorted(hashes), []
            for i, outs in zip(group, _hash_together([eqns[i] for i in group], read, counters)):
                for v, x in zip(eqns[i].outvars, outs):
                    env[v] = x
                release(i)
    return [read(v) for v in jaxpr.outvars]


def _counted(e, counters) -> bool:
    """Whether hash ``e`` draws from one key (two scalar words) with the counters
    ``iota_2x32_shape`` of its own shape: the row-major index of each element, as every
    ``random_bits`` and ``random_split`` draws. Such a hash's inputs are generated inside
    the batched call (``_hash_together``) instead of laid end to end outside it."""
    k1, k2, hi, lo = e.invars
    shape = e.outvars[0].aval.shape
    return (
        all(isinstance(v, core.Var) for v in e.invars)
        and k1.aval.shape == () == k2.aval.shape
        and counters.get(hi) == (0, shape)
        and counters.get(lo) == (1, shape)
        and 0 < math.prod(shape) < 2**32
    )


_SEGMENTS = 32  # counted hashes per generated run of counters (a select chain each)


def _generated(keys, sizes):
    """The four input words of counted hashes laid end to end, from one iota: element
    ``p`` of hash ``j`` (starting at ``off_j``) has key ``keys[2 j : 2 j + 2]`` and counter
    ``(0, p - off_j)``, the row-major index ``iota_2x32_shape`` gives it. Elementwise, so
    XLA computes it inside the hash's own kernel."""
    words: list[list] = [[], [], [], []]
    for c in range(0, len(sizes), _SEGMENTS):
        ns = sizes[c : c + _SEGMENTS]
        p = jax.lax.iota(jnp.uint32, sum(ns))
        k1, k2, lo = (
            jnp.broadcast_to(keys[2 * c], p.shape),
            jnp.broadcast_to(keys[2 * c + 1], p.shape),
            p,
        )
        off = 0
        for j, n_prev in enumerate(ns[:-1], c + 1):
            off += n_prev
            inside = p >= np.uint32(off)
            k1, k2 = jnp.where(inside, keys[2 * j], k1), jnp.where(inside, keys[2 * j + 1], k2)
            lo = jnp.where(inside, p - np.uint32(off), lo)
        for w, x in zip(words, (k1, k2, jnp.zeros_like(p), lo)):
            w.append(x)
    return [jnp.concatenate(w) if len(w) > 1 else w[0] for w in words]


def _hash_together(group, read, counters) -> list:
    """The hashes of ``group`` (threefry2x32 equations) in one call, their outputs sliced
    apart. The counted ones (``_counted``) come first, their inputs generated inside the
    call (``_generated``); the others' four inputs are broadcast to their shapes and laid
    end to end after them."""
    if len(group) == 1:
        return [threefry2x32_p.bind(*[read(v) for v in group[0].invars])]
    flags = [_counted(e, counters) for e in group]
    counted = [e for e, f in zip(group, flags) if f]
    rest = [e for e, f in zip(group, flags) if not f]
    shape_of = {id(e): e.outvars[0].aval.shape for e in group}
    # the counted hashes' keys as one table, ``[k1, k2]`` per hash: one small kernel
    keys = jnp.stack([read(v) for e in counted for v in e.invars[:2]]) if counted else None
    sizes = [math.prod(shape_of[id(e)]) for e in counted]
    laid = [
        jnp.concatenate([jnp.ravel(jnp.broadcast_to(read(e.invars[w]), shape_of[id(e)]))
                         for e in rest])  # fmt: skip
        for w in range(4)
    ] if rest else []  # fmt: skip

    total = sum(math.prod(s) for s in shape_of.values())

    def hashed(keys, laid):
        words = _generated(keys, sizes) if keys is not None else []
        if laid:
            words = [jnp.concatenate([g, x]) for g, x in zip(words, laid)] if words else laid
        # Both output words as one array, the hash run twice over its inputs: the first
        # copy keeps the first word, the second the second. One result is one kernel; two
        # results are two, each with every round of the hash written out.
        y1, y2 = threefry2x32_p.bind(*[jnp.concatenate([w, w]) for w in words])
        return jnp.where(jax.lax.iota(jnp.uint32, 2 * total) >= np.uint32(total), y2, y1)

    def unused(keys, laid):
        return jnp.zeros(2 * total, jnp.uint32)

    # Behind a branch, so that the hash is computed once, as the branch's result: left to
    # XLA, the hash (cheap elementwise operations) is fused into the consumer of every
    # slice, one copy each. The predicate, ``(k | 1) != 0``, holds for every ``k``.
    first = keys[0] if keys is not None else laid[0][0]
    both = jax.lax.cond((first | np.uint32(1)) != 0, hashed, unused, keys, laid)
    outs, start = {}, 0
    for e in counted + rest:
        s = shape_of[id(e)]
        n = math.prod(s)
        outs[id(e)] = [both[a : a + n].reshape(s) for a in (start, total + start)]
        start += n
    return [outs[id(e)] for e in group]
