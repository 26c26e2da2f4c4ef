"""End to end: ``rlsweep train`` writes a complete run folder; plot, load, TensorBoard."""

import csv
import json
import subprocess

import numpy as np
import pytest
from helpers import cli, finish_compiles_ahead

from rlsweep.cli import main
from rlsweep.experiment import load_run
from rlsweep.monitor import read_tensorboard_scalars

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from rlsweep.engine import population as P

    # as in a fresh `rlsweep train` process, the program compiles or loads (other tests in
    # this process may hold it in memory, a run that then records no compile time)
    finish_compiles_ahead()
    P._PROGRAMS.clear()
    root = tmp_path_factory.mktemp("runs")
    out, tb = root / "run", root / "tb"
    code = main(
        [
            "train",
            "--algo",
            "reinforce",
            "--baseline",
            "td0",
            "--episodes",
            "25",
            "--seeds",
            "2",
            "--seed",
            "3",
            "--hidden-dim",
            "32",
            "--lr-policy",
            "0.005",
            "--eval-episodes",
            "3",
            "--out",
            str(out),
            "--tensorboard",
            str(tb),
            "--quiet",
        ]
    )
    assert code == 0
    return out, tb


def test_run_folder_contents(run_dir):
    out, _ = run_dir
    assert sorted(p.name for p in out.iterdir()) == [
        "config.toml",
        "curve.png",
        "episodes.csv",
        "eval.csv",
        "params",
        "summary.json",
    ]
    assert not list(out.rglob("*.tmp"))  # atomic writes leave no temporary files
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 25
    assert {r["seed"] for r in rows} == {"3", "4"}
    for seed in ("3", "4"):
        mine = [r for r in rows if r["seed"] == seed]
        lengths = [int(r["length"]) for r in mine]
        # CartPole: return == length; env_step is the running sum of lengths
        assert [float(r["return"]) for r in mine] == [float(n) for n in lengths]
        assert [int(r["env_step"]) for r in mine] == np.cumsum(lengths).tolist()
        assert [int(r["episode"]) for r in mine] == list(range(1, 26))
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and s["seeds"] == [3, 4] and s["algo"] == "reinforce"
    per_seed_last = [p["mean_return_last25"] for p in s["per_seed"]]
    returns = np.array([[float(r["return"]) for r in rows if r["seed"] == k] for k in ("3", "4")])
    np.testing.assert_allclose(per_seed_last, returns.mean(1), rtol=1e-6)
    np.testing.assert_allclose(s["mean_regret"], (500 - returns).sum(1).mean(), rtol=1e-6)
    assert s["eval"]["episodes_per_seed"] == 3
    assert s["env_steps"] == sum(int(r["length"]) for r in rows)
    assert s["env_steps_per_s"] > 0 and s["compile_time_s"] > 0 and s["wall_time_s"] > 0
    assert {"jax", "flax", "optax", "gymnax", "gymnasium"} <= set(s["versions"])
    assert (out / "curve.png").read_bytes()[:8] == PNG
    assert sorted(p.name for p in (out / "params").iterdir()) == ["seed_3.npz", "seed_4.npz"]


def test_load_run_and_policy_round_trip(run_dir):
    import gymnasium

    out, _ = run_dir
    run = load_run(out)
    assert run.config.baseline == "td0" and run.config.hidden_dim == 32
    assert run.returns.shape == (2, 25) and run.complete
    # the saved greedy policy reproduces the recorded Gymnasium evaluation exactly
    from rlsweep.envs.gym_eval import eval_seed

    for i, seed in enumerate(run.seeds):
        act = run.policy(seed)
        env = gymnasium.make("CartPole-v1")
        for j in range(3):
            obs, _ = env.reset(seed=eval_seed(seed, j))
            total, done = 0.0, False
            while not done:
                obs, r, term, trunc, _ = env.step(act(obs))
                total += r
                done = term or trunc
            assert total == run.eval_returns[i, j]


def test_config_reruns_identically(run_dir, tmp_path):
    out, _ = run_dir
    out2 = tmp_path / "again"
    assert main(["train", "--config", str(out / "config.toml"), "--out", str(out2), "--quiet"]) == 0
    assert (out2 / "episodes.csv").read_text() == (out / "episodes.csv").read_text()
    # rerunning into a folder that holds this finished run reuses it, retraining nothing
    before = (out2 / "summary.json").stat().st_mtime_ns
    assert main(["train", "--config", str(out / "config.toml"), "--out", str(out2), "--quiet"]) == 0
    assert (out2 / "summary.json").stat().st_mtime_ns == before


def test_tensorboard_events(run_dir):
    _, tb = run_dir
    scalars = read_tensorboard_scalars(tb)
    assert {
        "charts/episodic_return",
        "charts/episodic_length",
        "losses/policy_loss",
        "losses/value_loss",
    } <= set(scalars)
    assert len(scalars["charts/episodic_return"]) == 2 * 25
    seeds = sorted(p.name for p in next(tb.iterdir()).iterdir())
    assert seeds == ["seed_3", "seed_4"]


def test_plot_command(run_dir, tmp_path):
    out, _ = run_dir
    png = tmp_path / "cmp.png"
    assert main(["plot", str(out), str(out), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == PNG
    from PIL import Image

    w, h = Image.open(png).size
    assert w > 400 and h > 300


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--algo", "dqn", "--lr", "-0.1"], "lr=-0.1 is out of range"),
        (["--algo", "dqn", "--env", "NoSuchEnv-v0"], "env='NoSuchEnv-v0' is not a registered"),
        (["--algo", "dqn", "--env", "Pendulum-v1"], "has a continuous (Box) action space"),
        (["--algo", "dqn", "--env", "Taxi-v4", "--backend", "fused"], "has no JAX environment"),
        (["--algo", "dqn", "--env", "NoSuchEnv-v0", "--backend", "fused"], "is neither a gymnax"),
        (["--algo", "ppo", "--env", "brax/no-such-task"], "is not a Brax task here"),
        (["--algo", "dqn", "--lr-policy", "0.1"], "--lr-policy does not apply to algo 'dqn'"),
        (["--algo", "reinforce", "--batch-size", "32"], "--batch-size does not apply"),
        (["--algo", "dqn", "--batch-size", "64", "--buffer-size", "10"], "batch_size=64 is larger"),
        (["--config", "MISSING.toml"], "does not exist"),
        ([], "choose an algorithm"),
        (["--algo", "dqn", "--gamma", "0"], "gamma=0.0 is out of range"),
        (["--algo", "dqn", "--gamma", "1.01"], "gamma=1.01 is out of range"),
        (["--algo", "dqn", "--epsilon-decay", "1.5"], "epsilon_decay=1.5 is out of range"),
        (
            ["--algo", "dqn", "--epsilon-min", "0.5", "--epsilon-start", "0.1"],
            "epsilon_min=0.5 is above epsilon_start=0.1",
        ),
        (["--algo", "dqn", "--episodes", "0"], "episodes=0 is out of range"),
        (["--algo", "dqn", "--seeds", "0"], "seeds=0 is out of range"),
        (["--algo", "dqn", "--target-update", "0"], "target_update=0 is out of range"),
        (["--algo", "dqn", "--train-freq", "0"], "train_freq=0 is out of range"),
        (["--algo", "dqn", "--max-steps", "0"], "max_steps=0 is out of range"),
        (["--algo", "dqn", "--hidden-dim", "1"], "hidden_dim=1 is out of range"),
        (["--algo", "dqn", "--eval-episodes", "-1"], "eval_episodes=-1 is out of range"),
        (["--algo", "reinforce", "--lr-value", "0"], "lr_value=0.0 is out of range"),
        (["--algo", "reinforce", "--lr-policy", "nan"], "lr_policy=nan must be a finite"),
        (["--algo", "dqn", "--env", "CartPol-v1"], "did you mean 'CartPole-v1'?"),
        (["--algo", "dqn", "--env-module", "no_such_module_xyz"], "no_such_module_xyz"),
        (["--preset", "cartpole-dqn-mena"], "unknown preset 'cartpole-dqn-mena'; did you mean"),
        (["--preset", "cartpole-dqn-mean", "--algo", "reinforce"], "contradicts algo='dqn'"),
        (["--config", "@BAD_TOML"], "is not valid TOML"),
        (["--config", "@UNKNOWN_KEY"], "unknown key 'learning_rate' for algo 'dqn'"),
        (["--config", "@TABLE"], "unexpected table [dqn]"),
        (["--config", "@WRONG_TYPE"], "batch_size='64' is not an integer"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, argv, message):
    files = {
        "@BAD_TOML": "algo = 'dqn'\nlr = = 1\n",
        "@UNKNOWN_KEY": "algo = 'dqn'\nlearning_rate = 0.1\n",
        "@TABLE": "algo = 'dqn'\n[dqn]\nlr = 0.1\n",
        "@WRONG_TYPE": "algo = 'dqn'\nbatch_size = '64'\n",
    }
    for i, a in enumerate(argv):
        if a in files:
            path = tmp_path / f"{a[1:]}.toml"
            path.write_text(files[a])
            argv = [*argv[:i], str(path), *argv[i + 1 :]]
    out = tmp_path / "out"
    code = main(["train", *argv, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_existing_run_folder_is_not_touched(run_dir, tmp_path, capsys):
    out, _ = run_dir
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    code = main(["train", "--algo", "reinforce", "--episodes", "3", "--out", str(out), "--quiet"])
    assert code == 2 and "already holds another run" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_console_script_malformed_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("algo = 'dqn'\nlr = \n")
    p = subprocess.run(
        cli("train", "--config", str(bad)),
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2 and "is not valid TOML" in p.stderr


@pytest.mark.parametrize("command", ["train", "tune"])
def test_the_help_of_one_algorithm_lists_its_own_options(command, capsys):
    """``--algo ppo --help`` shows PPO's options and no other algorithm's; without
    ``--algo`` every algorithm's, each marked with the algorithms it belongs to."""

    def help_of(*argv):
        with pytest.raises(SystemExit) as e:
            main([command, *argv, "--help"])
        assert e.value.code == 0
        return capsys.readouterr().out

    ppo, dqn, every = help_of("--algo", "ppo"), help_of("--algo=dqn"), help_of()
    assert "--clip-coef" in ppo and "--lr-policy" not in ppo and "--epsilon-decay" not in ppo
    assert "--epsilon-decay" in dqn and "--clip-coef" not in dqn
    assert all(o in every for o in ("--clip-coef", "--lr-policy", "--epsilon-decay"))
    assert "--seeds" in ppo and "--episodes" in dqn  # the run's options stay
