"""``rlsweep study``: the sweeps, the picks, the finals and one report, resumed; the cost
estimate's arithmetic; two workers sharing the sweeps through PostgreSQL."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import uuid

import jax
import numpy as np
import optuna
import pytest
from helpers import POSTGRES, postgres_unreachable
from optuna.trial import TrialState

from rlsweep import tune
from rlsweep.analysis import compare
from rlsweep.cli import main
from rlsweep.envs import task_info
from rlsweep.experiment import load_run
from rlsweep.seedreport import study
from rlsweep.seedreport.page import Experiment
from rlsweep.seedreport.report import report_experiments

ONLY = ["cartpole-reinforce", "cartpole-reinforce-td0"]
# the sweeps' trials at the finals' budget: one program per experiment serves both
ARGS = [
    "--quick", "--only", *ONLY, "--trials", "3", "--tune-seeds", "2", "--tune-episodes", "10",
    "--episodes", "10", "--seeds", "3", "--no-estimate", "--quiet",
]  # fmt: skip


def _studies(out):
    storage = f"sqlite:///{out / 'sweeps' / 'study.db'}"
    return {
        n: optuna.load_study(study_name=n, storage=storage)
        for n in optuna.get_all_study_names(storage)
    }


@pytest.mark.xdist_group("study")
def test_study_sweeps_picks_finals_and_report_then_resumes(tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["study", *ARGS, "--pruner", "median", "--out", str(out)]) == 0
    studies = _studies(out)
    assert sorted(studies) == [f"{n}-quick" for n in ONLY]
    data = json.loads((out / "report.json").read_text())
    presets = {ex.name: ex.config for ex in report_experiments(quick=True, episodes=10, seeds=3)}
    for name in ONLY:
        st = studies[f"{name}-quick"]
        finished = [
            t for t in st.trials
            if t.state in (TrialState.COMPLETE, TrialState.PRUNED) and not t.user_attrs.get("surplus")
        ]  # fmt: skip
        assert len(finished) == 3
        for t in finished:  # tuning seeds, tuning budget; the quick cap on widths
            if t.state == TrialState.COMPLETE:
                assert t.user_attrs["seeds"] == [10_000, 10_001]
            assert "hidden_dim" not in t.params  # --quick keeps the preset's shape
        # the pick: the sweep's best trial on the preset, at the report's seeds and budget
        pick = load_run(out / "runs" / _run_name(presets[name], st))
        assert pick.seeds == [0, 1, 2] and pick.config.episodes == 10
        for k, v in st.best_trial.params.items():
            assert getattr(pick.config, k) == v
        preset = load_run(out / "runs" / _run_name(presets[name], None))
        # the comparison on the page is compare_pair's, recomputed here
        rows = [r for r in data["study"]["picks"] if r["experiment"] == name]
        assert [r["metric"] for r in rows] == [
            compare.METRICS[m].title for m in ("regret", "final")
        ]
        t = compare.compare_pair(compare.run_metrics(pick), compare.run_metrics(preset), "regret")
        assert rows[0]["estimate"] == pytest.approx(t.estimate)
        assert rows[0]["p"] == pytest.approx(t.p)
        sw = next(s for s in data["study"]["sweeps"] if s["experiment"] == name)
        assert sw["best_params"] == st.best_trial.params and sw["trials"] == sum(
            t.state == TrialState.COMPLETE for t in st.trials
        )
        assert sw["best_value"] == pytest.approx(st.best_value)
        assert (out / sw["file"]).is_file()
    assert [s["figure"] for s in data["study"]["sweeps"]] == [9, 10]  # the seed's numbers
    assert (out / "figures" / "plotly.min.js").stat().st_size > 1_000_000
    html = (out / "index.html").read_text()
    assert html.count("class='plotly-pc'") == 2 and "checked with the study's picks" in html
    assert len(data["study"]["claims"]) == len(data["claims"])
    # a rerun resumes: no new trial, every run reused
    capsys.readouterr()
    counts = {n: len(s.trials) for n, s in _studies(out).items()}
    assert main(["study", *ARGS, "--pruner", "median", "--out", str(out)]) == 0
    assert "reusing 4 finished run(s)" in capsys.readouterr().out
    assert {n: len(s.trials) for n, s in _studies(out).items()} == counts
    # another base configuration under the same study name: refused, nothing changed
    before = (out / "report.json").read_bytes()
    other = list(ARGS)
    other[other.index("--tune-episodes") + 1] = "9"
    assert main(["study", *other, "--out", str(out)]) == 2
    assert (
        "was made for another base configuration (differs in episodes)" in capsys.readouterr().err
    )
    assert (out / "report.json").read_bytes() == before


def _run_name(preset, st):
    from rlsweep.experiment import default_run_name

    cfg = preset if st is None else preset.replace(**st.best_trial.params)
    return default_run_name(cfg)


def test_estimate_is_throughput_times_budget(tmp_path):
    """The cost table's arithmetic, with the throughput cache filled in (no probe): env
    steps = trials x seeds x episodes x the assumed episode length, time = steps / rate,
    each rate scaled from the preset's shape by the mean FLOPs of the searched shapes
    (DQN's widths and batch sizes, REINFORCE's widths)."""
    names = ("cartpole-dqn-mean", "acrobot-reinforce-td0")
    exps = [ex for ex in report_experiments() if ex.name in names]
    sweeps = study.sweeps_for(exps, tune_seeds=3, tune_episodes=None)
    cache = tmp_path / "throughput.json"
    key = lambda c: f"{c.replace(episodes=study.PROBE_EPISODES).static_key()}|{c.seeds}"  # noqa: E731
    # (steps/s, compile s) per shape; a bare number (an older cache) has no compile time
    rates = {key(sw.base.replace(seeds=sw.base.seeds * sw.batch)): [1000.0, 7.0] for sw in sweeps}
    rates.update({key(ex.config): 2000.0 for ex in exps})
    cache.write_text(json.dumps(rates))
    costs = study.estimate(sweeps, exps, 16, cache, log=lambda s: pytest.fail(s))
    dqn, reinforce, f1, f2 = costs
    assert dqn.env_steps == 16 * 3 * 500 * task_info("CartPole-v1").typical_length
    assert reinforce.members == 3 * tune.default_batch("reinforce")
    shapes = [(h, b) for h in (64, 128, 256, 512) for b in (32, 64, 128)]
    base = sweeps[0].base
    ratio = study._step_cost(base, base.hidden_dim, base.batch_size) / np.mean(
        [study._step_cost(base, h, b) for h, b in shapes]
    )
    assert dqn.steps_per_s == pytest.approx(1000.0 * ratio)
    # REINFORCE + TD(0)'s widths by their parameters: (6*H + H*H + 4*H) on Acrobot-v1, plus
    # the overhead at H = 64; without a baseline, the preset's rate
    params = lambda h: 6 * h + h * h + 4 * h + (6 * 64 + 64 * 64 + 4 * 64)  # noqa: E731
    width = sweeps[1].base.hidden_dim
    ratio = params(width) / np.mean([params(h) for h in (64, 128, 256, 512)])
    assert reinforce.steps_per_s == pytest.approx(1000.0 * ratio) and ratio < 0.8
    (plain,) = study.sweeps_for(
        [ex for ex in report_experiments() if ex.name == "acrobot-reinforce"],
        tune_seeds=3, tune_episodes=None,
    )  # fmt: skip
    assert study._shape_speedup(plain) == 1.0
    assert f1.seconds == pytest.approx(5 * 500 * 250 / 2000.0)  # no compile time cached
    # compilations: one per program shape the trials can reach, at most one per trial
    assert dqn.shapes == 12 and reinforce.shapes == 4  # hidden_dim x batch_size; hidden_dim
    assert dqn.seconds == pytest.approx(dqn.env_steps / dqn.steps_per_s + 12 * 7.0)
    assert reinforce.seconds == pytest.approx(reinforce.env_steps / reinforce.steps_per_s + 4 * 7.0)
    text = study.format_estimate(costs)
    assert re.search(r"total\s+\S+M", text) and "sweep cartpole-dqn-mean" in text
    # the finals: one row per program, at the rate measured for its shape at the nearest
    # member count (here the sweep's 12 members, for a program of 2 x 5), one compilation
    pair = [exps[0], Experiment("cartpole-dqn-mean-tuned", exps[0].config)]
    (final,) = study.estimate(sweeps, pair, 16, cache, log=lambda s: pytest.fail(s))[2:]
    assert final.label == "final cartpole-dqn-mean +1" and final.members == 10
    assert final.seconds == pytest.approx(2 * 5 * 500 * 250 / 1000.0 + 7.0)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the CPU defaults")
def test_batched_dqn_trials_are_the_default_only_at_budgets_where_they_measured_faster():
    # docs/benchmarks.md "Tuning throughput": batch 4 ran 0.80x batch 1 at 20 episodes, 1.24x at 60
    assert tune.default_batch("dqn", 20) == 1
    assert tune.default_batch("dqn", tune.CPU_BATCH_EPISODES - 1) == 1
    assert tune.default_batch("dqn", 60) == tune.default_batch("dqn") == 4
    assert tune.default_batch("reinforce", 500) == tune.default_batch("ppo", 500) == 1
    short = study.sweeps_for(
        [ex for ex in report_experiments() if ex.name == "cartpole-dqn-mean"],
        tune_seeds=2,
        tune_episodes=20,
    )
    assert [sw.batch for sw in short] == [1]


def test_the_estimate_learns_episode_lengths_from_finished_trials_and_runs(tmp_path):
    """A resumed study's estimate uses the steps per episode its finished trials and runs
    showed: a sweep's from its complete trials (pruned and failed ones left out), a final's
    from a finished run of the same task, algorithm, variant and budget (a damaged or
    unfinished one teaches nothing), else from its sweep's trials, else the assumption."""
    exps = [
        ex for ex in report_experiments() if ex.name in ("cartpole-dqn-mean", "acrobot-reinforce")
    ]
    sweeps = study.sweeps_for(exps, tune_seeds=3, tune_episodes=100)
    seeds = [10000, 10001, 10002]
    dist = {"x": optuna.distributions.FloatDistribution(0, 1)}

    def trial(state, steps):
        return optuna.trial.create_trial(
            state=state, value=1.0 if state == TrialState.COMPLETE else None, params={"x": 0.5},
            distributions=dist, user_attrs={"env_steps": steps, "seeds": seeds},
        )  # fmt: skip

    dqn, reinforce = (optuna.create_study(study_name=sw.name) for sw in sweeps)
    dqn.add_trials(
        [trial(TrialState.COMPLETE, 3 * 100 * 100), trial(TrialState.COMPLETE, 3 * 100 * 300)]
    )
    dqn.add_trial(trial(TrialState.PRUNED, 7))  # stopped early: its steps say nothing
    reinforce.add_trial(trial(TrialState.COMPLETE, 3 * 100 * 80))
    runs = tmp_path / "runs"

    def run(name, cfg, steps, complete=True):
        (runs / name).mkdir(parents=True)
        per = [{"env_steps": steps, "episodes_done": cfg.episodes} for _ in range(cfg.seeds)]
        summary = dict(
            env=cfg.env, algo=cfg.algo, variant=cfg.variant, episodes=cfg.episodes,
            complete=complete, per_seed=per,
        )  # fmt: skip
        (runs / name / "summary.json").write_text(json.dumps(summary))

    cart, acro = exps[0].config, exps[1].config
    run("a", cart, 410 * cart.episodes)
    run("b", cart, 90 * cart.episodes, complete=False)  # unfinished: left out
    run("c", cart.replace(episodes=7), 20 * 7)  # another budget: left out
    (runs / "d").mkdir()
    (runs / "d" / "summary.json").write_text("{not json")
    lengths = study.EpisodeLengths.learn(runs, sweeps, [dqn, reinforce])
    assert lengths.sweep(sweeps[0]) == study.Length(200.0, "2 trials")
    assert lengths.sweep(sweeps[1]) == study.Length(80.0, "1 trials")
    assert lengths.final(cart) == study.Length(410.0, "1 runs")
    assert lengths.final(acro) == study.Length(80.0, "1 trials (sweep budget)")
    assert lengths.final(acro.replace(env="MountainCar-v0")).source == "assumed"
    assert study.EpisodeLengths().sweep(sweeps[0]) == study.Length(250.0, "assumed")

    cache = tmp_path / "throughput.json"
    key = lambda c: f"{c.replace(episodes=study.PROBE_EPISODES).static_key()}|{c.seeds}"  # noqa: E731
    rates = {key(sw.base.replace(seeds=sw.base.seeds * sw.batch)): [1000.0, 0.0] for sw in sweeps}
    rates.update({key(ex.config): [2000.0, 0.0] for ex in exps})
    cache.write_text(json.dumps(rates))
    costs = study.estimate(sweeps, exps, 1, cache, log=pytest.fail, lengths=lengths)
    assert costs[0].env_steps == 3 * 100 * 200 and costs[1].env_steps == 3 * 100 * 80
    assert costs[2].env_steps == cart.seeds * cart.episodes * 410
    assert costs[3].seconds == pytest.approx(acro.seeds * acro.episodes * 80 / 2000.0)
    text = study.format_estimate(costs)
    assert "assumed" not in text and "1 runs" in text and "2 trials" in text
    assert "assumed" in study.format_estimate(study.estimate(sweeps, exps, 1, cache, pytest.fail))


def test_quick_sweeps_keep_the_shape_and_the_probe_compiles_the_sweeps_program(tmp_path):
    """--quick searches no shape axis, so a sweep is one program; the estimate's probe
    compiles that very program, and the sweep's training compiles nothing more."""
    from rlsweep.engine import population

    exps = [ex for ex in report_experiments(quick=True) if ex.name == "cartpole-dqn-mean"]
    full = study.sweeps_for(exps, tune_seeds=2, tune_episodes=6)[0]
    (sw,) = study.sweeps_for(exps, tune_seeds=2, tune_episodes=6, fixed_shape=True)
    assert {"hidden_dim", "batch_size"} <= {p.name for p in full.space}
    assert not {"hidden_dim", "batch_size"} & {p.name for p in sw.space}
    assert {p.name for p in sw.space} == {p.name for p in full.space} - {"hidden_dim", "batch_size"}
    (cost,) = study.estimate([sw], [], 1, tmp_path / "t.json", log=lambda s: None)
    assert cost.compiled == 1 and cost.shapes == 1 and cost.compiles == 0
    probed = set(population._PROGRAMS)
    storage = f"sqlite:///{tmp_path / 'db.sqlite'}"
    assert study.run_sweeps([sw], trials=sw.batch, storage=storage, log=lambda s: None)
    assert set(population._PROGRAMS) <= probed  # every trial ran in the probe's program


def test_a_probe_measures_and_is_cached(tmp_path):
    exps = [ex for ex in report_experiments(quick=True) if ex.name == "cartpole-reinforce"]
    cache = tmp_path / "t.json"
    lines = []
    (cost,) = study.estimate([], exps, 1, cache, log=lines.append)
    assert 100 < cost.steps_per_s < 1e7 and 0 < cost.compile_s < 600 and len(lines) == 1
    again = study.estimate([], exps, 1, cache, log=lambda s: pytest.fail(s))  # no probe
    assert again[0].steps_per_s == cost.steps_per_s


@pytest.mark.slow  # about a minute; tune's and report's workers share PostgreSQL by default
@pytest.mark.skipif(postgres_unreachable() is not None, reason=str(postgres_unreachable()))
def test_two_workers_share_the_study_through_postgres(tmp_path):
    """Two `study --sweeps-only` workers on one PostgreSQL storage: each sweep ends with
    exactly its trials, both workers ran some; then two workers share the finals."""
    url = POSTGRES
    prefix = f"s{uuid.uuid4().hex[:6]}"
    args = [a for a in ARGS if a != "--quiet"]
    env = {**os.environ, "RLSWEEP_STORAGE": url}
    cmd = [
        sys.executable, "-c", "import sys; from rlsweep.cli import main; sys.exit(main())",
        "study", *args, "--trials", "4", "--batch", "2", "--study-prefix", prefix,
    ]  # fmt: skip
    procs = [
        subprocess.Popen(
            [*cmd, "--sweeps-only", "--out", str(tmp_path / f"w{k}"), "--sampler-seed", "0"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )  # fmt: skip
        for k in range(2)
    ]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    workers = set()
    for name in ONLY:
        st = optuna.load_study(study_name=f"{prefix}-{name}-quick", storage=url)
        finished = [t for t in st.trials if t.state == TrialState.COMPLETE]
        assert len(finished) == 4, [(t.number, t.state) for t in st.trials]
        workers |= {t.user_attrs["worker"] for t in finished}
    assert len(workers) == 2, outs
    # two workers share the finals' programs: one of them writes the page
    finals = [
        subprocess.Popen([*cmd, "--out", str(tmp_path / "main")], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for _ in range(2)
    ]  # fmt: skip
    outs = [p.communicate(timeout=600)[0] for p in finals]
    assert [p.returncode for p in finals] == [0, 0], outs
    page = tmp_path / "main" / "index.html"
    said = sorted(out.strip().splitlines()[-1] for out in outs)
    assert said == [f"done; another worker writes {page}", f"wrote {page}"], outs
    assert page.is_file()
    for name in ONLY:
        st = optuna.load_study(study_name=f"{prefix}-{name}-quick", storage=url)
        assert sum(t.state == TrialState.COMPLETE for t in st.trials) == 4


@pytest.mark.parametrize(
    "bad, message",
    [
        (["--trials", "0"], "--trials, --tune-seeds and --batch must be >= 1"),
        (["--tune-episodes", "-3"], "--tune-episodes -3 is out of range"),
        (["--only", "nope"], "--only: 'nope' is not in the grid"),
        (["--envs", "Pong-v5"], "--envs: 'Pong-v5' is not in the report's grid"),
    ],
)
def test_bad_study_input_is_one_line_and_writes_nothing(tmp_path, capsys, bad, message):
    out = tmp_path / "s"
    assert main(["study", "--quick", "--no-estimate", "--out", str(out), *bad]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists()
