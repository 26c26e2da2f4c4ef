"""The hand-written Adam step (``rlsweep.algos.common.adam_step``) against optax."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rlsweep.algos.common import ADAM, adam_step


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
