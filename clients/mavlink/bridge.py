"""MAVLink ↔ Pharos: each vehicle on a MAVLink link becomes a UAV of the server; its position goes
up as telemetry, and each lease comes back down as a geofence (``fence`` mode) or a position
target (``guided`` mode).

>>> bridge = Bridge(BridgeConfig("udpin:127.0.0.1:14550", "http://127.0.0.1:8000", admin_token))
>>> asyncio.run(bridge.run())            # until bridge.stop(), or SIGINT/SIGTERM through serve()

Vehicles. A system id that sends HEARTBEATs from an autopilot is UAV ``f"{prefix}{sysid}"``. At its
first GLOBAL_POSITION_INT the bridge registers it there (so its cell is reserved) when the token
may (admin); an id that is already registered is served as it is. Token scopes: admin registers
any vehicle and reads the map origin (each new UAV's socket then uses that UAV's own token);
a uav token serves only the already registered UAV it is bound to (other vehicles are refused
with 4403 and left alone). ``origin`` overrides the map's own origin.
A vehicle without a HEARTBEAT for ``stale_after`` seconds is stale: its telemetry stops (the
server gives it a contingency lease) until HEARTBEATs come back.

Altitudes. GLOBAL_POSITION_INT.alt is above mean sea level, the server wants ellipsoidal heights:
h = alt + ``geoid_height`` (the geoid's height above the ellipsoid where the fleet flies, e.g.
about 18 m in Helsinki; 0 for ``pharos sim-vehicle``, which reports ellipsoidal heights as
``alt``). relative_alt is not used: it is relative to a home the server does not know.
Targets and telemetry go through the same conversion, so the round trip is exact.

Leases. ``fence``: when a lease's ``version`` changes its cuboid is uploaded as one inclusion
polygon with a floor and ceiling in the same items (see ``_mav``): the protocol's WGS84 footprint
of the box (``airspace.leases.wgs84_footprint``, which contains it). The fence counts once
MISSION_ACK accepted arrives (``fence_confirmed_version``), and only then does the vehicle get
the lease's target (SET_POSITION_TARGET_GLOBAL_INT), so it is never sent outside the fence it
holds. ``guided``: the target of every lease, once per tick.

Either way a newer lease is flown only by the protocol's client rule (``airspace.leases.may_adopt``):
the vehicle lies in it and can reach its target at ``speed`` before it lapses. One that fails (it
came late, its fence took long to upload, or the vehicle is not there yet) is not flown: no fence
(unless it failed only after the upload), no target, and the telemetry goes on naming the lease
before, so the server issues it again with a fresh validity; the vehicle holds at the target it
has, inside the lease before. Targets are the lease's, clamped to its box (``clamp``).

Constraints. Every ``constraints_every`` seconds the bridge reads GET /v1/constraints (any token
may) and, whenever the set of active ones changes, uploads them to every vehicle it serves as
exclusion fences: one ``MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION`` polygon per constraint, its
``geo.outline`` (WGS84; a constraint without one, on a map with no geodetic origin, is skipped
with a warning). A polygon fence is 2-D: the constraint's altitude band is not expressible, so
the whole column above and below its outline is fenced (conservative: the vehicle may not pass
over or under it either). An upload replaces the vehicle's whole fence plan, so in ``fence`` mode
every upload carries the lease's inclusion polygon and the exclusions together (see ``_mav``); an
empty set clears the exclusions (in ``guided`` mode an empty plan, count 0). A vehicle that has no
room for the exclusions (MAV_MISSION_NO_SPACE) keeps its lease fence alone, said once: the
server's leases keep out of active constraints anyway. A failed read or upload is tried again
(each mission step on its timeout, a failed upload after ``UPLOAD_BACKOFF``, a failed read at the
next poll), and each kind of failure is logged once until it clears.

Operators' commands. Every ``state_every`` seconds the bridge reads each vehicle's UAV
(GET /v1/uavs/{id}, with the token it serves it with) and logs changes of its state; its
``command`` decides how the vehicle flies:

* ``land`` (state ``landing``, then ``landed``): the vehicle gets ``MAV_CMD_NAV_LAND``
  (COMMAND_LONG, its current position: lat/lon 0, altitude NaN) once, and no position targets
  and no lease fences from then on: the autopilot lands by itself. The telemetry goes on naming
  each newer lease the vehicle lies in (the client rule, no target sent), so the server follows
  it down. A COMMAND_ACK that refuses it is logged and the LAND sent again at the next poll; one
  that never comes, after ``LAND_RETRY`` seconds.
* ``hold`` (state ``held``): the bridge brakes the vehicle where it is (one position target at
  its current position, inside the lease it flies), then flies the server's hold leases as any
  others: they keep it in its cell. No mode change: the vehicle stays in GUIDED.
* none (``resume``): back to following the leases. After a land, the vehicle first gets
  ``MAV_CMD_DO_SET_MODE`` (custom mode GUIDED, ArduCopter's 4) and then the newest lease's target
  (a real vehicle that has landed and disarmed needs arming and a take-off, which the bridge
  does not do).
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

from airspace.geodesy import EnuFrame
from airspace.leases import clamp, may_adopt, wgs84_footprint
from airspace.world import GeoOrigin
from clients.sdk import (
    APIError,
    AsyncPharosClient,
    Conflict,
    Constraint,
    Forbidden,
    Lease,
    PharosError,
    TransportError,
    ValidationFailed,
)

from ..signals import stop_on_signals
from ._mav import POSITION_ONLY, RETRIES, TIMEOUT, Exclusion, Fence, connect, deg_e7, mavlink, plan_items

log = logging.getLogger("pharos.mavlink.bridge")

SYSID = 255  # the bridge is a ground station
COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER
FENCE = mavlink.MAV_MISSION_TYPE_FENCE
LOCAL_VELOCITY_MAX_AGE = 0.5
"""LOCAL_POSITION_NED's velocity (float m/s) is used while this fresh, else GLOBAL_POSITION_INT's (cm/s)."""
REGISTER_RETRY = 5.0
UPLOAD_BACKOFF = 1.0
"""Seconds before a refused or timed-out fence is tried again."""
HOUSEKEEPING = 0.25
CONSTRAINTS_TIMEOUT = 5.0
"""Seconds a read of the constraints may take (it is tried again at the next poll)."""
STATE_TIMEOUT = 5.0
"""Seconds a read of a UAV's state may take (it is tried again at the next poll)."""
GUIDED = 4
"""ArduCopter's custom mode number of GUIDED (MAV_CMD_DO_SET_MODE after a land)."""
COMMANDED = ("held", "landing", "landed")
LAND_RETRY = 5.0
"""Seconds without a COMMAND_ACK after which MAV_CMD_NAV_LAND is sent again."""


class BridgeError(Exception):
    """The bridge cannot start: no map origin, a token that cannot read it, no MAVLink link."""


@dataclass
class BridgeConfig:
    mavlink: str
    """pymavlink connection: ``udpin:127.0.0.1:14550``, ``udpout:host:port``, ``tcp:host:port``, serial."""
    server: str
    """Pharos base URL, e.g. ``http://127.0.0.1:8000``."""
    token: str
    """Admin (registers vehicles), or one UAV's token (serves only that UAV; needs ``origin``)."""
    mode: Literal["fence", "guided"] = "fence"
    """How leases reach the vehicles: geofence uploads plus targets, or position targets only."""
    uav_prefix: str = "mav-"
    """UAV id of system id N: ``f"{uav_prefix}{N}"``."""
    origin: GeoOrigin | None = None
    """The map's WGS84 origin; read from GET /v1/airspace/map when not given."""
    geoid_height: float = 0.0
    """Metres the geoid lies above the ellipsoid: ellipsoidal height = MAVLink alt + this."""
    stale_after: float = 3.0
    """Seconds without a HEARTBEAT before a vehicle is stale."""
    speed: float = 10.0
    """The vehicles' cruise speed, m/s (ArduCopter: WPNAV_SPEED / 100, 10 by default): a lease
    whose target cannot be reached at this speed while it is valid is not flown."""
    constraints_every: float = 2.0
    """Seconds between reads of GET /v1/constraints, whose active ones the vehicles get as
    exclusion fences; 0: constraints are not read (and no exclusion fences are uploaded)."""
    state_every: float = 1.0
    """Seconds between reads of each vehicle's UAV (its state and an operator's command: hold,
    land, resume); 0: not read (commands are then not obeyed beyond the leases)."""


@dataclass
class Vehicle:
    """What the bridge knows about one system id."""

    sysid: int
    compid: int
    uav_id: str
    last_heartbeat: float
    stale: bool = False
    position: tuple[float, float, float] | None = None
    """ENU metres of the map, from the newest GLOBAL_POSITION_INT."""
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fix_time: float = 0.0
    """Unix time the newest fix arrived (the telemetry's ``t``)."""
    local_velocity: tuple[float, float, float] | None = None
    local_velocity_at: float = -math.inf
    lease: Lease | None = None
    """The newest lease."""
    fence_confirmed_version: int | None = None
    """Version of the lease whose fence the vehicle accepted last (fence mode)."""
    flying_version: int = 0
    """Version of the lease whose target went to the vehicle last (0: none yet): what its
    telemetry acknowledges, so the server plans its next move only once the vehicle flies this."""
    off_map: bool = False
    registered_at: float = -math.inf
    telemetry_sent: int = 0
    too_late: int = 0
    """Newer leases not flown: the vehicle was not inside, or could not have reached the target
    while they were valid (``airspace.leases.may_adopt``)."""
    fresh: asyncio.Event = field(default_factory=asyncio.Event)
    have_fix: asyncio.Event = field(default_factory=asyncio.Event)
    mission_inbox: asyncio.Queue = field(default_factory=asyncio.Queue)
    uploading: bool = False
    upload_failed_at: float = -math.inf
    inclusion: Fence | None = None
    """The lease fence the vehicle holds (fence mode), carried again by exclusion-only changes."""
    exclusions_held: tuple[Exclusion, ...] = ()
    """The constraints whose exclusion fences the vehicle accepted last (``Bridge.exclusions``)."""
    no_room_for: tuple[Exclusion, ...] | None = None
    """A set of exclusions the vehicle had no room for (then uploaded without them)."""
    upload_trouble: str | None = None
    """The kind of the last failed fence upload, logged once (None: the last one went through)."""
    served: bool = True
    """False once the server refused to let this bridge serve the UAV (its fences are left alone)."""
    state: str | None = None
    """The UAV's state as the server said last (None before the first read)."""
    command: str | None = None
    """The operator's command the vehicle obeys: ``hold``, ``land`` or None."""
    land_acked: bool = False
    """The vehicle accepted the MAV_CMD_NAV_LAND of the current land command."""
    land_refused: bool = False
    land_sent_at: float = -math.inf
    lands_sent: int = 0
    """MAV_CMD_NAV_LAND commands sent (one per land command, unless the vehicle refused it)."""
    landed_state: int | None = None
    """EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE_…), None before the first."""
    tasks: set[asyncio.Task] = field(default_factory=set)


def constraint_exclusion(constraint: Constraint) -> Exclusion | None:
    """The exclusion polygon of a constraint: its ``geo.outline`` (without a closing vertex that
    repeats the first), the whole column; None when it has no WGS84 outline."""
    if constraint.geo is None:
        return None
    vertices = [(float(lat), float(lon)) for lat, lon in constraint.geo.outline]
    if len(vertices) > 1 and vertices[0] == vertices[-1]:
        vertices.pop()
    return Exclusion(constraint.id, tuple(vertices))


def lease_fence(lo, hi, frame: EnuFrame, geoid_height: float = 0.0) -> Fence:
    """The geofence of the ENU cuboid ``[lo, hi]``: the protocol's WGS84 footprint
    (``airspace.leases.wgs84_footprint``: four corners counter-clockwise seen from above, the
    lowest floor and highest ceiling corner), its heights above mean sea level."""
    vertices, lower, upper = wgs84_footprint(lo, hi, frame)
    return Fence(vertices, lower - geoid_height, upper - geoid_height)


class Bridge:
    """Serves every vehicle of one MAVLink link against one Pharos server (see the module docstring)."""

    def __init__(self, config: BridgeConfig):
        if config.mode not in ("fence", "guided"):
            raise ValueError(f"mode must be 'fence' or 'guided', got {config.mode!r}")
        if not (math.isfinite(config.speed) and config.speed > 0):
            raise ValueError(f"speed must be a positive number of m/s, got {config.speed}")
        if not (math.isfinite(config.constraints_every) and config.constraints_every >= 0):
            raise ValueError(f"constraints_every must be seconds >= 0, got {config.constraints_every}")
        if not (math.isfinite(config.state_every) and config.state_every >= 0):
            raise ValueError(f"state_every must be seconds >= 0, got {config.state_every}")
        self.config = config
        self.vehicles: dict[int, Vehicle] = {}
        self.frame: EnuFrame | None = None
        self._conn = None
        self._client: AsyncPharosClient | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._boot = time.monotonic()
        self.exclusions: tuple[Exclusion, ...] | None = None
        """The active constraints' exclusion polygons, by id (None until the first read)."""
        self._without_outline: set[str] = set()  # constraints skipped (no geo), said once each
        self.ready = threading.Event()
        """Set once the MAVLink link is open (for threads that start a bridge and wait for it)."""

    # --- life cycle -----------------------------------------------------------------------------

    async def run(self) -> None:
        """Serve until ``stop()``."""
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        cfg = self.config
        async with AsyncPharosClient(cfg.server, cfg.token) as client:
            self._client = client
            self.frame = EnuFrame(cfg.origin or await self._map_origin(client))
            try:
                self._conn = connect(cfg.mavlink, SYSID, COMPID)
            except (OSError, ValueError) as e:
                raise BridgeError(f"cannot open the MAVLink link {cfg.mavlink!r}: {e}") from e
            self._loop.add_reader(self._conn.fd, self._on_readable)
            housekeeping = asyncio.create_task(self._housekeeping())
            background = [housekeeping]
            if cfg.constraints_every > 0:
                background.append(asyncio.create_task(self._poll_constraints()))
            self.ready.set()
            log.info("bridge %s ↔ %s (%s mode)", cfg.mavlink, cfg.server, cfg.mode)
            try:
                await self._stop.wait()
            finally:
                self._loop.remove_reader(self._conn.fd)
                tasks = [*background, *(t for v in self.vehicles.values() for t in v.tasks)]
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                self._conn.close()
                log.info("bridge stopped")

    def stop(self) -> None:
        """Ask ``run()`` to return (from any thread)."""
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)

    @staticmethod
    async def _map_origin(client: AsyncPharosClient) -> GeoOrigin:
        try:
            origin = (await client.map()).origin
        except Forbidden as e:
            raise BridgeError(
                f"this token cannot read the map ({e}); give the map's origin (--origin)"
            ) from e
        except PharosError as e:
            raise BridgeError(f"cannot read the map from {client.base_url}: {e}") from e
        if origin is None:
            raise BridgeError(
                "the server's map has no geodetic origin, so MAVLink positions have no place on it"
            )
        return GeoOrigin(origin.lat, origin.lon, origin.alt)

    async def _housekeeping(self) -> None:
        next_heartbeat = 0.0
        while True:
            now = time.monotonic()
            if now >= next_heartbeat:
                self._conn.mav.heartbeat_send(
                    mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
                )
                next_heartbeat = now + 1.0
            for v in self.vehicles.values():
                if not v.stale and now - v.last_heartbeat > self.config.stale_after:
                    v.stale = True
                    log.warning("%s (system %d) is stale: no HEARTBEAT for %.1f s; its telemetry stops",
                                v.uav_id, v.sysid, now - v.last_heartbeat)  # fmt: skip
                if not v.stale and self._exclusions_due(v):
                    self._kick(v)  # (a new set of constraints, or a failed upload to try again)
            await asyncio.sleep(HOUSEKEEPING)

    # --- constraints ----------------------------------------------------------------------------

    async def _poll_constraints(self) -> None:
        """Read the constraints every ``constraints_every`` seconds; a changed active set goes to
        the vehicles. A failed read keeps the fences as they are, and is said once per kind."""
        cfg = self.config
        trouble: str | None = None
        async with AsyncPharosClient(
            cfg.server, cfg.token, timeout=CONSTRAINTS_TIMEOUT, retries=1, give_up=CONSTRAINTS_TIMEOUT
        ) as client:
            while True:
                try:
                    found = await client.constraints()
                except PharosError as e:
                    kind = type(e).__name__ + (f" {e.status}" if isinstance(e, APIError) else "")
                    if kind != trouble:
                        log.warning("constraints not read (%s); the fences stay as they are, trying "
                                    "again every %g s", e, cfg.constraints_every)  # fmt: skip
                        trouble = kind
                else:
                    if trouble is not None:
                        log.info("constraints read again")
                        trouble = None
                    self.set_constraints(found)
                await asyncio.sleep(cfg.constraints_every)

    def set_constraints(self, constraints: list[Constraint]) -> None:
        """Take the server's constraints: when the set of active ones (with a WGS84 outline)
        changed, every vehicle gets its exclusion fences again."""
        exclusions = []
        for c in sorted(constraints, key=lambda c: c.id):
            if not c.active:
                continue
            exclusion = constraint_exclusion(c)
            if exclusion is None:
                if c.id not in self._without_outline:
                    log.warning("constraint %r has no WGS84 outline (the server's map has no geodetic "
                                "origin): no exclusion fence for it", c.id)  # fmt: skip
                    self._without_outline.add(c.id)
                continue
            exclusions.append(exclusion)
        exclusions = tuple(exclusions)
        if exclusions == self.exclusions:
            return
        if self.exclusions is not None or exclusions:
            log.info("active constraints: %s; uploading them as exclusion fences",
                     ", ".join(e.id for e in exclusions) or "none")  # fmt: skip
        self.exclusions = exclusions
        for v in self.vehicles.values():
            if not v.stale and self._exclusions_due(v):
                self._kick(v)

    def _exclusions_due(self, v: Vehicle) -> bool:
        return v.served and self.exclusions is not None and v.exclusions_held != self.exclusions

    def _kick(self, v: Vehicle) -> None:
        """Start the vehicle's fence uploads, unless they run or failed a moment ago."""
        if v.uploading or not v.served or time.monotonic() - v.upload_failed_at < UPLOAD_BACKOFF:
            return
        v.uploading = True
        _spawn(v, self._push_fences(v), f"fence {v.uav_id}")

    # --- MAVLink in -----------------------------------------------------------------------------

    def _on_readable(self) -> None:
        while (msg := self._conn.recv_msg()) is not None:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                continue
            sysid = msg.get_srcSystem()
            v = self.vehicles.get(sysid)
            if kind == "HEARTBEAT":
                self._on_heartbeat(msg, v)
            elif v is None or msg.get_srcComponent() != v.compid:
                continue
            elif kind == "GLOBAL_POSITION_INT":
                self._on_position(msg, v)
            elif kind == "EXTENDED_SYS_STATE":
                if msg.landed_state != v.landed_state:
                    log.debug("%s: landed state %d", v.uav_id, msg.landed_state)
                v.landed_state = msg.landed_state
            elif kind == "COMMAND_ACK":
                if msg.command == mavlink.MAV_CMD_NAV_LAND and v.command == "land":
                    v.land_acked = msg.result in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS)
                    v.land_refused = not v.land_acked
                    if v.land_refused:
                        log.warning("%s refused MAV_CMD_NAV_LAND (result %d); sent again at the next poll",
                                    v.uav_id, msg.result)  # fmt: skip
            elif kind == "LOCAL_POSITION_NED":
                v.local_velocity = (msg.vy, msg.vx, -msg.vz)  # NED → ENU
                v.local_velocity_at = time.monotonic()
            elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
                if (
                    v.uploading
                    and msg.mission_type == FENCE
                    and msg.target_system == SYSID
                    and msg.target_component in (0, COMPID)
                ):
                    v.mission_inbox.put_nowait(msg)

    def _on_heartbeat(self, msg, v: Vehicle | None) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return  # another ground station or a router, not a vehicle
        now = time.monotonic()
        if v is None:
            sysid = msg.get_srcSystem()
            v = Vehicle(sysid, msg.get_srcComponent(), f"{self.config.uav_prefix}{sysid}", now)
            self.vehicles[sysid] = v
            _spawn(v, self._serve(v), f"bridge {v.uav_id}")
            log.info("vehicle %d (component %d) seen: UAV %s", sysid, v.compid, v.uav_id)
        elif msg.get_srcComponent() != v.compid:
            return
        v.last_heartbeat = now
        if v.stale:
            v.stale = False
            log.info("%s (system %d) is back: HEARTBEATs again", v.uav_id, v.sysid)

    def _on_position(self, msg, v: Vehicle) -> None:
        geo = [msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3 + self.config.geoid_height]
        try:
            enu = self.frame.to_enu(geo)
        except ValueError as e:  # e.g. the zeros of an autopilot without a GPS fix: said once
            if not v.off_map:
                log.warning("%s: positions ignored until they lie on the map: %s", v.uav_id, e)
            v.off_map = True
            return
        v.off_map = False
        now = time.monotonic()
        if now - v.local_velocity_at <= LOCAL_VELOCITY_MAX_AGE:
            velocity = v.local_velocity
        else:
            velocity = (msg.vy * 0.01, msg.vx * 0.01, -msg.vz * 0.01)  # cm/s NED → m/s ENU
        v.position, v.velocity, v.fix_time = tuple(enu.tolist()), velocity, time.time()
        v.have_fix.set()
        if not v.stale:
            v.fresh.set()

    # --- the server -----------------------------------------------------------------------------

    async def _serve(self, v: Vehicle) -> None:
        """Register the vehicle if need be, then carry its telemetry up and its leases down."""
        token = await self._register(v)
        if self.config.state_every > 0:
            _spawn(v, self._poll_state(v, token), f"state {v.uav_id}")
        while True:
            try:
                async with self._client.uav_socket(v.uav_id, token=token) as socket:
                    _spawn(v, self._send_telemetry(v, socket), f"telemetry {v.uav_id}")
                    while True:
                        try:
                            lease = await socket.next_lease()
                        except (ValidationFailed, Conflict) as e:
                            log.warning("%s: telemetry refused: %s", v.uav_id, e)
                            continue
                        self._on_lease(v, lease)
            except TransportError as e:  # a gateway outlives any outage: its vehicles are still there
                log.error("%s: %s; still trying", v.uav_id, e)
            except PharosError as e:  # 4401/4403/4404/4410: this token cannot serve this UAV
                log.error("%s is not served: %s", v.uav_id, e)
                v.served = False
                return

    async def _register(self, v: Vehicle) -> str | None:
        """Register the vehicle where it is; its own token, or None to use the bridge's."""
        await v.have_fix.wait()
        while True:
            try:
                reg = await self._client.register_uav(v.uav_id, position=v.position)
            except Conflict:
                log.info("%s is already registered: serving it", v.uav_id)
                return None
            except Forbidden:
                return None  # not an admin token: the UAV must exist, and the token must be its own
            except PharosError as e:  # outside the world, in a building, or no server yet
                log.error("%s cannot be registered at %s: %s; trying again in %g s",
                          v.uav_id, v.position, e, REGISTER_RETRY)  # fmt: skip
                await asyncio.sleep(REGISTER_RETRY)
            else:
                # the server took the registration as a report: older fixes would be refused (409)
                v.fresh.clear()
                v.registered_at = time.time()
                log.info("registered %s at %s", v.uav_id, [round(c, 2) for c in v.position])
                return reg.token

    async def _send_telemetry(self, v: Vehicle, socket) -> None:
        while True:
            await v.fresh.wait()
            v.fresh.clear()
            if v.stale or v.fix_time <= v.registered_at:
                continue
            await socket.send_telemetry(
                v.position, velocity=v.velocity, t=v.fix_time, lease_version=v.flying_version
            )
            v.telemetry_sent += 1

    # --- operators' commands ----------------------------------------------------------------------

    async def _poll_state(self, v: Vehicle, token: str | None) -> None:
        """Read the UAV every ``state_every`` seconds and obey its command (module docstring)."""
        cfg = self.config
        trouble: str | None = None
        async with AsyncPharosClient(
            cfg.server, token or cfg.token, timeout=STATE_TIMEOUT, retries=1, give_up=STATE_TIMEOUT
        ) as client:
            while v.served:
                try:
                    view = await client.get_uav(v.uav_id)
                except PharosError as e:
                    kind = type(e).__name__ + (f" {e.status}" if isinstance(e, APIError) else "")
                    if kind != trouble:
                        log.warning("%s: state not read (%s); trying again every %g s",
                                    v.uav_id, e, cfg.state_every)  # fmt: skip
                        trouble = kind
                else:
                    trouble = None
                    self.on_state(v, view.state, view.command)
                await asyncio.sleep(cfg.state_every)

    def on_state(self, v: Vehicle, state: str, command: str | None) -> None:
        """The UAV's state and command as the server has them now."""
        if state != v.state:
            if state in COMMANDED or v.state in COMMANDED:
                log.info("%s is %s%s", v.uav_id, state, f" (command {command})" if command else "")
            v.state = state
        before, v.command = v.command, command
        if command == "land":
            if before != "land":
                v.land_acked, v.land_refused, v.land_sent_at = False, False, -math.inf
            late = time.monotonic() - v.land_sent_at > LAND_RETRY
            if not v.land_acked and (v.land_refused or late):
                self._send_land(v)  # (once, unless the vehicle refused it or never answered)
        elif command == "hold":
            if before != "hold":
                self._brake(v)
        elif before == "land":  # resumed after a land: GUIDED again, and the newest lease
            self._conn.mav.command_long_send(
                v.sysid, v.compid, mavlink.MAV_CMD_DO_SET_MODE, 0,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, 0, 0, 0, 0, 0,
            )  # fmt: skip
            log.info("%s resumes: GUIDED again, following the leases", v.uav_id)
            if v.lease is not None:
                self._on_lease(v, v.lease)
        elif before == "hold":
            log.info("%s resumes: following the leases", v.uav_id)

    def _send_land(self, v: Vehicle) -> None:
        v.lands_sent += 1
        v.land_refused, v.land_sent_at = False, time.monotonic()
        self._conn.mav.command_long_send(
            v.sysid, v.compid, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, math.nan, 0, 0, math.nan
        )
        log.info("%s: MAV_CMD_NAV_LAND sent (an operator's land); no more position targets", v.uav_id)

    def _brake(self, v: Vehicle) -> None:
        """Stop the vehicle where it is: a target at its position, inside the lease it flies."""
        if v.position is None or v.lease is None or v.lease.version != v.flying_version:
            return  # (nothing flown yet, or mid-change: the hold leases will do)
        self._target(v, clamp(v.position, v.lease.min, v.lease.max))

    # --- leases down ----------------------------------------------------------------------------

    def _on_lease(self, v: Vehicle, lease: Lease) -> None:
        v.lease = lease
        if v.command == "land":  # the autopilot lands: the leases it lies in are named, not flown
            if self._may_fly(v, lease, time.time()):
                v.flying_version = lease.version
            else:
                self._not_flown(v, lease)
        elif self.config.mode == "guided" or lease.version == v.fence_confirmed_version:
            self._send_target(v, lease)
        elif not self._may_fly(v, lease, time.time()):
            self._not_flown(v, lease)  # no fence either
        else:
            self._kick(v)

    def _may_fly(self, v: Vehicle, lease: Lease, now: float) -> bool:
        """The client rule: the lease it flies, or a newer one it lies in and can reach the target
        of at ``speed`` before it lapses."""
        if lease.version <= v.flying_version:
            return lease.version == v.flying_version
        return v.position is not None and may_adopt(v.position, lease, now, self.config.speed)

    def _not_flown(self, v: Vehicle, lease: Lease) -> None:
        """Count a newer lease the client rule refused (an older one is simply ignored)."""
        if lease.version <= v.flying_version:
            return
        v.too_late += 1
        log.debug("%s: lease %d (version %d) not flown: the vehicle at %s is outside it or cannot reach "
                  "%s before it lapses in %.0f ms", v.uav_id, lease.tick, lease.version, v.position,
                  lease.target, (lease.valid_until - time.time()) * 1e3)  # fmt: skip

    def _lease_due(self, v: Vehicle) -> bool:
        """Fence mode: the newest lease's fence is not on the vehicle yet, and it may be flown
        (not while the vehicle lands on an operator's command)."""
        return (
            self.config.mode == "fence"
            and v.command != "land"
            and v.lease is not None
            and v.lease.version != v.fence_confirmed_version
            and self._may_fly(v, v.lease, time.time())
        )

    async def _push_fences(self, v: Vehicle) -> None:
        """Upload fence plans until the vehicle holds the newest lease's fence (fence mode) and the
        exclusions of the active constraints."""
        try:
            while (lease_due := self._lease_due(v)) or self._exclusions_due(v):
                lease = v.lease if lease_due else None
                if lease is not None:
                    inclusion = lease_fence(lease.min, lease.max, self.frame, self.config.geoid_height)
                else:
                    inclusion = v.inclusion  # only the constraints changed: the same lease fence
                exclusions = self.exclusions or ()
                sent = () if v.no_room_for == exclusions else exclusions
                began = time.monotonic()
                result = await self._upload(v, inclusion, sent)
                if result == mavlink.MAV_MISSION_NO_SPACE and sent:
                    n = len(plan_items(None, sent, v.sysid, v.compid))
                    log.warning("%s has no room for the %d exclusion fence items of %d constraints; "
                                "it keeps its lease fence alone (the leases keep out of them anyway)",
                                v.uav_id, n, len(sent))  # fmt: skip
                    v.no_room_for = exclusions
                    continue
                if result != mavlink.MAV_MISSION_ACCEPTED:
                    v.upload_failed_at = time.monotonic()
                    return
                if v.upload_trouble is not None:
                    log.info("%s: fence uploads go through again", v.uav_id)
                    v.upload_trouble = None
                v.inclusion, v.exclusions_held = inclusion, exclusions
                if lease is None:
                    log.debug("%s holds the exclusion fences of %s (%.1f ms)", v.uav_id,
                              [e.id for e in sent], (time.monotonic() - began) * 1e3)  # fmt: skip
                    continue
                log.debug("%s holds the fence of lease version %d (%.1f ms)", v.uav_id, lease.version,
                          (time.monotonic() - began) * 1e3)  # fmt: skip
                v.fence_confirmed_version = lease.version
                if v.lease.version == lease.version and v.command != "land":
                    self._send_target(v, v.lease)
        finally:
            v.uploading = False

    def _trouble(self, v: Vehicle, kind: str, message: str, *args) -> None:
        """Say a failed upload, once per kind in a row."""
        if v.upload_trouble != kind:
            log.warning(message, *args)
            v.upload_trouble = kind

    async def _upload(self, v: Vehicle, fence: Fence | None, exclusions: tuple[Exclusion, ...]) -> int | None:
        """One fence plan upload through the mission protocol (the inclusion ``fence``, if any, and
        the ``exclusions``; nothing: clear the fence): the vehicle's MAV_MISSION_RESULT, or None
        when it stopped answering."""
        items = plan_items(fence, exclusions, v.sysid, v.compid)
        inbox = v.mission_inbox
        while not inbox.empty():
            inbox.get_nowait()  # answers to an earlier upload
        last = mavlink.MAVLink_mission_count_message(v.sysid, v.compid, len(items), FENCE)
        sent_all = not items
        retries = 0
        self._conn.mav.send(last)
        while True:
            try:
                msg = await asyncio.wait_for(inbox.get(), TIMEOUT)
            except TimeoutError:
                retries += 1
                if retries > RETRIES:
                    self._trouble(v, "timeout", "%s: fence upload timed out (trying again)", v.uav_id)
                    return None
                self._conn.mav.send(last)
                continue
            if msg.get_type() == "MISSION_ACK":
                if msg.type == mavlink.MAV_MISSION_ACCEPTED:
                    if sent_all:
                        return msg.type
                    continue  # a late answer to an earlier upload
                if msg.type != mavlink.MAV_MISSION_NO_SPACE or not exclusions:
                    name = mavlink.enums["MAV_MISSION_RESULT"][msg.type].name
                    self._trouble(v, name, "%s: fence refused by the vehicle (%s)", v.uav_id, name)
                return msg.type
            if 0 <= msg.seq < len(items):
                last = items[msg.seq]
                sent_all |= msg.seq == len(items) - 1
                retries = 0
                self._conn.mav.send(last)

    def _send_target(self, v: Vehicle, lease: Lease) -> None:
        """Fly ``lease`` if the client rule allows: its target (clamped to its box, where it lies
        already) to the vehicle, and its version into the telemetry."""
        if not self._may_fly(v, lease, time.time()):
            self._not_flown(v, lease)
            return
        v.flying_version = lease.version
        self._target(v, clamp(lease.target, lease.min, lease.max))

    def _target(self, v: Vehicle, enu) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT to the ENU point ``enu``."""
        if v.command == "land":
            return  # the autopilot lands: no targets
        lat, lon, h = self.frame.to_geodetic(enu).tolist()
        self._conn.mav.set_position_target_global_int_send(
            int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF, v.sysid, v.compid,
            mavlink.MAV_FRAME_GLOBAL_INT, POSITION_ONLY, deg_e7(lat), deg_e7(lon),
            h - self.config.geoid_height, 0, 0, 0, 0, 0, 0, 0, 0,
        )  # fmt: skip


def _spawn(v: Vehicle, coro, name: str) -> None:
    task = asyncio.create_task(coro, name=name)
    v.tasks.add(task)
    task.add_done_callback(v.tasks.discard)


# --- command line -------------------------------------------------------------------------------


async def serve(config: BridgeConfig) -> None:
    """Run a bridge until SIGINT or SIGTERM."""
    bridge = Bridge(config)
    with stop_on_signals(bridge.stop):
        await bridge.run()
