"""The independent cell-by-cell check of a set of leases."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .. import grid
from .boxes import cuboid_keys
from .reservations import small_box

if TYPE_CHECKING:
    from ..world import World


@dataclass
class Cover:
    """What the cell-by-cell check of a set of leases found."""

    overlaps: int
    """Cells covered by two leases or more."""
    bad: bool
    """Some lease meets a building or leaves the world."""
    who: np.ndarray
    """Indices of the leases that share a cell (only computed when there are any)."""


def check_cover(world: World, lo: np.ndarray, hi: np.ndarray, keys_of=None, scratch=None) -> Cover:
    """Independent check of leases [lo, hi) (M, 3): cells covered twice, blocked or outside.
    ``keys_of(j)`` may supply the cells of lease ``j`` (a cache); ``scratch``: a zeroed int32 grid
    of ``world.npad`` cells to count in (left zeroed)."""
    small = small_box(lo, hi)
    big = np.flatnonzero(~small)
    parts = []
    for j in big:
        ck = keys_of(j) if keys_of is not None else None
        parts.append(
            ck if ck is not None and len(ck) == np.prod(hi[j] - lo[j]) else cuboid_keys(world, lo[j], hi[j])
        )
    a, b = world.key(lo[small]), world.key(hi[small] - 1)
    parts += [a, b[b != a]]
    allk = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
    ordered = np.sort(allk)
    overlaps = len(np.unique(ordered[1:][ordered[1:] == ordered[:-1]]))
    bad = bool(world.blocked[allk].any() or world.outside[allk].any())
    who = np.zeros(0, dtype=np.int64)
    if overlaps:  # whose leases they are (the rare path: counted per cell)
        cover = grid.scratch(world.npad, 0, np.int32, not world.chunked) if scratch is None else scratch
        at = np.flatnonzero(small)
        whose = [np.full(len(p), j) for p, j in zip(parts[: len(big)], big, strict=True)]
        whose += [at, at[b != a]]
        grid.add_at(cover, allk, 1)
        twice = np.flatnonzero(cover[allk] > 1)
        grid.reset(cover, [allk], 0)
        who = np.unique(np.concatenate(whose)[twice])
    return Cover(overlaps, bad, who)


def shared_cells(world: World, leases: dict[str, list[dict]], now: float) -> list[tuple[int, str, str]]:
    """A slow reference for tests and benchmarks, on lease messages as clients receive them:
    ``(cell key, one UAV, another)`` for every cell that leases of two UAVs valid at ``now``
    both cover (``leases``: each UAV's recent leases, any number)."""
    held: dict[int, str] = {}
    found = []
    for uav, mine in leases.items():
        cells = set()
        for lease in mine:
            if lease["valid_until"] > now + 1e-9:
                lo = world.cell_index(np.array(lease["min"]) + 1e-6)
                hi = world.cell_index(np.array(lease["max"]) - 1e-6) + 1
                cells.update(cuboid_keys(world, lo, hi).tolist())
        for c in cells:
            if held.setdefault(c, uav) != uav:
                found.append((c, held[c], uav))
    return found
