"""An engine's side of the zones it ticks: its neighbours' snapshots, the UAVs it hands over and
takes over, and what it publishes each tick (``airspace.leases.zones`` holds the rule).

A UAV crosses from zone A to zone B in three steps:

1. A's tick issues it a lease whose far cell is in B. A sends that lease to the UAV as usual and
   puts the UAV's record in its *outbox*: A's snapshots carry it, and A keeps its lease box
   reserved, tick after tick, until B says it has the UAV (the aircraft is inside that box, and
   stays there after the lease lapses, until someone gives it another).
2. B's owner reads A's snapshot before its next tick and *adopts* the UAV from the record (its
   registration, telemetry and that lease), then plans it like any other.
3. B's snapshots list the UAV as adopted; when A reads that, the outbox entry goes.

So a UAV always has exactly one planner or is held in place, and its space is reserved
throughout, whatever the delay between the two owners (``docs/protocol.md``, "Zones", says what
a failover in the middle of it does, and the one case not covered yet).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from airspace.leases import box_cells
from airspace.leases.zones import Frontier, ZoneSnapshot

#: ticks an owner keeps listing a UAV it adopted (its sender drops the outbox entry on reading it)
ADOPTED_TICKS = 50
#: ticks an adoption is remembered (a late copy of the handoff is then ignored)
ADOPTED_MEMORY = 600
#: a UAV's fields (registration, telemetry, controls) go to its zone's state when they change,
#: and at least every this many ticks (its lease goes every tick)
FIELDS_EVERY = 10


@dataclass
class Published:
    """The lease boxes an owner published after one tick (cells, with each one's zone)."""

    tick: int
    lo: np.ndarray
    hi: np.ndarray
    zone: np.ndarray


class ZoneLink:
    """The boundary state of one owner (``frontier`` says which zones it ticks)."""

    def __init__(self, frontier: Frontier):
        self.frontier = frontier
        self.tiling = frontier.tiling
        #: the newest snapshot of each neighbouring zone
        self.foreign: dict[int, ZoneSnapshot] = {}
        #: UAVs handed to another zone, until it says it has them: id → record
        self.outbox: dict[str, dict] = {}
        #: UAVs taken over: id → (lease version taken at, tick)
        self.adopted: dict[str, tuple[int, int]] = {}
        #: what this owner published after its last tick
        self.last: Published | None = None
        #: lease versions: tick · 2³² + (zone base) · 2²⁰ + a count, unique across owners
        self.version_base = min(frontier.owned)
        if self.tiling.count > 1 << 12:
            raise ValueError(f"at most 4096 zones, got {self.tiling.count}")
        self.handoffs_total = 0
        self.adoptions_total = 0
        self._around = {z: set(self.tiling.neighbours(z)) for z in frontier.owned}

    def retarget(self, frontier: Frontier) -> None:
        """The owner took or gave up zones: the same boundary state, a new frontier."""
        self.frontier = frontier
        self.version_base = min(frontier.owned)
        self._around = {z: set(self.tiling.neighbours(z)) for z in frontier.owned}
        for z in frontier.owned:
            self.foreign.pop(z, None)

    # --- reading the neighbours -------------------------------------------------------------

    def receive(self, snapshot: ZoneSnapshot, known: set[str] | dict) -> list[dict]:
        """Take in a neighbour's snapshot (older than the one held: ignored); returns the handoff
        records this owner is to adopt (for its zones, of UAVs it does not hold)."""
        held = self.foreign.get(snapshot.zone)
        if held is not None and held.tick >= snapshot.tick:
            return []
        self.foreign[snapshot.zone] = snapshot
        for uav, version in snapshot.adopted.items():
            sent = self.outbox.get(uav)
            if sent is not None and sent["version"] <= version:
                del self.outbox[uav]
        take = []
        for record in snapshot.handoffs:
            uav, version = record["id"], record["version"]
            if uav in known or self.adopted.get(uav, (0, 0))[0] >= version:
                continue
            far = np.asarray(record["far"], dtype=np.int64)
            if self.frontier.owns(far):
                take.append(record)
        return take

    def adopted_now(self, uav: str, version: int, tick: int) -> None:
        self.adopted[uav] = (version, tick)
        self.outbox.pop(uav, None)  # (handed back before its first handoff was confirmed)
        self.adoptions_total += 1

    def unknown(self, tick: int) -> list[int]:
        """Neighbouring zones without a snapshot of tick ``tick − 1``."""
        seen = self.foreign
        return [z for z in self.frontier.neighbours if z not in seen or seen[z].tick != tick - 1]

    def foreign_boxes(self, tick: int, mine: set[str] | dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The neighbours' published lease boxes of tick ``tick − 1`` (cells) and their zones;
        the boxes of UAVs this owner holds now (just adopted) are left out of the first two."""
        los, his, zones, own = [], [], [], []
        for s in self.foreign.values():
            if s.tick != tick - 1 or not len(s.lo):
                continue
            los.append(s.lo)
            his.append(s.hi)
            zones.append(self.tiling.zone_of_cells(s.far))
            own.append(np.array([u in mine for u in s.ids], dtype=bool))
        if not los:
            empty = np.zeros((0, 3), np.int64)
            return empty, empty, np.zeros(0, np.int64), np.zeros(0, bool)
        return np.concatenate(los), np.concatenate(his), np.concatenate(zones), np.concatenate(own)

    def pending_boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The lease boxes of UAVs handed over and not yet confirmed (held until they are)."""
        if not self.outbox:
            empty = np.zeros((0, 3), np.int64)
            return empty, empty, empty
        rec = list(self.outbox.values())
        return (
            np.array([r["lo"] for r in rec], dtype=np.int64),
            np.array([r["hi"] for r in rec], dtype=np.int64),
            np.array([r["far"] for r in rec], dtype=np.int64),
        )

    # --- publishing -------------------------------------------------------------------------

    def snapshots(self, tick: int, ids: list[str | None], lo: np.ndarray, hi: np.ndarray,
                  far: np.ndarray) -> list[ZoneSnapshot]:  # fmt: skip
        """One snapshot per owned zone after tick ``tick``: the given leases (this tick's, of
        this owner's UAVs) that a neighbour needs, in the snapshot of the zone of their far
        cell, and the boxes of the UAVs handed over and not yet confirmed, in that of the zone
        they left (each lease's zone, for the permissions, stays that of its far cell); in
        each, the outbox entries bound for one of that zone's neighbours."""
        where = self.tiling.zone_of_cells(far) if len(far) else np.zeros(0, np.int64)
        if self.outbox:  # (their boxes stay held, and published, until the receiver has them)
            plo, phi, pfar = self.pending_boxes()
            ids = [*ids, *self.outbox]
            lo, hi, far = np.concatenate([lo, plo]), np.concatenate([hi, phi]), np.concatenate([far, pfar])
            where = np.concatenate([where, [r["from"] for r in self.outbox.values()]])
        zone = self.tiling.zone_of_cells(far) if len(far) else np.zeros(0, np.int64)
        keep = self.frontier.published(lo, hi) if len(lo) else np.zeros(0, bool)
        self.last = Published(tick, lo[keep], hi[keep], zone[keep])
        recent = {u: v for u, (v, t) in self.adopted.items() if tick - t <= ADOPTED_TICKS}
        self.adopted = {u: vt for u, vt in self.adopted.items() if tick - vt[1] <= ADOPTED_MEMORY}
        out = []
        for z in sorted(self.frontier.owned):
            at = np.flatnonzero(keep & (where == z))
            out.append(
                ZoneSnapshot(
                    zone=z,
                    tick=tick,
                    ids=[ids[i] for i in at.tolist()],
                    lo=lo[at],
                    hi=hi[at],
                    far=far[at],
                    handoffs=[r for r in self.outbox.values() if r["zone"] in self._around[z]],
                    adopted=recent,  # (in every zone's: the sender reads the one it borders)
                )
            )
        return out

    def hand_over(self, uav: str, fields: dict, lease_text: str, version: int, tick: int, lo, hi, far,
                  origin) -> None:  # fmt: skip
        """Put a UAV leaving this owner's zones in the outbox, with what the receiving owner
        takes it back from (``record``), the tick of its lease and the zone it left (of
        ``origin``, its cell)."""
        far = [int(v) for v in far]
        zone = int(self.tiling.zone_of_cells(np.array(far)))
        rec = record(uav, fields, lease_text, version, zone, lo, hi, far)
        left = int(self.tiling.zone_of_cells(np.asarray(origin)))
        rec["from"] = left if left in self.frontier.owned else min(self.frontier.owned)
        rec["tick"] = int(tick)
        self.outbox[uav] = rec
        self.handoffs_total += 1


def record(uav: str, fields: dict, lease_text: str, version: int, zone: int, lo, hi, far) -> dict:
    """A UAV as an owner hands it over, and as a new owner takes it back: its lease (text, cell
    box, far cell, version), the zone of its far cell, and ``fields`` (registration, telemetry
    and controls, as ``Engine.adopt`` reads them)."""
    return {
        "id": uav,
        "version": int(version),
        "lease": lease_text,
        "lo": [int(v) for v in lo],
        "hi": [int(v) for v in hi],
        "far": [int(v) for v in far],
        "zone": int(zone),
        **fields,
    }


#: a UAV's fields when a zone's state has its lease only (they are written with its first lease
#: there, so this should not happen): it is taken back without a destination rather than lost
NO_FIELDS = {
    "destination": None, "mission_tick": 0, "priority": 0, "emergency": False, "command": 0, "ack": -1,
    "violations": 0, "flown": True, "telemetry": None,
}  # fmt: skip


def stored_record(tiling, uav: str, lease_text: str, fields_text: str | None) -> dict:
    """A UAV back from a zone's stored state: its lease (the ``leases`` hash) and its fields (the
    ``telemetry`` hash, written with its first lease in the zone, when they change, and every
    ``FIELDS_EVERY`` ticks)."""
    lease = json.loads(lease_text)
    lo, hi = box_cells(tiling.world.p_min, tiling.world.cell, lease["min"], lease["max"])
    far = tiling.world.cell_index(np.asarray(lease["target"], dtype=np.float64))
    zone = int(tiling.zone_of_cells(far))
    fields = NO_FIELDS if fields_text is None else json.loads(fields_text)
    return record(uav, fields, lease_text, lease["version"], zone, lo, hi, far)
