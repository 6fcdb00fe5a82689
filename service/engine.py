"""The tick engine: the live airspace state and the 10 Hz decision loop.

Every tick: the UAVs with telemetry → ``airspace.observe`` for all of them → one batched
onnxruntime call for those on a mission → ``airspace.shield`` → one lease per UAV. The hot state
lives in arrays indexed by slot; the store is where it survives a restart.

Lease rules (beyond SPEC.md's single step, because real telemetry lags):

* A lease is valid for ``lease_ticks`` tick periods (default 2), and while it is valid its cells
  stay reserved for its holder: no other UAV's new lease may target them. So every two leases
  that are valid at the same moment are disjoint, provided each UAV stays inside its own lease.
* A UAV without telemetry for ``stale_ticks`` ticks is *stale*: its lease becomes a contingency
  volume — its last lease, grown once on each face by up to ``contingency_margin`` metres into
  cells that nothing else holds — which everyone else avoids until it reports again.
  (One registered at a position that has not reported yet holds just its cell, and is not
  planned to move until it reports: it is known to be where it was put.)
* A UAV reported in another UAV's cell or inside another's valid lease broke the rules: it gets
  a hold lease of kind ``conflict``, is counted and logged; the overlap is never hidden.
* A UAV that reported inside its last lease is planned from that lease's far cell (it gets
  there by the end of the step). One that has not reported since the lease was issued, or whose
  report acknowledges an older lease (``lease_version``: the newest it has received, so it may
  not have started the move yet), gets the same lease again, so its cells stay reserved until it
  has the lease; without ``lease_version`` a report after the issue counts as having it.
* A report is a *violation* if it lies outside the lease it names and the one before that, of
  whatever kind (it flies the named one from where the one before left it) or, naming none,
  outside the UAV's three newest leases (it may not have received the newest one or two). One
  naming a lease older than the four newest was delayed on its way and is not checked.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from airspace.observation import Neighbours, observe, repulsion_update
from airspace.params import ACTION_NAMES, ACTIONS, DEFAULT_PARAMS, HOVER, NUM_ACTIONS
from airspace.shield import shield
from airspace.world import World, WorldBatch
from policy_export.runtime import Policy

log = logging.getLogger("pharos.engine")

KIND_NONE, KIND_NORMAL, KIND_CONTINGENCY, KIND_CONFLICT = 0, 1, 2, 3
KIND_NAMES = ("none", "normal", "contingency", "conflict")
STATES = ("pending", "idle", "active", "arrived", "stale", "conflict")
PENDING, IDLE, ACTIVE, ARRIVED, STALE, CONFLICT = range(6)
HF_SCALE = 25.0  # the paper's unit of h.f. (evaluation.runner)
TOP_PRIORITY = 1e15  # stale and conflicting UAVs are never pushed
BOX_DEPTH = 4  # leases kept per UAV for the per-report check (see ``Engine.ingest``)
BOX_TOL = 1e-6  # metres the per-report check's boxes are widened by (rounding of the lease text)


class EngineError(ValueError):
    """A request the live state refuses; ``status`` is the HTTP status, ``field`` the input."""

    def __init__(self, status: int, field: str, message: str):
        super().__init__(message)
        self.status, self.field, self.message = status, field, message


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
        self.counts = np.zeros(self.num_keys, dtype=np.int64)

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
            c = self.counts[self.counts > 0].astype(np.float64)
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
        tick_ms: float = 100.0,
        lease_ticks: int = 2,
        stale_ticks: int = 3,
        contingency_margin: float = 2.0,
        max_speed: float = 20.0,
        max_uavs: int = 10_000,
        max_pedestrians: int = 20_000,
        pedestrian_ttl_max: float = 60.0,
        window_ticks: int = 600,
    ):
        self.world = world
        self.batch = WorldBatch.of(world)
        self.policy = policy
        self.period = tick_ms / 1000.0
        self.lease_ticks = lease_ticks
        self.stale_ticks = stale_ticks
        self.margin_cells = int(math.ceil(contingency_margin / world.cell - 1e-9))
        self.max_speed = max_speed
        self.max_uavs = max_uavs
        self.max_pedestrians = max_pedestrians
        self.pedestrian_ttl_max = pedestrian_ttl_max
        self.tick = 0
        self._version_seq = 0
        #: leases of deregistered UAVs, reserved until they would have lapsed: (lo, hi, tick)
        self._ghosts: list[tuple[np.ndarray, np.ndarray, int]] = []
        self.window = Window(window_ticks, world.npad)
        self._lo_t = tuple(float(v) for v in world.p_min)
        self._hi_t = tuple(float(v) for v in world.p_max)
        self._shape = tuple(int(v) for v in world.shape)
        self._strides = tuple(int(v) for v in world.strides)
        self._blocked = world.blocked.tobytes()  # one byte per padded cell: fast scalar lookups
        self._owner = np.full(world.npad, -1, dtype=np.int64)  # scratch: holder of reserved cells
        self._occ = np.full(world.npad, -1, dtype=np.int64)  # scratch: who is in each cell now
        self._cont_keys: dict[int, np.ndarray] = {}  # cells of each contingency volume
        self._cont_todo: set[int] = set()  # stale UAVs whose volume has yet to grow
        #: contingency volumes grown per tick at most (the rest hold their last lease meanwhile)
        self.growth_budget = 100
        self._cover = np.zeros(world.npad, dtype=np.int32)  # scratch: leases per cell
        self._alloc(64)
        # lease corners and far-cell centres lie on the grid: their JSON text is looked up
        c = world.cell
        self._edges = [[_num(world.p_min[a] + k * c) for k in range(world.shape[a] + 1)] for a in range(3)]
        self._mids = [[_num(world.p_min[a] + (k + 0.5) * c) for k in range(world.shape[a])] for a in range(3)]
        self._kind_action = [
            [f',"kind":"{k}","action":"{a}","min":[' for a in ACTION_NAMES] for k in KIND_NAMES
        ]
        self.ids: list[str | None] = [None] * self.capacity
        self._id_json: list[str] = [""] * self.capacity
        self.slot_of: dict[str, int] = {}
        self._free: list[int] = list(range(self.capacity - 1, -1, -1))
        self.lease_texts: list[str | None] = [None] * self.capacity
        #: the per-report check's view of ``box_hist`` (below) as lists, built at a UAV's first
        #: report after each tick: (tick, boxes, versions), so the tick itself does no per-UAV Python work
        self._box_cache: list[tuple[int, list, list] | None] = [None] * self.capacity
        self.humans: dict[str, tuple[float, float, float, float, float]] = {}
        #: the κ nearest neighbours found last (by the last tick or by ``prepare``), for ρ
        self._neighbours: Neighbours | None = None
        self.last_prepare_ms = 0.0
        self.humans_changed = False
        # counters read by /metrics and /v1/metrics
        self.telemetry_total = 0
        self.telemetry_rejected = 0
        self.conflicts = 0
        self.conflicts_total = 0
        self.violations_total = 0
        self.hf = 0.0
        self.arrivals_total = 0
        self.last_tick_ms = 0.0
        self.tick_ms_history: deque[float] = deque(maxlen=window_ticks)
        self.ticks_overrun = 0
        self.ticks_late = 0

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
        grow("lease_lo", (3,), 0, np.int64)  # cell indices, inclusive
        grow("lease_hi", (3,), 0, np.int64)  # cell indices, exclusive
        grow("cont_lo", (3,), 0, np.int64)  # contingency: the volume it grows from
        grow("cont_hi", (3,), 0, np.int64)
        grow("cont_org_lo", (3,), 0, np.int64)  # ... and where it started (the margin's base)
        grow("cont_org_hi", (3,), 0, np.int64)
        grow("lease_far", (3,), 0, np.int64)  # the cell to be in at the end of the step
        grow("lease_tick", (), -1, np.int64)
        grow("lease_issued", (), -np.inf, np.float64)
        grow("lease_kind", (), KIND_NONE, np.int8)
        grow("lease_version", (), 0, np.int64)
        grow("lease_action", (), HOVER, np.int8)
        grow("state", (), PENDING, np.int8)
        grow("violations", (), 0, np.int64)
        grow("ack", (), -1, np.int64)  # lease version the last report acknowledged; -1: none given
        grow("flown", (), False, bool)  # has sent telemetry (not only a position at registration)
        #: the UAV's newest BOX_DEPTH leases (distinct versions, any kind), in metres (x0 y0 z0 x1 y1
        #: z1), newest first, for the per-report check that it kept to them; box_n are valid
        grow("box_hist", (BOX_DEPTH, 6), 0.0, np.float64)
        grow("box_n", (), 0, np.int64)
        grow("box_version", (BOX_DEPTH,), 0, np.int64)  # the version of each of those leases
        if old:
            self.ids.extend([None] * (capacity - old))
            self._id_json.extend([""] * (capacity - old))
            self.lease_texts.extend([None] * (capacity - old))
            self._box_cache.extend([None] * (capacity - old))
            self._free = list(range(capacity - 1, old - 1, -1)) + self._free

    def register(self, uav_id: str) -> int:
        if uav_id in self.slot_of:
            raise EngineError(409, "id", f"UAV {uav_id!r} is already registered")
        if len(self.slot_of) >= self.max_uavs:
            raise EngineError(409, "id", f"the airspace already has max_uavs = {self.max_uavs} UAVs")
        if not self._free:
            self._alloc(self.capacity * 2)
        slot = self._free.pop()
        self.ids[slot] = uav_id
        self._id_json[slot] = json.dumps(uav_id)
        self.slot_of[uav_id] = slot
        for name, value in (
            ("pos", np.nan), ("vel", 0.0), ("tel_t", np.nan), ("tel_rx", np.nan), ("dest", np.nan),
            ("has_dest", False), ("mission_tick", 0), ("lease_kind", KIND_NONE),
            ("lease_version", 0), ("lease_action", HOVER),
            ("state", PENDING), ("violations", 0), ("lease_tick", -1), ("box_n", 0), ("ack", -1),
            ("flown", False),
        ):  # fmt: skip
            getattr(self, name)[slot] = value
        self.lease_texts[slot] = None
        self._box_cache[slot] = None
        return slot

    def deregister(self, uav_id: str) -> None:
        slot = self.slot(uav_id)
        if self.lease_kind[slot] != KIND_NONE:  # the aircraft is still there until its lease lapses
            ghost = (self.lease_lo[slot].copy(), self.lease_hi[slot].copy(), int(self.lease_tick[slot]))
            self._ghosts.append(ghost)
        del self.slot_of[uav_id]
        self._cont_keys.pop(slot, None)
        self._cont_todo.discard(slot)
        self.ids[slot] = None
        self.lease_texts[slot] = None
        self.lease_kind[slot] = KIND_NONE
        self.tel_rx[slot] = np.nan
        self._free.append(slot)

    def slot(self, uav_id: str) -> int:
        slot = self.slot_of.get(uav_id)
        if slot is None:
            raise EngineError(404, "uav_id", f"unknown UAV {uav_id!r}")
        return slot

    # --- input ---------------------------------------------------------------------------------

    def check_position(self, p: tuple[float, float, float] | list[float], field: str) -> tuple[int, int, int]:
        """The cell of an ENU position, refusing positions outside the world or in a building."""
        x, y, z = (float(v) for v in p)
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

        ``lease_version``: the newest lease the UAV has received (see the module docstring).
        ``registration``: the position given when it was registered (its launch pad), not a
        report of its own: until it reports, a stale UAV's contingency volume does not grow."""
        now = time.time() if now is None else now
        try:
            slot = self.slot(uav_id)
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
                t = now
            elif t > now + 5.0:
                raise EngineError(422, "t", f"t = {t} is {t - now:.1f} s in the future (clock skew?)")
            last = self.tel_t[slot]
            if t < last:
                raise EngineError(409, "t", f"t = {t} is older than the last accepted report ({last})")
            if lease_version is not None and lease_version > int(self.lease_version[slot]):
                raise EngineError(
                    422, "lease_version",
                    f"lease_version {lease_version} was never issued to {uav_id} (newest: "
                    f"{int(self.lease_version[slot])})",
                )  # fmt: skip
        except EngineError:
            self.telemetry_rejected += 1
            raise
        self.pos[slot] = position
        self.vel[slot] = velocity
        self.tel_t[slot] = t
        self.tel_rx[slot] = now
        self.ack[slot] = -1 if lease_version is None else lease_version
        self.flown[slot] |= not registration
        self.telemetry_total += 1
        cached = self._box_cache[slot]
        if cached is None or cached[0] != self.tick:  # the first report since the last tick
            k = self.box_n[slot]
            cached = self._box_cache[slot] = (
                self.tick, self.box_hist[slot, :k].tolist(), self.box_version[slot, :k].tolist()
            )  # fmt: skip
        boxes = cached[1]
        if lease_version:
            # it flies that lease, from where the one before left it: inside either is fine. One
            # older than these was delayed on its way: the tick holds such
            # a UAV in its current lease, but where it was then cannot be checked here
            try:
                j = cached[2].index(lease_version)
                boxes = boxes[j : j + 2]
            except ValueError:
                boxes = []
        else:  # it may not have received the newest one or two: inside one of the last three
            boxes = boxes[:3]
        if boxes:
            x, y, z = position
            inside = False
            for b in boxes:
                if b[0] <= x <= b[3] and b[1] <= y <= b[4] and b[2] <= z <= b[5]:
                    inside = True
                    break
            if not inside:
                self.violations[slot] += 1
                self.violations_total += 1
                if self.violations[slot] in (1, 10, 100, 1000):  # a log line per decade, per UAV
                    log.warning(
                        "UAV %s reported %s outside its leases (tick %d, metres %s); "
                        "%d such reports so far", uav_id, list(position), int(self.lease_tick[slot]),
                        [[round(v, 3) for v in b] for b in boxes], self.violations[slot],
                    )  # fmt: skip

    def set_destination(self, uav_id: str, position: list[float] | None) -> None:
        slot = self.slot(uav_id)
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
        self.humans_changed = True
        return len(self.humans)

    # --- the tick ------------------------------------------------------------------------------

    def step(self, now: float | None = None, publish: bool = True) -> TickResult:
        """One tick at wall time ``now``: leases for every UAV that has reported.

        With ``publish=False`` the new lease texts are only returned; ``publish(result)`` makes
        them the current ones (the service does that once the store has them)."""
        t0 = time.perf_counter()
        now = time.time() if now is None else now
        self.tick += 1
        tick = self.tick
        world, batch = self.world, self.batch
        self._expire_humans(now)

        ids = np.flatnonzero(~np.isnan(self.tel_rx[: self.capacity]))
        n = len(ids)
        if n == 0:
            self.conflicts = 0
            self.hf = 0.0
            return TickResult(tick, now, ids, [], [], (time.perf_counter() - t0) * 1e3, 0)
        tel = self.pos[ids]
        cells = world.cell_index(tel)
        # the contract: a UAV inside its lease of the last tick is at that lease's far cell when
        # this tick starts (telemetry lags by up to a report period); plan from there, and use the
        # telemetry to check it kept to its lease
        compliant = (
            (self.lease_kind[ids] == KIND_NORMAL)
            & (self.lease_tick[ids] == tick - 1)
            & np.all((cells >= self.lease_lo[ids]) & (cells < self.lease_hi[ids]), axis=1)
        )
        # a UAV that has not reported since its lease was issued, or says it has not received it
        # yet, may be anywhere in that lease: it is issued again unchanged (it carries on to the
        # far cell and holds there)
        ack = self.ack[ids]
        silent = (
            (self.lease_kind[ids] == KIND_NORMAL)
            & (self.lease_tick[ids] == tick - 1)
            & ((self.tel_rx[ids] <= self.lease_issued[ids]) | ((ack >= 0) & (ack < self.lease_version[ids])))
        )
        compliant |= silent
        cells[compliant] = self.lease_far[ids[compliant]]
        pos = np.where(compliant[:, None], world.cell_centre(cells), tel)
        keys = world.key(cells)
        fresh = now - self.tel_rx[ids] <= self.stale_ticks * self.period + 1e-9
        owner = self._owner

        # cells of every still-valid lease stay reserved for its holder
        # (counted in ticks, not seconds: a late tick must not free cells a UAV may still be in)
        held = (self.lease_kind[ids] != KIND_NONE) & (self.lease_tick[ids] >= tick - (self.lease_ticks - 1))
        hlo, hhi = self.lease_lo[ids], self.lease_hi[ids]
        small = held & (np.prod(hhi - hlo, axis=1) <= 2)
        written: list[np.ndarray] = []
        try:
            at = np.flatnonzero(small)
            for corner in (world.key(hlo[small]), world.key(hhi[small] - 1)):  # a 1–2 cell lease
                owner[corner] = at
                written.append(corner)
            for i in np.flatnonzero(held & ~small):
                ck = self._cont_keys.get(int(ids[i]))
                if ck is None or self.lease_kind[ids[i]] != KIND_CONTINGENCY:
                    ck = self._cuboid_keys(hlo[i], hhi[i])
                owner[ck] = i
                written.append(ck)
            self._ghosts = [g for g in self._ghosts if g[2] >= tick - (self.lease_ticks - 1)]
            for glo, ghi, _ in self._ghosts:
                ck = self._cuboid_keys(glo, ghi)
                owner[ck] = n  # nobody's: every UAV keeps out
                written.append(ck)

            # broken rules: two UAVs in one cell, or a UAV inside another's valid lease
            conflict = np.zeros(n, dtype=bool)
            order = np.argsort(keys, kind="stable")
            dup = np.flatnonzero(keys[order][1:] == keys[order][:-1])
            conflict[order[dup + 1]] = True  # the lower slot keeps the cell
            inside = owner[keys]
            conflict |= (inside >= 0) & (inside != np.arange(n))

            stale = ~fresh
            stale_at = np.flatnonzero(stale)
            if len(stale_at):
                occ = self._occ
                occ[keys] = np.arange(n)  # where every UAV is now (growth keeps out of it)
                try:
                    budget = [self.growth_budget]
                    for i in stale_at:
                        written.append(self._contingency(int(ids[i]), int(i), cells[i], budget))
                finally:
                    occ[keys] = -1
            # the conflicting UAVs' cells are nobody else's to enter either
            for i in np.flatnonzero(conflict & fresh):
                owner[keys[i]] = i
                written.append(keys[i : i + 1])

            vel = self.vel[ids]
            has_dest = self.has_dest[ids]
            dest = np.where(has_dest[:, None], self.dest[ids], pos)
            arrived = has_dest & np.all(world.cell_index(dest) == cells, axis=1)
            hpos, hvel = self._human_arrays()
            spec = self.policy.spec
            fixed = stale | conflict | silent
            # (one placed at registration holds until it reports: nobody flies its lease before)
            plan = fresh & has_dest & ~arrived & ~conflict & ~silent & self.flown[ids]
            # only the policy reads ρ; the neighbours found before (by ``prepare``) are reused
            # wherever they still hold
            rho, self._neighbours = repulsion_update(
                self._neighbours, ids, pos, self.policy.fleet_size - 1, DEFAULT_PARAMS.distance_floor, plan
            )  # fmt: skip
            obs = observe(
                spec, batch, pos[None], vel[None], dest[None], hpos[None], hvel[None], self.policy.fleet_size,
                rho=rho[None],
            )  # fmt: skip
            # moves into cells reserved for another UAV are off the table (for policy and shield)
            targets = keys[:, None] + world.action_offsets
            holder = owner[targets]
            reserved = (holder >= 0) & (holder != np.arange(n)[:, None])
            reserved[:, HOVER] = False
            mask = obs.action_mask[0]
            mask &= ~reserved
            if spec == "pharos-v1":
                obs.obs[0, :, 30:37] = mask

            prefs = np.zeros((n, NUM_ACTIONS), dtype=np.float32)
            prefs[:, HOVER] = 1.0
            chosen = np.flatnonzero(plan)
            if len(chosen):
                prefs[chosen] = self.policy(obs.obs[0, chosen], mask[chosen])
            priority = np.where(plan, (tick - self.mission_tick[ids] + 1).astype(np.float64), 0.0)
            priority[fixed] = TOP_PRIORITY
            result = shield(
                batch, cells[None], prefs[None], priority[None], hpos[None], hvel[None], observation=obs
            )
        finally:
            for ck in written:
                owner[ck] = -1

        actions = result.actions[0]
        lo = cells.copy()
        hi = cells + 1
        step = ACTIONS[actions].astype(np.int64)
        lo = np.minimum(lo, cells + step)
        hi = np.maximum(hi, cells + step + 1)
        kind = np.where(conflict & fresh, KIND_CONFLICT, KIND_NORMAL).astype(np.int8)
        st = np.where(has_dest, np.where(arrived, ARRIVED, ACTIVE), IDLE).astype(np.int8)
        st[conflict] = CONFLICT
        kind[stale] = KIND_CONTINGENCY
        st[stale] = STALE
        lo[stale] = self.cont_lo[ids[stale]]
        hi[stale] = self.cont_hi[ids[stale]]
        actions = np.where(stale, HOVER, actions)
        far = cells + ACTIONS[actions].astype(np.int64)
        keep = silent & fresh
        lo[keep] = self.lease_lo[ids[keep]]
        hi[keep] = self.lease_hi[ids[keep]]
        actions[keep] = self.lease_action[ids[keep]]
        far[keep] = cells[keep]

        overlaps = self._check(lo, hi, ids, kind)
        newly_arrived = arrived & (self.state[ids] == ACTIVE)
        self.arrivals_total += int(newly_arrived.sum())

        # lease records
        changed = (
            (self.lease_kind[ids] != kind)
            | np.any(self.lease_lo[ids] != lo, axis=1)
            | np.any(self.lease_hi[ids] != hi, axis=1)
        )
        bump = ids[changed]  # versions are unique across the airspace and only ever grow
        self.lease_version[bump] = self._version_seq + 1 + np.arange(len(bump))
        self._version_seq += len(bump)
        c = world.cell
        # every new version, of any kind: a UAV given a normal lease after a contingency (or
        # conflict) one flies into it from where that one held it
        bh = self.box_hist
        bh[bump, 1:] = bh[bump, :-1]
        self.box_version[bump, 1:] = self.box_version[bump, :-1]
        bh[bump, 0, :3] = world.p_min + lo[changed] * c - BOX_TOL
        bh[bump, 0, 3:] = world.p_min + hi[changed] * c + BOX_TOL
        self.box_n[bump] = np.minimum(self.box_n[bump] + 1, BOX_DEPTH)
        self.box_version[bump, 0] = self.lease_version[bump]
        self.lease_far[ids] = far
        self.lease_tick[ids] = tick
        self.lease_issued[ids] = now
        self.lease_lo[ids] = lo
        self.lease_hi[ids] = hi
        self.lease_kind[ids] = kind
        self.lease_action[ids] = actions
        self.state[ids] = st
        valid_until = now + self.lease_ticks * self.period
        self.cont_lo[ids[~stale]] = lo[~stale]
        self.cont_hi[ids[~stale]] = hi[~stale]
        if self._cont_keys or self._cont_todo:
            for s_ in ids[~stale].tolist():
                self._cont_keys.pop(s_, None)
                self._cont_todo.discard(s_)

        # one f-string per lease (BUILD_STRING: about half the time of %-formatting 13 fields);
        # grid coordinates come from per-axis text tables, kind + action from a small table
        h0 = '{"type":"lease","uav_id":'
        h1 = (
            f',"tick":{tick},"issued_at":{now:.3f},"valid_from":{now:.3f},'
            f'"valid_until":{valid_until:.3f},"version":'
        )
        id_json, ka = self._id_json, self._kind_action
        (ex, ey, ez), (mx, my, mz) = self._edges, self._mids  # coordinates of the grid, as text
        slots, versions = ids.tolist(), self.lease_version[ids].tolist()
        corners = np.concatenate([lo, hi, far], axis=1).T.tolist()  # 9 flat lists: no list per lease
        texts = [
            f'{h0}{id_json[s]}{h1}{v}{ka[k][a]}{ex[x0]},{ey[y0]},{ez[z0]}],"max":[{ex[x1]},{ey[y1]},'
            f'{ez[z1]}],"target":[{mx[x2]},{my[y2]},{mz[z2]}]}}'
            for s, v, k, a, x0, y0, z0, x1, y1, z1, x2, y2, z2 in zip(
                slots, versions, kind.tolist(), actions.tolist(), *corners, strict=True
            )
        ]

        fear = obs.humans.fear_features[0, :, 0]
        self.hf = HF_SCALE * float(fear.sum()) / max(len(hpos), 1)
        self.window.add(keys, self.hf)
        uav_ids = [self.ids[s] for s in slots]
        result = TickResult(tick, now, ids, uav_ids, texts, (time.perf_counter() - t0) * 1e3, overlaps)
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
        world = self.world
        cells = world.cell_index(self.pos[ids])
        held = (self.lease_kind[ids] == KIND_NORMAL) & (self.lease_tick[ids] == self.tick)
        cells[held] = self.lease_far[ids[held]]
        pos = np.where(held[:, None], world.cell_centre(cells), self.pos[ids])
        dest = self.dest[ids]
        wanted = self.has_dest[ids] & self.flown[ids]
        wanted[wanted] &= np.any(world.cell_index(dest[wanted]) != cells[wanted], axis=1)  # not there
        _, self._neighbours = repulsion_update(
            self._neighbours, ids, pos, self.policy.fleet_size - 1, DEFAULT_PARAMS.distance_floor, wanted
        )  # fmt: skip
        self.last_prepare_ms = (time.perf_counter() - t0) * 1e3
        return self.last_prepare_ms

    def publish(self, result: TickResult) -> None:
        """Make a tick's leases the current ones (what GET .../lease and new sockets see)."""
        texts, ids = self.lease_texts, self.ids
        for s, uav, text in zip(result.slots.tolist(), result.uav_ids, result.texts, strict=True):
            if ids[s] == uav:
                texts[s] = text

    def _cuboid_keys(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Keys of the cells [lo, hi) (cell indices)."""
        if np.all(hi - lo <= 1):
            return self.world.key(lo)[None]
        axes = [np.arange(lo[i], hi[i]) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        return self.world.key(grid)

    def _contingency(self, slot: int, i: int, cell: np.ndarray, budget: list[int]) -> np.ndarray:
        """Stale UAV ``slot``'s contingency volume: its last lease (or, if its last position lies
        outside that, its cell), grown once by up to ``margin_cells`` on each face into cells that
        are in the world, free of buildings and held by nobody else. Writes its cells into the
        reservation grid and returns their keys.

        Growth happens once, when the UAV goes stale, for at most ``budget[0]`` UAVs per tick (a
        restart makes every UAV stale at once); the rest hold their last lease until their turn.
        """
        world, owner, occ = self.world, self._owner, self._occ
        if self.lease_kind[slot] != KIND_CONTINGENCY:  # just went stale
            lo, hi = self.cont_lo[slot].copy(), self.cont_hi[slot].copy()
            if self.lease_kind[slot] == KIND_NONE or not (np.all(lo <= cell) and np.all(cell < hi)):
                lo, hi = cell.copy(), cell + 1
            self.cont_lo[slot], self.cont_hi[slot] = lo, hi
            self.cont_org_lo[slot], self.cont_org_hi[slot] = lo, hi
            self._cont_keys.pop(slot, None)
            self._cont_todo.add(slot)
        ck = self._cont_keys.get(slot)
        if ck is None:
            ck = self._cont_keys[slot] = self._cuboid_keys(self.cont_lo[slot], self.cont_hi[slot])
        owner[ck] = i
        if slot not in self._cont_todo or budget[0] <= 0:
            return ck
        if not self.flown[slot]:  # placed at registration, never reported: it is where it was put
            self._cont_todo.discard(slot)
            return ck
        budget[0] -= 1
        self._cont_todo.discard(slot)
        lo, hi = self.cont_lo[slot].copy(), self.cont_hi[slot].copy()
        for axis in range(3):
            for side in (0, 1):
                for _ in range(self.margin_cells):
                    s_lo, s_hi = lo.copy(), hi.copy()
                    if side == 0:
                        s_lo[axis] -= 1
                        s_hi[axis] = s_lo[axis] + 1
                    else:
                        s_lo[axis] = hi[axis]
                        s_hi[axis] = hi[axis] + 1
                    if s_lo[axis] < 0 or s_hi[axis] > world.shape[axis]:
                        break
                    slab = self._cuboid_keys(s_lo, s_hi)
                    held, there = owner[slab], occ[slab]
                    if (
                        world.blocked[slab].any()
                        or ((held >= 0) & (held != i)).any()
                        or ((there >= 0) & (there != i)).any()
                    ):
                        break
                    owner[slab] = i  # reserved at once: two stale neighbours never grow into one cell
                    if side == 0:
                        lo[axis] -= 1
                    else:
                        hi[axis] += 1
        self.cont_lo[slot], self.cont_hi[slot] = lo, hi
        ck = self._cont_keys[slot] = self._cuboid_keys(lo, hi)
        owner[ck] = i
        return ck

    def _check(self, lo: np.ndarray, hi: np.ndarray, ids: np.ndarray, kind: np.ndarray) -> int:
        """Independent check of this tick's leases: cells covered twice, or blocked or outside."""
        cover = self._cover
        small = np.prod(hi - lo, axis=1) <= 2
        cached = self._cont_keys
        big = np.flatnonzero(~small)
        parts = [
            ck
            if (ck := cached.get(int(ids[j]))) is not None and len(ck) == np.prod(hi[j] - lo[j])
            else self._cuboid_keys(lo[j], hi[j])
            for j in big
        ]
        a, b = self.world.key(lo[small]), self.world.key(hi[small] - 1)
        parts += [a, b[b != a]]  # a 1–2 cell lease: its two corner cells
        allk = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        ordered = np.sort(allk)
        overlaps = len(np.unique(ordered[1:][ordered[1:] == ordered[:-1]]))  # cells listed twice
        bad = self.world.blocked[allk].any() or self.world.outside[allk].any()
        self.conflicts = overlaps
        self.conflicts_total += overlaps
        if overlaps or bad:
            who: list | np.ndarray = []
            if overlaps:  # whose leases they are (the rare path: counted per cell)
                at = np.flatnonzero(small)
                whose = [np.full(len(p), j) for p, j in zip(parts[: len(big)], big, strict=True)]
                whose += [at, at[b != a]]
                np.add.at(cover, allk, 1)
                twice = np.flatnonzero(cover[allk] > 1)
                cover[allk] = 0
                who = np.unique(np.concatenate(whose)[twice])
            names = [f"{self.ids[ids[j]]} ({KIND_NAMES[kind[j]]})" for j in who[:8]]
            log.error(
                "tick %d: %d cells covered by two leases%s: %s (a UAV reported in another's cell or lease)",
                self.tick, overlaps, ", a lease meets a building" if bad else "", ", ".join(names),
            )  # fmt: skip
        return overlaps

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
        last telemetry (``position``, ``velocity``, ``t``, ``received_at``) and last lease."""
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
        return slot

    def restore_pedestrian(
        self, key: str, position: list[float], velocity: list[float], expires_at: float
    ) -> None:
        self.humans[key] = (*position, *velocity, expires_at)
        self.humans_changed = True

    def resume_at(self, tick: int) -> None:
        """Carry on counting ticks from a previous run's last one (lease ticks stay increasing)."""
        self.tick = int(tick)

    def restore_lease(self, slot: int, text: str) -> None:
        """Take back a lease a previous run issued (from the store)."""
        d = json.loads(text)
        c, p0 = self.world.cell, self.world.p_min
        lo = np.rint((np.array(d["min"]) - p0) / c).astype(np.int64)
        hi = np.rint((np.array(d["max"]) - p0) / c).astype(np.int64)
        self.lease_lo[slot], self.lease_hi[slot] = lo, hi
        self.cont_lo[slot], self.cont_hi[slot] = lo, hi
        self.cont_org_lo[slot], self.cont_org_hi[slot] = lo, hi  # a restart does not grow it again
        self._cont_keys.pop(slot, None)
        self.lease_kind[slot] = KIND_NAMES.index(d["kind"])
        self.lease_issued[slot] = d["issued_at"]
        self.lease_version[slot] = d["version"]
        self._version_seq = max(self._version_seq, int(d["version"]))
        self.lease_action[slot] = ACTION_NAMES.index(d["action"])
        self.lease_far[slot] = self.world.cell_index(np.array(d["target"]))
        self.lease_tick[slot] = d["tick"]
        # the per-report check knows it too: the UAV flies the next lease from where this one is
        self.box_hist[slot, 0, :3] = np.array(d["min"]) - BOX_TOL
        self.box_hist[slot, 0, 3:] = np.array(d["max"]) + BOX_TOL
        self.box_version[slot, 0] = d["version"]
        self.box_n[slot] = 1
        self._box_cache[slot] = None
        if d["kind"] == "contingency":
            self.state[slot] = STALE
        self.lease_texts[slot] = text

    # --- humans --------------------------------------------------------------------------------

    def _expire_humans(self, now: float) -> None:
        gone = [k for k, h in self.humans.items() if h[4] <= now]
        for k in gone:
            del self.humans[k]
        if gone:
            self.humans_changed = True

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
            "state": STATES[self.state[slot]],
            "position": self.pos[slot].tolist() if has_tel else None,
            "velocity": self.vel[slot].tolist() if has_tel else None,
            "destination": self.dest[slot].tolist() if self.has_dest[slot] else None,
            "telemetry_age": round(now - self.tel_rx[slot], 3) if has_tel else None,
            "lease": self.lease_dict(slot),
            "violations": int(self.violations[slot]),
        }

    def counts_by_state(self) -> dict[str, int]:
        used = [s for s in self.slot_of.values()]
        counts = np.bincount(self.state[used], minlength=len(STATES)) if used else np.zeros(len(STATES))
        return {name: int(c) for name, c in zip(STATES, counts, strict=True)}


def _num(v: float) -> str:
    """A grid coordinate as JSON (to the micrometre; -0 as 0)."""
    return repr(round(float(v), 6) + 0.0)
