"""Statistics against hand-computed values."""

import math

import numpy as np
import pytest

from rlsweep.analysis import stats


def test_iqm_hand_computed():
    # n=8: cut 2 at each end -> mean of 3, 4, 5, 6
    assert stats.iqm([10, 1, 3, 100, 4, 6, 5, -7]) == pytest.approx(4.5)
    # n=5: cut 1 at each end -> mean of 2, 3, 4
    assert stats.iqm([5, 1, 4, 2, 3]) == pytest.approx(3.0)
    # n=3: nothing cut
    assert stats.iqm([1, 2, 9]) == pytest.approx(4.0)


def test_regret_and_last_mean():
    r = np.array([[500, 400, 100], [0, 0, 500]], float)
    np.testing.assert_allclose(stats.regret(r, 500), [0 + 100 + 400, 500 + 500 + 0])
    np.testing.assert_allclose(stats.regret(-r, 0.0), [1000, 500])  # Acrobot: G_max = 0
    np.testing.assert_allclose(stats.last_mean(r, 2), [250, 250])


def test_moving_average_and_threshold_episode():
    x = [0, 10, 20, 30, 40]
    np.testing.assert_allclose(stats.moving_average(x, 2), [5, 15, 25, 35])
    assert stats.threshold_episode(x, 15, window=2) == 3  # mean(10, 20) at episode 3
    assert stats.threshold_episode(x, 35, window=2) == 5
    assert stats.threshold_episode(x, 36, window=2) is None
    assert stats.threshold_episode(x, 0, window=6) is None  # no full window
    # Acrobot-like: negative threshold
    assert stats.threshold_episode([-500, -200, -90, -80], -100, window=2) == 4


def test_bootstrap_ci_brackets_and_is_repeatable():
    x = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    lo, hi = stats.bootstrap_ci(x, np.mean, n_boot=4000, rng=1)
    assert (lo, hi) == stats.bootstrap_ci(x, np.mean, n_boot=4000, rng=1)
    assert 1.0 <= lo < x.mean() < hi <= 10.0
    # percentile bootstrap of a constant is that constant
    assert stats.bootstrap_ci(np.full(4, 7.0)) == (7.0, 7.0)
    # two values a, b: resampled means lie in {a, (a+b)/2, b}; 95% CI spans [a, b]
    assert stats.bootstrap_ci(np.array([0.0, 2.0]), n_boot=4000) == (0.0, 2.0)


def test_probability_of_improvement_hand_computed():
    # A=[1, 3], B=[2, 3]: pairs (1<2) (1<3) (3>2) (3=3): (1 + 1 + 0 + 0.5) / 4
    assert stats.probability_of_improvement([1, 3], [2, 3]) == pytest.approx(0.625)
    assert stats.probability_of_improvement([1, 1], [5, 6]) == 1.0


def test_variance_ratio():
    a = np.array([[0.0, 0.0], [2.0, 4.0]])  # across-seed variances 1, 4 -> mean 2.5
    b = np.array([[0.0, 0.0], [4.0, 8.0]])  # variances 4, 16 -> mean 10
    assert stats.variance_ratio(a, b) == pytest.approx(0.25)
    assert math.isinf(stats.variance_ratio(a, np.zeros((2, 2))))


def test_bootstrap_band_brackets_mean():
    r = np.array([[0.0, 10.0], [2.0, 14.0], [4.0, 12.0]])
    lo, hi = stats.bootstrap_band(r, n_boot=2000)
    mean = r.mean(0)
    assert np.all(lo <= mean) and np.all(mean <= hi)
    assert np.all(lo >= r.min(0)) and np.all(hi <= r.max(0))
