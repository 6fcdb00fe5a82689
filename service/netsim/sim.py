"""The simulation: the engine and its clients over the simulated link, one tick period at a time,
with every check counted from the clients' side; ``main`` is ``pharos sim protocol``."""

from __future__ import annotations

import gc
import heapq
import json
import math
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from airspace.leases import LeaseFollower, box_cells, contains
from airspace.world import World
from service.engine import Engine, EngineError

from .clients import Rogue, SimLease
from .config import RING, Event, Offer, SimConfig
from .summary import Summary, box_keys, cells_covered_twice

_ADOPTED, _REFUSED, _SAME, _OLDER = (int(o) for o in Offer)  # the hot path's plain ints


class ProtocolSim:
    """The engine and its clients over the simulated link, one tick period at a time."""

    def __init__(self, world: World, policy, config: SimConfig):
        self.world, self.config = world, config
        c = config
        longest = max(
            [c.up.max_delay_ticks, c.down.max_delay_ticks]
            + [d for ds in (*c.script.leases.values(), *c.script.reports.values()) for d in ds]
        )
        if longest > RING - 2:
            raise ValueError(f"a delay of {longest} ticks: at most {RING - 2} are simulated")
        self.period = c.tick_ms / 1000.0
        # every tick instant is the float its lease text rounds to (valid_until is one of them)
        self.times = [round(c.start + k * self.period, 3) for k in range(c.ticks + RING)]
        self._times = np.array(self.times)
        seeds = np.random.SeedSequence(c.seed).spawn(4)
        place, self.rng_dest, self.rng_link, self.rng_stall = (np.random.default_rng(s) for s in seeds)
        n = c.uavs
        self.engine = Engine(world, policy, tick_ms=c.tick_ms)
        self.ids = [f"u{i}" for i in range(n)]
        self.index = {u: i for i, u in enumerate(self.ids)}
        start = world.cell_centre(world.sample_cells(place, n, destinations=False)).tolist()
        t0 = self.times[0]
        self.clients: list = [
            Rogue(start[i], t0, c.max_speed)
            if i < c.rogues
            else LeaseFollower(start[i], t0, c.max_speed, self.period)
            for i in range(n)
        ]
        self.compliant = [i >= c.rogues for i in range(n)]
        self.dest = world.cell_centre(world.sample_cells(self.rng_dest, n)).tolist()
        for i, uav in enumerate(self.ids):
            self.engine.register(uav)
            self.engine.ingest(uav, start[i], [0.0, 0.0, 0.0], t0, now=t0, registration=True)
            self.engine.set_destination(uav, self.dest[i])
        self.phase = place.random(n)  # each client reports on its own phase of the period
        self.lat_up = place.uniform(0, c.up.latency_ticks, n)
        self.lat_down = place.uniform(0, c.down.latency_ticks, n)
        self.stall_from, self.stall_until = [-math.inf] * n, [-math.inf] * n
        self.inbox: list[list[SimLease]] = [[] for _ in range(n)]
        self._buckets: dict[int, list[tuple[np.ndarray, ...]]] = {}
        self._leases: list[list[SimLease]] = [[] for _ in range(RING)]
        self._sent: list[list] = [[None] * n for _ in range(RING)]
        self._reports: list[float] = []  # this period's reports, flat: position, lease min, max, compliant
        # the independent picture of the sky: flown valid leases' cells, and clients holding
        self._cover = [0] * world.npad
        self._flying: list[SimLease | None] = [None] * n
        self._flying_box = np.zeros((n, 6), dtype=np.int64)  # lo, hi of each (where _flying is set)
        self._parked = [0] * world.npad  # clients holding in each cell
        self._park: list[int | None] = [None] * n
        self._held_at = np.full((n, 3), np.nan)  # where each holding client is (NaN: it flies)
        self._issued = np.full((n, 6), np.nan)  # the newest lease issued to each: min, max
        self._lapses: list[tuple[float, int, int]] = []  # heap: (valid_until, client, version) flown
        self._p_min = tuple(float(v) for v in world.p_min)
        self._strides = tuple(int(v) for v in world.strides)
        for i in range(c.rogues, n):
            self._park_at(i, start[i])
        self.trace: list[tuple] = []
        self.incidents: list[tuple] = []
        """(time, what, client, cell, the other clients there): the first failures of a check."""
        self.now = self.times[0]
        self.summary = Summary(n, c.ticks, c.seed, c.rogues)
        self._offers = [0] * len(Offer)  # by Offer (a list: hashing an IntEnum is slow)

    # --- the loop -----------------------------------------------------------------------------

    def run(self, progress: Callable[[int, Summary], None] | None = None, every: int = 50) -> Summary:
        wall = time.perf_counter()
        s, e = self.summary, self.engine
        # millions of short-lived objects and no reference cycles: the collector would only walk
        # the ring of messages in flight, again and again
        gc.collect()
        gc.disable()
        try:
            for k in range(self.config.ticks):
                self._tick(k)
                self._between(k)
                if progress is not None and (k + 1) % every == 0:
                    s.wall_s = time.perf_counter() - wall
                    s.offers = Counter(dict(zip(Offer, self._offers, strict=True)))
                    progress(k + 1, s)
        finally:
            gc.enable()
        s.wall_s = time.perf_counter() - wall
        s.offers = Counter(dict(zip(Offer, self._offers, strict=True)))
        s.server_violations, s.conflicts_total = e.violations_total, e.conflicts_total
        s.arrivals = e.arrivals_total
        per_uav = [e.uav_view(e.slot(u), self.times[self.config.ticks])["violations"] for u in self.ids]
        s.compliant_violations = sum(v for v, ok in zip(per_uav, self.compliant, strict=True) if ok)
        s.rogue_violations = s.server_violations - s.compliant_violations
        return s

    def violations(self, i: int) -> int:
        """The server's violation count for client ``i``'s UAV."""
        return self.engine.uav_view(self.engine.slot(self.ids[i]), self.times[0])["violations"]

    def _tick(self, k: int) -> None:
        t = self.now = self.times[k]
        self._lapse(t)
        self._check_sky()
        result = self.engine.step(now=t)
        who = np.array([self.index[u] for u in result.uav_ids], dtype=np.int64)
        before = self._issued.copy()
        leases = self._read(k, result.texts, who)
        self._check_strays(before)
        j, delay = self._copies("lease", self.lat_down[who], who, self.config.script.leases, k)
        self._schedule(t + delay * self.period, Event.LEASE, who[j], k * len(self.ids) + j)
        self._leases[k % RING] = leases
        n = len(self.ids)
        at = t + self.phase * self.period
        self._sent[k % RING] = [None] * n
        everyone = np.arange(n)
        self._schedule(at, Event.REPORT, everyone, k * n + everyone)
        j, delay = self._copies("report", self.lat_up, everyone, self.config.script.reports, k)
        self._schedule(at[j] + delay * self.period, Event.TELEMETRY, j, k * n + j)
        self._stalls(k, t)

    def _copies(self, kind: str, latency: np.ndarray, who: np.ndarray, script: Mapping, k: int):
        """The copies that arrive of one ``kind`` ("lease", "report") of message to/from each of
        ``who``: (index into who, delay in ticks)."""
        link = self.config.down if kind == "lease" else self.config.up
        j, delay = link.draw(self.rng_link, latency)
        self.summary.link[f"{kind} lost"] += len(who) - len(np.unique(j))
        self.summary.link[f"{kind} duplicated"] += len(j) - len(np.unique(j))
        chosen = (
            [(x, script[(c, k)]) for x, c in enumerate(who.tolist()) if (c, k) in script] if script else []
        )
        if chosen:
            keep = ~np.isin(j, [x for x, _ in chosen])
            j = np.concatenate([j[keep], [x for x, ds in chosen for _ in ds]]).astype(np.int64)
            delay = np.concatenate([delay[keep], [d for _, ds in chosen for d in ds]])
        self.summary.link[f"{kind} arrived"] += len(j)
        return j, delay

    def _schedule(self, at: np.ndarray, kind: Event, who: np.ndarray, ref: np.ndarray) -> None:
        bucket = np.searchsorted(self._times, at, side="right") - 1
        for b in np.unique(bucket).tolist():
            m = bucket == b
            self._buckets.setdefault(b, []).append((at[m], np.full(int(m.sum()), int(kind)), who[m], ref[m]))

    def _stalls(self, k: int, t: float) -> None:
        c, n = self.config, len(self.ids)
        u = self.rng_stall.random((3, n))
        free = np.array(self.stall_until) <= t
        start = np.flatnonzero(free & (u[0] < c.stall_rate)).tolist()
        begin = (t + u[1] * self.period).tolist()
        length = (u[2] * c.max_stall_ticks * self.period).tolist()
        chosen = [(i, s, d) for i, s, d in c.script.stalls if k <= s < k + 1]
        stalls = [(i, begin[i], length[i]) for i in start] + [
            (i, self.times[0] + s * self.period, d * self.period) for i, s, d in chosen
        ]
        for i, s, d in stalls:
            self.stall_from[i], self.stall_until[i] = s, s + d
            self._schedule(np.array([s + d]), Event.WAKE, np.array([i]), np.array([0]))
            self.summary.stalls += 1
            if i in c.trace:
                self.trace.append((s, "stall", i, 0, "", s + d))

    def _between(self, k: int) -> None:
        parts = self._buckets.pop(k, [])
        if not parts:
            return
        at, kind, who, ref = (np.concatenate(x) for x in zip(*parts, strict=True))
        order = np.lexsort((kind, at))
        n, ingest, clients = len(self.ids), self.engine.ingest, self.clients
        sf, su, sent, leases = self.stall_from, self.stall_until, self._sent, self._leases
        report, telemetry, lease_msg = int(Event.REPORT), int(Event.TELEMETRY), int(Event.LEASE)
        same, trace = 0, self.config.trace
        events = zip(*(x[order].tolist() for x in (at, kind, who, ref)), strict=True)
        for t, e, i, r in events:
            if e == report:
                if not sf[i] <= t < su[i]:
                    self._report(i, t, r // n)
            elif e == telemetry:
                msg = sent[(r // n) % RING][i]  # (uav, position, velocity, t, lease version)
                if msg is not None:
                    outcome = "accepted"
                    try:
                        ingest(msg[0], msg[1], msg[2], msg[3], t, msg[4])
                    except EngineError as err:
                        self.summary.refused_reports[(self.compliant[i], err.field)] += 1
                        outcome = err.field
                    if i in trace:
                        self.trace.append((t, "telemetry", i, msg[4], outcome, msg[3]))
            elif e == lease_msg:
                lease = leases[(r // n) % RING][r % n]
                if sf[i] <= t < su[i]:
                    self.inbox[i].append(lease)
                elif lease.version == clients[i].version and i not in trace:
                    same += self.compliant[i]
                else:
                    self._offer(i, lease, t)
            else:
                queued, self.inbox[i] = self.inbox[i], []
                for lease in queued:
                    self._offer(i, lease, t)
        self._offers[_SAME] += same
        self._check_reports()

    # --- the clients ----------------------------------------------------------------------------

    def _report(self, i: int, t: float, k: int) -> None:
        f = self.clients[i]
        p, lease, version = f.position(t), f.lease, f.version
        self._sent[k % RING][i] = (self.ids[i], p, f.velocity(t), t, version)
        if i in self.config.trace:
            self.trace.append((t, "report", i, version, "", p))
        if lease is not None:
            self._reports.extend((*p, *lease.min, *lease.max, self.compliant[i]))
        d = self.dest[i]
        if abs(p[0] - d[0]) + abs(p[1] - d[1]) + abs(p[2] - d[2]) < 1e-6:  # there: the next one
            self.summary.client_arrivals += 1
            self.dest[i] = self.world.cell_centre(self.world.sample_cells(self.rng_dest, 1)[0]).tolist()
            self.engine.set_destination(self.ids[i], self.dest[i])

    def _offer(self, i: int, lease: SimLease, t: float) -> None:
        f = self.clients[i]
        flown = f.version
        if lease.version == flown:
            outcome = _SAME
        elif f.offer(lease, t):
            outcome = _ADOPTED
            if self.compliant[i]:
                self.summary.latency.append((t - lease.valid_from) / self.period)
                self._fly(i, lease, t)
        else:
            outcome = _OLDER if lease.version < flown else _REFUSED
        if self.compliant[i]:
            self._offers[outcome] += 1
        if i in self.config.trace:
            self.trace.append((t, "offer", i, lease.version, lease.kind, Offer(outcome)))

    def _check_reports(self) -> None:
        if not self._reports:
            return
        rows = np.array(self._reports, dtype=np.float64).reshape(-1, 10)
        out, ok = ~contains(rows[:, 3:6], rows[:, 6:9], rows[:, 0:3]), rows[:, 9] > 0
        self.summary.reports_outside += int(np.count_nonzero(out & ok))
        self.summary.rogue_reports_outside += int(np.count_nonzero(out & ~ok))
        self._reports = []

    # --- the independent checks -----------------------------------------------------------------

    def _read(self, k: int, texts: list[str], who: np.ndarray) -> list[SimLease]:
        """The tick's lease messages (to clients ``who``) as the clients read them; counts those
        into buildings or out of the world."""
        if not texts:
            return []
        docs = json.loads("[" + ",".join(texts) + "]")
        w, s = self.world, self.summary
        mn, mx = np.array([d["min"] for d in docs]), np.array([d["max"] for d in docs])
        self._issued[who] = np.concatenate([mn, mx], axis=1)
        lo, hi = box_cells(w.p_min, w.cell, mn, mx)
        keys, owner = box_keys(w, lo, hi)
        bad = w.blocked[keys] | w.outside[keys]
        off = np.any(lo < 0, axis=1) | np.any(hi > w.shape, axis=1) | np.any(hi <= lo, axis=1)
        s.bad_leases += len(np.union1d(owner[bad], np.flatnonzero(off)))
        ends = np.cumsum(np.prod(np.maximum(hi - lo, 0), axis=1)).tolist()
        flat, los, his = keys.tolist(), lo.tolist(), hi.tolist()
        leases = [SimLease(d) for d in docs]
        start = 0
        for lease, lo_, hi_, end in zip(leases, los, his, ends, strict=True):
            lease.lo, lease.hi, lease.keys, start = lo_, hi_, flat[start:end], end
        s.leases += len(leases)
        trace, compliant = self.config.trace, self.compliant
        for i, lease in zip(who.tolist(), leases, strict=True):
            if lease.kind != "normal" and compliant[i]:
                s.contingency_leases += lease.kind == "contingency"
                s.conflict_leases += lease.kind == "conflict"
            if i in trace:
                self.trace.append((self.times[k], "issue", i, lease.version, lease.kind, lease.valid_until))
        return leases

    def _key(self, p: Sequence[float]) -> int:
        """The key of the cell that holds point ``p`` (``World.cell_index`` then ``World.key``)."""
        w, (lx, ly, lz), c = self.world, self._p_min, self.world.cell
        s0, s1, s2 = self._strides
        return (
            (math.floor((p[0] - lx) / c) + w.pad) * s0
            + (math.floor((p[1] - ly) / c) + w.pad) * s1
            + (math.floor((p[2] - lz) / c) + w.pad) * s2
        )

    def _park_at(self, i: int, p: Sequence[float]) -> None:
        """Client ``i`` holds at ``p`` with no valid lease: nobody else's lease may contain it."""
        key = self._key(p)
        if self._cover[key] > 0 or self._parked[key] > 0:
            self.summary.intrusions += 1
            self._incident("holds in another's cell", i, key)
        self._parked[key] += 1
        self._park[i] = key
        self._held_at[i] = p

    def _fly(self, i: int, lease: SimLease, t: float) -> None:
        """Client ``i`` adopted ``lease`` at ``t``: no other flown valid lease, nor a client
        holding, may share a cell with it."""
        cover, old = self._cover, self._flying[i]
        if old is not None:
            for key in old.keys:
                cover[key] -= 1
        if self._park[i] is not None:
            self._parked[self._park[i]] -= 1
            self._park[i] = None
            self._held_at[i] = np.nan
        if lease.valid_until <= t:  # adopted at its last instant: it holds at once
            self._flying[i] = None
            self._park_at(i, self.clients[i].position(t))
            return
        for key in lease.keys:
            cover[key] += 1
            if cover[key] > 1:
                self.summary.overlaps_adoption += 1
                self._incident("adopted a lease that overlaps another's", i, key, t)
            if self._parked[key] > 0:
                self.summary.intrusions += 1
                self._incident("adopted a lease around a holding client", i, key, t)
        self._flying[i] = lease
        self._flying_box[i] = (*lease.lo, *lease.hi)
        heapq.heappush(self._lapses, (lease.valid_until, i, lease.version))

    def _incident(self, what: str, i: int, key: int, t: float | None = None) -> None:
        """Remember the first few failures, with who is involved (for a report or a test)."""
        if len(self.incidents) < 20:
            who = [j for j, lease in enumerate(self._flying) if lease is not None and key in lease.keys]
            who += [j for j, k in enumerate(self._park) if k == key]
            cell = self.world.key_to_index(np.array(key)).tolist()
            self.incidents.append((self.now if t is None else t, what, i, cell, sorted(set(who) - {i})))

    def _lapse(self, t: float) -> None:
        """Leases that lapse at ``t``: their clients hold where those left them."""
        lapses = self._lapses
        while lapses and lapses[0][0] <= t:
            _, i, version = heapq.heappop(lapses)
            lease = self._flying[i]
            if lease is not None and lease.version == version:
                for key in lease.keys:
                    self._cover[key] -= 1
                self._flying[i] = None
                self._park_at(i, self.clients[i].position(t))

    def _check_sky(self) -> None:
        """At a tick, from scratch and vectorised: cells in two flown valid leases, and holding
        clients in a cell of another's (or of another holding client)."""
        flying = np.array([lease is not None for lease in self._flying])
        box = self._flying_box[flying]
        keys, _ = box_keys(self.world, box[:, :3], box[:, 3:])
        self.summary.overlaps_tick += cells_covered_twice(keys)
        at = self._held_at[~np.isnan(self._held_at[:, 0])]
        held = self.world.key(self.world.cell_index(at))
        twice = len(held) - len(np.unique(held))
        self.summary.intrusions_tick += int(np.count_nonzero(np.isin(held, keys))) + twice

    def _check_strays(self, before: np.ndarray) -> None:
        """At a tick, the others were kept out of the cells of each UAV's lease of the tick before
        (``before``: min, max) and of the cell it is planned from (in its new lease): a client
        holding (no valid lease) outside both was in cells the tick could hand to anyone."""
        p, new = self._held_at, self._issued
        holding = np.flatnonzero(~np.isnan(p[:, 0]) & ~np.isnan(before[:, 0]))
        p, old, new = p[holding], before[holding], new[holding]
        out = holding[~contains(old[:, :3], old[:, 3:], p) & ~contains(new[:, :3], new[:, 3:], p)]
        self.summary.strays += len(out)
        for i in out[: max(0, 20 - len(self.incidents))].tolist():
            self._incident("holds outside its leases of this tick and the one before", i, self._park[i])


def main(
    config: SimConfig, map_path, model_path, echo: Callable[[str], None] = print, every: int = 50
) -> Summary:
    """``pharos sim protocol``: run, print progress and the summary; returns it."""
    from airspace.osm import load_map
    from airspace.policy import load_policy

    sim = ProtocolSim(load_map(map_path), load_policy(model_path), config)

    def progress(k: int, s: Summary) -> None:
        echo(
            f"tick {k}/{config.ticks}: {k / max(s.wall_s, 1e-9):.1f} ticks/s, "
            f"adoptions {s.offers[Offer.ADOPTED]}, "
            f"overlaps {s.overlaps}, strays {s.strays}, reports outside {s.reports_outside}, "
            f"server violations {sim.engine.violations_total}, arrivals {sim.engine.arrivals_total}"
        )

    summary = sim.run(progress, every)
    for line in summary.lines():
        echo(line)
    failed = summary.failures()
    echo("protocol held: every check is 0" if not failed else "PROTOCOL FAILED: " + "; ".join(failed))
    return summary
