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

import numpy as np

from .geometry import point_cuboid_distance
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
    to a ``#`` (``"way/7#0"``, ``"way/7#1"``) are parts of one building.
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
        self._derive_grids()

    # --- grids ------------------------------------------------------------------------------
    def _derive_grids(self) -> None:
        """Blocked cells, building hits at cell centres, destination-eligible cells, on a grid
        padded by ``pad`` cells of "outside" on every side so neighbour lookups need no bounds
        checks: the neighbour of key k along an axis is k ± stride.

        One pass per building over the slice of cells it can affect, so the cost is proportional
        to the buildings' (slightly enlarged) volume, not to cells × buildings.
        """
        p = self.params
        self.pad = pad = max(2, p.lookahead)
        self.padded_shape = self.shape + 2 * pad
        px, py, pz = self.padded_shape
        self.strides = np.array([py * pz, pz, 1], dtype=np.int64)
        self.npad = int(px * py * pz)
        #: key offset of each action's target cell
        self.action_offsets = ACTIONS @ self.strides
        inner = tuple(slice(pad, pad + n) for n in self.shape)
        outside = np.ones(self.padded_shape, dtype=bool)
        outside[inner] = False
        full = outside.copy()  # blocked: buildings and everything outside the world
        hits = np.zeros(self.padded_shape, dtype=np.int16)  # buildings within μ/2 of the centre
        potential = np.zeros(self.padded_shape)
        blocked, hits_in, potential_in = full[inner], hits[inner], potential[inner]  # views
        reach = max(p.mu / 2, p.destination_clearance)
        near = np.full(self.shape, np.inf, dtype=np.float32)  # centre → nearest building, if < reach
        eps = 1e-9
        # a building may be several cuboids (an imported L-shape, ids "way/7#0", "way/7#1"): its
        # distance is the nearest of them, and it counts once in the potential field and in A_{u,b}
        groups: dict[str, list[int]] = {}
        for i, name in enumerate(self.building_ids):
            groups.setdefault(name.split("#", 1)[0], []).append(i)
        for members in groups.values():
            for lo, hi in self.buildings[members]:
                # cells whose cube meets the building with positive volume
                i0 = np.clip(np.floor((lo - self.p_min) / self.cell + eps).astype(int), 0, self.shape)
                i1 = np.clip(np.ceil((hi - self.p_min) / self.cell - eps).astype(int), 0, self.shape)
                if np.all(i1 > i0):
                    blocked[i0[0] : i1[0], i0[1] : i1[1], i0[2] : i1[2]] = True
            box, d = self._near_group(members, p.apf_radius)
            if box is not None:
                potential_in[box] += np.maximum(1.0 / (1.0 + d) - 1.0 / (1.0 + p.apf_radius), 0.0)
            box, d = self._near_group(members, reach)
            if box is not None:
                near[box] = np.minimum(near[box], d)
                hits_in[box] += d <= p.mu / 2
        self.outside = outside.reshape(-1)
        #: a lease may not cover these cells (buildings and everything outside the world)
        self.blocked = full.reshape(-1)
        #: Σ_b A_{u,b} of Eq. 1 for a UAV at each cell centre
        self.centre_collisions = hits.reshape(-1)
        dest = np.zeros(self.padded_shape, dtype=bool)
        dest[inner] = (near >= p.destination_clearance) & ~blocked
        key_type = np.int32 if self.npad < 2**31 else np.int64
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

    def _near_group(self, members: list[int], reach: float):
        """Like ``_near`` for a building made of several cuboids: distance to the nearest one."""
        if len(members) == 1:
            lo, hi = self.buildings[members[0]]
            return self._near(lo, hi, reach)
        parts = [(self._near(lo, hi, reach), lo, hi) for lo, hi in self.buildings[members]]
        parts = [(box, d) for (box, d), _, _ in parts if box is not None]
        if not parts:
            return None, None
        j0 = np.min([[s.start for s in box] for box, _ in parts], axis=0)
        j1 = np.max([[s.stop for s in box] for box, _ in parts], axis=0)
        d_min = np.full(j1 - j0, np.inf)
        for box, d in parts:
            sub = tuple(slice(s.start - j0[a], s.stop - j0[a]) for a, s in enumerate(box))
            d_min[sub] = np.minimum(d_min[sub], d)
        return tuple(slice(j0[a], j1[a]) for a in range(3)), d_min

    def _near(self, lo: np.ndarray, hi: np.ndarray, reach: float):
        """The grid slice of cell centres within ``reach`` of a building, and their distances."""
        box, gap2 = [], []
        for a in range(3):  # (plain floats: this runs for every cuboid of a map)
            p0, e, n = float(self.p_min[a]), self.cell, int(self.shape[a])
            j0 = min(max(math.floor((float(lo[a]) - reach - p0) / e - 0.5), 0), n)
            j1 = min(max(math.ceil((float(hi[a]) + reach - p0) / e + 0.5), 0), n)
            if j1 <= j0:
                return None, None
            # the distance to a box is separable: per-axis gaps, then one broadcast sum
            c = p0 + (np.arange(j0, j1) + 0.5) * e
            gap2.append(np.maximum(np.maximum(lo[a] - c, c - hi[a]), 0.0) ** 2)
            box.append(slice(j0, j1))
        d = np.sqrt(gap2[0][:, None, None] + gap2[1][None, :, None] + gap2[2][None, None, :])
        return tuple(box), d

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
        return self.key_to_index(rng.choice(pool, size=n, replace=False))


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
        #: scratch occupancy grid (slot within its env per batch key, int16 max where empty)
        self.occupancy = np.full(E * self.npad, _EMPTY, dtype=np.int16)
        #: scratch flags of cells claimed in the shield's current round, reset after each use
        self.claimed = np.zeros(E * self.npad, dtype=bool)
        #: scratch count of leases covering each cell, reset after each use
        self.cover = np.zeros(E * self.npad, dtype=np.int32)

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
            np.minimum.at(self.occupancy, own.reshape(-1), (np.arange(E * N) % N).astype(np.int16))
            found = self.occupancy[query].astype(np.int64)
        finally:
            self.occupancy[own] = empty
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
