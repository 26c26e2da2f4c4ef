"""Statistics against hand-computed values, and the calibration of the tests and intervals
on synthetic data with a known truth (NumPy only, no training)."""

import math

import numpy as np
import pytest
from scipy import stats as sps

from rlsweep.analysis import stats


def test_iqm_is_rliables_pooled_trimmed_mean():
    # n=8: cut 2 at each end -> mean of 3, 4, 5, 6
    assert stats.iqm([10, 1, 3, 100, 4, 6, 5, -7]) == pytest.approx(4.5)
    # [seeds, episodes] is pooled: 3 seeds x 4 episodes = 12 values, 3 cut at each end
    x = np.arange(12.0).reshape(3, 4)
    assert stats.iqm(x) == pytest.approx(np.arange(3, 9).mean())
    # with 3 values nothing is cut by floor(n/4): pooling over episodes is what trims
    assert stats.iqm([1, 2, 9]) == pytest.approx(4.0)


def test_regret_and_last_mean():
    r = np.array([[500, 400, 100], [0, 0, 500]], float)
    np.testing.assert_allclose(stats.regret(r, 500), [0 + 100 + 400, 500 + 500 + 0])
    np.testing.assert_allclose(stats.regret(-r, 0.0), [1000, 500])  # Acrobot: G_max = 0
    np.testing.assert_allclose(stats.last_mean(r, 2), [250, 250])


def test_mean_std_is_ddof1():
    r = np.array([[0.0, 1.0], [2.0, 5.0]])
    m, s = stats.mean_std(r)
    np.testing.assert_allclose(m, [1.0, 3.0])
    np.testing.assert_allclose(s, [math.sqrt(2.0), math.sqrt(8.0)])


def test_moving_average_and_threshold_episode():
    x = [0, 10, 20, 30, 40]
    np.testing.assert_allclose(stats.moving_average(x, 2), [5, 15, 25, 35])
    assert stats.threshold_episode(x, 15, window=2) == 3  # mean(10, 20) at episode 3
    assert stats.threshold_episode(x, 35, window=2) == 5
    assert stats.threshold_episode(x, 36, window=2) is None
    assert stats.threshold_episode(x, 0, window=6) is None  # no full window
    assert stats.threshold_episode([-500, -200, -90, -80], -100, window=2) == 4


def test_instability_measures_jumps_not_trend():
    e = np.arange(200.0)
    smooth = e  # a straight rising curve: no jumps around its own trend
    jumpy = e + 50 * (np.arange(200) % 2)  # the same trend, alternating +-25 around it
    inst = stats.instability(np.stack([smooth, jumpy]))
    assert inst[0] < 1.0  # only the ends of the window (edge padding) deviate
    assert 20 < inst[1] < 30


def test_exact_permutation_p_hand_computed():
    # 3 vs 3 fully separated: the observed split is 1 of C(6,3) = 20; two-sided 2/20
    t = stats.compare_means([1, 2, 3], [4, 5, 6], "x")
    assert t.p is None and t.note == "too few seeds (n=3)" and t.ci is None
    assert stats.smallest_p(3, 3) == pytest.approx(0.1)
    # 5 vs 5 fully separated: 2 / C(10, 5) = 2/252
    t = stats.compare_means([1, 2, 3, 4, 5], [6, 7, 8, 9, 10], "x")
    assert t.p == pytest.approx(2 / 252)
    assert t.estimate == -5.0 and t.direction == -1
    # each half against SciPy: Welch's t, and the permutation distribution of the
    # Brunner-Munzel statistic (SciPy's own statistic, every relabelling)
    a, b = np.array([1.0, 2, 3, 4, 50]), np.array([0.0, 1, 2, 3.5, 4.5])
    ref = sps.permutation_test(
        (a, b), lambda x, y: sps.brunnermunzel(y, x).statistic, n_resamples=np.inf,
    )  # fmt: skip
    assert stats.superiority_p(a, b) == pytest.approx(ref.pvalue)
    # tie-free values take the rank path: the same p as SciPy's statistic
    a2, b2 = a + 0.25, b  # no value shared
    ref2 = sps.permutation_test(
        (a2, b2), lambda x, y: sps.brunnermunzel(y, x).statistic, n_resamples=np.inf,
    )  # fmt: skip
    assert stats.superiority_p(a2, b2) == pytest.approx(ref2.pvalue)
    assert stats.welch(a, b)[0] == pytest.approx(sps.ttest_ind(a, b, equal_var=False).pvalue)
    t = stats.compare_means(a, b, "x")
    assert t.p == pytest.approx(max(ref.pvalue, stats.welch(a, b)[0])) and t.direction == 0
    assert t.superiority == pytest.approx(stats.superiority(a, b))


def test_a_verdict_needs_both_tests():
    """Decided exactly when Welch's t and the superiority test both reject and agree; the
    interval is Welch's, so it excludes 0 exactly when Welch's test rejects."""
    rng = np.random.default_rng(5)
    for k in range(30):
        a, b = rng.normal(1.5, 1.0, 5), rng.normal(0.0, 2.0, 5)
        t = stats.compare_means(a, b, "x", rng=k)
        p_w, ci, _, _ = stats.welch(a, b)
        p_s = stats.superiority_p(a, b)
        assert (p_w < 0.05) == (not ci[0] <= 0.0 <= ci[1])
        agree = np.sign(a.mean() - b.mean()) == np.sign(stats.superiority(a, b) - 0.5)
        assert t.decided == (p_w < 0.05 and p_s < 0.05 and agree)
        assert t.p == pytest.approx(max(p_w, p_s))


def test_censored_threshold_times():
    # A reaches the threshold in every seed, B in none: censored at the budget
    t = stats.compare_censored([100, 120, 150, 90, 200], [None] * 5, budget=500)
    assert t.estimate == 1.0 and t.p == pytest.approx(2 / 252) and t.direction == 1
    # neither ever reaches it: no test, and it says why
    t = stats.compare_censored([None] * 5, [None] * 5, budget=500)
    assert t.direction == 0 and "no seed" in t.note
    # a censored seed counts as later than any seed that reached it, not as missing
    t = stats.compare_censored([100, 100, None], [200, 300, 400], budget=500)
    assert t.estimate == pytest.approx((3 + 3 + 0) / 9)


def test_proportion_is_clopper_pearson_with_a_two_sided_test():
    t = stats.proportion(5, 5, "x")
    assert t.ci[0] == pytest.approx(0.025 ** (1 / 5))  # exact lower bound for 5/5
    # 5/5 is p = 2/32 two-sided: no verdict at 5 seeds, and it says 6 would do
    assert t.p is None and t.direction == 0 and t.note.startswith("too few seeds (n=5)")
    t.power_at(0.05)
    assert t.seeds_needed == 6 and t.mde is None
    t = stats.proportion(6, 6, "x")
    assert t.p == pytest.approx(2 / 64) and t.direction == 1
    assert stats.proportion(0, 6, "x").direction == -1
    assert stats.proportion(4, 6, "x").direction == 0


def test_one_sample_is_the_exact_sign_test_with_the_interval_of_the_median():
    x = np.array([-0.5, -0.7, -0.2, -0.9, -0.4, -0.1, -0.3])
    t = stats.one_sample(x, "log ratio")
    assert t.p == pytest.approx(2 / 128) and t.direction == -1
    assert t.estimate == pytest.approx(np.median(x))
    assert t.ci == (-0.9, -0.1)  # n = 7: the extremes (P(B <= 0) = 1/128 <= 0.025)
    few = stats.one_sample(x[:5], "x")
    few.power_at(0.05)
    assert few.p is None and few.note.startswith("too few seeds (n=5)") and few.seeds_needed == 6


# -- calibration on synthetic data with a known truth ---------------------------------------

REPS = 400


def _draws(rng, n, shift=0.0):
    # skewed like regrets and final returns are: a lognormal, scaled
    return 1000 * rng.lognormal(0.0, 0.5, size=n) + shift


def test_null_comparisons_decide_at_most_about_5_percent():
    """Two runs from one distribution, 5 seeds each: a verdict either way at most ~5%."""
    rng = np.random.default_rng(0)
    decided = sum(
        stats.compare_means(_draws(rng, 5), _draws(rng, 5), "x", rng=k).decided for k in range(REPS)
    )
    # exact permutation test: P(decided) <= 0.05; allow for the Monte Carlo error of 400 reps
    assert decided / REPS <= 0.05 + 2 * math.sqrt(0.05 * 0.95 / REPS), decided


def test_null_censored_comparisons_decide_at_most_about_5_percent():
    rng = np.random.default_rng(1)

    def times(n):
        t = rng.integers(100, 700, size=n).astype(float)
        return [None if v > 500 else v for v in t]  # about a third censored

    decided = sum(
        stats.compare_censored(times(5), times(5), 500, rng=k).decided for k in range(REPS)
    )
    assert decided / REPS <= 0.05 + 2 * math.sqrt(0.05 * 0.95 / REPS), decided


def test_a_real_effect_is_detected_at_the_stated_rate():
    """An effect of 2.5 standard deviations at 5 vs 5 seeds: the exact permutation test
    detects it in the right direction at least 85% of the time (the t test's power at that
    effect is about 0.93), and never in the wrong one."""
    rng = np.random.default_rng(2)
    right = wrong = 0
    for k in range(200):
        a, b = rng.normal(2.5, 1.0, 5), rng.normal(0.0, 1.0, 5)
        t = stats.compare_means(a, b, "x", rng=k)
        right += t.direction == 1
        wrong += t.direction == -1
    assert right / 200 >= 0.85 and wrong == 0, (right, wrong)


def _shifted(rng, kind, n):
    """Two samples (``n`` a size or a shape) whose distributions differ by a shift of 30,
    of three shapes."""
    if kind == "normal":
        draw = lambda: rng.normal(0.0, 40.0, n)  # noqa: E731
    elif kind == "lognormal":  # skewed, like regrets
        draw = lambda: 40 * rng.lognormal(0.0, 1.0, n)  # noqa: E731
    else:  # bimodal: 40% of the seeds stuck at -500, as on Acrobot-v1
        draw = lambda: np.where(rng.random(n) < 0.4, -500.0, rng.normal(-100, 10, n))  # noqa: E731
    return draw() + 30.0, draw()


@pytest.mark.parametrize("n", [5, 10])
def test_intervals_cover_at_their_nominal_level(n):
    """Nominal 95% intervals cover the true value at least 93% of the time (less the Monte
    Carlo error): Welch's interval of a difference of means on normal, skewed and bimodal
    runs shifted by 30, with spreads 3:1, and where the runs differ in their fraction of
    stuck seeds (0.2 against 0.6, the interval that inverts the permutation test covered
    87% there); the mean (Student t); a fraction (Clopper-Pearson)."""
    rng = np.random.default_rng(3 + n)
    reps = 2000
    slack = _slack(reps)
    cases = {kind: _shifted(rng, kind, (reps, n)) + (30.0,)
             for kind in ("normal", "lognormal", "bimodal")}  # fmt: skip
    cases["3:1"] = (rng.normal(30, 3, (reps, n)), rng.normal(0, 1, (reps, n)), 30.0)
    cases["stuck 0.2 vs 0.6"] = (
        _stuck_mixture(rng, (reps, n), 0.2),
        _stuck_mixture(rng, (reps, n), 0.6),
        0.4 * 400,
    )
    for kind, (a, b, truth) in cases.items():
        ok = (a.std(axis=1) > 0) | (b.std(axis=1) > 0)
        lo, hi = sps.ttest_ind(a[ok], b[ok], axis=1, equal_var=False).confidence_interval(0.95)
        cover = np.mean((lo <= truth) & (truth <= hi))
        assert cover >= 0.93 - slack, (kind, cover)
    ci = stats.welch(a[0], b[0])[1]  # the library's interval is SciPy's
    ref = sps.ttest_ind(a[0], b[0], equal_var=False).confidence_interval(0.95)
    assert ci == pytest.approx((ref.low, ref.high))
    cover_mean = cover_prop = 0
    for _ in range(1000):
        lo, hi = stats.mean_ci(rng.normal(10.0, 3.0, n))
        cover_mean += lo <= 10.0 <= hi
        lo, hi = stats.proportion(int(rng.binomial(n, 0.7)), n, "x").ci
        cover_prop += lo <= 0.7 <= hi
    assert cover_mean / 1000 >= 0.93 and cover_prop / 1000 >= 0.93, (cover_mean, cover_prop)


def test_percentile_bootstrap_would_not_cover():
    """Why the intervals are not percentile bootstraps over seeds (rliable's default): at
    n = 5 the percentile bootstrap of the mean covers about 85%, well under 95%."""
    rng = np.random.default_rng(4)
    reps, cover = 400, 0
    for _ in range(reps):
        x = rng.normal(0.0, 1.0, 5)
        boot = x[rng.integers(0, 5, size=(2000, 5))].mean(axis=1)
        lo, hi = np.quantile(boot, [0.025, 0.975])
        cover += lo <= 0.0 <= hi
    assert cover / reps < 0.90, cover / reps


def test_equivalence_tost_size_at_the_margin_and_power_inside_it():
    """TOST at alpha = 0.05, 6 seeds a side: with the true shift exactly at the margin,
    equivalence is (wrongly) shown in at most about 5% of samples; with no shift and a
    margin of two standard deviations, it is shown most of the time (power about 0.9)."""
    from rlsweep.analysis.stats import equivalence

    gen = np.random.default_rng(1)
    n_sim = 300
    at_margin = sum(
        equivalence(gen.normal(1.0, 1, 6), gen.normal(0, 1, 6), 1.0, "x").direction == 1
        for _ in range(n_sim)
    )
    # binomial(300, 0.05): mean 15, sd 3.8; 27 is 3 sd above
    assert at_margin <= 27, at_margin
    inside = [equivalence(gen.normal(0, 1, 6), gen.normal(0, 1, 6), 2.0, "x") for _ in range(60)]
    assert sum(t.direction == 1 for t in inside) >= 45
    for t in inside:  # shown exactly when the 90% interval lies inside the margins
        if t.ci is not None and (t.ci[0] > -1.99 and t.ci[1] < 1.99):
            assert t.direction == 1
        if t.ci is not None and (t.ci[0] < -2.01 or t.ci[1] > 2.01):
            assert t.direction == 0
    few = equivalence([1.0, 2.0], [1.5, 2.5], 5.0, "x")  # 2 seeds: TOST cannot reach 0.05
    assert few.direction == 0 and few.p is None


# -- the worst cases of benchmarks/calibration.py: sizes on RL's outcomes --------------------


def _slack(reps: int, level: float = 0.05) -> float:
    return 2 * math.sqrt(level * (1 - level) / reps)


def _stuck_mixture(rng, n, stuck, lo=-500.0, mu=-100.0, sd=25.0):
    return np.where(rng.random(n) < stuck, lo, rng.normal(mu, sd, n))


@pytest.mark.parametrize("n_wide, n_narrow", [(4, 6), (6, 4), (5, 5)])
def test_unequal_spreads_keep_the_size(n_wide, n_narrow):
    """Equal means, spreads 3:1 (the permutation test of Welch's t alone decided 10% at
    4 wide against 6 narrow seeds): a verdict either way at most 5%."""
    rng = np.random.default_rng(11)
    reps = 400
    decided = sum(
        stats.compare_means(rng.normal(0, 3, n_wide), rng.normal(0, 1, n_narrow), rng=k).decided
        for k in range(reps)
    )
    assert decided / reps <= 0.05 + _slack(reps), decided


def test_a_stuck_and_learning_run_against_a_unimodal_one_keeps_the_size():
    """30% of A's seeds stuck at -500, its learners at -100; B unimodal, placed so that a
    seed of A beats a seed of B half the time (the null of the superiority half). Welch's
    t alone decided 16% where the means were equal; the row reads 'A better' only where
    both tests agree, at most 5% here."""
    rng = np.random.default_rng(12)
    z = sps.norm.ppf(0.5 / 0.7)  # P(A > B) = 0.7 P(learner > B) = 1/2
    reps = 400
    decided = sum(
        stats.compare_means(
            _stuck_mixture(rng, 5, 0.3), rng.normal(-100 - z * math.hypot(25, 25), 25, 5), rng=k
        ).decided
        for k in range(reps)
    )
    assert decided / reps <= 0.05 + _slack(reps), decided


def test_the_sign_test_keeps_its_size_on_skewed_and_mixed_effects():
    """Per-seed effects with median 0, skewed (a centred lognormal) and a stuck/learner
    mixture: the one-sample t test decided 18% and 10% on such data; the sign test at most
    5% (it is exact for any continuous distribution with median 0)."""
    rng = np.random.default_rng(13)
    reps = 1000
    for draw in (
        lambda: rng.lognormal(0, 1, 10) - 1.0,  # the lognormal's median is 1
        lambda: np.where(
            rng.random(10) < 0.5, rng.normal(0.01, 0.005, 10), -rng.lognormal(-2, 1, 10)
        ),  # fmt: skip
    ):
        x = [draw() for _ in range(reps)]
        decided = sum(stats.one_sample(v, "x").decided for v in x)
        assert decided / reps <= 0.05 + _slack(reps), decided


def test_the_power_formula_matches_the_simulated_power_of_welchs_test():
    """At the minimum detectable effect the formula gives (80% power), Welch's test
    detects it in 0.80 +- 0.03 of simulated normal runs, equal and unequal spreads."""
    rng = np.random.default_rng(14)
    reps = 4000
    for sa, sb, na, nb in ((1.0, 1.0, 5, 5), (3.0, 1.0, 5, 5), (1.0, 2.0, 10, 8)):
        d = stats.welch_mde(sa, sb, na, nb)
        a = rng.normal(d, sa, (reps, na))
        b = rng.normal(0, sb, (reps, nb))
        power = np.mean(sps.ttest_ind(a, b, axis=1, equal_var=False).pvalue < 0.05)
        assert abs(power - 0.8) <= 0.03, (sa, sb, na, nb, d, power)
    # the seeds needed for one standard deviation, about 17 per run
    assert stats.welch_seeds_needed(1.0, 1.0, 1.0) == 17
    assert stats.welch_mde(1.0, 1.0, 5, 5) == pytest.approx(2.0, abs=0.05)


def test_the_minimum_detectable_effect_is_compare_means_own():
    """The rows' MDE is that of the test they run (Welch's t and the permutation test of
    P(A > B), both required), found by a vectorised simulation of it (``means_power``):
    compare_means itself, run on fresh normal pairs at that difference, decides for the
    larger run 0.80 +- 0.03 of the time (plus the simulation's own two standard errors),
    equal and 3:1 spreads. Welch's formula alone would overstate the power (its MDE is
    smaller), and the seeds needed for one standard deviation are more than its 17."""
    rng = np.random.default_rng(21)
    for sa, sb, n, reps in ((1.0, 1.0, 5, 600), (3.0, 1.0, 6, 400)):
        d = stats.means_mde(sa, sb, n, n)
        assert d > stats.welch_mde(sa, sb, n, n)
        hits = sum(
            stats.compare_means(rng.normal(d, sa, n), rng.normal(0, sb, n), "x").direction > 0
            for _ in range(reps)
        )
        assert abs(hits / reps - 0.8) <= 0.03 + _slack(reps, 0.8), (sa, sb, n, d, hits / reps)
    assert stats.means_seeds_needed(1.0, 1.0, 1.0) > stats.welch_seeds_needed(1.0, 1.0, 1.0)
    # the rank statistic the simulation uses is the permutation test's, split by split
    z = rng.normal(size=9)
    split = stats._splits(4, 5, 0)
    assert np.allclose(
        stats._bm_from_labels(split[:, np.argsort(z)]), stats._bm_statistics(z, split)
    )
    # below the smallest p the seeds allow, nothing is detectable
    assert stats.means_mde(1.0, 1.0, 5, 5, alpha=0.005) is None


def test_seeds_needed_above_the_permutation_range():
    """Above ``PERMUTATION_NULL_SEEDS`` per run the rank half's null is Student's t and the
    search extrapolates the power's sqrt(k) law. At 61 per run the t null rejects as
    often as the permutation null at 5%, 1% and 0.5% (within 3 of the null's Monte Carlo
    standard errors); at the seeds returned, a simulation on other draws finds 0.80 +-
    0.03, for 3:1 and equal spreads, where the efficiency-scaled Welch formula would
    fall short."""
    k = stats.PERMUTATION_NULL_SEEDS + 1
    null = stats._bm_null(k, k)
    for alpha in (0.05, 0.01, 0.005):
        rate = np.mean(np.abs(null) > sps.t.ppf(1 - alpha / 2, 2 * k - 2))
        assert abs(rate - alpha) <= 3 * math.sqrt(alpha * (1 - alpha) / len(null)), (alpha, rate)
    for sa, sb, d in ((1.0, 3.0, 0.4), (1.0, 1.0, 0.3)):
        delta = d * math.sqrt((sa * sa + sb * sb) / 2)
        n = stats.means_seeds_needed(delta, sa, sb)
        assert n > stats.PERMUTATION_NULL_SEEDS
        got = stats.means_power(delta, sa, sb, n, n, reps=4000)  # draws the search did not use
        assert abs(got - 0.8) <= 0.03, (sa, sb, d, n, got)
    # a 3:1 spread needs more than Welch's formula scaled by the rank test's efficiency
    delta = 0.4 * math.sqrt(5)
    scaled = math.ceil(stats.welch_seeds_needed(delta, 1.0, 3.0) / stats.RANK_EFFICIENCY)
    assert stats.means_seeds_needed(delta, 1.0, 3.0) > 1.1 * scaled


def test_holm_holds_the_family_wise_error_where_ten_unadjusted_rows_do_not():
    """Ten independent null rows at 5% each: at least one decided in about 40% of
    families unadjusted; Holm's adjusted p-values keep it at 5%."""
    rng = np.random.default_rng(15)
    reps = 2000
    ps = rng.random((reps, 10))  # exact tests' p under the null: uniform
    raw = np.mean((ps < 0.05).any(axis=1))
    holm = np.mean([min(stats.holm(list(p))) < 0.05 for p in ps])
    assert raw > 0.35 and holm <= 0.05 + _slack(reps), (raw, holm)
    # and the adjustment is Holm's: sorted p times (m - rank), made monotone
    assert stats.holm([0.01, 0.04, 0.03, None]) == [0.03, 0.06, 0.06, None]
