"""The server's lease table: every slot's lease, and the history the compliance check reads."""

from __future__ import annotations

from array import array
from typing import TYPE_CHECKING

import numpy as np

from ..params import ACTION_NAMES, HOVER
from .boxes import box_cells, box_metres, contains, widened
from .protocol import HISTORY_DEPTH, UNNAMED_DEPTH, LeaseKind, Timing

if TYPE_CHECKING:
    from ..world import World


class LeaseTable:
    """Every slot's lease and the history the compliance check reads: arrays indexed by slot.

    ``lo``/``hi``: the cell box [lo, hi); ``far``: the cell to be in at the end of the step;
    ``tick``/``issued``: when it was issued (tick, unix s); ``kind``, ``version`` (unique across
    the airspace, only ever growing), ``action``. ``hist``/``hist_version``/``hist_far``: the
    newest ``HISTORY_DEPTH`` distinct versions' boxes in metres (widened by ``TOL``) and far cells,
    newest first (version 0: empty), shifted on by whole-array operations in the tick.

    ``hist`` and ``hist_version`` are numpy views of ``array.array`` buffers (``_box``, ``_ver``):
    the per-report checks (``complies``, ``never_issued``) read the same memory element by
    element through the buffers, where a numpy scalar or row access costs a microsecond or more
    and a Python copy of the history would cost the tick a loop over every new version."""

    _FIELDS = (
        ("lo", (3,), 0, np.int64),
        ("hi", (3,), 0, np.int64),
        ("far", (3,), 0, np.int64),
        ("tick", (), -1, np.int64),
        ("issued", (), -np.inf, np.float64),
        ("kind", (), LeaseKind.NONE, np.int8),
        ("version", (), 0, np.int64),
        ("action", (), HOVER, np.int8),
        ("hist_far", (HISTORY_DEPTH, 3), 0, np.int64),
    )

    def __init__(self, world: World, capacity: int):
        self.world = world
        self.capacity = 0
        self._box, self._ver = array("d"), array("q")
        self.hist = np.zeros((0, HISTORY_DEPTH, 6))
        self.hist_version = np.zeros((0, HISTORY_DEPTH), dtype=np.int64)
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
        # a buffer with numpy views on it cannot grow in place: new buffers, the old rows copied
        box = array("d", bytes(8 * capacity * HISTORY_DEPTH * 6))  # zeros
        ver = array("q", bytes(8 * capacity * HISTORY_DEPTH))
        hist = np.frombuffer(box, dtype=np.float64).reshape(capacity, HISTORY_DEPTH, 6)
        hist_version = np.frombuffer(ver, dtype=np.int64).reshape(capacity, HISTORY_DEPTH)
        hist[:old], hist_version[:old] = self.hist, self.hist_version
        self._box, self._ver, self.hist, self.hist_version = box, ver, hist, hist_version
        self.capacity = capacity

    def clear(self, slot: int) -> None:
        """A new UAV in ``slot``: no lease, no history."""
        for name, _, fill, _ in self._FIELDS:
            getattr(self, name)[slot] = fill
        self.hist[slot], self.hist_version[slot] = 0.0, 0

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
        for h, new in ((self.hist, boxes), (self.hist_version, self.version[slots]), (self.hist_far, far)):
            h[slots, 1:] = h[slots, :-1]  # newest first (the right side is a copy: fancy indexing)
            h[slots, 0] = new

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
        return self._ver[slot * HISTORY_DEPTH]

    def never_issued(self, slot: int, version: int) -> bool:
        """Whether ``version`` cannot be a lease of this slot's UAV: not in its history, yet newer
        than the oldest there (an older one may be a lease of its that the history has dropped,
        named by a delayed report) or newer than its newest."""
        if version <= 0:
            return False
        ver, base = self._ver, slot * HISTORY_DEPTH
        if version == ver[base]:
            return False
        oldest = 0
        for k in range(base, base + HISTORY_DEPTH):  # newest first; 0: empty from here on
            v = ver[k]
            if not v:
                break
            if v == version:
                return False
            oldest = v
        return not oldest or version > oldest

    def complies(self, slot: int, x: float, y: float, z: float, named: int | None) -> bool | None:
        """The compliance rule for one report at (x, y, z) naming lease version ``named``: inside
        that lease's box (+ ``TOL``); naming none (None or 0), inside one of the newest
        ``UNNAMED_DEPTH``. None when there is nothing to check against: no lease yet, or one
        older than the history (delayed on its way).

        Scalar, at report time (the tick does no per-UAV Python work for it): a few elements of
        the history's buffers."""
        ver, box, base = self._ver, self._box, slot * HISTORY_DEPTH
        found = None
        for k in range(base, base + (HISTORY_DEPTH if named else UNNAMED_DEPTH)):
            v = ver[k]
            if not v:
                break
            if named and v != named:
                continue
            o = 6 * k  # (contains_one on the buffer, without slicing it)
            if box[o] <= x <= box[o + 3] and box[o + 1] <= y <= box[o + 4] and box[o + 2] <= z <= box[o + 5]:
                return True
            found = False
            if named:
                break
        return found
