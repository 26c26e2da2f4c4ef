"""Optuna sweeps: regret objective, batched trials, export, and many workers."""

import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
from helpers import POSTGRES, cli, postgres_unreachable
from optuna.trial import TrialState

from rlsweep import experiment, from_dict, make_config, tune, workers
from rlsweep.cli import main
from rlsweep.config import load_toml

BASE = dict(baseline="td0", episodes=6, seeds=2, eval_episodes=0, seed=tune.TUNING_SEED_BASE)


def _space(base):
    # hidden_dim fixed so every trial shares one program shape (fast to compile)
    return tune.search_space(base, {"hidden_dim": 32})


@pytest.mark.slow  # about 70 s; test_batched_and_sequential_trials_agree batches in the default suite
def test_small_batched_study_best_and_export(tmp_path):
    base = make_config("reinforce", hidden_dim=32, **BASE)
    storage = f"sqlite:///{tmp_path / 's.db'}"
    study = tune.run_study(
        base, trials=8, batch=4, storage=storage, space=_space(base), log=lambda s: None
    )
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(complete) == 8
    values = [t.value for t in complete]
    assert study.best_value == min(values)
    best = tune.best_config(study, base)
    assert best.lr_policy == study.best_trial.params["lr_policy"]
    # objective = regret averaged over seeds, recorded per seed too
    for t in complete:
        per_seed = t.user_attrs["regret_per_seed"]
        assert len(per_seed) == 2 and t.value == pytest.approx(np.mean(per_seed))
        assert t.user_attrs["seeds"] == [10_000, 10_001]  # tuning seeds, not report seeds
        assert t.user_attrs["program_members"] == 8  # 4 trials x 2 seeds, one program
    # re-running the same study resumes it: nothing more to do
    again = tune.run_study(
        base, trials=8, batch=4, storage=storage, space=_space(base), log=lambda s: None
    )
    assert len(again.trials) == len(study.trials)
    # the exported preset trains
    path = tmp_path / "best.toml"
    tune.export_preset(best, path, "note")
    exported = from_dict(load_toml(path))
    assert exported.lr_policy == best.lr_policy and exported.baseline == "td0"
    assert (
        main(
            [
                "train",
                "--config",
                str(path),
                "--episodes",
                "3",
                "--seeds",
                "1",
                "--out",
                str(tmp_path / "run"),
                "--quiet",
            ]
        )
        == 0
    )


# the test's own ask() stands for the dead worker (rlsweep's asks silence this warning)
@pytest.mark.filterwarnings("ignore:Heartbeat of storage")
def test_trial_of_a_worker_dead_before_its_first_heartbeat_is_retried(tmp_path):
    """A worker killed between asking for a trial and its first heartbeat leaves a RUNNING
    trial with no heartbeat, which Optuna never counts as stale: the next worker must
    still fail it and run its parameters again, instead of waiting for it forever."""
    import time

    base = make_config("reinforce", hidden_dim=32, **BASE)
    storage = f"sqlite:///{tmp_path / 's.db'}"
    name = "beatless"
    dead = tune.open_study(storage, name, 0, 1, 1)
    orphan = dead.ask()  # the dead worker's trial: asked, never beaten, never told
    params = {p.name: p.suggest(orphan) for p in _space(base)}
    assert workers.beatless_running_ids(dead) == [orphan._trial_id]

    deadline = time.monotonic() + 240
    study = tune.run_study(
        base,
        trials=2,
        storage=storage,
        study_name=name,
        space=_space(base),
        heartbeat=1,
        log=lambda s: None,
        should_stop=lambda: time.monotonic() > deadline,
    )
    trials = study.get_trials(deepcopy=False)
    assert trials[orphan.number].state == TrialState.FAIL
    retries = [t for t in trials if t.user_attrs.get("retry_of") == orphan.number]
    assert len(retries) == 1 and retries[0].state == TrialState.COMPLETE
    assert retries[0].params == params
    assert retries[0].user_attrs["retry_reason"] == "worker lost before its first heartbeat"
    assert len(study.get_trials(states=(TrialState.COMPLETE,))) == 2
    assert not study.get_trials(states=(TrialState.RUNNING, TrialState.WAITING))


def test_batched_and_sequential_trials_agree(tmp_path):
    base = make_config("reinforce", hidden_dim=32, **BASE)
    points = [
        {"lr_policy": lp, "lr_value": lv} for lp, lv in [(1e-3, 1e-3), (3e-3, 2e-4), (5e-4, 5e-3)]
    ]
    out = {}
    for batch in (1, 3):
        study = tune.run_study(
            base,
            trials=3,
            batch=batch,
            storage=f"sqlite:///{tmp_path}/b{batch}.db",
            space=_space(base),
            enqueue=points,
            log=lambda s: None,
        )
        out[batch] = {
            (t.params["lr_policy"], t.params["lr_value"]): t.value
            for t in study.get_trials(states=(TrialState.COMPLETE,))
        }
    assert set(out[1]) == set(out[3]) and len(out[1]) == 3
    for k in out[1]:
        assert out[1][k] == pytest.approx(out[3][k], rel=1e-6)


def test_a_batch_of_two_shapes_compiles_the_second_while_the_first_trains(tmp_path, monkeypatch):
    """A batch whose trials fall into two shape groups trains them one program after the
    other; the second group's program is handed to ``experiment.prepare`` (with the
    members it is padded to) before the first trains, and the trials score what they
    score without it."""
    base = make_config("reinforce", hidden_dim=32, **BASE)
    space = tune.search_space(base, {"hidden_dim": {"choices": [32, 16]}})
    points = [
        {"hidden_dim": h, "lr_policy": lp, "lr_value": 1e-3}
        for h, lp in [(32, 1e-3), (16, 3e-3), (32, 5e-4)]
    ]
    calls, futures, real = [], [], experiment.prepare

    def spy(cfgs, pad_to=None):
        calls.append(([c.hidden_dim for c in cfgs], pad_to))
        futures.append(real(cfgs, pad_to))
        return futures[-1]

    out = {}
    for name, prepare in (("ahead", spy), ("not", lambda cfgs, pad_to=None: None)):
        monkeypatch.setattr(experiment, "prepare", prepare)
        study = tune.run_study(
            base, trials=3, batch=3, storage=f"sqlite:///{tmp_path}/{name}.db", space=space,
            enqueue=points, log=lambda s: None,
        )  # fmt: skip
        done = study.get_trials(states=(TrialState.COMPLETE,))
        assert [t.user_attrs["group_size"] for t in done] == [2, 1, 2]
        out[name] = [(t.params["hidden_dim"], t.params["lr_policy"], t.value) for t in done]
    assert calls == [([16], 2)]  # the second group: one trial of 2 seeds
    assert futures[0].exception() is None
    assert out["ahead"] == out["not"]


def test_a_stop_while_the_first_group_trains_leaves_the_next_untrained_and_queued_again(
    tmp_path, monkeypatch
):
    """Stopped (Ctrl-C) while the first of two shape groups trains, the worker trains no
    later group: its trial fails as stopped and is queued again, as a stopped trial is,
    and the next run trains it."""
    base = make_config("reinforce", hidden_dim=32, **BASE)
    space = tune.search_space(base, {"hidden_dim": {"choices": [32, 16]}})
    points = [{"hidden_dim": h, "lr_policy": 1e-3, "lr_value": 1e-3} for h in (32, 16)]
    trained, real = [], tune.train_together

    def spy(cfgs, **kw):
        trained.append([c.hidden_dim for c in cfgs])
        return real(cfgs, **kw)

    monkeypatch.setattr(tune, "train_together", spy)
    storage = f"sqlite:///{tmp_path}/s.db"
    calls = {"n": 0}

    def stop_in_the_first_chunk():  # run_study asks once, then once per chunk
        calls["n"] += 1
        return calls["n"] >= 2

    kw = dict(trials=2, batch=2, storage=storage, space=space, log=lambda s: None)
    study = tune.run_study(base, enqueue=points, should_stop=stop_in_the_first_chunk, **kw)
    assert trained == [[32]]
    second = study.trials[1]
    assert second.params["hidden_dim"] == 16 and second.state == TrialState.FAIL
    assert second.user_attrs["fail_reason"] == "stopped before the end"
    (retry,) = [t for t in study.trials if t.user_attrs.get("retry_of") == 1]
    assert retry.state == TrialState.WAITING
    study = tune.run_study(base, **kw)
    assert [16] in trained[1:]
    done = study.trials[retry.number]
    assert done.state == TrialState.COMPLETE and done.params == second.params


def test_diverging_trial_is_failed_with_reason(tmp_path):
    base = make_config("dqn", hidden_dim=16, batch_size=8, episodes=5, seeds=1, eval_episodes=0)
    space = tune.search_space(base, {"hidden_dim": 16, "batch_size": 8, "lr": {"choices": [1e8]}})
    study = tune.run_study(
        base,
        trials=1,
        batch=1,
        storage=f"sqlite:///{tmp_path}/d.db",
        space=space,
        log=lambda s: None,
        max_failures=2,
    )
    failed = study.get_trials(states=(TrialState.FAIL,))
    # every trial diverges, so the study cannot complete; it gives up after failing
    assert failed and "diverged" in failed[0].user_attrs["fail_reason"]
    assert "seed 0 at episode" in failed[0].user_attrs["fail_reason"]
    assert len(failed) == 2  # gave up after max_failures


def test_tune_cli_and_plot(tmp_path):
    space = tmp_path / "space.toml"
    space.write_text("hidden_dim = 32\n[lr_policy]\nlow = 1e-4\nhigh = 1e-2\nlog = true\n")
    out = tmp_path / "t"
    assert (
        main(
            [
                "tune",
                "--algo",
                "reinforce",
                "--baseline",
                "td0",
                "--trials",
                "4",
                "--batch",
                "2",
                "--seeds",
                "1",
                "--episodes",
                "4",
                "--space",
                str(space),
                "--out",
                str(out),
                "--export-best",
                str(tmp_path / "b.toml"),
                "--quiet",
            ]
        )
        == 0
    )
    assert (out / "study.db").is_file() and (out / "best.toml").is_file()
    assert from_dict(load_toml(tmp_path / "b.toml")).hidden_dim == 32
    assert main(["tune-plot", str(out)]) == 0
    assert (out / "parallel_coordinates.png").read_bytes()[:4] == b"\x89PNG"


def test_bad_search_space(tmp_path):
    base = make_config("dqn")
    with pytest.raises(Exception, match="not a hyperparameter"):
        tune.search_space(base, {"lr_policy": {"low": 1, "high": 2}})
    with pytest.raises(Exception, match="need 0 < low < high"):
        tune.search_space(base, {"lr": {"low": 0.0, "high": 1e-2, "log": True}})


@pytest.mark.skipif(postgres_unreachable() is not None, reason=str(postgres_unreachable()))
def test_two_workers_share_a_postgres_study(tmp_path):
    import optuna

    name = f"test-{uuid.uuid4().hex[:8]}"
    space = tmp_path / "space.toml"
    space.write_text("hidden_dim = 32\n")
    cmd = cli(
        "tune",
        "--algo",
        "reinforce",
        "--baseline",
        "td0",
        "--trials",
        "6",
        "--batch",
        "2",
        "--seeds",
        "1",
        "--episodes",
        "4",
        "--space",
        str(space),
        "--storage",
        POSTGRES,
        "--study",
        name,
        "--quiet",
    )
    procs = [
        subprocess.Popen(
            [*cmd, "--out", str(tmp_path / f"w{k}")],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for k in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, e) in zip(procs, outs):
        assert p.returncode == 0, e
    study = optuna.load_study(study_name=name, storage=POSTGRES)
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(complete) == 6  # exactly the number asked for
    numbers = [t.number for t in study.trials]
    assert len(numbers) == len(set(numbers))  # no duplicates
    # two processes with one sampler seed: still no point drawn twice (trial-seeded TPE)
    points = [tuple(sorted(t.params.items())) for t in complete]
    assert len(points) == len(set(points))
    assert not study.get_trials(states=(TrialState.RUNNING, TrialState.WAITING))  # none lost
    # both workers did some of the work
    assert all("best of" in o for o, _ in outs)


def _open_at_once(storage: str, n: int = 4) -> list[tuple[int, str]]:
    """``n`` processes open ``storage`` (two study names between them) at the same instant,
    after their imports: (exit code, output) of each."""
    t0 = time.time() + 8  # past every process's imports, even on a loaded 2-core machine
    code = (
        "import sys, time; import optuna, sqlalchemy; from rlsweep.tune import open_study\n"
        f"time.sleep(max(0.0, {t0} - time.time()))\n"
        f"open_study({storage!r}, 'race-' + sys.argv[1], 0, 2)"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, str(k % 2)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for k in range(n)
    ]
    return [(p.wait(timeout=120), p.communicate()[0]) for p in procs]


def test_workers_started_together_on_a_fresh_sqlite_file_all_open_it(tmp_path):
    """Optuna creates its tables on first opening; without workers._schema_lock one of four
    processes failed here in some runs ("table alembic_version already exists")."""
    import optuna

    url = f"sqlite:///{tmp_path / 'study.db'}"
    for rc, out in _open_at_once(url):
        assert rc == 0, out
    assert sorted(optuna.get_all_study_names(url)) == ["race-0", "race-1"]


@pytest.mark.skipif(postgres_unreachable() is not None, reason=str(postgres_unreachable()))
def test_workers_started_together_on_a_fresh_postgres_database_all_open_it():
    """Without tune._schema_lock up to three of four failed here in most runs
    (UniqueViolation on pg_type_typname_nsp_index, DuplicateTable), as did CI's first run
    with a server, in tests/test_study.py's two workers."""
    import optuna
    import sqlalchemy

    db = f"race_{uuid.uuid4().hex[:8]}"
    admin = sqlalchemy.create_engine(POSTGRES, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(sqlalchemy.text(f"CREATE DATABASE {db}"))
    url = POSTGRES.rsplit("/", 1)[0] + "/" + db
    try:
        for rc, out in _open_at_once(url):
            assert rc == 0, out
        assert sorted(optuna.get_all_study_names(url)) == ["race-0", "race-1"]
    finally:
        sqlalchemy.create_engine(url).dispose()
        with admin.connect() as c:
            c.execute(sqlalchemy.text(f"DROP DATABASE IF EXISTS {db} WITH (FORCE)"))
        admin.dispose()


@pytest.mark.slow  # about 40 s
def test_report_with_sweeps(tmp_path):
    import json

    out = tmp_path / "t"
    assert (
        main(
            [
                "tune",
                "--algo",
                "reinforce",
                "--trials",
                "3",
                "--batch",
                "3",
                "--seeds",
                "1",
                "--episodes",
                "3",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    rep = tmp_path / "rep"
    assert (
        main(
            [
                "report",
                "--quick",
                "--envs",
                "CartPole-v1",
                "--episodes",
                "3",
                "--seeds",
                "1",
                "--eval-episodes",
                "1",
                "--with-sweeps",
                str(out),
                "--out",
                str(rep),
                "--quiet",
            ]
        )
        == 0
    )
    data = json.loads((rep / "report.json").read_text())
    (study,) = data["sweeps"][0]["studies"]
    assert study["trials"] == 3 and (rep / study["file"]).read_bytes()[:4] == b"\x89PNG"
    assert "Hyperparameter sweeps" in (rep / "index.html").read_text()
    assert main(["report", "--with-sweeps", str(tmp_path / "nope"), "--out", str(rep)]) == 2


def test_a_stopped_trial_resumes_from_its_checkpoint_when_retried(tmp_path):
    # 48 episodes: no gradient-variance probe, so the programs other tests train
    base = make_config("reinforce", hidden_dim=32, **{**BASE, "episodes": 48})
    space = _space(base)
    calls = {"n": 0}

    def stop_after_the_first_chunk():  # run_study asks once, then once per chunk
        calls["n"] += 1  # (its 256 steps end a few of the 48 episodes, never all)
        return calls["n"] >= 2

    storage = f"sqlite:///{tmp_path / 's.db'}"
    folder = tmp_path / "checkpoints"
    kw = dict(storage=storage, space=space, checkpoint_dir=folder, checkpoint_every=1e9)
    logs = []
    tune.run_study(base, trials=1, should_stop=stop_after_the_first_chunk, log=logs.append, **kw)
    assert len(list(folder.glob("*.ckpt"))) == 1  # a stop saves the trial's program
    study = tune.run_study(base, trials=1, log=logs.append, **kw)
    first, retry = study.trials[0], study.trials[-1]
    assert first.state == TrialState.FAIL and retry.state == TrialState.COMPLETE
    assert retry.user_attrs["retry_of"] == first.number and retry.params == first.params
    resumed = [m for m in logs if f"trial(s) {retry.number}: resumed from checkpoint" in m]
    assert resumed and ": 0 of" not in resumed[0]  # from where the stop left it
    assert not list(folder.glob("*.ckpt"))  # removed once the trial finished
    # what an uninterrupted trial of the same parameters scores, exactly
    whole = tune.run_study(
        base, trials=1, storage=f"sqlite:///{tmp_path / 'w.db'}", space=space,
        enqueue=[first.params], log=lambda s: None,
    )  # fmt: skip
    assert whole.trials[0].params == first.params
    assert retry.value == whole.trials[0].value
    assert retry.user_attrs["regret_per_seed"] == whole.trials[0].user_attrs["regret_per_seed"]


@pytest.mark.parametrize(
    "algo,kw",
    [
        ("dqn", dict(hidden_dim=16, batch_size=8, env="CartPole-v1")),
        pytest.param("reinforce", dict(hidden_dim=16, env="CartPole-v1"), marks=pytest.mark.slow),
        # the host programs of test_host.py's learner: one compile serves both tests
        ("reinforce", dict(hidden_dim=64, baseline="td0", env="CartPole-v1", backend="host")),
    ],
    ids=["dqn-fused", "reinforce-fused", "reinforce-host"],
)
def test_a_frozen_member_stops_where_it_is_and_the_others_are_unchanged(algo, kw):
    """``train_together(freeze=...)``, what a pruned trial's members get: the member named
    stops at the chunk boundary, and every other member trains exactly as without it."""
    from rlsweep.experiment import train_together

    cfgs = [make_config(algo, episodes=30, seeds=2, eval_episodes=0, seed=s, **kw) for s in (0, 2)]
    calls = []

    def freeze(info):  # at the first chunk boundary where member 1 is mid-run
        done = int(info.episodes_done[1])
        if not calls and 0 < done < 30:
            calls.append(done)
            return [1]
        return []

    plain = train_together(cfgs, evaluate=False)
    frozen = train_together(cfgs, evaluate=False, freeze=freeze, chunk_seconds=0.05)
    assert calls, "the test needs a chunk that ends mid-run"
    at = calls[0]
    stopped = frozen[0]
    # the frozen member (run 0, seed 1) kept only what it had done by the first chunk
    assert np.count_nonzero(stopped.lengths[1]) == at
    assert np.array_equal(stopped.returns[1, :at], plain[0].returns[1, :at])
    # the others: bit for bit the run without freezing
    assert np.array_equal(stopped.returns[0], plain[0].returns[0])
    assert np.array_equal(frozen[1].returns, plain[1].returns)
    assert np.count_nonzero(frozen[1].lengths) == 2 * 30


def test_median_pruner_stops_bad_trials_by_its_rule(tmp_path):
    """--pruner median: trials report their projected regret every tenth of the budget; a
    trial is pruned exactly when its best value so far is worse than the complete trials'
    median at an episode past the warm-up (Optuna's rule); pruned trials count against
    --trials and stop early."""
    base = make_config(
        "reinforce", hidden_dim=32, baseline="none", episodes=40, seeds=2, eval_episodes=0,
        seed=tune.TUNING_SEED_BASE,
    )  # fmt: skip
    # a huge learning rate collapses the policy onto one action: ~9 steps an episode,
    # against ~22 for the nearly random policies of small ones
    space = tune.search_space(
        base, {"hidden_dim": 32, "lr_policy": {"low": 1e-4, "high": 2.0, "log": True}}
    )
    good = [{"lr_policy": lr} for lr in (1e-4, 2e-4, 3e-4, 4e-4, 5e-4)]
    bad = [{"lr_policy": lr} for lr in (1.0, 1.5, 2.0)]
    study = tune.run_study(
        base, trials=8, storage=f"sqlite:///{tmp_path}/p.db", space=space,
        enqueue=good + bad, pruner="median", log=lambda s: None, chunk_seconds=0.01,
    )  # fmt: skip
    trials = sorted(study.get_trials(), key=lambda t: t.number)
    finished = [t for t in trials if not t.user_attrs.get("surplus")]
    assert len(finished) == 8 and all(
        t.state in (TrialState.COMPLETE, TrialState.PRUNED) for t in finished
    )
    every, warm = tune.report_interval(40), 40 // 5
    pruned = [t for t in finished if t.state == TrialState.PRUNED]
    assert [t.params["lr_policy"] for t in pruned] == [1.0, 1.5, 2.0]
    for t in finished:
        values = t.intermediate_values
        steps = sorted(values)
        assert steps == list(range(every, steps[-1] + 1, every))
        if t.state == TrialState.COMPLETE:
            assert steps[-1] == 40 and values[40] == pytest.approx(t.value)
        # the rule, replayed: the median of the trials complete before it, at each step
        earlier = [u for u in finished if u.number < t.number and u.state == TrialState.COMPLETE]
        prunes = [
            s for s in steps
            if len(earlier) >= 5 and warm <= s < 40
            and min(values[r] for r in steps if r <= s)
            > np.median([u.intermediate_values[s] for u in earlier])
        ]  # fmt: skip
        if t.state == TrialState.PRUNED:
            # pruned at the first step the rule fired (a chunk may report several steps)
            assert prunes and prunes[-1] == steps[-1] == t.user_attrs["pruned_at_episode"]
        else:
            assert not prunes


def test_a_resumed_or_shared_sweep_draws_new_points_and_the_same_as_one_run_through(tmp_path):
    """TPE's draws are seeded by trial number: a sweep resumed in another process (a new
    study object) or shared by two workers does not draw its first points again, and asks
    exactly the points an uninterrupted sweep asks (random start-up and TPE alike)."""
    base = make_config("reinforce", hidden_dim=32, **BASE)
    space = _space(base)

    def ask_tell(study, n):
        for _ in range(n):
            t = study.ask()
            params = {p.name: p.suggest(t) for p in space}
            study.tell(t, sum(np.log(abs(v) + 1e-9) for v in params.values() if v))

    def points(study):
        return [tuple(sorted(t.params.items())) for t in study.get_trials()]

    through = tune.open_study(f"sqlite:///{tmp_path / 'a.db'}", "s", 0, 1)
    ask_tell(through, 14)  # past the 10 random start-up trials, into TPE
    resumed = f"sqlite:///{tmp_path / 'b.db'}"
    for n in (3, 9, 2):  # three processes' worth of study objects, one after another
        ask_tell(tune.open_study(resumed, "s", 0, 1), n)
    assert points(tune.open_study(resumed, "s", 0, 1)) == points(through)
    assert len(set(points(through))) == 14  # no point drawn twice
    # two workers on one storage, asking in turn: no trial repeats another's point
    shared = f"sqlite:///{tmp_path / 'c.db'}"
    w1, w2 = (tune.open_study(shared, "s", 0, 2) for _ in range(2))
    asked = [w.ask() for w in (w1, w2, w1, w2)]
    drawn = [tuple(p.suggest(t) for p in space) for t in asked]
    assert len(set(drawn)) == 4
    # another sampler seed, another sweep
    other = tune.open_study(f"sqlite:///{tmp_path / 'd.db'}", "s", 1, 1)
    ask_tell(other, 3)
    assert points(other) != points(through)[:3]
