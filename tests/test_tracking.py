"""Weights & Biases tracking, read back from offline run files; ``rlsweep runs`` and
``load_runs``, checked against the run folders and ``rlsweep compare``."""

import csv
import io
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from rlsweep.cli import main
from rlsweep.monitor import read_tensorboard_scalars

pytest.importorskip("wandb")
from helpers import cli

from rlsweep.tracking import read_offline_run  # noqa: E402

TINY = ["--env", "CartPole-v1", "--seeds", "2", "--episodes", "12", "--eval-episodes", "2"]


def _offline_runs(root: Path) -> list[dict]:
    return [read_offline_run(f) for f in sorted((root / "wandb").glob("offline-run-*"))]


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    """One REINFORCE run on 2 seeds, logged to W&B (offline) and TensorBoard at once."""
    root = tmp_path_factory.mktemp("wandb")
    mp = pytest.MonkeyPatch()
    mp.setenv("WANDB_MODE", "offline")
    mp.setenv("WANDB_DIR", str(root))
    try:
        args = ["train", "--algo", "reinforce", *TINY, "--quiet", "--out", str(root / "run")]
        args += ["--tensorboard", str(root / "tb"), "--wandb", "rlsweep-test"]
        assert main(args) == 0
    finally:
        mp.undo()
    return root


@pytest.mark.xdist_group("wandb")
def test_train_logs_one_wandb_run_per_seed(tracked):
    runs = sorted(_offline_runs(tracked), key=lambda r: r["config"]["seed"])
    summary = json.loads((tracked / "run" / "summary.json").read_text())
    folder = next((tracked / "tb").iterdir()).name  # the rlsweep run name
    assert [r["config"]["seed"] for r in runs] == [0, 1]
    with open(tracked / "run" / "episodes.csv", newline="") as f:
        episodes = list(csv.DictReader(f))
    tb = read_tensorboard_scalars(tracked / "tb")
    for run, per_seed in zip(runs, summary["per_seed"]):
        s = per_seed["seed"]
        assert run["group"] == folder and run["name"] == f"{folder}/seed_{s}"
        assert run["job_type"] == "train"
        assert run["config"]["config_hash"] == summary["config_hash"]
        assert run["config"]["episodes"] == 12 and run["config"]["algo"] == "reinforce"
        # one point per episode, the TensorBoard keys, against env_step
        rows = [h for h in run["history"] if "charts/episodic_return" in h]
        assert len(rows) == 12
        keys = set().union(*rows) - {"_step", "_runtime", "_timestamp", "env_step"}
        assert keys == set(tb)
        mine = [e for e in episodes if int(e["seed"]) == s]
        assert [h["env_step"] for h in rows] == [int(e["env_step"]) for e in mine]
        assert [h["charts/episodic_return"] for h in rows] == pytest.approx(
            [float(e["return"]) for e in mine]
        )
        # the seed's final summary
        assert run["summary"]["regret"] == pytest.approx(per_seed["regret"])
        assert run["summary"]["eval_mean_return"] == pytest.approx(per_seed["eval_mean_return"])
        assert run["summary"]["complete"] is True


@pytest.mark.xdist_group("wandb")
def test_wandb_config_is_the_resolved_configuration(tracked):
    from rlsweep import from_dict
    from rlsweep.config import load_toml

    cfg = from_dict(load_toml(tracked / "run" / "config.toml")).to_dict()
    runs = _offline_runs(tracked)
    assert len(runs) == 2
    for run in runs:
        expected = {**cfg, "seed": run["config"]["seed"]}  # the seed is the W&B run's own
        assert {k: run["config"].get(k) for k in expected} == expected


@pytest.mark.slow  # about 35 s; train's and report's W&B runs are checked in the default suite
def test_tune_logs_one_wandb_run_per_trial(tmp_path, monkeypatch):
    import optuna

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    out = tmp_path / "t"
    args = ["tune", "--algo", "reinforce", "--trials", "2", "--seeds", "1", "--episodes", "4"]
    assert main([*args, "--out", str(out), "--quiet", "--wandb", "rlsweep-test"]) == 0
    study = optuna.load_study(
        study_name="reinforce-none-CartPole-v1", storage=f"sqlite:///{out / 'study.db'}"
    )
    # tune draws its own figures: a PNG, and Optuna's plotly figure with plotly.js inline
    assert (out / "parallel_coordinates.png").read_bytes()[:4] == b"\x89PNG"
    html = (out / "parallel_coordinates.html").read_text()
    assert '"type":"parcoords"' in html and 'src="http' not in html and len(html) > 1e6
    runs = {r["config"]["trial"]: r for r in _offline_runs(tmp_path)}
    assert sorted(runs) == [t.number for t in study.trials] == [0, 1]
    for t in study.trials:
        r = runs[t.number]
        assert r["job_type"] == "tune" and r["group"] == study.study_name
        assert {k: r["config"][k] for k in t.params} == t.params
        assert r["summary"]["regret"] == pytest.approx(t.value)


def _cli(args, env_extra, cwd):
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env.update(env_extra)
    return subprocess.run(
        cli(*args),
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
        timeout=300,
    )


def test_missing_wandb_or_failed_login_fails_before_training(tmp_path):
    run = ["train", "--algo", "reinforce", *TINY, "--quiet", "--wandb", "p"]
    # the extra not installed: a module that cannot be imported
    shadow = tmp_path / "shadow"
    shadow.mkdir()
    (shadow / "wandb.py").write_text("raise ImportError('no wandb here')\n")
    p = _cli([*run, "--out", str(tmp_path / "a")], {"PYTHONPATH": str(shadow)}, tmp_path)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [
        "rlsweep: error: --wandb needs the wandb package: pip install 'rlsweep[wandb]'"
    ]
    assert not (tmp_path / "a").exists()
    # installed, online, no API key anywhere: W&B refuses to log in
    home = tmp_path / "home"
    home.mkdir()
    env = {"HOME": str(home), "WANDB_CONFIG_DIR": str(home), "WANDB_MODE": "online"}
    p = _cli([*run, "--out", str(tmp_path / "b")], env, tmp_path)
    assert p.returncode == 2, p.stderr
    (line,) = [s for s in p.stderr.splitlines() if s.startswith("rlsweep:")]
    assert line.startswith("rlsweep: error: --wandb: cannot log in to W&B")
    assert "WANDB_MODE=offline" in line
    assert not (tmp_path / "b").exists()
    # the W&B options without --wandb
    assert main(["train", "--algo", "reinforce", "--wandb-group", "g"]) == 2


# ------------------------------------------------------------------------------------------
# rlsweep runs / load_runs
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_runs(tracked, tmp_path_factory):
    """The tracked REINFORCE run and a DQN run (other config keys), in nested folders;
    plus a run folder a killed process left without its summary."""
    root = tmp_path_factory.mktemp("runs")
    import shutil

    shutil.copytree(tracked / "run", root / "a" / "reinforce")
    dqn = ["train", "--algo", "dqn", *TINY, "--hidden-dim", "16", "--batch-size", "8", "--quiet"]
    assert main([*dqn, "--out", str(root / "b" / "deeper" / "dqn")]) == 0
    shutil.copytree(tracked / "run", root / "a" / "killed")
    (root / "a" / "killed" / "summary.json").unlink()
    return root


@pytest.mark.xdist_group("wandb")
def test_runs_table_matches_compare(two_runs, capsys):
    from rlsweep.analysis.compare import run_metrics
    from rlsweep.experiment import load_run

    assert main(["runs", str(two_runs), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in rows] == ["reinforce", "dqn"]  # sorted by path; no "killed"
    for r in rows:
        run = load_run(r["path"])
        m = run_metrics(run)
        assert (r["algo"], r["env"], r["seeds"], r["episodes"]) == (
            run.config.algo,
            "CartPole-v1",
            2,
            12,
        )
        assert r["precision"] == run.config.precision == "fp32"
        assert r["last100"] == pytest.approx(m.final.mean())
        assert r["iqm"] == pytest.approx(m.iqm)
        assert r["regret"] == pytest.approx(run.summary["mean_regret"])
        assert r["steps_per_s"] > 0 and r["date"].startswith("20")
    assert main(["runs", str(two_runs), "--csv", "--sort", "regret"]) == 0
    table = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    regrets = [float(t["regret"]) for t in table]
    assert regrets == sorted(regrets) and len(table) == 2
    assert main(["runs", str(two_runs)]) == 0
    text = capsys.readouterr().out.splitlines()
    assert text[0].split()[:5] == ["id", "algo", "variant", "env", "precision"] and len(text) == 3
    assert all("fp32" in line.split() for line in text[1:])
    assert main(["runs", str(two_runs / "nope")]) == 2
    assert main(["runs", str(two_runs), "--sort", "colour"]) == 2


@pytest.mark.xdist_group("wandb")
def test_load_runs_long_format(two_runs):
    import rlsweep

    df = rlsweep.load_runs(two_runs)
    assert set(df["run"]) == {"reinforce", "dqn"}
    for name in ("reinforce", "dqn"):
        sub = df[df["run"] == name]
        with open(Path(sub["path"].iloc[0]) / "episodes.csv", newline="") as f:
            episodes = list(csv.DictReader(f))
        assert len(sub) == len(episodes) == 24  # 2 seeds x 12 episodes
        assert sub["return"].tolist() == pytest.approx([float(e["return"]) for e in episodes])
        assert sub["env_step"].tolist() == [int(e["env_step"]) for e in episodes]
    # every config key is a column; a key one algorithm lacks is empty for the other's rows
    dqn, rf = df[df["algo"] == "dqn"], df[df["algo"] == "reinforce"]
    assert (dqn["hidden_dim"] == 16).all()
    assert rf["batch_size"].isna().all() and dqn["lr_policy"].isna().all()
    assert dqn["losses/td_loss"].notna().any() and rf["losses/td_loss"].isna().all()
    # the README's comparison, as printed there
    keys = ["env", "algo", "aggregation", "baseline"]
    late = df[df.episode > 6].groupby(keys, dropna=False)["return"].mean()
    assert len(late) == 2
    for (_, algo, _, _), value in late.items():
        assert value == pytest.approx(df[(df.algo == algo) & (df.episode > 6)]["return"].mean())
    cols = rlsweep.load_runs(two_runs, numpy=True)
    assert set(cols) == set(df.columns)
    assert np.array_equal(cols["return"], df["return"].to_numpy())


@pytest.mark.slow  # about 80 s; train_together's W&B hook, which report uses, runs by default
def test_report_logs_every_trained_run(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    args = ["report", "--quick", "--envs", "CartPole-v1", "--episodes", "2", "--seeds", "1"]
    args += ["--eval-episodes", "1", "--quiet", "--out", str(tmp_path / "rep")]
    assert main([*args, "--wandb", "rlsweep-test", "--wandb-group", "seed-report"]) == 0
    runs = _offline_runs(tmp_path)
    folders = sorted(p.name for p in (tmp_path / "rep" / "runs").iterdir() if p.is_dir())
    assert len(folders) == 4  # the four CartPole-v1 presets, one seed each
    assert sorted(r["config"]["rlsweep_run"] for r in runs) == folders
    assert {r["group"] for r in runs} == {"seed-report"}
    assert all(len([h for h in r["history"] if "env_step" in h]) == 2 for r in runs)
    # a rerun reuses the finished runs: nothing is trained, nothing logged again
    assert main([*args, "--wandb", "rlsweep-test"]) == 0
    assert len(_offline_runs(tmp_path)) == 4


def test_resumed_run_logs_every_episode_to_new_wandb_runs(tmp_path, monkeypatch):
    """Stopped at its first chunk boundary and resumed from the checkpoint: the resuming
    process's W&B run holds every episode from the first, once."""
    from rlsweep import make_config
    from rlsweep.experiment import train_together
    from rlsweep.tracking import WandbSettings

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    cfg = make_config("reinforce", episodes=40, seeds=1, hidden_dim=8, eval_episodes=0)
    kw = dict(checkpoint=tmp_path / "ckpt", wandb=WandbSettings("rlsweep-test"))
    (first,) = train_together([cfg], should_stop=lambda: True, chunk_seconds=0.01, **kw)
    assert not first.complete and (tmp_path / "ckpt").exists()
    (done,) = train_together([cfg], **kw)
    assert done.complete
    runs = {r["summary"]["complete"]: r for r in _offline_runs(tmp_path)}
    assert set(runs) == {False, True}
    rows = [h for h in runs[True]["history"] if "charts/episode" in h]
    assert [h["charts/episode"] for h in rows] == list(range(1, 41))
    assert [h["charts/episodic_return"] for h in rows] == pytest.approx(done.returns[0].tolist())
