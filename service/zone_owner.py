"""One instance's share of a zoned airspace, tick by tick, over a ``ZoneStore``.

Each tick an owner (1) takes zones nobody holds, up to its share, and takes back their UAVs from
the zone's stored state; (2) reads its neighbours' edge snapshots of the tick before, and its
zones' inboxes; (3) ticks its engine; (4) commits all the zones it holds together, each fenced by
its token. Its leases go out only once those commits were written, so an owner that wakes up
after losing a zone cannot give anyone a lease there, whatever it believed when it ticked. If
any commit is refused, or the keys may lapse before the commits arrive (no commit for a TTL less
``margin_s``), it sends nothing of the tick and gives every zone up: its UAVs are forgotten, and
it takes back at once those zones still free.

A zone's stored state holds, per UAV, its lease text (``leases``) and its fields (``telemetry``:
registration, controls, telemetry, as ``Engine.adopt`` reads them), plus the zone's edge (the
inbox position read up to and the last two snapshots) and its lease log. A new owner takes the
UAVs back from those, the handoffs still in flight from the edge, and reads the inbox on from the
position. Until its first commit, its neighbours keep clear of the zone's edges (the snapshot is
missing), and the UAVs inside hold in their last leases.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from airspace.leases import Frontier, Tiling, ZoneSnapshot
from airspace.policy import Policy
from airspace.world import World

from .engine import Command, Engine, EngineError, TickResult
from .store.base import StoreError
from .store.zones import FENCED, ZoneStore
from .zoning import ADOPTED_TICKS, stored_record

log = logging.getLogger("pharos.zones")

#: ticks between two look-ups of old outbox entries in the stored state (``ZoneOwner._sweep``)
SWEEP_TICKS = 10
#: ticks an inbox message for a UAV not held (yet) waits before it is dropped
WAIT_TICKS = 5
#: the most ticks nobody ticked a zone that its new owner's first commit writes into the zone's
#: lease log, as empty entries (no lease was issued in them), so the log holds every tick
GAP_LOG_MAX = 600


@dataclass
class OwnerTick:
    """What one tick of an owner gave: the engine's result, the leases it may send (those of
    zones whose commit was written), and the zones taken and given up in it."""

    result: TickResult | None
    sent: list[tuple[str, str]] = field(default_factory=list)
    taken: list[int] = field(default_factory=list)
    lost: list[int] = field(default_factory=list)


class ZoneOwner:
    """An instance (``instance``: its name in the store) ticking some of ``tiling``'s zones.

    ``share``: how many zones it holds at most (it takes unowned ones up to that, lowest first,
    after its ``prefer`` list); None: a fair share, the zones divided by the instances alive
    (``ZoneStore.announce``), so the survivors of one that died take its zones; such an owner
    waits one TTL before it first takes any, for the others starting with it to announce
    themselves. ``ttl_ms``: how long a zone stays its without a commit (the failover time:
    another instance may take it that long after the last one)."""

    def __init__(
        self,
        instance: str,
        world: World,
        policy: Policy,
        tiling: Tiling,
        store: ZoneStore,
        *,
        ttl_ms: int = 500,
        share: int | None = None,
        prefer: Iterable[int] = (),
        clock: Callable[[], float] = time.time,
        **engine_options,
    ):
        self.instance, self.tiling, self.store, self.ttl_ms = instance, tiling, store, ttl_ms
        self.clock = clock
        self.fair = share is None
        self.share = share or 0
        self.prefer = list(prefer)
        self.engine = Engine(world, policy, **engine_options)
        #: it stops counting on its zones this long before their keys could lapse (the tick's
        #: work and the commit's way to the store must fit in it)
        self.margin_s = min(0.4 * ttl_ms / 1000, 2 * self.engine.period)
        self.tokens: dict[int, int] = {}
        #: the UAVs each held zone's stored state has (so a commit removes those that left)
        self.stored: dict[int, set[str]] = {}
        #: each held zone's last snapshot text (its edge carries it with the next one)
        self._edges: dict[int, str] = {}
        #: each held zone's inbox position read up to (committed with its edge)
        self.inbox_at: dict[int, str] = {}
        #: inbox messages for UAVs not held yet (a handoff on its way): (tick posted, message)
        self._waiting: list[tuple[int, dict]] = []
        self.messages_total = 0
        self.messages_rejected = 0
        self.messages_dropped = 0
        self._next_sweep = 0
        #: when the last commit of every held zone went through (its keys last a TTL from there)
        self._renewed_at: float | None = None
        #: per zone taken over: the last tick its previous owner stored (not to be written again)
        self._floor: dict[int, int] = {}
        #: per held zone: the last tick its lease log has (from this owner's commits)
        self._logged: dict[int, int] = {}
        self._first_tick: int | None = None
        self._alive: list[str] = []

    # --- zones --------------------------------------------------------------------------------

    def _take(self, tick: int) -> list[int]:
        """Zones nobody holds, up to the share: taken, with their UAVs."""
        if self.fair:
            if self._first_tick is None:
                self._first_tick = tick
            # (alive as long as it could hold a zone: one that died leaves the count with its zones)
            try:
                self._alive = self.store.announce(self.instance, self.ttl_ms)
            except StoreError:  # (the node with the list is away: go on with the last one)
                pass
            if (tick - self._first_tick) * self.engine.period * 1000 < self.ttl_ms:
                return []
            self.share = -(-self.tiling.count // max(len(self._alive), 1))
            if len(self.tokens) > self.share:  # (it started alone): what is over its share, at once
                keep = sorted(self.tokens, key=lambda z: (z not in self.prefer[: self.share], z))
                self._release(*keep[self.share :])
                return []
        room = self.share - len(self.tokens)
        if room <= 0:
            return []
        rest = [z for z in range(self.tiling.count) if z not in self.prefer]
        candidates = [z for z in [*self.prefer, *rest] if z not in self.tokens]
        owners = self.store.owners([self.tiling.name(z) for z in candidates])
        taken: list[int] = []
        restoring = False
        try:
            for z in candidates:
                if len(taken) >= room:
                    break
                held = owners[self.tiling.name(z)]
                if held is not None and held.instance != self.instance:  # (its own earlier run's: at once)
                    continue
                token = self.store.acquire(self.tiling.name(z), self.instance, self.ttl_ms)
                if token:
                    self.tokens[z] = token
                    taken.append(z)
            if taken:
                restoring = True
                self._retarget()
                if any([self._restore(z) for z in taken]):
                    self._sweep(force=True)  # (a previous owner may have had their confirmation)
                self._adopt_own()
        except StoreError:
            # the store went away halfway: no zone stays half taken (held without its UAVs or its
            # inbox position); their keys lapse, or it takes them again once the store answers
            if restoring:
                self._give_up(*(z for z in taken if z in self.tokens))
            else:
                for z in taken:
                    del self.tokens[z]
            raise
        return taken

    def _adopt_own(self) -> None:
        """Handoffs this owner sent (or took over from a zone's edge) that are bound for a zone
        it now holds itself: it takes those UAVs over (nobody else will)."""
        e = self.engine
        for uav, record in list(e.zones.outbox.items()):
            if uav not in e.slot_of and e.zones.frontier.owns(np.asarray(record["far"])):
                self._adopt(record)

    def _adopt(self, record: dict) -> None:
        try:
            self.engine.adopt(record)
        except EngineError as exc:  # (e.g. max_uavs: its sender keeps it, and its box held)
            log.error("zone owner %s: cannot take over UAV %s: %s", self.instance, record["id"], exc)

    def _retarget(self) -> None:
        e = self.engine
        if not self.tokens:
            return
        frontier = Frontier(self.tiling, self.tokens)
        if e.zones is None:
            e.join_zones(frontier)
        else:
            e.zones.retarget(frontier)

    def _restore(self, zone: int) -> bool:
        """Take back a zone's UAVs from its stored records, and its handoffs in flight; whether
        the zone had an edge (an owner before)."""
        name, e = self.tiling.name(zone), self.engine
        leases, fields = self.store.zone_leases(name), self.store.zone_telemetry(name)
        for uav, text in leases.items():
            if uav not in e.slot_of:
                self._adopt(stored_record(self.tiling, uav, text, fields.get(uav)))
        self.stored[zone] = set(leases)
        # (ticks it stored are not written again: a clock behind the last owner's must catch up)
        self._floor[zone] = self.store.zone_tick(name)
        edge = self.store.edges([name])[name]
        self.inbox_at[zone] = "0"
        if edge is not None:
            self.inbox_at[zone], snaps = self._edge(edge.text)
            for record in snaps[-1].handoffs:
                e.zones.outbox.setdefault(record["id"], record)
        return edge is not None

    def _sweep(self, tick: int = 0, force: bool = False) -> None:
        """Drop the outbox entries whose UAV a zone's stored state has by now: taken over,
        whatever happened to the confirmation (it is listed for ``ADOPTED_TICKS`` only, and a
        new owner of the sending zone never saw it). Looked up for entries older than that, at
        most every ``SWEEP_TICKS``."""
        outbox = self.engine.zones.outbox
        old = [u for u, r in outbox.items() if force or tick - r["tick"] > ADOPTED_TICKS]
        if not old or (not force and tick < self._next_sweep):
            return
        self._next_sweep = tick + SWEEP_TICKS
        stored = set().union(*(self.store.zone_leases(self.tiling.name(z)) for z in range(self.tiling.count)))
        for uav in old:
            if uav in stored:
                del outbox[uav]

    def _release(self, *zones: int) -> None:
        """Hand zones back (more than a fair share): their state is committed, other instances
        take them at their next tick and their UAVs from the stored records."""
        tokens = {z: self.tokens[z] for z in zones}
        self._give_up(*zones)
        for z, token in tokens.items():
            self.store.release(self.tiling.name(z), self.instance, token)

    def _give_up(self, *zones: int) -> None:
        """Another instance holds these zones now (or may): forget their UAVs (their leases of
        this tick are not sent). One retarget for all of them: a large world's frontier costs."""
        e = self.engine
        gone = set(zones)
        for zone in gone:
            del self.tokens[zone]
            self.stored.pop(zone, None)
            self._edges.pop(zone, None)
            self.inbox_at.pop(zone, None)
            self._floor.pop(zone, None)
            self._logged.pop(zone, None)
        for uav, slot in list(e.slot_of.items()):
            if int(self.tiling.zone_of_cells(e.leases.far[slot])) in gone:
                e.forget(uav)
        for uav, record in list(e.zones.outbox.items()):
            if record["from"] in gone:  # (the zone's edge has it: its new owner sends it on)
                del e.zones.outbox[uav]
        if self.tokens:
            self._retarget()
        else:
            e.leave_zones()
            self._renewed_at = None

    def _edge(self, text: str) -> tuple[str, list[ZoneSnapshot]]:
        """A zone's edge as its owner commits it: the inbox position read up to, and the
        snapshots of its last two ticks, oldest first (a neighbour that runs ahead still leaves
        the one of the tick before to read)."""
        d = json.loads(text)
        return d["inbox"], [ZoneSnapshot.of(s, self.tiling) for s in d["snapshots"]]

    # --- the tick -----------------------------------------------------------------------------

    def tick(self, now: float, tick: int) -> OwnerTick:
        """Tick ``tick`` (the airspace's: every owner numbers ticks alike) at time ``now``."""
        e = self.engine
        e.resume_at(tick - 1)
        lapsed = []
        if self.tokens and self._lapsing():
            lapsed = list(self.tokens)  # (no commit for about a TTL: each may be another's by now)
            self._give_up(*lapsed)
        taken = self._take(tick)
        if not self.tokens:
            return OwnerTick(None, taken=taken, lost=lapsed)
        if self._renewed_at is None:  # (taken just now: they last a TTL from here at least)
            self._renewed_at = self.clock()
        zl = e.zones
        self._sweep(tick)
        names = [self.tiling.name(z) for z in zl.frontier.neighbours]
        for edge in self.store.edges(names).values():
            if edge is not None:  # (the newest before this tick: a neighbour may be ahead)
                before = [s for s in self._edge(edge.text)[1] if s.tick < tick]
                if before:
                    e.receive(before[-1])
        self._read_inbox(now, tick)
        result = e.step(now)
        out = self._commit(result, tick, taken, now)
        out.lost = lapsed + out.lost
        return out

    def _log(self, zone: int, tick: int, text: str) -> str | list[tuple[int, str]]:
        """A commit's lease-log entries: the tick's leases, after an empty entry for each tick
        since the log's last (nobody issued a lease in them): the ticks of a takeover, and those
        this owner skipped (a tick that ran over its period is followed by the next one due)."""
        floor = self._logged.get(zone) or self._floor.get(zone, 0)
        if floor <= 0 or floor >= tick - 1:
            return text
        return [*((t, "[]") for t in range(max(floor + 1, tick - GAP_LOG_MAX), tick)), (tick, text)]

    def _lapsing(self) -> bool:
        """Whether its zones' keys may lapse before a commit sent now arrives: a TTL since the
        last commit that renewed them all, less ``margin_s``. It then gives every zone up rather
        than write some and be refused others (a UAV moving between two of its zones would end up
        in both zones' states)."""
        return (
            self._renewed_at is not None
            and self.clock() - self._renewed_at >= self.ttl_ms / 1000 - self.margin_s
        )

    def _read_inbox(self, now: float, tick: int) -> None:
        """What instances posted for the held zones' UAVs since the last read: registrations,
        destinations, telemetry, operators' controls and deregistrations, into the engine. A
        message for a UAV this owner does not hold goes on to the zone it was handed to, or, if
        none, waits a few ticks (its handoff may be on the way), then is dropped."""
        names = {self.tiling.name(z): z for z in self.tokens}
        got = self.store.inbox({n: self.inbox_at[z] for n, z in names.items()})
        fresh = []
        for name, messages in got.items():
            if messages:
                self.inbox_at[names[name]] = messages[-1][0]
                fresh += [json.loads(text) for _, text in messages]
        self.messages_total += len(fresh)
        waiting, self._waiting = self._waiting, []
        for posted, message in [*waiting, *((tick, m) for m in fresh)]:
            self._apply(message, now, tick, posted)

    def _apply(self, m: dict, now: float, tick: int, posted: int) -> None:
        e = self.engine
        try:
            uav = m["id"]
            if m["type"] == "register" and uav not in e.slot_of:
                e.register(uav)
                if m.get("priority"):
                    e.set_priority(uav, m["priority"])
                if m.get("emergency"):
                    e.set_emergency(uav, True)
                if m.get("command"):
                    e.set_command([uav], Command(m["command"]))
                if m.get("destination") is not None:
                    e.set_destination(uav, m["destination"])
                if m.get("position") is not None:
                    e.ingest(uav, m["position"], [0.0, 0.0, 0.0], None, now=now, registration=True)
                return
            if uav not in e.slot_of:
                sent = e.zones.outbox.get(uav)
                if sent is not None:  # handed over: on to its zone's inbox
                    self.store.post(self.tiling.name(sent["zone"]), [json.dumps(m)])
                elif tick - posted < WAIT_TICKS:
                    self._waiting.append((posted, m))
                else:
                    self.messages_dropped += 1
                return
            if m["type"] == "deregister":  # (its last lease stays reserved until it lapses)
                e.deregister(uav)
            elif m["type"] == "priority":
                e.set_priority(uav, m["priority"])
            elif m["type"] == "emergency":
                e.set_emergency(uav, bool(m["on"]))
            elif m["type"] == "command":
                e.set_command([uav], Command(m["command"]))
            elif m["type"] == "telemetry":
                e.ingest(uav, m["position"], m["velocity"], m.get("t"), now=now,
                         lease_version=m.get("lease_version"))  # fmt: skip
            elif m["type"] == "destination":
                e.set_destination(uav, m["position"])
        except EngineError:
            self.messages_rejected += 1
        except (KeyError, TypeError, ValueError, AttributeError) as exc:  # (not ours to crash on)
            self.messages_rejected += 1
            log.warning("zone owner %s: a malformed inbox message (%s: %s) skipped", self.instance,
                        type(exc).__name__, exc)  # fmt: skip

    def _commit(self, result: TickResult, tick: int, taken: list[int], now: float) -> OwnerTick:
        e = self.engine
        by_zone: dict[int, dict[str, str]] = {z: {} for z in self.tokens}
        fields_by_zone: dict[int, dict[str, str]] = {z: {} for z in self.tokens}
        texts: dict[int, list[str]] = {z: [] for z in self.tokens}
        held = np.array([e.slot_of.get(u, -1) for u in result.uav_ids], dtype=np.int64)
        zone = self.tiling.zone_of_cells(e.leases.far[np.maximum(held, 0)]) if len(held) else held
        # (a UAV new in a zone's state, from another of this owner's zones too: its fields with it)
        arrived = [
            s for u, s, z in zip(result.uav_ids, held.tolist(), zone.tolist(), strict=True)
            if s >= 0 and u not in self.stored.get(z, ())
        ]  # fmt: skip
        fields = e.zone_fields(held[held >= 0], tick, arrived)
        zone_of_uav: dict[str, int] = {}
        for uav, text, slot, z in zip(
            result.uav_ids, result.texts, held.tolist(), zone.tolist(), strict=True
        ):
            if slot < 0:  # handed over in this tick: its lease goes in the zone it left
                z = e.zones.outbox[uav]["from"]
            else:
                by_zone[z][uav] = text
                if uav in fields:
                    fields_by_zone[z][uav] = fields[uav]
            zone_of_uav[uav] = z
            if z in texts:
                texts[z].append(text)
        snaps = {s.zone: s.text(self.tiling) for s in result.snapshots}
        held = list(self.tokens.items())
        commits = []
        for z, token in held:
            before = self._edges.get(z)
            shots = snaps[z] if before is None else f"{before},{snaps[z]}"
            commits.append(dict(
                zone=self.tiling.name(z), instance=self.instance, token=token, ttl_ms=self.ttl_ms, tick=tick,
                leases=by_zone[z], telemetry=fields_by_zone[z],
                removed=self.stored.get(z, set()) - set(by_zone[z]),
                edge='{"inbox":' + json.dumps(self.inbox_at[z]) + ',"snapshots":[' + shots + "]}",
                log=self._log(z, tick, "[" + ",".join(texts[z]) + "]"),
            ))  # fmt: skip
        if self._lapsing():  # (the tick took too long: its commits might come after the keys lapse)
            lost = list(self.tokens)
            self._give_up(*lost)
            return OwnerTick(result, [], taken, lost)
        renewing = self.clock()  # (before the commits are sent: the keys last a TTL from here at least)
        written = self.store.commit_many(commits)
        if FENCED in written:
            # another instance holds one of its zones: it sends nothing of this tick, and steps
            # down from all of them (a UAV may have moved between a lost zone and a kept one);
            # those still its own it takes back at once, from what it just stored
            lost = list(self.tokens)
            self._give_up(*lost)
            return OwnerTick(result, [], taken, lost)
        self._renewed_at = renewing
        for z, _ in held:
            self._logged[z] = tick
            self.stored[z] = set(by_zone[z])
            self._edges[z] = snaps[z]
        behind = {z for z, _ in held if tick <= self._floor.get(z, 0)}  # (stored already: not written)
        sent = [
            (uav, text)
            for uav, text in zip(result.uav_ids, result.texts, strict=True)
            if zone_of_uav[uav] not in behind
        ]
        return OwnerTick(result, sent, taken, [])
