"""Spatial entropy (Eq. 10): how evenly a fleet spreads over the airspace's cells over time."""

from __future__ import annotations

import numpy as np


def spatial_entropy(cells: np.ndarray) -> tuple[float, float]:
    """(raw, normalised) spatial entropy of UAV cells over time.

    cells: (T, N) cell keys, or (T, N, 3) integer cell indices, of N UAVs at T steps.
    Raw (the paper's table): P_q = Σ_t Σ_u 1[p_u^t = q] / |T|, H = −Σ_q P_q log P_q (natural log),
    so it grows with the fleet size; normalised uses P_q / |U|, a distribution summing to 1.
    """
    cells = np.asarray(cells)
    if cells.ndim == 3:
        _, counts = np.unique(cells.reshape(-1, 3), axis=0, return_counts=True)
    else:
        _, counts = np.unique(cells.reshape(-1), return_counts=True)
    T, N = cells.shape[:2]
    if T == 0 or N == 0:
        return 0.0, 0.0
    p = counts / T
    q = p / N
    return float(-np.sum(p * np.log(p))), float(-np.sum(q * np.log(q)))


class EntropyAccumulator:
    """Streaming spatial entropy for a live service: add each tick's cell keys, read any time.

    num_keys: size of the key space (``World.npad``); counts are kept densely, so adding a tick
    costs one scatter-add however large the fleet.
    """

    def __init__(self, num_keys: int) -> None:
        self.counts = np.zeros(num_keys, dtype=np.int64)
        self.ticks = 0
        self.uav_steps = 0

    def add(self, keys: np.ndarray) -> None:
        """keys: (N,) cell keys of the UAVs at one tick."""
        keys = np.asarray(keys).reshape(-1)
        np.add.at(self.counts, keys, 1)
        self.ticks += 1
        self.uav_steps += len(keys)

    def value(self) -> tuple[float, float]:
        """(raw, normalised); normalised divides by the mean fleet size per tick."""
        if not self.ticks or not self.uav_steps:
            return 0.0, 0.0
        counts = self.counts[self.counts > 0].astype(np.float64)
        p = counts / self.ticks
        q = counts / self.uav_steps
        return float(-np.sum(p * np.log(p))), float(-np.sum(q * np.log(q)))
