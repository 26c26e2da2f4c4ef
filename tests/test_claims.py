"""The report's verdicts on the seed's claims, on synthetic runs with a known truth: one
case for each verdict, a diverged seed left out and named, and the same verdicts for a run
in memory and the same run reloaded from disk."""

import json

import numpy as np
import pytest

from rlsweep import make_config
from rlsweep.analysis import stats
from rlsweep.analysis.compare import compare_runs, format_comparison
from rlsweep.experiment import RunResult, load_run, save_run
from rlsweep.seedreport.page import check_claims

E = 500


def _curve(rng, centre, g_min, g_max, n_seeds, noise=5.0):
    e = np.arange(E)[None, :]
    c = centre + rng.normal(0, 10, size=(n_seeds, 1))
    g = g_min + (g_max - g_min) / (1 + np.exp(-(e - c) / 15))
    return np.clip(g + rng.normal(0, noise, size=g.shape), g_min, g_max).round()


def _run(config, returns, diverged_at=None, metrics=None):
    n = returns.shape[0]
    returns = returns.astype(np.float32).copy()
    done = np.full(n, E)
    diverged = np.zeros(n, bool)
    for i, e in (diverged_at or {}).items():
        returns[i, e:] = 0.0  # what the engine's log holds past a diverged member's end
        done[i], diverged[i] = e, True
    summary = {
        "complete": True,
        "per_seed": [
            {"seed": s, "episodes_done": int(d), "diverged": bool(v)}
            for s, d, v in zip(range(n), done, diverged)
        ],
    }
    lengths = np.abs(returns).astype(np.int32)
    return RunResult(
        config=config.replace(seeds=n),
        seeds=list(range(n)),
        returns=returns,
        lengths=lengths,
        end_steps=np.cumsum(lengths, axis=1).astype(np.int32),
        metrics=metrics or {},
        params=[{} for _ in range(n)],
        eval_returns=None,
        summary=summary,
        diverged=diverged,
    )


def _dqn_pair(rng, centre_max, centre_mean, n=5, env="CartPole-v1"):
    lo, hi = (0, 500) if env == "CartPole-v1" else (-500, -80)
    mk = lambda agg: make_config("dqn", aggregation=agg, env=env, episodes=E)  # noqa: E731
    return {
        "cartpole-dqn-max": _run(mk("max"), _curve(rng, centre_max, lo, hi, n)),
        "cartpole-dqn-mean": _run(mk("mean"), _curve(rng, centre_mean, lo, hi, n)),
    }


def _verdicts(claims, claim_start):
    return [c["verdict"] for c in claims if c["claim"].startswith(claim_start)]


@pytest.mark.parametrize(
    "centres, expected",
    [
        ((100, 400), ["supported", "supported"]),  # max learns 300 episodes sooner
        ((400, 100), ["contradicted", "contradicted"]),  # mean learns sooner
        ((200, 200), ["inconclusive", "inconclusive"]),  # the same distribution
    ],
)
def test_each_verdict_of_the_convergence_claim(centres, expected):
    rng = np.random.default_rng(0)
    claims = check_claims(_dqn_pair(rng, *centres))
    got = _verdicts(claims, "Max aggregation")
    assert got == expected, [(c["metric"], c["p"], c["verdict"]) for c in claims]
    assert [c["metric"].split(" ")[0] for c in claims] == ["episodes", "regret"]


def test_too_few_seeds_is_said_not_a_degenerate_interval():
    claims = check_claims(_dqn_pair(np.random.default_rng(1), 100, 400, n=3))
    assert _verdicts(claims, "Max") == ["too few seeds (n=3)"] * 2
    assert all(c["ci"] is None and c["p"] is None for c in claims)


def test_diverged_seed_is_left_out_named_and_reload_gives_the_same_verdicts(tmp_path):
    rng = np.random.default_rng(2)
    runs = _dqn_pair(rng, 150, 350, n=6)
    # seed 4 of mean diverged at episode 200: zeros in memory (0 would count as reaching
    # any Acrobot threshold), NaN after reloading
    mean = runs["cartpole-dqn-mean"]
    runs["cartpole-dqn-mean"] = _run(mean.config, mean.returns, diverged_at={4: 200})
    in_memory = check_claims(runs)
    reloaded = {k: load_run(save_run(r, tmp_path / k, plot=False)) for k, r in runs.items()}
    assert np.isnan(reloaded["cartpole-dqn-mean"].returns[4, 200:]).all()
    from_disk = check_claims(reloaded)
    for a, b in zip(in_memory, from_disk):
        assert a["verdict"] == b["verdict"] and a["p"] == b["p"]
        assert a["estimate"] == pytest.approx(b["estimate"])
    assert in_memory[0]["n"] == [6, 5]
    assert "seeds [4] diverged, left out" in in_memory[0]["detail"]


def _reinforce_runs(rng, log_ratio, centres, n=5, stuck_none=0, noise_none=5.0):
    """Both tasks' REINFORCE pair: ``centres`` (td0, none) of the learning curves; the
    first ``stuck_none`` seeds without the baseline never learn."""
    out = {}
    for env, prefix, lo, hi in (("CartPole-v1", "cartpole", 0, 500),
                                ("Acrobot-v1", "acrobot", -500, -80)):  # fmt: skip
        cfg = make_config("reinforce", env=env, episodes=E)
        none = _curve(rng, centres[1], lo, hi, n, noise=noise_none)
        none[:stuck_none] = lo
        td0 = _curve(rng, centres[0], lo, hi, n)
        every = slice(49, E, 50)
        metrics = {}
        base = rng.lognormal(3, 1, size=(n, 10))
        r = log_ratio[env] + rng.normal(0, 0.1, size=(n, 10))
        for reading, scale in (("", 0.3), ("_raw", 1.0)):
            with_b, without = (np.full((n, E), np.nan, np.float32) for _ in range(2))
            without[:, every], with_b[:, every] = base, base * np.exp(scale * r)
            metrics[f"diagnostics/grad_var{reading}_baseline"] = with_b
            metrics[f"diagnostics/grad_var{reading}_no_baseline"] = without
        out[f"{prefix}-reinforce"] = _run(cfg, none)
        out[f"{prefix}-reinforce-td0"] = _run(cfg.replace(baseline="td0"), td0, metrics=metrics)
    return out


def test_baseline_claims_each_test_what_the_seed_says():
    """At 10 seeds a baseline that learns 350 episodes sooner, with seeds that jump less
    around the run's median curve, is 'much better' in final return and regret on both
    tasks, the raw gradient variance falls, the trend is consistent, and the spread across
    seeds is smaller."""
    rng = np.random.default_rng(3)
    runs = _reinforce_runs(rng, {"CartPole-v1": -0.2, "Acrobot-v1": -1.5}, (100, 450), n=10,
                           noise_none=60.0)  # fmt: skip
    claims = check_claims(runs)
    assert _verdicts(claims, "The TD(0) baseline makes") == ["supported"] * 4
    better = [c for c in claims if c["claim"].startswith("The TD(0) baseline makes")]
    assert [c["metric"].split(" ")[0] for c in better] == ["final"] * 2 + ["regret"] * 2
    assert all(c["superiority"] > 0.9 for c in better)
    assert _verdicts(claims, "The TD(0) baseline reduces") == ["supported"] * 2
    gv = [c for c in claims if c["claim"].startswith("The TD(0) baseline reduces")]
    assert gv[1]["estimate"] == pytest.approx(-1.5, abs=0.15)  # the median raw log ratio
    assert "standardised" in gv[1]["detail"]  # the training's reading, shown, not tested
    assert _verdicts(claims, "... and leads to more stable") == ["supported"] * 2
    assert _verdicts(claims, "Performance trends are consistent") == ["supported"]
    # Holm's adjusted p is never below the raw one, and decides the verdict
    for c in claims:
        if c["p"] is not None:
            assert c["p_holm"] >= c["p"] and c["q_bh"] <= c["p_holm"] + 1e-12


def test_the_interaction_row_tests_the_difference_of_effects_on_a_common_scale():
    """'especially on Acrobot-v1': the effect on Acrobot-v1 minus the effect on
    CartPole-v1, each as a fraction of its task's return range. Equal curves on both tasks
    give equal normalised effects: undecided; a baseline that helps only on Acrobot-v1 is
    decided in the claim's favour."""
    rng = np.random.default_rng(7)
    runs = _reinforce_runs(rng, {"CartPole-v1": -0.2, "Acrobot-v1": -0.2}, (100, 450), n=10)
    row = [c for c in check_claims(runs) if c["claim"] == "... especially on Acrobot-v1"]
    assert len(row) == 1 and row[0]["verdict"] == "inconclusive", row
    assert abs(row[0]["estimate"]) < 0.1
    runs["cartpole-reinforce-td0"] = _run(
        runs["cartpole-reinforce-td0"].config, runs["cartpole-reinforce"].returns
    )
    row = [c for c in check_claims(runs) if c["claim"] == "... especially on Acrobot-v1"][0]
    assert row["verdict"] == "supported" and row["estimate"] > 0.2, row


def test_opposite_trends_on_the_two_tasks_contradict_consistency():
    rng = np.random.default_rng(8)
    runs = _reinforce_runs(rng, {"CartPole-v1": -0.2, "Acrobot-v1": -0.2}, (100, 450), n=10)
    acro = runs["acrobot-reinforce-td0"]
    runs["acrobot-reinforce-td0"] = _run(acro.config, runs["acrobot-reinforce"].returns)
    runs["acrobot-reinforce"] = _run(runs["acrobot-reinforce"].config, acro.returns)
    claims = check_claims(runs)
    assert _verdicts(claims, "Performance trends are consistent") == ["contradicted"]
    # final return, then regret; CartPole-v1, then Acrobot-v1
    assert _verdicts(claims, "The TD(0) baseline makes") == ["supported", "contradicted"] * 2


def test_at_five_seeds_the_family_cannot_decide_and_every_row_says_what_it_would_need():
    """Ten rows at 5 against 5 seeds: the smallest p of an exact two-run test, 2/252,
    cannot pass Holm's first step (0.05 / rows), the sign and binomial tests cannot go
    below 1/16; so nothing is decided, the family says so, and every undecided row states
    what it could have detected and the seeds it would need."""
    from rlsweep.seedreport.claims import family_summary

    rng = np.random.default_rng(9)
    runs = _reinforce_runs(rng, {"CartPole-v1": -0.2, "Acrobot-v1": -1.5}, (100, 450))
    claims = check_claims(runs)
    fam = family_summary(claims)
    assert fam["tested"] >= 7 and fam["decided"] == 0
    assert fam["first_step"] < stats.smallest_p(5, 5)
    pairs = [c for c in claims if c["kind"] == "pair"]
    assert pairs and not any(c["decidable"] for c in pairs)
    assert all(c["verdict"] in ("inconclusive",) for c in pairs)
    for c in pairs:  # no effect is detectable at the family's level; 6 seeds would do
        assert c["mde"] is None and c["seeds_needed"] >= 6
    gv = [c for c in claims if c["kind"] == "paired"]
    assert [c["verdict"] for c in gv] == ["too few seeds (n=5)"] * 2
    assert all(c["seeds_needed"] >= 6 for c in gv)


def test_compare_any_runs_and_its_readings():
    rng = np.random.default_rng(4)
    runs = _dqn_pair(rng, 100, 400)
    data = compare_runs(list(runs.values()), ["max", "mean"])
    tests = data["pairs"][0]["tests"]
    assert tests["regret"]["reading"].startswith("max has lower regret than mean (p = ")
    assert tests["threshold"]["reading"].startswith("max reaches the threshold earlier")
    assert tests["final"]["ci"][0] > 0  # the difference max - mean lies above 0
    assert data["runs"][0]["final"]["std_ddof1"] == pytest.approx(
        np.std(runs["cartpole-dqn-max"].returns[:, -100:].mean(1), ddof=1), rel=1e-4
    )
    text = format_comparison(data)
    assert "max has lower regret than mean" in text
    same = compare_runs([runs["cartpole-dqn-max"], runs["cartpole-dqn-max"]], ["a", "b"])
    assert "no difference detected at 5/5 seeds" in same["pairs"][0]["tests"]["regret"]["reading"]


def test_compare_command(tmp_path, capsys):
    from rlsweep.cli import main

    rng = np.random.default_rng(6)
    runs = _dqn_pair(rng, 100, 400)
    a = save_run(runs["cartpole-dqn-max"], tmp_path / "a", plot=False)
    b = save_run(runs["cartpole-dqn-mean"], tmp_path / "b", plot=False)
    assert main(["compare", str(a), str(b), "--names", "max", "mean"]) == 0
    out = capsys.readouterr().out
    assert "max has lower regret than mean (p = " in out
    assert main(["compare", str(a), str(b), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["pairs"][0]["tests"]["regret"]["direction"] == 1
    # another task, one run, a missing folder, a name count that does not fit: one line each
    other = runs["cartpole-dqn-mean"]
    c = save_run(_run(other.config.replace(env="Acrobot-v1"), other.returns - 500), tmp_path / "c",
                 plot=False)  # fmt: skip
    for argv in (
        [str(a), str(c)], [str(a)], [str(a), str(tmp_path / "none")],
        [str(a), str(b), "--names", "x"],
    ):  # fmt: skip
        assert main(["compare", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("rlsweep: error:") and "\n" not in err, err


def test_controls_separate_the_aggregation_from_the_tuning():
    """``report --controls``: each aggregation with the other preset's tuned values. The
    control runs are the other preset with the aggregation changed, train in the presets'
    compiled programs, and add one row per preset's values and task to the family; the
    presets' row names the fields they differ in. Here the aggregation does nothing and the
    learning rate everything: the presets' rows read 'supported', the controls' do not."""
    from rlsweep.experiment import group_by_program
    from rlsweep.presets import load_preset
    from rlsweep.seedreport.report import report_experiments

    exps = report_experiments(["CartPole-v1"], episodes=E, controls=True)
    by = {ex.name: ex.config for ex in exps}
    assert len(exps) == 6
    ctl = by["cartpole-dqn-mean-on-max-hp"]
    assert ctl.aggregation == "mean" and ctl.lr == load_preset("cartpole-dqn-max")["lr"]
    assert by["cartpole-dqn-max-on-mean-hp"].replace(aggregation="mean") == by["cartpole-dqn-mean"]
    dqn = [c for n, c in by.items() if "dqn" in n]
    assert len(group_by_program(dqn)) == len(group_by_program(dqn[:2]))

    rng = np.random.default_rng(30)
    n = 10
    runs = {}
    for name, cfg in by.items():
        if "dqn" not in name:
            continue
        lr_of_max = cfg.lr == by["cartpole-dqn-max"].lr  # the max preset's values learn sooner
        runs[name] = _run(cfg, _curve(rng, 100 if lr_of_max else 400, 0, 500, n))
    claims = check_claims(runs)
    main = [c for c in claims if c["claim"] == "Max aggregation converges earlier than mean "
            "aggregation"]  # fmt: skip
    assert [c["verdict"] for c in main] == ["supported", "supported"]
    assert "lr (" in main[1]["note"] and "target_update (50 / 10)" in main[1]["note"]
    controls = [c for c in claims if c["claim"].endswith("at fixed hyperparameters")]
    assert len(controls) == 2 and all(c["verdict"] == "inconclusive" for c in controls)
    assert all("differ in the aggregation alone" in c["note"] for c in controls)
    assert len(check_claims({k: v for k, v in runs.items() if "-on-" not in k})) == len(claims) - 2


def test_compare_on_a_task_with_no_known_best_return_or_threshold_says_so():
    """Pendulum-v1 has neither a known G_max nor a threshold: compare tests what is
    defined (final performance), leaves regret and time to threshold out, and the table
    says why, instead of failing."""
    rng = np.random.default_rng(3)
    cfg = make_config("sac", env="Pendulum-v1", episodes=E)
    a = _run(cfg, _curve(rng, 150, -1500, -150, 6))
    b = _run(cfg, _curve(rng, 300, -1500, -150, 6))
    data = compare_runs([a, b], names=["early", "late"])
    tests = data["pairs"][0]["tests"]
    assert "final" in tests and "regret" not in tests and "threshold" not in tests
    assert data["runs"][0]["regret"] is None and data["runs"][0]["threshold"]["reached"] is None
    text = format_comparison(data)
    assert (
        "Pendulum-v1 has no known best return G_max (so no regret) and no known threshold" in text
    )
    assert "; give --return-range WORST BEST and --threshold RETURN" in text


def test_a_task_described_by_the_user_gets_regret_and_time_to_threshold(monkeypatch, tmp_path):
    """``describe_task`` (``--return-range``, ``--threshold``) supplies what rlsweep does not
    know of Pendulum-v1: compare then tests regret against the given G_max and the episodes
    to the given threshold; nonsense is refused in one line; a Gymnasium task with a
    reward threshold of its own (LunarLander-v3's 200) has it without being told."""
    from rlsweep import envs
    from rlsweep.cli import main
    from rlsweep.config import ConfigError

    monkeypatch.setattr(envs, "_GIVEN", {})
    assert envs.task_info("LunarLander-v3").threshold == 200.0
    assert envs.task_info("Breakout-MinAtar").threshold is None  # gymnax's: none known
    rng = np.random.default_rng(3)
    cfg = make_config("sac", env="Pendulum-v1", episodes=E)
    runs = [_run(cfg, _curve(rng, t, -1500, -150, 6)) for t in (150, 300)]
    for i, r in enumerate(runs):
        save_run(r, tmp_path / f"run{i}", plot=False)
    paths = [str(tmp_path / f"run{i}") for i in range(2)]
    with pytest.raises(ConfigError, match=r"^--return-range 0 -1: give the worst and the best"):
        envs.describe_task("Pendulum-v1", return_range=(0, -1))
    assert envs.task_info("Pendulum-v1").g_max is None  # nothing kept from a refusal
    args = ["--return-range", "-2000", "0", "--threshold", "-400", "--json"]
    out = tmp_path / "out.json"
    with open(out, "w") as f:
        monkeypatch.setattr("sys.stdout", f)
        assert main(["compare", *paths, "--names", "early", "late", *args]) == 0
    monkeypatch.undo()
    data = json.loads(out.read_text())
    tests = data["pairs"][0]["tests"]
    assert "regret" in tests and "threshold" in tests
    regret = np.mean(stats.regret(runs[0].returns, 0.0))
    assert data["runs"][0]["regret"]["mean"] == pytest.approx(regret)
    assert data["runs"][0]["threshold"]["reached"] == 6
    assert tests["regret"]["estimate"] < 0  # early's regret minus late's: early's is lower
