"""Real processes interrupted (SIGTERM: stop at the next chunk; SIGKILL: at once) during
`report` and `tune`, and a sweep worker killed mid-trial: nothing finished is lost, no
half-written file is left, and rerunning the same command completes the work."""

import json
import random
import signal
import subprocess
import time
import uuid

import pytest
from helpers import POSTGRES, cli, postgres_unreachable
from optuna.trial import TrialState

REPORT = [
    "report",
    "--quick",
    "--episodes",
    "12",
    "--seeds",
    "2",
    "--envs",
    "CartPole-v1",
    "--eval-episodes",
    "0",
    "--quiet",
]


def _run_csvs(report_dir):
    return {
        p.parent.name: p.read_text() for p in sorted((report_dir / "runs").glob("*/episodes.csv"))
    }


def _no_temporaries(folder):
    return not [p for p in folder.rglob("*") if ".tmp" in p.name]


@pytest.fixture(scope="module")
def reference_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "report"
    r = subprocess.run(cli(*REPORT, "--out", str(out)), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return out


def _wait_for(predicate, timeout: float, proc=None) -> bool:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if predicate():
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.1)
    return False


@pytest.mark.slow  # about 1.5 min with its reference report; test_report covers a stop
def test_report_sigkilled_at_random_resumes_to_identical_runs(reference_report, tmp_path):
    out = tmp_path / "report"
    p = subprocess.Popen(
        cli(*REPORT, "--out", str(out)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    time.sleep(random.Random().uniform(2.0, 20.0))
    p.send_signal(signal.SIGKILL)
    p.wait()
    r = subprocess.run(cli(*REPORT, "--out", str(out)), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert _run_csvs(out) == _run_csvs(reference_report)
    assert len(_run_csvs(out)) == 4
    assert json.loads((out / "report.json").read_text())
    assert _no_temporaries(out)


@pytest.mark.slow
def test_report_sigterm_stops_at_a_chunk_keeps_finished_runs_and_resumes(
    reference_report, tmp_path
):
    out = tmp_path / "report"
    p = subprocess.Popen(
        cli(*REPORT, "--out", str(out)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    # wait until the first run is finished (its summary is written last), then SIGTERM
    first = lambda: any((out / "runs").glob("*/summary.json"))  # noqa: E731
    assert _wait_for(first, 120, p), "no run finished"
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    finished = {
        d.name: d.joinpath("summary.json").stat().st_mtime_ns
        for d in (out / "runs").iterdir()
        if d.joinpath("summary.json").is_file()
    }
    if p.returncode == 0:  # the signal landed after the last chunk: nothing to resume
        assert len(finished) == 4
    else:
        assert p.returncode == 130, err
        assert "stopping after the current chunk" in err and "rerun the same command" in err
        assert not (out / "index.html").exists()
    assert _no_temporaries(out)
    for name in finished:  # a finished run is complete and equal to the reference's
        ref = reference_report / "runs" / name / "episodes.csv"
        assert (out / "runs" / name / "episodes.csv").read_text() == ref.read_text()
    r = subprocess.run(cli(*REPORT, "--out", str(out)), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert _run_csvs(out) == _run_csvs(reference_report)
    for name, mtime in finished.items():  # finished runs were reused, not retrained
        assert (out / "runs" / name / "summary.json").stat().st_mtime_ns == mtime


@pytest.mark.slow  # about 50 s; the stop-and-resume path is in test_checkpoint's default tests
def test_train_sigterm_stops_keeps_partial_results_and_rerun_completes(tmp_path):
    args = ["train", "--algo", "reinforce", "--baseline", "td0", "--hidden-dim", "32"]
    args += ["--episodes", "400", "--seeds", "2", "--eval-episodes", "0"]
    ref, run = tmp_path / "ref", tmp_path / "run"
    r = subprocess.run(cli(*args, "--quiet", "--out", str(ref)), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    # with the progress bar on, the first chunk has been reported once stderr shows it
    p = subprocess.Popen(
        cli(*args, "--out", str(run)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    time.sleep(random.Random().uniform(4.0, 8.0))
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert _no_temporaries(run)
    if p.returncode == 130:  # stopped at a chunk boundary: partial results, marked so
        summary = json.loads((run / "summary.json").read_text())
        assert summary["complete"] is False
        assert "STOPPED before the end" in out
        n_rows = len((run / "episodes.csv").read_text().splitlines()) - 1
        assert 0 < n_rows < 800
    else:  # the run finished before the signal landed
        assert p.returncode == 0, err
    r = subprocess.run(cli(*args, "--quiet", "--out", str(run)), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (run / "episodes.csv").read_text() == (ref / "episodes.csv").read_text()
    assert json.loads((run / "summary.json").read_text())["complete"] is True


# ------------------------------------------------------------------------------------------
# Sweeps
# ------------------------------------------------------------------------------------------


def _tune_cmd(storage, name, out, trials=3):
    return cli(
        "tune",
        "--algo",
        "reinforce",
        "--baseline",
        "td0",
        "--hidden-dim",
        "32",
        "--trials",
        str(trials),
        "--seeds",
        "1",
        "--episodes",
        "40",
        "--storage",
        storage,
        "--study",
        name,
        "--heartbeat",
        "1",
        "--quiet",
        "--out",
        str(out),
    )


def _trials(storage, name):
    import optuna

    try:
        return optuna.load_study(study_name=name, storage=storage).get_trials()
    except Exception:  # noqa: BLE001 - not created yet
        return []


def _running(storage, name):
    return [t for t in _trials(storage, name) if t.state == TrialState.RUNNING]


def _training(storage, name):
    """Running trials with every parameter of the search space drawn: past the ask and
    suggest steps, so the worker is training them. (A worker killed before that is
    tests/test_tune.py's beat-less case; its retry can keep only the drawn parameters.)"""
    from rlsweep import make_config
    from rlsweep.tune import search_space

    names = {p.name for p in search_space(make_config("reinforce", baseline="td0"))}
    return [t for t in _running(storage, name) if set(t.params) >= names]


STORAGES = [
    "sqlite",
    pytest.param(
        "postgresql",
        marks=pytest.mark.skipif(
            postgres_unreachable() is not None, reason=str(postgres_unreachable())
        ),
    ),
]


@pytest.mark.slow  # about 50 s of real processes; test_tune's dead-worker test runs in the default suite
@pytest.mark.parametrize("kind", STORAGES)
def test_worker_killed_mid_trial_is_failed_and_retried_by_another(tmp_path, kind):
    storage = f"sqlite:///{tmp_path / 'study.db'}" if kind == "sqlite" else POSTGRES
    name = f"kill-{uuid.uuid4().hex[:8]}"
    a = subprocess.Popen(
        _tune_cmd(storage, name, tmp_path / "a"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    assert _wait_for(lambda: _training(storage, name), 120, a), "worker A never ran a trial"
    killed = _training(storage, name)[0]
    a.send_signal(signal.SIGKILL)
    a.wait()
    b = subprocess.run(
        _tune_cmd(storage, name, tmp_path / "b"), capture_output=True, text=True, timeout=300
    )
    assert b.returncode == 0, b.stderr
    trials = _trials(storage, name)
    by_number = {t.number: t for t in trials}
    assert by_number[killed.number].state == TrialState.FAIL
    retries = [t for t in trials if t.user_attrs.get("retry_of") == killed.number]
    assert len(retries) == 1  # retried once, not more
    assert retries[0].state == TrialState.COMPLETE
    assert retries[0].params == killed.params
    assert "heartbeat" in retries[0].user_attrs["retry_reason"]
    assert sum(t.state == TrialState.COMPLETE for t in trials) == 3
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]


@pytest.mark.slow  # about 70 s of real processes; test_tune's stopped-trial test is in process
def test_tune_sigterm_fails_the_running_trial_and_the_rerun_restarts_it(tmp_path):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    name = "term"
    cmd = _tune_cmd(storage, name, tmp_path / "out")
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert _wait_for(lambda: _training(storage, name), 120, p), "no trial started"
    running = _training(storage, name)[0]
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    trials = {t.number: t for t in _trials(storage, name)}
    stopped = trials[running.number]
    if stopped.state == TrialState.FAIL:  # stopped at a chunk boundary inside the trial
        assert stopped.user_attrs["fail_reason"] == "stopped before the end"
        queued = [t for t in trials.values() if t.user_attrs.get("retry_of") == running.number]
        assert len(queued) == 1 and queued[0].state == TrialState.WAITING
    else:  # the trial finished in the chunk the signal landed in
        assert stopped.state == TrialState.COMPLETE
    assert p.returncode in (0, 130), err
    assert not [t for t in trials.values() if t.state == TrialState.RUNNING]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    trials = _trials(storage, name)
    assert sum(t.state == TrialState.COMPLETE for t in trials) == 3
    if stopped.state == TrialState.FAIL:
        retry = [t for t in trials if t.user_attrs.get("retry_of") == running.number]
        assert retry[0].state == TrialState.COMPLETE and retry[0].params == running.params
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]
