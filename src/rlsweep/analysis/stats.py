"""Statistics of runs: plain NumPy over per-episode returns [seeds, episodes]."""

from __future__ import annotations

import numpy as np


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
