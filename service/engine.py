"""The tick engine: the live airspace's slot registry and the 10 Hz decision over the lease protocol.

Every tick: the UAVs with telemetry → ``airspace.observe`` for all of them → one batched
onnxruntime call for those on a mission → the fear-aware routes (``airspace.route``, where the
map is small enough) → ``airspace.shield`` → one lease per UAV. The hot state
lives in arrays indexed by slot; the store is where it survives a restart.

The rules of a lease are not here: they are ``airspace.leases`` (the lease table, reservation,
contingency growth, the reserved-cell mask, closed cells and the way out of them, the one
compliance rule, the lease text), written out for integrators in ``docs/protocol.md``. This module
applies them each tick, and composes the shield's right of way from operators' controls
(``TOP_PRIORITY`` … ``PRIORITY_STEP``: emergencies, commands, UAVs leaving a constraint, F3548
priority, mission age):

* Cells of every still-valid lease are reserved for its holder (``LeaseTable.held``); moves into
  them are masked for policy and shield (``Reservations.moves_into_others`` → ``observe``).
* A UAV whose report lies inside the lease it names is planned from that lease's far cell (by
  the client rule it is there before the lease lapses). One whose report names an older lease
  than the one just issued gets that lease again unchanged while it will be inside it, so its
  cells stay reserved until it flies it. Without ``lease_version`` (a legacy client) any report
  after the issue counts as having the lease.
* Stale (no telemetry for ``stale_ticks``): a contingency volume (``Contingencies``). Reported in
  another's cell or valid lease: a ``conflict`` hold, counted and logged, never hidden.
* A report outside the lease it names (``LeaseTable.complies``) is a *violation*, counted per UAV.
* Silent for longer than the service's ``release_after`` (``release_silent``): released, its space
  freed; it stays registered and starts again with its next report.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from airspace.fear import human_fear
from airspace.grid import DENSE_LIMIT, KeyCounts, reset, scratch
from airspace.leases import (
    CONTESTED,
    KIND_LABELS,
    STATE_LABELS,
    Closures,
    Contingencies,
    LeaseKind,
    LeaseTable,
    LeaseWriter,
    Reservations,
    Timing,
    UAVState,
    check_cover,
    cuboid_keys,
    move_box,
    small_box,
)
from airspace.leases.zones import Frontier, ZoneSnapshot
from airspace.observation import Neighbours, observe, repulsion_update
from airspace.params import ACTIONS, DEFAULT_PARAMS, HOVER, NUM_ACTIONS
from airspace.policy import Policy
from airspace.route import ROUTE_CELL_LIMIT, FearRoutes, RouteSettings, route_preferences
from airspace.shield import shield
from airspace.world import World, WorldBatch

from .zoning import FIELDS_EVERY, ZoneLink

log = logging.getLogger("pharos.engine")

# The shield's right of way (a UAV is never pushed by one of lower priority), from the top:
TOP_PRIORITY = 1e15  # stale and conflicting UAVs are never pushed
EMERGENCY_PRIORITY = 1e14  # emergencies: planned first, ahead of everyone movable
COMMANDED_PRIORITY = 1e13  # held or landing on an operator's command: kept where told
LEAVING_PRIORITY = 1e12  # led out of a constraint: ahead of every mission
PRIORITY_STEP = 1e7  # then each F3548 priority level (0–1000) ahead of the one below, and within
MAX_PRIORITY = 1000  # a level the older mission first (ticks since its destination, < 1e7)
DOWN = 6  # (the action −z)
CLEAR_AHEAD = 4  # cells of an emergency's way kept clear ahead of it


def direct_path(
    world: World, start: int, goal: int, length: int, closed: np.ndarray | None = None
) -> list[tuple[int, int]]:
    """Up to ``length`` (key, action) steps of the direct way from key ``start`` to ``goal``:
    each step along the axis with the most left to go (x, y, z on ties), stopping before a
    blocked cell (or one of ``closed``, a per-key bool array)."""
    path, here = [], world.key_to_index(np.int64(start))
    there = world.key_to_index(np.int64(goal))
    for _ in range(length):
        left = there - here
        if not np.any(left):
            break
        axis = int(np.argmax(np.abs(left)))
        action = 1 + 2 * axis + (0 if left[axis] > 0 else 1)  # +x −x +y −y +z −z
        here = here + ACTIONS[action]
        key = int(world.key(here))
        if world.blocked[key] or (closed is not None and closed[key]):
            break
        path.append((key, action))
    return path


class Command(IntEnum):
    """An operator's command to a UAV (``Engine.set_command``)."""

    NONE = 0
    HOLD = 1
    LAND = 2


COMMAND_LABELS = (None, "hold", "land")


UAV_COLUMNS = (
    "x y z vx vy vz min_x min_y min_z max_x max_y max_z version dest_x dest_y dest_z telemetry_age violations"
).split()
"""The columns of ``Engine.uav_columns`` (the operator stream's ``uav_fields``)."""


def in_box(positions: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(n, 3) positions → (n,) whether each lies in the box [lo, hi] (NaN, no position: not)."""
    return np.all((positions >= lo) & (positions <= hi), axis=1)


class EngineError(ValueError):
    """A request the live state refuses; ``status`` is the HTTP status, ``field`` the input."""

    def __init__(self, status: int, field: str, message: str):
        super().__init__(message)
        self.status, self.field, self.message = status, field, message


class Persisting:
    """A condition checked every tick that may last (two leases over one cell, late ticks): it is
    logged when it starts, summarised every ``every`` seconds while it lasts, and once when it
    ends, i.e. has not been seen for ``quiet`` seconds (so one that comes and goes is one episode).
    The metrics count every tick regardless; this only keeps the log readable.

        overlap = Persisting()
        if overlap.seen(now, tick, bad) == "start": log.error(...)
    """

    def __init__(self, every: float = 10.0, quiet: float = 1.0):
        self.every, self.quiet = every, quiet
        self.active = False
        self.first_tick = self.last_tick = 0
        self.ticks = 0
        """Ticks it was seen in, this episode."""
        self._logged = self._seen = 0.0

    def seen(self, now: float, tick: int, present: bool) -> str | None:
        """This tick's check: ``"start"``, ``"still"`` (a summary is due), ``"end"``, or None
        (nothing to log)."""
        if present:
            self._seen, self.last_tick = now, tick
            if not self.active:
                self.active, self.first_tick, self.ticks, self._logged = True, tick, 1, now
                return "start"
            self.ticks += 1
            if now - self._logged >= self.every:
                self._logged = now
                return "still"
            return None
        if self.active and now - self._seen >= self.quiet:
            self.active = False
            return "end"
        return None


@dataclass
class TickResult:
    tick: int
    started: float
    """Wall-clock time of the tick's start (unix seconds)."""
    slots: np.ndarray
    """Slots that received a lease this tick."""
    uav_ids: list[str]
    """The UAV in each of those slots (a slot may be reused once the UAV is gone)."""
    texts: list[str]
    """The lease message (JSON) of each of those slots."""
    compute_ms: float
    overlaps: int
    snapshots: list = field(default_factory=list)
    """With zones: what this owner publishes for each of its zones (``ZoneSnapshot``)."""


@dataclass
class Window:
    """Sliding sums over the last ``size`` ticks (spatial entropy, h.f.).

    Entropy is kept incrementally through S = Σ_q c_q ln c_q over the cell counts c_q, so reading
    it costs nothing per tick: with T ticks and C = Σ c_q UAV-steps, raw H = (C ln T − S) / T and
    normalised H = ln C − S / C (Eq. 10 with P_q = c_q / T, and c_q / C).
    """

    size: int
    num_keys: int
    counts: np.ndarray = field(init=False)
    keys: deque = field(default_factory=deque)
    fear: deque = field(default_factory=deque)
    uav_steps: int = 0
    s: float = 0.0
    _since_exact: int = 0

    def __post_init__(self) -> None:
        # (a large world's counts: for the cells counted only)
        self.counts = np.zeros(self.num_keys, dtype=np.int64) if self.num_keys <= DENSE_LIMIT else KeyCounts()

    def _change(self, keys: np.ndarray, sign: int) -> None:
        u, k = np.unique(keys, return_counts=True)
        old = self.counts[u]
        new = old + sign * k
        self.counts[u] = new
        self.s += float(np.sum(_clogc(new)) - np.sum(_clogc(old)))

    def add(self, keys: np.ndarray, hf: float) -> None:
        self._change(keys, 1)
        self.keys.append(keys)
        self.fear.append(hf)
        self.uav_steps += len(keys)
        while len(self.keys) > self.size:
            old = self.keys.popleft()
            self.fear.popleft()
            self._change(old, -1)
            self.uav_steps -= len(old)
        self._since_exact += 1
        if self._since_exact >= max(self.size, 100):  # keep rounding from piling up
            # (the counts of the window's keys, in key order: no pass over the grid)
            c = np.unique(np.concatenate(self.keys), return_counts=True)[1].astype(np.float64)
            self.s = float(np.sum(c * np.log(c)))
            self._since_exact = 0

    def entropy(self) -> tuple[float, float]:
        """Eq. 10 over the window: (raw, normalised), as ``airspace.entropy.spatial_entropy``."""
        ticks, steps = len(self.keys), self.uav_steps
        if not ticks or not steps:
            return 0.0, 0.0
        return (steps * np.log(ticks) - self.s) / ticks, float(np.log(steps) - self.s / steps)

    def mean_fear(self) -> float:
        return float(np.mean(self.fear)) if self.fear else 0.0


def _clogc(c: np.ndarray) -> np.ndarray:
    c = c.astype(np.float64)
    return np.where(c > 0, c * np.log(np.maximum(c, 1.0)), 0.0)


class Engine:
    """The live airspace. Not thread-safe: the service calls it from its event loop only."""

    def __init__(
        self,
        world: World,
        policy: Policy,
        *,
        tick_ms: float = Timing.tick_ms,
        lease_ticks: int = Timing.lease_ticks,
        stale_ticks: int = Timing.stale_ticks,
        contingency_margin: float = Timing.contingency_margin,
        max_speed: float = 20.0,
        max_uavs: int = 10_000,
        max_pedestrians: int = 20_000,
        pedestrian_ttl_max: float = 60.0,
        window_ticks: int = 600,
        route: RouteSettings | None = None,
    ):
        self.world = world
        self.batch = WorldBatch.of(world)
        self.policy = policy
        self.timing = Timing(tick_ms, lease_ticks, stale_ticks, contingency_margin)
        self.period = self.timing.period
        self.max_speed = max_speed
        self.max_uavs = max_uavs
        self.max_pedestrians = max_pedestrians
        self.pedestrian_ttl_max = pedestrian_ttl_max
        self.tick = 0
        #: leases of deregistered UAVs, reserved until they would have lapsed: (lo, hi, tick)
        self._ghosts: list[tuple[np.ndarray, np.ndarray, int]] = []
        self.window = Window(window_ticks, world.npad)
        self._lo_t = tuple(float(v) for v in world.p_min)
        self._hi_t = tuple(float(v) for v in world.p_max)
        self._shape = tuple(int(v) for v in world.shape)
        self._strides = tuple(int(v) for v in world.strides)
        self._blocked = world.blocked  # (a large world's is a BitGrid: a bit per cell)
        self.reservations = Reservations(world.npad)  # who holds each cell while the tick decides
        self._occ = scratch(world.npad, -1, np.int64)  # scratch: who is in each cell now
        self._cover = scratch(world.npad, 0, np.int32)  # scratch: leases per cell
        self.leases = LeaseTable(world, 64)
        margin_cells = int(math.ceil(contingency_margin / world.cell - 1e-9))
        #: (at most ``contingencies.budget`` volumes grow per tick; the rest hold their last lease meanwhile)
        self.contingencies = Contingencies(world, 64, margin_cells)
        self.writer = LeaseWriter(world)
        self._alloc(64)
        self.ids: list[str | None] = [None] * self.capacity
        self._id_json: list[str] = [""] * self.capacity
        self.slot_of: dict[str, int] = {}
        self._free: list[int] = list(range(self.capacity - 1, -1, -1))
        self.lease_texts: list[str | None] = [None] * self.capacity
        self.humans: dict[str, tuple[float, float, float, float, float]] = {}
        #: the κ nearest neighbours found last (by the last tick or by ``prepare``), for ρ
        self._neighbours: Neighbours | None = None
        #: counts changes of ``humans`` (the store persists them when it moved on)
        self.humans_version = 0
        # counters read by /metrics and /v1/metrics
        self.telemetry_total = 0
        self.telemetry_rejected = 0
        self.conflicts = 0
        self.conflicts_total = 0
        self.violations_total = 0
        self.hf = 0.0
        self.arrivals_total = 0
        #: leases over one cell: logged when they start, every 10 s while they last, and at the end
        self.overlapping = Persisting()
        #: the operators' constraints (``service.constraints.ConstraintBook``, set by the service)
        #: and the cells the active ones close (``airspace.leases.closures``)
        self.constraint_book = None
        self.closures = Closures(world)
        self._closures_of: tuple[int, tuple[str, ...]] = (-1, ())
        #: the tick the active constraints last changed (the operator stream sends them then)
        self.constraints_tick = 0
        #: leases from an open cell into a closed one (0 by construction; counted as a check)
        self.intrusions_total = 0
        #: with zones (``join_zones``): the boundary with the other owners; None: the whole map
        self.zones: ZoneLink | None = None
        #: with zones: slots whose fields changed since the last ``zone_fields``
        self._changed: set[int] = set()
        #: fear-aware routes (``airspace.route``) weighting the policy's preferences; None: off
        #: (the setting is 0, or the map is too large for a field per destination)
        self.route = route if route is not None and route.fear > 0 else None
        self.routes = (
            FearRoutes(world, route.fear, max_age=route.max_age, rebuild_limit=route.rebuild_limit)
            if self.route
            else None
        )
        if self.routes is not None and not self.routes.available:
            log.info(
                "fear-aware routes off: the map has %d free cells, more than the %d routes are built for",
                len(world.free_keys), ROUTE_CELL_LIMIT,
            )  # fmt: skip
            self.route = self.routes = None

    # --- slots -------------------------------------------------------------------------------

    def _alloc(self, capacity: int) -> None:
        old = getattr(self, "capacity", 0)
        self.capacity = capacity

        def grow(name: str, shape: tuple, fill, dtype) -> None:
            new = np.full((capacity, *shape), fill, dtype=dtype)
            if old:
                new[:old] = getattr(self, name)
            setattr(self, name, new)

        grow("pos", (3,), np.nan, np.float64)
        grow("vel", (3,), 0.0, np.float64)
        grow("tel_t", (), np.nan, np.float64)  # the UAV's own time of its last fix
        grow("tel_rx", (), np.nan, np.float64)  # when we accepted it
        grow("dest", (3,), np.nan, np.float64)
        grow("has_dest", (), False, bool)
        grow("mission_tick", (), 0, np.int64)
        grow("state", (), UAVState.PENDING, np.int8)
        grow("violations", (), 0, np.int64)
        grow("ack", (), -1, np.int64)  # lease version the last report acknowledged; -1: none given
        grow("flown", (), False, bool)  # has sent telemetry (not only a position at registration)
        grow("priority", (), 0, np.int64)  # right of way (F3548 priority: higher wins)
        grow("emergency", (), False, bool)  # declared: planned first, ahead of every priority
        grow("command", (), Command.NONE, np.int8)  # an operator's hold or land
        if old:
            self.leases.grow(capacity)
            self.contingencies.grow(capacity)
            self.ids.extend([None] * (capacity - old))
            self._id_json.extend([""] * (capacity - old))
            self.lease_texts.extend([None] * (capacity - old))
            self._free = list(range(capacity - 1, old - 1, -1)) + self._free

    def register(self, uav_id: str) -> int:
        if uav_id in self.slot_of:
            raise EngineError(409, "id", f"UAV {uav_id!r} is already registered")
        if len(self.slot_of) >= self.max_uavs:
            raise EngineError(409, "id", f"the airspace already has max_uavs = {self.max_uavs} UAVs")
        if not self._free:
            self._alloc(self.capacity * 2)
        slot = self._free.pop()
        self._touch(slot)
        self.ids[slot] = uav_id
        self._id_json[slot] = json.dumps(uav_id)
        self.slot_of[uav_id] = slot
        for name, value in (
            ("pos", np.nan), ("vel", 0.0), ("tel_t", np.nan), ("tel_rx", np.nan), ("dest", np.nan),
            ("has_dest", False), ("mission_tick", 0), ("state", UAVState.PENDING), ("violations", 0),
            ("ack", -1), ("flown", False), ("priority", 0), ("emergency", False), ("command", Command.NONE),
        ):  # fmt: skip
            getattr(self, name)[slot] = value
        self.leases.clear(slot)
        self.contingencies.restored(slot, np.zeros(3, np.int64), np.zeros(3, np.int64))
        self.lease_texts[slot] = None
        return slot

    def deregister(self, uav_id: str) -> None:
        slot = self.slot(uav_id)
        L = self.leases
        if L.kind[slot] != LeaseKind.NONE:  # the aircraft is still there until its lease lapses
            self._ghosts.append((L.lo[slot].copy(), L.hi[slot].copy(), int(L.tick[slot])))
        self.forget(uav_id)

    def release_silent(self, now: float, after: float) -> list[str]:
        """Free the space of every UAV that has sent nothing for more than ``after`` seconds (one
        that never reported: since the position it was registered with). Its lease ends, its
        cells stay reserved until that lease would have lapsed (the aircraft may still be there,
        as for a deregistered one), and it waits as ``pending``, registered and with its token,
        until its next report starts it again like a new one. Returns the ids released."""
        slots = np.flatnonzero(now - self.tel_rx[: self.capacity] > after)  # (NaN: holds nothing)
        if not len(slots):
            return []
        L = self.leases
        for slot in slots.tolist():
            if L.kind[slot] != LeaseKind.NONE:
                self._ghosts.append((L.lo[slot].copy(), L.hi[slot].copy(), int(L.tick[slot])))
        # (its lease versions are kept: the next lease it gets is newer than any it had)
        L.kind[slots] = LeaseKind.NONE
        self.contingencies.forget(slots.tolist())
        self.tel_rx[slots] = np.nan
        self.state[slots] = UAVState.PENDING
        self.flown[slots] = False
        self.ack[slots] = -1
        for slot in slots.tolist():
            self.lease_texts[slot] = None
        return [self.ids[s] for s in slots.tolist()]

    def slot(self, uav_id: str) -> int:
        slot = self.slot_of.get(uav_id)
        if slot is None:
            raise EngineError(404, "uav_id", f"unknown UAV {uav_id!r}")
        return slot

    # --- input ---------------------------------------------------------------------------------

    def check_position(self, p: tuple[float, float, float] | list[float], field: str) -> tuple[int, int, int]:
        """The cell of an ENU position, refusing positions outside the world or in a building."""
        x, y, z = p
        x, y, z = float(x), float(y), float(z)
        lo, hi, c, shape = self._lo_t, self._hi_t, self.world.cell, self._shape
        # the same arithmetic as World.cell_index, so the tick sees the very same cell
        cell = (math.floor((x - lo[0]) / c), math.floor((y - lo[1]) / c), math.floor((z - lo[2]) / c))
        if not (0 <= cell[0] < shape[0] and 0 <= cell[1] < shape[1] and 0 <= cell[2] < shape[2]):
            raise EngineError(
                422, field, f"({x:g}, {y:g}, {z:g}) is outside the world [{list(lo)}, {list(hi)})"
            )
        s0, s1, s2 = self._strides
        pad = self.world.pad
        if self._blocked[(cell[0] + pad) * s0 + (cell[1] + pad) * s1 + (cell[2] + pad) * s2]:
            raise EngineError(422, field, f"({x:g}, {y:g}, {z:g}) is in a cell occupied by a building")
        return cell

    def set_command(self, uav_ids: list[str], command: Command) -> None:
        """An operator's hold, land or (``Command.NONE``) resume, from the next tick."""
        slots = [self.slot(u) for u in uav_ids]
        self.command[slots] = command
        self._touch(*slots)

    def set_priority(self, uav_id: str, priority: int) -> None:
        if not 0 <= priority <= MAX_PRIORITY:
            raise EngineError(422, "priority", f"must lie in [0, {MAX_PRIORITY}], got {priority}")
        self.priority[self.slot(uav_id)] = priority
        self._touch(self.slot_of[uav_id])

    def set_emergency(self, uav_id: str, emergency: bool) -> None:
        self.emergency[self.slot(uav_id)] = emergency
        self._touch(self.slot_of[uav_id])

    def _touch(self, *slots: int) -> None:
        """With zones: these slots' fields go to the store with the next commit."""
        if self.zones is not None:
            self._changed.update(slots)

    def uavs_in(self, lo: np.ndarray, hi: np.ndarray) -> list[str]:
        """The UAVs whose last position lies in the box [lo, hi] (ENU metres)."""
        slots = np.array(list(self.slot_of.values()), dtype=np.int64)
        if not len(slots):
            return []
        return [self.ids[s] for s in slots[in_box(self.pos[slots], lo, hi)].tolist()]

    def check_open(self, cell: tuple[int, int, int], field: str, book=None) -> None:
        """Refuse (409) a cell an active constraint closes, naming the constraint (of ``book``:
        by default the engine's own)."""
        book = self.constraint_book if book is None else book
        if book is None:
            return
        entry = book.closing(int(self.world.key(np.array(cell))), time.time())
        if entry is not None:
            said = entry.record
            raise EngineError(409, field, f"inside constraint {said['id']!r} ({said['reason']})")

    def _update_closures(self, now: float) -> None:
        """The cells of the constraints active at ``now`` (rebuilt only when that set changed)."""
        book = self.constraint_book
        if book is None:
            return
        active = book.active(now)
        seen = (book.version, tuple(sorted(active)))
        if seen != self._closures_of:
            self.closures.update(active, {c: book.entries[c].keys for c in active})
            self.constraints_tick = self.tick
            self._closures_of = seen

    def ingest(
        self,
        uav_id: str,
        position: list[float],
        velocity: list[float],
        t: float | None,
        now: float | None = None,
        lease_version: int | None = None,
        registration: bool = False,
    ) -> None:
        """Accept one telemetry report (already converted to ENU); raises EngineError.

        ``lease_version``: the lease the UAV flies (see the module docstring).
        ``registration``: the position given when it was registered (its launch pad), not a
        report of its own: until it reports, a stale UAV's contingency volume does not grow."""
        now = time.time() if now is None else now
        try:
            slot = self.slot(uav_id)
            t = self.check_report(position, velocity, t, now)
            last = self.tel_t[slot]
            if t < last:
                raise EngineError(409, "t", f"t = {t} is older than the last accepted report ({last})")
            if lease_version is not None and self.leases.never_issued(slot, lease_version):
                raise EngineError(
                    422, "lease_version",
                    f"lease_version {lease_version} was never issued to {uav_id} (newest: "
                    f"{self.leases.newest(slot)})",
                )  # fmt: skip
        except EngineError:
            self.telemetry_rejected += 1
            raise
        self.pos[slot] = position
        self.vel[slot] = velocity
        self.tel_t[slot] = t
        self.tel_rx[slot] = now
        self.ack[slot] = -1 if lease_version is None else lease_version
        if not registration:  # (not `|=`: a numpy in-place or on one element costs ~1 µs)
            self.flown[slot] = True
        self.telemetry_total += 1
        x, y, z = position
        if self.leases.complies(slot, x, y, z, lease_version) is False:
            self.violations[slot] += 1
            self.violations_total += 1
            if self.violations[slot] in (1, 10, 100, 1000):  # a log line per decade, per UAV
                log.warning(
                    "UAV %s reported %s outside the lease it flies (version %s; tick %d); %d such "
                    "reports so far", uav_id, list(position), lease_version or "not named",
                    int(self.leases.tick[slot]), self.violations[slot],
                )  # fmt: skip

    def check_report(self, position: list[float], velocity: list[float], t: float | None, now: float):
        """What a telemetry report must be whatever the UAV's state: its speed within
        ``max_speed``, its position in the world and out of buildings, its fix not from the
        future. Returns its time (``now`` when it gives none); raises EngineError."""
        vx, vy, vz = velocity
        if vx * vx + vy * vy + vz * vz > self.max_speed**2:
            raise EngineError(
                422,
                "velocity",
                f"speed {math.sqrt(vx * vx + vy * vy + vz * vz):.3g} m/s exceeds "
                f"max_speed {self.max_speed:g} m/s",
            )
        self.check_position(position, "position")
        if t is None:
            return now
        if t > now + 5.0:
            raise EngineError(422, "t", f"t = {t} is {t - now:.1f} s in the future (clock skew?)")
        return t

    def set_destination(self, uav_id: str, position: list[float] | None) -> None:
        slot = self.slot(uav_id)
        self._touch(slot)
        if position is None:
            self.has_dest[slot] = False
            self.dest[slot] = np.nan
            return
        cell = self.check_position(position, "position")
        # the model's destinations are cells: aim at the centre of the one that holds the point
        self.dest[slot] = self.world.cell_centre(np.array(cell))
        self.has_dest[slot] = True
        self.mission_tick[slot] = self.tick

    def add_pedestrians(self, feed: str, batch: list[tuple[str, float, float, float, float]], ttl: float,
                        now: float | None = None) -> int:  # fmt: skip
        """batch: (id, x, y, vx, vy) in ENU; returns the number of live pedestrians."""
        now = time.time() if now is None else now
        self.check_pedestrians(batch, ttl)
        keys = [f"{feed}/{pid}" for pid, *_ in batch]
        new = len(set(keys) - self.humans.keys())
        if len(self.humans) + new > self.max_pedestrians:
            raise EngineError(
                422,
                "pedestrians",
                f"{new} new pedestrians would exceed max_pedestrians {self.max_pedestrians}",
            )
        expires = now + ttl
        for key, (_, x, y, vx, vy) in zip(keys, batch, strict=True):
            self.humans[key] = (x, y, vx, vy, expires)
        self.humans_version += 1
        return len(self.humans)

    def check_pedestrians(self, batch: list[tuple[str, float, float, float, float]], ttl: float) -> None:
        """What a pedestrian batch must be whatever is live: its TTL within ``pedestrian_ttl_max``,
        each on the world's footprint and slower than 10 m/s; raises EngineError."""
        if ttl > self.pedestrian_ttl_max:
            raise EngineError(
                422, "ttl", f"ttl {ttl:g} s exceeds pedestrian_ttl_max {self.pedestrian_ttl_max:g}"
            )
        lo, hi = self._lo_t, self._hi_t
        for i, (_, x, y, vx, vy) in enumerate(batch):
            if not (lo[0] <= x < hi[0] and lo[1] <= y < hi[1]):
                raise EngineError(
                    422, f"pedestrians.{i}.position", f"({x:g}, {y:g}) is outside the world's footprint"
                )
            if vx * vx + vy * vy > 100.0:
                raise EngineError(422, f"pedestrians.{i}.velocity", "a pedestrian faster than 10 m/s")

    # --- the tick ------------------------------------------------------------------------------

    def step(self, now: float | None = None, publish: bool = True) -> TickResult:
        """One tick at wall time ``now``: leases for every UAV that has reported.

        With ``publish=False`` the new lease texts are only returned; ``publish(result)`` makes
        them the current ones (the service does that once the store has them)."""
        t0 = time.perf_counter()
        now = time.time() if now is None else now
        self.tick += 1
        tick = self.tick
        world, batch, L = self.world, self.batch, self.leases
        self._expire_humans(now)
        self._update_closures(now)

        ids = np.flatnonzero(~np.isnan(self.tel_rx[: self.capacity]))
        n = len(ids)
        if n == 0:
            self.conflicts = 0
            self.hf = 0.0
            if self.overlapping.seen(now, tick, False) == "end":
                self._overlaps_ended()
            none = np.zeros((0, 3), np.int64)
            snaps = self._publish_zones(tick, ids, none, none, none, none, [])
            return TickResult(tick, now, ids, [], [], (time.perf_counter() - t0) * 1e3, 0, snaps)
        tel = self.pos[ids]
        cells = world.cell_index(tel)
        kind_was = L.kind[ids]
        last_tick = (kind_was == LeaseKind.NORMAL) & (L.tick[ids] == tick - 1)
        ack = self.ack[ids]
        # the contract (the client rule): a UAV that reported inside the lease it names flies that
        # lease's far cell before the lease lapses and holds there until it adopts a newer one
        # (which it does only from inside it): plan it from there (telemetry lags by up to a
        # report period, so the report itself may show it anywhere in the lease)
        named, named_far = L.named_far(ids, ack, tel)
        # a UAV whose report names an older lease than the one just issued (it does not fly the
        # new one yet) gets the same lease again unchanged, if it will be inside it: its cells stay
        # reserved until it has it; so does one that has not reported since the issue without
        # naming leases (a legacy client: any report after the issue counts as having it)
        origin = np.where(named[:, None], named_far, cells)
        silent = last_tick & np.all((origin >= L.lo[ids]) & (origin < L.hi[ids]), axis=1)
        silent &= np.where(ack >= 0, ack < L.version[ids], self.tel_rx[ids] <= L.issued[ids])
        legacy = (ack < 0) & last_tick & np.all((cells >= L.lo[ids]) & (cells < L.hi[ids]), axis=1)
        cells = np.where((named & ~silent)[:, None], named_far, cells)
        compliant = named | silent | legacy
        cells[silent | (legacy & ~named)] = L.far[ids[silent | (legacy & ~named)]]
        pos = np.where(compliant[:, None], world.cell_centre(cells), tel)
        keys = world.key(cells)
        fresh = self.timing.fresh(self.tel_rx[ids], now)
        me = np.arange(n)
        res = self.reservations

        closures = self.closures
        try:
            # cells of active constraints are closed to everyone (its own lease's cells excepted:
            # they are held for it below, and it is led out from there)
            if len(closures.keys):
                res.hold(closures.keys, Reservations.CLOSED)
            zl = self.zones
            if zl is not None:  # the other zones' leases, and the boundary cells they may take
                self._hold_boundary(zl, tick, res)
            # cells of every still-valid lease stay reserved for its holder
            held = L.held(ids, tick, self.timing)
            hlo, hhi = L.lo[ids], L.hi[ids]
            small = held & small_box(hlo, hhi)
            res.hold_small(world.key(hlo[small]), world.key(hhi[small] - 1), me[small])
            cont_cells = self.contingencies.cells
            big = np.flatnonzero(held & ~small)
            if len(big):  # (contingency volumes' cells are cached: one write for all)
                is_cont = (kind_was[big] == LeaseKind.CONTINGENCY).tolist()
                parts = [
                    ck if c and (ck := cont_cells.get(s)) is not None else cuboid_keys(world, hlo[i], hhi[i])
                    for i, s, c in zip(big.tolist(), ids[big].tolist(), is_cont, strict=True)
                ]
                res.hold(np.concatenate(parts), np.repeat(big, [len(p) for p in parts]))
            self._ghosts = [g for g in self._ghosts if self.timing.held(np.int64(g[2]), tick)]
            for glo, ghi, _ in self._ghosts:
                res.hold(cuboid_keys(world, glo, ghi), Reservations.NOBODY)  # every UAV keeps out

            # broken rules: two UAVs in one cell, or a UAV inside another's valid lease
            inside = res.holder(keys)
            # in a cell another's valid lease holds (a closed cell is no one's: it is led out)
            conflict = (inside != -1) & (inside != me) & (inside != Reservations.CLOSED)
            conflict &= inside != CONTESTED  # (a boundary cell another zone may take: no one's yet)
            # two in one cell: one keeps it, the cell's holder if that is one of them (the one
            # that broke no rule), else the first in slot order; the others are in conflict
            order = np.lexsort((conflict, keys))
            dup = np.flatnonzero(keys[order][1:] == keys[order][:-1])
            conflict[order[dup + 1]] = True

            # a contingency lasts until a report names it (or a newer lease): one naming an older
            # lease may be older than the contingency, and by then the UAV may fly the contingency
            # to its target; without lease_version (a legacy client), or naming none (0: it flies
            # no lease, so it is where it reports), any fresh report ends it
            recovering = fresh & (kind_was == LeaseKind.CONTINGENCY) & (ack >= 1) & (ack < L.version[ids])
            stale = ~fresh | recovering
            stale_at = np.flatnonzero(stale)
            if len(stale_at):
                occ = self._occ
                occ[keys] = me  # where every UAV is now (growth keeps out of it)
                try:
                    cont = self.contingencies
                    budget = [cont.budget]
                    kinds = kind_was[stale_at].tolist()
                    for i, slot, k in zip(stale_at.tolist(), ids[stale_at].tolist(), kinds, strict=True):
                        if k == LeaseKind.CONTINGENCY and slot not in cont.todo and slot in cont.cells:
                            continue  # grown already, and held above as the lease it holds
                        if k == LeaseKind.NONE:
                            cont.restored(slot, cells[i], cells[i])  # no lease: its cell
                        just = k != LeaseKind.CONTINGENCY
                        cont.volume(slot, i, cells[i], just, bool(self.flown[slot]), res, occ, budget)
                finally:
                    reset(occ, [keys], -1)
            # the conflicting UAVs' cells are nobody else's to enter either
            for i in np.flatnonzero(conflict & fresh):
                res.hold(keys[i : i + 1], i)

            vel = self.vel[ids]
            has_dest = self.has_dest[ids]
            dest = np.where(has_dest[:, None], self.dest[ids], pos)
            arrived = has_dest & np.all(world.cell_index(dest) == cells, axis=1)
            hpos, hvel = self._human_arrays()
            fixed = stale | conflict | silent
            # (one placed at registration holds until it reports: nobody flies its lease before)
            movable = fresh & ~conflict & ~silent & ~recovering & self.flown[ids]
            if zl is not None:  # on a boundary, only from a cell of its lease (the others saw it)
                inside_last = L.tick[ids] == tick - 1
                inside_last &= np.all((cells >= L.lo[ids]) & (cells < L.hi[ids]), axis=1)
                astray = ~zl.frontier.owns(cells) | (zl.frontier.in_ring(keys) & ~inside_last)
                fixed |= astray
                movable &= ~astray
            plan = movable & has_dest & ~arrived
            # a UAV in a closed cell is led out (whether it has a destination or not)
            leaving = np.flatnonzero(movable & closures.closed(keys)) if len(closures.keys) else me[:0]
            # then operators' commands (a UAV led out of a constraint obeys once it is out)
            cmd = self.command[ids]
            commanded = movable & (cmd != Command.NONE)
            commanded[leaving] = False
            plan &= ~commanded
            landing = np.flatnonzero(commanded & (cmd == Command.LAND))
            below = keys[landing] + world.action_offsets[DOWN]
            ground = world.blocked[below] | closures.closed(below)  # a roof, the ground, or closed below
            landed, landing = landing[ground], landing[~ground]
            # only the policy reads ρ; the neighbours found before (by ``prepare``) are reused
            # wherever they still hold
            rho, self._neighbours = repulsion_update(
                self._neighbours, ids, pos, self.policy.fleet_size - 1, DEFAULT_PARAMS.distance_floor, plan
            )  # fmt: skip
            # an emergency flies the direct way; the free cells of its next ``CLEAR_AHEAD`` are
            # reserved for it, and UAVs in them are made to leave (they hover only if they cannot)
            emergency = np.flatnonzero(plan & self.emergency[ids])
            first_move, clearing = {}, np.zeros(n, dtype=bool)
            if len(emergency):
                self._occ[keys] = me
                try:
                    for i in emergency.tolist():
                        goal = int(world.key(world.cell_index(dest[i])))
                        path = direct_path(world, int(keys[i]), goal, CLEAR_AHEAD, closures.closed_grid)
                        if not path:
                            continue
                        first_move[i] = path[0][1]
                        ahead = np.array([k for k, _ in path], dtype=np.int64)
                        holder, there = res.holder(ahead), self._occ[ahead]
                        res.hold(ahead[(holder == -1) & (there < 0)], i)
                        clearing[there[(there >= 0) & (there != i)]] = True
                finally:
                    reset(self._occ, [keys], -1)
            # moves into cells reserved for another UAV are off the table, for policy and shield
            reserved = res.moves_into_others(keys, world.action_offsets, me)
            if len(closures.keys):  # no move into a closed cell, not even one of its own lease
                reserved |= closures.closed(keys[:, None] + world.action_offsets)
                reserved[:, HOVER] = False
            if len(leaving):  # outward moves only: into closed cells nearer the outside, or out
                outward = closures.outward(keys[leaving], world.action_offsets)
                held_by = res.holder(keys[leaving, None] + world.action_offsets)
                mine = held_by == me[leaving, None]  # (its own lease's cells: held by it, not CLOSED)
                taken = (held_by != -1) & ~mine & (held_by != Reservations.CLOSED)
                reserved[leaving] = taken | ~outward
            obs = observe(
                self.policy.spec, batch, pos[None], vel[None], dest[None], hpos[None], hvel[None],
                self.policy.fleet_size, rho=rho[None], reserved=reserved[None],
            )  # fmt: skip
            mask = obs.action_mask[0]
            prefs = np.zeros((n, NUM_ACTIONS), dtype=np.float32)
            prefs[:, HOVER] = 1.0
            chosen = np.flatnonzero(plan)
            if len(chosen) and len(closures.boxes) and self.policy.spec == "pharos-v1":
                # active constraints count in the building potential features like buildings
                obs.obs[0, chosen, 24:30] += closures.potential_differences(
                    keys[chosen], DEFAULT_PARAMS.apf_radius
                )
            if len(chosen):
                prefs[chosen] = self.policy(obs.obs[0, chosen], mask[chosen])
            routed = np.setdiff1d(chosen, leaving) if len(leaving) else chosen  # (led out: below)
            if (
                len(routed) and self.routes is not None
            ):  # the fear-aware routes, the policy's ranking under them
                goals = world.key(world.cell_index(dest[routed]))
                closed = closures.closed_grid if len(closures.keys) else None
                costs = self.routes.costs(keys[routed], goals, hpos, hvel, closed)
                prefs[routed] = route_preferences(
                    costs, self.route.sharpness, prefs[routed], self.route.temper
                )
            age = np.minimum(tick - self.mission_tick[ids] + 1, PRIORITY_STEP - 1).astype(np.float64)
            # (priority counts for every UAV that may move, on a mission or not; age only on one)
            priority = np.where(movable, self.priority[ids] * PRIORITY_STEP + np.where(plan, age, 0.0), 0.0)
            priority[self.emergency[ids] & plan] += EMERGENCY_PRIORITY
            for i, a in first_move.items():  # first the direct way; if it is taken, the policy's next
                prefs[i, a] = prefs[i].max() + 1.0
            # (the stale, conflicting and unacknowledged stay as they are; so do the commanded)
            clearing &= ~fixed & ~commanded
            if clearing.any():  # out of an emergency's way: any move first, hovering last
                prefs[clearing] = np.where(mask[clearing], np.maximum(prefs[clearing], 1e-3), 0.0)
                prefs[clearing, HOVER] = 1e-6
            if len(landing):  # straight down (the shield keeps it there if the cell below is taken)
                prefs[landing, DOWN] = 1.0
                prefs[landing, HOVER] = 1e-6
            priority[commanded] = COMMANDED_PRIORITY
            if len(leaving):
                # the shortest way out, the move nearest its destination first; ahead of everyone
                # planned (it may push them), behind the stale and conflicting
                after = world.cell_centre(cells[leaving, None] + ACTIONS) - dest[leaving, None]
                prefs[leaving] = np.where(
                    mask[leaving], 1.0 / (1.0 + np.sqrt(np.sum(after * after, -1))), 0.0
                )
                prefs[leaving, HOVER] = 1e-6
                priority[leaving] = LEAVING_PRIORITY + priority[leaving]
            priority[fixed] = TOP_PRIORITY
            result = shield(
                batch, cells[None], prefs[None], priority[None], hpos[None], hvel[None], observation=obs
            )
        finally:
            res.clear()

        actions = result.actions[0]
        step = ACTIONS[actions].astype(np.int64)
        lo, hi = move_box(cells, cells + step)
        kind = np.where(conflict & fresh, LeaseKind.CONFLICT, LeaseKind.NORMAL).astype(np.int8)
        st = np.where(has_dest, np.where(arrived, UAVState.ARRIVED, UAVState.ACTIVE), UAVState.IDLE)
        st = st.astype(np.int8)
        st[commanded & (cmd == Command.HOLD)] = UAVState.HELD
        st[landing] = UAVState.LANDING
        st[landed] = UAVState.LANDED
        st[conflict] = UAVState.CONFLICT
        kind[stale] = LeaseKind.CONTINGENCY
        st[stale] = UAVState.STALE
        lo[stale] = self.contingencies.lo[ids[stale]]
        hi[stale] = self.contingencies.hi[ids[stale]]
        actions = np.where(stale, HOVER, actions)
        far = cells + ACTIONS[actions].astype(np.int64)
        going_on = stale & (kind_was == LeaseKind.CONTINGENCY)  # keeps the target it was given
        far[going_on] = L.far[ids[going_on]]
        keep = silent & fresh
        lo[keep] = L.lo[ids[keep]]
        hi[keep] = L.hi[ids[keep]]
        actions[keep] = L.action[ids[keep]]
        far[keep] = cells[keep]

        overlaps = self._check(lo, hi, ids, kind, now)
        if len(closures.keys):
            far_keys = world.key(far)
            into = ~closures.closed(keys) & closures.closed(far_keys) & ~stale
            if into.any():
                self.intrusions_total += int(into.sum())
                log.error("tick %d: %d lease(s) lead into a closed cell (UAVs %s)", tick, int(into.sum()),
                          [self.ids[s] for s in ids[into][:5].tolist()])  # fmt: skip
        newly_arrived = arrived & (self.state[ids] == UAVState.ACTIVE)
        self.arrivals_total += int(newly_arrived.sum())
        if zl is not None:  # versions unique across owners: the tick, then the owner's zone
            L.version_seq = max(L.version_seq, (tick << 32) | (zl.version_base << 20))
        L.issue(ids, tick, now, lo, hi, far, kind, actions)
        self.state[ids] = st
        self.contingencies.follow(ids[~stale], lo[~stale], hi[~stale])
        valid_until = self.timing.valid_until(now)
        texts = self.writer.texts(
            tick, now, valid_until, [self._id_json[s] for s in ids.tolist()], L.version[ids].tolist(),
            kind.tolist(), actions.tolist(), lo, hi, far,
        )  # fmt: skip

        fear = obs.humans.fear_features[0, :, 0]
        self.hf = human_fear(float(fear.sum()), len(hpos))
        self.window.add(keys, self.hf)
        uav_ids = [self.ids[s] for s in ids.tolist()]
        snaps = self._publish_zones(tick, ids, cells, lo, hi, far, texts)
        result = TickResult(tick, now, ids, uav_ids, texts, (time.perf_counter() - t0) * 1e3, overlaps, snaps)
        if publish:
            self.publish(result)
        return result

    def prepare(self) -> float:
        """Between ticks (optional: the service calls it after the fan-out), find the neighbours
        the next tick's ρ will need, on the guess that every UAV holding a normal lease of this
        tick reports inside it, so the next tick plans it from the lease's far cell. The next
        tick searches again only where the guess was wrong (see ``repulsion_update``), so this
        takes the κ-nearest-neighbour search out of the tick. Returns the milliseconds taken."""
        t0 = time.perf_counter()
        ids = np.flatnonzero(~np.isnan(self.tel_rx[: self.capacity]))
        if len(ids) < 2:
            return 0.0
        world, L = self.world, self.leases
        cells = world.cell_index(self.pos[ids])
        held = (L.kind[ids] == LeaseKind.NORMAL) & (L.tick[ids] == self.tick)
        cells[held] = L.far[ids[held]]
        pos = np.where(held[:, None], world.cell_centre(cells), self.pos[ids])
        dest = self.dest[ids]
        wanted = self.has_dest[ids] & self.flown[ids]
        wanted[wanted] &= np.any(world.cell_index(dest[wanted]) != cells[wanted], axis=1)  # not there
        _, self._neighbours = repulsion_update(
            self._neighbours, ids, pos, self.policy.fleet_size - 1, DEFAULT_PARAMS.distance_floor, wanted
        )  # fmt: skip
        return (time.perf_counter() - t0) * 1e3

    def publish(self, result: TickResult) -> None:
        """Make a tick's leases the current ones (what GET .../lease and new sockets see)."""
        texts, ids = self.lease_texts, self.ids
        for s, uav, text in zip(result.slots.tolist(), result.uav_ids, result.texts, strict=True):
            if ids[s] == uav:
                texts[s] = text

    # --- zones ---------------------------------------------------------------------------------

    def join_zones(self, frontier: Frontier) -> None:
        """Tick only the zones of ``frontier`` (other owners tick the rest): from now on the
        engine reads their snapshots (``receive``) and publishes its own (``TickResult.snapshots``)."""
        self.zones = ZoneLink(frontier)
        world = self.world
        self.contingencies.allowed = lambda keys: self.zones.frontier.owns(world.key_to_index(keys))

    def leave_zones(self) -> None:
        """It ticks no zone any more (every UAV forgotten first): back to no boundary at all."""
        self.zones = None
        self.contingencies.allowed = None

    def receive(self, snapshot: ZoneSnapshot) -> list[str]:
        """A neighbouring zone's snapshot, before the next tick: takes over the UAVs handed to
        this owner's zones; returns their ids."""
        if self.zones is None:
            raise RuntimeError("the engine ticks the whole map: it has no neighbours")
        if snapshot.tick > self.tick:  # (its handoffs are planned in its tick: not ours yet)
            raise ValueError(f"a snapshot of tick {snapshot.tick}, after this engine's last ({self.tick})")
        taken = []
        for record in self.zones.receive(snapshot, self.slot_of):
            try:
                self.adopt(record)
            except EngineError as exc:  # (e.g. max_uavs: its sender keeps it, and its box held)
                log.error("cannot take over UAV %s from zone %d: %s", record["id"], snapshot.zone, exc)
                continue
            taken.append(record["id"])
        return taken

    def adopt(self, record: dict) -> int:
        """Take over a UAV another owner handed over (``ZoneLink.record``), with the lease it
        crossed under: it is inside that lease's box, and holds there until its next lease."""
        uav = record["id"]
        tel = record["telemetry"]
        telemetry = None
        if tel is not None:
            t = tel["t"]
            telemetry = {**tel, "t": math.nan if t is None else t}
        slot = self.restore_uav(
            uav, destination=record["destination"], mission_tick=record["mission_tick"],
            telemetry=telemetry, lease_text=record["lease"],
        )  # fmt: skip
        self.priority[slot] = record["priority"]
        self.emergency[slot] = record["emergency"]
        self.command[slot] = record["command"]
        self.ack[slot] = record["ack"]
        self.violations[slot] = record["violations"]
        self.flown[slot] = record["flown"]
        self.zones.adopted_now(uav, record["version"], self.tick)
        self._touch(slot)
        return slot

    def _hold_boundary(self, zl: ZoneLink, tick: int, res: Reservations) -> None:
        """Before this owner's UAVs are held: the neighbours' leases of the tick before (and
        the boxes of UAVs handed over, still unconfirmed) as nobody's to enter, and the boundary
        cells another zone may take in this tick as contested."""
        flo, fhi, fzone, mine = zl.foreign_boxes(tick, self.slot_of)
        plo, phi, pfar = zl.pending_boxes()
        los, his, zones = [flo, plo], [fhi, phi], [fzone, self.zones.tiling.zone_of_cells(pfar)]
        last = zl.last
        if last is not None and last.tick == tick - 1:
            los.append(last.lo)
            his.append(last.hi)
            zones.append(last.zone)
        lo, hi, zone = np.concatenate(los), np.concatenate(his), np.concatenate(zones)
        res.hold(zl.frontier.contested(lo, hi, zone, zl.unknown(tick)), CONTESTED)
        others = np.concatenate([flo[~mine], plo]), np.concatenate([fhi[~mine], phi])
        if len(others[0]):
            world = self.world
            res.hold(np.concatenate([cuboid_keys(world, a, b) for a, b in zip(*others, strict=True)]),
                     Reservations.NOBODY)  # fmt: skip

    def _publish_zones(self, tick: int, ids: np.ndarray, cells: np.ndarray, lo: np.ndarray,
                       hi: np.ndarray, far: np.ndarray, texts: list[str]) -> list[ZoneSnapshot]:  # fmt: skip
        """With zones, after a tick: hand over the UAVs whose far cell left this owner's zones
        (they keep the lease just issued, sent as usual) and build the snapshots."""
        zl = self.zones
        if zl is None:
            return []
        leaving = ~zl.frontier.owns(far) if len(far) else np.zeros(0, bool)
        for i in np.flatnonzero(leaving).tolist():
            slot = int(ids[i])
            uav = self.ids[slot]
            zl.hand_over(uav, self._handoff_fields(slot), texts[i], int(self.leases.version[slot]), tick,
                         lo[i], hi[i], far[i], cells[i])  # fmt: skip
            self.forget(uav)
        stay = ~leaving
        names = [self.ids[s] for s in ids[stay].tolist()]
        return zl.snapshots(tick, names, lo[stay], hi[stay], far[stay])

    def zone_fields(self, slots: np.ndarray, tick: int, also=()) -> dict[str, str]:
        """The fields (``_handoff_fields``, JSON) of those of ``slots`` due in a zone's stored
        state at ``tick``: changed since (``_changed``), their turn (every ``FIELDS_EVERY``), or
        in ``also``."""
        due = set(slots[slots % FIELDS_EVERY == tick % FIELDS_EVERY].tolist()) | set(also)
        here = set(slots.tolist())
        changed = {s for s in self._changed if self.ids[s] is not None}
        self._changed = changed - here  # (not leased in this tick: written with its first lease)
        fields = self._handoff_fields
        return {self.ids[s]: json.dumps(fields(s), separators=(",", ":")) for s in due | (changed & here)}

    def _handoff_fields(self, slot: int) -> dict:
        has_tel = not math.isnan(self.tel_rx[slot])
        t = float(self.tel_t[slot])
        return {
            "destination": self.dest[slot].tolist() if self.has_dest[slot] else None,
            "mission_tick": int(self.mission_tick[slot]),
            "priority": int(self.priority[slot]),
            "emergency": bool(self.emergency[slot]),
            "command": int(self.command[slot]),
            "ack": int(self.ack[slot]),
            "violations": int(self.violations[slot]),
            "flown": bool(self.flown[slot]),
            "telemetry": {
                "position": self.pos[slot].tolist(),
                "velocity": self.vel[slot].tolist(),
                "t": None if math.isnan(t) else t,
                "received_at": float(self.tel_rx[slot]),
            }
            if has_tel
            else None,
        }

    def forget(self, uav_id: str) -> None:
        """Free the UAV's slot, keeping nothing of it: ``deregister`` (which keeps its lease as a
        ghost first), a handoff (its box stays held in the outbox) and an owner giving up a zone
        (its new owner has it)."""
        slot = self.slot_of.pop(uav_id)
        self.contingencies.forget([slot])
        self.ids[slot] = None
        self.lease_texts[slot] = None
        self.leases.kind[slot] = LeaseKind.NONE
        self.tel_rx[slot] = np.nan
        self._free.append(slot)

    def _check(self, lo: np.ndarray, hi: np.ndarray, ids: np.ndarray, kind: np.ndarray, now: float) -> int:
        """Independent check of this tick's leases: cells covered twice, or blocked or outside."""
        cells = self.contingencies.cells
        cover = check_cover(self.world, lo, hi, lambda j: cells.get(int(ids[j])), self._cover)
        self.conflicts = cover.overlaps
        self.conflicts_total += cover.overlaps
        logged = self.overlapping.seen(now, self.tick, bool(cover.overlaps or cover.bad))
        if logged in ("start", "still"):
            names = [f"{self.ids[ids[j]]} ({KIND_LABELS[kind[j]]})" for j in cover.who[:8]]
            building = ", a lease meets a building" if cover.bad else ""
            again = "" if logged == "start" else f"still (in {self.overlapping.ticks} ticks since tick " \
                f"{self.overlapping.first_tick}): "  # fmt: skip
            log.error(
                "tick %d: %s%d cells covered by two leases%s: %s (a UAV reported in another's cell or lease)",
                self.tick, again, cover.overlaps, building, ", ".join(names),
            )  # fmt: skip
        elif logged == "end":
            self._overlaps_ended()
        return cover.overlaps

    def _overlaps_ended(self) -> None:
        o = self.overlapping
        log.warning(
            "tick %d: no cell covered twice since tick %d (overlaps in %d ticks from tick %d)",
            self.tick, o.last_tick, o.ticks, o.first_tick,
        )  # fmt: skip

    def restore_uav(
        self,
        uav_id: str,
        *,
        destination: list[float] | None = None,
        mission_tick: int = 0,
        telemetry: dict | None = None,
        lease_text: str | None = None,
    ) -> int:
        """Take back a UAV a previous run knew (from the store): its registration, destination,
        last telemetry (``position``, ``velocity``, ``t``, ``received_at``) and last lease.

        With a lease, the UAV is where the lease takes it, not where its stored telemetry (up to
        telemetry_persist_ticks old) put it: by the client rule a UAV that kept to its leases
        is inside the last one by now (it adopted it and flew it, or still holds at the far cell
        of the one before, which the last one contains), and holds there once it lapses. Its
        contingency volume is that lease and points at its far cell."""
        slot = self.register(uav_id)
        if destination is not None:
            self.dest[slot] = destination
            self.has_dest[slot] = True
            self.mission_tick[slot] = mission_tick
        if telemetry is not None:
            self.pos[slot], self.vel[slot] = telemetry["position"], telemetry["velocity"]
            self.tel_t[slot], self.tel_rx[slot] = telemetry["t"], telemetry["received_at"]
            self.flown[slot] = True  # (whether it came from a registration is not stored)
        if lease_text is not None:
            self.restore_lease(slot, lease_text)
            self.pos[slot] = self.world.cell_centre(self.leases.far[slot])
            self.vel[slot] = 0.0
            if telemetry is None:  # leased before its telemetry was first stored (its own clock's
                # time of that is unknown: tel_t stays NaN, so no report of it is "older")
                self.tel_rx[slot] = float(self.leases.issued[slot])
                self.flown[slot] = True
        return slot

    def restore_pedestrian(
        self, key: str, position: list[float], velocity: list[float], expires_at: float
    ) -> None:
        self.humans[key] = (*position, *velocity, expires_at)
        self.humans_version += 1

    def resume_at(self, tick: int) -> None:
        """Carry on counting ticks from a previous run's last one (lease ticks stay increasing)."""
        self.tick = int(tick)

    def restore_lease(self, slot: int, text: str) -> None:
        """Take back a lease a previous run issued (from the store)."""
        d = json.loads(text)
        L = self.leases
        L.restore(slot, d)
        self.contingencies.restored(slot, L.lo[slot], L.hi[slot])  # a restart does not grow it again
        if d["kind"] == LeaseKind.CONTINGENCY.label:
            self.state[slot] = UAVState.STALE
        self.lease_texts[slot] = text

    # --- humans --------------------------------------------------------------------------------

    def _expire_humans(self, now: float) -> None:
        gone = [k for k, h in self.humans.items() if h[4] <= now]
        for k in gone:
            del self.humans[k]
        if gone:
            self.humans_version += 1

    def _human_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.humans:
            return np.zeros((0, 2)), np.zeros((0, 2))
        a = np.array(list(self.humans.values()), dtype=np.float64)
        return a[:, 0:2], a[:, 2:4]

    # --- views ---------------------------------------------------------------------------------

    def lease_text(self, slot: int) -> str | None:
        """The current lease message (JSON) of ``slot``, as sent to its socket; None before one."""
        return self.lease_texts[slot]

    def lease_dict(self, slot: int) -> dict | None:
        text = self.lease_texts[slot]
        if text is None:
            return None
        d = json.loads(text)
        d.pop("type")
        return d

    def uav_view(self, slot: int, now: float) -> dict:
        has_tel = not math.isnan(self.tel_rx[slot])
        return {
            "id": self.ids[slot],
            "state": STATE_LABELS[self.state[slot]],
            "position": self.pos[slot].tolist() if has_tel else None,
            "velocity": self.vel[slot].tolist() if has_tel else None,
            "destination": self.dest[slot].tolist() if self.has_dest[slot] else None,
            "telemetry_age": round(now - self.tel_rx[slot], 3) if has_tel else None,
            "lease": self.lease_dict(slot),
            "violations": int(self.violations[slot]),
            "priority": int(self.priority[slot]),
            "emergency": bool(self.emergency[slot]),
            "command": COMMAND_LABELS[self.command[slot]],
        }

    def uav_columns(self, slots: np.ndarray, now: float) -> tuple[np.ndarray, list[str], list[str]]:
        """The given slots' (n, len(UAV_COLUMNS)) numbers (NaN where unknown), state and lease
        kind labels: a view of every UAV each tick in array code (``uav_view`` builds a dict and
        parses a lease per UAV)."""
        L = self.leases
        leased = (L.kind[slots] != LeaseKind.NONE)[:, None]
        lo, hi = L.metres(L.lo[slots], L.hi[slots])
        has_tel = ~np.isnan(self.tel_rx[slots])[:, None]
        m = np.concatenate(
            [
                np.where(has_tel, np.round(self.pos[slots], 2), np.nan),
                np.where(has_tel, np.round(self.vel[slots], 2), np.nan),
                np.where(leased, lo, np.nan),
                np.where(leased, hi, np.nan),
                L.version[slots, None].astype(np.float64),
                np.where(self.has_dest[slots, None], np.round(self.dest[slots], 2), np.nan),
                np.round(now - self.tel_rx[slots, None], 2),
                self.violations[slots, None].astype(np.float64),
            ],
            axis=1,
        )
        state = [STATE_LABELS[x] for x in self.state[slots].tolist()]
        kind = [KIND_LABELS[x] for x in L.kind[slots].tolist()]
        return m, state, kind

    def pedestrian_records(self) -> dict[str, dict]:
        """The live pedestrians as the store keeps them."""
        return {
            k: {"position": [h[0], h[1]], "velocity": [h[2], h[3]], "expires_at": h[4]}
            for k, h in self.humans.items()
        }

    def counts_by_state(self) -> dict[str, int]:
        used = [s for s in self.slot_of.values()]
        counts = np.bincount(self.state[used], minlength=len(UAVState)) if used else np.zeros(len(UAVState))
        return {name: int(c) for name, c in zip(STATE_LABELS, counts, strict=True)}
