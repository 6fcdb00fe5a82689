"""Lease boxes: cells ↔ metres, the box of a step, containment with the one tolerance, and the
WGS84 footprint."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from .protocol import TOL

if TYPE_CHECKING:
    from ..geodesy import EnuFrame
    from ..world import World


def box_metres(
    p_min: np.ndarray, cell: float, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Cell boxes ``[lo, hi)`` (..., 3) → their corners in metres (..., 3) each."""
    return p_min + lo * cell, p_min + hi * cell


def box_cells(p_min: np.ndarray, cell: float, mn, mx) -> tuple[np.ndarray, np.ndarray]:
    """Corners in metres (on the grid) → the cell box ``[lo, hi)``."""
    lo = np.rint((np.asarray(mn, dtype=np.float64) - p_min) / cell).astype(np.int64)
    hi = np.rint((np.asarray(mx, dtype=np.float64) - p_min) / cell).astype(np.int64)
    return lo, hi


def move_box(start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lease of a step from cell ``start`` to cell ``end`` (..., 3): the cell box [lo, hi)
    that holds both (one cell for a hover, two for a move)."""
    return np.minimum(start, end), np.maximum(start, end) + 1


def cuboid_keys(world: World, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Keys of the cells of one box ``[lo, hi)`` (cell indices)."""
    if np.all(hi - lo <= 1):
        return world.key(lo)[None]
    axes = [np.arange(lo[i], hi[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return world.key(grid)


# --- compliance --------------------------------------------------------------------------------


def contains(mn: np.ndarray, mx: np.ndarray, points: np.ndarray, tol: float = TOL) -> np.ndarray:
    """Whether each point (..., 3) lies in its box [mn, mx] (..., 3), faces included, ``tol`` of
    slack."""
    return np.all((points >= mn - tol) & (points <= mx + tol), axis=-1)


def contains_one(box: Sequence[float], x: float, y: float, z: float) -> bool:
    """``contains`` for one point and one box given as (x0, y0, z0, x1, y1, z1) metres already
    widened by ``TOL`` (the per-report hot path: no arrays)."""
    return box[0] <= x <= box[3] and box[1] <= y <= box[4] and box[2] <= z <= box[5]


def widened(mn: np.ndarray, mx: np.ndarray) -> np.ndarray:
    """Boxes (..., 3) + (..., 3) → (..., 6) widened by ``TOL``, for ``contains_one``."""
    return np.concatenate([mn - TOL, mx + TOL], axis=-1)


def widened_one(mn: Sequence[float], mx: Sequence[float]) -> tuple[float, ...]:
    """``widened`` for one box, as plain floats (a client's hot path: no arrays)."""
    return (mn[0] - TOL, mn[1] - TOL, mn[2] - TOL, mx[0] + TOL, mx[1] + TOL, mx[2] + TOL)


def clamp(point: Sequence[float], mn: Sequence[float], mx: Sequence[float]) -> tuple[float, float, float]:
    """The point of the box [mn, mx] nearest to ``point`` (``point`` itself when inside)."""
    x, y, z = point
    return min(max(x, mn[0]), mx[0]), min(max(y, mn[1]), mx[1]), min(max(z, mn[2]), mx[2])


# --- WGS84 -------------------------------------------------------------------------------------


def wgs84_footprint(
    mn: Sequence[float], mx: Sequence[float], frame: EnuFrame
) -> tuple[np.ndarray, float, float]:
    """The WGS84 shape that contains the ENU box [mn, mx]: its footprint's four corners at the
    floor, counter-clockwise from the south-west, as (lat, lon) degrees (4, 2), and the lowest
    floor and highest ceiling corner's height above the WGS84 ellipsoid (metres).

    The one altitude rule of the protocol (Volume4D and the MAVLink fence both use it): the
    extreme heights over all eight corners, since the tangent plane's "up" is not the
    ellipsoid's away from the origin, so the volume contains the box (a fence converts them to
    mean sea level by subtracting the geoid height, and Volume4D rounds them outward)."""
    (x0, y0, z0), (x1, y1, z1) = mn, mx
    footprint = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]  # SW, SE, NE, NW: counter-clockwise from above
    corners = np.array([(x, y, z) for z in (z0, z1) for x, y in footprint], dtype=np.float64)
    geodetic = frame.to_geodetic(corners)
    floor, ceiling = geodetic[:4], geodetic[4:]
    return floor[:, :2].copy(), float(floor[:, 2].min()), float(ceiling[:, 2].max())
