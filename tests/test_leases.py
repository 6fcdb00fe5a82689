"""The lease protocol package (airspace/leases/): each fast function against a slow scalar
reference on random inputs, and properties of the whole protocol under arbitrary ticks, reports,
silences and destinations (hypothesis)."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from airspace.geodesy import enu_frame
from airspace.leases import (
    HISTORY_DEPTH,
    TOL,
    UNNAMED_DEPTH,
    LeaseFollower,
    LeaseKind,
    LeaseTable,
    LeaseWriter,
    Reservations,
    UAVState,
    box_cells,
    box_metres,
    check_cover,
    clamp,
    contains,
    contains_one,
    cuboid_keys,
    grow_box,
    may_adopt,
    wgs84_footprint,
    widened,
)
from airspace.osm import load_map
from airspace.params import ACTIONS
from airspace.policy import load_policy
from clients.sdk import Lease
from service.engine import Engine
from service.settings import DEFAULT_MAP, DEFAULT_MODEL

WORLD = load_map(DEFAULT_MAP)
POLICY = load_policy(DEFAULT_MODEL)


def random_boxes(rng, m, world=WORLD, size=3):
    lo = rng.integers(0, np.array(world.shape) - size, size=(m, 3))
    hi = lo + rng.integers(1, size + 1, size=(m, 3))
    return lo, hi


def test_cells_and_metres_round_trip_on_random_boxes():
    rng = np.random.default_rng(0)
    lo, hi = random_boxes(rng, 500)
    mn, mx = box_metres(WORLD.p_min, WORLD.cell, lo, hi)
    for j in range(0, 500, 50):  # scalar reference
        for a in range(3):
            assert mn[j, a] == WORLD.p_min[a] + lo[j, a] * WORLD.cell
    back = box_cells(WORLD.p_min, WORLD.cell, mn + rng.uniform(-1e-7, 1e-7, mn.shape), mx)
    assert np.array_equal(back[0], lo) and np.array_equal(back[1], hi)


def test_contains_matches_a_scalar_reference():
    rng = np.random.default_rng(1)
    mn = rng.uniform(-10, 10, (2000, 3))
    mx = mn + rng.uniform(0, 5, (2000, 3))
    pts = rng.uniform(-12, 17, (2000, 3))
    pts[::7] = mx[::7] + TOL / 2  # on the faces, within the tolerance
    pts[1::7] = mn[1::7] - 2 * TOL  # just outside it
    fast = contains(mn, mx, pts)
    boxes = widened(mn, mx).tolist()
    for j in range(2000):
        ref = all(mn[j, a] - TOL <= pts[j, a] <= mx[j, a] + TOL for a in range(3))
        assert fast[j] == ref == contains_one(boxes[j], *pts[j])


def test_the_compliance_rule_matches_a_scalar_reference_over_random_histories():
    """``LeaseTable.complies`` / ``never_issued`` against every lease ever issued, kept in full:
    a report naming a version is checked against that box while it is among the newest
    ``HISTORY_DEPTH``; naming none, against any of the newest ``UNNAMED_DEPTH``; a version is
    refused as never issued only when it provably was not (inside the kept span, or newer)."""
    rng = np.random.default_rng(5)
    n, table = 6, LeaseTable(WORLD, 4)
    table.grow(n)  # (grows past its first capacity: the per-slot history grows with it)
    issued: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(n)]  # (version, lo, hi) all
    ids = np.arange(n)
    for tick in range(1, 120):
        if rng.random() < 0.05:  # a slot reused by a new UAV: no lease, no history
            s = int(rng.integers(n))
            table.clear(s)
            issued[s] = []
        if rng.random() < 0.05:  # a restart: one lease taken back, its history that lease alone
            s, version = int(rng.integers(n)), table.version_seq + 1
            (lo,), (hi,) = random_boxes(rng, 1, size=2)
            mn, mx = box_metres(WORLD.p_min, WORLD.cell, lo, hi)
            target = WORLD.cell_centre(lo).tolist()
            lease = {"min": mn.tolist(), "max": mx.tolist(), "target": target, "kind": "normal", "tick": tick,
                     "issued_at": float(tick), "version": version, "action": "hover"}  # fmt: skip
            table.restore(s, lease)
            issued[s] = [(version, mn, mx)]
        lo, hi = random_boxes(rng, n, size=2)
        keep = rng.random(n) < 0.4  # these keep last tick's box (no new version)
        lo[keep], hi[keep] = table.lo[keep], table.hi[keep]
        kind = np.where(table.kind[ids] == LeaseKind.NONE, LeaseKind.NORMAL, table.kind[ids])
        changed = table.issue(ids, tick, float(tick), lo, hi, lo, kind.astype(np.int8), np.zeros(n, np.int8))
        for s in np.flatnonzero(changed).tolist():
            mn, mx = box_metres(WORLD.p_min, WORLD.cell, lo[s], hi[s])
            issued[s].append((int(table.version[s]), mn, mx))
        for _ in range(30):
            s = int(rng.integers(n))
            mine = [v for v, _, _ in issued[s]]
            others = [v for j in range(n) if j != s for v, _, _ in issued[j]]
            named = int(rng.choice([0, *mine[-6:], *others[-4:], table.version_seq + 1]))
            p = WORLD.p_min + rng.uniform(0, 1, 3) * (np.array(WORLD.shape) * WORLD.cell)
            if mine and rng.random() < 0.5:  # near or inside one of its own boxes
                _, mn, mx = issued[s][int(rng.integers(max(0, len(mine) - 5), len(mine)))]
                p = rng.uniform(mn - 0.2, mx + 0.2)
            kept = issued[s][-HISTORY_DEPTH:]
            inside = [bool(np.all((p >= mn - TOL) & (p <= mx + TOL))) for _, mn, mx in kept]
            if named:
                ref = next((inside[j] for j, (v, _, _) in enumerate(kept) if v == named), None)
            else:
                ref = any(inside[-UNNAMED_DEPTH:]) if kept else None
            assert table.complies(s, *p.tolist(), named) == ref, (tick, s, named)
            refused = table.never_issued(s, named)
            assert not (refused and named in mine)  # sound: never refuses a lease it was issued
            if named and named not in mine and (not kept or named > kept[0][0]):
                assert refused, (tick, s, named)  # and complete inside the span it keeps
            assert table.newest(s) == (mine[-1] if mine else 0)


def test_the_sdk_uses_the_protocols_one_tolerance():
    from clients.sdk._models import TOL as SDK_TOL  # (the SDK imports nothing of the core)

    assert SDK_TOL == TOL
    lease = Lease(uav_id="a", tick=1, version=1, kind="normal", action="hover", issued_at=0, valid_from=0,
                  valid_until=1, min=(0, 0, 0), max=(1, 1, 1), target=(0.5, 0.5, 0.5))  # fmt: skip
    assert lease.contains((1 + TOL * 0.9, 0.5, 0.5)) and not lease.contains((1 + TOL * 1.1, 0.5, 0.5))


def test_reserved_moves_match_a_scalar_reference():
    rng = np.random.default_rng(2)
    n = 300
    cells = WORLD.sample_cells(rng, n, destinations=False)
    step = ACTIONS[rng.integers(0, 7, n)]
    lo, hi = np.minimum(cells, cells + step), np.maximum(cells, cells + step) + 1
    res = Reservations(WORLD.npad)
    me = np.arange(n)
    res.hold_small(WORLD.key(lo), WORLD.key(hi - 1), me)
    keys = WORLD.key(cells)
    fast = res.moves_into_others(keys, WORLD.action_offsets, me)
    res.clear()
    assert np.all(res.owner == -1)
    boxes = [
        set(map(tuple, itertools.product(*[range(lo[j, a], hi[j, a]) for a in range(3)]))) for j in range(n)
    ]
    for i in range(0, n, 3):
        for a in range(1, 7):
            target = tuple(cells[i] + ACTIONS[a])
            ref = any(target in boxes[j] for j in range(n) if j != i)
            assert fast[i, a] == ref, (i, a)
        assert not fast[i, 0]


def test_the_cover_check_matches_a_pairwise_cell_count():
    rng = np.random.default_rng(3)
    for trial in range(20):
        lo, hi = random_boxes(rng, 40, size=2 + trial % 3)
        cover = check_cover(WORLD, lo, hi)
        count: dict[tuple, list[int]] = {}
        for j in range(len(lo)):
            for c in itertools.product(*[range(lo[j, a], hi[j, a]) for a in range(3)]):
                count.setdefault(c, []).append(j)
        twice = [c for c, js in count.items() if len(js) > 1]
        assert cover.overlaps == len(twice)
        assert set(cover.who.tolist()) == {j for c in twice for j in count[c]}
        blocked = any(WORLD.blocked[WORLD.key(np.array(c))] for c in count)
        assert cover.bad == blocked


def ref_grow_box(world, lo, hi, margin, free):
    """The scalar reference of ``grow_box``: slab by slab, each slab's cells enumerated."""
    lo, hi = [int(v) for v in lo], [int(v) for v in hi]
    for axis in range(3):
        for side in (0, 1):
            for _ in range(margin):
                edge = lo[axis] - 1 if side == 0 else hi[axis]
                if not 0 <= edge < world.shape[axis]:
                    break
                ranges = [range(lo[a], hi[a]) for a in range(3)]
                ranges[axis] = range(edge, edge + 1)
                if not all(free(c) for c in itertools.product(*ranges)):
                    break
                if side == 0:
                    lo[axis] -= 1
                else:
                    hi[axis] += 1
    return lo, hi


def test_a_grown_box_matches_the_slab_by_slab_reference():
    rng = np.random.default_rng(4)
    for trial in range(200):
        (lo,), (hi,) = random_boxes(rng, 1, size=3)
        if trial % 4 == 0:  # at the world's edge
            lo[trial % 3], hi[trial % 3] = 0, int(rng.integers(1, 3))
        margin = int(rng.integers(0, 4))
        density = rng.choice([0.0, 0.05, 0.2, 0.5])
        region = [range(max(lo[a] - margin, 0), min(hi[a] + margin, WORLD.shape[a])) for a in range(3)]
        taken = {c for c in itertools.product(*region) if rng.random() < density}

        def free(c, taken=taken):
            return c not in taken and not WORLD.blocked[WORLD.key(np.array(c))]

        asked = []

        def free_cells(keys, taken=taken, asked=asked):
            asked.append(len(keys))
            cells = WORLD.key_to_index(keys).tolist()
            return np.array([free(tuple(c)) for c in cells], dtype=bool)

        glo, ghi = grow_box(WORLD, lo, hi, margin, free_cells)
        rlo, rhi = ref_grow_box(WORLD, lo, hi, margin, free)
        assert glo.tolist() == rlo and ghi.tolist() == rhi, (trial, lo, hi, margin)
        assert len(asked) == 1  # one question for the whole region
        assert np.all(glo <= lo) and np.all(ghi >= hi) and np.all(lo - glo <= margin)
        assert np.all(ghi - hi <= margin) and np.all(glo >= 0) and np.all(ghi <= WORLD.shape)


def test_lease_texts_carry_the_tables_boxes():
    rng = np.random.default_rng(5)
    n = 50
    lo, hi = random_boxes(rng, n)
    far = hi - 1
    ids = [json.dumps(f"u{j}") for j in range(n)]
    versions = list(range(1, n + 1))
    texts = LeaseWriter(WORLD).texts(7, 100.0, 100.2, ids, versions, [1] * n, [0] * n, lo, hi, far)
    mn, mx = box_metres(WORLD.p_min, WORLD.cell, lo, hi)
    for j, text in enumerate(texts):
        d = json.loads(text)
        assert d["uav_id"] == f"u{j}" and d["kind"] == "normal" and d["version"] == j + 1
        assert np.allclose(d["min"], mn[j], atol=1e-6) and np.allclose(d["max"], mx[j], atol=1e-6)
        assert np.allclose(d["target"], WORLD.cell_centre(far[j]), atol=1e-6)


def test_the_wgs84_footprint_contains_every_corner_of_the_box():
    frame = enu_frame(WORLD.origin) if WORLD.origin is not None else None
    assert frame is not None
    rng = np.random.default_rng(6)
    for _ in range(20):
        mn = rng.uniform(-2000, 2000, 3)
        mx = mn + rng.uniform(0.5, 100, 3)
        outline, lower, upper = wgs84_footprint(mn, mx, frame)
        corners = np.array(list(itertools.product(*zip(mn, mx, strict=True))))
        h = frame.to_geodetic(corners)[:, 2]
        assert lower <= h.min() + 1e-9 and upper >= h.max() - 1e-9 and lower < upper
        assert outline.shape == (4, 2)


def test_kinds_and_states_have_the_wire_labels():
    assert [k.label for k in LeaseKind] == ["none", "normal", "contingency", "conflict"]
    assert [s.label for s in UAVState] == [
        "pending", "idle", "active", "arrived", "stale", "conflict", "held", "landing", "landed"
    ]  # fmt: skip
    assert LeaseKind.parse("contingency") is LeaseKind.CONTINGENCY


# --- the client rule ---------------------------------------------------------------------------


def _lease(version, lo, hi, far, t0, period=0.1, ticks=2):
    mn, mx = box_metres(WORLD.p_min, WORLD.cell, np.asarray(lo), np.asarray(hi))
    return Lease(uav_id="a", tick=version, version=version, kind="normal", action="+x", issued_at=t0,
                 valid_from=t0, valid_until=t0 + ticks * period, min=tuple(mn), max=tuple(mx),
                 target=tuple(WORLD.cell_centre(np.asarray(far))))  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 6), st.integers(1, 12), st.floats(0.0, 0.35), st.booleans()),
        min_size=1,
        max_size=30,
    ),  # fmt: skip
    st.floats(2.0, 30.0),
)
def test_a_follower_is_always_inside_the_lease_it_names(offers, speed):
    """Any sequence of leases (each a step from the last far cell or from anywhere near), arriving
    late, duplicated or out of order: the follower's position is inside the lease it flies at
    every moment, it never moves faster than its speed, and never takes back an older lease."""
    cell = np.array([70, 60, 32])
    f = LeaseFollower(WORLD.cell_centre(cell).tolist(), 0.0, speed)
    t, version, sent = 0.0, 0, []
    for action, jump, delay, replay in offers:
        t += 0.1
        version += jump
        base = WORLD.cell_index(np.asarray(f.position(t))) if jump % 3 else cell + [jump % 2, 0, 0]
        far = base + ACTIONS[action]
        lease = _lease(version, np.minimum(base, far), np.maximum(base, far) + 1, far, t)
        sent.append(lease)
        arrive = t + delay
        before = f.version
        took = f.offer(sent[-2] if replay and len(sent) > 1 else lease, arrive)
        assert f.version >= before and (not took or f.version > before)
        for k in range(6):
            now = arrive + k * 0.04
            p = f.position(now)
            if f.lease is not None:
                assert Lease.model_validate(f.lease.model_dump()).contains(p), (p, f.lease)
            v = f.velocity(now)
            assert math.hypot(*v) <= speed * (1 + 1e-9)


def test_may_adopt_needs_the_uav_inside_and_time_to_reach_the_target():
    lease = _lease(1, [70, 60, 32], [72, 61, 33], [71, 60, 32], 0.0)
    inside = WORLD.cell_centre(np.array([70, 60, 32])).tolist()
    assert may_adopt(inside, lease, 0.0, 20.0)
    assert not may_adopt(inside, lease, 0.19, 20.0)  # 1 m to go in 10 ms
    assert not may_adopt([inside[0] - 1.0, inside[1], inside[2]], lease, 0.0, 20.0)
    assert clamp([-1e9, 1e9, -1e9], lease.min, lease.max) == (lease.min[0], lease.max[1], lease.min[2])


# --- the whole protocol, under arbitrary schedules ---------------------------------------------


def _disjoint_reference(records) -> list:
    """Slow reference: pairs of leases of different UAVs valid at a common moment whose boxes
    share interior."""
    bad = []
    for a, b in itertools.combinations(records, 2):
        if a[0] == b[0]:
            continue
        if min(a[4], b[4]) - max(a[3], b[3]) <= 1e-9:  # not valid at a common moment
            continue
        if np.all(np.minimum(a[2], b[2]) - np.maximum(a[1], b[1]) > 1e-9):
            bad.append((a, b))
    return bad


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.integers(2, 7),
    st.lists(
        st.lists(
            st.sampled_from(["report", "report", "report", "silent", "late", "dest", "clear"]),
            min_size=7,
            max_size=7,
        ),
        min_size=5,
        max_size=35,
    ),  # fmt: skip
    st.integers(0, 2**31 - 1),
)
def test_leases_valid_at_one_moment_are_disjoint_for_any_schedule(n, schedule, seed):
    """For any sequence of ticks, reports, silences, late deliveries and destinations, with every
    client following the client rule: leases valid at the same moment are pairwise disjoint, none
    meets a building or leaves the world, and no compliant report is counted as a violation."""
    rng = np.random.default_rng(seed)
    e = Engine(WORLD, POLICY, tick_ms=100)
    start = WORLD.cell_index(np.array([[-10.0, 0.0, 30.0]]))[0]
    cells = np.array([start + [2 * (k % 4), 2 * (k // 4), 0] for k in range(n)])
    dests = WORLD.sample_cells(rng, 40, destinations=True)
    dests = dests[np.all(np.abs(dests - start) < 12, axis=1)]
    followers, inbox = {}, {}
    for k in range(n):
        u = f"u{k}"
        e.register(u)
        followers[u] = LeaseFollower(WORLD.cell_centre(cells[k]).tolist(), 0.0, 15.0)
        inbox[u] = []
        e.ingest(u, followers[u].position(0.0), [0, 0, 0], 0.0, now=0.0, lease_version=0)
        if len(dests):
            e.set_destination(u, WORLD.cell_centre(dests[k % len(dests)]).tolist())
    records = []
    now = 0.0
    for events in schedule:
        for k in range(n):
            u, f = f"u{k}", followers[f"u{k}"]
            for lease in [m for t, m in inbox[u] if t <= now + 1e-9]:
                f.offer(lease, now)
            inbox[u] = [(t, m) for t, m in inbox[u] if t > now + 1e-9]
            ev = events[k]
            if ev in ("report", "late"):
                e.ingest(
                    u, list(f.position(now)), list(f.velocity(now)), now, now=now, lease_version=f.version
                )
            elif ev == "dest" and len(dests):
                e.set_destination(u, WORLD.cell_centre(dests[rng.integers(len(dests))]).tolist())
            elif ev == "clear":
                e.set_destination(u, None)
        result = e.step(now)
        for u, text in zip(result.uav_ids, result.texts, strict=True):
            d = json.loads(text)
            lease = Lease.model_validate({k: v for k, v in d.items() if k != "type"})
            delay = 0.1 * int(rng.integers(0, 4)) if events[int(u[1:])] == "late" else 0.0
            inbox[u].append((now + delay, lease))
            records.append((u, np.array(d["min"]), np.array(d["max"]), d["valid_from"], d["valid_until"]))
            lo, hi = box_cells(WORLD.p_min, WORLD.cell, d["min"], d["max"])
            assert np.all(lo >= 0) and np.all(hi <= WORLD.shape)
            assert not WORLD.blocked[cuboid_keys(WORLD, lo, hi)].any()
        records = [r for r in records if r[4] > now - 0.3]
        assert _disjoint_reference(records) == []
        now = round(now + 0.1, 6)
    assert e.conflicts_total == 0 and e.violations_total == 0
