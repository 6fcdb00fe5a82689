"""The simulated clients' own parts: a rogue that breaks the client rule, and the lease message
as a client reads it, with its cells."""

from __future__ import annotations

import math
from collections.abc import Sequence

from airspace.leases import LeaseMessage


class Rogue:
    """A client that breaks the rule: flies every lease it gets (newer or older), whether it can
    reach the target in time or not, inside it or not, straight to its target, unclamped. It offers
    what the simulation reads of a ``LeaseFollower``: ``version``, ``lease``, ``offer``, ``position``,
    ``velocity``."""

    __slots__ = ("_arrive", "_from", "_start", "lease", "max_speed")

    def __init__(self, start: Sequence[float], now: float, max_speed: float):
        self.lease, self.max_speed = None, max_speed
        self._from, self._start, self._arrive = tuple(start), now, now

    @property
    def version(self) -> int:
        return self.lease.version if self.lease is not None else 0

    def offer(self, lease, now: float) -> bool:
        if lease.version == self.version:
            return False
        here = self.position(now)
        self.lease, self._from, self._start = lease, here, now
        self._arrive = now + math.dist(here, lease.target) / self.max_speed
        return True

    def position(self, now: float) -> tuple[float, float, float]:
        if self.lease is None or now >= self._arrive:
            return tuple(self.lease.target) if self.lease is not None else self._from
        s = (now - self._start) / (self._arrive - self._start)
        a, b = self._from, self.lease.target
        return (a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s, a[2] + (b[2] - a[2]) * s)

    def velocity(self, now: float) -> tuple[float, float, float]:
        if self.lease is None or now >= self._arrive:
            return (0.0, 0.0, 0.0)
        a, b, span = self._from, self.lease.target, self._arrive - self._start
        return ((b[0] - a[0]) / span, (b[1] - a[1]) / span, (b[2] - a[2]) / span)


class SimLease(LeaseMessage):
    """A lease message as its client reads it, with its cells (for the independent checks):
    ``lo``, ``hi`` and ``keys``, set by ``ProtocolSim._read``."""

    __slots__ = ("hi", "keys", "lo")
