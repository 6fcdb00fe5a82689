"""The wire models of the API (pydantic v2). Numbers are strict and finite: ``"1.5"``, ``NaN``
and ``Infinity`` are refused with the offending field named."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    field_validator,
    model_validator,
)

from airspace import leases

Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Vec2 = Annotated[list[Finite], Field(min_length=2, max_length=2)]
UavId = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9._:-]{1,64}$")]
Scope = Literal["uav", "feed", "operator", "admin"]
# the labels of airspace.leases' enums (a lease on the wire always has a kind: never "none")
LeaseKind = Literal[tuple(k.label for k in leases.LeaseKind if k is not leases.LeaseKind.NONE)]
UavState = Literal[tuple(s.label for s in leases.UAVState)]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Geodetic(_In):
    """WGS84 degrees, metres above the ellipsoid (only on maps with a geodetic origin)."""

    lat: Annotated[float, Field(strict=True, ge=-90, le=90)]
    lon: Annotated[float, Field(strict=True, ge=-180, le=180)]
    alt: Finite


class Geodetic2(_In):
    lat: Annotated[float, Field(strict=True, ge=-90, le=90)]
    lon: Annotated[float, Field(strict=True, ge=-180, le=180)]


class Telemetry(_In):
    """One position report: ENU ``position`` (metres) or ``geodetic``, exactly one of the two;
    ``velocity`` ENU m/s; ``t`` the UAV's own unix time of the fix (server time if omitted);
    ``lease_version`` the version of the newest lease the UAV has received (recommended)."""

    position: Vec3 | None = None
    geodetic: Geodetic | None = None
    velocity: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    t: Finite | None = None
    lease_version: Annotated[int, Field(strict=True, ge=0)] | None = None
    """The newest lease this UAV has received and is flying (0: none yet; versions start at 1).
    Until a report acknowledges the
    current lease, the server issues that lease again unchanged (its cells stay reserved) instead
    of planning the next move from its far cell; without it, any report after a lease was issued
    counts as having received it."""

    @model_validator(mode="after")
    def _one_position(self) -> Telemetry:
        if (self.position is None) == (self.geodetic is None):
            raise ValueError("give exactly one of position (ENU metres) or geodetic (WGS84)")
        return self


class Destination(_In):
    position: Vec3 | None = None
    geodetic: Geodetic | None = None

    @model_validator(mode="before")
    @classmethod
    def _an_object(cls, data):
        if isinstance(data, list):  # the commonest slip: the coordinates without their wrapper
            raise ValueError(
                'give an object, {"position": [x, y, z]} in ENU metres or {"geodetic": {"lat": …, "lon": …, '
                '"alt": …}}, not a bare list'
            )
        return data

    @model_validator(mode="after")
    def _one_position(self) -> Destination:
        if (self.position is None) == (self.geodetic is None):
            raise ValueError("give exactly one of position (ENU metres) or geodetic (WGS84)")
        return self


class Pedestrian(_In):
    id: Annotated[str, StringConstraints(min_length=1, max_length=64)]
    """Anonymous, feed-scoped id (the same person keeps it across batches)."""
    position: Vec2 | None = None
    geodetic: Geodetic2 | None = None
    velocity: Vec2 = Field(default_factory=lambda: [0.0, 0.0])

    @model_validator(mode="after")
    def _one_position(self) -> Pedestrian:
        if (self.position is None) == (self.geodetic is None):
            raise ValueError("give exactly one of position (ENU metres) or geodetic (WGS84)")
        return self


class PedestrianBatch(_In):
    pedestrians: Annotated[list[Pedestrian], Field(max_length=10_000)]
    ttl: Annotated[float, Field(strict=True, gt=0, allow_inf_nan=False)] = 5.0
    """Seconds each pedestrian stays without a newer report."""


class UavCreate(_In):
    id: UavId
    destination: Destination | None = None
    position: Destination | None = None
    """Where it is now (e.g. its launch pad): it holds that cell from registration on, so no
    lease is given into it before its first telemetry."""
    priority: Annotated[int, Field(strict=True, ge=0, le=1000)] = 0
    """Right of way, as F3548 priorities (higher wins; an operator may change it)."""


class UavTokenCreate(_In):
    """A token bound to one UAV: its telemetry, destination and lease."""

    scope: Literal["uav"]
    uav_id: UavId
    name: Annotated[str, StringConstraints(max_length=100)] = ""


class ScopeTokenCreate(_In):
    """A token of a scope that names no UAV."""

    scope: Literal["feed", "operator", "admin"]
    uav_id: None = None
    """(Only ``uav`` tokens name a UAV.)"""
    name: Annotated[str, StringConstraints(max_length=100)] = ""

    @field_validator("uav_id", mode="before")
    @classmethod
    def _no_uav(cls, value):
        if value is not None:
            raise ValueError("only a uav token names a uav_id (give scope 'uav', or no uav_id)")
        return value


def _plain_one_of(schema: dict) -> None:
    # (the document keeps the oneOf: its discriminator maps three scopes to one schema, which
    # OpenAPI allows but schemathesis reads as one schema per scope)
    schema.pop("discriminator", None)


# a union the document states: a uav token names its uav_id, the other scopes none (validated by
# scope, so an error names the fields of that scope's model)
TokenCreate = Annotated[
    UavTokenCreate | ScopeTokenCreate, Field(discriminator="scope", json_schema_extra=_plain_one_of)
]


# --- responses ------------------------------------------------------------------------------


class Lease(BaseModel):
    """An exclusive-space lease: the cuboid only this UAV may occupy from ``valid_from`` to
    ``valid_until``; when it expires without a newer one, hold inside it."""

    uav_id: str
    tick: int
    version: int
    """Changes exactly when the cuboid, its kind or its target changes."""
    kind: LeaseKind
    action: str
    issued_at: float
    valid_from: float
    valid_until: float
    min: list[float]
    max: list[float]
    target: list[float]
    """Centre of the cell to be in at the end of the step (the far cell)."""


class UavView(BaseModel):
    id: str
    state: UavState
    position: list[float] | None
    velocity: list[float] | None
    destination: list[float] | None
    telemetry_age: float | None
    """Seconds since the last accepted telemetry."""
    lease: Lease | None
    violations: int
    """Telemetry reports that were outside the UAV's own valid lease."""
    priority: int
    """Right of way (as F3548 priorities: higher wins), 0–1000."""
    emergency: bool
    """Declared an emergency: planned first, ahead of every priority."""
    command: Literal["hold", "land"] | None
    """An operator's standing command (None: flies its mission)."""


class UavCreated(BaseModel):
    uav: UavView
    token: str
    """Bearer token bound to this UAV (shown once; only its hash is kept)."""
    token_id: str


class TokenView(BaseModel):
    id: str
    scope: Scope
    uav_id: str | None
    name: str
    created_at: float


class TokenCreated(TokenView):
    token: str
    """Shown once; only its hash is kept."""


class Human(BaseModel):
    id: str
    position: list[float]
    velocity: list[float]
    expires_at: float


class PedestriansAccepted(BaseModel):
    accepted: int
    total: int


class Metrics(BaseModel):
    tick: int
    uavs: int
    by_state: dict[str, int]
    humans: int
    human_fear: float
    """h.f. of this tick, the paper's units (25 · Σ fear / humans)."""
    human_fear_avg: float
    """h.f. averaged over the entropy window."""
    spatial_entropy: float
    spatial_entropy_normalised: float
    window_ticks: int
    conflicts: int
    """Cells covered by two leases in this tick: zero unless a UAV left its lease."""
    conflicts_total: int
    violations_total: int
    tick_ms: float
    tick_ms_p50: float
    tick_ms_p99: float
    fanout_ms: float
    """The last tick's fan-out (its leases written to the sockets), after tick_ms."""
    prepare_ms: float
    """After the fan-out: the head start on the next tick (its neighbour search, on the guess
    that every UAV keeps to its lease)."""
    ticks_overrun: int
    ticks_late: int
    telemetry_total: int
    telemetry_rejected: int
    store_reachable: bool
    """The last commit went through (false while the store is away; see /readyz)."""
    store_outages_total: int
    store_queued_ticks: int
    """Ticks issued but not yet in the store (written when it answers again)."""
    ticks_held: int
    """Ticks in which nothing was issued: the store was away for longer than the issue window."""
    commits_not_durable: int
    """Ticks whose leases went out before their commit was durable (a slow store)."""
    # a zoned airspace's (``pharos serve --zone-size``): the counts above are summed over its
    # instances, tick_ms and the percentiles are this instance's
    step_ms: float | None = None
    """(Zoned) this instance's last tick: its decision part."""
    zones: ZonesSummary | None = None
    """(Zoned) the zones and who ticks them."""
    instances: dict[str, dict[str, Any]] | None = None
    """(Zoned) each instance heard in the last 2 s: its last tick, zones held and counters."""
    instance: str | None = None
    """(Zoned) the instance that answered."""


class ZonesSummary(BaseModel):
    count: int
    metres: float
    """A zone's edge."""
    unowned: list[str]
    """Zones no instance ticks now: their UAVs hold in their last leases until one takes them."""
    silent: dict[str, str]
    """Zones whose owner has published nothing for 5 ticks (it may be dead: the zone is taken
    over a TTL after its last commit), with that owner."""
    owners: dict[str, str | None]
    here: list[str]
    """The zones the answering instance ticks."""


class MetricsHistory(BaseModel):
    """Columns, one entry per tick, oldest first."""

    tick: list[int]
    time: list[float]
    """Unix time at the end of each tick."""
    tick_ms: list[float]
    """The tick: decide, persist, make the leases current (GET and new sockets see them)."""
    step_ms: list[float]
    """Its decision part: observe, policy, shield, lease records."""
    uavs: list[int]
    human_fear: list[float]
    spatial_entropy: list[float]
    """Raw spatial entropy over the window, as of each tick."""
    conflicts: list[int]
    telemetry_total: list[int]
    """Telemetry accepted since start, as of each tick (differences give ingest rates)."""
    fanout_ms: list[float]
    """After the tick: writing each UAV's new lease to its sockets and the operators' frames."""
    prepare_ms: list[float]
    """After the fan-out: the head start on the next tick."""


class MapView(BaseModel):
    min: list[float]
    max: list[float]
    cell: float
    origin: dict[str, float] | None
    buildings: list[dict]
    """``{id, min, max}`` of every cuboid (ENU metres)."""


class ErrorItem(BaseModel):
    field: str
    message: str


class Error(BaseModel):
    error: str
    detail: list[ErrorItem] = []


# --- constraints (operators' restricted volumes) --------------------------------------------------

LatLon = Annotated[list[Finite], Field(min_length=2, max_length=2)]


class ConstraintBox(_In):
    """An ENU box, metres: ``min`` < ``max`` on every axis."""

    min: Vec3
    max: Vec3


class ConstraintVolume(_In):
    """Exactly one of ``box`` (ENU metres) or ``polygon`` (WGS84 ``[lat, lon]`` vertices, 3 to
    100, not crossing itself, with an area) with ``altitude`` ``[lower, upper]`` (metres above the
    WGS84 ellipsoid, as Volume4D; lower < upper). The volume must meet the world and close some
    free cell, but not every one (else 422)."""

    box: ConstraintBox | None = None
    polygon: Annotated[list[LatLon], Field(min_length=3, max_length=100)] | None = None
    altitude: Annotated[list[Finite], Field(min_length=2, max_length=2)] | None = None

    @model_validator(mode="after")
    def _one_shape(self) -> ConstraintVolume:
        if (self.box is None) == (self.polygon is None):
            raise ValueError("give exactly one of box (ENU metres) or polygon (WGS84, with altitude)")
        if self.polygon is not None and self.altitude is None:
            raise ValueError("a polygon needs its altitude band [lower, upper] (metres, WGS84 ellipsoid)")
        if self.box is not None and self.altitude is not None:
            raise ValueError("altitude goes with a polygon; a box gives z in min and max")
        return self


class ConstraintCreate(_In):
    """A restricted volume: while active (``start`` ≤ now < ``end``; either may be omitted; an
    ``end`` must lie after ``start`` and in the future) no lease meets it, UAVs inside are led
    out, and no destination may lie in it."""

    id: UavId
    volume: ConstraintVolume
    start: AwareDatetime | None = None
    end: AwareDatetime | None = None
    reason: Annotated[str, StringConstraints(min_length=1, max_length=500)]


class ConstraintEnu(BaseModel):
    outline: list[list[float]]
    """(x, y) vertices, metres, counter-clockwise."""
    z: list[float]


class ConstraintGeo(BaseModel):
    outline: list[list[float]]
    """``[lat, lon]`` vertices."""
    altitude: list[float]


class Constraint(BaseModel):
    id: str
    volume: dict
    """As given: ``{"box": {"min", "max"}}`` or ``{"polygon", "altitude"}``."""
    enu: ConstraintEnu
    geo: ConstraintGeo | None
    """The volume in WGS84 (None on a map without a geodetic origin)."""
    cells: int
    """Cells it closes: every free cell that meets the volume with positive volume."""
    start: str | None
    end: str | None
    active: bool
    reason: str
    created_by: str
    """The id of the token that made it."""
    created_at: str


class Constraints(BaseModel):
    constraints: list[Constraint]


class AuditEntry(BaseModel):
    at: str
    by: str
    """The id of the token that did it."""
    action: str
    target: str
    detail: dict = {}


class AuditLog(BaseModel):
    entries: list[AuditEntry]


class Airspace(BaseModel):
    tick: int
    time: float
    bounds: dict[str, list[float]]
    cell: float
    constraints: list[Constraint]
    uavs: list[UavView]
    humans: list[Human]
    metrics: Metrics


# --- operators' controls --------------------------------------------------------------------------


class PriorityIn(_In):
    priority: Annotated[int, Field(strict=True, ge=0, le=1000)]
    """Right of way, as F3548 priorities: a UAV is never pushed aside by one of lower priority."""


class EmergencyIn(_In):
    reason: Annotated[str, StringConstraints(min_length=1, max_length=500)]


class CommandIn(_In):
    """``hold`` (leases keep each UAV where it is), ``land`` (straight down to the ground or the
    roof below) or ``resume``, for the UAVs listed in ``uavs``, every UAV in ``box`` (ENU metres:
    a zone), or ``all``: exactly one of the three."""

    command: Literal["hold", "land", "resume"]
    uavs: Annotated[list[UavId], Field(min_length=1, max_length=10_000)] | None = None
    box: ConstraintBox | None = None
    all: bool = False
    reason: Annotated[str, StringConstraints(max_length=500)] = ""

    @model_validator(mode="after")
    def _one_target(self) -> CommandIn:
        if sum((self.uavs is not None, self.box is not None, self.all)) != 1:
            raise ValueError(
                "give exactly one of uavs (a list of ids), box (a zone, ENU metres) or all: true"
            )
        return self


class CommandDone(BaseModel):
    command: str
    uavs: list[str]
    """The UAVs it now applies to."""
