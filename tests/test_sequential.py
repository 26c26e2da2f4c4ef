"""The group-sequential design (``analysis.sequential``): its boundaries against published
values, its decisions, Holm's step-down over a family, and a short calibration."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import scipy.stats as sps

from rlsweep.analysis.sequential import (
    DEFAULT_LOOKS,
    Design,
    family_step,
    hsd_spending,
    obf_spending,
)


def _calibration():
    """benchmarks/sequential_calibration.py, loaded from its file (the benchmarks folder
    is not put on the path: its minatar.py would shadow the minatar package)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "sequential_calibration.py"
    spec = importlib.util.spec_from_file_location("sequential_calibration", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


simulate = _calibration().simulate


def z(levels):
    return [round(float(sps.norm.isf(p / 2)), 4) for p in levels]


def test_boundaries_are_the_published_lan_demets_obrien_fleming_ones():
    """Two-sided 5%, equally spaced looks: Jennison and Turnbull's and gsDesign's
    O'Brien-Fleming-type spending boundaries (2 looks: 2.9626, 1.9686; 4 looks: 4.3326,
    2.9631, 2.3590, 2.0141)."""
    assert z(Design((10, 20), gamma=None).levels) == [2.9626, 1.9686]
    assert z(Design((5, 10, 15, 20), gamma=None).levels) == [4.3326, 2.9631, 2.3590, 2.0141]
    for gamma in (None, -2.0):
        assert Design((20,), gamma=gamma).levels == pytest.approx((0.05,))  # the fixed test
        # unequal looks spend by information: a first look at 10 of 30 seeds spends less
        # than one at 10 of 20
        assert Design((10, 30), gamma=gamma).levels[0] < Design((10, 20), gamma=gamma).levels[0]
    assert obf_spending(1.0, 0.05) == pytest.approx(0.05)
    assert hsd_spending(1.0, 0.05, -2.0) == pytest.approx(0.05)
    # the first look of HSD(-2) spends exactly its share: P(|Z| > b_1) = alpha(t_1)
    first = Design((5, 10, 15, 20, 25)).levels[0]
    assert first == pytest.approx(hsd_spending(0.2, 0.05, -2.0), rel=1e-6)
    with pytest.raises(ValueError, match="increasing"):
        Design((10, 5))


def test_decisions_at_the_looks():
    d = Design((5, 10, 15, 20), gamma=None, futility_from=0.0)  # O'Brien-Fleming's levels
    assert d.decide(0, 0.001, 1) == "open"  # below 5% but above look 1's 1e-5
    assert d.decide(0, 0.9, 1) == "futile"  # no trend: conditional power ~0
    assert d.decide(3, 0.04, 1) == "decided"  # the last look's level is 0.044
    assert d.decide(3, 0.04, 0) == "futile"  # the test's halves disagree: not decided
    assert d.decide(3, 0.2, 1) == "futile"
    assert Design((5, 10), futility=0).decide(0, 0.9, 1) == "open"
    assert d.conditional_power(1, 0.003) > 0.9 > d.conditional_power(1, 0.3)
    # the default design stops for futility only from half its seeds on
    default = Design(DEFAULT_LOOKS)
    assert default.decide(1, 0.95, 1) == "open" and default.decide(2, 0.95, 1) == "futile"


def test_holm_passes_a_decided_claims_share_to_the_open_ones():
    d = Design((5, 10, 15, 20), gamma=None)  # the last look's level is 0.044
    # two claims at the last look: 0.02 is below the level at 0.05 / 2 (0.0225), and that
    # decision gives the second claim the whole 0.05
    out = family_step(d, 3, {"a": 0.04, "b": 0.02}, {"a": 1, "b": 1}, undecided=2)
    assert {c: v for c, (v, _) in out.items()} == {"a": "decided", "b": "decided"}
    half, whole = Design(d.looks, 0.025, gamma=None).levels[3], d.levels[3]
    assert out["b"][1] == pytest.approx(half) and out["a"][1] == pytest.approx(whole)
    out = family_step(d, 3, {"a": 0.03, "b": 0.024}, {"a": 1, "b": 1}, undecided=2)
    assert {c: v for c, (v, _) in out.items()} == {"a": "futile", "b": "futile"}
    # one decided earlier: the remaining claim has the whole alpha
    assert family_step(d, 3, {"b": 0.04}, {"b": -1}, undecided=1)["b"][0] == "decided"
    # ...but not where a third claim stopped for futility keeps its share
    assert family_step(d, 3, {"b": 0.04}, {"b": -1}, undecided=2)["b"][0] == "futile"


@pytest.mark.parametrize("kind", ["normal", "bimodal"])
def test_a_short_calibration_keeps_alpha_where_peeking_does_not(kind):
    """``benchmarks/sequential_calibration.py`` on 2,000 pairs, the default design: the
    type-I rate is within two standard errors of 5% where a 5% test at every look is not,
    and at d = 1 it decides for the better run at least 85% of the time with at most 17
    seeds per run on average (the fixed design: 25)."""
    design = Design(DEFAULT_LOOKS)
    null = simulate(kind, 0.0, design, reps=2000, seed=1)
    assert null["rate"] <= 0.05 + 2 * null["se"], null
    assert null["peek"] > 0.07, null  # peeking without a design inflates it
    assert null["seeds"] < 20, null  # futility stops many null pairs early
    alt = simulate(kind, 1.0, design, reps=2000, seed=2)
    assert alt["rate"] >= 0.85 and alt["seeds"] <= 17 and alt["wrong"] == 0.0, alt
