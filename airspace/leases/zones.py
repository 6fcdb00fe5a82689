"""Zones: the map cut into square tiles that different service instances tick, and the rule that
keeps leases on the two sides of a boundary disjoint without asking anyone during the tick.

Each zone is ticked by one owner at a time. A UAV belongs to the zone of the cell it will be in
when the next tick decides: the far cell of its newest lease. Every tick each owner publishes
the leases near its zones' edges (a ``ZoneSnapshot``), and before it decides tick ``t`` it reads
its neighbours' snapshots of tick ``t − 1``. From those leases, and only from them, every owner
computes the same *permission* for each cell along a boundary: the one zone whose UAVs may take
that cell in tick ``t`` (``Frontier.contested``). So two owners never give one cell away in the
same tick, and a UAV crosses a boundary with no hover step whenever no other zone's UAV is next
to the cell it enters. The rule in words is in ``docs/protocol.md`` ("Zones").
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..world import World

#: ``Reservations`` holder of the boundary cells another zone may take in this tick: no UAV of
#: this owner may enter one (a UAV already inside is not in conflict for it: the cell is no one's
#: lease).
CONTESTED = -4

#: smallest zone edge in cells: a lease near one edge of a zone never reaches the ring of the
#: zone beyond the next, so each owner needs only its zones' eight neighbours' snapshots
MIN_ZONE_CELLS = 4

#: leases a snapshot carries: those within this many columns (Chebyshev) of another zone
PUBLISH_REACH = 2


class Tiling:
    """The map's columns cut into square zones of ``size`` metres (whole cells), every height
    included. Zone ``z`` is tile column ``z // ny``, row ``z % ny``; its name is ``"i.j"``. The
    last tiles along an axis may be narrower."""

    def __init__(self, world: World, size: float):
        cells = size / world.cell
        self.size = int(round(cells))
        if abs(cells - self.size) > 1e-9 or self.size < MIN_ZONE_CELLS:
            raise ValueError(
                f"a zone's edge must be a whole number of cells, at least {MIN_ZONE_CELLS} "
                f"({MIN_ZONE_CELLS * world.cell:g} m): got {size:g} m with {world.cell:g} m cells"
            )
        self.world = world
        self.metres = self.size * world.cell
        self.nx = math.ceil(int(world.shape[0]) / self.size)
        self.ny = math.ceil(int(world.shape[1]) / self.size)
        self.count = self.nx * self.ny
        i = np.arange(int(world.shape[0])) // self.size
        j = np.arange(int(world.shape[1])) // self.size
        #: (X, Y) zone of every column of cells
        self.column_zone = (i[:, None] * self.ny + j[None, :]).astype(np.int32)

    def name(self, zone: int) -> str:
        return f"{zone // self.ny}.{zone % self.ny}"

    def index(self, name: str) -> int:
        try:
            i, j = (int(v) for v in name.split("."))
        except ValueError:
            raise ValueError(f"a zone is named 'column.row' (e.g. '0.1'), got {name!r}") from None
        if not (0 <= i < self.nx and 0 <= j < self.ny):
            raise ValueError(f"zone {name!r} is outside the tiling ({self.nx} × {self.ny} zones)")
        return i * self.ny + j

    def zone_of_cells(self, cells: np.ndarray) -> np.ndarray:
        """(..., 3) cell indices → (...) zone (cells outside the world: the nearest column's)."""
        cells = np.asarray(cells)
        i = np.clip(cells[..., 0], 0, self.column_zone.shape[0] - 1)
        j = np.clip(cells[..., 1], 0, self.column_zone.shape[1] - 1)
        return self.column_zone[i, j]

    def neighbours(self, zone: int) -> list[int]:
        """The up to eight zones around ``zone`` (a corner's cells border the diagonal one's)."""
        i, j = divmod(zone, self.ny)
        return [
            a * self.ny + b
            for a in range(max(i - 1, 0), min(i + 2, self.nx))
            for b in range(max(j - 1, 0), min(j + 2, self.ny))
            if (a, b) != (i, j)
        ]


def _shift_or(mask: np.ndarray) -> np.ndarray:
    """Columns with a 4-neighbour (in x or y) where ``mask`` holds."""
    out = np.zeros_like(mask)
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


def _dilate_chebyshev(mask: np.ndarray, reach: int) -> np.ndarray:
    out = mask.copy()
    for _ in range(reach):
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        out = grown.copy()
        grown[:, 1:] |= out[:, :-1]
        grown[:, :-1] |= out[:, 1:]
        out = grown
    return out


@dataclass
class ZoneSnapshot:
    """What an owner publishes for one of its zones after tick ``tick``: the leases of that
    zone's UAVs near its edges (``ids``, cell boxes ``lo``/``hi``, ``far`` cells, and their JSON
    ``texts``), the UAVs handed from this zone to another (``handoffs``: the records the receiver
    takes them back from, kept until the receiver says it has them) and the UAVs it took over
    lately (``adopted``: id → the version it took them at)."""

    zone: int
    tick: int
    ids: list[str] = field(default_factory=list)
    lo: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    hi: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    far: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    handoffs: list[dict] = field(default_factory=list)
    adopted: dict[str, int] = field(default_factory=dict)

    def text(self, tiling: Tiling) -> str:
        """As the store keeps it (JSON; the zone by name)."""
        return json.dumps(
            {
                "zone": tiling.name(self.zone), "tick": self.tick, "ids": self.ids,
                "lo": self.lo.tolist(), "hi": self.hi.tolist(), "far": self.far.tolist(),
                "handoffs": self.handoffs, "adopted": self.adopted,
            },
            separators=(",", ":"),
        )  # fmt: skip

    @classmethod
    def parse(cls, text: str, tiling: Tiling) -> ZoneSnapshot:
        return cls.of(json.loads(text), tiling)

    @classmethod
    def of(cls, d: dict, tiling: Tiling) -> ZoneSnapshot:
        """From its JSON, parsed."""
        boxes = [np.array(d[k], dtype=np.int64).reshape(-1, 3) for k in ("lo", "hi", "far")]
        zone, tick = tiling.index(d["zone"]), int(d["tick"])
        return cls(zone, tick, list(d["ids"]), *boxes, d["handoffs"], d["adopted"])


class Frontier:
    """One owner's boundary: the zones it ticks (``owned``) and the cells along their edges.

    The *ring* is every cell a UAV of another zone could enter in one step (the owner's *band*:
    its columns next to another zone's) and every cell a UAV of the owner could enter in another
    zone (the *outer* ring). Cells away from the ring only the owner's UAVs can reach."""

    def __init__(self, tiling: Tiling, owned: Iterable[int]):
        self.tiling = tiling
        w = tiling.world
        self.owned = frozenset(int(z) for z in owned)
        if not self.owned:
            raise ValueError("an owner ticks at least one zone")
        self.owned_mask = np.zeros(tiling.count, dtype=bool)
        self.owned_mask[list(self.owned)] = True
        cz = tiling.column_zone
        nx, ny = cz.shape
        # the masks are worked out on the owned zones' columns and a margin around them (every
        # column beyond is another zone's): a city has 10^6–10^7 columns, an owner's share less
        tiles = np.array([divmod(z, tiling.ny) for z in self.owned])
        margin = PUBLISH_REACH + 2
        x0, y0 = (max(0, int(v) * tiling.size - margin) for v in tiles.min(axis=0))
        x1 = min(nx, (int(tiles[:, 0].max()) + 1) * tiling.size + margin)
        y1 = min(ny, (int(tiles[:, 1].max()) + 1) * tiling.size + margin)
        self._window = (x0, y0, x1, y1)
        own = self.owned_mask[cz[x0:x1, y0:y1]]
        band, outer = own & _shift_or(~own), ~own & _shift_or(own)
        cols = np.argwhere(band | outer) + np.array([x0, y0])
        nz = int(w.shape[2])
        cells = np.concatenate(
            [np.repeat(cols, nz, axis=0), np.tile(np.arange(nz), len(cols))[:, None]], axis=1
        )
        keys = w.key(cells)
        order = np.argsort(keys)
        #: the ring's cells (sorted keys), the zone of each, and the zone's column neighbours
        self.ring_keys = keys[order]
        self.ring_zone = cz[cells[order, 0], cells[order, 1]].astype(np.int64)
        #: per zone bordering the owner's: the ring cells in it or next to one of its columns
        #: (what an owner must keep clear of while that zone's snapshot is missing). Worked out
        #: on the ring's columns (the zone of each and of its 4 neighbours), not on the map's:
        #: a city's map has 10^6–10^7 columns, its ring 10^4
        self.near: dict[int, np.ndarray] = {}
        self.neighbours = sorted({n for z in self.owned for n in tiling.neighbours(z)} - self.owned)
        around = np.full((len(cols), 5), -1, dtype=np.int64)
        for k, (di, dj) in enumerate(((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1))):
            i, j = cols[:, 0] + di, cols[:, 1] + dj
            inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
            around[inside, k] = cz[i[inside], j[inside]]
        column_of = np.repeat(np.arange(len(cols)), nz)[order]  # (each ring cell's column)
        for y in self.neighbours:
            self.near[y] = np.flatnonzero((around == y).any(axis=1)[column_of])
        #: columns whose leases the owner publishes: within ``PUBLISH_REACH`` of another zone
        publish = own & _dilate_chebyshev(~own, PUBLISH_REACH)
        self.publish_columns = np.zeros(cz.shape, dtype=bool)
        self.publish_columns[x0:x1, y0:y1] = publish
        # (summed-area table, over the window, of those columns and the other zones', a row and
        # column of 0 first; int32: a window has fewer than 2^31 columns)
        pc = (publish | ~own).astype(np.int32)
        self._publish_sums = np.zeros((pc.shape[0] + 1, pc.shape[1] + 1), dtype=np.int32)
        self._publish_sums[1:, 1:] = pc.cumsum(0, dtype=np.int32).cumsum(1, dtype=np.int32)

    def owns(self, cells: np.ndarray) -> np.ndarray:
        """(..., 3) cell indices → (...) whether an owned zone holds them."""
        return self.owned_mask[self.tiling.zone_of_cells(cells)]

    def in_ring(self, keys: np.ndarray) -> np.ndarray:
        keys = np.asarray(keys)
        if not len(self.ring_keys):
            return np.zeros(keys.shape, dtype=bool)
        at = np.minimum(np.searchsorted(self.ring_keys, keys), len(self.ring_keys) - 1)
        return self.ring_keys[at] == keys

    def published(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Which lease boxes [lo, hi) (cells) a snapshot carries: those that meet a column
        within ``PUBLISH_REACH`` of another zone, or another zone's column (a box's count of
        such columns from a summed-area table: no loop over the leases)."""
        nx, ny = (int(v) for v in self.tiling.world.shape[:2])
        i0, j0 = np.clip(lo[:, 0], 0, nx), np.clip(lo[:, 1], 0, ny)
        i1, j1 = np.clip(hi[:, 0], 0, nx), np.clip(hi[:, 1], 0, ny)
        x0, y0, x1, y1 = self._window
        # (a box reaching out of the window meets a column of another zone there)
        out = (i1 > i0) & (j1 > j0) & ((i0 < x0) | (i1 > x1) | (j0 < y0) | (j1 > y1))
        i0, i1 = np.clip(i0, x0, x1) - x0, np.clip(i1, x0, x1) - x0
        j0, j1 = np.clip(j0, y0, y1) - y0, np.clip(j1, y0, y1) - y0
        t = self._publish_sums
        return out | ((t[i1, j1] - t[i0, j1] - t[i1, j0] + t[i0, j0]) > 0)

    def contested(
        self, lo: np.ndarray, hi: np.ndarray, zone: np.ndarray, unknown: Sequence[int] = ()
    ) -> np.ndarray:
        """The ring cells this owner may not take in this tick (keys, for ``CONTESTED``).

        ``lo``/``hi`` (P, 3): the cell boxes of every lease issued in the tick before, near the
        boundary: this owner's own and its neighbours' (from their snapshots); ``zone`` (P,):
        the zone each belongs to (that of its far cell). ``unknown``: neighbouring zones whose
        snapshot of that tick is missing.

        A lease *touches* every cell of its box grown by one cell on every face: its UAV may
        enter any of them now. The permission for a ring cell goes to the cell's own zone if
        one of that zone's leases touches it, or if none touches it; else to the smallest zone
        that touches it. Every owner computes this from the same leases, so exactly one zone
        may take each ring cell. Near a zone whose snapshot is missing, nothing in the ring is
        taken (its UAVs may be anywhere next to it)."""
        n = len(self.ring_keys)
        if not n:
            return self.ring_keys
        touched = np.zeros(n, dtype=bool)
        owner_in = np.zeros(n, dtype=bool)
        least = np.full(n, np.iinfo(np.int64).max, dtype=np.int64)
        pos, who = self._touches(np.asarray(lo), np.asarray(hi), np.asarray(zone, dtype=np.int64))
        if len(pos):
            touched[pos] = True
            np.logical_or.at(owner_in, pos, who == self.ring_zone[pos])
            np.minimum.at(least, pos, who)
        perm = np.where(touched & ~owner_in, least, self.ring_zone)
        blocked = ~self.owned_mask[perm]
        for y in unknown:
            blocked[self.near[y]] = True
        return self.ring_keys[blocked]

    def _touches(self, lo: np.ndarray, hi: np.ndarray, zone: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ring position, zone) of every ring cell each lease touches."""
        w = self.tiling.world
        pos, who = [], []
        if not len(lo):
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        d_lo, d_hi = lo - 1, hi + 1
        ext = d_hi - d_lo
        small = np.all(ext <= 4, axis=1)
        if small.any():  # (normal leases: one or two cells, grown: at most 4 × 3 × 3)
            g = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
            cells = d_lo[small, None, :] + g[None]
            inside = np.all(g[None] < ext[small, None, :], axis=-1)
            keys = w.key(cells)
            hit = inside & self.in_ring(keys)
            rows = np.nonzero(hit)
            pos.append(np.searchsorted(self.ring_keys, keys[rows]))
            who.append(zone[small][rows[0]])
        for m in np.flatnonzero(~small):  # (contingency volumes: a few, each its own box)
            a, b = d_lo[m], d_hi[m]
            grid = np.stack(np.meshgrid(*(np.arange(a[k], b[k]) for k in range(3)), indexing="ij"), -1)
            keys = w.key(grid.reshape(-1, 3))
            keys = keys[self.in_ring(keys)]
            pos.append(np.searchsorted(self.ring_keys, keys))
            who.append(np.full(len(keys), zone[m], dtype=np.int64))
        return np.concatenate(pos), np.concatenate(who)
