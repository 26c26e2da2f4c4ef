"""The agents' networks (docs/algorithms.md), in Flax.

Layers are initialised as PyTorch's ``nn.Linear`` (weights and biases uniform in
``±1/sqrt(fan_in)``), so the report's tuned hyperparameters, found with PyTorch,
transfer to the same starting point.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

PRECISIONS = ("fp32", "bf16")


def compute_dtype(precision: str):
    """The matrix products' input dtype of a ``precision`` (None: float32 throughout)."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {PRECISIONS}")
    return None if precision == "fp32" else jnp.bfloat16


@jax.custom_vjp
def _bf16_dot(x: jax.Array, w: jax.Array) -> jax.Array:
    """``x @ w.T`` (``w`` is ``[out, in]``) with bfloat16 inputs and float32 accumulation
    and output; its backward products take bfloat16 inputs and accumulate in float32 too
    (JAX's own transpose would feed them the float32 cotangent)."""
    return _dot(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16), x.ndim)


def _dot(x, w, ndim):
    return jax.lax.dot_general(
        x, w, (((ndim - 1,), (1,)), ((), ())), preferred_element_type=jnp.float32
    )


def _bf16_dot_fwd(x, w):
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    # empty arrays carry the inputs' dtypes (a residual must be an array)
    return _dot(xb, wb, x.ndim), (xb, wb, jnp.zeros(0, x.dtype), jnp.zeros(0, w.dtype))


def _bf16_dot_bwd(res, g):
    xb, wb, x_like, w_like = res
    gb = g.astype(jnp.bfloat16)
    # dx = g @ w: contract g's last axis with w's first; dw = g^T x over every batch axis
    dx = jax.lax.dot_general(
        gb, wb, (((gb.ndim - 1,), (0,)), ((), ())), preferred_element_type=jnp.float32
    )
    batch = tuple(range(gb.ndim - 1))
    dw = jax.lax.dot_general(gb, xb, ((batch, batch), ((), ())), preferred_element_type=jnp.float32)
    return dx.astype(x_like.dtype), dw.astype(w_like.dtype)


_bf16_dot.defvjp(_bf16_dot_fwd, _bf16_dot_bwd)


def matmul(x: jax.Array, w: jax.Array, dtype=None) -> jax.Array:
    """``x @ w.T`` for a ``[out, in]`` weight: float32 (``dtype`` None, the plain product,
    unchanged), or bfloat16 inputs with float32 accumulation forward and backward."""
    if dtype is None:
        return jax.lax.dot_general(x, w, (((x.ndim - 1,), (1,)), ((), ())))
    if dtype != jnp.bfloat16:
        raise ValueError(f"matmul: dtype must be None or bfloat16, not {dtype}")
    return _bf16_dot(x, w)


def _torch_uniform(fan_in: int):
    bound = 1.0 / jnp.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class Linear(nn.Module):
    """Dense layer with PyTorch's default initialisation and PyTorch's weight layout.

    The weight is ``[out, in]`` and ``y = x W^T + b``, as ``torch.nn.Linear``. The layout
    is for speed: the weight gradient ``dy^T x`` then comes out of its matrix product in
    the weight's own row-major layout, so XLA's CPU backend neither transposes it nor
    makes the optimiser read it with a stride (``[in, out]`` cost a transpose per layer
    per update).
    """

    features: int
    dtype: Any = None  # the product's input dtype (``compute_dtype``); None: float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        weight = self.param("weight", _torch_uniform(fan_in), (self.features, fan_in))
        bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
        return matmul(x, weight, self.dtype) + bias


class ConvTorso(nn.Module):
    """``torso = "cnn"``: the flat observation ``[..., H*W*C]`` back to its image ``[H, W,
    C]`` (``obs_shape``; C = 1 for an H x W one), one 3x3 convolution of 16 channels
    (no padding, stride 1) and a ReLU, flattened: MinAtar's DQN torso (Young and Tian,
    2019). In float32 at any ``precision``."""

    obs_shape: tuple[int, ...]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h, w, c = (*self.obs_shape, 1)[:3]
        lead = x.shape[:-1]
        img = x.reshape((-1, h, w, c))
        y = nn.relu(nn.Conv(16, (3, 3), padding="VALID", name="conv")(img))
        return y.reshape((*lead, -1))


def torso(x: jax.Array, obs_shape: tuple[int, ...] | None) -> jax.Array:
    """What a network's dense layers see: the observation itself, or with ``obs_shape``
    (``torso = "cnn"``) the ``ConvTorso``'s features. Call inside a compact module."""
    return x if obs_shape is None else ConvTorso(tuple(obs_shape), name="cnn")(x)


def cnn_shape(static) -> tuple[int, ...] | None:
    """The image shape a network convolves over (``torso = "cnn"``), else None."""
    return getattr(static, "obs_shape", None)


class MLP(nn.Module):
    """``obs -> H -> ReLU -> H -> ReLU -> out`` (after ``torso`` with ``obs_shape``)."""

    hidden_dim: int
    out_dim: int
    dtype: Any = None
    obs_shape: tuple[int, ...] | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = torso(x, self.obs_shape)
        x = nn.relu(Linear(self.hidden_dim, self.dtype, name="fc1")(x))
        x = nn.relu(Linear(self.hidden_dim, self.dtype, name="fc2")(x))
        return Linear(self.out_dim, self.dtype, name="out")(x)


AGGREGATIONS = ("mean", "max")  # codes 0 and 1 when the aggregation is a traced value


def aggregate(value: jax.Array, advantages: jax.Array, aggregation) -> jax.Array:
    """Dueling aggregation. value [..., 1], advantages [..., |A|] -> Q [..., |A|].

    mean (Type-1): Q = V + (A - mean_a A);  max (Type-2): Q = V + (A - max_a A).
    ``aggregation`` is "mean" / "max", or a traced code (0 = mean, 1 = max) so that members
    with different aggregations can share one compiled program.
    """
    if isinstance(aggregation, str):
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"unknown aggregation {aggregation!r}")
        aggregation = AGGREGATIONS.index(aggregation)
        if aggregation == 0:
            return value + (advantages - advantages.mean(axis=-1, keepdims=True))
        return value + (advantages - advantages.max(axis=-1, keepdims=True))
    centre = jnp.where(
        aggregation == 1,
        advantages.max(axis=-1, keepdims=True),
        advantages.mean(axis=-1, keepdims=True),
    )
    return value + (advantages - centre)


class DuelingQNetwork(nn.Module):
    """Shared torso ``obs -> H -> ReLU -> H -> ReLU``; value ``H -> H/2 -> ReLU -> 1``;
    advantage ``H -> H/2 -> ReLU -> |A|``; combined by ``aggregate``."""

    hidden_dim: int
    n_actions: int
    aggregation: str = "mean"  # used when the call does not give one
    dtype: Any = None  # the products' input dtype (``compute_dtype``); None: float32
    obs_shape: tuple[int, ...] | None = None  # ``torso = "cnn"``: convolve this image first

    @nn.compact
    def __call__(self, obs: jax.Array, aggregation=None, return_streams: bool = False):
        dt = self.dtype
        h = nn.relu(Linear(self.hidden_dim, dt, name="torso1")(torso(obs, self.obs_shape)))
        h = nn.relu(Linear(self.hidden_dim, dt, name="torso2")(h))
        half = self.hidden_dim // 2
        value = Linear(1, dt, name="value_out")(nn.relu(Linear(half, dt, name="value1")(h)))
        adv = Linear(self.n_actions, dt, name="adv_out")(nn.relu(Linear(half, dt, name="adv1")(h)))
        q = aggregate(value, adv, self.aggregation if aggregation is None else aggregation)
        if return_streams:
            return q, value, adv
        return q


def policy_network(hidden_dim: int, n_actions: int, dtype=None, obs_shape=None) -> MLP:
    """REINFORCE policy: ``obs -> H -> ReLU -> H -> ReLU -> |A|`` logits."""
    return MLP(hidden_dim, n_actions, dtype, obs_shape)


def value_network(hidden_dim: int, dtype=None, obs_shape=None) -> MLP:
    """Baseline V(s; phi): ``obs -> H -> ReLU -> H -> ReLU -> 1``."""
    return MLP(hidden_dim, 1, dtype, obs_shape)
