"""Long runs survive: checkpoints between chunks, exact resume, refused checkpoints."""

import csv
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import cli, leaves

from rlsweep import make_config
from rlsweep.cli import main
from rlsweep.engine import checkpoint as ckpt
from rlsweep.experiment import default_run_name, train_together

# Members that finish at very different times, so a resumed run also restores moved
# members (shards rebalance) and retired ones.
LEARNER = make_config(
    "dqn", hidden_dim=32, batch_size=16, buffer_size=2000, episodes=40, eval_episodes=0,
    lr=3e-3, epsilon_decay=0.9, target_update=10, seeds=2,
)  # fmt: skip
IDLER = LEARNER.replace(lr=1e-7, epsilon_decay=0.5, seed=5)
REINFORCE = make_config(
    "reinforce", baseline="td0", hidden_dim=16, episodes=60, eval_episodes=0, seeds=3
)
# The host engine (Gymnasium environments stepped from Python): a checkpoint saves where the
# members stand, with each lane's episode start and actions, which a resume replays.
HOST_DQN = LEARNER.replace(backend="host", episodes=40, seeds=3)
HOST_REINFORCE = REINFORCE.replace(backend="host", episodes=30)


def _same(a, b):
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.returns, y.returns)
        np.testing.assert_array_equal(x.lengths, y.lengths)
        np.testing.assert_array_equal(x.end_steps, y.end_steps)
        for k in x.metrics:
            np.testing.assert_array_equal(x.metrics[k], y.metrics[k])
        for p, q in zip(x.params, y.params):
            for u, v in zip(leaves(p), leaves(q)):
                np.testing.assert_array_equal(u, v)


class StopAfter:
    """``should_stop`` that asks to stop after ``n`` chunks."""

    def __init__(self, n):
        self.n = n

    def __call__(self):
        self.n -= 1
        return self.n <= 0


def train_in_pieces(cfg, path, chunk_seconds: float, chunks: int = 2):
    """Train ``cfg`` as a user who stops it every ``chunks`` chunks and reruns it: each
    piece resumes from the checkpoint the last one saved. Returns (the finished run, the
    number of pieces)."""
    from rlsweep.experiment import train_together

    pieces = 0
    while True:
        (run,) = train_together(
            [cfg], evaluate=False, chunk_seconds=chunk_seconds, should_stop=StopAfter(chunks),
            checkpoint=path, checkpoint_every=1e9,
        )  # fmt: skip
        pieces += 1
        if run.complete:
            return run, pieces
        assert pieces < 100


@pytest.mark.parametrize(
    "cfgs, every",
    [
        ([IDLER, LEARNER], 1),
        pytest.param([REINFORCE], 1, marks=pytest.mark.slow),  # fused cycle: dqn's, PPO's
        ([HOST_DQN], 1),
        pytest.param([HOST_REINFORCE], 1, marks=pytest.mark.slow),
    ],
    ids=["dqn", "reinforce", "host-dqn", "host-reinforce"],
)
def test_stopped_and_resumed_again_and_again_equals_uninterrupted(tmp_path, cfgs, every, engine):
    engine(shards=2)
    whole = train_together(cfgs, evaluate=False, chunk_seconds=0.05)
    path = tmp_path / "ckpt"
    pieces, resumed = 0, []
    while True:
        runs = train_together(
            cfgs, evaluate=False, chunk_seconds=0.05, should_stop=StopAfter(every),
            checkpoint=path, checkpoint_every=1e9, log=resumed.append,
        )  # fmt: skip
        pieces += 1
        if runs[0].complete:
            break
        assert path.is_file()  # a stop leaves a checkpoint to resume from
        assert pieces < 200
    assert pieces >= 3 and len(resumed) == pieces - 1
    assert "resumed from checkpoint" in resumed[0]
    assert not path.exists()  # removed once training completed
    _same(runs, whole)
    if cfgs[0].algo == "dqn" and cfgs[0].backend != "host":
        e, f = runs[0].summary["program"]["efficiency"], whole[0].summary["program"]["efficiency"]
        assert e["useful_member_steps"] == f["useful_member_steps"]


def test_a_checkpoint_of_other_members_is_refused(tmp_path):
    path = tmp_path / "ckpt"
    train_together([LEARNER], evaluate=False, should_stop=StopAfter(1), checkpoint=path)
    assert path.is_file()
    before = path.read_bytes()
    with pytest.raises(ckpt.CheckpointError, match="other members"):
        train_together([LEARNER.replace(seeds=3)], evaluate=False, checkpoint=path)
    assert path.read_bytes() == before  # nothing lost
    with pytest.raises(ckpt.CheckpointError, match="other members"):
        train_together([LEARNER.replace(lr=1e-3)], evaluate=False, checkpoint=path)
    # fresh: discarded, trained from episode 0
    runs = train_together([LEARNER], evaluate=False, checkpoint=path, fresh=True)
    assert runs[0].complete and not path.exists()


# `rlsweep` with its population in two shards whatever the machine's cores
TWO_SHARDS = (
    "import sys\n"
    "from rlsweep.cli import main\n"
    "from rlsweep.engine.options import EngineOptions, engine_options\n"
    "with engine_options(EngineOptions(shards=2)):\n"
    "    sys.exit(main(sys.argv[1:]))\n"
)
TRAIN = [
    "train", "--algo", "dqn", "--hidden-dim", "32", "--batch-size", "16",
    "--buffer-size", "2000", "--episodes", "40", "--eval-episodes", "0", "--seeds", "3",
    "--lr", "0.003", "--epsilon-decay", "0.9", "--quiet",
]  # fmt: skip


def test_a_damaged_checkpoint_gets_one_line_and_loses_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    cfg = make_config(
        "dqn", hidden_dim=32, batch_size=16, buffer_size=2000, episodes=40, eval_episodes=0,
        seeds=3, lr=0.003, epsilon_decay=0.9,
    )  # fmt: skip
    (out / "config.toml").write_text(cfg.to_toml())
    (out / "checkpoint").write_bytes(b"\x85\xa3key\xa4trun")  # truncated
    assert main(TRAIN + ["--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "damaged" in err[0] and "--fresh" in err[0]
    assert (out / "checkpoint").read_bytes() == b"\x85\xa3key\xa4trun"
    assert main(TRAIN + ["--out", str(out), "--fresh"]) == 0
    assert not (out / "checkpoint").exists() and (out / "summary.json").is_file()


def _mtime(path):
    try:
        return path.stat().st_mtime_ns
    except FileNotFoundError:
        return None


def _episodes(out):
    with open(out / "episodes.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow  # about 1.5 min: five processes' start-up and compile
def test_sigkill_at_random_moments_then_rerun_gives_the_uninterrupted_files(tmp_path):
    """A real ``rlsweep train`` process, SIGKILLed three times (at random moments after
    its first checkpoint: during chunks, between them, during checkpoint writes), then
    rerun to the end: episodes.csv, eval.csv and every parameter file equal an
    uninterrupted run's, and the summary's metrics too."""
    cmd = [sys.executable, "-c", TWO_SHARDS] + TRAIN + ["--checkpoint-every", "0.3"]
    # about 15 s of training: long enough to be killed three times
    for flag, value in (("--eval-episodes", "2"), ("--hidden-dim", "128"), ("--batch-size", "64")):
        cmd[cmd.index(flag) + 1] = value
    env = dict(os.environ)
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    subprocess.run(cmd + ["--out", str(whole)], check=True, env=env, capture_output=True)
    rng = random.Random(20261215)
    kills = 0
    while kills < 3:
        last = _mtime(killed / "checkpoint")
        proc = subprocess.Popen(
            cmd + ["--out", str(killed)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        t0 = time.monotonic()
        while _mtime(killed / "checkpoint") == last and proc.poll() is None:
            time.sleep(0.02)  # until this process has written a checkpoint of its own
            assert time.monotonic() - t0 < 120
        assert proc.poll() is None, "training finished before it could be killed"
        time.sleep(rng.uniform(0.0, 2.0))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        kills += 1
    final = subprocess.run(cmd + ["--out", str(killed)], env=env, capture_output=True, text=True)
    assert final.returncode == 0, final.stderr
    assert "resumed from checkpoint" in final.stderr
    assert _episodes(killed) == _episodes(whole)
    assert (killed / "eval.csv").read_text() == (whole / "eval.csv").read_text()
    assert not list(killed.rglob(".*.tmp*"))  # a write killed midway leaves nothing behind
    for f in sorted((whole / "params").iterdir()):
        a, b = np.load(f), np.load(killed / "params" / f.name)
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])
    import json

    s, t = (json.loads((d / "summary.json").read_text()) for d in (whole, killed))
    for k in ("per_seed", "mean_regret", "env_steps", "complete"):
        assert s[k] == t[k]
    assert not (killed / "checkpoint").exists()


def _kill_after_a_checkpoint(cmd, folder, pattern, delay):
    """Start ``cmd``, wait for its first checkpoint in ``folder``, then SIGKILL it; the
    checkpoint must still be there (the run had not finished)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while not list(folder.glob(pattern)) and proc.poll() is None:
        time.sleep(0.02)
        assert time.monotonic() - t0 < 300
    assert proc.poll() is None, "it finished before it could be killed"
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL, "it exited before the kill"
    assert list(folder.glob(pattern)), "its run finished before the kill: nothing to resume"


@pytest.mark.slow  # about a minute: three processes' start-up and compile
def test_a_tune_worker_killed_mid_trial_resumes_the_trial_from_its_checkpoint(tmp_path):
    """A real ``rlsweep tune`` worker SIGKILLed after its trial's first checkpoint: the
    next worker fails the silent trial (no heartbeat), retries its parameters, and the
    retry resumes from the checkpoint, scoring what an uninterrupted trial scores."""
    import optuna

    cmd = cli("tune", "--algo", "reinforce", "--baseline")
    # 600 episodes: the checkpoint lives about 1.5 s before the trial ends (400: 0.5-1 s)
    cmd += ["td0", "--episodes", "600", "--seeds", "2", "--trials", "1", "--heartbeat", "1"]
    cmd += ["--checkpoint-every", "0.5", "--quiet"]
    space = tmp_path / "space.toml"
    space.write_text("hidden_dim = 32\n")
    cmd += ["--space", str(space)]
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    folder = killed / "checkpoints"
    _kill_after_a_checkpoint(cmd + ["--out", str(killed)], folder, "*.ckpt", 0.0)
    again = subprocess.run(
        [c for c in cmd if c != "--quiet"] + ["--out", str(killed)], capture_output=True, text=True
    )
    assert again.returncode == 0, again.stderr
    assert "resumed from checkpoint" in again.stdout + again.stderr
    assert not list(folder.glob("*.ckpt"))
    trials = optuna.load_study(
        study_name="reinforce-td0-CartPole-v1", storage=f"sqlite:///{killed / 'study.db'}"
    ).trials
    done = [t for t in trials if t.state.name == "COMPLETE"]
    assert len(done) == 1 and done[0].user_attrs["retry_of"] == trials[0].number
    # the same parameters, never interrupted
    whole.mkdir()
    from rlsweep import make_config, tune

    base = make_config(
        "reinforce", baseline="td0", episodes=600, seeds=2, seed=tune.TUNING_SEED_BASE,
        hidden_dim=32,
    )  # fmt: skip
    ref = tune.run_study(
        base, trials=1, storage=f"sqlite:///{whole / 's.db'}", enqueue=[done[0].params],
        space=tune.search_space(base, {"hidden_dim": 32}), log=lambda s: None,
    )  # fmt: skip
    assert ref.trials[0].value == done[0].value


@pytest.mark.slow  # about 45 s
def test_tensorboard_after_a_kill_shows_every_episode_once(tmp_path):
    """A kill after a checkpoint leaves events of episodes the resumed run trains again:
    the resumed writer purges them (purge_step), and earlier episodes are not rewritten."""
    import shutil

    from rlsweep.monitor import read_tensorboard_scalars

    # Chunk budgets at most quadruple from 4 episodes, so two chunks, then two more from
    # the saved budget, stay far from 1000 episodes however fast the machine is.
    cfg = REINFORCE.replace(episodes=1000, max_steps=50)
    whole_tb, tb, path = tmp_path / "whole", tmp_path / "tb", tmp_path / "ckpt"
    kw = dict(evaluate=False, chunk_seconds=0.05, checkpoint=path, checkpoint_every=1e9)
    whole = train_together([cfg], tensorboard=whole_tb, evaluate=False, chunk_seconds=0.05)
    assert not train_together([cfg], tensorboard=tb, should_stop=StopAfter(2), **kw)[0].complete
    shutil.copy(path, tmp_path / "saved")
    assert not train_together([cfg], tensorboard=tb, should_stop=StopAfter(2), **kw)[0].complete
    shutil.copy(tmp_path / "saved", path)  # as if killed after writing beyond this checkpoint
    runs = train_together([cfg], tensorboard=tb, **kw)
    _same(runs, whole)
    name = default_run_name(cfg)
    for s in runs[0].seeds:
        got = read_tensorboard_scalars(tb / name / f"seed_{s}")
        want = read_tensorboard_scalars(whole_tb / name / f"seed_{s}")
        assert len(list((tb / name / f"seed_{s}").iterdir())) == 3
        assert got["charts/episodic_return"] == want["charts/episodic_return"]
        assert sorted(got) == sorted(want)


@pytest.mark.slow  # about 2 min: three report processes
def test_a_report_killed_inside_a_program_resumes_it_and_ends_with_the_same_runs(tmp_path):
    cmd = cli("report", "--quick", "--envs", "CartPole-v1")
    cmd += ["--episodes", "60", "--seeds", "2", "--eval-episodes", "2", "--quiet"]
    cmd += ["--checkpoint-every", "0.5"]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    subprocess.run(cmd + ["--out", str(whole)], check=True, capture_output=True)
    _kill_after_a_checkpoint(cmd + ["--out", str(killed)], killed / "runs", "*.checkpoint", 1.0)
    again = subprocess.run(cmd + ["--out", str(killed)], capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert "resumed from checkpoint" in again.stdout + again.stderr
    runs = sorted(p.name for p in (whole / "runs").iterdir() if p.is_dir())
    assert runs == sorted(p.name for p in (killed / "runs").iterdir() if p.is_dir())
    assert len(runs) == 4 and not list((killed / "runs").glob("*.checkpoint"))
    for name in runs:
        assert _episodes(killed / "runs" / name) == _episodes(whole / "runs" / name)
        a, b = (d / "runs" / name / "eval.csv" for d in (whole, killed))
        assert a.read_text() == b.read_text()


def test_a_checkpoint_of_another_program_shape_is_refused_with_the_way_out():
    """A carry saved by another program (an older rlsweep's REINFORCE rounds, say) has
    other arrays: refused in one line that says to pass --fresh."""
    from rlsweep.engine.checkpoint import CheckpointError, leaves_dict, tree_from

    template = {"a": np.zeros(3, np.float32), "b": np.zeros((2, 2), np.int32)}
    with pytest.raises(CheckpointError, match="2 arrays saved, the program has 3.*--fresh"):
        tree_from({**template, "c": np.zeros(1)}, leaves_dict(template), "checkpoint shard 0")
    other = leaves_dict({"a": np.zeros(4, np.float32), "b": np.zeros((2, 2), np.int32)})
    with pytest.raises(CheckpointError, match=r"float32\[4\], the program's float32\[3\].*--fresh"):
        tree_from(template, other, "checkpoint shard 0")
    back = tree_from(template, leaves_dict(template), "checkpoint shard 0")
    np.testing.assert_array_equal(back["b"], template["b"])
