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
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from itertools import combinations

import numpy as np
from scipy import stats as sps
from scipy.optimize import brentq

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
    from scipy import ndimage  # 0.25 s of import, needed by this function alone

    r = np.atleast_2d(np.asarray(returns, dtype=np.float64))

    trend = ndimage.uniform_filter1d(r, size=min(window, r.shape[1]), axis=1, mode="nearest")
    return np.sqrt(((r - trend) ** 2).mean(axis=1))


def spread(returns: np.ndarray) -> np.ndarray:
    """Per seed: the mean over episodes of ``|G_ie - median_j G_je|``, its distance from
    the run's median learning curve. [S, E] -> [S]. Small when the seeds learn alike (the
    narrow band of the seed report's figures), large for a seed stuck while the others
    learn; a flat failure is not rewarded unless every seed fails alike. Comparing two
    runs' values is the Brown-Forsythe comparison of spreads, applied to whole curves."""
    r = np.atleast_2d(np.asarray(returns, dtype=np.float64))
    return np.abs(r - np.median(r, axis=0, keepdims=True)).mean(axis=1)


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
    # the probability of superiority P(a seed of A beats one of B) + P(tie)/2, where the
    # test has one
    superiority: float | None = None
    # what an undecided test could have seen (set by ``power_at``, on demand: the power of
    # compare_means is simulated): the smallest effect it detects with 80% power at these
    # seeds (the estimate's units), and the seeds per arm (or per run) it would need to
    # detect the effect it observed (None: no number of seeds would)
    mde: float | None = None
    seeds_needed: int | None = None
    # the smallest p the test can give at these seeds (0: no floor): an exact test of 5
    # against 5 seeds cannot go below 2/252, whatever the data
    floor: float = 0.0
    # ``alpha -> (mde, seeds_needed)`` at that level, where the test knows its power
    power: Callable[[float], tuple[float | None, int | None]] | None = field(
        default=None, repr=False, compare=False
    )

    @property
    def decided(self) -> bool:
        return self.direction != 0

    def power_at(self, alpha: float) -> None:
        """Set ``mde`` and ``seeds_needed`` at level ``alpha`` (a family's step asks for
        less than 5%). The minimum detectable effect is None where the test cannot reach
        ``alpha`` at these seeds at all."""
        if self.power is not None:
            self.mde, self.seeds_needed = self.power(alpha)
            if self.floor >= alpha:
                self.mde = None

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "power"}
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


def superiority(a, b) -> float:
    """P(a seed of A scores above a seed of B) + P(tie) / 2: the probability of
    superiority (rliable's "probability of improvement" for one task). 0.5: neither."""
    a, b = _finite(a), _finite(b)
    if not (len(a) and len(b)):
        return math.nan
    return float(((a[:, None] > b[None, :]) + 0.5 * (a[:, None] == b[None, :])).mean())


def _bm_statistics(z: np.ndarray, split: np.ndarray) -> np.ndarray:
    """The Brunner-Munzel statistic ``(p - 1/2) / se`` of every assignment ``split`` [P, n]
    of the values ``z`` [n]: ``p`` the superiority of the first sample, ``se`` from the
    variances of the two samples' placements (the DeLong / Brunner-Munzel estimate). A
    complete separation (se = 0) is +-inf."""
    n_a = int(split[0].sum())
    order = np.argsort(~split, axis=1, kind="stable")  # first-sample indices first
    x, y = z[order[:, :n_a]], z[order[:, n_a:]]  # [P, n_a], [P, n_b]
    gt = (x[:, :, None] > y[:, None, :]) + 0.5 * (x[:, :, None] == y[:, None, :])
    place_x, place_y = gt.mean(axis=2), 1.0 - gt.mean(axis=1)  # [P, n_a], [P, n_b]
    p = place_x.mean(axis=1)
    se = np.sqrt(place_x.var(axis=1, ddof=1) / n_a + place_y.var(axis=1, ddof=1) / y.shape[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (p - 0.5) / se
    inf = np.where(p > 0.5, np.inf, np.where(p < 0.5, -np.inf, 0.0))
    return np.where(se > 0, t, inf)


def superiority_p(a, b, *, rng: int = 0) -> float:
    """Two-sided p of "P(A > B) + P(tie)/2 = 1/2": the studentised permutation test of
    the Brunner-Munzel statistic (Neubert and Brunner, 2007): every relabelling up to
    ``EXACT_LIMIT``, else ``N_RESAMPLES`` random ones. Exact under exchangeability, and
    asymptotically valid where the two distributions differ in spread or shape."""
    a, b = _finite(a), _finite(b)
    split = _splits(len(a), len(b), rng)
    z = np.concatenate([a, b])
    if len(np.unique(z)) == len(z):  # no ties: the same statistic from ranks, O(n) a split
        t = _bm_from_labels(split[:, np.argsort(z, kind="stable")])
    else:
        t = _bm_statistics(z, split)
    t0 = t[0]
    if not np.isfinite(t0):
        tail = np.mean(t == t0)
    else:
        tol = 1e-9 * max(1.0, abs(t0))
        tail = min(np.mean(t >= t0 - tol), np.mean(t <= t0 + tol))
    return float(min(1.0, 2 * tail))


def welch(a, b, *, alpha: float = ALPHA):
    """Welch's t test of ``mean(a) - mean(b)`` (SciPy's ``ttest_ind(equal_var=False)``):
    ``(p, interval, se, df)``, or Nones where neither sample varies."""
    a, b = _finite(a), _finite(b)
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    if va + vb == 0:
        return None, None, 0.0, math.nan
    res = sps.ttest_ind(a, b, equal_var=False)
    ci = tuple(float(v) for v in res.confidence_interval(1 - alpha))
    df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    return float(res.pvalue), ci, math.sqrt(va + vb), float(df)


def compare_means(a, b, metric: str = "metric", *, alpha: float = ALPHA, rng: int = 0) -> Test:
    """Is A better than B? An intersection-union test: decided in one direction only when
    Welch's t test of the difference of means AND the studentised permutation test of the
    probability of superiority (``superiority_p``) both reject at ``alpha`` and agree in
    direction; its p is the larger of the two.

    Each half keeps its size where the other does not on the outcomes RL produces
    (``benchmarks/calibration.py``): Welch's t where the spreads differ (3:1, with 4
    against 6 seeds), the superiority test where a run is a mixture of stuck and learning
    seeds. So the verdict reads "A's mean is higher and a seed of A beats a seed of B more
    often than not", and its rate under either null is at most ``alpha``.

    The estimate is the difference of means with Welch's interval; ``superiority`` is
    P(A > B). ``power_at(alpha)`` gives this test's own smallest effect found 80% of the
    time and the seeds per run it would need for the observed one (``means_mde``,
    ``means_seeds_needed``: simulated normal runs with the measured spreads, both halves
    required), not Welch's alone, which overstates what the pair can detect."""
    a, b = _finite(a), _finite(b)
    n = (len(a), len(b))
    est = float(a.mean() - b.mean()) if min(n) else math.nan
    test = "Welch's t and the studentised permutation test of P(A > B), both required"
    floor = smallest_p(*n) if min(n) else 1.0
    power = _means_power(a, b) if min(n) >= 2 else None
    if min(n) < 2 or floor >= alpha:
        return Test(metric, test, n, est, None, None, 0, f"too few seeds (n={min(n)})",
                    superiority=superiority(a, b), floor=floor, power=power)  # fmt: skip
    p_w, ci, se, df = welch(a, b, alpha=alpha)
    sup = superiority(a, b)
    if p_w is None:
        return Test(metric, test, n, est, None, None, 0, "no spread across seeds in either run",
                    superiority=sup, floor=floor)  # fmt: skip
    p_s = superiority_p(a, b, rng=rng)
    p = max(p_w, p_s)
    agree = np.sign(est) == np.sign(sup - 0.5)
    direction = _direction(p, est, alpha) if agree else 0
    return Test(metric, test, n, est, ci, p, direction, superiority=sup, floor=floor, power=power)


def _means_power(a: np.ndarray, b: np.ndarray):
    """``compare_means``'s power at ``alpha``: ``means_mde`` and ``means_seeds_needed``,
    normal runs with the spreads measured taken as the truth."""
    sa, sb = float(a.std(ddof=1)), float(b.std(ddof=1))
    na, nb, est = len(a), len(b), abs(float(a.mean() - b.mean()))

    def power(alpha: float) -> tuple[float | None, int | None]:
        return means_mde(sa, sb, na, nb, alpha=alpha), means_seeds_needed(est, sa, sb, alpha=alpha)

    return power


# ------------------------------------------------------------------------------------------
# Power: what an undecided test could have seen
# ------------------------------------------------------------------------------------------

POWER = 0.8
MAX_SEEDS = 10_000  # "seeds needed" beyond this reads "more than 10,000"


def welch_power(delta: float, se: float, df: float, *, alpha: float = ALPHA) -> float:
    """Power of the two-sided Welch t test at a true difference ``delta``, for a standard
    error ``se`` and ``df`` degrees of freedom (the noncentral t distribution)."""
    if se <= 0 or not math.isfinite(df):
        return 1.0 if delta else alpha
    crit = sps.t.ppf(1 - alpha / 2, df)
    nc = abs(delta) / se
    power = float(sps.nct.sf(crit, df, nc) + sps.nct.cdf(-crit, df, nc))
    return power if math.isfinite(power) else 1.0  # SciPy's nct overflows far in the tail


def _welch_solve(se: float, df: float, alpha: float, power: float) -> float:
    """The difference at which Welch's test reaches ``power`` (doubling, then Brent)."""

    hi = se
    while welch_power(hi, se, df, alpha=alpha) < power:
        hi *= 2
    return float(brentq(lambda d: welch_power(d, se, df, alpha=alpha) - power, 0.0, hi))


def _welch_se_df(sa: float, sb: float, na: int, nb: int) -> tuple[float, float]:
    va, vb = sa * sa / na, sb * sb / nb
    if va + vb == 0:
        return 0.0, math.inf
    return math.sqrt(va + vb), (va + vb) ** 2 / (va**2 / (na - 1) + vb**2 / (nb - 1))


def welch_mde(sa: float, sb: float, na: int, nb: int, *, alpha: float = ALPHA,
              power: float = POWER) -> float | None:  # fmt: skip
    """The smallest difference of means Welch's test detects with ``power`` at these
    spreads and seeds (the spreads taken as the truth)."""
    se, df = _welch_se_df(sa, sb, na, nb)
    if se == 0:
        return None
    return _welch_solve(se, df, alpha, power)


def welch_seeds_needed(delta: float, sa: float, sb: float, *, alpha: float = ALPHA,
                       power: float = POWER) -> int | None:  # fmt: skip
    """Seeds per run for Welch's test to detect ``delta`` with ``power`` (the spreads
    taken as the truth); None beyond ``MAX_SEEDS`` or for no difference."""
    if not delta or not math.isfinite(delta):
        return None

    def enough(n):
        se, df = _welch_se_df(sa, sb, n, n)
        return welch_power(delta, se, df, alpha=alpha) >= power

    return _smallest(enough, 2)


def _smallest(enough, lo: int) -> int | None:
    """The smallest n >= lo with ``enough(n)`` (monotone), or None past MAX_SEEDS."""
    if not enough(MAX_SEEDS):
        return None
    hi = lo
    while not enough(hi):
        lo, hi = hi + 1, hi * 2
    while lo < hi:
        mid = (lo + hi) // 2
        if enough(mid):
            hi = mid
        else:
            lo = mid + 1
    return hi


@functools.lru_cache(maxsize=4096)
def _binomial_cut(n: int, alpha: float) -> int:
    """The largest count c the two-sided exact binomial test of 1/2 rejects at (it rejects
    c or fewer, and n - c or more); -1 where it rejects nothing."""
    k = np.arange(n // 2 + 1)
    ok = 2 * sps.binom.cdf(k, n, 0.5) < alpha
    return int(k[ok].max()) if ok.any() else -1


def binomial_power(q: float, n: int, *, alpha: float = ALPHA) -> float:
    """Power of the two-sided exact binomial test of 1/2 at ``n`` trials when the true
    fraction is ``q``."""
    c = _binomial_cut(n, alpha)
    if c < 0:
        return 0.0
    return float(sps.binom.cdf(c, n, q) + sps.binom.sf(n - c - 1, n, q))


@functools.lru_cache(maxsize=1024)
def binomial_mde(n: int, *, alpha: float = ALPHA, power: float = POWER) -> float | None:
    """The smallest fraction above 1/2 the two-sided binomial test detects with ``power``
    at ``n``; None where it cannot reject at all (n <= 5)."""
    if binomial_power(1.0, n, alpha=alpha) < power:
        return None

    return float(brentq(lambda q: binomial_power(q, n, alpha=alpha) - power, 0.5, 1.0))


def binomial_seeds_needed(q: float, *, alpha: float = ALPHA, power: float = POWER):
    """Seeds for the two-sided binomial test to detect a true fraction ``q``."""
    q = max(q, 1 - q)
    if q <= 0.5:
        return None
    # the power is not monotone in n for a discrete test: the first n that reaches it,
    # searched from below the normal approximation's answer
    z = sps.norm.ppf(1 - alpha / 2) + sps.norm.ppf(power)
    guess = (z * 0.5 / (q - 0.5)) ** 2
    if guess > MAX_SEEDS:
        return None
    for n in range(max(1, int(guess * 0.5) - 10), int(guess * 2) + 20):
        if binomial_power(q, n, alpha=alpha) >= power:
            return n
    return None


# ------------------------------------------------------------------------------------------
# The power of compare_means, by simulation of the test itself
# ------------------------------------------------------------------------------------------
#
# Both halves of compare_means are location-scale invariant, and for tie-free data the
# permutation distribution of the Brunner-Munzel statistic depends on the seeds' ranks
# alone: it is one distribution per (n_a, n_b), computed once (``_bm_null``). So the
# power of the whole test at a difference d, for normal runs of spreads sa and sb, is a
# vectorised simulation of Welch's t and of the rank statistic against that
# distribution: the same decisions compare_means takes, without one permutation test per
# simulated pair. Common random numbers make the simulated power a smooth function of d.

POWER_REPS = 2000  # simulated pairs per power evaluation (standard error 0.009 at 80%)
SIMULATED_SEEDS = 400  # seeds per run simulated at most; beyond, the power's sqrt(k) law
PERMUTATION_NULL_SEEDS = 60  # per run; above, the rank statistic's null is Student's t
RANK_EFFICIENCY = 3 / math.pi  # Pitman efficiency of rank tests against t on normal data


def _bm_from_labels(lab: np.ndarray) -> np.ndarray:
    """The Brunner-Munzel statistic of every row of ``lab`` [R, n] (True: the first
    sample), the columns in increasing order of value, no ties: ``_bm_statistics`` from
    ranks, in O(n) per row."""
    n_a = int(lab[0].sum())
    n_b = lab.shape[1] - n_a
    la = lab.astype(np.float64)
    below_b = np.cumsum(1.0 - la, axis=1) / n_b  # an A seed's placement: B seeds below it
    below_a = np.cumsum(la, axis=1) / n_a  # a B seed's placement: A seeds below it
    px, py = la * below_b, (1.0 - la) * below_a
    mx = px.sum(axis=1) / n_a
    my = py.sum(axis=1) / n_b
    vx = ((la * (below_b - mx[:, None]) ** 2).sum(axis=1)) / (n_a - 1)
    vy = (((1.0 - la) * (below_a - my[:, None]) ** 2).sum(axis=1)) / (n_b - 1)
    se = np.sqrt(vx / n_a + vy / n_b)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (mx - 0.5) / se
    inf = np.where(mx > 0.5, np.inf, np.where(mx < 0.5, -np.inf, 0.0))
    return np.where(se > 0, t, inf)


@functools.lru_cache(maxsize=256)
def _bm_null(n_a: int, n_b: int) -> np.ndarray:
    """The sorted permutation distribution of the Brunner-Munzel statistic for tie-free
    data of n_a against n_b seeds (the splits ``superiority_p`` uses)."""
    null = np.sort(_bm_from_labels(_splits(n_a, n_b, 0)))
    null.flags.writeable = False
    return null


def _superiority_p_of(t0: np.ndarray, null: np.ndarray) -> np.ndarray:
    """``superiority_p``'s two-sided p for observed statistics ``t0`` against ``null``."""
    fin = np.isfinite(t0)
    tol = np.where(fin, 1e-9 * np.maximum(1.0, np.abs(np.where(fin, t0, 0.0))), 0.0)
    upper = (len(null) - np.searchsorted(null, t0 - tol, side="left")) / len(null)
    lower = np.searchsorted(null, t0 + tol, side="right") / len(null)
    return np.minimum(1.0, 2 * np.minimum(upper, lower))


@functools.lru_cache(maxsize=64)
def _normal_draws(n_a: int, n_b: int, reps: int) -> tuple[np.ndarray, np.ndarray]:
    gen = np.random.default_rng(n_a * 100_003 + n_b)
    return gen.standard_normal((reps, n_a)), gen.standard_normal((reps, n_b))


def means_power(delta: float, sa: float, sb: float, n_a: int, n_b: int, *,
                alpha: float = ALPHA, reps: int = POWER_REPS) -> float:  # fmt: skip
    """The fraction of simulated normal runs (means ``delta`` apart, spreads ``sa`` and
    ``sb``) in which ``compare_means`` decides for the larger one: Welch's t and the
    studentised permutation test of P(A > B) both rejecting and agreeing."""
    za, zb = _normal_draws(n_a, n_b, reps)
    p, direction = compare_means_many(delta + sa * za, sb * zb)
    return float(((p < alpha) & (direction > 0)).mean())


def compare_means_many(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``compare_means``'s p and direction for every row of ``a [R, n_a]`` against the same
    row of ``b [R, n_b]`` at once (tie-free data; simulations): the larger of Welch's and
    the studentised permutation test's two-sided p, and +1 / -1 where the difference of
    means and P(A > B) - 1/2 agree in sign, else 0."""
    n_a, n_b = a.shape[1], b.shape[1]
    va, vb = a.var(axis=1, ddof=1) / n_a, b.var(axis=1, ddof=1) / n_b
    est = a.mean(axis=1) - b.mean(axis=1)
    df = (va + vb) ** 2 / (va**2 / (n_a - 1) + vb**2 / (n_b - 1))
    p_w = 2 * sps.t.sf(np.abs(est) / np.sqrt(va + vb), df)
    z = np.concatenate([a, b], axis=1)
    lab = np.argsort(z, axis=1, kind="stable") < n_a  # the labels in increasing order
    t0 = _bm_from_labels(lab)
    if min(n_a, n_b) > PERMUTATION_NULL_SEEDS:  # the permutation null is t's to Monte Carlo error
        p_s = 2 * sps.t.sf(np.abs(t0), n_a + n_b - 2)
    else:
        p_s = _superiority_p_of(t0, _bm_null(n_a, n_b))
    # P(A > B) is above 1/2 exactly when the statistic is positive
    direction = np.where((est > 0) & (t0 > 0), 1, np.where((est < 0) & (t0 < 0), -1, 0))
    return np.maximum(p_w, p_s), direction


def means_mde(sa: float, sb: float, n_a: int, n_b: int, *, alpha: float = ALPHA,
              power: float = POWER) -> float | None:  # fmt: skip
    """The smallest difference of means ``compare_means`` detects with ``power`` at these
    seeds, for normal runs of spreads ``sa`` and ``sb`` (``means_power``); None where it
    cannot reach ``alpha`` at these seeds or neither run varies."""
    if smallest_p(n_a, n_b) >= alpha or sa + sb == 0 or min(n_a, n_b) < 2:
        return None
    if max(n_a, n_b) > SIMULATED_SEEDS:
        w = welch_mde(sa, sb, n_a, n_b, alpha=alpha, power=power)
        return None if w is None else w / math.sqrt(RANK_EFFICIENCY)

    def gap(d):
        return means_power(d, sa, sb, n_a, n_b, alpha=alpha) - power

    hi = welch_mde(sa, sb, n_a, n_b, alpha=alpha, power=power) or (sa + sb)
    for _ in range(30):
        if gap(hi) >= 0:
            break
        hi *= 1.5
    else:
        return None
    return float(brentq(gap, 0.0, hi, xtol=1e-3 * hi))


def means_seeds_needed(delta: float, sa: float, sb: float, *, alpha: float = ALPHA,
                       power: float = POWER) -> int | None:  # fmt: skip
    """Seeds per run at which ``compare_means`` detects ``delta`` with ``power`` (normal
    runs of spreads ``sa``, ``sb``); None beyond ``MAX_SEEDS``.

    Up to ``PERMUTATION_NULL_SEEDS`` per run, the first k at which ``means_power`` reaches
    ``power`` (the power steps unevenly in k there, with the permutation test's
    discreteness). Above, where both halves of the test are close to normal, the power is
    Phi(c sqrt(k) - z) to good accuracy: one simulation at a guess gives c, the law gives k,
    and a simulation there corrects it (at most ``SIMULATED_SEEDS`` simulated per run).
    Where even ``SIMULATED_SEEDS`` reach less than 30% power, Welch's seeds divided by the
    rank test's efficiency."""
    if not delta or not math.isfinite(delta):
        return None
    if sa + sb == 0:
        return next(k for k in range(2, 100) if smallest_p(k, k) < alpha)
    welch_n = welch_seeds_needed(delta, sa, sb, alpha=alpha, power=power)
    if welch_n is None:
        return None
    floor = next(k for k in range(2, 100) if smallest_p(k, k) < alpha)

    def enough(k):
        return k >= floor and means_power(delta, sa, sb, k, k, alpha=alpha) >= power

    k = lo = max(floor, welch_n)  # the test needs at least what Welch's t alone needs
    while k <= PERMUTATION_NULL_SEEDS and not enough(k):
        k += max(1, k // 8)
    if k <= PERMUTATION_NULL_SEEDS:
        while k > lo and enough(k - 1):  # the first k that does
            k -= 1
        return k
    z_a, z_p = sps.norm.ppf(1 - alpha / 2), sps.norm.ppf(power)
    k = max(k, math.ceil(welch_n / RANK_EFFICIENCY))
    for _ in range(3):
        at = min(k, SIMULATED_SEEDS)
        got = min(means_power(delta, sa, sb, at, at, alpha=alpha), 0.998)
        if got < 0.3:  # far beyond what is simulated: a slope from there is mostly noise
            guess = math.ceil(welch_n / RANK_EFFICIENCY)
            return guess if guess <= MAX_SEEDS else None
        c = (z_a + sps.norm.ppf(got)) / math.sqrt(at)  # the law's slope, measured at `at`
        new = max(PERMUTATION_NULL_SEEDS + 1, math.ceil(((z_a + z_p) / c) ** 2))
        if new > MAX_SEEDS:
            return None
        if abs(new - k) <= max(1, k // 50) or at == SIMULATED_SEEDS < new:
            return new
        k = new
    return k


def compare_censored(
    a, b, budget: int, metric: str = "episodes to threshold", *, alpha: float = ALPHA, rng=0
) -> Test:
    """Times to an event where a seed that never reaches it is censored at ``budget``
    (``None`` or NaN in ``a``/``b``). With one censoring time for all seeds, the censored
    seeds tie after every observed time (Gehan's scores). The estimate is P(an A seed
    reaches it before a B seed) + P(tie)/2 (0.5: no difference); the p-value the
    studentised permutation test of it (``superiority_p``: exact under exchangeability,
    and keeps its size where the runs' spreads differ). Positive direction: A earlier."""

    def prep(x):
        return np.array([budget + 1 if t is None or not np.isfinite(t) else t for t in x], float)

    a, b = prep(a), prep(b)
    n = (len(a), len(b))
    test = "Gehan's scores (censored at the budget), studentised permutation test"
    est = superiority(-a, -b) if min(n) else math.nan
    floor = smallest_p(*n) if min(n) else 1.0
    if min(n) < 2 or floor >= alpha:
        return Test(metric, test, n, est, None, None, 0, f"too few seeds (n={min(n)})",
                    superiority=est, floor=floor)  # fmt: skip
    if (a > budget).all() and (b > budget).all():
        return Test(metric, test, n, est, None, 1.0, 0, "no seed of either run reached it",
                    superiority=est, floor=floor)  # fmt: skip
    p = superiority_p(-a, -b, rng=rng)
    return Test(metric, test, n, est, None, p, _direction(p, est - 0.5, alpha), superiority=est,
                floor=floor)  # fmt: skip


def median_ci(x, *, alpha: float = ALPHA) -> tuple[float, float] | None:
    """Distribution-free interval of the median: the order statistics ``x_(k)`` and
    ``x_(n-k+1)`` with the largest k for which ``P(Binomial(n, 1/2) < k) <= alpha / 2``
    (coverage at least ``1 - alpha`` for any continuous distribution); None where no k
    exists (n <= 5 at 95%)."""
    x = np.sort(_finite(x))
    n = len(x)
    k = _binomial_cut(n, alpha) + 1  # P(B <= k - 1) <= alpha / 2
    if k < 1:
        return None
    return float(x[k - 1]), float(x[n - k])


def one_sample(x, metric: str, *, null: float = 0.0, alpha: float = ALPHA) -> Test:
    """Per-seed paired effects against ``null``: the exact two-sided sign test (the
    binomial test of how many seeds lie above ``null``), with the distribution-free
    interval of the median (``median_ci``). Exact for any continuous distribution of the
    effects, skewed or a mixture of stuck and learning seeds; it tests the median ("more
    than half of the seeds"), not the mean. At 5 seeds it cannot reach p < 0.05 (its
    smallest p is 2/32); 6 seeds can (2/64). Positive direction: the median above
    ``null``. The estimate is the median."""
    x = _finite(x)
    n = (len(x),)
    est = float(np.median(x)) if len(x) else math.nan
    test = "exact sign test over seeds (binomial), interval of the median"
    d = x - null
    above, below = int((d > 0).sum()), int((d < 0).sum())
    m = above + below
    frac = above / m if m else math.nan
    power = _binomial_power(len(x), frac if m else math.nan)
    floor = 2 * 0.5 ** len(x)
    if _binomial_cut(len(x), alpha) < 0:
        note = f"too few seeds (n={len(x)}): the sign test needs at least 6"
        return Test(metric, test, n, est, None, None, 0, note, superiority=frac, floor=floor,
                    power=power)  # fmt: skip
    p = float(sps.binomtest(above, m, 0.5).pvalue) if m else 1.0
    direction = _direction(p, frac - 0.5, alpha) if m else 0
    return Test(metric, test, n, est, median_ci(x, alpha=alpha), p, direction,
                superiority=frac, floor=floor, power=power)  # fmt: skip


def _binomial_power(n: int, frac: float):
    """The binomial tests' power (``one_sample``, ``proportion``) at ``n`` seeds, and the
    seeds that would detect the fraction ``frac`` observed (NaN: none observed)."""

    def power(alpha: float) -> tuple[float | None, int | None]:
        need = binomial_seeds_needed(frac, alpha=alpha) if math.isfinite(frac) else None
        return binomial_mde(n, alpha=alpha), need

    return power


def proportion(k: int, n: int, metric: str, *, alpha: float = ALPHA) -> Test:
    """Fraction of seeds ``k / n`` with its exact (Clopper-Pearson) interval and the exact
    two-sided binomial test of 1/2 at ``alpha``. At 5 seeds the test cannot decide (5/5
    gives p = 2/32); 6 can."""
    test = "exact binomial test of 1/2 (two-sided), Clopper-Pearson interval"
    if n == 0:
        return Test(metric, test, (0,), math.nan, None, None, 0, "no seeds")
    res = sps.binomtest(k, n, 0.5, alternative="two-sided")
    ci = res.proportion_ci(1 - alpha, method="exact")
    p = float(res.pvalue)
    kw = dict(floor=2 * 0.5**n, power=_binomial_power(n, k / n))
    if _binomial_cut(n, alpha) < 0:
        note = f"too few seeds (n={n}): the binomial test needs at least 6"
        return Test(metric, test, (n,), k / n, (ci.low, ci.high), None, 0, note, **kw)
    direction = _direction(p, k / n - 0.5, alpha)
    return Test(metric, test, (n,), k / n, (ci.low, ci.high), p, direction, **kw)


def contrast(groups, weights, metric: str, *, alpha: float = ALPHA) -> Test:
    """A linear contrast ``sum_i w_i mean(x_i)`` of independent runs (an interaction: the
    effect on one task minus the effect on another, each on its own scale through the
    weights): Welch-Satterthwaite t test and interval. Positive direction: above 0."""
    xs = [_finite(x) for x in groups]
    n = tuple(len(x) for x in xs)
    test = "Welch-Satterthwaite t test of the contrast"
    if min(n) < 2:
        return Test(metric, test, n, math.nan, None, None, 0, f"too few seeds (n={min(n)})")
    est = float(sum(w * x.mean() for w, x in zip(weights, xs)))
    parts = [w * w * x.var(ddof=1) / len(x) for w, x in zip(weights, xs)]
    var = sum(parts)
    if var == 0:
        return Test(metric, test, n, est, None, None, 0, "no spread across seeds")
    df = var**2 / sum(v * v / (len(x) - 1) for v, x in zip(parts, xs) if v > 0)
    se = math.sqrt(var)
    p = float(2 * sps.t.sf(abs(est) / se, df))
    half = float(sps.t.ppf(1 - alpha / 2, df) * se)

    def power(level: float) -> tuple[float | None, int | None]:
        def enough(m):  # every run at m seeds, the per-seed spreads as measured
            v = sum(part * len(x) / m for part, x in zip(parts, xs))
            d = v**2 / sum((part * len(x) / m) ** 2 / (m - 1) for part, x in zip(parts, xs) if part)
            return welch_power(abs(est), math.sqrt(v), d, alpha=level) >= POWER

        need = _smallest(enough, max(2, min(n))) if est else None
        return _welch_solve(se, df, level, POWER), need

    ci = (est - half, est + half)
    return Test(metric, test, n, est, ci, p, _direction(p, est, alpha), power=power)


# ------------------------------------------------------------------------------------------
# A family of tests
# ------------------------------------------------------------------------------------------


def holm(ps) -> list[float | None]:
    """Holm's step-down adjusted p-values (family-wise error at most alpha for any
    dependence between the tests); None stays None and is not counted."""
    idx = [i for i, p in enumerate(ps) if p is not None]
    m = len(idx)
    out: list[float | None] = [None] * len(ps)
    running = 0.0
    for rank, i in enumerate(sorted(idx, key=lambda i: ps[i])):
        running = max(running, min(1.0, (m - rank) * ps[i]))
        out[i] = running
    return out


def bh(ps) -> list[float | None]:
    """Benjamini-Hochberg q-values (SciPy's ``false_discovery_control``); None stays None."""
    idx = [i for i, p in enumerate(ps) if p is not None]
    out: list[float | None] = [None] * len(ps)
    if idx:
        q = sps.false_discovery_control([ps[i] for i in idx], method="bh")
        for i, v in zip(idx, q):
            out[i] = float(v)
    return out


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
