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
    """Dense layer with PyTorch's default initialisation."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        kernel = self.param("kernel", _torch_uniform(fan_in), (fan_in, self.features))
        bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
        return x @ kernel + bias


class MLP(nn.Module):
    """``obs -> H -> ReLU -> H -> ReLU -> out``."""

    hidden_dim: int
    out_dim: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.relu(Linear(self.hidden_dim, name="fc1")(x))
        x = nn.relu(Linear(self.hidden_dim, name="fc2")(x))
        return Linear(self.out_dim, name="out")(x)


def aggregate(value: jax.Array, advantages: jax.Array, aggregation: str) -> jax.Array:
    """Dueling aggregation. value [..., 1], advantages [..., |A|] -> Q [..., |A|].

    mean (Type-1): Q = V + (A - mean_a A);  max (Type-2): Q = V + (A - max_a A).
    """
    if aggregation == "mean":
        return value + (advantages - advantages.mean(axis=-1, keepdims=True))
    if aggregation == "max":
        return value + (advantages - advantages.max(axis=-1, keepdims=True))
    raise ValueError(f"unknown aggregation {aggregation!r}")


class DuelingQNetwork(nn.Module):
    """Shared torso ``obs -> H -> ReLU -> H -> ReLU``; value ``H -> H/2 -> ReLU -> 1``;
    advantage ``H -> H/2 -> ReLU -> |A|``; combined by ``aggregate``."""

    hidden_dim: int
    n_actions: int
    aggregation: str

    @nn.compact
    def __call__(self, obs: jax.Array, return_streams: bool = False):
        h = nn.relu(Linear(self.hidden_dim, name="torso1")(obs))
        h = nn.relu(Linear(self.hidden_dim, name="torso2")(h))
        half = self.hidden_dim // 2
        value = Linear(1, name="value_out")(nn.relu(Linear(half, name="value1")(h)))
        adv = Linear(self.n_actions, name="adv_out")(nn.relu(Linear(half, name="adv1")(h)))
        q = aggregate(value, adv, self.aggregation)
        if return_streams:
            return q, value, adv
        return q


def policy_network(hidden_dim: int, n_actions: int) -> MLP:
    """REINFORCE policy: ``obs -> H -> ReLU -> H -> ReLU -> |A|`` logits."""
    return MLP(hidden_dim, n_actions)


def value_network(hidden_dim: int) -> MLP:
    """Baseline V(s; phi): ``obs -> H -> ReLU -> H -> ReLU -> 1``."""
    return MLP(hidden_dim, 1)
