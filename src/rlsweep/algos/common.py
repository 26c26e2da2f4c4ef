"""Helpers shared by the agents."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

# Adam as in torch.optim.Adam (betas 0.9/0.999, eps 1e-8). The learning rate is applied
# outside the optax transform so that it can be a traced, per-member value.
ADAM = optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8)


def adam_step(params, opt_state, grads, lr: jax.Array):
    """One Adam step with a traced learning rate: ``params - lr * adam_direction``."""
    direction, opt_state = ADAM.update(grads, opt_state, params)
    params = jax.tree.map(lambda p, d: p - lr * d, params, direction)
    return params, opt_state


def crossed(count_before: jax.Array, count_after: jax.Array, period: jax.Array) -> jax.Array:
    """A periodic event fires when a counter crosses a multiple of ``period``.

    ``after // k > before // k`` rather than ``after % k == 0``: correct even if the
    counter jumps by more than one.
    """
    return (count_after // period) > (count_before // period)


def tree_select(pred: jax.Array, on_true, on_false):
    """Elementwise ``pred ? on_true : on_false`` over two pytrees of the same structure."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def all_finite(tree) -> jax.Array:
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
