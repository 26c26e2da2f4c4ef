"""Every gymnax task on the fused engine, observations of any shape, and a user's own JAX
environment registered from a module (examples/line_walk.py)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import run_cli

from rlsweep import make_config
from rlsweep.config import ConfigError
from rlsweep.envs import JaxEnv, check_env, gymnax_ids, make_jax_env, register
from rlsweep.envs.jax_envs import REGISTERED
from rlsweep.experiment import engine_for, run_experiment

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
NEEDS_DOWNLOAD = {"MNISTBandit-bsuite"}  # builds by downloading MNIST


def _step_twice(env: JaxEnv, n: int = 3):
    """Reset ``n`` copies and step them twice with random valid actions (continuous ones
    drawn wide, the adapter clips them), in one jit."""

    def run(key):
        keys = jax.random.split(key, 3 * n).reshape(3, n, 2)
        obs, state = jax.vmap(env.reset)(keys[0])
        if env.discrete:
            actions = jax.random.randint(keys[1, 0], (n,), 0, env.n_actions)
        else:
            actions = 10.0 * jax.random.normal(keys[1, 0], (n, env.action_dim))
        o1, state, r1, t1 = jax.vmap(env.step)(keys[1], state, actions)
        o2, state, r2, t2 = jax.vmap(env.step)(keys[2], state, actions)
        return obs, o1, o2, r1, r2, t1, t2

    return jax.jit(run)(jax.random.PRNGKey(0))


@pytest.mark.parametrize("env_id", sorted(set(gymnax_ids()) - NEEDS_DOWNLOAD))
def test_every_gymnax_task_is_fused_or_refused_in_one_line(env_id):
    """Every task builds, resets and steps as the engine needs it (float32 observations
    flattened to ``obs_dim``, float32 rewards, bool terminations) and trains on the fused
    engine; DQN refuses continuous actions in one line, PPO takes them."""
    env = make_jax_env(env_id)
    assert env.time_limit >= 1
    if env.discrete:
        check_env(env_id, "dqn")
        assert env.action_dim == 0
    else:
        assert env.n_actions == 0 and env.action_dim == int(np.prod(env.action_shape)) >= 1
        with pytest.raises(ConfigError, match=r"has a continuous \(Box\) action space") as e:
            check_env(env_id, "dqn")
        assert "\n" not in str(e.value) and "'dqn' needs a Discrete one" in str(e.value)
    check_env(env_id, "ppo")
    assert engine_for(make_config("ppo", env=env_id)) == "fused"
    # a one-hot Discrete observation (FrozenLake) or a flattened Box of any shape
    assert env.obs_dim == int(np.prod(env.obs_shape))
    obs, o1, o2, r1, r2, t1, t2 = _step_twice(env)
    for o in (obs, o1, o2):
        assert o.shape == (3, env.obs_dim) and o.dtype == jnp.float32
        assert np.isfinite(np.asarray(o)).all()
    for r, t in ((r1, r2), (t1, t2)):
        assert r.shape == (3,) and t.shape == (3,)
    assert r1.dtype == jnp.float32 and t1.dtype == jnp.bool_


def test_a_minatar_task_trains_fused_and_evaluates_in_its_jax_environment(tmp_path):
    """Breakout-MinAtar (10x10x4 observations, flattened to 400) trains on the fused
    engine; Gymnasium has no such task, so the greedy evaluation runs in the JAX
    environment, and ``evaluate_run`` on the saved folder reproduces it."""
    from rlsweep.evaluate import evaluate_run
    from rlsweep.run_folder import load_run

    cfg = make_config(
        "dqn", env="Breakout-MinAtar", episodes=3, seeds=2, eval_episodes=3, hidden_dim=16,
        batch_size=8, buffer_size=200, max_steps=100,
    )  # fmt: skip
    r = run_experiment(cfg, tmp_path / "run")
    assert r.summary["program"]["engine"] == "fused"
    assert r.summary["eval"]["env"] == "jax"
    assert r.eval_returns.shape == (2, 3)
    assert np.isfinite(r.returns).all() and (r.lengths <= 100).all()
    again = evaluate_run(load_run(tmp_path / "run"), episodes=3)
    np.testing.assert_array_equal(again, r.eval_returns)


def test_register_refuses_what_it_cannot_use_in_one_line():
    """A registered environment that fails to build is refused with one line; a factory
    that returns something else says what it got."""

    def broken():
        raise OSError("no data here\nsecond line")

    register("rlsweep-test/Broken-v0", broken)
    register("rlsweep-test/NotAnEnv-v0", lambda: object())
    try:
        with pytest.raises(ConfigError) as e:
            check_env("rlsweep-test/Broken-v0")
        assert "cannot be created: OSError: no data here" in str(e.value)
        assert "\n" not in str(e.value)
        with pytest.raises(ConfigError, match="neither a JaxEnv nor a gymnax Environment"):
            check_env("rlsweep-test/NotAnEnv-v0")
        with pytest.raises(TypeError, match="make must be callable"):
            register("rlsweep-test/X-v0", 3)
    finally:
        REGISTERED.pop("rlsweep-test/Broken-v0", None)
        REGISTERED.pop("rlsweep-test/NotAnEnv-v0", None)


def test_a_users_jax_environment_trains_fused_and_its_folder_reruns_without_the_option(
    tmp_path,
):
    """examples/line_walk.py, imported by ``--env-module``: DQN learns to walk right on
    the fused engine, the run's config.toml keeps the module, and ``rlsweep eval`` in a
    new process without the option reproduces the evaluation in the JAX environment."""
    (tmp_path / "line_walk.py").write_text((EXAMPLES / "line_walk.py").read_text())
    out = run_cli(
        tmp_path,
        *[
            "train",
            "--env-module",
            "line_walk",
            "--env",
            "LineWalk-v0",
            "--algo",
            "dqn",
            "--episodes",
            "60",
        ],
        *["--seeds", "2", "--eval-episodes", "4", "--hidden-dim", "32", "--batch-size", "16"],
        *["--buffer-size", "1000", "--quiet", "--out", "runs/lw"],
    )
    assert out.returncode == 0, out.stderr
    assert 'env_modules = [\n    "line_walk",\n]' in (tmp_path / "runs/lw/config.toml").read_text()
    import json

    summary = json.loads((tmp_path / "runs/lw/summary.json").read_text())
    assert summary["program"]["engine"] == "fused" and summary["eval"]["env"] == "jax"
    # the greedy walk from cell c returns 1 - 0.01 * (6 - c), c in 0..3: 0.94 to 0.97
    assert 0.93 < summary["eval"]["mean_return"] < 0.98
    ev = run_cli(tmp_path, *["eval", "runs/lw", "--episodes", "4"])
    assert ev.returncode == 0, ev.stderr
    assert "in its JAX env 'LineWalk-v0'" in ev.stdout
    shown = float(re.search(r"all seeds: ([\d.]+) ±", ev.stdout).group(1))
    assert shown == pytest.approx(summary["eval"]["mean_return"], abs=0.005)
    video = run_cli(tmp_path, *["eval", "runs/lw", "--video", "lw.gif"])
    assert video.returncode == 2 and video.stderr.strip().count("\n") == 0
    assert "no Gymnasium twin to render" in video.stderr


def test_the_guide_shows_the_example_environment_as_it_is():
    page = (ROOT / "docs" / "adding-an-environment.md").read_text()
    code = re.search(r"```python\n(.*?)```", page, re.S).group(1)
    assert code == (EXAMPLES / "line_walk.py").read_text()


def test_the_gaussian_policys_log_density_and_entropy():
    """PPO's continuous policy: the summed log-density of a diagonal Gaussian and its
    entropy, against SciPy's."""
    from scipy import stats

    from rlsweep.algos import ppo

    rng = np.random.default_rng(0)
    mean, a = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    log_std = rng.normal(scale=0.5, size=3)
    got = ppo.gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(a))
    want = stats.norm.logpdf(a, mean, np.exp(log_std)).sum(-1)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5)
    h = ppo.gaussian_entropy(jnp.asarray(log_std), (5,))
    np.testing.assert_allclose(
        np.asarray(h), stats.norm(0, np.exp(log_std)).entropy().sum(), rtol=1e-5
    )


def test_ppo_learns_pendulum_with_continuous_actions(tmp_path):
    """PPO's Gaussian policy on gymnax's Pendulum-v1 (one torque in [-2, 2]), about
    100,000 steps per seed with rl-baselines3-zoo's kind of settings: from about -1,200
    per episode to better than -400 on both seeds; the greedy policy (the mean, clipped)
    evaluates in Gymnasium's own Pendulum-v1, and ``evaluate_run`` on the saved folder
    reproduces that."""
    from rlsweep.evaluate import evaluate_run
    from rlsweep.run_folder import load_run

    cfg = make_config(
        "ppo", env="Pendulum-v1", episodes=500, seeds=2, eval_episodes=5, gamma=0.9,
        gae_lambda=0.95, num_envs=4, num_steps=256, update_epochs=10, num_minibatches=8,
        lr=1e-3,
    )  # fmt: skip
    r = run_experiment(cfg, tmp_path / "run")
    assert (
        r.summary["program"]["engine"] == "fused" and r.summary["eval"]["env"] == "gymnasium.make"
    )
    assert r.returns[:, :20].mean() < -900
    assert (r.returns[:, -20:].mean(axis=1) > -400).all()
    assert (r.eval_returns.mean(axis=1) > -400).all()
    again = evaluate_run(load_run(tmp_path / "run"), episodes=5)
    np.testing.assert_allclose(again, r.eval_returns, rtol=1e-6)


@pytest.mark.parametrize("algo", ["dqn", "reinforce", "ppo"])
def test_a_cnn_torso_convolves_the_image_for_every_algorithm(algo):
    """``torso = "cnn"``: every network of every algorithm starts with one 3x3
    convolution of 16 channels over MinAtar's 10x10x4 image, whose features (8x8x16 =
    1,024) feed the dense layers; the option is part of the configuration's hash only
    when set, so runs without it keep theirs; a flat observation is refused in one line."""
    import flax

    from rlsweep.engine.population import Population
    from rlsweep.networks import ConvTorso

    kw = dict(batch_size=8, buffer_size=100) if algo == "dqn" else {}
    cfg = make_config(algo, env="Breakout-MinAtar", torso="cnn", hidden_dim=8, **kw)
    plain = make_config(algo, env="Breakout-MinAtar", hidden_dim=8, **kw)
    assert "torso" in cfg.to_dict() and "torso" not in plain.to_dict()
    assert cfg.config_hash() != plain.config_hash()
    pop = Population([cfg], [0])
    assert pop.program.static.obs_shape == (10, 10, 4)
    init = pop.init(compile_chunk=False)  # its parameters only: no chunk program to compile
    params = flax.traverse_util.flatten_dict(pop.program.policy_params(init), sep="/")
    convs = {k: v.shape for k, v in params.items() if "/cnn/conv/" in k}
    assert convs and all(s in ((1, 3, 3, 4, 16), (1, 16)) for s in convs.values())
    dense = [v.shape for k, v in params.items() if "/cnn/" not in k and v.ndim == 3]
    assert any(1024 in s for s in dense)  # the first dense layer reads 8x8x16 features
    feats = ConvTorso((10, 10, 4)).init_with_output(jax.random.PRNGKey(0), jnp.ones((2, 5, 400)))[0]
    assert feats.shape == (2, 5, 1024) and (np.asarray(feats) >= 0).all()
    with pytest.raises(ConfigError, match="torso='cnn' needs an image-like observation") as e:
        Population([make_config(algo, env="CartPole-v1", torso="cnn", **kw)], [0])
    assert "\n" not in str(e.value)


def test_a_brax_task_builds_steps_and_trains_with_ppo():
    """With the ``brax`` extra: "brax/inverted_pendulum" on the fused engine (1-D float32
    observations, one action in [-1, 1], Brax's 1,000-step episodes); PPO trains it, DQN
    refuses it. Skipped where Brax is not installed (the default test extras leave it out:
    its physics compiles for minutes on a 2-core CPU)."""
    pytest.importorskip("brax")
    env = make_jax_env("brax/inverted_pendulum")
    assert (env.n_actions, env.action_dim, env.time_limit) == (0, 1, 1000)
    obs, o1, o2, r1, r2, t1, t2 = _step_twice(env)
    assert o1.shape == (3, env.obs_dim) and o1.dtype == jnp.float32
    assert r1.dtype == jnp.float32 and t1.dtype == jnp.bool_
    with pytest.raises(ConfigError, match="'dqn' needs a Discrete one"):
        check_env("brax/inverted_pendulum", "dqn")
    from rlsweep import train

    cfg = make_config(
        "ppo", env="brax/inverted_pendulum", episodes=4, seeds=1, eval_episodes=2,
        max_steps=30, num_envs=2, num_steps=16,
    )  # fmt: skip
    r = train(cfg)
    assert r.summary["program"]["engine"] == "fused" and r.summary["eval"]["env"] == "jax"
    assert np.isfinite(r.returns).all() and (r.lengths <= 30).all()


def test_sac_learns_pendulum_and_refuses_discrete_actions(tmp_path):
    """SAC (a squashed Gaussian actor, twin critics, a learned temperature) on gymnax's
    Pendulum-v1 with H = 64 and minibatches of 64, learning from step 1,000: from about
    -1,200 per episode to better than -400 on both seeds within 50 episodes (10,000
    steps); the greedy policy evaluates in Gymnasium's Pendulum-v1, and ``evaluate_run``
    on the saved folder reproduces it. A Discrete task is refused in one line."""
    from rlsweep.evaluate import evaluate_run
    from rlsweep.run_folder import load_run

    cfg = make_config(
        "sac", env="Pendulum-v1", episodes=50, seeds=2, eval_episodes=5, hidden_dim=64,
        batch_size=64, learning_starts=1000,
    )  # fmt: skip
    r = run_experiment(cfg, tmp_path / "run")
    assert r.summary["program"]["engine"] == "fused"
    assert r.returns[:, :5].mean() < -900
    assert (r.returns[:, -10:].mean(axis=1) > -400).all()
    assert (r.eval_returns.mean(axis=1) > -400).all()
    assert np.isfinite(r.metrics["losses/alpha"][:, -1]).all()
    again = evaluate_run(load_run(tmp_path / "run"), episodes=5)
    np.testing.assert_allclose(again, r.eval_returns, rtol=1e-6)
    with pytest.raises(ConfigError, match=r"Discrete\(2\) action space; 'sac' needs a Box") as e:
        check_env("CartPole-v1", "sac")
    assert "\n" not in str(e.value)


def test_tune_ranks_trials_on_a_task_with_no_known_best_return(tmp_path):
    """Pendulum-v1 has no known G_max: tune's objective is the regret against 0, the
    negated sum of each trial's training returns averaged over seeds, so it ranks
    trials as the regret against any G_max would."""
    import optuna

    from rlsweep.cli import main

    out = tmp_path / "t"
    assert main(["tune", "--algo", "sac", "--env", "Pendulum-v1", "--trials", "2", "--seeds",
                 "1", "--episodes", "2", "--hidden-dim", "8", "--batch-size", "8",
                 "--learning-starts", "50", "--batch", "2", "--out", str(out), "--quiet"]) == 0  # fmt: skip
    study = optuna.load_study(study_name=None, storage=f"sqlite:///{out / 'study.db'}")
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 2
    for t in done:
        # 2 episodes, 1 seed: the "last 2" mean is the whole run's
        total = 2 * t.user_attrs["mean_return_last2"]
        assert t.value == pytest.approx(-total, rel=1e-6) and t.value > 0


@pytest.mark.slow
def test_sac_reaches_minus_300_on_pendulum_within_20000_steps_on_five_seeds():
    """SAC's bar on Pendulum-v1 as Stable-Baselines3's and CleanRL's SAC clear it: on 5
    seeds, a mean return of at least -300 over the last 10 of 100 episodes (20,000 steps
    per seed), here with H = 64, minibatches of 64 and learning from step 1,000."""
    from rlsweep import train

    r = train(
        make_config(
            "sac",
            env="Pendulum-v1",
            seeds=5,
            episodes=100,
            eval_episodes=5,
            hidden_dim=64,
            batch_size=64,
            learning_starts=1000,
        )  # fmt: skip
    )
    last = r.returns[:, -10:].mean(axis=1)
    print(f"\nSAC Pendulum-v1, last 10 episodes per seed: {np.round(last, 1)}")
    assert int(r.summary["env_steps"]) == 5 * 20_000
    assert (last >= -300).all()


def test_train_says_where_the_default_max_steps_cuts_a_tasks_own_episodes(tmp_path, capsys):
    """Breakout-MinAtar's episodes run to 1,000 steps; the default --max-steps is the seed
    study's 500: train says so in one line. CartPole-v1's own limit is 500: no line."""
    from rlsweep.cli import main

    # the suite's most shared DQN shape: CartPole-v1's program is compiled already
    args = ["--algo", "dqn", "--hidden-dim", "16", "--batch-size", "8", "--episodes", "1",
            "--seeds", "1", "--eval-episodes", "0", "--quiet"]  # fmt: skip
    assert main(["train", "--env", "Breakout-MinAtar", *args, "--out", str(tmp_path / "b")]) == 0
    err = capsys.readouterr().err
    assert (
        "rlsweep: warning: episodes end at --max-steps 500 (the default), before "
        "Breakout-MinAtar's own limit of 1,000 steps; --max-steps 1000 runs them to it" in err
    )
    assert main(["train", "--env", "CartPole-v1", *args, "--out", str(tmp_path / "c")]) == 0
    assert "max-steps" not in capsys.readouterr().err


START = """
import sys
import rlsweep.experiment
from rlsweep.envs import check_env, make_jax_env
check_env("CartPole-v1", "dqn")
make_jax_env("CartPole-v1")
loaded = [n for n in ("scipy.stats", "seaborn", "pandas", "matplotlib.pyplot")
          if type(sys.modules.get(n)).__name__ == "module"]
assert not loaded, loaded
import seaborn
import matplotlib.pyplot as plt
import gymnax.environments.misc.pong as pong
assert type(sys.modules["seaborn"]).__name__ == "_Deferred", "an import statement loaded it"
assert pong.sns.color_palette is seaborn.color_palette  # the first read loads the real one
assert type(sys.modules["seaborn"]).__name__ == "module" and "scipy.stats" in sys.modules
plt.close(plt.figure())
assert sys.modules["matplotlib.pyplot"].figure is plt.figure
"""


def test_a_training_process_starts_without_the_plotting_and_statistics_libraries():
    """gymnax's environment modules import seaborn and pyplot for their ``render``; they,
    and SciPy's stats, load at their first use, not before a run's first progress line;
    then the real modules serve every reader, gymnax's own included."""
    out = subprocess.run([sys.executable, "-c", START], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]


def test_a_deferred_module_whose_import_fails_says_so_at_every_read():
    from rlsweep.envs.jax_envs import _Deferred

    name = "rlsweep_test_no_such_module"
    stand_in = _Deferred(name)
    try:
        for _ in range(2):
            with pytest.raises(ImportError, match=name):
                _ = stand_in.anything
        assert sys.modules[name] is stand_in
    finally:
        sys.modules.pop(name, None)
