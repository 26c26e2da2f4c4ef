"""A queue of tasks shared by many workers (``rlsweep.workers``), and ``report --storage``:
each program trained once, a dead worker's program taken again from its checkpoint, the
page written by the worker that finished the last program."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import optuna
import pytest
from helpers import POSTGRES, cli, postgres_unreachable
from optuna.trial import TrialState

from rlsweep.config import ConfigError
from rlsweep.run_folder import load_run
from rlsweep.workers import open_queue, queue_name, work

# A worker of a queue of fake tasks, in a process of its own: ``do(task)`` records which
# worker did it; with HANG, the worker announces the task it took and never finishes it
# (the test kills it).
WORKER = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path
    from rlsweep.workers import open_queue, work
    storage, folder, name, hang, heartbeat = sys.argv[1:6]
    tasks = [f"t{i}" for i in range(8)]
    folder = Path(folder)
    queue = open_queue(storage, tasks, folder, int(heartbeat))
    (folder / f"joined-{name}").touch()

    def do(task):
        if hang == "1":  # announced whole: written aside, then renamed into place
            (folder / f"took-{name}.part").write_text(task)
            (folder / f"took-{name}.part").rename(folder / f"took-{name}")
            time.sleep(600)
        while len(list(folder.glob("joined-*"))) < 2:  # both workers in before any task ends
            time.sleep(0.05)
        time.sleep(0.1)
        with open(folder / f"done-{task}", "a") as f:
            f.write(name + "\\n")
        return True

    last = work(queue, tasks, do, heartbeat=int(heartbeat), log=lambda m: None,
                claims=folder / "claims")
    print(json.dumps({"last": last}))
    """
)


def _worker(storage: str, folder: Path, name: str, hang: bool = False, heartbeat: int = 1):
    return subprocess.Popen(
        [sys.executable, "-c", WORKER, storage, str(folder), name, str(int(hang)), str(heartbeat)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _done(folder: Path) -> dict[str, list[str]]:
    return {p.name[5:]: p.read_text().split() for p in folder.glob("done-*")}


def test_two_workers_take_every_task_once_and_one_of_them_is_last(tmp_path):
    storage = f"sqlite:///{tmp_path / 'q.db'}"
    procs = [_worker(storage, tmp_path, name) for name in ("a", "b")]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    done = _done(tmp_path)
    assert sorted(done) == [f"t{i}" for i in range(8)]
    assert all(len(by) == 1 for by in done.values()), done  # each task once
    assert {by[0] for by in done.values()} == {"a", "b"}  # both worked
    lasts = [json.loads(out.strip().splitlines()[-1])["last"] for out, _ in outs]
    assert sorted(lasts) == [False, True], outs
    # the last is the worker whose task completed latest in the storage
    study = optuna.load_study(study_name=queue_name([f"t{i}" for i in range(8)], tmp_path),
                              storage=storage)  # fmt: skip
    complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
    latest = max(complete, key=lambda t: (t.datetime_complete, t.number))
    assert done[latest.user_attrs["task"]][0] == ("a", "b")[lasts.index(True)]
    # a worker that joins a finished queue trains nothing and is the one to write next
    queue = open_queue(storage, [f"t{i}" for i in range(8)], tmp_path, 1)
    assert work(queue, [f"t{i}" for i in range(8)], lambda t: pytest.fail(t)) is True


def test_a_killed_workers_task_is_taken_again_by_the_other(tmp_path):
    storage = f"sqlite:///{tmp_path / 'q.db'}"
    dead = _worker(storage, tmp_path, "dead", hang=True)
    deadline = time.monotonic() + 60
    took = tmp_path / "took-dead"
    while not took.is_file():
        assert time.monotonic() < deadline and dead.poll() is None, dead.communicate()
        time.sleep(0.05)
    os.kill(dead.pid, signal.SIGKILL)
    dead.wait()
    taken = took.read_text()
    alive = _worker(storage, tmp_path, "alive")
    out, err = alive.communicate(timeout=120)
    assert alive.returncode == 0, err
    assert json.loads(out.strip().splitlines()[-1])["last"] is True
    done = _done(tmp_path)
    assert sorted(done) == [f"t{i}" for i in range(8)]
    assert done[taken] == ["alive"]
    study = optuna.load_study(study_name=queue_name([f"t{i}" for i in range(8)], tmp_path),
                              storage=storage)  # fmt: skip
    failed = [t for t in study.trials if t.state == TrialState.FAIL]
    assert [t.user_attrs["task"] for t in failed] == [taken]
    retry = [t for t in study.trials if t.user_attrs.get("retry_of") == failed[0].number]
    assert [(t.user_attrs["task"], t.state) for t in retry] == [(taken, TrialState.COMPLETE)]


# the test's own ask() stands for the other worker (rlsweep's asks silence this warning)
@pytest.mark.filterwarnings("ignore:Heartbeat of storage")
def test_a_task_that_fails_stops_every_worker_and_a_rerun_tries_it_again(tmp_path):
    storage = f"sqlite:///{tmp_path / 'q.db'}"
    tasks = ["bad", "good"]
    queue = open_queue(storage, tasks, tmp_path, 1)
    other = queue.ask()  # another worker takes "bad" (the oldest waiting task) ...
    assert other.user_attrs["task"] == "bad"

    def do(task):  # ... and fails it while this one trains "good"
        other.set_user_attr("fail_reason", "ValueError: diverged")
        queue.tell(other, state=TrialState.FAIL)
        return True

    with pytest.raises(ConfigError, match=r"^1 task\(s\) failed in every try \(ValueError: "
                       r"diverged\); rerun to try again: bad$"):  # fmt: skip
        work(queue, tasks, do, log=lambda m: None)
    # a worker that joins tries it again; a task that raises fails and says why
    queue = open_queue(storage, tasks, tmp_path, 1)

    def diverge(task):
        raise ValueError("diverged again")

    with pytest.raises(ValueError, match="diverged again"):
        work(queue, tasks, diverge, log=lambda m: None)
    failed = [t.user_attrs.get("fail_reason") for t in queue.trials if t.state == TrialState.FAIL]
    assert failed == ["ValueError: diverged", "ValueError: diverged again"]
    queue = open_queue(storage, tasks, tmp_path, 1)
    assert work(queue, tasks, lambda t: True, log=lambda m: None) is True
    complete = [t.user_attrs["task"] for t in queue.trials if t.state == TrialState.COMPLETE]
    assert sorted(complete) == ["bad", "good"]


def test_workers_that_do_not_share_the_folder_are_refused(tmp_path):
    storage = f"sqlite:///{tmp_path / 'q.db'}"
    shared = tmp_path / "shared"
    shared.mkdir()
    open_queue(storage, ["t"], shared, 1)
    # the same path on a machine where it is a folder of its own: the marker is not there
    (shared / f".rlsweep-queue-{_tasks_hash(['t'])}").unlink()
    with pytest.raises(ConfigError, match="is not the folder the first worker of queue"):
        open_queue(storage, ["t"], shared, 1)
    # the same folder by another path: another queue, refused by the first's marker
    open_queue(storage, ["u"], shared, 1)
    link = tmp_path / "mount"
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / f".rlsweep-queue-{_tasks_hash(['u'])}").write_text(
        (shared / f".rlsweep-queue-{_tasks_hash(['u'])}").read_text()
    )
    link.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ConfigError, match="is already written by queue .* of the same programs"):
        open_queue(storage, ["u"], link, 1)


def _tasks_hash(tasks):
    import hashlib

    return hashlib.sha256(json.dumps(tasks).encode()).hexdigest()[:16]


GRID = ["--only", "cartpole-reinforce", "cartpole-reinforce-td0", "--seeds", "1", "--quiet"]


@pytest.mark.slow  # about 45 s; a killed worker's task is taken again by default
@pytest.mark.skipif(postgres_unreachable() is not None, reason=str(postgres_unreachable()))
def test_two_report_workers_share_the_grid_one_killed_mid_program(tmp_path):
    """Two `report --storage` workers on PostgreSQL: one is killed mid-program; the other
    takes that program again from its checkpoint, writes the page, and every run is the
    run one worker alone trains."""
    shared = tmp_path / "shared"
    args = [*GRID, "--episodes", "200", "--checkpoint-every", "0.5", "--heartbeat", "1"]
    worker = [*cli("report", *args, "--out", str(shared), "--storage", POSTGRES)]
    a, b = (subprocess.Popen(worker, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            for _ in range(2))  # fmt: skip
    # A's program, once it has a checkpoint: A is killed there
    host = __import__("socket").gethostname()
    deadline, taken = time.monotonic() + 240, None
    # one storage for the polling: a storage per look opens connections faster than the
    # garbage collector closes them, past the server's limit on a slow (cold) run
    storage = optuna.storages.RDBStorage(POSTGRES)
    while taken is None or not (shared / "runs" / f"{taken.split('+')[0]}.checkpoint").is_file():
        assert time.monotonic() < deadline and a.poll() is None, a.communicate()[0]
        time.sleep(0.1)
        if taken is None and (shared / "runs").is_dir():
            for name in optuna.get_all_study_names(storage):
                if not name.startswith("rlsweep-queue-"):
                    continue
                for t in optuna.load_study(study_name=name, storage=storage).trials:
                    if (
                        t.user_attrs.get("worker") == f"{host}:{a.pid}"
                        and t.state == TrialState.RUNNING
                    ):
                        taken = t.user_attrs["task"]
    storage.engine.dispose()
    a.send_signal(signal.SIGKILL)
    a.wait()
    out_b = b.communicate(timeout=300)[0]
    assert b.returncode == 0, out_b
    assert f"wrote {shared / 'index.html'}" in out_b
    assert f"resumed from checkpoint {shared / 'runs' / taken.split('+')[0]}.checkpoint" in out_b
    assert (shared / "index.html").is_file()
    # the same runs as one worker alone
    alone = tmp_path / "alone"
    p = subprocess.run(cli("report", *args, "--out", str(alone)), capture_output=True, text=True,
                       timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr

    def runs(folder):
        return sorted(
            p.name for p in (folder / "runs").iterdir() if p.is_dir() and p.name[0] != "."
        )

    names = runs(alone)
    assert names == runs(shared) and len(names) == 2
    for name in names:
        one, two = load_run(alone / "runs" / name), load_run(shared / "runs" / name)
        np.testing.assert_array_equal(one.returns, two.returns)
        np.testing.assert_array_equal(one.lengths, two.lengths)


@pytest.mark.parametrize(
    "bad, message",
    [
        (["--storage", "nosuch://x"], "cannot open study storage 'nosuch://x': "),
        (
            ["--storage", "sqlite:///q.db", "--until-decided", "--looks", "2", "3"],
            "--until-decided with --storage is not built",
        ),
        (["--storage", "sqlite:///q.db", "--heartbeat", "0"], "--heartbeat must be a positive"),
    ],
)
def test_bad_shared_report_input_is_one_line_and_writes_nothing(tmp_path, bad, message):
    p = subprocess.run(cli("report", *GRID[:3], "--seeds", "2", "--episodes", "5", "--out", "out", *bad),
                       cwd=tmp_path, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rlsweep: error: ") and message in lines[0], (
        p.stderr
    )
    assert not (tmp_path / "out" / "runs").exists() or not any(
        (tmp_path / "out" / "runs").iterdir()
    )


def test_telling_a_trial_another_worker_finished_drops_the_result(tmp_path):
    from rlsweep.workers import tell

    study = optuna.create_study(storage=f"sqlite:///{tmp_path / 'q.db'}")
    trial = study.ask()
    study.tell(trial, 1.0)  # the other worker that popped it too
    said = []
    assert tell(study, trial, said.append, 2.0) is False
    assert said == [f"trial {trial.number}: already finished by another worker; result dropped"]
    assert study.trials[0].value == 1.0
