"""Closed airspace: the cells of active constraints, and the way out of them.

A constraint (an operator's restricted volume) closes every cell that meets it with positive
volume. While it is active:

* **No lease enters it.** Its cells are held in ``Reservations`` by ``CLOSED``, so a move into
  one is off the table (the reserved-cell action mask, for the policy and the shield alike) and
  no contingency volume grows into one.
* **A UAV inside is led out, outward only.** ``depth`` is each closed cell's distance, in moves,
  to the nearest open free cell (6-connected, through free cells; buildings and the world's
  outside are no way out). From a closed cell only moves to a cell of smaller depth are allowed,
  so every lease of a UAV inside takes it one cell nearer the outside, by a shortest way; a UAV
  whose every way out is taken hovers (the shield's last resort). A cell from which there is no
  way out at all has depth ``NO_WAY_OUT``: its UAV holds there.
* **No destination inside it** (the service refuses one with 409, naming the constraint).
* **The policy sees it as a building.** Moves into it are masked in the observation as moves into
  a building are, and its bounding box adds to the building potential differences
  (``potential_differences``) as a building's cuboid would.

The polygon of a WGS84 constraint is turned into ENU metres by the caller; here a volume is an
ENU box or an ENU polygon (x, y) with a z band, and its cells are found conservatively: a cell
is closed if its column meets the polygon's area, not only if its centre lies inside.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..geometry import point_cuboid_distance
from ..grid import reset, scratch
from ..params import HOVER

if TYPE_CHECKING:
    from ..world import World

#: depth of a closed cell with no way out (buildings and the world's edge all round it)
NO_WAY_OUT = np.iinfo(np.int32).max


@dataclass(frozen=True)
class Volume:
    """An ENU volume: a polygon ``outline`` (V, 2) in x, y (metres), between ``z`` lower and upper."""

    outline: np.ndarray
    z: tuple[float, float]

    @classmethod
    def box(cls, mn: Sequence[float], mx: Sequence[float]) -> Volume:
        (x0, y0, z0), (x1, y1, z1) = mn, mx
        return cls(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64), (z0, z1))


def volume_cells(world: World, volume: Volume) -> np.ndarray:
    """(C, 3) indices of the world's cells that meet ``volume`` with positive volume."""
    p0, e = world.p_min, world.cell
    eps = 1e-9
    k0 = max(int(np.floor((volume.z[0] - p0[2]) / e + eps)), 0)
    k1 = min(int(np.ceil((volume.z[1] - p0[2]) / e - eps)), int(world.shape[2]))
    if k1 <= k0:
        return np.zeros((0, 3), dtype=np.int64)
    columns = _polygon_columns(volume.outline, p0[:2], e, world.shape[:2])
    if len(columns) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    ks = np.arange(k0, k1)
    out = np.empty((len(columns) * len(ks), 3), dtype=np.int64)
    out[:, :2] = np.repeat(columns, len(ks), axis=0)
    out[:, 2] = np.tile(ks, len(columns))
    return out


def _polygon_columns(poly: np.ndarray, p0: np.ndarray, e: float, shape: Sequence[int]) -> np.ndarray:
    """(M, 2) indices of the columns (cells in x, y) whose open square meets the polygon's
    interior: its centre inside (even-odd rule), or an edge crossing it, or a vertex in it."""
    poly = np.asarray(poly, dtype=np.float64)
    lo = np.maximum(np.floor((poly.min(axis=0) - p0) / e).astype(int), 0)
    hi = np.minimum(np.ceil((poly.max(axis=0) - p0) / e).astype(int), np.asarray(shape))
    if np.any(hi <= lo):
        return np.zeros((0, 2), dtype=np.int64)
    ii, jj = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij")
    sx0, sy0 = p0[0] + ii * e, p0[1] + jj * e  # each square's lower corner
    cx, cy = sx0 + e / 2, sy0 + e / 2
    inside = np.zeros(ii.shape, dtype=bool)
    crossed = np.zeros(ii.shape, dtype=bool)
    a, b = poly, np.roll(poly, -1, axis=0)
    for (ax, ay), (bx, by) in zip(a, b, strict=True):
        # even-odd ray cast of each centre along +x
        straddle = (ay > cy) != (by > cy)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = ax + (cy - ay) * (bx - ax) / (by - ay)
        inside ^= straddle & (cx < x_at)
        crossed |= _segment_meets_squares(ax, ay, bx, by, sx0, sy0, e)
    hit = inside | crossed
    return np.stack([ii[hit], jj[hit]], axis=-1).astype(np.int64)


def _segment_meets_squares(ax, ay, bx, by, sx0, sy0, e) -> np.ndarray:
    """Whether segment a–b meets each open square [sx0, sx0+e) × [sy0, sy0+e) (separating axes:
    the two box axes and the segment's normal)."""
    tol = 1e-9 * e
    meets = (max(ax, bx) > sx0 + tol) & (min(ax, bx) < sx0 + e - tol)
    meets &= (max(ay, by) > sy0 + tol) & (min(ay, by) < sy0 + e - tol)
    nx, ny = ay - by, bx - ax  # the segment's normal
    corners = ((sx0, sy0), (sx0 + e, sy0), (sx0, sy0 + e), (sx0 + e, sy0 + e))
    d = [nx * (x - ax) + ny * (y - ay) for x, y in corners]
    lo = np.minimum(np.minimum(d[0], d[1]), np.minimum(d[2], d[3]))
    hi = np.maximum(np.maximum(d[0], d[1]), np.maximum(d[2], d[3]))
    scale = tol * (abs(nx) + abs(ny))
    return meets & (((lo < -scale) & (hi > scale)) | ((nx == 0) & (ny == 0)))


class Closures:
    """The closed cells of the active constraints of one world, and their depth (see the module).

    ``update(volumes)`` sets the active constraints (id → Volume); ``keys`` are then the closed
    cells' padded-grid keys and ``depth`` the per-cell distance out (0: open)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.ids: tuple[str, ...] = ()
        self.keys = np.zeros(0, dtype=np.int64)
        #: (C, 2, 3) each active constraint's bounding box [min, max], metres
        self.boxes = np.zeros((0, 2, 3))
        dense = not world.chunked  # (a large world's grids hold the closed cells only)
        self.depth = scratch(world.npad, 0, np.int32, dense)
        self._closed = scratch(world.npad, False, bool, dense)

    def update(self, volumes: dict[str, Volume], cells: dict[str, np.ndarray] | None = None) -> None:
        """``cells``: each volume's cell keys when the caller has them already (else found here)."""
        w = self.world
        reset(self._closed, [self.keys], False)
        reset(self.depth, [self.keys], 0)
        found = cells if cells is not None else {c: w.key(volume_cells(w, v)) for c, v in volumes.items()}
        parts = [k for _, k in sorted(found.items()) if len(k)]
        keys = np.unique(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)
        keys = keys[~w.blocked[keys]]  # (a building's cells are closed already)
        self.keys, self.ids = keys, tuple(sorted(volumes))
        self.boxes = np.array(
            [
                [[*v.outline.min(axis=0), v.z[0]], [*v.outline.max(axis=0), v.z[1]]]
                for _, v in sorted(volumes.items())
            ]
        ).reshape(-1, 2, 3)
        self._closed[keys] = True
        self.depth[keys] = _depth_out(w, self._closed, keys)

    def closed(self, keys: np.ndarray) -> np.ndarray:
        return self._closed[keys]

    @property
    def closed_grid(self):
        """(npad,) whether each cell is closed, indexed by keys (read only)."""
        return self._closed

    def potential_differences(self, keys: np.ndarray, radius: float) -> np.ndarray:
        """(M,) keys → (M, 6): the active constraints' share of the observation's building
        potential differences φ(p + e_k) − φ(p) (SPEC.md's extension), each constraint counted like
        a building: its bounding box, ``1/(1 + d) − 1/(1 + R)`` within ``radius`` R of a cell centre,
        0 for a move out of the world."""
        w = self.world
        if not len(self.boxes):
            return np.zeros((len(keys), 6))
        centres = w.cell_centre(w.key_to_index(keys[:, None] + w.action_offsets))  # (M, 7, 3)
        d = point_cuboid_distance(centres[:, :, None, :], self.boxes[:, 0], self.boxes[:, 1])  # (M, 7, C)
        phi = np.maximum(1.0 / (1.0 + d) - 1.0 / (1.0 + radius), 0.0).sum(axis=-1)
        diff = phi[:, 1:] - phi[:, :1]
        return np.where(w.outside[keys[:, None] + w.action_offsets[1:]], 0.0, diff)

    def outward(self, keys: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """(M, 7) for UAVs in cells ``keys`` (M,): True where the move leads to a cell of smaller
        depth (for a UAV in an open cell: every move). Hover is always allowed."""
        here = self.depth[keys][:, None]
        ok = (here == 0) | (self.depth[keys[:, None] + offsets] < here)
        ok[:, HOVER] = True
        return ok


def _depth_out(world: World, closed, keys: np.ndarray) -> np.ndarray:
    """Breadth-first distance of each closed cell ``keys`` (sorted, distinct) to the nearest open
    free cell, moving through free cells (``NO_WAY_OUT`` where there is none); the search keeps to
    the closed cells, found among ``keys`` by bisection, so it costs nothing per cell of the world."""
    depth = np.full(len(keys), NO_WAY_OUT, dtype=np.int32)
    if not len(keys):
        return depth
    offsets = world.action_offsets[1:]
    nbrs = keys[:, None] + offsets
    free_open = ~world.blocked[nbrs] & ~closed[nbrs]
    frontier = np.flatnonzero(np.any(free_open, axis=1))  # (positions in keys)
    d = 1
    todo = np.ones(len(keys), dtype=bool)
    while len(frontier):
        depth[frontier] = d
        todo[frontier] = False
        nxt = (keys[frontier, None] + offsets).ravel()
        at = np.minimum(np.searchsorted(keys, nxt), len(keys) - 1)
        at = at[keys[at] == nxt]
        frontier = np.unique(at[todo[at]])
        d += 1
    return depth
