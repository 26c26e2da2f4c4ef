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

# 48 episodes: below the gradient-variance probe's period, so both runs train programs
# other tests train too (a run shorter than the period compiles no probe)
BASE = dict(env="CartPole-v1", episodes=48, hidden_dim=32, eval_episodes=0, seeds=5)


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
    # 5 and 10 seeds cannot decide it (p 0.16 against a level of 0.0037, then 0.065 against
    # 0.0083); at 15 both claims are (p 0.0093, below levels of 0.019 and 0.039)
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


# ``rlsweep report --until-decided``: the seed study's claims as the family
REINFORCE = ["cartpole-reinforce", "cartpole-reinforce-td0"]
REPORT = ["report", "--only", *REINFORCE, "--episodes", "60", "--eval-episodes", "0",
          "--quiet", "--until-decided", "--looks", "5", "10", "15"]  # fmt: skip
LOOKS = [5, 10, 15]


@pytest.fixture(scope="module")
def seq_report(tmp_path_factory):
    """The CartPole REINFORCE claims, first with a budget too small for look 2, then to
    the end; what each left on disk."""
    out = tmp_path_factory.mktemp("seq-report")
    assert main([*REPORT, "--out", str(out), "--budget", "1"]) == 0
    stopped = json.loads((out / "report.json").read_text())
    runs = sorted((out / "runs").glob("*/summary.json"))
    first = {p.parent: (p.parent / "episodes.csv").read_bytes() for p in runs}
    assert main([*REPORT, "--out", str(out)]) == 0
    return out, stopped, first


def _family(data: dict) -> list[dict]:
    return [c for c in data["claims"] if c.get("outcome")]


@pytest.mark.xdist_group("seq-report")
def test_report_until_decided_tests_the_claims_look_by_look(seq_report, capsys):
    out, stopped, first = seq_report
    capsys.readouterr()
    data = json.loads((out / "report.json").read_text())
    assert data["sequential"]["design"]["looks"] == LOOKS
    rows = _family(data)
    # the CartPole claims on two runs: final, regret, the gradient variance, the spread
    assert len(rows) == 4, [c["key"] for c in data["claims"]]
    for row in rows:
        seen = [look["seeds"] for look in row["looks"]]
        assert seen == LOOKS[: len(seen)]
        assert row["n"][0] == seen[-1]  # the row as the look that closed it saw it
        last = row["looks"][-1]
        assert row["p"] == last["p"] and row["level"] == last["level"]
        assert all(look["verdict"] == "open" for look in row["looks"][:-1])
        if row["outcome"] == "decided":
            assert last["p"] <= last["level"] and row["mde"] is None
            assert row["verdict"] == ("supported" if row["direction"] == row["sign"]
                                      else "contradicted")  # fmt: skip
        else:
            assert row["verdict"] == "inconclusive" and row["outcome"] == "futile"
        # each look's level is its share of the 5% at that look: below the fixed 5% / rows
        assert all(look["level"] < 0.05 / len(rows) for look in row["looks"])
    # the budget left look 2 unstarted: every row open at 5 seeds (no futility before
    # half the seeds), the page says so
    assert stopped["sequential"]["stopped"] is True
    assert {c["verdict"] for c in _family(stopped)} == {"open"}
    assert all(len(c["looks"]) == 1 for c in _family(stopped))
    # seeds 0-4 are the finished runs, untouched; a look's seeds train, as runs of their
    # own, only for the runs that a row still open at that look reads
    for path, before in first.items():
        assert (path / "episodes.csv").read_bytes() == before
        td0 = load_run(path, params=False).config.baseline == "td0"
        preset = REINFORCE[1] if td0 else REINFORCE[0]
        needed = [n for n in LOOKS[1:] if any(
            preset in row["runs"] and n in [look["seeds"] for look in row["looks"]]
            for row in rows)]  # fmt: skip
        assert [e.name for e in extensions(path)] == [f"seeds-{n - 5}-{n - 1}" for n in needed]
        looks = json.loads((path / "more" / "looks.json").read_text())
        assert [look["seeds"] for look in looks] == [5, 5, *needed]  # the budget's, then all
    assert len(extensions(next(iter(first)))) + len(extensions(list(first)[1])) > 0
    html = (out / "index.html").read_text()
    assert "seeds until decided" in html and "looks at 5 seeds" in html
    used = sum(len(json.loads(p.read_text())["seeds"]) for p in (out / "runs").rglob(
        "summary.json"))  # fmt: skip
    assert f"The runs trained {used} seeds in all, against 30 for a fixed 15" in html


@pytest.mark.xdist_group("seq-report")
def test_an_extended_run_is_the_run_trained_with_all_its_seeds_at_once(seq_report, tmp_path):
    """Seeds 5-9 trained as their own population, after seeds 0-4, give the returns a
    10-seed run gives: a seed's run does not depend on the population it trained in."""
    out, _, _ = seq_report
    path = max((p.parent for p in (out / "runs").glob("*/summary.json")),
               key=lambda p: len(extensions(p)))  # fmt: skip
    n = 5 + 5 * len(extensions(path))
    assert n > 5
    run = load_run(path, params=False)
    whole = run_experiment(run.config.replace(seeds=n), tmp_path / "whole", progress=False)
    merged = combined(run, n)
    np.testing.assert_array_equal(merged.returns, whole.returns)
    np.testing.assert_array_equal(merged.end_steps, whole.end_steps)


@pytest.mark.xdist_group("seq-report")
def test_report_until_decided_reruns_without_training(seq_report, capsys):
    out, _, _ = seq_report
    before = json.loads((out / "report.json").read_text())
    assert main([*REPORT, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "training" not in printed
    after = json.loads((out / "report.json").read_text())
    assert [(c["key"], c["verdict"], c["p"]) for c in after["claims"]] == [
        (c["key"], c["verdict"], c["p"]) for c in before["claims"]
    ]


def test_report_until_decided_refuses_bad_options_in_one_line(tmp_path, capsys):
    base = ["report", "--out", str(tmp_path / "r"), "--quiet"]
    for args, message in (
        (["--until-decided", "--seeds", "3"], "--seeds 3 with --until-decided"),
        (["--looks", "5", "10"], "--looks, --max-seeds and --budget go with --until-decided"),
        (["--until-decided", "--looks", "10", "5"], "give increasing seed counts"),
        (["--only", "cartpole-ppo"], "--only: 'cartpole-ppo' is not in the grid"),
    ):
        assert main([*base, *args]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert not (tmp_path / "r").exists()


def test_a_decided_row_is_supported_or_contradicted_by_the_claims_sign():
    """``sequential_rows``: the design's outcome and the test's direction against the
    sign the claim predicts; a row outside the family keeps its own verdict."""
    from rlsweep.seedreport.claims import sequential_rows

    def row(key, sign):
        return {"key": key, "sign": sign, "verdict": "inconclusive", "mde": 1.0,
                "seeds_needed": 30, "p_holm": 0.2, "q_bh": 0.2}  # fmt: skip

    final = [row("a", 1), row("b", -1), row("c", 1), row("d", 1), row("e", 1), row("f", 1)]
    looks = [{"look": 1, "seeds": 5, "p": 0.001, "level": 0.002, "verdict": "decided"}]

    def rec(key, verdict, direction):
        return {"verdict": verdict, "direction": direction, "level": 0.002, "looks": looks,
                "row": row(key, {"b": -1}.get(key, 1))}  # fmt: skip

    # f: a run shorter than its claim's budget decides its test, not the claim
    short = {**rec("f", "decided", -1), "row": {**row("f", 1), "override": "inconclusive"}}
    record = {"claims": {"a": rec("a", "decided", 1), "b": rec("b", "decided", 1),
                         "c": rec("c", "futile", 1), "d": rec("d", "open", 1),
                         "f": short}}  # fmt: skip
    out = {r["key"]: r for r in sequential_rows(record, final)}
    assert [out[k]["verdict"] for k in "abcdef"] == [
        "supported", "contradicted", "inconclusive", "open", "inconclusive", "inconclusive"
    ]  # fmt: skip
    assert out["f"]["outcome"] == "decided"
    assert out["a"]["mde"] is None and out["c"]["mde"] == 1.0  # decided: nothing to add
    assert out["e"].get("outcome") is None and out["e"]["p_holm"] is None
