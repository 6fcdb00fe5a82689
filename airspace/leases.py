"""The exclusive-space lease protocol: one set of rules for the service, training and evaluation.

A *lease* is a cuboid of cells ``[lo, hi)`` that only its UAV may occupy from its issue until
``valid_until``; its *far cell* is where the UAV is to be at the end of the step. The rules
(``docs/protocol.md`` writes them out for integrators):

* **Reservation.** A lease is valid for ``lease_ticks`` tick periods, and while it is valid its
  cells are reserved for its holder: no other UAV's new lease may contain them. So any two leases
  valid at the same moment are disjoint, provided every UAV stays inside its own.
* **Stale → contingency.** A UAV silent for ``stale_ticks`` ticks gets a *contingency* volume: its
  last lease grown once by up to ``contingency_margin`` metres per face into free cells, with the
  target it had, which everyone else avoids until a report names it (a report naming an older
  lease may predate it; a legacy report without ``lease_version`` ends it at once).
* **Reserved-cell action mask.** A move whose target cell is reserved for another UAV is off the
  table, for the policy (it is in the observation) and for the shield alike.
* **Compliance.** A report complies when it lies inside the lease it names (the box widened by
  ``TOL``); naming none, inside one of the UAV's newest leases.
* **The client rule** (``LeaseFollower``): adopt a newer lease only from inside it and only if its
  target can be reached before it lapses; fly straight to the target, clamped to the box; hold
  once the lease has lapsed. Every report then lies inside the lease it names.

Everything here is batch-first numpy except the few scalar functions a client or a single
report needs; ``tests/test_leases.py`` checks the fast versions against scalar references.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Protocol

import numpy as np

from .params import ACTION_NAMES, HOVER

if TYPE_CHECKING:
    from .geodesy import EnuFrame
    from .world import World

TOL = 1e-6
"""Metres by which a lease's box is widened for every containment test (the lease text rounds
coordinates to the micrometre): the one tolerance of the protocol."""

HISTORY_DEPTH = 4
"""Leases (distinct versions) kept per UAV for the compliance check; a report naming an older one
was delayed on its way and is not checked."""

UNNAMED_DEPTH = 3
"""A report naming no lease may lie in any of the UAV's newest this many (it may not have
received the newest one or two)."""

SIM_MAX_SPEED = 18.0
"""m/s our own simulated clients fly at most (fleet, load generator, protocol simulation): below
the server's default 20 m/s limit on reported speeds, so a report never exceeds it."""


class LeaseKind(IntEnum):
    NONE = 0
    NORMAL = 1
    CONTINGENCY = 2
    """The UAV went silent: its last lease, grown into free cells."""
    CONFLICT = 3
    """The UAV was reported where it had no right to be: it holds its cell."""

    @property
    def label(self) -> str:
        return self.name.lower()

    @classmethod
    def parse(cls, label: str) -> LeaseKind:
        return cls[label.upper()]


class UAVState(IntEnum):
    PENDING = 0
    """Registered, no telemetry yet."""
    IDLE = 1
    """No destination."""
    ACTIVE = 2
    ARRIVED = 3
    STALE = 4
    """Silent for ``stale_ticks`` (or reporting, naming a lease older than its contingency):
    holds a contingency volume."""
    CONFLICT = 5

    @property
    def label(self) -> str:
        return self.name.lower()


KIND_LABELS = tuple(k.label for k in LeaseKind)
STATE_LABELS = tuple(s.label for s in UAVState)


@dataclass(frozen=True)
class Timing:
    """The protocol's clock, in tick periods."""

    tick_ms: float = 100.0
    lease_ticks: int = 2
    """A lease is valid this many tick periods after its issue; its cells are reserved as long."""
    stale_ticks: int = 3
    """Silent this many periods: stale."""
    contingency_margin: float = 2.0
    """Metres a contingency volume grows by on each face, at most."""

    @property
    def period(self) -> float:
        return self.tick_ms / 1000.0

    def valid_until(self, issued: float) -> float:
        """When a lease issued at ``issued`` (unix s) lapses."""
        return issued + self.lease_ticks * self.period

    def fresh(self, received: np.ndarray, now: float) -> np.ndarray:
        """Whether UAVs whose last report arrived at ``received`` are not yet stale at ``now``."""
        return now - received <= self.stale_ticks * self.period + 1e-9

    def held(self, lease_tick: np.ndarray, tick: int) -> np.ndarray:
        """Whether leases issued at ``lease_tick`` are still valid when tick ``tick`` decides
        (counted in ticks, not seconds: a late tick must not free cells a UAV may still be in)."""
        return lease_tick >= tick - (self.lease_ticks - 1)


# --- cells ↔ metres --------------------------------------------------------------------------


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


class LeaseLike(Protocol):
    """What a client needs of a lease (the SDK's ``Lease`` is one)."""

    version: int
    valid_from: float
    valid_until: float
    min: Sequence[float]
    max: Sequence[float]
    target: Sequence[float]


class LeaseMessage:
    """A lease message as a client reads it: the fields of its JSON text (``LeaseLike``) that
    the client rule needs, from the parsed dict; one allocation, no validation (the SDK's
    ``Lease`` is the validated one)."""

    __slots__ = ("kind", "max", "min", "target", "tick", "valid_from", "valid_until", "version")

    def __init__(self, d: dict) -> None:
        self.version, self.kind, self.tick = d["version"], d["kind"], d["tick"]
        self.valid_from, self.valid_until = d["valid_from"], d["valid_until"]
        self.min, self.max, self.target = d["min"], d["max"], d["target"]


def may_adopt(position: Sequence[float], lease: LeaseLike, now: float, max_speed: float) -> bool:
    """The client rule's test for a newer lease: the UAV is inside it, and can reach its target
    at ``max_speed`` before it lapses (straight, inside the box: it is convex)."""
    (x, y, z), mn, mx = position, lease.min, lease.max
    if not (mn[0] - TOL <= x <= mx[0] + TOL and mn[1] - TOL <= y <= mx[1] + TOL):
        return False
    if not mn[2] - TOL <= z <= mx[2] + TOL:
        return False
    return now + math.dist(position, lease.target) / max_speed <= lease.valid_until


class LeaseFollower:
    """One client's side of the protocol: which lease it flies and where that puts it.

    ``offer(lease, now)`` for every lease message (duplicates and older versions are ignored);
    ``position(now)`` is where the UAV is, always inside the lease it flies; ``version`` is what
    its reports name. Motion: straight to the target at ``max_speed`` at most, arriving no earlier
    than ``period`` after the lease's ``valid_from`` (one step per tick), every point clamped to
    the box; after ``valid_until`` it holds where it was then.
    """

    __slots__ = ("_arrive", "_end", "_from", "_start", "holds_from", "lease", "max_speed", "period",
                 "refused", "version")  # fmt: skip

    def __init__(self, start: Sequence[float], now: float, max_speed: float, period: float = 0.1):
        self.lease: LeaseLike | None = None
        self.version = 0
        """The version flown (0: none yet): what the reports name."""
        self.max_speed, self.period = max_speed, period
        self._from = self._end = tuple(float(v) for v in start)
        self._start = self._arrive = self.holds_from = now
        """From ``holds_from`` on (arrival, or the lease lapsing) the UAV holds where it is then,
        until it adopts a newer lease."""
        self.refused = 0
        """Newer leases not adopted (outside, or too late to reach)."""

    def offer(self, lease: LeaseLike, now: float) -> bool:
        """Take a lease message; True when it is now the one flown."""
        if lease.version <= self.version:
            return False
        here = self.position(now)
        if not may_adopt(here, lease, now, self.max_speed):
            self.refused += 1
            return False
        # (valid_from + period <= valid_until, and may_adopt checked the speed: it arrives in time)
        duration = max(lease.valid_from + self.period - now, math.dist(here, lease.target) / self.max_speed)
        self.lease, self.version, self._from, self._start = lease, lease.version, here, now
        self._arrive = now + max(duration, 0.0)
        self.holds_from = min(self._arrive, lease.valid_until)
        self._end = self._along(self.holds_from)
        return True

    def _along(self, t: float) -> tuple[float, float, float]:
        """Where the straight flight of the lease flown puts the UAV at ``t``, clamped to the box."""
        lease, a = self.lease, self._from
        b, mn, mx = lease.target, lease.min, lease.max
        span = self._arrive - self._start
        s = 1.0 if span <= 0 or t >= self._arrive else max(0.0, (t - self._start) / span)
        x, y, z = a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s, a[2] + (b[2] - a[2]) * s
        return min(max(x, mn[0]), mx[0]), min(max(y, mn[1]), mx[1]), min(max(z, mn[2]), mx[2])

    def position(self, now: float) -> tuple[float, float, float]:
        if now >= self.holds_from or self.lease is None:  # arrived, lapsed, or no lease yet: it holds
            return self._end
        return self._along(now)

    def velocity(self, now: float) -> tuple[float, float, float]:
        if now >= self.holds_from or self.lease is None or self._arrive <= self._start:
            return (0.0, 0.0, 0.0)
        a, b, span = self._from, self.lease.target, self._arrive - self._start
        return ((b[0] - a[0]) / span, (b[1] - a[1]) / span, (b[2] - a[2]) / span)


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


# --- the server's side: the lease table ---------------------------------------------------------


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
        found &= np.all((points >= box[:, :3]) & (points <= box[:, 3:]), axis=1)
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
                    return b[0] <= x <= b[3] and b[1] <= y <= b[4] and b[2] <= z <= b[5]
            return None
        if not r:
            return None
        return any(contains_one(b, x, y, z) for _, b in r[:UNNAMED_DEPTH])


# --- reservation and the reserved-cell action mask ----------------------------------------------


class Reservations:
    """Who holds each cell while the tick decides: a scratch grid over (batch) cell keys, holder
    index per cell (−1: free), written for one decision and cleared after it."""

    NOBODY = -2
    """Holder of cells no UAV of this decision may enter (e.g. a departed UAV's lease)."""

    def __init__(self, size: int):
        self.owner = np.full(size, -1, dtype=np.int64)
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
        for keys in self._written:
            self.owner[keys] = -1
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


# --- stale → contingency -----------------------------------------------------------------------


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
            return mine & ~world.blocked[keys]

        self.lo[slot], self.hi[slot] = grow_box(
            world, self.lo[slot], self.hi[slot], self.margin_cells, free_cells
        )
        ck = self.cells[slot] = cuboid_keys(world, self.lo[slot], self.hi[slot])
        reservations.hold(ck, holder)
        return ck


# --- the independent check ---------------------------------------------------------------------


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
        cover = np.zeros(world.npad, dtype=np.int32) if scratch is None else scratch
        at = np.flatnonzero(small)
        whose = [np.full(len(p), j) for p, j in zip(parts[: len(big)], big, strict=True)]
        whose += [at, at[b != a]]
        np.add.at(cover, allk, 1)
        twice = np.flatnonzero(cover[allk] > 1)
        cover[allk] = 0
        who = np.unique(np.concatenate(whose)[twice])
    return Cover(overlaps, bad, who)


# --- the lease's text --------------------------------------------------------------------------


def grid_number(v: float) -> str:
    """A grid coordinate as JSON (to the micrometre; -0 as 0)."""
    return repr(round(float(v), 6) + 0.0)


class LeaseWriter:
    """Lease messages (JSON text) for a tick's leases, from per-axis tables of the grid's
    coordinates: no float formatting per lease (the fan-out sends ~10^4 a second)."""

    def __init__(self, world: World, action_names: Sequence[str] = ACTION_NAMES):
        c = world.cell
        self.edges = [
            [grid_number(world.p_min[a] + k * c) for k in range(world.shape[a] + 1)] for a in range(3)
        ]
        self.mids = [
            [grid_number(world.p_min[a] + (k + 0.5) * c) for k in range(world.shape[a])] for a in range(3)
        ]
        self.kind_action = [
            [f',"kind":"{k}","action":"{a}","min":[' for a in action_names] for k in KIND_LABELS
        ]

    def texts(
        self,
        tick: int,
        now: float,
        valid_until: float,
        id_json: Sequence[str],
        versions: Sequence[int],
        kinds: Sequence[int],
        actions: Sequence[int],
        lo: np.ndarray,
        hi: np.ndarray,
        far: np.ndarray,
    ) -> list[str]:
        """One message per lease: ``{"type": "lease", "uav_id", "tick", "issued_at", "valid_from",
        "valid_until", "version", "kind", "action", "min", "max", "target"}``."""
        h0 = '{"type":"lease","uav_id":'
        h1 = (
            f',"tick":{tick},"issued_at":{now:.3f},"valid_from":{now:.3f},'
            f'"valid_until":{valid_until:.3f},"version":'
        )
        ka = self.kind_action
        (ex, ey, ez), (mx, my, mz) = self.edges, self.mids
        corners = np.concatenate([lo, hi, far], axis=1).T.tolist()  # 9 flat lists: no list per lease
        # one f-string per lease (BUILD_STRING: about half the time of %-formatting 13 fields)
        return [
            f'{h0}{u}{h1}{v}{ka[k][a]}{ex[x0]},{ey[y0]},{ez[z0]}],"max":[{ex[x1]},{ey[y1]},'
            f'{ez[z1]}],"target":[{mx[x2]},{my[y2]},{mz[z2]}]}}'
            for u, v, k, a, x0, y0, z0, x1, y1, z1, x2, y2, z2 in zip(
                id_json, versions, kinds, actions, *corners, strict=True
            )
        ]
