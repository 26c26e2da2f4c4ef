"""``rlsweep compare --until-decided``: seeds trained only for the claims still open, the
finished runs untouched, every look recorded, and a rerun training nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rlsweep import make_config
from rlsweep.analysis.until_decided import combined, extensions
from rlsweep.cli import main
from rlsweep.experiment import load_run, run_experiment

BASE = dict(env="CartPole-v1", episodes=60, hidden_dim=32, eval_episodes=0, seeds=5)


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("until")
    fast = make_config("reinforce", baseline="td0", lr_policy=0.01, lr_value=0.01, **BASE)
    slow = make_config("reinforce", baseline="none", lr_policy=1e-5, **BASE)  # barely learns
    for name, cfg in (("fast", fast), ("slow", slow)):
        run_experiment(cfg, root / name, progress=False)
    return root


def _compare(capsys, *args) -> dict:
    assert main(["compare", *args, "--until-decided", "--json", "--quiet"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.xdist_group("until-decided")
def test_seeds_are_added_look_by_look_and_the_finished_runs_stay_as_they_were(two_runs, capsys):
    fast, slow = two_runs / "fast", two_runs / "slow"
    before = {p: (p / "episodes.csv").read_bytes() for p in (fast, slow)}
    record = _compare(capsys, str(fast), str(slow), "--looks", "5", "10", "15")
    claims = record["claims"]
    assert set(claims) == {"fast vs slow: final", "fast vs slow: regret"}
    assert record["design"]["looks"] == [5, 10, 15]
    # 5 and 10 seeds cannot decide it (p 0.08, then 0.029 against Holm's 0.017 / 2); at 15
    # both claims are (p 0.0085: the first below the level at 0.025, the second at 0.05)
    assert {c: (r["verdict"], r["seeds"]) for c, r in claims.items()} == {
        c: ("decided", 15) for c in claims
    }
    for rec in claims.values():
        seen = [look["seeds"] for look in rec["looks"]]
        assert seen == [5, 10, 15][: len(seen)] and seen[-1] == rec["seeds"]
        if rec["verdict"] == "decided":  # the learner is better: +, at a level of the design
            assert rec["direction"] == 1 and rec["p"] <= rec["level"]
    top = max(rec["seeds"] for rec in claims.values())
    assert top > 5, claims  # 5 seeds could not decide it: more were trained
    # the finished runs are untouched; the new seeds are runs of their own in RUN/more
    for p in (fast, slow):
        assert (p / "episodes.csv").read_bytes() == before[p]
        ext = extensions(p)
        assert [e.name for e in ext] == [f"seeds-{a}-{a + 4}" for a in range(5, top, 5)]
        looks = json.loads((p / "more" / "looks.json").read_text())
        assert [look["seeds"] for look in looks] == [n for n in (5, 10, 15) if n <= top]
    # a run's first n seeds: its own, then the extensions', each trained as configured
    merged = combined(load_run(fast, params=False), top)
    assert merged.seeds == list(range(top))
    own = load_run(fast, params=False)
    np.testing.assert_array_equal(merged.returns[:5], own.returns)
    first_more = load_run(extensions(fast)[0], params=False)
    np.testing.assert_array_equal(merged.returns[5:10], first_more.returns)

    # run again: every extension is found finished, nothing trains, the same verdicts
    again = _compare(capsys, str(fast), str(slow), "--looks", "5", "10", "15")
    assert {c: r["verdict"] for c, r in again["claims"].items()} == {
        c: r["verdict"] for c, r in claims.items()
    }
    assert all(look["train_s"] < 5 for look in again["looks"])


@pytest.mark.xdist_group("until-decided")
def test_bad_looks_are_refused_in_one_line(two_runs, capsys):
    fast, slow = str(two_runs / "fast"), str(two_runs / "slow")
    for args, message in (
        (["--looks", "10", "5"], "--looks 10 5: give increasing seed counts"),
        (["--looks", "5", "30", "--max-seeds", "20"], "the last look is above --max-seeds 20"),
    ):
        assert main(["compare", fast, slow, "--until-decided", *args]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1


@pytest.mark.xdist_group("until-decided")
def test_a_budget_stops_before_the_look_that_would_overrun_it(two_runs, capsys):
    """Look 2 at 20 seeds needs seeds no run has yet; its estimate (the runs' own seconds
    per seed) is above a 1-second budget, so it is not started and the claims stay open."""
    fast, slow = two_runs / "fast", two_runs / "slow"
    before = {p: [e.name for e in extensions(p)] for p in (fast, slow)}
    args = ["compare", str(fast), str(slow), "--until-decided", "--looks", "5", "20"]
    assert main([*args, "--budget", "1", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "look 2 (20 seeds per run): training fast seeds" in out and "; about " in out
    assert "stopping before look 2: it would take about" in out
    assert "2 claims stay open" in out
    assert {p: [e.name for e in extensions(p)] for p in (fast, slow)} == before
    assert main([*args, "--budget", "0"]) == 2
    assert "--budget 0: give a positive number of seconds" in capsys.readouterr().err
