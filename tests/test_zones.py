"""Zones: the boundary rule against a slow reference, and several owners ticking one airspace in
a deterministic simulation (simulated time, simulated links between the owners): UAVs cross
boundaries and corners where four zones meet without a gap in their leases, and no two leases
valid at the same time ever overlap, also when snapshots between owners are lost."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from airspace.leases import Frontier, Tiling, ZoneSnapshot
from airspace.leases.check import shared_cells
from airspace.leases.zones import PUBLISH_REACH
from airspace.osm import load_map
from airspace.policy import load_policy
from airspace.world import World
from service.engine import Engine
from service.settings import DEFAULT_MAP, DEFAULT_MODEL

WORLD = load_map(DEFAULT_MAP)
POLICY = load_policy(DEFAULT_MODEL)
DT = 0.1
SMALL = World([0, 0, 0], [16, 12, 4], 1.0, buildings=[[[6, 5, 0], [8, 7, 3]]])


# --- the rule against a slow reference --------------------------------------------------------


def contested_slow(f: Frontier, lo: np.ndarray, hi: np.ndarray, zone: np.ndarray, unknown=()) -> set[int]:
    """The rule in words, cell by cell: for each cell a UAV of one zone could enter from
    another's, the zones whose leases touch it (come within one cell, diagonals included); the
    cell's own zone if it is among them or none is, else the smallest; blocked if that is not an
    owned zone, or if the cell lies in or next to a zone whose snapshot is missing."""
    w, t = f.tiling.world, f.tiling
    owned = f.owned
    out = set()
    for i, j in itertools.product(range(int(w.shape[0])), range(int(w.shape[1]))):
        mine = t.column_zone[i, j] in owned
        nb = [(i + a, j + b) for a, b in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        nb = [(a, b) for a, b in nb if 0 <= a < w.shape[0] and 0 <= b < w.shape[1]]
        if all((t.column_zone[a, b] in owned) == mine for a, b in nb):
            continue  # not in the ring: no UAV of the other side can enter it in one step
        for k in range(int(w.shape[2])):
            c = np.array([i, j, k])
            touching = {
                int(z)
                for a, b, z in zip(lo, hi, zone, strict=True)
                if np.all(c >= a - 1) and np.all(c < b + 1)
            }
            own_zone = int(t.column_zone[i, j])
            perm = own_zone if own_zone in touching or not touching else min(touching)
            near_unknown = any(t.column_zone[a, b] in unknown for a, b in [(i, j), *nb])
            if perm not in owned or near_unknown:
                out.add(int(w.key(c)))
    return out


@pytest.mark.parametrize("seed", range(8))
def test_contested_cells_follow_the_rule(seed):
    rng = np.random.default_rng(seed)
    tiling = Tiling(SMALL, 4.0)  # 4 × 3 zones
    owned = set(rng.choice(tiling.count, int(rng.integers(1, 5)), replace=False).tolist())
    f = Frontier(tiling, owned)
    n = int(rng.integers(0, 25))
    lo = rng.integers([0, 0, 0], SMALL.shape, (n, 3))
    step = np.zeros((n, 3), np.int64)
    step[np.arange(n), rng.integers(0, 3, n)] = rng.integers(0, 2, n)
    hi = np.minimum(lo + 1 + step, SMALL.shape)
    big = rng.random(n) < 0.15  # a few contingency volumes
    hi[big] = np.minimum(lo[big] + rng.integers(1, 5, (int(big.sum()), 3)), SMALL.shape)
    zone = tiling.zone_of_cells(hi - 1)
    unknown = [z for z in f.neighbours if rng.random() < 0.2]
    got = set(f.contested(lo, hi, zone, unknown).tolist())
    assert got == contested_slow(f, lo, hi, zone, unknown)


@pytest.mark.parametrize("seed", range(8))
def test_the_leases_a_snapshot_carries(seed):
    """Boxes meeting a column within PUBLISH_REACH of another zone, or another zone's: against
    a box-by-box look at the columns, which come from the definition column by column (an owner
    of few zones works out its masks on a window of the map: the look covers all of it)."""
    rng = np.random.default_rng(seed)
    tiling = Tiling(SMALL, 4.0)
    f = Frontier(tiling, rng.choice(tiling.count, int(rng.integers(1, 6)), replace=False).tolist())
    lo = rng.integers(-2, [17, 13, 4], (60, 3))
    hi = lo + rng.integers(0, 4, (60, 3))
    own, r = f.owned_mask[tiling.column_zone], PUBLISH_REACH
    near = np.array([[not own[i, j] or not own[max(i - r, 0) : i + r + 1, max(j - r, 0) : j + r + 1].all()
                      for j in range(own.shape[1])] for i in range(own.shape[0])])  # fmt: skip
    assert (near == (f.publish_columns | ~own)).all()
    slow = [
        bool(near[max(a[0], 0) : max(min(b[0], 16), 0), max(a[1], 0) : max(min(b[1], 12), 0)].any())
        for a, b in zip(lo, hi, strict=True)
    ]
    assert f.published(lo, hi).tolist() == slow


def test_one_cell_has_one_permission_whoever_asks():
    """Partition the zones among owners any way: for every cell, given one set of published
    leases, at most one owner may take it."""
    rng = np.random.default_rng(3)
    tiling = Tiling(SMALL, 4.0)
    for trial in range(20):
        owner = rng.integers(0, 3, tiling.count)
        owner[:3] = [0, 1, 2]
        frontiers = [Frontier(tiling, np.flatnonzero(owner == o).tolist()) for o in range(3)]
        n = 30
        lo = rng.integers([0, 0, 0], SMALL.shape, (n, 3))
        hi = np.minimum(lo + 1, SMALL.shape)
        zone = tiling.zone_of_cells(lo)
        may = np.zeros(SMALL.npad, np.int64)
        for f in frontiers:
            blocked = np.zeros(SMALL.npad, bool)
            blocked[f.contested(lo, hi, zone)] = True
            free = np.zeros(SMALL.npad, bool)
            free[f.ring_keys] = True
            may += free & ~blocked
        assert may.max() <= 1, trial


def test_a_zone_must_be_whole_cells_and_not_too_small():
    with pytest.raises(ValueError, match="whole number of cells"):
        Tiling(SMALL, 4.5)
    with pytest.raises(ValueError, match="at least 4"):
        Tiling(SMALL, 2.0)
    t = Tiling(SMALL, 4.0)
    assert (t.nx, t.ny) == (4, 3) and t.name(t.index("2.1")) == "2.1"
    with pytest.raises(ValueError, match="outside the tiling"):
        t.index("9.9")


# --- several owners, one airspace ---------------------------------------------------------------


class Airspace:
    """Owners (engines) of a tiling's zones, a fleet that keeps to its leases, and the links
    between the owners: each tick every owner reads its neighbours' snapshots of the tick before
    (unless the link ``drops`` one), the UAVs report to whoever holds them, every owner ticks."""

    def __init__(self, world: World, owners: list[list[int]] | None, tiling: Tiling | None, seed: int = 0):
        self.world, self.tiling = world, tiling
        self.engines = []
        for zones in owners or [None]:
            e = Engine(world, POLICY)
            if zones is not None:
                e.join_zones(Frontier(tiling, zones))
            self.engines.append(e)
        self.now = 1_000.0
        self.rng = np.random.default_rng(seed)
        self.pos: dict[str, list[float]] = {}
        self.flying: dict[str, int] = {}  # version of the lease each UAV flies
        self.leases: dict[str, list[dict]] = {}  # each UAV's leases, newest last
        self.snapshots: list[ZoneSnapshot] = []
        self.overlaps: list = []
        self.gaps: dict[str, int] = {}
        self.arrivals = 0
        self.moves = 0

    def owner_of(self, cell) -> Engine:
        if self.tiling is None:
            return self.engines[0]
        z = int(self.tiling.zone_of_cells(np.asarray(cell)))
        return next(e for e in self.engines if z in e.zones.frontier.owned)

    def holder(self, uav: str) -> Engine | None:
        return next((e for e in self.engines if uav in e.slot_of), None)

    def add(self, uav: str, start, dest) -> None:
        e = self.owner_of(start)
        e.register(uav)
        e.set_destination(uav, self.world.cell_centre(dest).tolist())
        self.pos[uav] = self.world.cell_centre(start).tolist()
        self.leases[uav] = []

    def tick(self, drops=lambda owner, snapshot: False, new_destination=None, quiet=()) -> None:
        """One tick; UAVs in ``quiet`` send nothing and stay where they are (they go stale)."""
        for k, e in enumerate(self.engines):
            if e.zones is None:
                continue
            for s in self.snapshots:
                if s.zone in e.zones.frontier.neighbours and not drops(k, s):
                    e.receive(s)
        for uav, p in self.pos.items():
            e = self.holder(uav)
            if e is not None and uav not in quiet:
                e.ingest(uav, p, [0.0, 0.0, 0.0], self.now, now=self.now, lease_version=self.flying.get(uav))
        got: dict[str, dict] = {}
        self.snapshots = []
        for e in self.engines:
            r = e.step(self.now)
            self.snapshots += r.snapshots
            for uav, text in zip(r.uav_ids, r.texts, strict=True):
                assert uav not in got, f"two owners issued {uav} a lease in one tick"
                got[uav] = json.loads(text)
        for uav, lease in got.items():
            self.leases[uav].append(lease)
            self.flying[uav] = lease["version"]
            self.moves += lease["action"] != "hover"
            if uav not in quiet:
                self.pos[uav] = lease["target"]  # the fleet's contract: at its target by the step's end
        for uav in self.pos:
            if uav not in got and self.leases[uav]:
                self.gaps[uav] = self.gaps.get(uav, 0) + 1
        self._check()
        if new_destination is not None:
            for uav in got:
                e = self.holder(uav)
                if e is not None and e.uav_view(e.slot_of[uav], self.now)["state"] == "arrived":
                    self.arrivals += 1
                    e.set_destination(uav, new_destination(uav))
        self.now = round(self.now + DT, 3)

    def _check(self) -> None:
        """Slow reference: any two leases of different UAVs valid now share no cell."""
        recent = {uav: leases[-2:] for uav, leases in self.leases.items()}
        self.overlaps += [(self.now, a, b, c) for c, a, b in shared_cells(self.world, recent, self.now)]


def _fleet(world: World, rng, n: int, z=(18, 30)):
    c = world.cell_centre(world.key_to_index(world.destination_keys))
    pool = world.destination_keys[(c[:, 2] > z[0]) & (c[:, 2] < z[1])]
    picks = world.key_to_index(rng.choice(pool, 2 * n, replace=False))
    return picks[:n], picks[n:]


def checkerboard(tiling: Tiling) -> list[list[int]]:
    """Four owners, so that the four zones at every inner corner have four different owners."""
    owners: list[list[int]] = [[], [], [], []]
    for z in range(tiling.count):
        i, j = divmod(z, tiling.ny)
        owners[2 * (i % 2) + (j % 2)].append(z)
    return owners


def test_a_lone_uav_crosses_a_corner_of_four_zones_without_a_hover_step():
    tiling = Tiling(WORLD, 40.0)  # 4 × 4 zones on the block
    a = Airspace(WORLD, checkerboard(tiling), tiling)
    corner = WORLD.p_min[:2] + 40.0  # where zones 0.0, 0.1, 1.0 and 1.1 meet
    z = 31.5
    start = WORLD.cell_index(np.array([corner[0] - 6.5, corner[1] - 6.5, z]))
    dest = WORLD.cell_index(np.array([corner[0] + 6.5, corner[1] + 6.5, z]))
    assert not WORLD.blocked[WORLD.key(start)] and not WORLD.blocked[WORLD.key(dest)]
    a.add("u", start, dest)
    for _ in range(40):
        a.tick()
    actions = [lease["action"] for lease in a.leases["u"]]
    arrived_at = next(
        i for i, p in enumerate(a.leases["u"]) if np.allclose(p["target"], WORLD.cell_centre(dest))
    )
    assert "hover" not in actions[1 : arrived_at + 1], actions  # (its first lease holds it: no report yet)
    owners_seen = {id(e) for e in a.engines if e.zones.adoptions_total}
    assert len(owners_seen) >= 2 and not a.gaps and not a.overlaps


def test_a_third_zone_keeps_clear_of_a_uav_crossing_at_a_corner():
    """u crosses from zone 0.0 into 1.0 along the row next to 0.1 while w flies from 0.1 down into
    0.0 along the column next to 1.0: 0.1's owner must hold the box of u's crossing lease (it is
    published by the zone u left)."""
    tiling = Tiling(WORLD, 40.0)
    s, z = 40, 31
    for du, dw in itertools.product(range(1, 6), range(1, 6)):
        a = Airspace(WORLD, checkerboard(tiling), tiling)
        a.add("u", np.array([s - du, s - 1, z]), np.array([s + 8, s - 1, z]))
        a.add("w", np.array([s - 1, s - 1 + dw, z]), np.array([s - 1, s - 10, z]))
        for _ in range(25):
            a.tick()
        assert not a.overlaps, (du, dw, a.overlaps[:3])


@pytest.mark.parametrize("quiet_at", [3, 4, 5, 6])
def test_a_stale_uav_on_an_edge_grows_its_volume_in_its_own_zone_only(quiet_at):
    """w hovers just across the edge of zone 1.0 (x = 41) and goes silent while u flies in from
    zone 0.0 towards it: w's contingency volume may not grow into 0.0, which u's owner decides."""
    tiling = Tiling(WORLD, 40.0)
    a = Airspace(WORLD, checkerboard(tiling), tiling)
    a.add("u", np.array([31 - quiet_at + 3, 20, 31]), np.array([46, 20, 31]))
    a.add("w", np.array([41, 20, 31]), np.array([40, 20, 31]))
    for t in range(30):
        a.tick(quiet={"w"} if t >= quiet_at else ())
    assert any(lease["kind"] == "contingency" for lease in a.leases["w"])
    assert not a.overlaps, a.overlaps[:3]


@pytest.mark.parametrize("drop", [0.0, 0.2], ids=["every snapshot", "a fifth lost"])
def test_many_owners_fly_one_airspace_with_no_overlap_and_no_gap(drop):
    """100 UAVs crisscross the block (4 × 4 zones of 40 m, four owners in a checkerboard, so
    every inner corner joins four owners), each given a new destination on arrival, for 200
    ticks. No two leases valid at one time overlap; with every snapshot delivered no UAV misses a
    lease; a fifth of them lost, UAVs wait at boundaries instead. Against one engine ticking the
    whole map with the same fleet: the arrivals, and the handoffs counted."""
    rng = np.random.default_rng(11)
    starts, dests = _fleet(WORLD, rng, 100)
    spare = list(map(tuple, _fleet(WORLD, np.random.default_rng(12), 400)[1].tolist()))
    tiling = Tiling(WORLD, 40.0)

    def run(owners, tiling):
        a = Airspace(WORLD, owners, tiling)
        for i, (s, d) in enumerate(zip(starts, dests, strict=True)):
            a.add(f"u{i}", s, d)
        queue = list(spare)
        lossy = np.random.default_rng(5)
        for _ in range(200):
            a.tick(
                drops=lambda k, s: drop > 0 and lossy.random() < drop,
                new_destination=lambda uav: WORLD.cell_centre(np.array(queue.pop())).tolist(),
            )
        return a

    zoned = run(checkerboard(tiling), tiling)
    assert not zoned.overlaps, zoned.overlaps[:5]
    handoffs = sum(e.zones.handoffs_total for e in zoned.engines)
    adoptions = sum(e.zones.adoptions_total for e in zoned.engines)
    assert handoffs >= 100 and adoptions >= handoffs - 100  # (some are still on their way)
    assert all(e.conflicts_total == 0 and e.violations_total == 0 for e in zoned.engines)
    if drop == 0.0:
        assert not zoned.gaps, zoned.gaps
        one = run(None, None)
        assert not one.overlaps
        print(f"arrivals: {zoned.arrivals} with four owners, {one.arrivals} with one; {handoffs} handoffs")
        assert zoned.arrivals >= 0.9 * one.arrivals
    else:
        print(
            f"arrivals: {zoned.arrivals}; {handoffs} handoffs; "
            f"ticks without a lease: {sum(zoned.gaps.values())}"
        )
        assert zoned.arrivals >= 50
