"""The host engine: any Gymnasium task, stepped from Python around the same agent code.

- CartPole-v1, REINFORCE + TD(0) (hidden 64, the report's CartPole learning rates
  lr_policy 0.00228 / lr_value 0.002119), 150 episodes x 4 seeds, trained once with
  ``HostPopulation`` and once with the fused ``Population`` (slow: ``make test-slow``).
  Tolerance: the 95% t intervals (``rlsweep.analysis.stats.mean_ci``, over seeds) of the
  per-seed mean return of the last 20 episodes overlap, and both means are above 100 (a
  random policy scores about 22). The two engines draw different environment randomness (Gymnasium's
  generator against the JAX port's), so only the distributions can agree.
- MountainCar-v0 on the host engine (backend host), DQN, a small budget: truncation at min(max_steps, 200)
  with the true final observation in the replay buffer, the update schedule (epsilon),
  reproducibility, progress callbacks, and a run folder written and read back.
- A saved run's policy (20 episodes of the same configuration), its evaluation and a GIF
  of it; environments of the user's own module (``--env-module``); the one-line refusals
  of unusable spaces.
"""

from __future__ import annotations

import json
import sys

import gymnasium
import jax
import numpy as np
import pytest
from gymnasium import spaces

from rlsweep import make_config
from rlsweep.algos import reinforce
from rlsweep.analysis.stats import mean_ci
from rlsweep.config import ConfigError
from rlsweep.engine.host import HostPopulation
from rlsweep.engine.population import ChunkInfo, Population
from rlsweep.envs.gym_eval import evaluate_gymnasium
from rlsweep.envs.gym_host import check_gym_env, import_env_modules
from rlsweep.evaluate import evaluate_run, gif_frame_ms, record_video
from rlsweep.experiment import RunResult, load_run, save_run, summarise
from rlsweep.policy import greedy_policy

CARTPOLE = dict(
    baseline="td0",
    hidden_dim=64,
    lr_policy=0.00228,
    lr_value=0.002119,
    episodes=150,
    seeds=4,
    eval_episodes=0,
)
LEARNED = 100.0
SEEDS = [0, 1, 2, 3]


def as_run(cfg, res) -> RunResult:
    """A RunResult from a PopulationResult, as ``experiment.train_together`` builds it."""
    idx = list(range(len(res.seeds)))
    r = RunResult(
        config=cfg,
        seeds=list(res.seeds),
        returns=res.returns,
        lengths=res.lengths,
        end_steps=res.end_steps,
        metrics=res.metrics,
        params=[res.member_params(i) for i in idx],
        eval_returns=None,
        summary={},
        diverged=res.diverged,
    )
    r.summary = summarise(
        r,
        episodes_done=res.episodes_done,
        total_steps=res.total_steps,
        compile_time=res.compile_time_s,
        train_time=res.train_time_s,
        eval_time=0.0,
        wall_time=res.compile_time_s + res.train_time_s,
        complete=res.complete,
    )
    return r


def _host_run(**changes):
    cfg = make_config("reinforce", backend="host", **{**CARTPOLE, **changes})
    pop = HostPopulation([cfg] * 4, SEEDS)
    return cfg, pop, pop.run()


@pytest.fixture(scope="module")
def cartpole_learned():
    return _host_run()


@pytest.fixture(scope="module")
def cartpole_host():
    """A short run of the same configuration: what saving, loading and filming need."""
    return _host_run(episodes=20)


@pytest.fixture(scope="module")
def cartpole_saved(cartpole_host, tmp_path_factory):
    cfg, pop, res = cartpole_host
    path = tmp_path_factory.mktemp("runs") / "cartpole-host"
    save_run(as_run(cfg, res), path, plot=False)
    return path


# --------------------------------------------------------------------------------------
# (1) the host path learns CartPole-v1 as the fused path does
# --------------------------------------------------------------------------------------


@pytest.mark.slow  # about a minute: 150 episodes x 4 seeds on each engine
def test_host_learns_cartpole_as_the_fused_engine_does(cartpole_learned):
    cfg, pop, host = cartpole_learned
    fused = Population([cfg] * 4, SEEDS).run()
    for res in (host, fused):
        assert res.complete and not res.diverged.any()
        assert (res.episodes_done == cfg.episodes).all()
    # the same per-episode metrics; the gradient-variance probe is the fused engine's only
    probe = set(reinforce.GRAD_VAR_METRICS)
    assert sorted(host.metrics) == sorted(set(fused.metrics) - probe)
    assert sorted(host.metrics) == [
        "diagnostics/adv_mean", "diagnostics/adv_std", "diagnostics/entropy",
        "diagnostics/grad_norm", "diagnostics/v_start", "losses/policy_loss",
        "losses/value_loss",
    ]  # fmt: skip
    for k in host.metrics:
        both = np.stack([host.metrics[k], fused.metrics[k]])
        assert np.isfinite(both).all(), k
    # the diagnostics read as they should: entropy within [0, log 2], norms positive
    ent = fused.metrics["diagnostics/entropy"]
    assert (ent > 0).all() and (ent <= np.log(2) + 1e-6).all()
    assert (fused.metrics["diagnostics/grad_norm"] > 0).all()
    # at episode 150 the probe has measured three times (every 50th episode)
    assert (
        np.isfinite(fused.metrics["diagnostics/grad_var_baseline"]).sum(axis=1).tolist() == [3] * 4
    )
    for v in host.metrics.values():
        assert np.isfinite(v).all()
    # per-episode records are consistent: lengths add up to the end steps
    np.testing.assert_array_equal(np.cumsum(host.lengths, axis=1), host.end_steps)
    assert (host.lengths >= 1).all() and (host.lengths <= 500).all()
    np.testing.assert_array_equal(host.returns, host.lengths)  # CartPole: +1 per step

    h, f = host.returns[:, -20:].mean(axis=1), fused.returns[:, -20:].mean(axis=1)
    h_ci, f_ci = mean_ci(h), mean_ci(f)
    msg = f"host {h.mean():.1f} CI {h_ci}, fused {f.mean():.1f} CI {f_ci}"
    assert h.mean() > LEARNED and f.mean() > LEARNED, msg
    assert h_ci[0] <= f_ci[1] and f_ci[0] <= h_ci[1], msg  # the CIs overlap
    assert host.returns[:, :20].mean() < 60  # it did start from a poor policy


# --------------------------------------------------------------------------------------
# (2) MountainCar-v0 on the host engine (``backend = "host"``; gymnax has a port too)
# --------------------------------------------------------------------------------------

MOUNTAINCAR = dict(
    env="MountainCar-v0",
    backend="host",
    hidden_dim=32,
    batch_size=32,
    buffer_size=1000,
    max_steps=50,
    episodes=4,
    seeds=2,
    epsilon_decay=0.99,
    eval_episodes=0,
)


def test_mountaincar_dqn_truncation_schedule_and_run_folder(tmp_path):
    cfg = make_config("dqn", **MOUNTAINCAR)
    pop = HostPopulation([cfg] * 2, [0, 1])
    assert pop.max_steps == 50  # min(max_steps, the spec's 200)
    infos: list[ChunkInfo] = []
    state = pop.init()
    res = pop.run(carry=state, on_chunk=infos.append, initial_budget=10, chunk_seconds=0.05)
    assert res.complete and not res.diverged.any()
    assert res.extra["backend"] == "host"
    # chunks: the first one is 10 environment steps; the last one sees everything
    assert len(infos) == res.chunks >= 2
    np.testing.assert_array_equal(infos[0].total_steps, [10, 10])
    np.testing.assert_array_equal(infos[-1].episodes_done, [4, 4])
    # truncation at 50 steps; MountainCar never reaches the flag in 50 steps
    np.testing.assert_array_equal(res.lengths, np.full((2, 4), 50))
    np.testing.assert_array_equal(res.end_steps, np.tile([50, 100, 150, 200], (2, 1)))
    np.testing.assert_array_equal(res.returns, np.full((2, 4), -50.0))
    np.testing.assert_array_equal(res.total_steps, [200, 200])
    # one update per step from the step that brings the buffer to 32 transitions:
    # 19 in the first episode, then 50 per episode; epsilon decays once per update
    n_updates = 19 + 50 * np.arange(4)
    np.testing.assert_allclose(
        res.metrics["charts/epsilon"], np.tile(0.99**n_updates, (2, 1)), rtol=1e-4
    )
    td = res.metrics["losses/td_loss"]
    assert np.isfinite(td).all() and (td > 0).all()

    # the replay buffer holds the TRUE final observation of each truncated episode
    buf = jax.device_get(state.agents.replay)
    env = gymnasium.make("MountainCar-v0").unwrapped
    for i in range(2):
        assert int(buf.size[i]) == 200
        obs, nxt = buf.data.obs[i, :200], buf.data.next_obs[i, :200]
        assert (buf.data.terminated[i, :200] == 0).all()
        inside = np.setdiff1d(np.arange(199), [49, 99, 149])
        np.testing.assert_array_equal(nxt[inside], obs[inside + 1])
        for t in (49, 99, 149, 199):
            env.reset()
            env.state = obs[t].astype(np.float64)
            expected, *_ = env.step(int(buf.data.action[i, t]))
            np.testing.assert_allclose(nxt[t], expected, atol=1e-6)
        for t in (49, 99, 149):  # ... and the next episode starts from a reset state
            assert not np.allclose(nxt[t], obs[t + 1])
            assert -0.6 <= obs[t + 1, 0] <= -0.4 and obs[t + 1, 1] == 0.0

    # reproducible: the same population again gives the same numbers
    again = HostPopulation([cfg] * 2, [0, 1]).run()
    np.testing.assert_array_equal(again.metrics["losses/td_loss"], td)
    for a, b in zip(jax.tree.leaves(again.params), jax.tree.leaves(res.params)):
        np.testing.assert_array_equal(a, b)
    assert len(set(again.extra["env_seeds"])) == 2  # each member its own Gymnasium seed

    # a normal run folder, read back
    run = as_run(cfg, res)
    path = save_run(run, tmp_path / "mc", plot=True)
    for name in ("config.toml", "episodes.csv", "summary.json", "curve.png"):
        assert (path / name).is_file()
    loaded = load_run(path)
    assert loaded.config == cfg and loaded.config.backend == "host"
    np.testing.assert_array_equal(loaded.returns, res.returns)
    np.testing.assert_array_equal(loaded.metrics["losses/td_loss"], td)
    assert loaded.summary["mean_regret"] is None and loaded.summary["g_max"] is None


def test_progress_callbacks_tensorboard_and_stop(tmp_path):
    from rlsweep.monitor import TensorBoardLogger, read_tensorboard_scalars

    cfg = make_config("dqn", **MOUNTAINCAR)
    pop = HostPopulation([cfg] * 2, [0, 1])
    res = pop.run(should_stop=lambda: True, initial_budget=60)
    assert not res.complete and res.chunks == 1
    np.testing.assert_array_equal(res.episodes_done, [1, 1])
    tb = TensorBoardLogger(tmp_path, [0, 1], "mc")
    pop.run(on_chunk=tb, chunk_seconds=0.05)
    tb.close()
    scalars = read_tensorboard_scalars(tmp_path / "mc" / "seed_1")
    assert [s for s, _ in scalars["charts/episodic_return"]] == [50, 100, 150, 200]
    assert len(scalars["losses/td_loss"]) == len(scalars["charts/epsilon"]) == 4


def test_train_mountaincar_through_the_experiment_api():
    from rlsweep.experiment import train

    cfg = make_config("dqn", **{**MOUNTAINCAR, "eval_episodes": 2})
    result = train(cfg)
    assert result.complete
    assert result.returns.shape == (2, 4) and result.eval_returns.shape == (2, 2)
    np.testing.assert_array_equal(evaluate_run(result, episodes=2), result.eval_returns)


# --------------------------------------------------------------------------------------
# (3) save / load round trip: the loaded policy acts exactly as the trained one
# --------------------------------------------------------------------------------------


@pytest.mark.xdist_group("cartpole-host")  # one worker builds the fixture once
def test_saved_policy_acts_exactly_as_the_trained_one(cartpole_host, cartpole_saved):
    cfg, pop, res = cartpole_host
    loaded = load_run(cartpole_saved)
    assert loaded.config == cfg and loaded.seeds == SEEDS
    np.testing.assert_array_equal(loaded.returns, res.returns)
    rng = np.random.default_rng(0)
    obs = (rng.normal(size=(512, 4)) * [1.0, 1.5, 0.1, 1.5]).astype(np.float32)
    trained = np.asarray(pop.greedy_fn()(res.params, np.broadcast_to(obs, (4, 512, 4))))
    assert len(np.unique(trained)) == 2  # the observations exercise both actions
    for i, seed in enumerate(SEEDS):
        act = loaded.policy(seed)
        np.testing.assert_array_equal(act(obs), trained[i])
        assert act(obs[7]) == trained[i, 7]
    # the evaluation of the loaded run is the one train_together runs after training
    greedy = pop.greedy_fn()
    expected = evaluate_gymnasium("CartPole-v1", lambda o: greedy(res.params, o), SEEDS, 3)
    np.testing.assert_array_equal(evaluate_run(loaded, episodes=3), expected)
    np.testing.assert_array_equal(evaluate_run(loaded, seed=2, episodes=3), expected[2])
    with pytest.raises(ConfigError, match="not a seed of this run"):
        evaluate_run(loaded, seed=9)


# --------------------------------------------------------------------------------------
# (4) a GIF of a greedy episode
# --------------------------------------------------------------------------------------


@pytest.mark.xdist_group("cartpole-host")  # one worker builds the fixture once
def test_gif_video(cartpole_saved, tmp_path, monkeypatch):
    from PIL import Image, ImageSequence

    run = load_run(cartpole_saved)
    # its first evaluation episode, cut at 40 steps: CartPole's return is its length
    length = int(evaluate_run(run, seed=1, episodes=1, max_steps=40)[0])
    path = tmp_path / "cartpole.gif"
    frames = record_video(run, 1, path, max_steps=40)
    assert frames == length + 1
    with Image.open(path) as im:
        assert im.size == (600, 400)
        durations, stored = [], []
        for f in ImageSequence.Iterator(im):
            durations.append(f.info["duration"])
            stored.append(np.asarray(f.convert("RGB")))
    # the encoder merges identical consecutive frames (summing their durations), so the
    # play time counts the frames: one per step, and the reset frame
    assert sum(durations) == frames * gif_frame_ms(50)
    assert 2 <= len(stored) <= frames
    for f in stored:  # not blank: a white background with the cart and pole drawn on it
        assert f.std() > 5 and len(np.unique(f.reshape(-1, 3), axis=0)) > 2
    assert not np.array_equal(stored[0], stored[-1])

    with pytest.raises(ConfigError, match=r"must end in \.gif or \.mp4"):
        record_video(run, 1, tmp_path / "cartpole.avi")
    monkeypatch.setitem(sys.modules, "imageio", None)  # as if it were not installed
    with pytest.raises(ConfigError, match=r"rlsweep\[video\]"):
        record_video(run, 1, tmp_path / "cartpole.mp4")
    assert not (tmp_path / "cartpole.mp4").exists()


# --------------------------------------------------------------------------------------
# (5) environments of the user's module; refusals
# --------------------------------------------------------------------------------------


class ImageObsEnv(gymnasium.Env):
    """Image observations (4 x 4 x 2, uint8); reward 1 for the action that says whether the
    top-left pixel is bright; five steps."""

    observation_space = spaces.Box(0, 255, (4, 4, 2), np.uint8)
    action_space = spaces.Discrete(2)

    def _obs(self):
        self.image = self.np_random.integers(0, 256, (4, 4, 2), dtype=np.uint8)
        return self.image

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        reward = float(action == int(self.image[0, 0, 0] > 127))
        self.t += 1
        return self._obs(), reward, self.t >= 5, False, {}


class DictObsEnv(gymnasium.Env):
    observation_space = spaces.Dict({"position": spaces.Box(-1.0, 1.0, (2,))})
    action_space = spaces.Discrete(2)


class MultiDiscreteEnv(gymnasium.Env):
    observation_space = spaces.Box(-1.0, 1.0, (2,))
    action_space = spaces.MultiDiscrete([2, 3])


class UnboundedBoxEnv(gymnasium.Env):
    observation_space = spaces.Box(-1.0, 1.0, (2,))
    action_space = spaces.Box(-np.inf, np.inf, (3,))


for _id, _cls in (
    ("rlsweep-test/ImageObs-v0", ImageObsEnv),
    ("rlsweep-test/DictObs-v0", DictObsEnv),
    ("rlsweep-test/MultiDiscrete-v0", MultiDiscreteEnv),
    ("rlsweep-test/UnboundedBox-v0", UnboundedBoxEnv),
):
    if _id not in gymnasium.registry:
        gymnasium.register(_id, entry_point=_cls)

NEEDS = "rlsweep's agents need a Box observation space and a Discrete or Box action space"


@pytest.mark.parametrize(
    "env_id, message",
    [
        (
            "Pendulum-v1",
            "env='Pendulum-v1' has a continuous (Box) action space, shape (1,); {algo} needs "
            "a Discrete one (ppo and sac take it)",
        ),
        (
            "rlsweep-test/DictObs-v0",
            f"env='rlsweep-test/DictObs-v0' has a Dict observation space; {NEEDS}",
        ),
        (
            "rlsweep-test/MultiDiscrete-v0",
            f"env='rlsweep-test/MultiDiscrete-v0' has a MultiDiscrete action space; {NEEDS}",
        ),
        (
            "rlsweep-test/UnboundedBox-v0",
            "env='rlsweep-test/UnboundedBox-v0' has a Box action space of shape (3,) with "
            "bounds [-inf, inf]; rlsweep's continuous agents need a bounded box",
        ),
        (
            "MountainCar-v1",
            "env='MountainCar-v1' is not a registered Gymnasium environment; did you mean "
            "'MountainCar-v0'?",
        ),
    ],
)
def test_unusable_environments_are_refused_in_one_line(env_id, message):
    with pytest.raises(ConfigError) as e:
        check_gym_env(env_id, "dqn")
    assert str(e.value) == message.format(algo="'dqn'")
    with pytest.raises(ConfigError) as e:
        HostPopulation([make_config("reinforce", env=env_id, backend="host")], [0])
    assert str(e.value) == message.format(algo="'reinforce'") and "\n" not in message


def test_image_observations_are_flattened_and_a_cnn_sees_their_shape():
    info = check_gym_env("rlsweep-test/ImageObs-v0", "dqn")
    assert (info.obs_dim, info.obs_shape, info.n_actions) == (32, (4, 4, 2), 2)
    cfg = make_config(
        "dqn", env="rlsweep-test/ImageObs-v0", backend="host", torso="cnn", hidden_dim=16,
        batch_size=8, buffer_size=100, episodes=20, epsilon_decay=0.9, eval_episodes=0,
    )  # fmt: skip
    pop = HostPopulation([cfg], [0])
    assert pop.program.static.obs_shape == (4, 4, 2)
    res = pop.run()
    assert res.complete and (res.lengths == 5).all()
    assert "conv" in str(jax.tree.structure(res.params)).lower()
    obs = np.random.default_rng(0).integers(0, 256, (1, 7, 32)).astype(np.float32)
    actions = np.asarray(pop.greedy_fn()(res.params, obs))
    assert set(np.unique(actions)) <= {0, 1}
    # a saved policy takes one image, a batch of images, or flat observations alike
    policy = greedy_policy(cfg, res.member_params(0))
    images = obs[0].reshape(7, 4, 4, 2)
    assert policy(images[3]) == actions[0, 3] and isinstance(policy(images[3]), int)
    np.testing.assert_array_equal(policy(images), actions[0])
    np.testing.assert_array_equal(policy(obs[0]), actions[0])


USER_MODULE = '''
import gymnasium
import numpy as np
from gymnasium import spaces


class Shifted(gymnasium.Env):
    """Actions are 5, 6, 7 (Discrete(3, start=5)); four steps; reward 1 for action 6."""

    observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = spaces.Discrete(3, start=5)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        if action not in (5, 6, 7):
            raise ValueError(f"action {action!r} is not in the action space")
        self.t += 1
        obs = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        return obs, float(action == 6), self.t >= 4, False, {}


gymnasium.register("rlsweep-test/Shifted-v0", entry_point=Shifted)
'''


def test_env_module_registers_a_trainable_environment(tmp_path, monkeypatch):
    (tmp_path / "rlsweep_user_envs.py").write_text(USER_MODULE)
    (tmp_path / "rlsweep_broken_envs.py").write_text("raise RuntimeError('boom')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError, match="^--env-module 'rlsweep_no_such_module' cannot be"):
        import_env_modules(["rlsweep_no_such_module"])
    with pytest.raises(ConfigError) as e:
        import_env_modules(["rlsweep_broken_envs"])
    assert (
        str(e.value) == "--env-module 'rlsweep_broken_envs' cannot be imported: RuntimeError: boom"
    )

    import_env_modules(["rlsweep_user_envs"])
    info = check_gym_env("rlsweep-test/Shifted-v0", "reinforce")
    assert (info.obs_dim, info.n_actions, info.action_start) == (3, 3, 5)
    cfg = make_config(
        "reinforce", env="rlsweep-test/Shifted-v0", backend="host", hidden_dim=8, episodes=6
    )
    pop = HostPopulation([cfg, cfg.replace(lr_policy=0.01)], [0, 0])
    res = pop.run()  # the environment raises on an action outside {5, 6, 7}
    assert res.complete
    np.testing.assert_array_equal(res.lengths, np.full((2, 6), 4))
    assert ((res.returns >= 0) & (res.returns <= 4)).all()
    # same seed, different learning rates: the same first episode, then they differ
    assert res.returns[0, 0] == res.returns[1, 0]
    obs = np.zeros((2, 5, 3), np.float32)
    assert set(np.unique(np.asarray(pop.greedy_fn()(res.params, obs)))) <= {5, 6, 7}

    # padded with frozen phantom members (as Population's pad_to): the same two runs
    padded = HostPopulation([cfg, cfg.replace(lr_policy=0.01)], [0, 0], pad_to=4)
    assert padded.size == 2 and padded.padded_size == 4
    res4 = padded.run()
    assert res4.returns.shape == (2, 6) and res4.total_steps.shape == (2,)
    np.testing.assert_array_equal(res4.returns, res.returns)
    np.testing.assert_array_equal(res4.end_steps, res.end_steps)
    for a, b in zip(jax.tree.leaves(res4.params), jax.tree.leaves(res.params)):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_cli_train_and_eval_on_a_task_without_a_port(tmp_path, capsys):
    from rlsweep.cli import main

    out = tmp_path / "mc"
    assert (
        main(
            [
                "train",
                "--algo",
                "dqn",
                "--env",
                "MountainCar-v0",
                "--backend",
                "host",
                "--episodes",
                "2",
                "--seeds",
                "1",
                "--hidden-dim",
                "16",
                "--batch-size",
                "16",
                "--max-steps",
                "60",
                "--eval-episodes",
                "2",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    assert (out / "summary.json").is_file() and (out / "params" / "seed_0.npz").is_file()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["program"]["engine"] == "host"
    capsys.readouterr()
    gif = tmp_path / "mc.gif"
    assert (
        main(["eval", str(out), "--episodes", "2", "--max-steps", "30", "--video", str(gif)]) == 0
    )
    printed = capsys.readouterr().out
    assert "-30" in printed  # MountainCar: -1 per step, cut at 30 steps
    assert gif.read_bytes()[:6] in (b"GIF89a", b"GIF87a")


# A fresh interpreter, started outside the module's folder, as the `rlsweep` command is:
# the module is found from the current directory, never from the test's sys.path.
RERUN_SCRIPT = r"""
import sys
from pathlib import Path
import numpy as np
from rlsweep.cli import main
from rlsweep.experiment import load_run

run = Path("run")
assert main(["eval", str(run), "--episodes", "1"]) == 0
policy = load_run(run).policy()
print("action", policy(np.zeros(3, np.float32)))
assert main(["train", "--config", str(run / "config.toml"), "--out", "again", "--quiet"]) == 0
"""


def test_a_run_folder_reruns_and_evaluates_its_own_environment_module(tmp_path, monkeypatch):
    import subprocess

    from rlsweep.cli import main

    (tmp_path / "rlsweep_user_envs2.py").write_text(
        USER_MODULE.replace("rlsweep-test/Shifted-v0", "rlsweep-test/Shifted2-v0")
    )
    monkeypatch.chdir(tmp_path)
    argv = ["train", "--algo", "reinforce", "--env", "rlsweep-test/Shifted2-v0"]
    argv += ["--env-module", "rlsweep_user_envs2", "--hidden-dim", "8", "--episodes", "5"]
    argv += ["--seeds", "2", "--eval-episodes", "2", "--out", "run", "--quiet"]
    assert main(argv) == 0
    config = (tmp_path / "run" / "config.toml").read_text()
    assert 'env_modules = [\n    "rlsweep_user_envs2",\n]' in config

    script = tmp_path / "elsewhere" / "rerun.py"
    script.parent.mkdir()
    script.write_text(RERUN_SCRIPT)
    done = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert "seed 1: " in done.stdout and "action " in done.stdout
    action = int(done.stdout.split("action ")[1].split()[0])
    assert action in (5, 6, 7)  # the environment's own action labels (Discrete(3, start=5))
    # the rerun from config.toml alone is the same run, episode by episode
    first = (tmp_path / "run" / "episodes.csv").read_text()
    assert (tmp_path / "again" / "episodes.csv").read_text() == first
    assert (tmp_path / "again" / "config.toml").read_text() == config

    # a recorded module that cannot be imported: one line that names it, nothing lost
    (tmp_path / "run" / "config.toml").write_text(
        config.replace("rlsweep_user_envs2", "rlsweep_gone_envs")
    )
    assert main(["eval", "run", "--episodes", "1"]) == 2
    assert (tmp_path / "run" / "episodes.csv").read_text() == first


# --------------------------------------------------------------------------------------
# (6) Gymnasium's MuJoCo tasks, where the mujoco extra is installed
# --------------------------------------------------------------------------------------


def test_ppo_learns_halfcheetah_on_the_host_engine_and_resumes_it_exactly(tmp_path):
    """HalfCheetah-v5, PPO's Gaussian policy, 2 seeds x 40 episodes of 1,000 steps: each
    seed's last 10 episodes beat its first 10 by 100 (the random policy scores about -300;
    docs/benchmarks.md has 200 episodes), and a run stopped and resumed again and again
    replays MuJoCo to the same episodes."""
    pytest.importorskip("mujoco")
    from test_checkpoint import train_in_pieces

    info = check_gym_env("HalfCheetah-v5", "ppo")
    assert (info.n_actions, info.action_dim, info.obs_dim) == (0, 6, 17)
    with pytest.raises(ConfigError, match="'dqn' needs a Discrete one"):
        check_gym_env("HalfCheetah-v5", "dqn")
    cfg = make_config("ppo", env="HalfCheetah-v5", max_steps=1000, episodes=40, seeds=2)
    res = HostPopulation([cfg] * 2, [0, 1]).run()
    assert res.complete and (res.lengths == 1000).all()
    first, last = res.returns[:, :10].mean(axis=1), res.returns[:, -10:].mean(axis=1)
    assert (last > first + 100).all(), (first, last)

    short = cfg.replace(max_steps=50, episodes=24, seeds=1, num_envs=2)
    run, pieces = train_in_pieces(short, tmp_path / "ckpt", chunk_seconds=0.05)
    whole = HostPopulation([short], [0]).run()
    assert pieces > 2
    np.testing.assert_array_equal(run.returns[0], whole.returns[0])
