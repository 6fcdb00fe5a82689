"""The exclusive-space lease protocol: one set of rules for the service, training and evaluation.

A *lease* is a cuboid of cells ``[lo, hi)`` that only its UAV may occupy from its issue until
``valid_until``; its *far cell* is where the UAV is to be at the end of the step. The rules
(``docs/protocol.md`` writes them out for integrators):

* **Reservation.** A lease is valid for ``lease_ticks`` tick periods, and while it is valid its
  cells are reserved for its holder: no other UAV's new lease may contain them. So any two leases
  valid at the same moment are disjoint, provided every UAV stays inside its own.
* **Stale → contingency.** A UAV silent for ``stale_ticks`` ticks gets a *contingency* volume: its
  last lease grown once by up to ``contingency_margin`` metres per face into free cells, which
  everyone else avoids until it reports again.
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
    """Silent for ``stale_ticks``: holds a contingency volume."""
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


def clamp(point: Sequence[float], mn: Sequence[float], mx: Sequence[float]) -> tuple[float, float, float]:
    """The point of the box [mn, mx] nearest to ``point`` (``point`` itself when inside)."""
    return tuple(min(max(float(point[i]), float(mn[i])), float(mx[i])) for i in range(3))  # type: ignore[return-value]


class LeaseLike(Protocol):
    """What a client needs of a lease (the SDK's ``Lease`` is one)."""

    version: int
    valid_from: float
    valid_until: float
    min: Sequence[float]
    max: Sequence[float]
    target: Sequence[float]


def may_adopt(position: Sequence[float], lease: LeaseLike, now: float, max_speed: float) -> bool:
    """The client rule's test for a newer lease: the UAV is inside it, and can reach its target
    at ``max_speed`` before it lapses (straight, inside the box: it is convex)."""
    mn, mx = lease.min, lease.max
    if not all(mn[i] - TOL <= position[i] <= mx[i] + TOL for i in range(3)):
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

    __slots__ = ("_arrive", "_from", "_start", "lease", "max_speed", "period", "refused")

    def __init__(self, start: Sequence[float], now: float, max_speed: float, period: float = 0.1):
        self.lease: LeaseLike | None = None
        self.max_speed, self.period = max_speed, period
        self._from = tuple(float(v) for v in start)
        self._start = self._arrive = now
        self.refused = 0
        """Newer leases not adopted (outside, or too late to reach)."""

    @property
    def version(self) -> int:
        return self.lease.version if self.lease is not None else 0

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
        self.lease, self._from, self._start, self._arrive = lease, here, now, now + max(duration, 0.0)
        return True

    def position(self, now: float) -> tuple[float, float, float]:
        lease = self.lease
        if lease is None:
            return self._from
        t = min(now, lease.valid_until)
        a, b = self._from, lease.target
        span = self._arrive - self._start
        s = 1.0 if span <= 0 or t >= self._arrive else max(0.0, (t - self._start) / span)
        p = (a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s, a[2] + (b[2] - a[2]) * s)
        return clamp(p, lease.min, lease.max)

    def velocity(self, now: float) -> tuple[float, float, float]:
        lease = self.lease
        if lease is None or now >= self._arrive or now >= lease.valid_until or self._arrive <= self._start:
            return (0.0, 0.0, 0.0)
        a, b, span = self._from, lease.target, self._arrive - self._start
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
