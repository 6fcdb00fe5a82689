"""Cuboid geometry: intersection volume, point-to-cuboid distance, exclusive spaces (Eq. 9)."""

from __future__ import annotations

import numpy as np

from .params import ACTIONS


def kd_tree(points: np.ndarray):
    """SciPy's ``cKDTree`` of ``points`` (exact k-nearest-neighbour and radius queries).

    SciPy is imported on first use: it costs ~0.3 s, which a restarting server does not spend
    before it is ready unless its fleet is large enough to need a tree."""
    from scipy.spatial import cKDTree

    return cKDTree(points)


def dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Inner product over a last axis of 3 (faster than a reduction for large batches)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def intersection_volume(
    a_min: np.ndarray, a_max: np.ndarray, b_min: np.ndarray, b_max: np.ndarray
) -> np.ndarray:
    """I(c_a, c_b) of Eq. 1: volume of the intersection of axis-aligned cuboids.

    All arguments broadcast against each other with a trailing axis of 3; returns their
    broadcast shape without it.
    """
    overlap = np.minimum(a_max, b_max) - np.maximum(a_min, b_min)
    return np.prod(np.maximum(overlap, 0.0), axis=-1)


def point_cuboid_distance(points: np.ndarray, c_min: np.ndarray, c_max: np.ndarray) -> np.ndarray:
    """Euclidean distance from points to axis-aligned cuboids (0 inside); broadcasting, last axis 3."""
    gap = np.maximum(np.maximum(c_min - points, points - c_max), 0.0)
    return np.sqrt(dot3(gap, gap))


def exclusive_space(positions: np.ndarray, actions: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 9: the cuboid covering a UAV's cell and the cell its action leads to.

    positions: (..., 3) cell centres; actions: (...) action indices. Returns (min, max), each (..., 3).
    """
    nxt = positions + ACTIONS[actions] * cell
    half = 0.5 * cell
    return np.minimum(positions, nxt) - half, np.maximum(positions, nxt) + half
