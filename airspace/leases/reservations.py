"""Reservation while a lease is valid, and the reserved-cell action mask."""

from __future__ import annotations

import numpy as np

from ..grid import reset, scratch
from ..params import HOVER


class Reservations:
    """Who holds each cell while the tick decides: a scratch grid over (batch) cell keys, holder
    index per cell (−1: free), written for one decision and cleared after it (a ``ScratchGrid``
    above ``grid.DENSE_LIMIT`` cells, or where ``dense`` is False: memory for the cells held)."""

    NOBODY = -2
    """Holder of cells no UAV of this decision may enter (e.g. a departed UAV's lease)."""
    CLOSED = -3
    """Holder of the cells of active constraints (``closures``): no UAV may enter one, except a UAV
    inside, on its way out."""

    def __init__(self, size: int, dense: bool | None = None):
        self.owner = scratch(size, -1, np.int64, dense)
        self._written: list[np.ndarray] = []

    def hold(self, keys: np.ndarray, holder) -> None:
        self.owner[keys] = holder
        self._written.append(keys)

    def hold_small(self, lo_keys: np.ndarray, hi_keys: np.ndarray, holders: np.ndarray) -> None:
        """Leases of one or two cells, given by their corner cells' keys (lo and hi − 1)."""
        self.hold(lo_keys, holders)
        self.hold(hi_keys, holders)

    def holder(self, keys: np.ndarray) -> np.ndarray:
        return self.owner[keys]

    def moves_into_others(self, keys: np.ndarray, offsets: np.ndarray, me: np.ndarray) -> np.ndarray:
        """The reserved-cell action mask's complement: (..., 7) True where the move from cell
        ``keys`` (...) leads into a cell held by someone other than ``me`` (...). Hover is never
        reserved against its own UAV (its cell is its own, or it is in conflict)."""
        holder = self.owner[keys[..., None] + offsets]
        taken = (holder != -1) & (holder != me[..., None])
        taken[..., HOVER] = False
        return taken

    def clear(self) -> None:
        reset(self.owner, self._written, -1)
        self._written.clear()


def reserved_moves(
    size: int, lo_keys: np.ndarray, hi_keys: np.ndarray, keys: np.ndarray, offsets: np.ndarray
) -> np.ndarray:
    """The reserved-cell mask's complement for leases of one or two cells that may overlap (an
    unshielded environment): (M, 7) True where the move of UAV m from its cell ``keys[m]`` leads
    into a cell of another UAV's lease. ``lo_keys``/``hi_keys`` (M,): each UAV's lease corners
    (lo and hi − 1) as keys of a grid of ``size`` cells. Counts holders per cell, so a cell two
    leases share is reserved against both (``Reservations`` keeps one holder per cell)."""
    m = np.arange(len(keys))
    two = hi_keys != lo_keys
    cells = np.concatenate([lo_keys, hi_keys[two]])
    holders = np.concatenate([m, m[two]])
    count = np.zeros(size, dtype=np.int32)
    total = np.zeros(size, dtype=np.int64)
    np.add.at(count, cells, 1)
    np.add.at(total, cells, holders)
    target = keys[:, None] + offsets
    c, t = count[target], total[target]
    taken = (c > 1) | ((c == 1) & (t != m[:, None]))
    taken[:, HOVER] = False
    return taken


def small_box(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Boxes of one or two cells (their two corner cells are all their cells)."""
    return np.prod(hi - lo, axis=-1) <= 2
