"""Divergence is reported, not plotted; validation and the engine agree."""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rlsweep import from_dict
from rlsweep.cli import main
from rlsweep.config import ConfigError
from rlsweep.engine.population import Population


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_forced_divergence_is_detected_frozen_and_reported(tmp_path, precision):
    # lr = 1e8: the first Adam steps blow the parameters up; the loss overflows float32
    # (bfloat16 products accumulate in float32: the overflow is the same one, caught alike)
    out = tmp_path / "div"
    code = main(
        [
            "train",
            "--precision",
            precision,
            "--algo",
            "dqn",
            "--lr",
            "1e8",
            "--hidden-dim",
            "16",
            "--batch-size",
            "8",
            "--episodes",
            "30",
            "--seeds",
            "2",
            "--eval-episodes",
            "0",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["diverged_seeds"] == [0, 1]
    for p in s["per_seed"]:
        assert p["diverged"] and p["episodes_done"] < 30 and p["diverged_at_episode"] >= 1
    # statistics leave diverged seeds out instead of averaging NaN in
    assert s["mean_return_last30"] is None and s["mean_regret"] is None
    rows = (out / "episodes.csv").read_text().splitlines()[1:]
    assert all(np.isfinite(float(r.split(",")[2])) for r in rows)  # kept up to that point


def _mostly(valid: list, invalid: list):
    """Mostly valid values (so the engine really runs), sometimes an invalid one."""
    return st.one_of(
        st.sampled_from(valid),
        st.sampled_from(valid),
        st.sampled_from(valid),
        st.sampled_from(invalid),
    )


@st.composite
def configs(draw):
    algo = draw(st.sampled_from(["dqn", "reinforce"]))
    d = {
        "algo": algo,
        "episodes": draw(_mostly([1, 3], [0, -1])),
        "seeds": draw(_mostly([1, 2], [0])),
        "hidden_dim": draw(_mostly([8], [0, 1])),
        "gamma": draw(_mostly([0.5, 0.99, 1.0], [0.0, 1.5])),
        "max_steps": draw(_mostly([5, 20], [0])),
        "eval_episodes": 0,
    }
    if algo == "dqn":
        d.update(
            lr=draw(_mostly([1e-3, 0.5], [-1e-3, 0.0])),
            batch_size=draw(_mostly([4], [0, 200])),
            buffer_size=draw(_mostly([8, 100], [0])),
            epsilon_decay=draw(_mostly([0.9, 1.0], [0.0, 1.1])),
            target_update=draw(_mostly([1, 3], [0])),
            aggregation=draw(_mostly(["mean", "max"], ["sum"])),
        )
    else:
        d.update(
            lr_policy=draw(_mostly([1e-3, 0.3], [-1.0, float("inf")])),
            baseline=draw(_mostly(["none", "td0"], ["critic"])),
        )
    return d


@pytest.mark.slow  # about 40 s
def test_validation_and_engine_agree():
    """What validation accepts, the engine runs to completion; what it refuses gets a
    one-line ConfigError (hypothesis draws mostly valid, sometimes invalid fields)."""
    ran = []

    @settings(
        max_examples=30,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        database=None,
        derandomize=True,  # the same draws every run: CI never flakes on a short streak
    )
    @given(configs())
    def check(d):
        try:
            cfg = from_dict(d)
        except ConfigError as e:
            assert "\n" not in str(e) and str(e)
            return
        ran.append(d)
        seeds = list(range(cfg.seeds))
        res = Population([cfg] * len(seeds), seeds).run()
        assert res.complete
        assert np.all(res.episodes_done == cfg.episodes)
        assert np.all(res.lengths[:, : cfg.episodes] <= cfg.max_steps)

    check()
    assert len(ran) >= 3  # the property reached the engine, not only the validator


def test_run_killed_between_its_files_is_retrained(tmp_path):
    """A folder with the config and CSV but no summary (killed inside save_run) is the
    same configuration's unfinished run: the rerun trains it rather than refusing."""
    args = [
        "train",
        "--algo",
        "reinforce",
        "--hidden-dim",
        "32",  # a program test_tune.py and test_until_decided.py train too
        "--episodes",
        "4",
        "--seeds",
        "1",
        "--eval-episodes",
        "0",
        "--quiet",
    ]
    ref, run = tmp_path / "ref", tmp_path / "run"
    assert main([*args, "--out", str(ref)]) == 0
    run.mkdir()
    (run / "config.toml").write_text((ref / "config.toml").read_text())
    (run / "episodes.csv").write_text("seed,episode\n0,1\n")  # half of a run
    (run / ".summary.json.abc.tmp").write_text("{")
    assert main([*args, "--out", str(run)]) == 0
    assert (run / "episodes.csv").read_text() == (ref / "episodes.csv").read_text()
    assert not list(run.rglob(".*.tmp*"))


def test_written_files_are_readable_like_any_other(tmp_path):
    """Atomic writes go through mkstemp, whose files are 0600: results (a report page
    others open, a preset) get the umask's usual mode instead."""
    import os

    from rlsweep.storage import atomic_write

    atomic_write(tmp_path / "page.html", "<p>hi</p>")
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "page.html").stat().st_mode & 0o777 == 0o666 & ~mask
    assert (tmp_path / "page.html").read_text() == "<p>hi</p>"
