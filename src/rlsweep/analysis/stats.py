"""Statistics of runs: plain NumPy over per-episode returns [seeds, episodes].

Confidence intervals are percentile bootstraps that resample *seeds* (the independent
unit); every function that draws takes an explicit ``rng`` seed so reports are repeatable.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

N_BOOT = 5000


def last_mean(returns: np.ndarray, n: int = 100) -> np.ndarray:
    """Mean return of the last ``n`` episodes, per seed. returns [S, E] -> [S]."""
    returns = np.atleast_2d(returns)
    return returns[:, -n:].mean(axis=1)


def regret(returns: np.ndarray, g_max: float) -> np.ndarray:
    """``sum_e (G_max - G_e)`` over the training episodes, per seed. [S, E] -> [S]."""
    returns = np.atleast_2d(returns)
    return (g_max - returns).sum(axis=1)


def mean_std(returns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Across-seed mean and std (ddof=0) per episode. [S, E] -> ([E], [E])."""
    returns = np.atleast_2d(returns)
    return returns.mean(axis=0), returns.std(axis=0)


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (``floor(n/4)`` values cut at each
    end, as ``scipy.stats.trim_mean(x, 0.25)``)."""
    x = np.sort(np.asarray(x, dtype=np.float64).ravel())
    cut = int(0.25 * len(x))
    return float(x[cut : len(x) - cut].mean())


def bootstrap_ci(
    x: np.ndarray,
    stat: Callable[[np.ndarray], float] = np.mean,
    *,
    n_boot: int = N_BOOT,
    level: float = 0.95,
    rng: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap CI of ``stat`` over the first axis of ``x`` (seeds)."""
    x = np.asarray(x, dtype=np.float64)
    gen = np.random.default_rng(rng)
    idx = gen.integers(0, len(x), size=(n_boot, len(x)))
    values = np.array([stat(x[i]) for i in idx])
    a = (1 - level) / 2
    return float(np.nanquantile(values, a)), float(np.nanquantile(values, 1 - a))


def bootstrap_band(
    returns: np.ndarray, *, n_boot: int = 2000, level: float = 0.95, rng: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode percentile bootstrap CI of the across-seed mean. [S, E] -> ([E], [E])."""
    returns = np.atleast_2d(np.asarray(returns, dtype=np.float64))
    gen = np.random.default_rng(rng)
    idx = gen.integers(0, returns.shape[0], size=(n_boot, returns.shape[0]))
    means = returns[idx].mean(axis=1)  # [B, E]
    a = (1 - level) / 2
    return np.quantile(means, a, axis=0), np.quantile(means, 1 - a, axis=0)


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


def probability_of_improvement(a: np.ndarray, b: np.ndarray) -> float:
    """P(A < B) + P(A = B) / 2 over all pairs: how often an A seed beats a B seed when lower
    is better (e.g. an earlier threshold episode)."""
    a = np.asarray(a, dtype=np.float64)[:, None]
    b = np.asarray(b, dtype=np.float64)[None, :]
    return float(np.mean((a < b) + 0.5 * (a == b)))


def bootstrap_two_sample(
    a: np.ndarray,
    b: np.ndarray,
    stat: Callable[[np.ndarray, np.ndarray], float],
    *,
    n_boot: int = N_BOOT,
    level: float = 0.95,
    rng: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap CI of ``stat(a, b)``, resampling the seeds of each arm apart."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    gen = np.random.default_rng(rng)
    values = np.empty(n_boot)
    for k in range(n_boot):
        values[k] = stat(a[gen.integers(0, len(a), len(a))], b[gen.integers(0, len(b), len(b))])
    lo, hi = (1 - level) / 2, 1 - (1 - level) / 2
    finite = values[~np.isnan(values)]
    if not len(finite):
        return float("nan"), float("nan")
    # "nearest": infinite ratios (a zero denominator in a resample) stay ordered, not NaN
    return (
        float(np.quantile(finite, lo, method="nearest")),
        float(np.quantile(finite, hi, method="nearest")),
    )


def across_seed_variance(returns: np.ndarray) -> float:
    """Variance of returns across seeds (ddof=0), averaged over episodes: the width of the
    report's shaded bands. [S, E] -> scalar."""
    return float(np.atleast_2d(returns).var(axis=0).mean())


def variance_ratio(with_baseline: np.ndarray, without: np.ndarray) -> float:
    """``across_seed_variance(with) / across_seed_variance(without)``; < 1: less variance."""
    den = across_seed_variance(without)
    num = across_seed_variance(with_baseline)
    if den == 0:
        return float("nan") if num == 0 else float("inf")
    return num / den
