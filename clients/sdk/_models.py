"""Typed views of the server's JSON. Unknown fields are ignored and enumerations (states, kinds,
actions) are plain strings, so a newer server that adds some does not break an older SDK."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

Vec3 = tuple[float, float, float]
Vec2 = tuple[float, float]

TOL = 1e-6
"""Metres of slack in ``Lease.contains``: the protocol's one tolerance, ``airspace.leases.TOL``.
A copy, not an import, so that the SDK stands alone (it imports nothing of the core);
``tests/test_leases.py`` asserts that the two are equal."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


class Lease(_Model):
    """An exclusive-space lease: the cuboid ``[min, max]`` (ENU metres) only this UAV may occupy
    from ``valid_from`` to ``valid_until`` (unix s). Be at ``target`` one tick after ``valid_from``;
    hold inside the lease if no newer one comes before ``valid_until``."""

    uav_id: str
    tick: int
    version: int
    """Changes exactly when the cuboid, the kind or the target changes."""
    kind: str
    """``normal``, ``contingency`` (the UAV went silent) or ``conflict`` (it broke the rules)."""
    action: str
    """``hover``, ``+x``, ``-x``, ``+y``, ``-y``, ``+z`` or ``-z``."""
    issued_at: float
    valid_from: float
    valid_until: float
    min: Vec3
    max: Vec3
    target: Vec3
    """Centre of the far cell: where to be at the end of the step."""

    def contains(self, point: Sequence[float], tol: float = TOL) -> bool:
        """Whether an ENU point lies in the cuboid (faces included, ``tol`` metres of slack)."""
        return all(self.min[i] - tol <= point[i] <= self.max[i] + tol for i in range(3))

    def entry(self, point: Sequence[float]) -> Vec3:
        """The point of the cuboid nearest to ``point`` (``point`` itself when it is inside)."""
        return tuple(min(max(point[i], self.min[i]), self.max[i]) for i in range(3))

    def path_length(self, point: Sequence[float]) -> float:
        """Metres from ``point`` to ``target`` the way a UAV keeps to its leases: into the cuboid
        by its nearest point, then straight to the target (the cuboid is convex)."""
        entry = self.entry(point)
        return math.dist(point, entry) + math.dist(entry, self.target)

    def valid_at(self, t: float | None = None) -> bool:
        """Whether the lease holds at unix time ``t`` (now by default)."""
        t = time.time() if t is None else t
        return self.valid_from <= t <= self.valid_until


class Uav(_Model):
    id: str
    state: str
    """``pending``, ``idle``, ``active``, ``arrived``, ``stale``, ``conflict``, or on an operator's
    command ``held``, ``landing`` and ``landed``."""
    position: Vec3 | None
    velocity: Vec3 | None
    destination: Vec3 | None
    telemetry_age: float | None
    """Seconds since the last accepted telemetry (None before the first)."""
    lease: Lease | None
    violations: int
    """Telemetry reports that were outside the UAV's own valid lease."""
    # (defaults: servers that predate operators' controls)
    priority: int = 0
    """Right of way, as ASTM F3548 priorities (0–1000, higher wins)."""
    emergency: bool = False
    """Declared an emergency: planned first, ahead of every priority."""
    command: str | None = None
    """An operator's standing command: ``hold`` or ``land`` (None: it flies its mission)."""


UAV_STATES = ("pending", "idle", "active", "arrived", "stale", "conflict", "held", "landing", "landed")
"""The states a server names today (``Uav.state`` is a plain string: a newer one may add some)."""
COMMANDED_STATES = ("held", "landing", "landed")
"""The states of a UAV under an operator's ``hold`` or ``land``."""


class CommandDone(_Model):
    """What ``POST /v1/commands`` did: the ``command`` and the UAVs it now applies to."""

    command: str
    uavs: list[str]


class Registration(_Model):
    """What registering a UAV returns: its view and its bearer token (shown only this once)."""

    uav: Uav
    token: str
    token_id: str


class Token(_Model):
    id: str
    scope: str
    """``uav``, ``feed``, ``operator`` or ``admin``."""
    uav_id: str | None
    name: str
    created_at: float


class TokenCreated(Token):
    token: str
    """The secret itself, shown only this once."""


class LatLon(_Model):
    """A point on the ground, WGS84 degrees."""

    lat: float
    lon: float


class Pedestrian(_Model):
    """One pedestrian of a feed batch: ENU ground ``position`` (x, y) or ``geodetic``, and ENU
    ground ``velocity`` (m/s). Keep ``id`` across batches for the same person."""

    id: str
    position: Vec2 | None = None
    geodetic: LatLon | None = None
    velocity: Vec2 = (0.0, 0.0)


class Human(_Model):
    """A live pedestrian as the server holds it (ids are prefixed by the feed's token id)."""

    id: str
    position: Vec2
    velocity: Vec2
    expires_at: float


class PedestriansAccepted(_Model):
    accepted: int
    total: int
    """Live pedestrians in the airspace after this batch."""


class Metrics(_Model):
    tick: int
    uavs: int
    by_state: dict[str, int]
    humans: int
    human_fear: float
    human_fear_avg: float
    spatial_entropy: float
    spatial_entropy_normalised: float
    window_ticks: int
    conflicts: int
    conflicts_total: int
    violations_total: int
    tick_ms: float
    tick_ms_p50: float
    tick_ms_p99: float
    fanout_ms: float = 0.0
    prepare_ms: float = 0.0
    """After the tick: its leases written to the sockets (0 from servers that predate it)."""
    ticks_overrun: int
    ticks_late: int
    telemetry_total: int
    telemetry_rejected: int
    # (defaults: servers that predate them)
    store_reachable: bool = True
    """False while the server's store is away (it issues from memory, then holds)."""
    store_outages_total: int = 0
    store_queued_ticks: int = 0
    ticks_held: int = 0
    commits_not_durable: int = 0


class MetricsHistory(_Model):
    """Columns, one entry per tick of the last ten minutes, oldest first."""

    tick: list[int]
    time: list[float]
    tick_ms: list[float]
    step_ms: list[float]
    uavs: list[int]
    human_fear: list[float]
    spatial_entropy: list[float] = []
    conflicts: list[int]
    telemetry_total: list[int]
    fanout_ms: list[float] = []
    prepare_ms: list[float] = []


class GeoPoint(_Model):
    """WGS84 degrees and metres above the ellipsoid."""

    lat: float
    lon: float
    alt: float = 0.0


class Building(_Model):
    id: str
    min: Vec3
    max: Vec3


class MapView(_Model):
    """The static airspace: world box, cell edge, geodetic origin of the ENU frame, buildings."""

    min: Vec3
    max: Vec3
    cell: float
    origin: GeoPoint | None
    buildings: list[Building]


class Bounds(_Model):
    min: Vec3
    max: Vec3


class Airspace(_Model):
    """A snapshot of the whole airspace."""

    tick: int
    time: float
    bounds: Bounds
    cell: float
    uavs: list[Uav]
    humans: list[Human]
    metrics: Metrics


class LeaseLogEntry(_Model):
    """One tick of the append-only lease log: every lease issued in it."""

    tick: int
    leases: list[Lease]


class LatLng(_Model):
    lat: float
    lng: float


class Altitude(_Model):
    value: float
    reference: str = "W84"
    units: str = "M"


class Polygon(_Model):
    vertices: list[LatLng]


class Volume3D(_Model):
    outline_polygon: Polygon
    altitude_lower: Altitude
    altitude_upper: Altitude


class Time(_Model):
    value: str
    """RFC 3339 in UTC, e.g. ``2026-01-01T12:00:00.000Z``."""
    format: str = "RFC3339"


class Volume4D(_Model):
    """A lease as an ASTM F3548 ``Volume4D`` (polygon form)."""

    volume: Volume3D
    time_start: Time
    time_end: Time


class ConstraintVolume4D(_Model):
    """One Volume4D of a constraint (ASTM F3548 constraint reference shape). ``time_start`` or
    ``time_end`` is None where the constraint has no start (from now) or no end (until deleted)
    and the server leaves the bound out."""

    volume: Volume3D
    time_start: Time | None = None
    time_end: Time | None = None


class Box(_Model):
    """An ENU box, metres of the map: ``min`` and ``max`` corners."""

    min: Vec3
    max: Vec3


class ConstraintVolume(_Model):
    """A constraint's volume as it was given: an ENU ``box``, or a WGS84 ``polygon`` of
    ``[lat°, lon°]`` vertices with an ``altitude`` band ``[lower, upper]`` (metres above the
    WGS84 ellipsoid, as Volume4D). Exactly one of ``box`` and ``polygon`` is set."""

    box: Box | None = None
    polygon: list[Vec2] | None = None
    altitude: Vec2 | None = None


class EnuOutline(_Model):
    """The volume in the map's ENU frame: ``outline`` ``[x, y]`` vertices (a box: its 4 corners,
    counter-clockwise) and ``z`` ``[lower, upper]``, metres."""

    outline: list[Vec2]
    z: Vec2


class GeoOutline(_Model):
    """The volume in WGS84: ``outline`` ``[lat°, lon°]`` vertices and ``altitude`` ``[lower,
    upper]`` metres above the ellipsoid."""

    outline: list[Vec2]
    altitude: Vec2


class Constraint(_Model):
    """A restricted volume (an operator's closure): while ``active`` (``start <= now < end``) no
    lease meets it, UAVs inside are led out and destinations inside are refused with 409."""

    id: str
    volume: ConstraintVolume
    enu: EnuOutline
    geo: GeoOutline | None
    """None when the map has no geodetic origin."""
    cells: int
    """Cells of the grid it closes."""
    start: datetime | None
    """None: from its creation."""
    end: datetime | None
    """None: until deleted."""
    active: bool
    reason: str
    created_by: str
    """The id of the token that made it (``tok_…``), or ``admin``."""
    created_at: datetime


class AuditEntry(_Model):
    """One entry of the audit log: who (``by``: a token id or ``admin``) did what (``action``,
    e.g. ``constraint.create``, ``constraint.delete``, ``command.hold``, ``command.land``,
    ``command.resume``, ``uav.priority``, ``uav.emergency``, ``uav.emergency_end``) to what
    (``target``: an id, ``all``, or a box), and when; ``detail`` e.g. the ``reason``."""

    at: datetime
    by: str
    action: str
    target: str
    detail: dict[str, Any] = {}


class Health(_Model):
    status: str


class Readiness(_Model):
    """``ready`` is False while the server starts, lost its store, or another instance leads."""

    ready: bool
    tick: int | None = None
    store: str | None = None
    reason: str | None = Field(None, description="why not ready")
