"""The lease protocol under a bad network, in simulated time only: the real ``Engine``, one
``LeaseFollower`` client per UAV, a link that delays, reorders, loses and duplicates messages both
ways, and clients that stall. Deterministic for a seed: no sockets, no sleeps, no wall clock.

>>> sim = ProtocolSim(world, policy, SimConfig(uavs=50, ticks=200, seed=1))
>>> summary = sim.run()  # summary.overlaps, summary.server_violations, summary.arrivals, ...
"""

from __future__ import annotations

from .clients import Rogue, SimLease
from .config import RING, Event, Link, Offer, Script, SimConfig
from .sim import ProtocolSim, main
from .summary import Summary, box_keys, cells_covered_twice

__all__ = [
    "Event",
    "Link",
    "Offer",
    "ProtocolSim",
    "RING",
    "Rogue",
    "Script",
    "SimConfig",
    "SimLease",
    "Summary",
    "box_keys",
    "cells_covered_twice",
    "main",
]
