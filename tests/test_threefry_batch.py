"""Independent Threefry hashes computed in one call (``rlsweep.engine.cpu.threefry_batch``):
the same bits as the program JAX writes, from fewer hashes."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src.interpreters import partial_eval as pe

from rlsweep import make_config
from rlsweep.engine import population as P
from rlsweep.engine.cpu import threefry_batch as tb
from rlsweep.engine.cpu.threefry import unrolled_threefry
from rlsweep.engine.cpu.threefry_batch import batch_threefry, equations, hash_counts


def _same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


CONFIGS = {
    "dqn": dict(hidden_dim=16, batch_size=8),
    "reinforce": dict(baseline="td0", hidden_dim=16),
    "ppo": dict(hidden_dim=16),
    "sac": dict(env="Pendulum-v1", hidden_dim=16, batch_size=8),
}


@pytest.mark.parametrize("algo", sorted(CONFIGS))
def test_an_init_draws_the_same_bits_from_fewer_hashes(algo):
    kw = dict(CONFIGS[algo])
    cfg = make_config(algo, env=kw.pop("env", "CartPole-v1"), episodes=7, eval_episodes=0, **kw)
    pop = P.Population([cfg] * 2, [3, 4])
    init = functools.partial(P.init_members, pop.program.init)
    with unrolled_threefry():
        plain = jax.jit(init)(pop.keys, pop.hp)
        batched = jax.jit(batch_threefry(init))(pop.keys, pop.hp)
    _same(plain, batched)
    ops, hashes = hash_counts(init, pop.keys, pop.hp)
    assert ops >= 6 and hashes <= ops // 2, (ops, hashes)


def test_loops_branches_nested_calls_and_typed_keys_keep_their_bits():
    def fn(raw, typed, x):
        k = jax.random.split(raw, 3)

        @jax.jit
        def nested(key):
            return jax.random.normal(key, (5,)) + jax.random.uniform(jax.random.fold_in(key, 7))

        a = nested(k[0]) + jax.random.uniform(k[1], (5,))

        def body(i, c):
            key, acc = c
            key, sub = jax.random.split(key)
            draw = jax.lax.cond(
                acc.sum() > 0,
                lambda s: jax.random.normal(s, (5,)),
                lambda s: jax.random.uniform(s, (5,)) + jax.random.bernoulli(s, 0.3, (5,)),
                sub,
            )
            return key, acc + draw

        _, b = jax.lax.fori_loop(0, 4, body, (k[2], x))
        keys = jax.random.split(typed, 4)  # typed keys, batched: vmapped draws
        c = jax.vmap(lambda kk: jax.random.randint(kk, (3,), 0, 100))(keys)
        d = jax.random.uniform(jnp.stack([keys[0], keys[2]])[1], (2,))  # keys through a stack
        e = jax.lax.scan(lambda kk, _: (jax.random.split(kk)[0], jax.random.uniform(kk)), raw,
                         None, length=3)[1]  # fmt: skip
        f = jax.lax.fori_loop(0, 2, lambda i, kk: jax.random.fold_in(kk, i), typed)  # typed carry
        f = jax.random.uniform(f, (2,))
        msgs = jax.vmap(jax.random.fold_in, (None, 0))(raw, jnp.arange(3, dtype=jnp.uint32))
        return a, b, c, d, e, f, msgs

    args = (jax.random.PRNGKey(11), jax.random.key(5), jnp.linspace(-1.0, 1.0, 5))
    with unrolled_threefry():
        _same(jax.jit(fn)(*args), jax.jit(batch_threefry(fn))(*args))
    _same(jax.jit(fn)(*args), jax.jit(batch_threefry(fn))(*args))  # JAX's rolled lowering
    ops, hashes = hash_counts(fn, *args)
    assert hashes < ops, (ops, hashes)


def _live(jaxpr):
    """``jaxpr``'s equations that its outputs depend on (dead code dropped, as XLA drops it)."""
    return pe.dce_jaxpr(jaxpr, [True] * len(jaxpr.outvars))[0].eqns


def test_draws_from_one_key_are_hashed_on_counters_made_in_the_call():
    """The hashes of ``random_bits`` and ``split`` (one key, the row-major counters of
    ``iota_2x32_shape``) get their counters and keys generated inside the batched call, so
    that laying them out costs the program no kernels: no ``iota_2x32_shape`` is left
    outside it. The same bits, also where a call holds more such hashes than one generated
    run of counters (``_SEGMENTS``) and beside a hash of other counters (``fold_in``), and
    one hash per call, whose one result carries both of the hash's output words."""
    assert tb._SEGMENTS < 40

    def fn(key):
        keys = jax.random.split(key, 40)
        draws = [jax.random.uniform(k, (i % 5 + 1, 3)) for i, k in enumerate(keys)]
        return draws, jax.random.fold_in(key, 3), jax.random.split(keys[0], (2, 3))

    args = (jax.random.PRNGKey(2),)
    with unrolled_threefry():
        _same(jax.jit(fn)(*args), jax.jit(batch_threefry(fn))(*args))
    plain = jax.make_jaxpr(fn)(*args).jaxpr
    jaxpr = jax.make_jaxpr(batch_threefry(fn))(*args).jaxpr
    assert not [e for e in _live(jaxpr) if e.primitive.name == "iota_2x32_shape"]
    calls = [e for e in _live(jaxpr) if e.primitive.name == "cond"]
    assert len(calls) == 2  # the first split beside the fold_in; then the 41 draws of keys
    for c in calls:
        (result,) = c.outvars  # both output words in one array
        hashes = [e for e in equations(c.params["branches"][1].jaxpr)
                  if e.primitive.name == "threefry2x32"]  # fmt: skip
        assert len(hashes) == 1 and hashes[0].outvars[0].aval.shape == result.aval.shape
    draws = [e for e in equations(plain) if e.primitive.name in ("random_bits", "random_split")]
    assert len(draws) == 42  # in JAX's program, a hash of its own for each of the 42
