"""What one protocol simulation is made of: the events between ticks, what a client did with a
lease, the simulated link, scripted events, and the configuration."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from airspace.leases import SIM_MAX_SPEED

RING = 8
"""Ticks of messages kept for delivery: a message arrives within its delay (at most
``RING - 2`` ticks) plus one period of its sending tick."""


class Event(IntEnum):
    """What happens between two ticks; at one instant, in this order."""

    REPORT = 0
    """A client sends its telemetry."""
    TELEMETRY = 1
    """The server receives a report."""
    LEASE = 2
    """A client receives a lease message."""
    WAKE = 3
    """A stalled client resumes and reads the messages that queued up."""


class Offer(IntEnum):
    """What a client did with a lease message."""

    ADOPTED = 0
    REFUSED = 1
    """Newer, but the client was outside it or could not reach its target in time."""
    SAME = 2
    """The version it flies already: a duplicate, or the same lease issued again."""
    OLDER = 3
    """Older than the one it flies: reordered on the way."""


@dataclass(frozen=True)
class Link:
    """One direction of the network; times in tick periods."""

    max_delay_ticks: float = 3.0
    """No message takes longer."""
    latency_ticks: float = 0.5
    """Each client's fixed latency, drawn uniform in [0, this)."""
    jitter_ticks: float = 0.4
    """Mean of each message's exponential extra delay (past one period it overtakes the next)."""
    loss: float = 0.05
    duplicate: float = 0.02
    """Probability that a message that gets through comes twice (the copy with its own delay)."""

    def draw(self, rng: np.random.Generator, latency: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One message from each of ``len(latency)`` senders → the copies that arrive: (sender
        index, delay in ticks), both (C,)."""
        m = len(latency)
        through = rng.random(m) >= self.loss
        twice = through & (rng.random(m) < self.duplicate)
        who = np.concatenate([np.flatnonzero(through), np.flatnonzero(twice)])
        extra = rng.exponential(self.jitter_ticks, len(who))
        return who, np.minimum(latency[who] + extra, self.max_delay_ticks)


@dataclass(frozen=True)
class Script:
    """Chosen events on top of the random ones (for tests of one corner case)."""

    leases: Mapping[tuple[int, int], Sequence[float]] = field(default_factory=dict)
    """(client, tick) → delays (ticks) of the copies of that tick's lease to the client:
    ``()`` loses it, two values duplicate it."""
    reports: Mapping[tuple[int, int], Sequence[float]] = field(default_factory=dict)
    """(client, tick) → delays of the copies of the client's report sent after that tick."""
    stalls: Sequence[tuple[int, float, float]] = ()
    """(client, start in ticks, length in ticks): stalls besides the random ones."""


@dataclass(frozen=True)
class SimConfig:
    """One simulation: the fleet, the network, the clients."""

    uavs: int = 50
    """N: UAVs, one client each."""
    ticks: int = 200
    seed: int = 0
    """Drives everything: placement, destinations, link, stalls."""
    up: Link = field(default_factory=Link)
    """Client → server (telemetry)."""
    down: Link = field(default_factory=Link)
    """Server → client (leases)."""
    stall_rate: float = 0.003
    """Per client and tick: probability that a stall starts."""
    max_stall_ticks: float = 10.0
    """A stall lasts uniform in (0, this) ticks."""
    rogues: int = 0
    """Clients 0 .. rogues−1 break the client rule (``Rogue``); the checks are of the others."""
    max_speed: float = SIM_MAX_SPEED
    """m/s the clients fly at most."""
    tick_ms: float = 100.0
    start: float = 1000.0
    """Simulated time of tick 0, seconds."""
    script: Script = field(default_factory=Script)
    trace: frozenset[int] = frozenset()
    """Clients whose every event goes into ``ProtocolSim.trace`` as (time, what, client, lease
    version, kind, detail): "issue" (detail: valid_until), "offer" (an ``Offer``), "report"
    (position), "telemetry" (detail: the report's t; kind: "accepted" or the refused field),
    "stall" (detail: its end)."""
