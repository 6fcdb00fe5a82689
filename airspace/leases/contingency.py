"""Stale → contingency: a silent UAV's last lease, grown into free cells."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .boxes import cuboid_keys
from .reservations import Reservations

if TYPE_CHECKING:
    from ..world import World


def grow_box(
    world: World, lo: np.ndarray, hi: np.ndarray, margin_cells: int, free_cells
) -> tuple[np.ndarray, np.ndarray]:
    """A contingency volume: the box [lo, hi) grown once on each face (x−, x+, y−, y+, z−, z+ in
    turn) by up to ``margin_cells`` slabs of cells inside the world, each slab taken only if
    ``free_cells(keys)`` (a bool per key) accepts all its cells.

    ``free_cells`` is asked once, for every cell of the box grown by the full margin (clipped to
    the world); the slabs are then tested on that small grid (the caller holds the volume it
    gets, so two stale neighbours never grow into one cell)."""
    shape = np.asarray(world.shape)
    r_lo, r_hi = np.maximum(lo - margin_cells, 0), np.minimum(hi + margin_cells, shape)
    axes = [np.arange(r_lo[i], r_hi[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    ok = np.asarray(free_cells(world.key(grid)), dtype=bool).reshape(tuple((r_hi - r_lo).tolist()))
    g_lo, g_hi = (lo - r_lo).tolist(), (hi - r_lo).tolist()  # in the grid's coordinates
    for axis in range(3):
        for side in (0, 1):
            for _ in range(margin_cells):
                edge = g_lo[axis] - 1 if side == 0 else g_hi[axis]
                if edge < 0 or edge >= ok.shape[axis]:  # the world's edge (or the margin's)
                    break
                slab = [slice(g_lo[a], g_hi[a]) for a in range(3)]
                slab[axis] = slice(edge, edge + 1)
                if not ok[tuple(slab)].all():
                    break
                if side == 0:
                    g_lo[axis] -= 1
                else:
                    g_hi[axis] += 1
    return r_lo + np.array(g_lo), r_lo + np.array(g_hi)


class Contingencies:
    """Stale UAVs' contingency volumes: per slot the volume ``[lo, hi)`` (the last lease while the
    UAV is not stale), the cells of each grown volume, and which have yet to grow.

    A volume grows once, when its UAV goes stale, for at most ``budget`` UAVs per tick (a restart
    makes every UAV stale at once); the rest hold their last lease until their turn."""

    def __init__(self, world: World, capacity: int, margin_cells: int, budget: int = 100):
        self.world, self.margin_cells, self.budget = world, margin_cells, budget
        self.lo = np.zeros((capacity, 3), dtype=np.int64)
        self.hi = np.zeros((capacity, 3), dtype=np.int64)
        self.cells: dict[int, np.ndarray] = {}
        self.todo: set[int] = set()
        #: with zones: which cells (keys → bool) a volume may grow into, those of the owner's
        #: zones (a neighbour decides its own cells in the same tick); None: every free cell
        self.allowed = None

    def grow(self, capacity: int) -> None:
        old = len(self.lo)
        self.lo = np.concatenate([self.lo, np.zeros((capacity - old, 3), dtype=np.int64)])
        self.hi = np.concatenate([self.hi, np.zeros((capacity - old, 3), dtype=np.int64)])

    def forget(self, slots) -> None:
        """These UAVs are not stale (or are gone): no volume to keep."""
        if self.cells or self.todo:
            for s in slots:
                self.cells.pop(s, None)
                self.todo.discard(s)

    def follow(self, ids: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """Not stale: a volume would start from these leases."""
        self.lo[ids], self.hi[ids] = lo, hi
        self.forget(ids.tolist())

    def restored(self, slot: int, lo: np.ndarray, hi: np.ndarray) -> None:
        """A lease taken back after a restart: a volume starts there and does not grow again."""
        self.lo[slot], self.hi[slot] = lo, hi
        self.cells.pop(slot, None)

    def volume(
        self,
        slot: int,
        holder: int,
        cell: np.ndarray,
        just_stale: bool,
        grows: bool,
        reservations: Reservations,
        here: np.ndarray,
        budget: list[int],
    ) -> np.ndarray:
        """Stale UAV ``slot``'s volume, held for ``holder`` in ``reservations``; returns its keys.

        ``just_stale``: its lease was no contingency one yet: the volume starts as that lease (or
        its cell, if its last position lies outside it). ``grows``: it may grow (one placed at
        registration that never reported is where it was put). ``here``: the grid of where every
        UAV is now (holder index, −1: nobody); growth keeps out of others' cells and leases."""
        world, owner = self.world, reservations.owner
        if just_stale:
            lo, hi = self.lo[slot], self.hi[slot]
            if not (np.all(lo <= cell) and np.all(cell < hi)):
                self.lo[slot], self.hi[slot] = cell, cell + 1
            self.cells.pop(slot, None)
            self.todo.add(slot)
        ck = self.cells.get(slot)
        if ck is None:
            ck = self.cells[slot] = cuboid_keys(world, self.lo[slot], self.hi[slot])
        reservations.hold(ck, holder)
        if slot not in self.todo or budget[0] <= 0:
            return ck
        self.todo.discard(slot)
        if not grows:
            return ck
        budget[0] -= 1

        def free_cells(keys: np.ndarray) -> np.ndarray:  # no building, nobody else's lease or UAV
            held, there = owner[keys], here[keys]
            mine = ((held == -1) | (held == holder)) & ((there < 0) | (there == holder))
            mine &= ~world.blocked[keys]
            return mine if self.allowed is None else mine & self.allowed(keys)

        self.lo[slot], self.hi[slot] = grow_box(
            world, self.lo[slot], self.hi[slot], self.margin_cells, free_cells
        )
        ck = self.cells[slot] = cuboid_keys(world, self.lo[slot], self.hi[slot])
        reservations.hold(ck, holder)
        return ck
