"""The hand-written Adam step (``rlsweep.algos.common.adam_step``) against optax, and its
finite-gradient guard (``adam_step_if_finite``)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from rlsweep.algos.common import ADAM, adam_step, adam_step_if_finite


def _tree(key):
    k1, k2 = jax.random.split(key)
    return {"w": jax.random.normal(k1, (7, 5)), "b": jax.random.normal(k2, (5,))}


def test_adam_step_equals_optax_over_many_steps():
    """Moments and count bit for bit; parameters to float32 rounding (torch's arrangement
    of the step, one division instead of three)."""
    params = _tree(jax.random.PRNGKey(0))
    ref_params, ref_state = params, ADAM.init(params)
    ours_params, ours_state = params, ADAM.init(params)
    lr = jnp.float32(3e-3)

    @jax.jit
    def reference(params, state, grads, lr):
        direction, state = ADAM.update(grads, state, params)
        return jax.tree.map(lambda p, d: p - lr * d, params, direction), state

    step = jax.jit(adam_step)
    for i in range(25):
        scale = 1.0 + 0.1 * i
        grads = jax.tree.map(lambda x, s=scale: x * s, _tree(jax.random.PRNGKey(i + 1)))
        ref_params, ref_state = reference(ref_params, ref_state, grads, lr)
        ours_params, ours_state = step(ours_params, ours_state, grads, lr)
    for a, b in zip(jax.tree.leaves(ours_state), jax.tree.leaves(ref_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    leaves = zip(*(jax.tree.leaves(t) for t in (ours_params, ref_params, params)))
    for a, b, start in leaves:
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
        assert np.abs(np.asarray(a) - np.asarray(start)).max() > 1e-2  # 25 steps moved it
    assert isinstance(ours_state, optax.ScaleByAdamState)
    assert int(ours_state.count) == 25


def test_adam_step_not_applied_leaves_everything_unchanged():
    params = _tree(jax.random.PRNGKey(0))
    state = ADAM.init(params)
    grads = _tree(jax.random.PRNGKey(1))
    params1, state1 = adam_step(params, state, grads, jnp.float32(1e-2), jnp.bool_(True))
    params2, state2 = adam_step(params1, state1, grads, jnp.float32(1e-2), jnp.bool_(False))
    for a, b in zip(jax.tree.leaves((params2, state2)), jax.tree.leaves((params1, state1))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # and applied=True really moved every leaf
    for a, b in zip(jax.tree.leaves(params1), jax.tree.leaves(params)):
        assert np.all(np.asarray(a) != np.asarray(b))


def _started(key=0):
    """Parameters and an Adam state a few steps in (non-zero moments, count 3)."""
    params = _tree(jax.random.PRNGKey(key))
    state = ADAM.init(params)
    for i in range(3):
        params, state = adam_step(params, state, _tree(jax.random.PRNGKey(10 + i)), 1e-2)
    return params, state


def test_adam_step_if_finite_equals_adam_step_on_finite_gradients():
    params, state = _started()
    grads = _tree(jax.random.PRNGKey(20))
    lr = jnp.float32(3e-3)
    ref = jax.jit(adam_step)(params, state, grads, lr, jnp.bool_(True))
    p, s, applied = jax.jit(adam_step_if_finite)(params, state, grads, lr, jnp.bool_(True))
    assert bool(applied)
    for a, b in zip(jax.tree.leaves((p, s)), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e20])
def test_adam_step_if_finite_refuses_a_non_finite_gradient(bad):
    """One bad element in one leaf: the step is not applied, the parameters and the count
    stay; 1e20 is finite but its square overflows float32 (divergence all the same)."""
    params, state = _started()
    grads = _tree(jax.random.PRNGKey(20))
    grads["b"] = grads["b"].at[2].set(bad)
    p, s, applied = jax.jit(adam_step_if_finite)(params, state, grads, 1e-2, jnp.bool_(True))
    assert not bool(applied)
    for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(s.count) == int(state.count) == 3
    # the same gradients without the bad element are applied
    grads["b"] = grads["b"].at[2].set(0.5)
    assert bool(adam_step_if_finite(params, state, grads, 1e-2, jnp.bool_(True))[2])


def test_adam_step_if_finite_not_asked_leaves_everything_unchanged():
    params, state = _started()
    grads = _tree(jax.random.PRNGKey(20))
    p, s, applied = jax.jit(adam_step_if_finite)(params, state, grads, 1e-2, jnp.bool_(False))
    assert not bool(applied)
    for a, b in zip(jax.tree.leaves((p, s)), jax.tree.leaves((params, state))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
