"""The protocol's constants, the kinds of a lease and the states of a UAV, and its clock."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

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
    HELD = 6
    """An operator's hold: leases keep it where it is (until ``resume``)."""
    LANDING = 7
    """An operator's land: leases take it straight down."""
    LANDED = 8
    """Landed on the ground or a roof (or as low as it can go), after a land command."""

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
        return now - received <= self.stale_ticks * self.period + 1e-9  # (seconds: float slack)

    def held(self, lease_tick: np.ndarray, tick: int) -> np.ndarray:
        """Whether leases issued at ``lease_tick`` are still valid when tick ``tick`` decides
        (counted in ticks, not seconds: a late tick must not free cells a UAV may still be in)."""
        return lease_tick >= tick - (self.lease_ticks - 1)
