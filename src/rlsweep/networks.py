"""Networks of SPEC section 1, in Flax.

Layers are initialised as PyTorch's ``nn.Linear`` (weights and biases uniform in
``±1/sqrt(fan_in)``), so the report's tuned hyperparameters, found with PyTorch,
transfer to the same starting point.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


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

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        weight = self.param("weight", _torch_uniform(fan_in), (self.features, fan_in))
        bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
        return jax.lax.dot_general(x, weight, (((x.ndim - 1,), (1,)), ((), ()))) + bias


class MLP(nn.Module):
    """``obs -> H -> ReLU -> H -> ReLU -> out``."""

    hidden_dim: int
    out_dim: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.relu(Linear(self.hidden_dim, name="fc1")(x))
        x = nn.relu(Linear(self.hidden_dim, name="fc2")(x))
        return Linear(self.out_dim, name="out")(x)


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

    @nn.compact
    def __call__(self, obs: jax.Array, aggregation=None, return_streams: bool = False):
        h = nn.relu(Linear(self.hidden_dim, name="torso1")(obs))
        h = nn.relu(Linear(self.hidden_dim, name="torso2")(h))
        half = self.hidden_dim // 2
        value = Linear(1, name="value_out")(nn.relu(Linear(half, name="value1")(h)))
        adv = Linear(self.n_actions, name="adv_out")(nn.relu(Linear(half, name="adv1")(h)))
        q = aggregate(value, adv, self.aggregation if aggregation is None else aggregation)
        if return_streams:
            return q, value, adv
        return q


def policy_network(hidden_dim: int, n_actions: int) -> MLP:
    """REINFORCE policy: ``obs -> H -> ReLU -> H -> ReLU -> |A|`` logits."""
    return MLP(hidden_dim, n_actions)


def value_network(hidden_dim: int) -> MLP:
    """Baseline V(s; phi): ``obs -> H -> ReLU -> H -> ReLU -> 1``."""
    return MLP(hidden_dim, 1)
