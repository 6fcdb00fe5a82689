"""Owners of zones failing: one killed, one paused past its TTL and woken up. A deterministic
simulation (simulated time: the zone store's clock is the simulation's) of ``ZoneOwner``s on one
``MemoryZones``, flying a fleet that keeps to its leases. Another owner ticks a dead owner's
zones within 10 ticks; a woken owner's commits are refused, it sends nothing for the zones it
lost and steps down; no two leases valid at one time overlap; no UAV is lost; every zone's lease
log is written once per tick, never twice."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_zones import checkerboard

from airspace.leases import Tiling
from airspace.leases.check import shared_cells
from airspace.osm import load_map
from airspace.policy import load_policy
from service.settings import DEFAULT_MAP, DEFAULT_MODEL
from service.store.base import StoreError
from service.store.zones import MemoryZones
from service.zone_owner import ZoneOwner

WORLD = load_map(DEFAULT_MAP)
POLICY = load_policy(DEFAULT_MODEL)
TILING = Tiling(WORLD, 40.0)  # 4 × 4 zones on the block
DT = 0.1
TTL_MS = 500


class Cluster:
    """Four owners on one store, a fleet of ``n`` UAVs that report to whoever holds them and fly
    to the target of the newest lease they were sent; ``down`` owners do not tick."""

    def __init__(self, n: int, seed: int = 1, ttl_ms: int = TTL_MS):
        self.now, self.tick = 1_000.0, 0
        self.store = MemoryZones(clock=lambda: self.now)
        shares = checkerboard(TILING)
        self.owners = [
            ZoneOwner(
                f"i{k}",
                WORLD,
                POLICY,
                TILING,
                self.store,
                ttl_ms=ttl_ms,
                share=len(shares[k]),
                prefer=shares[k],
                clock=lambda: self.now,
            )  # fmt: skip
            for k in range(4)
        ]
        self.down: set[int] = set()
        rng = np.random.default_rng(seed)
        c = WORLD.cell_centre(WORLD.key_to_index(WORLD.destination_keys))
        pool = WORLD.destination_keys[(c[:, 2] > 18) & (c[:, 2] < 30)]
        picks = WORLD.key_to_index(rng.choice(pool, 4 * n, replace=False))
        self.spare = [WORLD.cell_centre(p).tolist() for p in picks[2 * n :]]
        self.pos, self.flying, self.leases = {}, {}, {}
        self.overlaps, self.missed = [], {}
        self.log_ticks: dict[str, list[int]] = {}
        for i in range(n):  # registered through the inbox of the zone each starts in
            uav, start = f"u{i}", WORLD.cell_centre(picks[i]).tolist()
            self.post(start, {"type": "register", "id": uav, "position": start,
                              "destination": WORLD.cell_centre(picks[n + i]).tolist()})  # fmt: skip
            self.pos[uav], self.leases[uav] = start, []

    def post(self, position, message: dict) -> None:
        """As any instance does with what it receives for a UAV: into the inbox of the zone of
        the UAV's position."""
        zone = TILING.zone_of_cells(WORLD.cell_index(np.asarray(position)))
        self.store.post(TILING.name(int(zone)), [json.dumps(message)])

    def holder(self, uav):
        return next(
            (o.engine for k, o in enumerate(self.owners) if k not in self.down and uav in o.engine.slot_of),
            None,
        )

    @staticmethod
    def held_once(uav: str, owners) -> bool:
        """One owner holds ``uav``; or none does yet and one hands it over (its outbox keeps the
        UAV's box until the receiver's confirmation arrives, a tick or two after it took it)."""
        holding = sum(uav in o.engine.slot_of for o in owners)
        sending = sum(o.engine.zones is not None and uav in o.engine.zones.outbox for o in owners)
        return holding == 1 or (holding == 0 and sending >= 1)

    def step(self) -> dict[int, object]:
        self.tick += 1
        for uav, p in self.pos.items():
            if self.leases[uav]:  # (from its first lease on: it reports the lease it flies)
                self.post(p, {"type": "telemetry", "id": uav, "position": p, "velocity": [0.0, 0.0, 0.0],
                              "t": self.now, "lease_version": self.flying[uav]})  # fmt: skip
        outs, got = {}, {}
        for k, o in enumerate(self.owners):
            if k in self.down:
                continue
            outs[k] = out = o.tick(self.now, self.tick)
            for uav, text in out.sent:
                assert uav not in got, f"two owners sent {uav} a lease in tick {self.tick}"
                got[uav] = json.loads(text)
        for uav, lease in got.items():
            self.leases[uav] = [*self.leases[uav][-1:], lease]
            self.flying[uav] = lease["version"]
            self.pos[uav] = lease["target"]
        for uav in self.pos:
            if uav not in got and self.leases[uav]:
                self.missed[uav] = self.missed.get(uav, 0) + 1
        self._check()
        for uav in got:
            e = self.holder(uav)
            if e is not None and e.uav_view(e.slot_of[uav], self.now)["state"] == "arrived":
                self.post(self.pos[uav], {"type": "destination", "id": uav, "position": self.spare.pop()})
        self.now = round(self.now + DT, 3)
        return outs

    def _check(self) -> None:
        self.overlaps += [(self.tick, a, b) for _, a, b in shared_cells(WORLD, self.leases, self.now)]

    def zone_logs_once_per_tick(self) -> None:
        """Every zone's lease log holds each tick once, from its first to its last, with no gap:
        a takeover logs the ticks nobody ticked the zone as empty entries."""
        for z in range(TILING.count):
            log = self.store.zone_log(TILING.name(z), count=10_000)
            ticks = [t for t, _ in log]
            assert ticks == list(range(ticks[0], ticks[-1] + 1)), (TILING.name(z), ticks)
            assert ticks[-1] == self.tick


def test_a_killed_owners_zones_are_ticked_again_within_10_ticks():
    c = Cluster(80)
    for _ in range(60):
        c.step()
    victim = 3
    zones = sorted(c.owners[victim].tokens)
    inside = [u for u in c.pos if u in c.owners[victim].engine.slot_of]
    c.down.add(victim)  # kill -9: it never ticks again
    killed_at = c.tick
    for o in c.owners[:victim]:
        o.share = TILING.count  # the survivors may take what nobody holds
    back = {}
    for _ in range(60):
        outs = c.step()
        for out in outs.values():
            for z in out.taken:
                back.setdefault(z, c.tick)
    assert set(back) == set(zones), (back, zones)
    took = max(back.values()) - killed_at
    print(f"takeover after {took} ticks; {len(inside)} UAVs inside; missed leases: {sum(c.missed.values())}")
    assert took <= 10
    assert not c.overlaps, c.overlaps[:5]
    # no UAV lost: each got a lease in the last tick, and one owner holds it
    for uav in c.pos:
        assert c.leases[uav][-1]["tick"] == c.tick, (uav, c.leases[uav][-1]["tick"], c.tick)
        assert c.held_once(uav, c.owners[:victim]), uav
    # those inside missed the leases of the takeover only
    assert max(c.missed.get(u, 0) for u in inside) <= took + 2
    c.zone_logs_once_per_tick()


def test_a_paused_owner_that_wakes_up_is_refused_and_steps_down():
    c = Cluster(80, seed=2)
    for _ in range(40):
        c.step()
    victim = 1
    zones = sorted(c.owners[victim].tokens)
    c.down.add(victim)  # SIGSTOP, right after a commit
    for o in c.owners:
        o.share = TILING.count
    for _ in range(20):  # 2 s: four times its TTL
        c.step()
    taken_by = {z: k for k, o in enumerate(c.owners) if k != victim for z in o.tokens if z in zones}
    assert set(taken_by) == set(zones)
    c.down.discard(victim)  # SIGCONT: it ticks on as if it still held them
    o = c.owners[victim]
    outs = c.step()
    out = outs[victim]
    assert set(out.lost) == set(zones) and not out.sent, (out.lost, len(out.sent))
    assert not o.tokens and o.engine.zones is None and not o.engine.slot_of
    for _ in range(30):
        c.step()
    assert not c.overlaps, c.overlaps[:5]
    for uav in c.pos:  # (a lease in the last tick: not left in an outbox for good)
        assert c.held_once(uav, c.owners) and c.leases[uav][-1]["tick"] == c.tick, uav
    c.zone_logs_once_per_tick()


def test_every_owner_stalled_past_its_ttl_at_once_loses_no_uav():
    """All lose their zones together (a machine that stalls) and take them back: UAVs that had
    moved between two zones of one owner come back too (their state went with them)."""
    c = Cluster(40, seed=3)
    for o in c.owners:
        o.share = TILING.count
    for _ in range(20):
        c.step()
    c.down = {0, 1, 2, 3}
    for _ in range(8):  # 0.8 s
        c.step()
    c.down = set()
    for _ in range(30):
        c.step()
    assert not c.overlaps
    for uav in c.pos:
        assert c.leases[uav][-1]["tick"] == c.tick, uav
        assert c.held_once(uav, c.owners), uav


@pytest.mark.parametrize("ttl_ms", [300, 500, 1000])
def test_the_takeover_time_follows_the_ttl(ttl_ms):
    """A zone is taken once the TTL since its owner's last commit has run out, never before."""
    c = Cluster(10, ttl_ms=ttl_ms)
    for _ in range(5):
        c.step()
    c.down.add(0)
    killed_at = c.tick  # (it committed in this tick)
    for o in c.owners[1:]:
        o.share = TILING.count
    first = None
    for _ in range(ttl_ms // 100 + 5):
        outs = c.step()
        if first is None and any(out.taken for out in outs.values()):
            first = c.tick
    assert first is not None and ttl_ms // 100 <= first - killed_at <= ttl_ms // 100 + 1, (first, killed_at)


def _alone(store: MemoryZones, now: list[float]) -> tuple[ZoneOwner, str]:
    """One owner of every zone on ``store`` (its clock ``now[0]``), and the zone of the one UAV,
    ``u``, registered through its inbox."""
    owner = ZoneOwner("solo", WORLD, POLICY, TILING, store, ttl_ms=TTL_MS, share=TILING.count,
                      clock=lambda: now[0])  # fmt: skip
    start = WORLD.cell_centre(WORLD.key_to_index(WORLD.destination_keys[:1]))[0].tolist()
    zone = TILING.name(int(TILING.zone_of_cells(WORLD.cell_index(np.asarray(start)))))
    store.post(zone, [json.dumps({"type": "register", "id": "u", "position": start})])
    return owner, zone


class FailingZones(MemoryZones):
    """The zone store, on a network that drops the reads of a zone's leases numbered in ``fail``."""

    fail: set[int] = set()
    reads = 0

    def zone_leases(self, zone: str) -> dict[str, str]:
        self.reads += 1
        if self.reads in self.fail:
            raise StoreError(f"reading zone {zone}: connection reset")
        return super().zone_leases(zone)


def test_a_store_failing_halfway_through_a_takeover_leaves_no_zone_half_taken():
    """The store fails while an owner takes zones (after the keys, before their UAVs and inbox
    positions are read): it holds none of them after, ticks on, and takes them all at the next
    tick the store answers (found by a zoned ``pharos serve`` whose tick thread died on it)."""
    now = [1_000.0]
    store = FailingZones(clock=lambda: now[0])
    owner, zone = _alone(store, now)
    store.fail = {3, 5}  # (the third zone's restore fails, then the next tick's second)
    for tick in (1, 2):
        with pytest.raises(StoreError):
            owner.tick(now[0], tick)
        assert not owner.tokens and not owner.inbox_at and not owner.engine.slot_of
        now[0] += DT
    out = owner.tick(now[0], 3)
    assert len(owner.tokens) == TILING.count and set(owner.inbox_at) == set(owner.tokens)
    assert [u for u, _ in out.sent] == ["u"]
    for tick in range(4, 10):
        now[0] += DT
        assert [u for u, _ in owner.tick(now[0], tick).sent] == ["u"]


def test_ticks_an_owner_skipped_are_in_its_zones_lease_logs_as_empty_entries():
    """A tick that ran over its period is followed by the next one due, not the one after it:
    the skipped ticks go into each zone's log as empty (no lease was issued in them), so the log
    holds every tick once (found by the failover benchmark on a loaded machine)."""
    now = [1_000.0]
    store = MemoryZones(clock=lambda: now[0])
    owner, zone = _alone(store, now)
    for tick in (1, 2, 3, 7, 8):  # (4, 5 and 6 skipped)
        owner.tick(now[0], tick)
        now[0] += DT
    log = dict(store.zone_log(zone, count=100))
    assert sorted(log) == list(range(1, 9))
    assert [log[t] for t in (4, 5, 6)] == ["[]"] * 3 and "u" in log[8]
