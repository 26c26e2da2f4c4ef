"""What the host sees of a population between chunks: plain NumPy, no JAX, so that the
monitor (progress bars, TensorBoard) and the files layer import without the engine."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ChunkInfo:
    """What the host sees between chunks (NumPy arrays, one row per member)."""

    episodes_done: np.ndarray  # [M]
    total_steps: np.ndarray  # [M]
    returns: np.ndarray  # [M, E] (valid up to episodes_done)
    lengths: np.ndarray
    end_steps: np.ndarray
    metrics: dict[str, np.ndarray]
    diverged: np.ndarray  # [M] bool
    elapsed_s: float  # training wall time so far (compilation excluded)
    shards: int = 1  # programs running side by side (cores busy at once, at most)

    def take(self, rows, shards: int = 1) -> ChunkInfo:
        """The rows ``rows`` of every per-member array (members, in that order)."""
        return ChunkInfo(
            self.episodes_done[rows],
            self.total_steps[rows],
            self.returns[rows],
            self.lengths[rows],
            self.end_steps[rows],
            {k: v[rows] for k, v in self.metrics.items()},
            self.diverged[rows],
            self.elapsed_s,
            shards,
        )
