"""Statistics of runs: per-seed metrics over per-episode returns [seeds, episodes], and the
tests and intervals that compare them. docs/statistics.md says what each one means.

The unit of replication is the seed: every interval and test treats the seeds of a run as
independent draws and nothing else (episodes of one seed are not independent). Tests and
intervals come from SciPy (``permutation_test``, ``ttest_ind``/``ttest_1samp``,
``binomtest``); IQM follows rliable's definition (pooled over seeds x episodes, 25%
trimmed at each end) through ``scipy.stats.trim_mean``. Every std is across seeds with
``ddof=1`` unless its name says otherwise.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass
from itertools import combinations

import numpy as np
from scipy import ndimage
from scipy import stats as sps

ALPHA = 0.05  # two-sided level of every verdict; intervals are (1 - ALPHA)
EXACT_LIMIT = 50_000  # enumerate every permutation up to this many, else Monte Carlo
N_RESAMPLES = 9_999
STABILITY_WINDOW = 21  # episodes of the centred moving average in ``instability``


# ------------------------------------------------------------------------------------------
# Per-seed metrics: [S, E] -> [S]
# ------------------------------------------------------------------------------------------


def last_mean(returns: np.ndarray, n: int = 100) -> np.ndarray:
    """Mean return of the last ``n`` episodes, per seed. returns [S, E] -> [S]."""
    returns = np.atleast_2d(returns)
    return returns[:, -n:].mean(axis=1)


def regret(returns: np.ndarray, g_max: float) -> np.ndarray:
    """``sum_e (G_max - G_e)`` over the training episodes, per seed. [S, E] -> [S]. The area
    between the learning curve and the best return: lower means learning sooner."""
    returns = np.atleast_2d(returns)
    return (g_max - returns).sum(axis=1)


def mean_std(returns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Across-seed mean and std (ddof=1; 0 with one seed) per episode. [S, E] -> ([E], [E])."""
    returns = np.atleast_2d(returns)
    ddof = 1 if returns.shape[0] > 1 else 0
    return returns.mean(axis=0), returns.std(axis=0, ddof=ddof)


def iqm(x: np.ndarray) -> float:
    """Interquartile mean of all values in ``x`` (rliable's IQM: pooled, 25% trimmed at
    each end, ``scipy.stats.trim_mean(x, 0.25)``)."""
    return float(sps.trim_mean(np.asarray(x, dtype=np.float64).ravel(), 0.25))


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over full windows: element i is mean(x[i : i + window]) -> [E - w + 1]."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < window:
        return np.zeros(0)
    c = np.cumsum(np.concatenate([[0.0], x]))
    return (c[window:] - c[:-window]) / window


def threshold_episode(returns: np.ndarray, threshold: float, window: int = 100) -> int | None:
    """First episode (1-based) at which the mean of the last ``window`` episodes reaches
    ``threshold``; None if it never does. Windows must be full (episode >= window)."""
    ma = moving_average(returns, window)
    hits = np.nonzero(ma >= threshold)[0]
    return int(hits[0] + window) if len(hits) else None


def instability(returns: np.ndarray, window: int = STABILITY_WINDOW) -> np.ndarray:
    """Per seed: root-mean-square deviation of each episode's return from the centred
    moving average of ``window`` episodes around it. [S, E] -> [S]. It measures how much a
    run jumps from episode to episode around its own trend (0: a smooth curve), whatever
    the trend; lower is more stable."""
    r = np.atleast_2d(np.asarray(returns, dtype=np.float64))
    trend = ndimage.uniform_filter1d(r, size=min(window, r.shape[1]), axis=1, mode="nearest")
    return np.sqrt(((r - trend) ** 2).mean(axis=1))


# ------------------------------------------------------------------------------------------
# Comparisons
# ------------------------------------------------------------------------------------------


@dataclass
class Test:
    """One comparison: which metric, which test, the estimate with its interval, the
    p-value and the reading. ``direction``: +1 when the data favour the first sample (or a
    positive effect), -1 the second (negative), 0 no difference detected."""

    metric: str
    test: str
    n: tuple[int, ...]
    estimate: float
    ci: tuple[float, float] | None
    p: float | None
    direction: int
    note: str = ""

    @property
    def decided(self) -> bool:
        return self.direction != 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ci"] = None if self.ci is None else [float(v) for v in self.ci]
        return d


def _finite(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64).ravel()
    return x[np.isfinite(x)]


def permutation_p(a: np.ndarray, b: np.ndarray, statistic, *, rng: int = 0) -> float:
    """Two-sided p-value of ``statistic(a, b)`` under exchangeability of the seeds of the
    two samples: every relabelling enumerated when there are at most ``EXACT_LIMIT``, a
    Monte Carlo sample of ``N_RESAMPLES`` otherwise (SciPy's ``permutation_test``)."""
    exact = math.comb(len(a) + len(b), len(a)) <= EXACT_LIMIT
    res = sps.permutation_test(
        (a, b),
        lambda x, y, axis: statistic(x, y, axis),
        permutation_type="independent",
        vectorized=True,
        n_resamples=np.inf if exact else N_RESAMPLES,
        alternative="two-sided",
        rng=rng,
    )
    return float(min(1.0, res.pvalue))


def _splits(n_a: int, n_b: int, rng: int) -> np.ndarray:
    """Boolean [P, n_a + n_b] assignments to the first sample: every one (the observed one
    first) up to ``EXACT_LIMIT``, else the observed one and ``N_RESAMPLES`` random ones."""
    n = n_a + n_b
    if math.comb(n, n_a) <= EXACT_LIMIT:
        idx = np.array(list(combinations(range(n), n_a)), dtype=np.intp)
    else:
        gen = np.random.default_rng(rng)
        idx = np.concatenate(
            [np.arange(n_a)[None], np.argsort(gen.random((N_RESAMPLES, n)), axis=1)[:, :n_a]]
        )
    out = np.zeros((len(idx), n), bool)
    np.put_along_axis(out, idx, True, axis=1)
    return out


class _Welch:
    """Welch's t statistic of every assignment in ``_splits``, for the permutation test
    (studentised: exact under exchangeability, and robust where the two runs' spreads
    differ, unlike the plain difference in means) and its inversion."""

    def __init__(self, n_a: int, n_b: int, rng: int):
        self.split = _split_weights(n_a, n_b, rng)  # [P, n]
        self.n_a, self.n_b = n_a, n_b

    def t(self, z: np.ndarray) -> np.ndarray:
        n_a, n_b = self.n_a, self.n_b
        s_a, q_a = self.split @ z, self.split @ (z * z)
        s_b, q_b = z.sum() - s_a, (z * z).sum() - q_a
        m_a, m_b = s_a / n_a, s_b / n_b
        v_a = np.maximum(q_a - n_a * m_a**2, 0.0) / (n_a - 1)
        v_b = np.maximum(q_b - n_b * m_b**2, 0.0) / (n_b - 1)
        se = np.sqrt(v_a / n_a + v_b / n_b)
        scale = 1e-12 * (np.abs(z).max() + 1e-300)
        return (m_a - m_b) / np.maximum(se, scale)

    def p(self, a: np.ndarray, b: np.ndarray, delta: float = 0.0) -> float:
        """Two-sided p of ``a - delta`` against ``b``: twice the smaller tail."""
        t = self.t(np.concatenate([a - delta, b]))
        t0 = t[0]
        tol = 1e-9 * max(1.0, abs(t0))
        return float(min(1.0, 2 * min(np.mean(t >= t0 - tol), np.mean(t <= t0 + tol))))


def _one_sided_p(welch: _Welch, a: np.ndarray, b: np.ndarray, delta: float, upper: bool):
    """p of the one-sided permutation test of Welch's t for ``a - delta`` against ``b``:
    H0 shift <= delta (``upper``: the data say the shift is above delta) or >= delta."""
    t = welch.t(np.concatenate([a - delta, b]))
    tol = 1e-9 * max(1.0, abs(t[0]))
    return float(np.mean(t >= t[0] - tol) if upper else np.mean(t <= t[0] + tol))


def equivalence(a, b, margin: float, metric: str, *, alpha: float = ALPHA, rng: int = 0) -> Test:
    """Two one-sided tests (TOST) that ``mean(a) - mean(b)`` lies within ``(-margin,
    margin)``: H0 "the shift is <= -margin" and H0 "the shift is >= margin", each a
    one-sided permutation test of Welch's t at ``alpha``; equivalence is shown when both
    reject (the TOST p, the larger of the two, is below ``alpha``). The interval is the
    ``1 - 2 alpha`` one that inverts the same test (``shift_ci``): equivalence at ``alpha``
    goes with it lying inside the margins. ``direction`` is +1 when equivalence is shown,
    else 0 (not shown: not the same as shown different)."""
    a, b = _finite(a), _finite(b)
    n = (len(a), len(b))
    est = float(a.mean() - b.mean()) if min(n) else math.nan
    test = f"TOST: two one-sided permutation tests of Welch's t, margin ±{margin:.4g}"
    if not margin > 0:
        raise ValueError(f"equivalence: margin must be > 0, not {margin}")
    if min(n) < 2 or smallest_p(*n) / 2 >= alpha:
        return Test(metric, test, n, est, None, None, 0, f"too few seeds (n={min(n)})")
    welch = _Welch(len(a), len(b), rng)
    p = max(_one_sided_p(welch, a, b, -margin, True), _one_sided_p(welch, a, b, margin, False))
    ci = shift_ci(a, b, alpha=2 * alpha, rng=rng)
    shown = p < alpha
    note = f"equivalent within ±{margin:.4g}" if shown else f"not shown within ±{margin:.4g}"
    return Test(metric, test, n, est, ci, p, 1 if shown else 0, note)


def shift_ci(a, b, *, alpha: float = ALPHA, rng: int = 0) -> tuple[float, float] | None:
    """Interval for the shift ``delta`` in ``a = b + delta`` (a difference of means): every
    ``delta`` that the two-sided studentised permutation test of ``a - delta`` against
    ``b`` does not reject at ``alpha``. Inverting the test that decides the verdict makes
    the two agree (the interval excludes 0 exactly when the test rejects). None when no
    interval exists at this level (too few seeds) or neither sample varies."""
    a, b = _finite(a), _finite(b)
    n_a, n_b = len(a), len(b)
    if min(n_a, n_b) < 2 or smallest_p(n_a, n_b) >= alpha or (a.var() == 0 and b.var() == 0):
        return None
    welch = _Welch(n_a, n_b, rng)
    d = float(a.mean() - b.mean())
    span = 10 * (np.ptp(np.concatenate([a, b])) + abs(d) + 1e-12)

    def edge(inside: float, outside: float) -> float:
        for _ in range(40):  # bisection to about 1e-12 of the span
            mid = 0.5 * (inside + outside)
            if welch.p(a, b, mid) > alpha:
                inside = mid
            else:
                outside = mid
        return inside

    return edge(d, d - span), edge(d, d + span)


@functools.lru_cache(maxsize=16)
def _split_weights(n_a: int, n_b: int, rng: int) -> np.ndarray:
    w = _splits(n_a, n_b, rng).astype(np.float64)
    w.flags.writeable = False
    return w


def smallest_p(n_a: int, n_b: int) -> float:
    """The smallest two-sided p-value an exact permutation test of n_a vs n_b seeds can
    give (no ties): 2 / C(n_a + n_b, n_a)."""
    return min(1.0, 2.0 / math.comb(n_a + n_b, n_a))


def _direction(p: float | None, estimate: float, alpha: float) -> int:
    if p is None or not p < alpha or estimate == 0 or not math.isfinite(estimate):
        return 0
    return 1 if estimate > 0 else -1


def compare_means(a, b, metric: str = "metric", *, alpha: float = ALPHA, rng: int = 0) -> Test:
    """Difference of means ``mean(a) - mean(b)`` over seeds: an exact (or Monte Carlo)
    two-sided permutation test of Welch's t statistic, and the interval that inverts it
    (``shift_ci``). Too few seeds for the test to reach ``alpha`` gives no interval and no
    verdict, and says so."""
    a, b = _finite(a), _finite(b)
    n = (len(a), len(b))
    est = float(a.mean() - b.mean()) if min(n) else math.nan
    test = "exact permutation test of Welch's t, and the interval that inverts it"
    if min(n) < 2 or smallest_p(*n) >= alpha:
        return Test(metric, test, n, est, None, None, 0, f"too few seeds (n={min(n)})")
    p = _Welch(len(a), len(b), rng).p(a, b)
    ci = shift_ci(a, b, alpha=alpha, rng=rng)
    note = "" if ci is not None else "no spread across seeds in either run"
    return Test(metric, test, n, est, ci, p, _direction(p, est, alpha), note)


def compare_censored(
    a, b, budget: int, metric: str = "episodes to threshold", *, alpha: float = ALPHA, rng=0
) -> Test:
    """Times to an event where a seed that never reaches it is censored at ``budget``
    (``None`` or NaN in ``a``/``b``). With one censoring time for all seeds, Gehan's
    generalised Wilcoxon statistic is the Mann-Whitney statistic with the censored seeds
    tied after every observed time. The estimate is P(an A seed reaches it before a B seed)
    + P(tie)/2 (0.5: no difference); the p-value an exact permutation test of it. Positive
    direction: A earlier."""

    def prep(x):
        return np.array([budget + 1 if t is None or not np.isfinite(t) else t for t in x], float)

    a, b = prep(a), prep(b)
    n = (len(a), len(b))
    test = "Gehan-Wilcoxon (censored at the budget); exact permutation test"

    def poi(x, y, axis=-1):
        x, y = np.moveaxis(x, axis, -1)[..., :, None], np.moveaxis(y, axis, -1)[..., None, :]
        return ((x < y) + 0.5 * (x == y)).mean(axis=(-2, -1))

    est = float(poi(a, b)) if min(n) else math.nan
    if min(n) < 2 or smallest_p(*n) >= alpha:
        return Test(metric, test, n, est, None, None, 0, f"too few seeds (n={min(n)})")
    if (a > budget).all() and (b > budget).all():
        return Test(metric, test, n, est, None, 1.0, 0, "no seed of either run reached it")
    p = permutation_p(a, b, poi, rng=rng)
    return Test(metric, test, n, est, None, p, _direction(p, est - 0.5, alpha))


def one_sample(x, metric: str, *, null: float = 0.0, alpha: float = ALPHA) -> Test:
    """Mean of per-seed values against ``null``: Student's t interval and test (a paired
    comparison within each seed; the exact sign-flip test cannot go below p = 2 / 2^n, 1/16
    at 5 seeds). Positive direction: mean above ``null``."""
    x = _finite(x)
    n = (len(x),)
    est = float(x.mean()) if len(x) else math.nan
    test = "Student t interval and test over seeds"
    if len(x) < 3:
        return Test(metric, test, n, est, None, None, 0, f"too few seeds (n={len(x)})")
    if x.var() == 0:
        return Test(metric, test, n, est, None, None, 0, "no spread across seeds")
    res = sps.ttest_1samp(x, null)
    ci = tuple(float(v) for v in res.confidence_interval(1 - alpha))
    p = float(res.pvalue)
    return Test(metric, test, n, est, ci, p, _direction(p, est - null, alpha))


def proportion(k: int, n: int, metric: str, *, alpha: float = ALPHA) -> Test:
    """Fraction of seeds ``k / n`` with its exact (Clopper-Pearson) interval, and one-sided
    exact binomial tests of "more than half" (direction +1) and "fewer than half" (-1),
    each at ``alpha``: under any true fraction only one of them can be wrong."""
    test = "exact binomial (Clopper-Pearson interval; one-sided tests against 1/2)"
    if n == 0:
        return Test(metric, test, (0,), math.nan, None, None, 0, "no seeds")
    res = sps.binomtest(k, n, 0.5, alternative="two-sided")
    ci = res.proportion_ci(1 - alpha, method="exact")
    p_more = sps.binomtest(k, n, 0.5, alternative="greater").pvalue
    p_less = sps.binomtest(k, n, 0.5, alternative="less").pvalue
    direction = 1 if p_more < alpha else (-1 if p_less < alpha else 0)
    p = float(p_more if k / n >= 0.5 else p_less)
    note = "" if 0.5**n < alpha else f"too few seeds (n={n})"
    return Test(metric, test, (n,), k / n, (ci.low, ci.high), p, direction, note)


def mean_ci(x, *, alpha: float = ALPHA) -> tuple[float, float] | None:
    """Student t interval of the mean over seeds; None with fewer than 2 seeds or none
    of them different."""
    x = _finite(x)
    if len(x) < 2 or x.var() == 0:
        return None
    return tuple(float(v) for v in sps.ttest_1samp(x, 0.0).confidence_interval(1 - alpha))


def t_band(returns: np.ndarray, *, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode Student t interval of the across-seed mean. [S, E] -> ([E], [E])."""
    r = np.atleast_2d(np.asarray(returns, dtype=np.float64))
    m, s = mean_std(r)
    n = r.shape[0]
    if n < 2:
        return m, m
    half = sps.t.ppf(0.5 + level / 2, n - 1) * s / math.sqrt(n)
    return m - half, m + half
