import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlsweep.networks import DuelingQNetwork, aggregate, policy_network, value_network


@pytest.mark.parametrize("aggregation", ["mean", "max"])
def test_dueling_aggregation_formula(aggregation):
    net = DuelingQNetwork(hidden_dim=32, n_actions=3, aggregation=aggregation)
    obs = jax.random.normal(jax.random.PRNGKey(1), (7, 4))
    params = net.init(jax.random.PRNGKey(0), obs)
    q, v, a = net.apply(params, obs, return_streams=True)
    q, v, a = map(np.asarray, (q, v, a))
    ref = a.mean(1, keepdims=True) if aggregation == "mean" else a.max(1, keepdims=True)
    np.testing.assert_allclose(q, v + a - ref, rtol=1e-6, atol=1e-6)
    if aggregation == "mean":  # mean-aggregated advantages average to 0: mean_a Q = V
        np.testing.assert_allclose(q.mean(1), v[:, 0], atol=1e-5)
    else:  # max-aggregated advantages peak at 0: max_a Q = V
        np.testing.assert_allclose(q.max(1), v[:, 0], atol=1e-5)
    # the aggregations really differ on the same streams
    other = aggregate(jnp.asarray(v), jnp.asarray(a), "max" if aggregation == "mean" else "mean")
    assert np.abs(np.asarray(other) - q).max() > 1e-4


def test_traced_aggregation_code_matches_static_choice():
    net = DuelingQNetwork(hidden_dim=32, n_actions=3)
    obs = jax.random.normal(jax.random.PRNGKey(1), (7, 4))
    params = net.init(jax.random.PRNGKey(0), obs)
    traced = jax.jit(lambda code: net.apply(params, obs, code))
    for code, name in enumerate(["mean", "max"]):
        np.testing.assert_allclose(
            np.asarray(traced(jnp.int32(code))), np.asarray(net.apply(params, obs, name)), atol=1e-6
        )


def test_dueling_shapes_follow_spec():
    net = DuelingQNetwork(hidden_dim=64, n_actions=2, aggregation="mean")
    p = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 4)))["params"]
    shapes = {k: v["weight"].shape for k, v in p.items()}  # [out, in], as torch.nn.Linear
    assert shapes == {
        "torso1": (64, 4),
        "torso2": (64, 64),
        "value1": (32, 64),
        "value_out": (1, 32),
        "adv1": (32, 64),
        "adv_out": (2, 32),
    }


def test_policy_and_value_shapes_and_torch_init():
    pi = policy_network(128, 3).init(jax.random.PRNGKey(0), jnp.zeros((1, 6)))["params"]
    assert [pi[k]["weight"].shape for k in ("fc1", "fc2", "out")] == [
        (128, 6),
        (128, 128),
        (3, 128),
    ]
    v = value_network(128).init(jax.random.PRNGKey(0), jnp.zeros((1, 6)))["params"]
    assert v["out"]["weight"].shape == (1, 128)
    # PyTorch nn.Linear init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases.
    w, b = np.asarray(pi["fc2"]["weight"]), np.asarray(pi["fc2"]["bias"])
    bound = 1 / np.sqrt(128)
    assert np.abs(w).max() <= bound and np.abs(w).max() > 0.95 * bound
    assert np.abs(b).max() <= bound and np.abs(b).std() > 0
    assert abs(w.std() - bound / np.sqrt(3)) < 0.05 * bound


def test_linear_is_torch_linear():
    """y = x W^T + b with W stored [out, in], on a batch and on one unbatched row."""
    from rlsweep.networks import Linear

    lin = Linear(5)
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 7))
    p = lin.init(jax.random.PRNGKey(0), x)["params"]
    w, b = np.asarray(p["weight"]), np.asarray(p["bias"])
    np.testing.assert_allclose(
        np.asarray(lin.apply({"params": p}, x)), np.asarray(x) @ w.T + b, rtol=1e-6, atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(lin.apply({"params": p}, x[0])), np.asarray(x[0]) @ w.T + b, rtol=1e-6, atol=1e-6
    )
