"""Independent Threefry hashes computed in one call (``rlsweep.engine.cpu.threefry_batch``):
the same bits as the program JAX writes, from fewer hashes."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlsweep import make_config
from rlsweep.engine import population as P
from rlsweep.engine.cpu.threefry import unrolled_threefry
from rlsweep.engine.cpu.threefry_batch import batch_threefry, hash_counts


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
