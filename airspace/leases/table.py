"""The server's lease table: every slot's lease, and the history the compliance check reads."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..params import ACTION_NAMES, HOVER
from .boxes import box_cells, box_metres, contains, contains_one, widened
from .protocol import HISTORY_DEPTH, UNNAMED_DEPTH, LeaseKind, Timing

if TYPE_CHECKING:
    from ..world import World


class LeaseTable:
    """Every slot's lease and the history the compliance check reads: arrays indexed by slot.

    ``lo``/``hi``: the cell box [lo, hi); ``far``: the cell to be in at the end of the step;
    ``tick``/``issued``: when it was issued (tick, unix s); ``kind``, ``version`` (unique across
    the airspace, only ever growing), ``action``. ``hist``/``hist_version``/``hist_far``: the
    newest ``HISTORY_DEPTH`` distinct versions' boxes in metres (widened by ``TOL``) and far cells,
    a ring per slot (``hist_head``: where the next goes; version 0: empty), for the tick.
    ``recent``: the same versions and boxes per slot as plain Python, newest first, for the
    per-report checks (``complies``, ``never_issued``: no array access on the hot path)."""

    _FIELDS = (
        ("lo", (3,), 0, np.int64),
        ("hi", (3,), 0, np.int64),
        ("far", (3,), 0, np.int64),
        ("tick", (), -1, np.int64),
        ("issued", (), -np.inf, np.float64),
        ("kind", (), LeaseKind.NONE, np.int8),
        ("version", (), 0, np.int64),
        ("action", (), HOVER, np.int8),
        ("hist", (HISTORY_DEPTH, 6), 0.0, np.float64),
        ("hist_version", (HISTORY_DEPTH,), 0, np.int64),
        ("hist_far", (HISTORY_DEPTH, 3), 0, np.int64),
        ("hist_head", (), 0, np.int64),
    )

    def __init__(self, world: World, capacity: int):
        self.world = world
        self.capacity = 0
        self.recent: list[list[tuple[int, list[float]]]] = []
        self.version_seq = 0
        """The newest version issued anywhere."""
        self.grow(capacity)

    def grow(self, capacity: int) -> None:
        old = self.capacity
        for name, shape, fill, dtype in self._FIELDS:
            new = np.full((capacity, *shape), fill, dtype=dtype)
            if old:
                new[:old] = getattr(self, name)
            setattr(self, name, new)
        self.recent += [[] for _ in range(capacity - old)]
        self.capacity = capacity

    def clear(self, slot: int) -> None:
        """A new UAV in ``slot``: no lease, no history."""
        for name, _, fill, _ in self._FIELDS:
            getattr(self, name)[slot] = fill
        self.recent[slot] = []

    def held(self, ids: np.ndarray, tick: int, timing: Timing) -> np.ndarray:
        """Which of these slots hold a lease still valid when tick ``tick`` decides."""
        return (self.kind[ids] != LeaseKind.NONE) & timing.held(self.tick[ids], tick)

    def metres(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return box_metres(self.world.p_min, self.world.cell, lo, hi)

    def issue(
        self,
        ids: np.ndarray,
        tick: int,
        now: float,
        lo: np.ndarray,
        hi: np.ndarray,
        far: np.ndarray,
        kind: np.ndarray,
        action: np.ndarray,
    ) -> np.ndarray:
        """Record this tick's leases of ``ids``. A lease whose box, kind or far cell changed gets a new
        version and enters the history (every kind: a UAV given a normal lease after a
        contingency one flies into it from where that one held it); returns which changed
        (box, kind or far cell)."""
        changed = (self.kind[ids] != kind) | np.any(self.lo[ids] != lo, axis=1)
        changed |= np.any(self.hi[ids] != hi, axis=1)
        changed |= np.any(self.far[ids] != far, axis=1)  # (+x then −x: one box, another target)
        bump = ids[changed]
        self.version[bump] = self.version_seq + 1 + np.arange(len(bump))
        self.version_seq += len(bump)
        mn, mx = self.metres(lo[changed], hi[changed])
        self._push(bump, widened(mn, mx), far[changed])
        self.lo[ids], self.hi[ids], self.far[ids] = lo, hi, far
        self.tick[ids], self.issued[ids] = tick, now
        self.kind[ids], self.action[ids] = kind, action
        return changed

    def _push(self, slots: np.ndarray, boxes: np.ndarray, far: np.ndarray) -> None:
        head = self.hist_head[slots]  # (a ring, not a shift: one scatter per array)
        self.hist[slots, head] = boxes
        self.hist_version[slots, head] = self.version[slots]
        self.hist_far[slots, head] = far
        self.hist_head[slots] = (head + 1) % HISTORY_DEPTH
        recent, versions = self.recent, self.version[slots].tolist()
        for slot, version, box in zip(slots.tolist(), versions, boxes.tolist(), strict=True):
            r = recent[slot]
            r.insert(0, (version, box))
            del r[HISTORY_DEPTH:]

    def restore(self, slot: int, lease: dict) -> None:
        """Take back a lease (its JSON, as a previous run issued it)."""
        lo, hi = box_cells(self.world.p_min, self.world.cell, lease["min"], lease["max"])
        self.lo[slot], self.hi[slot] = lo, hi
        self.far[slot] = self.world.cell_index(np.asarray(lease["target"], dtype=np.float64))
        self.kind[slot] = LeaseKind.parse(lease["kind"])
        self.issued[slot], self.tick[slot] = lease["issued_at"], lease["tick"]
        self.version[slot] = lease["version"]
        self.version_seq = max(self.version_seq, int(lease["version"]))
        self.action[slot] = ACTION_NAMES.index(lease["action"])
        # the compliance check knows it too: the UAV flies it, or the next one from inside it
        self.hist_version[slot] = 0
        box = widened(np.asarray(lease["min"], float), np.asarray(lease["max"], float))
        self.hist[slot, 0] = box
        self.hist_version[slot, 0] = lease["version"]
        self.hist_far[slot, 0] = self.far[slot]
        self.hist_head[slot] = 1
        self.recent[slot] = [(int(lease["version"]), box.tolist())]

    def named_far(
        self, ids: np.ndarray, named: np.ndarray, points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where each UAV will be once it has flown the lease its last report named, by the
        client rule: (found (n,), far cell (n, 3)). Found where the named version is in the
        history and the report lies inside it (then it reaches that lease's far cell before the
        lease lapses, and holds there until it adopts a newer lease, which must contain it)."""
        match = (self.hist_version[ids] == named[:, None]) & (named[:, None] > 0)
        found = match.any(axis=1)
        j = np.argmax(match, axis=1)
        box = self.hist[ids, j]
        found &= contains(box[:, :3], box[:, 3:], points, tol=0.0)  # (the history's boxes are widened)
        return found, self.hist_far[ids, j]

    def newest(self, slot: int) -> int:
        """The newest version issued to this slot's UAV (0: none)."""
        r = self.recent[slot]
        return r[0][0] if r else 0

    def never_issued(self, slot: int, version: int) -> bool:
        """Whether ``version`` cannot be a lease of this slot's UAV: not in its history, yet newer
        than the oldest there (an older one may be a lease of its that the history has dropped,
        named by a delayed report) or newer than its newest."""
        if version <= 0:
            return False
        r = self.recent[slot]
        if not r:
            return True
        if version == r[0][0]:
            return False
        return version > r[-1][0] and all(v != version for v, _ in r)

    def complies(self, slot: int, x: float, y: float, z: float, named: int | None) -> bool | None:
        """The compliance rule for one report at (x, y, z) naming lease version ``named``: inside
        that lease's box (+ ``TOL``); naming none (None or 0), inside one of the newest
        ``UNNAMED_DEPTH``. None when there is nothing to check against: no lease yet, or one
        older than the history (delayed on its way).

        Scalar, at report time (the tick does no per-UAV Python work for it), on ``recent``."""
        r = self.recent[slot]
        if named:
            for v, b in r:
                if v == named:
                    return contains_one(b, x, y, z)
            return None
        if not r:
            return None
        return any(contains_one(b, x, y, z) for _, b in r[:UNNAMED_DEPTH])
