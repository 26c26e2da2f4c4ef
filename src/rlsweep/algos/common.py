"""Helpers shared by the agents."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

# Adam as in torch.optim.Adam (betas 0.9/0.999, eps 1e-8). The learning rate is applied
# outside the optax transform so that it can be a traced, per-member value.
ADAM = optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8)


B1, B2, EPS = 0.9, 0.999, 1e-8


def adam_step(params, opt_state, grads, lr: jax.Array, applied: jax.Array | None = None):
    """One Adam step with a traced learning rate (betas 0.9/0.999, eps 1e-8); the state
    is optax's ``ScaleByAdamState``. Where ``applied`` is False, parameters and state are
    left as they were.

    The moments are optax's / torch's, bit for bit; the parameter step is torch.optim.Adam's
    arrangement of the same formula, ``p - (lr / c1) m / (sqrt(v) / sqrt(c2) + eps)`` with
    the bias corrections ``c = 1 - beta^t`` folded into scalars, so that each element costs
    one square root and one division (optax's ``(m / c1) / (sqrt(v / c2) + eps)`` costs
    three divisions, which on a CPU is most of an update's time outside the matrix
    products). The two agree to float32 rounding (tested).

    Written out rather than calling optax for memory traffic too: the new moments pass an
    optimisation barrier before the parameter step reads them, so XLA writes each moment
    in place in one pass and reads it back once, instead of recomputing it from the old
    moment in a second fusion (which forces a copy of every moment buffer each step).
    """
    mu, nu = _adam_moments(opt_state, grads, applied)
    mu, nu = jax.lax.optimization_barrier((mu, nu))
    return _adam_params(params, opt_state, mu, nu, lr, applied)


def adam_step_if_finite(params, opt_state, grads, lr: jax.Array, apply: jax.Array):
    """``adam_step`` applied where ``apply`` holds and every gradient is finite.

    Returns ``(params, state, applied)``. The gradients' finiteness is read off the new
    second moments, ``all_finite(nu)`` with ``nu = (1 - b2) g^2 + b2 nu``, which is not
    finite exactly when a gradient is not (or when its square overflows float32, past
    1.8e19: divergence too). Each leaf of ``nu`` is checked right after it is written,
    while it is still in cache, and each moment is written right after its gradient is
    computed, without waiting for a check of every gradient first
    (docs/scaling.md, "Why the CPU code looks the way it does").

    The price: where the check fails, the parameters and the step count are kept, but the
    moments are not restored (they hold the non-finite gradient). Callers treat such a
    member as diverged and never step it again (the engine freezes it; ``dqn.update``
    reports ``applied`` False).
    """
    mu, nu = _adam_moments(opt_state, grads, apply)
    mu, nu, finite = jax.lax.optimization_barrier((mu, nu, all_finite(nu)))
    applied = apply & finite
    params, state = _adam_params(params, opt_state, mu, nu, lr, applied)
    return params, state, applied


def _adam_moments(opt_state, grads, applied):
    def keep(new, old):
        return new if applied is None else jnp.where(applied, new, old)

    mu = jax.tree.map(lambda g, m: keep((1 - B1) * g + B1 * m, m), grads, opt_state.mu)
    nu = jax.tree.map(lambda g, v: keep((1 - B2) * (g * g) + B2 * v, v), grads, opt_state.nu)
    return mu, nu


def _adam_params(params, opt_state, mu, nu, lr, applied):
    """The parameter step from the new moments ``mu``, ``nu``; the new state."""
    count = optax.safe_increment(opt_state.count)
    if applied is not None:
        count = jnp.where(applied, count, opt_state.count)
    step_size = lr / (1 - B1**count).astype(jnp.float32)
    inv_sqrt_c2 = jax.lax.rsqrt((1 - B2**count).astype(jnp.float32))

    def step(p, m, v):
        new = p - step_size * m / (jnp.sqrt(v) * inv_sqrt_c2 + EPS)
        return new if applied is None else jnp.where(applied, new, p)

    params = jax.tree.map(step, params, mu, nu)
    return params, optax.ScaleByAdamState(count=count, mu=mu, nu=nu)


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
    """True iff every element of every leaf is finite.

    ``sum(x * 0)`` is 0 for finite elements and NaN as soon as one is inf or NaN (and,
    unlike ``sum(x)``, it cannot overflow): one fused reduction per leaf, where
    ``all(isfinite(x))`` materialises a boolean array in the layout XLA chose for ``x``.
    """
    total = sum(jnp.sum(x * 0.0) for x in jax.tree.leaves(tree))
    return jnp.isfinite(total)


def tree_select_members(pred: jax.Array, on_true, on_false):
    """Per-member select: ``pred`` is [M]; leaves are [M, ...]."""

    def sel(a, b):
        p = pred.reshape(pred.shape + (1,) * (a.ndim - 1))
        return jnp.where(p, a, b)

    return jax.tree.map(sel, on_true, on_false)
