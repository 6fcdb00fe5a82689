"""The client's side: a lease message as a client reads it, and the client rule (``LeaseFollower``)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

from .boxes import clamp, contains_one, widened_one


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
    if not contains_one(widened_one(lease.min, lease.max), *position):
        return False
    return now + math.dist(position, lease.target) / max_speed <= lease.valid_until


class LeaseFollower:
    """One client's side of the protocol: which lease it flies and where that puts it.

    ``offer(lease, now)`` for every lease message (duplicates and older versions are ignored);
    ``position(now)`` is where the UAV is, always inside the lease it flies; ``version`` is what
    its reports name. Motion: straight to the target at ``max_speed`` at most, arriving no earlier
    than ``period`` after the lease's ``valid_from`` (one step per tick) yet never after its
    ``valid_until`` (a period estimated too long, e.g. across an outage, must not leave the UAV
    short of the target, outside the next lease), every point clamped to the box; after
    ``valid_until`` it holds where it was then.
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
        # (may_adopt checked the speed: it arrives in time)
        step_ends = min(lease.valid_from + self.period, lease.valid_until)
        duration = max(step_ends - now, math.dist(here, lease.target) / self.max_speed)
        self.lease, self.version, self._from, self._start = lease, lease.version, here, now
        self._arrive = now + max(duration, 0.0)
        self.holds_from = min(self._arrive, lease.valid_until)
        self._end = self._along(self.holds_from)
        return True

    def _along(self, t: float) -> tuple[float, float, float]:
        """Where the straight flight of the lease flown puts the UAV at ``t``, clamped to the box."""
        lease, a = self.lease, self._from
        b, span = lease.target, self._arrive - self._start
        s = 1.0 if span <= 0 or t >= self._arrive else max(0.0, (t - self._start) / span)
        p = (a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s, a[2] + (b[2] - a[2]) * s)
        return clamp(p, lease.min, lease.max)

    def position(self, now: float) -> tuple[float, float, float]:
        if now >= self.holds_from or self.lease is None:  # arrived, lapsed, or no lease yet: it holds
            return self._end
        return self._along(now)

    def velocity(self, now: float) -> tuple[float, float, float]:
        if now >= self.holds_from or self.lease is None or self._arrive <= self._start:
            return (0.0, 0.0, 0.0)
        a, b, span = self._from, self.lease.target, self._arrive - self._start
        return ((b[0] - a[0]) / span, (b[1] - a[1]) / span, (b[2] - a[2]) / span)
