"""Mixed precision (``precision = "bf16"``): bfloat16 inputs to every matrix product,
float32 accumulation, float32 everything else; float32 untouched."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlsweep import from_dict, make_config
from rlsweep.config import ConfigError
from rlsweep.networks import DuelingQNetwork, matmul, policy_network

# Stated tolerances, for these networks at initialisation (measured: whole gradient 2.5%
# (dueling) and 4.5% (MLP) off, cosine 0.9997 and 0.9990; first layer 9.5%, output layer
# under 0.7%). bfloat16 keeps 8 significant bits (rounding 2^-9 = 0.2% per input); going
# back through the layers, each backward product rounds the cotangent again, and the
# first layers' gradients are sums with much cancellation, so their error is the largest.
WHOLE_TOL, COS_MIN, LAYER_TOL, OUT_TOL = 0.06, 0.998, 0.12, 0.01


def _grads(net, params, obs, target):
    def loss(p):
        return jnp.mean((net.apply(p, obs) - target) ** 2)

    return jax.grad(loss)(params)


@pytest.mark.parametrize("kind", ["dueling", "mlp"])
def test_bf16_gradients_stay_close_to_float32(kind):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    obs = jax.random.normal(k1, (64, 6))
    make = {
        "dueling": lambda dt: DuelingQNetwork(64, 3, dtype=dt),
        "mlp": lambda dt: policy_network(64, 3, dt),
    }[kind]
    params = make(None).init(k2, obs)
    target = jax.random.normal(k3, (64, 3))
    g32 = _grads(make(None), params, obs, target)
    g16 = _grads(make(jnp.bfloat16), params, obs, target)
    leaves32 = jax.tree_util.tree_leaves_with_path(g32)
    leaves16 = jax.tree_util.tree_leaves(g16)
    for (path, a), b in zip(leaves32, leaves16):
        name = jax.tree_util.keystr(path)
        assert b.dtype == jnp.float32 and a.shape == b.shape
        rel = float(jnp.linalg.norm(b - a) / jnp.linalg.norm(a))
        assert 0 < rel < (OUT_TOL if "out" in name else LAYER_TOL), (name, rel)
    a = jnp.concatenate([x.ravel() for _, x in leaves32])
    b = jnp.concatenate([x.ravel() for x in leaves16])
    assert float(jnp.linalg.norm(b - a) / jnp.linalg.norm(a)) < WHOLE_TOL
    assert float(a @ b / (jnp.linalg.norm(a) * jnp.linalg.norm(b))) > COS_MIN
    # the outputs: float32, and close
    y32, y16 = make(None).apply(params, obs), make(jnp.bfloat16).apply(params, obs)
    assert y16.dtype == jnp.float32
    assert float(jnp.linalg.norm(y16 - y32) / jnp.linalg.norm(y32)) < OUT_TOL


def test_bf16_products_are_bf16_in_the_compiled_program_and_fp32_has_none():
    x = jnp.ones((8, 4))
    w = jnp.ones((3, 4))

    def text(dtype):
        f = lambda x, w: jax.grad(lambda w: matmul(x, w, dtype).sum())(w)  # noqa: E731
        return jax.jit(f).lower(x, w).as_text()

    bf16, fp32 = text(jnp.bfloat16), text(None)
    dots16 = [ln for ln in bf16.splitlines() if "dot_general" in ln]
    assert dots16 and all("bf16" in ln and "-> tensor<" in ln for ln in dots16)
    # forward and backward accumulate in float32 (the results are f32 tensors)
    assert all(ln.rsplit("->", 1)[1].strip().endswith("xf32>") for ln in dots16)
    assert "bf16" not in fp32
    with pytest.raises(ValueError, match="bfloat16"):
        matmul(x, w, jnp.float16)


def test_precision_is_a_static_key_recorded_and_never_reused(tmp_path):
    from rlsweep.experiment import run_experiment

    fp32 = make_config("reinforce", episodes=3, seeds=1, hidden_dim=8, eval_episodes=0)
    bf16 = fp32.replace(precision="bf16")
    # float32 is the default, left out of the files and the hash (older runs keep theirs)
    assert "precision" not in fp32.to_dict() and bf16.to_dict()["precision"] == "bf16"
    assert fp32.config_hash() != bf16.config_hash()
    assert fp32.static_key() != bf16.static_key()  # another program
    with pytest.raises(ConfigError, match="precision='fp16' is not allowed"):
        from_dict({"algo": "dqn", "precision": "fp16"}).validate()
    out = tmp_path / "run"
    r = run_experiment(fp32, out, progress=False)
    assert r.summary["precision"] == "fp32"
    with pytest.raises(ConfigError, match="already holds another run"):
        run_experiment(bf16, out, progress=False)  # a float32 run is no bfloat16 run
    r16 = run_experiment(bf16, tmp_path / "run16", progress=False)
    assert r16.summary["precision"] == "bf16"
    assert not np.array_equal(r.returns, r16.returns) or not np.allclose(
        np.asarray(jax.tree_util.tree_leaves(r.params[0])[0]),
        np.asarray(jax.tree_util.tree_leaves(r16.params[0])[0]),
    )


def test_report_experiments_carry_the_precision():
    from rlsweep.seedreport.report import report_experiments

    exps = report_experiments(["CartPole-v1"], episodes=3, seeds=1, precision="bf16")
    assert len(exps) == 4 and {e.config.precision for e in exps} == {"bf16"}
    assert {e.config.precision for e in report_experiments(["CartPole-v1"])} == {"fp32"}


def test_bf16_on_the_host_engine_and_in_tune(tmp_path):
    """The host engine (Gymnasium stepped from Python) and tune's trials take the key
    like the fused engine."""
    from rlsweep import tune
    from rlsweep.experiment import train

    cfg = make_config(
        "reinforce", episodes=3, seeds=1, hidden_dim=8, eval_episodes=0, backend="host"
    )
    r16 = train(cfg.replace(precision="bf16"))
    assert r16.summary["precision"] == "bf16" and r16.complete
    assert np.isfinite(r16.returns).all()
    base = make_config("reinforce", episodes=2, seeds=1, hidden_dim=8, precision="bf16")
    study = tune.run_study(
        base,
        trials=1,
        storage=f"sqlite:///{tmp_path / 'study.db'}",
        space=tune.search_space(base, {"hidden_dim": 8}),  # the static-key test's bf16 program
        log=lambda s: None,
        checkpoint_dir=None,
    )
    assert tune.best_config(study, base).precision == "bf16"
