"""The static airspace: world box, cell grid, buildings, and batches of worlds for vectorised use.

Cells are the discrete space model of SPEC.md: a world box ``[p_min, p_max]`` is cut into cubes of
edge ``cell``; cell ``k`` along an axis has its centre at ``p_min + (k + 1/2)·cell``, so every lease
(a union of whole cells) lies inside the box. Cells are addressed by a flat key into a grid padded
with a few cells of "outside" on every side; a batch of E worlds adds ``env·npad`` so keys are
unique across envs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .geometry import point_cuboid_distance
from .grid import (
    BYTES_SHIFT,
    DENSE_LIMIT,
    BitGrid,
    CountGrid,
    KeySet,
    SegmentBuilder,
    SegmentGrid,
    cache_key,
    load_cached,
    minimum_at,
    reset,
    scratch,
    store_cached,
)
from .params import ACTIONS, DEFAULT_PARAMS, Params


@dataclass(frozen=True)
class GeoOrigin:
    """WGS84 position of the local ENU origin (degrees, metres above the ellipsoid)."""

    lat: float
    lon: float
    alt: float = 0.0


class World:
    """One static airspace: bounds, cell size, buildings and the grids derived from them.

    buildings: (B, 2, 3) array of ``[min, max]`` corners, ENU metres. Cuboids whose ids agree up
    to a ``#`` (``"way/7#0"``, ``"way/7#1"``) are parts of one building. chunked: keep the grids
    in ``airspace.grid``'s sparse forms (default: for worlds of more than ``DENSE_LIMIT`` cells).
    """

    def __init__(
        self,
        p_min: Sequence[float],
        p_max: Sequence[float],
        cell: float = 1.0,
        buildings: np.ndarray | Sequence | None = None,
        origin: GeoOrigin | None = None,
        building_ids: Sequence[str] | None = None,
        params: Params = DEFAULT_PARAMS,
        chunked: bool | None = None,
    ):
        self.p_min = np.asarray(p_min, dtype=np.float64).reshape(3)
        self.p_max = np.asarray(p_max, dtype=np.float64).reshape(3)
        self.cell = float(cell)
        if not np.all(np.isfinite(self.p_min)) or not np.all(np.isfinite(self.p_max)):
            raise ValueError("world bounds must be finite")
        if self.cell <= 0 or not np.isfinite(self.cell):
            raise ValueError(f"cell size must be positive, got {cell}")
        extent = (self.p_max - self.p_min) / self.cell
        shape = np.rint(extent).astype(np.int64)
        if np.any(shape < 1) or np.any(np.abs(extent - shape) > 1e-9 * np.maximum(shape, 1)):
            raise ValueError(
                f"world extent {self.p_max - self.p_min} must be a positive whole number of cells "
                f"of {self.cell} m"
            )
        self.shape = shape
        self.ncells = int(np.prod(shape))
        b = np.zeros((0, 2, 3)) if buildings is None else np.asarray(buildings, dtype=np.float64)
        if b.size == 0:
            b = np.zeros((0, 2, 3))
        if b.ndim != 3 or b.shape[1:] != (2, 3):
            raise ValueError(f"buildings must have shape (B, 2, 3), got {b.shape}")
        if not np.all(np.isfinite(b)) or np.any(b[:, 1] <= b[:, 0]):
            raise ValueError("every building needs finite corners with max > min on each axis")
        self.buildings = b
        self.building_ids = (
            list(building_ids) if building_ids is not None else [f"b{i}" for i in range(len(b))]
        )
        if len(self.building_ids) != len(b):
            raise ValueError("building_ids must name every building")
        self.origin = origin
        self.params = params
        self._derive_grids(chunked)

    # --- grids ------------------------------------------------------------------------------
    def _derive_grids(self, chunked: bool | None) -> None:
        """Blocked cells, building hits at cell centres, destination-eligible cells, on a grid
        padded by ``pad`` cells of "outside" on every side so neighbour lookups need no bounds
        checks: the neighbour of key k along an axis is k ± stride.

        Small worlds keep dense arrays; large ones (``chunked``, by default above
        ``grid.DENSE_LIMIT`` cells) are derived in slabs of x and keep only what the slabs hold
        (``airspace.grid``), so memory follows the buildings, not the volume. Both are made by
        the same per-cell arithmetic in the same order, so they agree bit for bit.
        """
        p = self.params
        self.pad = pad = max(2, p.lookahead)
        self.padded_shape = self.shape + 2 * pad
        px, py, pz = self.padded_shape
        self.strides = np.array([py * pz, pz, 1], dtype=np.int64)
        self.npad = int(px * py * pz)
        #: key offset of each action's target cell
        self.action_offsets = ACTIONS @ self.strides
        self.chunked = self.npad > DENSE_LIMIT if chunked is None else bool(chunked)
        self._groups = self._building_groups()
        key_type = np.int32 if self.npad < 2**31 else np.int64
        if self.chunked:
            self._derive_chunked(key_type)
            return
        outside, full, hits, potential, dest = self._slab(0, int(px))
        self.outside = outside.reshape(-1)
        #: a lease may not cover these cells (buildings and everything outside the world)
        self.blocked = full.reshape(-1)
        #: Σ_b A_{u,b} of Eq. 1 for a UAV at each cell centre
        self.centre_collisions = hits.reshape(-1)
        self.free_keys = np.flatnonzero(~self.blocked).astype(key_type)
        self.destination_keys = np.flatnonzero(dest).astype(key_type)
        #: building potential field at each cell centre (see ``apf_radius`` in Params)
        self.potential = potential.reshape(-1)
        self.potential32 = self.potential.astype(np.float32)  # what observations are made of
        self.move_mask = self.move_potential = None
        if self.npad <= PRECOMPUTED_MOVES_LIMIT:
            # per cell, what observations ask of its 7 action targets, as one row each: one
            # cache-friendly gather per UAV instead of seven scattered ones (same float32 values)
            # (the target key of action a at key k is k + offset, clamped to the grid: each
            # column is the grid shifted by the offset, edges repeated; no (npad, 7) gather)
            self.move_mask = np.empty((self.npad, 7), dtype=bool)
            self.move_potential = np.empty((self.npad, 6), dtype=np.float32)
            self.move_mask[:, 0] = True
            free = ~self.blocked
            for a in range(1, 7):
                off = int(self.action_offsets[a])
                _shifted(free, off, self.move_mask[:, a])
                pot = _shifted(self.potential32, off)
                pot -= self.potential32
                pot[_shifted(self.outside, off)] = 0.0
                self.move_potential[:, a - 1] = pot

    def _derive_chunked(self, key_type) -> None:
        """The grids of a large world, the same as the dense ones and read by the same keys;
        ``potential`` is the float32 field (the float64 one is not kept). Derived once per map
        and kept in ``grid.cache_dir()`` (keyed by the map, the parameters and this code), so a
        later load maps them instead of deriving them again."""
        key = self._cache_key()
        arrays = load_cached(key)
        if arrays is None:
            arrays = self._chunked_arrays()
            store_cached(key, arrays)
        a = {name: np.asarray(v) for name, v in arrays.items()}
        n, pz = self.npad, int(self.padded_shape[2])

        def bits(name: str) -> BitGrid:
            return BitGrid(n, SegmentGrid(-(-n // 8), a[f"{name}_table"], a[name], BYTES_SHIFT))

        self.outside, self.blocked = bits("outside"), bits("blocked")
        layers = sorted(name for name in a if name.startswith("hits") and f"{name}_table" in a)
        self.centre_collisions = CountGrid(n, [bits(name) for name in layers], np.int16)
        self.potential32 = self.potential = SegmentGrid(
            n, a["potential_table"], a["potential"], POTENTIAL_SHIFT
        )
        self.free_keys = KeySet(self.blocked, pz, a["free_start"], key_type, invert=True)
        self.destination_keys = KeySet(bits("destination"), pz, a["destination_start"], key_type)
        self.move_mask = self.move_potential = None

    def _chunked_arrays(self) -> dict[str, np.ndarray]:
        """Derive a large world's grids slab by slab (x planes, a multiple of 16 so that every
        slab starts a whole byte of bits and a whole segment; each slab packed into the grids at
        once and let go), as the arrays ``_derive_chunked`` reads."""
        px, py, pz = (int(n) for n in self.padded_shape)
        width = max(SLAB_CELLS // (py * pz) // 16, 1) * 16
        nbytes = -(-self.npad // 8)
        out = {name: np.zeros(nbytes, dtype=np.uint8) for name in ("outside", "blocked", "destination")}
        potential = SegmentBuilder(self.npad, np.float32, POTENTIAL_SHIFT)
        free_n, dest_n = [], []
        for x0 in range(0, px, width):
            o, b, h, pot, d = self._slab(x0, min(x0 + width, px))
            start = x0 * py * pz // 8
            layers = [(f"hits{j:02d}", h > j) for j in range(int(h.max(initial=0)))]  # j: > j buildings
            for name, grid in [("outside", o), ("blocked", b), ("destination", d), *layers]:
                bits = out.setdefault(name, np.zeros(nbytes, dtype=np.uint8))
                packed = BitGrid.pack(grid)
                bits[start : start + len(packed)] = packed
            potential.add(x0 * py * pz, pot.astype(np.float32))
            free_n.append(np.count_nonzero(~b, axis=2).reshape(-1))
            dest_n.append(np.count_nonzero(d, axis=2).reshape(-1))
        for name in list(out):
            grid = BitGrid.compact(out[name])
            out[f"{name}_table"], out[name] = grid.table, grid.data
        pot = potential.done()
        out["potential_table"], out["potential"] = pot.table, pot.data
        out["free_start"] = KeySet.starts(np.concatenate(free_n))
        out["destination_start"] = KeySet.starts(np.concatenate(dest_n))
        return out

    def _cache_key(self) -> str:
        """What the grids are a function of: the map, the parameters, and the code deriving them."""
        code = [Path(__file__).read_bytes(), Path(__file__).with_name("grid.py").read_bytes()]
        ids = "\0".join(self.building_ids).encode()
        world = [self.p_min.tobytes(), self.p_max.tobytes(), np.float64(self.cell).tobytes()]
        return cache_key(*code, *world, self.buildings.tobytes(), ids, repr(self.params).encode())

    def _building_groups(self) -> list[tuple[np.ndarray, list[np.ndarray], int, int]]:
        """Buildings as groups of cuboids (and the same cuboids by floor and roof), with the
        range of x cells each can affect: a building may be several cuboids (an imported
        L-shape, ids "way/7#0", "way/7#1"); its distance is the nearest of them, and it counts
        once in the potential field and in A_{u,b}."""
        groups: dict[str, list[int]] = {}
        for i, name in enumerate(self.building_ids):
            groups.setdefault(name.split("#", 1)[0], []).append(i)
        p0, e, reach = float(self.p_min[0]), self.cell, self._reach()
        out = []
        for members in map(np.array, groups.values()):
            parts = [members]
            if len(members) > 1:
                _, which = np.unique(self.buildings[members, :, 2], axis=0, return_inverse=True)
                parts = [members[which.reshape(-1) == k] for k in range(which.max() + 1)]
            lo, hi = self.buildings[members, 0, 0].min(), self.buildings[members, 1, 0].max()
            x = math.floor((lo - reach - p0) / e - 1), math.ceil((hi + reach - p0) / e + 1)
            out.append((members, parts, *x))
        return out

    def _reach(self) -> float:
        """How far from a building its cells are derived: the potential field's radius, μ/2 of
        A_{u,b} and the destinations' clearance."""
        p = self.params
        return max(p.mu / 2, p.destination_clearance, p.apf_radius)

    def _near_boxes(self, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """(B, 3) first and (B, 3) end inner cell indices of the box of cell centres within
        ``reach`` of each building (per axis, clipped to the world; it holds every such centre,
        and the centres beyond it are further than reach + cell)."""
        b = self.buildings
        j0 = np.floor((b[:, 0] - reach - self.p_min) / self.cell - 0.5)
        j1 = np.ceil((b[:, 1] + reach - self.p_min) / self.cell + 0.5)
        return np.clip(j0, 0, self.shape).astype(np.int64), np.clip(j1, 0, self.shape).astype(np.int64)

    def _slab(self, x0: int, x1: int):
        """Dense grids of padded x planes [x0, x1): outside, blocked, building hits, potential
        (float64) and destination-eligible cells, each (x1 − x0, py, pz).

        One pass per building over the box of cells it can affect, so the cost is proportional
        to the buildings' (enlarged) volume, not to cells × buildings.
        """
        p, pad = self.params, self.pad
        shape = (x1 - x0, *self.padded_shape[1:])
        outside = np.ones(shape, dtype=bool)
        hits = np.zeros(shape, dtype=np.int16)  # buildings within μ/2 of the centre
        potential = np.zeros(shape)
        dest = np.zeros(shape, dtype=bool)
        xs = (max(x0 - pad, 0), min(x1 - pad, int(self.shape[0])))  # inner x cells of the slab
        if xs[1] <= xs[0]:
            return outside, outside.copy(), hits, potential, dest
        inner = (slice(xs[0] + pad - x0, xs[1] + pad - x0), *(slice(pad, pad + n) for n in self.shape[1:]))
        outside[inner] = False
        full = outside.copy()  # blocked: buildings and everything outside the world
        blocked, hits_in, potential_in = full[inner], hits[inner], potential[inner]  # views
        near = np.full(blocked.shape, np.inf, dtype=np.float32)  # centre → nearest building, if < reach
        # the slab's inner cells (its views count x from xs[0])
        first, end = np.array([xs[0], 0, 0]), np.array([xs[1], *self.shape[1:]])
        eps = 1e-9  # cells whose cube meets a building with positive volume
        i0 = (
            np.clip(np.floor((self.buildings[:, 0] - self.p_min) / self.cell + eps), first, end) - first
        ).astype(int)
        i1 = (
            np.clip(np.ceil((self.buildings[:, 1] - self.p_min) / self.cell - eps), first, end) - first
        ).astype(int)
        some = np.all(i1 > i0, axis=1)
        for a, b in zip(i0[some].tolist(), i1[some].tolist(), strict=True):
            blocked[a[0] : b[0], a[1] : b[1], a[2] : b[2]] = True
        far = [np.clip(j, first, end) for j in self._near_boxes(self._reach())]
        close = [np.clip(j, first, end) for j in self._near_boxes(max(p.mu / 2, p.destination_clearance))]
        reached, touched = (np.all(j1 > j0, axis=1) for j0, j1 in (far, close))  # (B,) in the slab
        floor = 1.0 / (1.0 + p.apf_radius)
        for members, parts, g0, g1 in self._groups:
            if g1 <= xs[0] or g0 >= xs[1] or not reached[members].any():
                continue
            u0, d, (za, zb) = self._group_distance([m[reached[m]] for m in parts], *far)
            size = (*d.shape[:2], d.shape[2] + zb - za - 1)
            box = tuple(slice(u - f, u - f + n) for u, f, n in zip(u0, first, size, strict=True))
            # (cells beyond a cuboid's close box are further than reach + cell from it: what
            # they read of d, the nearest of the group, passes neither test below)
            some = members[touched[members]]
            if len(some):
                v0, v1 = close[0][some].min(axis=0) - u0, close[1][some].max(axis=0) - u0
                here = tuple(
                    slice(v + u - f, w + u - f) for v, w, u, f in zip(v0, v1, u0, first, strict=True)
                )
                z = np.arange(v0[2], v1[2])
                dd = d[v0[0] : v1[0], v0[1] : v1[1], np.where(z < za, z, za + np.maximum(z - zb + 1, 0))]
                view = near[here]
                np.minimum(view, dd, out=view)
                hits_in[here] += dd <= p.mu / 2
            # the potential 1/(1 + d) − 1/(1 + R), 0 beyond R, in place of d
            d += 1.0
            np.divide(1.0, d, out=d)
            d -= floor
            np.maximum(d, 0.0, out=d)
            pot = potential_in[box]
            pot[:, :, :za] += d[:, :, :za]
            pot[:, :, za:zb] += d[:, :, za, None]
            pot[:, :, zb:] += d[:, :, za + 1 :]
        dest[inner] = (near >= p.destination_clearance) & ~blocked
        return outside, full, hits, potential, dest

    def _group_distance(self, parts: list[np.ndarray], j0: np.ndarray, j1: np.ndarray):
        """The first cell (3,) of the box of cells within reach of a building, the distance from
        each cell centre of the box to the nearest of its cuboids (inf where none is within
        reach), and (za, zb): the z planes [za, zb) of the box, where every cuboid is as far as
        it is along x and y (between floor and roof), are one plane za of the distances
        (X, Y, Z − (zb − za) + 1). parts: the building's cuboids (some) by floor and roof; j0,
        j1: (B, 3) every cuboid's box of cells within reach.

        The distance to a cuboid is separable: per-axis gaps, squared and summed. Cuboids with
        the same floor and roof have the same gaps along z, so they share one sum over x and y,
        the least of theirs (sqrt and rounded addition keep the order).
        """
        parts = [m for m in parts if len(m)]
        members = np.concatenate(parts)
        u0, u1 = j0[members].min(axis=0), j1[members].max(axis=0)
        k = [np.arange(u, v) for u, v in zip(u0, u1, strict=True)]
        c = [self.p_min[a] + (k[a] + 0.5) * self.cell for a in range(3)]
        sums = []  # per part: (X, Y) gaps² along x and y, the least of its cuboids; (Z,) along z
        for m in parts:
            lo, hi = self.buildings[m, 0], self.buildings[m, 1]
            gap2 = []
            for a in range(3):
                g = np.maximum(np.maximum(lo[:, a, None] - c[a], c[a] - hi[:, a, None]), 0.0) ** 2
                g[(k[a] < j0[m, a, None]) | (k[a] >= j1[m, a, None])] = np.inf  # (m, n): beyond its box
                gap2.append(g)
            gx, gy, gz = gap2
            xy = (
                gx[0, :, None] + gy[0, None, :]
                if len(m) == 1
                else np.min(gx[:, :, None] + gy[:, None, :], axis=0)
            )
            sums.append((xy, gz[0]))  # (gz: the same for all of m)
        flat = np.flatnonzero(np.all([gz == 0 for _, gz in sums], axis=0))  # (a run of planes)
        za, zb = (int(flat[0]), int(flat[-1]) + 1) if len(flat) else (0, 1)
        d = None
        for xy, gz in sums:
            s = xy[:, :, None] + np.concatenate([gz[: za + 1], gz[zb:]])
            d = s if d is None else np.minimum(d, s, out=d)
        return u0, np.sqrt(d, out=d), (za, zb)

    # --- cells ------------------------------------------------------------------------------
    def cell_index(self, positions: np.ndarray) -> np.ndarray:
        """(..., 3) positions → (..., 3) integer cell indices (may lie outside the grid)."""
        return np.floor((np.asarray(positions) - self.p_min) / self.cell).astype(np.int64)

    def cell_centre(self, index: np.ndarray) -> np.ndarray:
        """(..., 3) cell indices → (..., 3) centres in metres."""
        return self.p_min + (np.asarray(index) + 0.5) * self.cell

    def in_grid(self, index: np.ndarray) -> np.ndarray:
        """(..., 3) cell indices → (...) whether they lie inside the world."""
        return np.all((index >= 0) & (index < self.shape), axis=-1)

    def key(self, index: np.ndarray) -> np.ndarray:
        """(..., 3) cell indices → (...) flat keys of the padded grid.

        Indices further than ``pad`` cells outside the world are clamped to the padding (still
        outside, so never leased).
        """
        index = np.clip(np.asarray(index), -self.pad, self.shape + self.pad - 1) + self.pad
        return index @ self.strides

    def key_to_index(self, key: np.ndarray) -> np.ndarray:
        """(...) flat keys → (..., 3) cell indices."""
        key = np.asarray(key)
        s0, s1, _ = self.strides
        return np.stack([key // s0, (key // s1) % self.padded_shape[1], key % s1], axis=-1) - self.pad

    def building_distance(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) points → (...) distance to the nearest building (inf if there is none)."""
        if len(self.buildings) == 0:
            return np.full(np.shape(points)[:-1], np.inf)
        d = point_cuboid_distance(
            np.asarray(points)[..., None, :], self.buildings[:, 0], self.buildings[:, 1]
        )
        return d.min(axis=-1)

    def sample_cells(self, rng: np.random.Generator, n: int, *, destinations: bool = True) -> np.ndarray:
        """n distinct cell indices (n, 3), uniform over destination-eligible (or merely free) cells."""
        pool = self.destination_keys if destinations else self.free_keys
        if n > len(pool):
            raise ValueError(f"cannot place {n} UAVs: the world has only {len(pool)} eligible cells")
        # (the same draws as ``rng.choice(pool, ...)``, which would list a ``KeySet`` first)
        return self.key_to_index(pool[rng.choice(len(pool), size=n, replace=False)])


def _shifted(a: np.ndarray, off: int, out: np.ndarray | None = None) -> np.ndarray:
    """``a[clip(k + off, 0, len(a) - 1)]`` for every k, by slicing (1-D ``a``)."""
    n = len(a)
    out = np.empty_like(a) if out is None else out
    if off >= 0:
        out[: n - off] = a[off:]
        out[n - off :] = a[-1]
    else:
        out[-off:] = a[: n + off]
        out[:-off] = a[0]
    return out


_EMPTY = np.iinfo(np.int16).max  # an empty cell of the occupancy scratch grid
#: Worlds with at most this many (padded) cells keep per-cell rows of move features.
PRECOMPUTED_MOVES_LIMIT = 1_000_000
#: Cells per slab when a chunked world's grids are derived (a dense float64 slab: 16 MB).
SLAB_CELLS = 2_000_000
#: A chunked world's potential is stored in segments of 2**POTENTIAL_SHIFT keys (8: smaller
#: than bits' 16, as its non-zero cells are many and each costs 4 bytes).
POTENTIAL_SHIFT = 3


class WorldBatch:
    """E worlds with identical bounds and cell size, stacked for batch-first computation.

    Batch keys are ``env · npad + key``, unique across envs (occupancy, claims). Static grids are
    stored once per distinct world and read through ``static(keys)``.
    """

    def __init__(self, worlds: Sequence[World]):
        self.worlds = list(worlds)
        w0 = self.worlds[0]
        for w in self.worlds[1:]:
            if not (
                np.array_equal(w.p_min, w0.p_min)
                and np.array_equal(w.p_max, w0.p_max)
                and w.cell == w0.cell
                and w.pad == w0.pad
            ):
                raise ValueError("all worlds in a batch need the same bounds and cell size")
        self.p_min, self.p_max, self.cell, self.shape = w0.p_min, w0.p_max, w0.cell, w0.shape
        self.npad, self.strides, self.action_offsets = w0.npad, w0.strides, w0.action_offsets
        self.params = w0.params
        self.num_envs = E = len(self.worlds)
        self.env_offset = np.arange(E, dtype=np.int64) * self.npad
        # static grids are stored once per distinct layout (envs often share one), so lookups stay
        # in cache; ``static(keys)`` maps batch keys to keys of these arrays
        layouts: dict[int, int] = {}
        for w in self.worlds:
            layouts.setdefault(id(w), len(layouts))
        distinct = list({id(w): w for w in self.worlds}.values())
        layout = np.array([layouts[id(w)] for w in self.worlds], dtype=np.int64)
        self.static_shift = layout * self.npad - self.env_offset
        self.chunked = w0.chunked
        if self.chunked:
            self._static_chunked(distinct)
        else:
            self._static_dense(distinct)
        #: scratch occupancy grid (slot within its env per batch key, int16 max where empty)
        self.occupancy = scratch(E * self.npad, _EMPTY, np.int16, dense=not self.chunked)
        #: scratch flags of cells claimed in the shield's current round, reset after each use
        self.claimed = scratch(E * self.npad, False, bool, dense=not self.chunked)
        #: scratch count of leases covering each cell, reset after each use
        self.cover = scratch(E * self.npad, 0, np.int32, dense=not self.chunked)

    def _static_dense(self, distinct: list[World]) -> None:
        self.blocked = np.concatenate([w.blocked for w in distinct])
        self.outside = np.concatenate([w.outside for w in distinct])
        self.centre_collisions = np.concatenate([w.centre_collisions for w in distinct])
        self.potential = np.concatenate([w.potential32 for w in distinct])
        rows = all(w.move_mask is not None for w in distinct)
        self.move_mask = np.concatenate([w.move_mask for w in distinct]) if rows else None
        self.move_potential = np.concatenate([w.move_potential for w in distinct]) if rows else None
        counts = np.array([len(w.destination_keys) for w in self.worlds])
        self._dest_count = counts
        self._dest_offset = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self._dest_keys = np.concatenate([w.destination_keys for w in self.worlds])

    def _static_chunked(self, distinct: list[World]) -> None:
        """A batch of one large world (the service's): its chunked grids, read directly."""
        if len(distinct) > 1 or not all(w.chunked for w in self.worlds):
            raise ValueError("a batch of chunked worlds holds copies of one world")
        (w,) = distinct
        self.blocked, self.outside = w.blocked, w.outside
        self.centre_collisions, self.potential = w.centre_collisions, w.potential32
        self.move_mask = self.move_potential = None
        self._dest_count = np.full(self.num_envs, len(w.destination_keys))
        self._dest_offset = np.zeros(self.num_envs, dtype=np.int64)
        self._dest_keys = w.destination_keys

    @classmethod
    def of(cls, world: World, copies: int = 1) -> WorldBatch:
        return cls([world] * copies)

    def keys(self, index: np.ndarray) -> np.ndarray:
        """(E, ..., 3) cell indices → (E, ...) batch keys."""
        local = self.worlds[0].key(index)
        return local + self.env_offset.reshape((-1,) + (1,) * (local.ndim - 1))

    def static(self, keys: np.ndarray) -> np.ndarray:
        """(E, ...) batch keys → keys into the static grids (blocked, outside, potential, ...)."""
        return keys + self.static_shift.reshape((-1,) + (1,) * (keys.ndim - 1))

    def in_grid(self, index: np.ndarray) -> np.ndarray:
        return np.all((index >= 0) & (index < self.shape), axis=-1)

    def cell_index(self, positions: np.ndarray) -> np.ndarray:
        return np.floor((positions - self.p_min) / self.cell).astype(np.int64)

    def cell_centre(self, index: np.ndarray) -> np.ndarray:
        return self.p_min + (index + 0.5) * self.cell

    def key_centre(self, keys: np.ndarray) -> np.ndarray:
        """Batch keys → cell centres (..., 3)."""
        return self.cell_centre(self.worlds[0].key_to_index(keys % self.npad))

    def occupants(self, own: np.ndarray, query: np.ndarray) -> np.ndarray:
        """Slot (env·N + n) of the UAV whose own cell is each query key, −1 if none.

        own: (E, N) batch key of each UAV's cell; query: (E, ...) batch keys of the same envs.
        Where two UAVs share a cell the lower slot is reported. Uses a scratch grid, left clean.
        """
        E, N = own.shape
        if N >= 2**15:  # local slots do not fit the compact scratch grid
            flat_own = own.reshape(-1)
            found = np.full(query.shape, -1, dtype=np.int64)
            order = np.argsort(flat_own, kind="stable")
            pos = np.minimum(np.searchsorted(flat_own[order], query), len(order) - 1)
            return np.where(flat_own[order][pos] == query, order[pos], found)
        empty = _EMPTY
        try:
            # ufunc.at is unbuffered: where UAVs share a cell, the lowest slot stays, whatever
            # order numpy writes in
            minimum_at(self.occupancy, own.reshape(-1), (np.arange(E * N) % N).astype(np.int16))
            found = self.occupancy[query].astype(np.int64)
        finally:
            reset(self.occupancy, [own], empty)
        env = (np.arange(E) * N).reshape((-1,) + (1,) * (query.ndim - 1))
        return np.where(found < empty, found + env, -1)

    def sample_destinations(self, rng: np.random.Generator, env: np.ndarray) -> np.ndarray:
        """One destination cell index (K, 3) per entry of env (K,), uniform over eligible cells."""
        if np.any(self._dest_count[env] == 0):
            raise ValueError("a world has no cell eligible as a destination")
        pick = self._dest_offset[env] + np.floor(rng.random(len(env)) * self._dest_count[env]).astype(
            np.int64
        )
        return self.worlds[0].key_to_index(self._dest_keys[pick])
