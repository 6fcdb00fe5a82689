"""The tick engine in-process: leases valid at the same time never overlap, stale UAVs get
contingency volumes others avoid, rule breakers are reported (never hidden)."""

from __future__ import annotations

import json
from unittest import mock

import numpy as np
import pytest

import airspace.observation as obs_mod
from airspace.osm import load_map
from airspace.params import DEFAULT_PARAMS
from airspace.policy import load_policy
from service.engine import Engine, EngineError
from service.settings import DEFAULT_MAP, DEFAULT_MODEL

WORLD = load_map(DEFAULT_MAP)
POLICY = load_policy(DEFAULT_MODEL)
DT = 0.1


def engine(**kw) -> Engine:
    return Engine(WORLD, POLICY, **kw)


def free_cells(rng: np.random.Generator, n: int) -> np.ndarray:
    return WORLD.sample_cells(rng, n, destinations=False)


def centre(cell) -> list[float]:
    return WORLD.cell_centre(np.asarray(cell)).tolist()


def leases(e: Engine, now: float) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Every lease valid at ``now``: (uav, min, max) in metres."""
    out = []
    for uav, s in e.slot_of.items():
        d = e.lease_dict(s)
        if d is not None and d["valid_until"] > now:
            out.append((uav, np.array(d["min"]), np.array(d["max"])))
    return out


def overlapping(ls) -> list[tuple[str, str]]:
    """Slow reference: pairs of cuboids with a common interior (pairwise, no grids)."""
    bad = []
    for i in range(len(ls)):
        for j in range(i + 1, len(ls)):
            (a, alo, ahi), (b, blo, bhi) = ls[i], ls[j]
            if np.all(np.minimum(ahi, bhi) - np.maximum(alo, blo) > 1e-9):
                bad.append((a, b))
    return bad


def in_lease(d: dict, p) -> bool:
    """Whether point ``p`` lies in the lease ``d`` (faces included)."""
    return all(d["min"][i] <= p[i] <= d["max"][i] for i in range(3))


def fly(e: Engine, positions: dict[str, list[float]], now: float, follow: set[str]) -> None:
    """UAVs in ``follow`` end each step at the lease's far cell (the fleet's contract)."""
    for uav in follow:
        d = e.lease_dict(e.slot_of[uav])
        if d is not None:
            positions[uav] = d["target"]
        e.ingest(uav, positions[uav], [0.0, 0.0, 0.0], now, now=now)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_valid_leases_never_overlap_with_lagging_and_stale_uavs(seed):
    rng = np.random.default_rng(seed)
    e = engine(tick_ms=100, lease_ticks=2, stale_ticks=3)
    n = 60
    cells = free_cells(rng, n)
    dests = WORLD.sample_cells(rng, n)
    positions = {}
    for i in range(n):
        uav = f"u{i}"
        e.register(uav)
        e.set_destination(uav, centre(dests[i]))
        positions[uav] = centre(cells[i])
    now = 1000.0
    ids = list(positions)
    silent: set[str] = set()
    for t in range(120):
        # a few UAVs lag (report their old cell) or fall silent for a while
        follow = {u for u in ids if u not in silent and rng.random() > 0.1}
        if t % 30 == 10:
            silent = set(rng.choice(ids, 5, replace=False).tolist())
        if t % 30 == 25:
            silent = set()
        fly(e, positions, now, follow - silent)
        res = e.step(now)
        assert res.overlaps == 0
        if t % 30 == 20:
            assert e.counts_by_state()["stale"] == 5
        # leases of this tick and those of the previous tick still valid now: all disjoint
        assert overlapping(leases(e, now + 1e-6)) == []
        for uav, lo, hi in leases(e, now):
            cells_ = WORLD.cell_index(np.array([lo + 0.5, hi - 0.5]))
            k = WORLD.key(np.stack(np.meshgrid(*[np.arange(cells_[0][a], cells_[1][a] + 1) for a in range(3)],
                                               indexing="ij"), -1).reshape(-1, 3))  # fmt: skip
            assert not WORLD.blocked[k].any(), f"{uav}'s lease meets a building"
            assert not WORLD.outside[k].any(), f"{uav}'s lease leaves the world"
        now += DT
    states = e.counts_by_state()
    assert e.conflicts_total == 0 and e.violations_total == 0
    assert states["stale"] == 0  # silent UAVs resumed
    assert e.arrivals_total > 0


def test_preparing_between_ticks_changes_no_lease():
    """``prepare`` (the service's head start on the next tick's neighbour search) is only a
    head start: with UAVs that lag, fall silent, come and go, every lease is the one a tick
    without it gives, and the search it saves is real."""
    rng = np.random.default_rng(11)
    n = 150
    cells, dests = free_cells(rng, n), WORLD.sample_cells(rng, n)
    plain, prepared = engine(tick_ms=100), engine(tick_ms=100)
    positions = {f"u{i}": centre(cells[i]) for i in range(n)}
    for e in (plain, prepared):
        for i, uav in enumerate(positions):
            e.register(uav)
            e.set_destination(uav, centre(dests[i]))
    ids, now, texts = list(positions), 1000.0, {}
    real = obs_mod._knn_tree
    searched = {"plain": 0, "prepared": 0}

    def checked_observe(*args, rho, **kw):  # every ρ the policy reads is a fresh search's
        with mock.patch.object(obs_mod, "_knn_tree", side_effect=real):
            fresh = obs_mod.neighbour_repulsion(args[2], POLICY.fleet_size - 1, DEFAULT_PARAMS.distance_floor)
        asked = np.any(rho != 0, axis=-1)
        np.testing.assert_allclose(rho[asked], fresh[asked], rtol=1e-12, atol=1e-15)
        return obs_mod.observe(*args, rho=rho, **kw)

    for t in range(60):
        follow = {u for u in ids if rng.random() > 0.1}  # the rest lag: report their old cell
        if t == 30:  # two go, two come
            for e in (plain, prepared):
                for uav in ids[:2]:
                    e.deregister(uav)
            for uav, c, d in zip(ids[:2], free_cells(rng, 2), WORLD.sample_cells(rng, 2), strict=True):
                positions[uav] = centre(c)
                for e in (plain, prepared):
                    e.register(uav)
                    e.set_destination(uav, centre(d))
        for name, e in (("plain", plain), ("prepared", prepared)):
            pos = dict(positions)
            fly(e, pos, now, follow)

            def spy(p, k, floor, rows, name=name):
                searched[name] += len(rows)
                return real(p, k, floor, rows)

            with (
                mock.patch.object(obs_mod, "_knn_tree", side_effect=spy),
                mock.patch("service.engine.observe", side_effect=checked_observe),
            ):
                res = e.step(now)
            texts[name] = dict(zip(res.uav_ids, res.texts, strict=True))
            if name == "prepared":
                with mock.patch.object(obs_mod, "_knn_tree", side_effect=real):
                    e.prepare()
        positions = pos
        assert texts["prepared"] == texts["plain"], f"tick {t}"
        now += DT
    assert prepared.arrivals_total > 0
    assert searched["prepared"] < searched["plain"] / 3, searched


def test_stale_uav_gets_a_growing_contingency_volume_that_others_avoid():
    e = engine(tick_ms=100, stale_ticks=2, contingency_margin=2.0)
    rng = np.random.default_rng(5)
    # a UAV in open air, high above the block
    cell = np.array([70, 60, 32])
    assert not WORLD.blocked[WORLD.key(cell)]
    e.register("s")
    now = 0.0
    e.ingest("s", centre(cell), [0, 0, 0], now, now=now)
    e.step(now)
    first = e.lease_dict(e.slot_of["s"])
    assert first["kind"] == "normal"
    grown = []
    for _ in range(6):
        now += DT
        e.step(now)
        grown.append(e.lease_dict(e.slot_of["s"]))
    last = grown[-1]
    assert last["kind"] == "contingency" and e.counts_by_state()["stale"] == 1
    lo, hi = np.array(last["min"]), np.array(last["max"])
    assert np.all(lo <= first["min"]) and np.all(hi >= first["max"])  # contains the last lease
    assert np.all(np.array(first["min"]) - lo <= 2.0 + 1e-9) and np.all(hi - first["max"] <= 2.0 + 1e-9)
    assert np.any(hi - lo > np.array(first["max"]) - first["min"])  # it grew
    assert last["version"] > first["version"]
    # a neighbour that wants to fly through the volume is kept out of it
    e.register("n")
    start = cell + np.array([-6, 0, 0])
    e.set_destination("n", centre(cell + np.array([6, 0, 0])))
    pos = centre(start)
    for _ in range(40):
        now += DT
        e.ingest("n", pos, [0, 0, 0], now, now=now)
        e.step(now)
        d = e.lease_dict(e.slot_of["n"])
        assert overlapping([("s", lo, hi), ("n", np.array(d["min"]), np.array(d["max"]))]) == []
        pos = d["target"]
    del rng


def test_uav_in_anothers_cell_is_a_reported_conflict():
    e = engine()
    cell = np.array([70, 60, 32])
    for u in ("a", "b"):
        e.register(u)
    e.ingest("a", centre(cell), [0, 0, 0], 0.0, now=0.0)
    e.ingest("b", (WORLD.cell_centre(cell) + 0.2).tolist(), [0, 0, 0], 0.0, now=0.0)
    res = e.step(0.0)
    kinds = {u: e.lease_dict(e.slot_of[u])["kind"] for u in ("a", "b")}
    assert sorted(kinds.values()) == ["conflict", "normal"]
    assert res.overlaps == 1 and e.conflicts == 1


def test_of_two_uavs_in_one_cell_the_one_whose_lease_holds_it_keeps_it():
    """docs/protocol.md: when two UAVs report the same cell, one keeps it and the other gets the
    conflict lease; the one keeping it is the one whose valid lease reserves the cell, whichever
    slot is lower (the intruder is the one that broke the rules)."""
    for intruder_first in (True, False):
        e = engine()
        names = ("intruder", "holder") if intruder_first else ("holder", "intruder")
        for u in names:  # the first registered takes the lower slot
            e.register(u)
        cell = np.array([70, 60, 32])
        e.ingest("holder", centre(cell), [0, 0, 0], 0.0, now=0.0)
        e.ingest("intruder", centre(cell + [6, 0, 0]), [0, 0, 0], 0.0, now=0.0)
        e.step(0.0)  # both hold: a lease of one cell each
        e.ingest("holder", centre(cell), [0, 0, 0], 0.05, now=0.05)
        e.ingest("intruder", (WORLD.cell_centre(cell) + 0.2).tolist(), [0, 0, 0], 0.05, now=0.05)
        e.step(DT)
        kinds = {u: e.lease_dict(e.slot_of[u])["kind"] for u in names}
        assert kinds == {"holder": "normal", "intruder": "conflict"}, (intruder_first, kinds)
        assert e.conflicts == 1


def test_telemetry_refusals_change_nothing():
    e = engine(max_speed=20)
    e.register("a")
    good = centre([70, 60, 32])
    e.ingest("a", good, [1, 0, 0], 10.0, now=10.0)
    s = e.slot_of["a"]
    before = (e.pos[s].copy(), e.vel[s].copy(), e.tel_t[s], e.telemetry_total)
    building = WORLD.buildings[0].mean(axis=0).tolist()
    bad = [
        ([1e6, 0, 10], [0, 0, 0], 11.0, "position", 422),
        (building, [0, 0, 0], 11.0, "position", 422),
        (good, [30, 0, 0], 11.0, "velocity", 422),
        (good, [0, 0, 0], 9.0, "t", 409),  # older than the last report
        (good, [0, 0, 0], 100.0, "t", 422),  # far in the future
    ]
    for pos, vel, t, field, status in bad:
        with pytest.raises(EngineError) as err:
            e.ingest("a", pos, vel, t, now=10.5)
        assert (err.value.field, err.value.status) == (field, status)
    with pytest.raises(EngineError) as err:
        e.ingest("nobody", good, [0, 0, 0], 11.0)
    assert err.value.status == 404
    assert np.array_equal(e.pos[s], before[0]) and np.array_equal(e.vel[s], before[1])
    assert e.tel_t[s] == before[2] and e.telemetry_total == before[3]
    assert e.telemetry_rejected == len(bad) + 1


def test_window_entropy_matches_the_batch_definition():
    from airspace.entropy import spatial_entropy
    from service.engine import Window

    rng = np.random.default_rng(3)
    w = Window(10, 1000)
    history = []
    for t in range(250):
        keys = rng.integers(0, 40, size=7)  # few cells: repeats within and across ticks
        history.append(keys)
        w.add(keys, 0.0)
        expect = spatial_entropy(np.array(history[-10:]))
        assert np.allclose(w.entropy(), expect, rtol=1e-9, atol=1e-9), t


def test_leases_valid_at_the_same_moment_never_overlap_under_jitter_and_churn():
    """Every pair of leases (any ticks) whose validity windows meet is disjoint, with irregular
    (late) ticks, UAVs lagging or silent, and UAVs deregistered mid-flight and replaced."""
    rng = np.random.default_rng(11)
    e = engine(tick_ms=100, lease_ticks=2, stale_ticks=3)
    n = 40
    cells = free_cells(rng, n + 60)
    positions: dict[str, list[float]] = {}
    for i in range(n):
        u = f"u{i}"
        e.register(u)
        e.set_destination(u, centre(WORLD.sample_cells(rng, 1)[0]))
        positions[u] = centre(cells[i])
    issued: list[tuple[str, float, float, np.ndarray, np.ndarray]] = []
    now, spare = 50.0, n
    for t in range(100):
        follow = {u for u in positions if rng.random() > 0.15}
        fly(e, positions, now, follow)
        if t % 17 == 5:  # one leaves mid-flight, a newcomer appears where nobody is
            gone = sorted(positions)[int(rng.integers(len(positions)))]
            e.deregister(gone)
            del positions[gone]
            new = f"n{t}"
            e.register(new)
            e.set_destination(new, centre(WORLD.sample_cells(rng, 1)[0]))
            taken = leases(e, now - 0.2)
            while overlapping(taken + [("new", cells[spare] + WORLD.p_min, cells[spare] + WORLD.p_min + 1)]):
                spare += 1  # a cell no valid lease covers
            positions[new] = centre(cells[spare])
            spare += 1
            e.ingest(new, positions[new], [0, 0, 0], now, now=now)
        res = e.step(now)
        for text in res.texts:
            d = json.loads(text)
            issued.append(
                (d["uav_id"], d["valid_from"], d["valid_until"], np.array(d["min"]), np.array(d["max"]))
            )
        now += 0.1 + (rng.random() * 0.08 if rng.random() < 0.3 else 0.0)  # late ticks
    by_time = sorted(issued, key=lambda x: x[1])
    bad = []
    for i, (a, af, au, alo, ahi) in enumerate(by_time):
        for b, bf, _, blo, bhi in by_time[i + 1 :]:
            if bf >= au:
                break
            if a != b and np.all(np.minimum(ahi, bhi) - np.maximum(alo, blo) > 1e-9):
                bad.append((a, b, af, bf))
    assert bad == [], bad[:5]
    assert e.conflicts_total == 0 and e.violations_total == 0


def test_a_uav_that_stops_reporting_keeps_its_lease_and_its_cells():
    """Link loss right after a move was granted: the lease is issued again unchanged, so the far
    cell (where the UAV may now be) is never given to anyone else."""
    e = engine(tick_ms=100, stale_ticks=3)
    a_cell, b_cell = np.array([70, 60, 32]), np.array([72, 60, 32])
    for u, c in (("a", a_cell), ("b", b_cell)):
        e.register(u)
        e.ingest(u, centre(c), [0, 0, 0], 0.0, now=0.0)
    e.set_destination("a", centre(a_cell + [6, 0, 0]))
    e.set_destination("b", centre(a_cell - [6, 0, 0]))
    e.step(0.0)
    first = e.lease_dict(e.slot_of["a"])
    now = 0.0
    for _ in range(5):  # a is silent from now on; b keeps flying toward (through) a
        now += 0.1
        d = e.lease_dict(e.slot_of["b"])
        e.ingest("b", d["target"], [0, 0, 0], now, now=now)
        e.step(now)
        la, lb = e.lease_dict(e.slot_of["a"]), e.lease_dict(e.slot_of["b"])
        if la["kind"] == "normal":
            assert (la["min"], la["max"], la["version"]) == (first["min"], first["max"], first["version"])
        else:  # stale: the contingency volume holds the whole last lease
            assert np.all(np.array(la["min"]) <= first["min"]) and np.all(np.array(la["max"]) >= first["max"])
        assert overlapping([("a", np.array(first["min"]), np.array(first["max"])),
                            ("b", np.array(lb["min"]), np.array(lb["max"]))]) == []  # fmt: skip


def test_a_deregistered_uavs_lease_stays_reserved_until_it_lapses():
    e = engine(tick_ms=100, lease_ticks=2)
    c = np.array([70, 60, 32])
    e.register("gone")
    e.ingest("gone", centre(c), [0, 0, 0], 0.0, now=0.0)
    e.step(0.0)
    held = e.lease_dict(e.slot_of["gone"])
    e.deregister("gone")
    e.register("next")  # takes the slot over; wants to fly into the cell the old one holds
    e.ingest("next", centre(c + [1, 0, 0]), [0, 0, 0], 0.1, now=0.1)
    e.set_destination("next", centre(c - [3, 0, 0]))
    e.step(0.1)
    d = e.lease_dict(e.slot_of["next"])
    assert overlapping([("gone", np.array(held["min"]), np.array(held["max"])),
                        ("next", np.array(d["min"]), np.array(d["max"]))]) == []  # fmt: skip
    assert d["version"] > held["version"]  # versions never repeat, even across a re-used slot


def test_fine_cells_map_the_same_way_at_ingest_and_in_the_tick():
    from airspace.world import World

    w = World([0, 0, 0], [2, 1, 1], cell=0.1, buildings=[[[1.0, 0, 0], [2, 1, 1]]])
    e = Engine(w, POLICY)
    e.register("b")
    with pytest.raises(EngineError):
        e.ingest("b", [1.0, 0.55, 0.55], [0, 0, 0], 0.0, now=0.0)  # x = 1.0 is the building's face
    e.ingest("b", [0.95, 0.55, 0.55], [0, 0, 0], 0.0, now=0.0)
    res = e.step(0.0)
    assert res.overlaps == 0 and e.lease_dict(e.slot_of["b"])["max"][0] <= 1.0 + 1e-9


def test_late_lease_delivery_with_acknowledgements_keeps_every_uav_inside_its_reserved_cells():
    """Leases reach their UAVs 0–3 ticks late; each UAV flies the newest lease it has and says
    which (``lease_version``). Simulated truth: during every step a UAV occupies its cell and the
    far cell of the lease it follows. Those cells always lie in a lease of its own valid for the
    whole step (so nobody else may be granted them), and no two UAVs ever occupy one cell."""
    rng = np.random.default_rng(5)
    e = engine(tick_ms=100, lease_ticks=2, stale_ticks=3)
    n = 40
    cells = free_cells(rng, n)
    pos = {f"u{i}": centre(cells[i]) for i in range(n)}
    for u in pos:
        e.register(u)
        e.set_destination(u, centre(WORLD.sample_cells(rng, 1)[0]))
    inbox: dict[str, list[tuple[int, dict]]] = {u: [] for u in pos}  # (due tick, lease)
    have: dict[str, dict] = {}  # the newest lease each UAV has received
    valid: dict[str, list[dict]] = {u: [] for u in pos}  # every lease issued to it
    now, late = 100.0, 0
    for t in range(80):
        occupied: dict[tuple, str] = {}
        for u in pos:
            for due, d in [x for x in inbox[u] if x[0] <= t]:
                inbox[u].remove((due, d))
                if u not in have or d["version"] >= have[u]["version"]:
                    have[u] = d
            near = tuple(WORLD.cell_index(np.array(pos[u])).tolist())
            far = tuple(WORLD.cell_index(np.array(have[u]["target"])).tolist()) if u in have else near
            for c in {near, far}:
                assert occupied.setdefault(c, u) == u, (t, u, occupied[c], c)  # one UAV per cell
                inside = [
                    d for d in valid[u]
                    if d["valid_from"] <= now + 1e-9 and d["valid_until"] >= now + 0.1 - 1e-9
                    and np.all(WORLD.cell_centre(np.array(c)) > d["min"])
                    and np.all(WORLD.cell_centre(np.array(c)) < d["max"])
                ]  # fmt: skip
                assert inside or t == 0, (t, u, c, "occupied outside its reserved cells")
            e.ingest(u, pos[u], [0, 0, 0], now, now=now,
                     lease_version=have[u]["version"] if u in have else 0)  # fmt: skip
            pos[u] = centre(far)  # there by the end of the step
        res = e.step(now)
        for text in res.texts:
            d = json.loads(text)
            delay = int(rng.choice([0, 0, 1, 2, 3]))
            late += delay > 0
            inbox[d["uav_id"]].append((t + 1 + delay, d))
            valid[d["uav_id"]].append(d)
        now += 0.1
    assert late > 500 and e.conflicts_total == 0 and e.violations_total == 0
    assert sum(e.leases.version[e.slot_of[u]] > 0 for u in pos) == n


def test_violations_count_reports_outside_the_newest_leases_unless_they_name_an_older_one():
    e = engine(tick_ms=100)
    c = np.array([70, 60, 32])
    e.register("a")
    e.set_destination("a", centre(c + [8, 0, 0]))
    now, start = 0.0, centre(c)
    e.ingest("a", start, [0, 0, 0], now, now=now, lease_version=0)
    first = None
    for _ in range(6):  # fly four leases, acknowledging each
        e.step(now)
        d = e.lease_dict(e.slot_of["a"])
        first = first or d
        now += 0.1
        e.ingest("a", d["target"], [0, 0, 0], now, now=now, lease_version=d["version"])
    assert e.violations_total == 0 and d["version"] > first["version"] + 2
    # a report held up on its way: it names the first lease and lies in it, far behind
    e.ingest("a", start, [0, 0, 0], now + 0.01, now=now + 0.01, lease_version=first["version"])
    assert e.violations_total == 0
    # the same position claiming the current lease (or no lease at all) is outside it
    e.ingest("a", start, [0, 0, 0], now + 0.02, now=now + 0.02, lease_version=d["version"])
    e.ingest("a", start, [0, 0, 0], now + 0.03, now=now + 0.03)
    assert e.violations_total == 2


def test_a_report_must_lie_in_the_lease_it_names_however_late_it_comes():
    """The compliance rule: a report naming lease B is checked against B alone (a client adopts B
    only from inside it), however many leases were issued since; the same point naming A, the
    lease it lies in, is fine."""
    e = engine(tick_ms=100)
    c = np.array([70, 60, 32])
    e.register("a")
    e.set_destination("a", centre(c + [8, 0, 0]))
    now = 0.0
    e.ingest("a", centre(c), [0, 0, 0], now, now=now, lease_version=0)
    got = []
    for _ in range(4):  # four leases, each acknowledged from its far cell
        e.step(now)
        d = e.lease_dict(e.slot_of["a"])
        got.append(d)
        now += 0.1
        e.ingest("a", d["target"], [0, 0, 0], now, now=now, lease_version=d["version"])
    assert len({d["version"] for d in got}) == 4 and e.violations_total == 0
    a, b = got[0], got[1]
    in_a_only = [a["min"][i] + 0.5 for i in range(3)]  # A's start cell: not in B
    assert not in_lease(b, in_a_only)
    e.ingest("a", in_a_only, [0, 0, 0], now + 0.01, now=now + 0.01, lease_version=a["version"])
    assert e.violations_total == 0
    e.ingest("a", in_a_only, [0, 0, 0], now + 0.02, now=now + 0.02, lease_version=b["version"])
    assert e.violations_total == 1


def test_a_uav_placed_at_registration_that_has_not_reported_holds_just_its_cell():
    """Registered at its pad, its client not connected yet: stale, but where it is is known, so
    its contingency volume does not grow into cells others may register in meanwhile."""
    e = engine(tick_ms=100, stale_ticks=3, contingency_margin=2)
    pad, flier = np.array([70, 60, 32]), np.array([60, 60, 32])
    e.register("pad")
    e.ingest("pad", centre(pad), [0, 0, 0], None, now=0.0, registration=True)
    e.register("flier")
    e.ingest("flier", centre(flier), [0, 0, 0], 0.0, now=0.0)
    e.set_destination("pad", centre(pad + [5, 0, 0]))
    for t in range(6):
        e.step(t * 0.1)
        if t < 3:  # fresh, but it has not reported: it holds (nobody would fly a move yet)
            d = e.lease_dict(e.slot_of["pad"])
            assert d["action"] == "hover" and np.allclose(d["min"], WORLD.p_min + pad * WORLD.cell), d
    for u, grows in (("pad", False), ("flier", True)):
        d = e.lease_dict(e.slot_of[u])
        size = np.prod(np.array(d["max"]) - np.array(d["min"]))
        assert d["kind"] == "contingency" and (size > 1.5) == grows, (u, d)


def test_a_contingency_lasts_until_a_report_names_it_and_keeps_its_target():
    """The fleet's case on a busy machine: its reports stall past ``stale_ticks``, it gets a
    contingency volume, then reports again naming the lease it flew before the stall, from that
    lease's start cell (a report older than its motion, or older than the contingency). It may be
    anywhere in the volume by now, so the contingency is issued again, with the target it was given,
    until a report names it; then the UAV is planned from that target (there it holds)."""
    e = engine(tick_ms=100, stale_ticks=2, contingency_margin=2.0)
    c = np.array([70, 60, 32])
    e.register("a")
    e.set_destination("a", centre(c + [8, 0, 0]))
    now = 0.0
    e.ingest("a", centre(c), [0, 0, 0], now, now=now, lease_version=0)
    e.step(now)
    moving = e.lease_dict(e.slot_of["a"])
    assert moving["kind"] == "normal" and moving["target"] != centre(c)
    e.ingest("a", centre(c), [0, 0, 0], now, now=now, lease_version=moving["version"])
    targets = []
    for _ in range(4):  # no reports: stale
        now += DT
        e.step(now)
        targets.append(e.lease_dict(e.slot_of["a"])["target"])
    cont = e.lease_dict(e.slot_of["a"])
    assert cont["kind"] == "contingency" and in_lease(cont, moving["target"])
    assert targets[-1] == targets[-2]  # grown or not, one target
    e.set_destination("a", None)
    now += DT
    e.ingest("a", centre(c), [0, 0, 0], now, now=now, lease_version=moving["version"])
    e.step(now)
    again = e.lease_dict(e.slot_of["a"])
    assert again["kind"] == "contingency" and again["version"] == cont["version"]
    assert e.uav_view(e.slot_of["a"], now)["state"] == "stale"
    # it takes the contingency (it is inside) and names it, on its way to the target
    p = [(centre(c)[i] + cont["target"][i]) / 2 for i in range(3)]
    now += DT
    e.ingest("a", p, [0, 0, 0], now, now=now, lease_version=cont["version"])
    e.step(now)
    hold = e.lease_dict(e.slot_of["a"])
    assert hold["kind"] == "normal" and hold["action"] == "hover" and hold["target"] == cont["target"]
    e.ingest("a", hold["target"], [0, 0, 0], now + 0.01, now=now + 0.01, lease_version=hold["version"])
    assert e.violations_total == 0
    # naming the hold from outside it is one
    out = [hold["max"][0] + 1.0, p[1], p[2]]
    e.ingest("a", out, [0, 0, 0], now + 0.02, now=now + 0.02, lease_version=hold["version"])
    assert e.violations_total == 1


def test_a_restored_lease_is_flown_to_its_far_cell_and_planned_from_there():
    """After a restart the UAV is planned from the far cell of the restored lease it names."""
    e = engine(tick_ms=100)
    c = np.array([70, 60, 32])
    e.register("a")
    e.set_destination("a", centre(c + [8, 0, 0]))
    e.ingest("a", centre(c), [0, 0, 0], 0.0, now=0.0, lease_version=0)
    e.step(0.0)
    text = e.lease_text(e.slot_of["a"])
    old = json.loads(text)
    again = engine(tick_ms=100)
    slot = again.register("a")
    again.restore_lease(slot, text)
    again.set_destination("a", None)
    # it reports from the lease's start cell, naming it, and gets a hold at its target
    again.ingest("a", centre(c), [0, 0, 0], 0.1, now=0.1, lease_version=old["version"])
    again.step(0.1)
    hold = again.lease_dict(slot)
    assert hold["version"] > old["version"] and hold["action"] == "hover"
    p = old["target"]
    assert in_lease(hold, p)
    again.ingest("a", p, [0, 0, 0], 0.11, now=0.11, lease_version=hold["version"])
    assert again.violations_total == 0


def test_a_report_naming_a_lease_never_issued_to_its_uav_is_refused():
    """Versions are unique across the airspace: another UAV's version, named by this one, was
    never issued to it (a 422, nothing stored), while a version older than its history is a
    delayed report of its own (accepted, not checked)."""
    e = engine(tick_ms=100)
    c = np.array([70, 60, 32])
    for u, cell in (("a", c), ("b", c + [0, 4, 0])):
        e.register(u)
        e.set_destination(u, centre(cell + [8, 0, 0]))
        e.ingest(u, centre(cell), [0, 0, 0], 0.0, now=0.0, lease_version=0)
    now, seen = 0.0, {"a": [], "b": []}
    for _ in range(8):
        e.step(now)
        now += 0.1
        for u in seen:
            d = e.lease_dict(e.slot_of[u])
            seen[u].append(d["version"])
            e.ingest(u, d["target"], [0, 0, 0], now, now=now, lease_version=d["version"])
    b_recent = seen["b"][-2]
    assert b_recent not in seen["a"] and b_recent > min(seen["a"][-4:])
    before = e.telemetry_rejected
    with pytest.raises(EngineError) as err:
        e.ingest("a", e.lease_dict(e.slot_of["a"])["target"], [0, 0, 0], now + 0.01, now=now + 0.01,
                 lease_version=b_recent)  # fmt: skip
    assert err.value.status == 422 and err.value.field == "lease_version"
    assert e.telemetry_rejected == before + 1
    e.ingest("a", centre(c), [0, 0, 0], now + 0.02, now=now + 0.02, lease_version=seen["a"][0])
    assert e.violations_total == 0


@pytest.mark.parametrize("walking", [-1.3, 1.3, 0.0], ids=["towards", "away", "standing-in-the-way"])
def test_fear_aware_routes_fly_over_a_person_walking_towards_the_uav(walking):
    """A corridor 3 m wide and 10 m high; a UAV at 1.5 m flies 11 m along x with a person a
    metre beside its way. With routes (the service's default) it spares one walking towards it
    (over the top) at a few more moves; one walking its way it passes at no cost either way.
    Someone standing right in its way it goes round (the shield keeps their cell clear; a route
    that ignored that would hover before them for good). Every step's fear is Eq. 2 of the flown
    move against the person."""
    from airspace.fear import fear
    from airspace.route import RouteSettings
    from airspace.world import World

    world = World([0, 0, 0], [12, 3, 10], 1.0)
    person = (6.5, 0.5 if walking else 1.5, walking, 0.0)  # a metre beside the straight way, or on it

    def flight(route):
        e = Engine(world, POLICY, route=route)
        now, pos = 1000.0, [0.5, 1.5, 1.5]
        e.register("u")
        e.set_destination("u", [11.5, 1.5, 1.5])
        total, moves = 0.0, 0
        for _ in range(60):
            e.add_pedestrians("feed", [("p", *person)], ttl=5.0, now=now)
            e.ingest("u", pos, [0.0, 0.0, 0.0], now, now=now)
            e.step(now)
            target = e.lease_dict(e.slot_of["u"])["target"]
            velocity = (np.array(target) - pos) / DT
            moves += bool(np.any(velocity))
            total += float(fear(np.array([[target]]), velocity[None, None], np.array([[person[:2]]]),
                                np.array([[person[2:]]]))[0, 0])  # fmt: skip
            pos, now = target, now + DT
            if np.allclose(pos, [11.5, 1.5, 1.5]):
                return total, moves
        raise AssertionError(f"not there after 60 ticks: {pos}")

    routed = flight(RouteSettings())
    if not walking:
        assert routed[1] <= 11 + 12, routed  # round them or over the top, whichever scares less
        return
    alone = flight(None)
    if walking < 0:
        assert alone[0] > 0.5 and routed[0] < 0.3 * alone[0], (alone, routed)
        assert routed[1] <= 11 + 12  # over the top: at most up and down again
    else:
        assert routed == (0.0, 11)  # from behind: nobody scared, the shortest way
