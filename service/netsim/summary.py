"""What a simulation counts (``Summary``), and the vectorised cell counts its checks use."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from airspace.world import World

from .config import Offer


def box_keys(world: World, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every cell of each box ``[lo, hi)`` (M, 3): (keys, index of its box), both (Σ cells,)."""
    size = np.maximum(hi - lo, 0)
    count = np.prod(size, axis=1)
    owner = np.repeat(np.arange(len(lo)), count)
    local = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    sy, sz = size[owner, 1], size[owner, 2]
    offset = np.stack([local // (sy * sz), (local // sz) % sy, local % sz], axis=1)
    return world.key(lo[owner] + offset), owner


def cells_covered_twice(keys: np.ndarray) -> int:
    """Cells listed more than once (the leases they come from overlap)."""
    _, n = np.unique(keys, return_counts=True)
    return int(np.count_nonzero(n > 1))


@dataclass
class Summary:
    uavs: int
    ticks: int
    seed: int
    rogues: int = 0
    wall_s: float = 0.0
    """Wall-clock seconds of the run (the only wall-clock number; no check reads it)."""
    leases: int = 0
    """Lease messages issued."""
    contingency_leases: int = 0
    conflict_leases: int = 0
    bad_leases: int = 0
    """Issued leases that meet a building or leave the world."""
    offers: Counter = field(default_factory=Counter)
    """Offer → count, compliant clients."""
    stalls: int = 0
    link: Counter = field(default_factory=Counter)
    """'lease sent/arrived/lost/duplicated', 'report sent/...'."""
    overlaps_tick: int = 0
    """Cells in two flown, valid leases at a tick (vectorised count)."""
    overlaps_adoption: int = 0
    """Cells in two flown, valid leases when a client adopted one (incremental count)."""
    intrusions: int = 0
    """A client without a valid lease (holding where its last one left it) in a cell of another's
    flown valid lease, or of another holding client: when it starts holding or the other adopts."""
    intrusions_tick: int = 0
    """The same, counted from scratch at every tick (vectorised)."""
    strays: int = 0
    """At a tick, a client holding outside its leases of that tick and of the one before: the
    tick kept the others out of neither, so it could hand the cell the client is in to anyone."""
    reports_outside: int = 0
    """Reports outside the lease their client flies (client side), compliant clients."""
    rogue_reports_outside: int = 0
    server_violations: int = 0
    compliant_violations: int = 0
    rogue_violations: int = 0
    conflicts_total: int = 0
    refused_reports: Counter = field(default_factory=Counter)
    """(compliant?, field) → reports the server refused (409 't': older than one it has)."""
    arrivals: int = 0
    """The engine's ``arrivals_total``."""
    client_arrivals: int = 0
    latency: list[float] = field(default_factory=list)
    """Ticks from a lease's issue to its adoption, compliant clients."""

    @property
    def overlaps(self) -> int:
        return self.overlaps_tick + self.overlaps_adoption

    def checks(self) -> dict[str, int]:
        """Each safety check's count of failures; 0 everywhere: the protocol held. A rogue may make
        the engine hand out conflict leases, so conflicts count only without rogues."""
        return {
            "overlaps": self.overlaps,
            "intrusions": self.intrusions + self.intrusions_tick,
            "strays": self.strays,
            "reports outside": self.reports_outside,
            "server violations": self.compliant_violations,
            "leases into buildings or out of the world": self.bad_leases,
            "engine conflicts": self.conflicts_total if not self.rogues else 0,
            "reports refused, except as older": sum(
                n for (ok, f), n in self.refused_reports.items() if ok and f != "t"
            ),
        }

    def failures(self) -> list[str]:
        return [f"{what}: {n}" for what, n in self.checks().items() if n]

    def lines(self) -> list[str]:
        lat = np.percentile(self.latency, [50, 99]) if self.latency else (math.nan, math.nan)
        o, lk = self.offers, self.link
        refused = ", ".join(
            f"{'' if c else 'rogue '}{f}: {n}" for (c, f), n in sorted(self.refused_reports.items())
        )
        return [
            f"{self.uavs} UAVs × {self.ticks} ticks, seed {self.seed}: {self.wall_s:.1f} s wall, "
            f"{self.ticks / max(self.wall_s, 1e-9):.1f} ticks/s",
            f"leases {self.leases} (contingency {self.contingency_leases}, conflict {self.conflict_leases}), "
            f"into buildings or out of the world {self.bad_leases}",
            f"link: leases {lk['lease arrived']} arrived / {lk['lease lost']} lost / "
            f"{lk['lease duplicated']} duplicated; reports {lk['report arrived']} / {lk['report lost']} / "
            f"{lk['report duplicated']}; stalls {self.stalls}",
            f"adoptions {o[Offer.ADOPTED]}, refusals {o[Offer.REFUSED]}, same version {o[Offer.SAME]}, "
            f"older {o[Offer.OLDER]}; lease latency p50 {lat[0]:.2f} / p99 {lat[1]:.2f} ticks",
            f"overlaps {self.overlaps} (at ticks {self.overlaps_tick}, at adoptions "
            f"{self.overlaps_adoption}), intrusions {self.intrusions} (at ticks {self.intrusions_tick}), "
            f"strays {self.strays}, engine conflicts {self.conflicts_total}",
            f"reports outside {self.reports_outside} (rogue {self.rogue_reports_outside}), server "
            f"violations {self.server_violations} (compliant {self.compliant_violations}, rogue "
            f"{self.rogue_violations})",
            f"reports refused by the server: {refused or 'none'}",
            f"arrivals {self.arrivals} (client side {self.client_arrivals})",
        ]
