"""Operators' constraints: the cells a volume closes and the way out (against slow references),
the engine with a constraint dropped across a busy street (simulated time: deterministic), and
the REST surface with its bad inputs, persistence and audit."""

from __future__ import annotations

import itertools
import json
from collections import deque

import httpx
import numpy as np
import pytest
from redis_server import redis_url  # noqa: F401  (fixture)
from service_server import Server

from airspace.leases.closures import NO_WAY_OUT, Closures, Volume, volume_cells
from airspace.osm import load_map
from airspace.policy import load_policy
from airspace.world import World
from service.auth import Principal
from service.constraints import ConstraintBook, check
from service.engine import Engine
from service.schemas import ConstraintCreate
from service.settings import DEFAULT_MAP, DEFAULT_MODEL

WORLD = load_map(DEFAULT_MAP)
POLICY = load_policy(DEFAULT_MODEL)
OPERATOR = Principal("operator", None, "tok_test")
DT = 0.1


# --- the cells a volume closes ------------------------------------------------------------------


def cells_slow(world: World, outline: np.ndarray, z: tuple[float, float], samples: int = 24) -> set:
    """Columns whose square holds a sample point strictly inside the polygon (even-odd, point by
    point), times the layers the band meets with positive thickness: a subset of the true cells
    that, at this sampling, misses only slivers."""
    p0, e = world.p_min, world.cell
    out = set()
    ks = [
        k
        for k in range(int(world.shape[2]))
        if min(z[1], p0[2] + (k + 1) * e) - max(z[0], p0[2] + k * e) > 1e-9
    ]
    offs = (np.arange(samples) + 0.5) / samples
    for i, j in itertools.product(range(int(world.shape[0])), range(int(world.shape[1]))):
        xs, ys = p0[0] + (i + offs) * e, p0[1] + (j + offs) * e
        if xs[-1] < outline[:, 0].min() or xs[0] > outline[:, 0].max():
            continue
        if ys[-1] < outline[:, 1].min() or ys[0] > outline[:, 1].max():
            continue
        if any(_inside(outline, x, y) for x in xs for y in ys):
            out.update((i, j, k) for k in ks)
    return out


def _inside(poly: np.ndarray, x: float, y: float) -> bool:
    inside = False
    for (ax, ay), (bx, by) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        if (ay > y) != (by > y) and x < ax + (y - ay) * (bx - ax) / (by - ay):
            inside = not inside
    return inside


SMALL = World([0, 0, 0], [12, 10, 6], 1.0, buildings=[[[5, 4, 0], [7, 6, 4]]])


@pytest.mark.parametrize("seed", range(6))
def test_a_box_closes_exactly_the_cells_it_meets(seed):
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-1, 10, 3)
    hi = lo + rng.uniform(0.1, 5, 3)
    got = {tuple(c) for c in volume_cells(SMALL, Volume.box(lo, hi)).tolist()}
    want = {
        (i, j, k)
        for i, j, k in itertools.product(*(range(int(n)) for n in SMALL.shape))
        if all(min(hi[a], c + 1) - max(lo[a], c) > 1e-9 for a, c in enumerate((i, j, k)))
    }
    assert got == want


@pytest.mark.parametrize("seed", range(6))
def test_a_polygon_closes_every_cell_it_meets(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(3, 8))
    angles = np.sort(rng.uniform(0, 2 * np.pi, n))  # a star-shaped polygon: never crosses itself
    radii = rng.uniform(0.7, 4.5, n)
    centre = rng.uniform(3, 8, 2)
    outline = centre + np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=-1)
    z = (float(rng.uniform(0, 2)), float(rng.uniform(3, 6)))
    got = {tuple(c) for c in volume_cells(SMALL, Volume(outline, z)).tolist()}
    slow = cells_slow(SMALL, outline, z)
    assert slow <= got  # conservative: nothing the volume meets is left open
    # and not much more: only cells an edge grazes (the samples miss slivers of them)
    grazed = got - slow
    assert len(grazed) <= 0.25 * len(got) + 2 * n * int(SMALL.shape[2]), (len(grazed), len(got))


def depth_slow(world: World, closed: set[int]) -> dict[int, int]:
    """Breadth-first search from every open free cell, one cell at a time."""
    free = ~world.blocked
    depth, queue = {}, deque()
    for k in closed:
        for off in world.action_offsets[1:]:
            if free[k + off] and (k + off) not in closed:
                depth[k] = 1
                queue.append(k)
                break
    while queue:
        k = queue.popleft()
        for off in world.action_offsets[1:]:
            n = int(k + off)
            if n in closed and n not in depth:
                depth[n] = depth[k] + 1
                queue.append(n)
    return {k: depth.get(k, NO_WAY_OUT) for k in closed}


@pytest.mark.parametrize("seed", range(4))
def test_depth_is_the_shortest_way_out(seed):
    rng = np.random.default_rng(seed)
    boxes = {
        f"c{i}": Volume.box(lo, lo + rng.uniform(1, 6, 3)) for i, lo in enumerate(rng.uniform(-1, 8, (3, 3)))
    }
    c = Closures(SMALL)
    c.update(boxes)
    want = depth_slow(SMALL, set(c.keys.tolist()))
    assert {int(k): int(c.depth[k]) for k in c.keys} == want
    # an outward move always exists from a closed cell with a way out, and leads to depth − 1
    ok = c.outward(c.keys, SMALL.action_offsets)
    for k, row in zip(c.keys.tolist(), ok, strict=True):
        if want[k] != NO_WAY_OUT:
            targets = [k + int(SMALL.action_offsets[a]) for a in np.flatnonzero(row) if a]
            assert targets and all(int(c.depth[t]) == want[k] - 1 or t not in want for t in targets)


def test_a_cell_walled_in_has_no_way_out():
    walls = [[[0, 0, 0], [5, 5, 1]], [[0, 0, 1], [1, 5, 3]], [[2, 0, 1], [5, 5, 3]],
             [[1, 0, 1], [2, 1, 3]], [[1, 2, 1], [2, 5, 3]], [[1, 1, 2], [2, 2, 3]]]  # fmt: skip
    w = World([0, 0, 0], [5, 5, 5], 1.0, buildings=walls)
    c = Closures(w)
    c.update({"pit": Volume.box([1, 1, 1], [2, 2, 2])})
    assert len(c.keys) == 1 and c.depth[c.keys[0]] == NO_WAY_OUT


# --- the engine ---------------------------------------------------------------------------------

STREET = {"min": [-30.0, -56.0, 0.0], "max": [30.0, -50.0, 34.0]}


def _book(engine: Engine, now: float, **volume) -> ConstraintBook:
    book = engine.constraint_book or ConstraintBook(WORLD)
    request = ConstraintCreate(id=f"c{len(book.entries)}", volume=volume, reason="a crane over the street")
    book.add(check(request, WORLD, None, OPERATOR, now))
    engine.constraint_book = book
    return book


def _valid_leases(e: Engine, now: float):
    out = []
    for uav, s in e.slot_of.items():
        d = e.lease_dict(s)
        if d is not None and d["valid_until"] > now:
            out.append((uav, np.array(d["min"]), np.array(d["max"]), d["target"]))
    return out


def _meets(lo, hi, box) -> bool:
    return bool(np.all(np.minimum(hi, box["max"]) - np.maximum(lo, box["min"]) > 1e-9))


def test_a_constraint_dropped_across_a_busy_street_is_cleared_and_kept_clear():
    """50 UAVs cross the street from west to east, 6 start in its middle (3 bound for a cell in
    there), 5 fly to destinations there; at 2 s a constraint closes the middle. Within 2 s no
    lease meets it, and from then on none does (those bound inside stop outside); leases never
    overlap; every UAV arrives or holds outside."""
    rng = np.random.default_rng(7)
    e = Engine(WORLD, POLICY)
    starts, dests = [], []
    c = WORLD.cell_centre(WORLD.key_to_index(WORLD.free_keys))
    for x0, x1 in ((-75, -35), (35, 75)):
        here = (
            (x0 < c[:, 0])
            & (c[:, 0] < x1)
            & (-64 < c[:, 1])
            & (c[:, 1] < -44)
            & (4 < c[:, 2])
            & (c[:, 2] < 30)
        )
        picked = rng.choice(WORLD.free_keys[here], 55, replace=False)  # (5 spare, for the "to" UAVs)
        (starts if x0 < 0 else dests).append(WORLD.key_to_index(picked))
    now = 1_000.0
    pos = {}
    for i, (a, b) in enumerate(zip(starts[0][:50], dests[0][:50], strict=True)):
        uav = f"u{i}"
        e.register(uav)
        e.set_destination(uav, WORLD.cell_centre(b).tolist())
        pos[uav] = WORLD.cell_centre(a).tolist()
    # UAVs already in the street's middle when it closes: a few start there
    centres = WORLD.cell_centre(WORLD.key_to_index(WORLD.free_keys))
    in_street = WORLD.free_keys[[_meets(c - 0.5, c + 0.5, STREET) for c in centres]]
    inside = WORLD.key_to_index(rng.choice(in_street, 9, replace=False))
    for i, cell in enumerate(inside[:6]):  # (half of them bound for a cell in there too)
        uav = f"in{i}"
        e.register(uav)
        e.set_destination(uav, WORLD.cell_centre(dests[0][i] if i % 2 else inside[6 + i // 2]).tolist())
        pos[uav] = WORLD.cell_centre(cell).tolist()
    # and some whose destinations the constraint will close (set before it): they must stop short
    for i, cell in enumerate(WORLD.key_to_index(rng.choice(in_street, 5, replace=False))):
        uav = f"to{i}"
        e.register(uav)
        e.set_destination(uav, WORLD.cell_centre(cell).tolist())
        pos[uav] = WORLD.cell_centre(starts[0][50 + i]).tolist()
    closed_at = None
    for k in range(400):
        for uav, p in pos.items():
            e.ingest(uav, p, [0.0, 0.0, 0.0], now, now=now)
        if k == 20:
            _book(e, now, box=STREET)
            closed_at = now
        e.step(now)
        valid = _valid_leases(e, now)
        for i in range(len(valid)):  # slow reference: every pair of valid leases
            for j in range(i + 1, len(valid)):
                (a, alo, ahi, _), (b, blo, bhi, _) = valid[i], valid[j]
                assert not np.all(np.minimum(ahi, bhi) - np.maximum(alo, blo) > 1e-9), (k, a, b)
        if closed_at is not None and now - closed_at >= 2.0 - 1e-9:
            meeting = [u for u, lo, hi, _ in valid if _meets(lo, hi, STREET)]
            assert not meeting, (k, meeting)
        for uav, _, _, target in valid:  # the fleet's contract: each ends the step at its target
            pos[uav] = target
        now = round(now + DT, 3)
    assert e.intrusions_total == 0 and e.violations_total == 0
    arrived = sum(e.uav_view(s, now)["state"] == "arrived" for s in e.slot_of.values())
    for uav, s in e.slot_of.items():
        v = e.uav_view(s, now)
        assert v["state"] in ("arrived", "active"), (uav, v["state"])
        assert not _meets(np.array(pos[uav]) - 0.5, np.array(pos[uav]) + 0.5, STREET), uav
    assert arrived >= 40, arrived  # (the street's sides stay open: most get through)


# --- the REST surface ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("constraints")) as s:
        yield s


BOX = {"box": {"min": [-30.0, -56.0, 0.0], "max": [30.0, -50.0, 34.0]}}


@pytest.mark.parametrize(
    ("body", "field", "words"),
    [
        ({"volume": {"box": {"min": [0, 0, 5], "max": [10, 10, 5]}}}, "volume.box", "not on z"),
        ({"volume": {"box": {"min": [500, 0, 0], "max": [510, 10, 5]}}}, "volume.box", "outside the world"),
        ({"volume": {"box": {"min": [-1e4, -1e4, -10], "max": [1e4, 1e4, 100]}}}, "volume", "whole world"),
        ({"volume": {"box": {"min": [0, 0, "1"], "max": [1, 1, 1]}}}, "volume.box.min.2", ""),
        (
            {
                "volume": {
                    "polygon": [
                        [60.1700, 24.9380],
                        [60.1705, 24.9390],
                        [60.1700, 24.9390],
                        [60.1705, 24.9380],
                    ],
                    "altitude": [30, 50],
                }
            },
            "volume.polygon",
            "crosses itself",
        ),  # fmt: skip
        (
            {
                "volume": {
                    "polygon": [[60.1700, 24.9380], [60.1705, 24.9390], [60.1700, 24.9390]],
                    "altitude": [50, 30],
                }
            },
            "volume.altitude",
            "upper",
        ),  # fmt: skip
        (
            {
                "volume": {
                    "polygon": [[60.1700, 24.9380], [60.1705, 24.9390], [60.1700, 24.9390]],
                    "altitude": [500, 600],
                }
            },
            "volume.altitude",
            "outside the world",
        ),  # fmt: skip
        (
            {"volume": BOX, "start": "2026-01-02T00:00:00Z", "end": "2026-01-01T00:00:00Z"},
            "end",
            "after start",
        ),
        ({"volume": BOX, "end": "2001-01-01T00:00:00Z"}, "end", "passed"),
        ({"volume": BOX, "start": "2026-01-02T00:00:00"}, "start", "timezone"),
        ({"volume": {"box": BOX["box"], "polygon": [[0, 0], [0, 1], [1, 1]]}}, "volume", "exactly one"),
    ],
)
def test_bad_constraints_get_422_naming_the_field_and_store_nothing(server, body, field, words):
    with server.client() as c:
        r = c.post("/v1/constraints", json={"id": "bad", "reason": "test", **body})
        assert r.status_code == 422, r.text
        fields = [d["field"] for d in r.json()["detail"]]
        assert any(f.startswith(field) for f in fields), (fields, r.text)
        assert words.lower() in r.text.lower(), r.text
        assert c.get("/v1/constraints/bad").status_code == 404


def test_constraint_lifecycle_destinations_tokens_and_audit(server):
    with server.client() as admin:
        r = admin.post("/v1/tokens", json={"scope": "operator", "name": "control room"})
        op_token, op_id = r.json()["token"], r.json()["id"]
        uav = admin.post("/v1/uavs", json={"id": "ct-uav"}).json()
    with server.client(op_token) as op, server.client(uav["token"]) as drone:
        assert (
            drone.post("/v1/constraints", json={"id": "x", "volume": BOX, "reason": "r"}).status_code == 403
        )
        r = op.post("/v1/constraints", json={"id": "street", "volume": BOX, "reason": "crane lift"})
        assert r.status_code == 201, r.text
        made = r.json()
        assert made["active"] and made["created_by"] == op_id and made["cells"] > 0
        assert made["geo"] is not None and len(made["geo"]["outline"]) == 4
        assert (
            op.post("/v1/constraints", json={"id": "street", "volume": BOX, "reason": "again"}).status_code
            == 409
        )
        # any token reads them (a bridge uploads them to its autopilot)
        assert [c["id"] for c in drone.get("/v1/constraints").json()["constraints"]] == ["street"]
        r = drone.put("/v1/uavs/ct-uav/destination", json={"position": [0.5, -53.5, 20.5]})
        assert r.status_code == 409 and "street" in r.json()["error"] and "crane lift" in r.json()["error"]
        assert (
            drone.put("/v1/uavs/ct-uav/destination", json={"position": [0.5, -60.5, 20.5]}).status_code == 200
        )
        v4d = drone.get("/v1/constraints/street/volume4d").json()
        assert v4d[0]["volume"]["outline_polygon"]["vertices"][0]["lat"] == pytest.approx(
            made["geo"]["outline"][0][0]
        )
        assert "street" in [c["id"] for c in op.get("/v1/airspace").json()["constraints"]]
        assert op.delete("/v1/constraints/street").json()["id"] == "street"
        assert op.delete("/v1/constraints/street").status_code == 404
        assert (
            drone.put("/v1/uavs/ct-uav/destination", json={"position": [0.5, -53.5, 20.5]}).status_code == 200
        )
        entries = op.get("/v1/audit", params={"count": 2}).json()["entries"]
        assert [(x["action"], x["target"], x["by"]) for x in entries] == [
            ("constraint.delete", "street", op_id), ("constraint.create", "street", op_id)
        ]  # fmt: skip
        assert drone.get("/v1/audit").status_code == 403


def test_constraints_survive_a_restart_on_redis(tmp_path, redis_url):  # noqa: F811
    with Server(tmp_path, redis_url=redis_url) as s, s.client() as c:
        assert c.post("/v1/constraints", json={"id": "kept", "volume": BOX, "reason": "r"}).status_code == 201
    with Server(tmp_path, redis_url=redis_url) as s, s.client() as c:
        assert [x["id"] for x in c.get("/v1/constraints").json()["constraints"]] == ["kept"]
        assert c.get("/v1/audit").json()["entries"][0]["target"] == "kept"
        assert httpx.get(s.url + "/readyz").status_code == 200


@pytest.mark.parametrize("kind", ["memory", "redis"])
def test_a_wiped_store_gets_the_constraints_back_with_the_registry(kind, redis_url):  # noqa: F811
    """The writer rewrites a store that came back empty from the service's memory: constraints
    included (``Service._registry``)."""
    import asyncio
    import secrets

    from service.store import Commit, MemoryStore
    from service.store.redis import RedisStore

    async def run() -> dict:
        store = MemoryStore() if kind == "memory" else RedisStore(redis_url, f"wiped-{secrets.token_hex(4)}:")
        await store.open()
        try:
            record = {"id": "kept", "reason": "r"}
            store.write(Commit(tick=5, registry=({}, {}), constraints={"kept": json.dumps(record)}), None)
            return (await store.load()).constraints
        finally:
            await store.close()

    assert {k: v if isinstance(v, dict) else json.loads(v) for k, v in asyncio.run(run()).items()} == {
        "kept": {"id": "kept", "reason": "r"}
    }


def test_the_policy_sees_a_constraint_as_it_would_a_building():
    """The observation's building features (potential differences, static mask) next to a box
    constraint equal those next to a building of the same box (slow reference: another world)."""
    from airspace.params import DEFAULT_PARAMS

    box = np.array([[6.0, 4.0, 0.0], [9.0, 7.0, 5.0]])
    bare = World([0, 0, 0], [20, 16, 10], 1.0)
    built = World([0, 0, 0], [20, 16, 10], 1.0, buildings=[box])
    c = Closures(bare)
    c.update({"box": Volume.box(box[0], box[1])})
    cells = np.array([[i, j, k] for i in range(0, 20, 2) for j in range(0, 16, 3) for k in (0, 4, 8)])
    cells = cells[~built.blocked[built.key(cells)]]
    got = bare.move_potential[bare.key(cells)] + c.potential_differences(
        bare.key(cells), DEFAULT_PARAMS.apf_radius
    )
    want = built.move_potential[built.key(cells)]
    np.testing.assert_allclose(got, want, atol=1e-6)
    # and the moves into it are masked as moves into the building are
    closed_move = c.closed(bare.key(cells)[:, None] + bare.action_offsets)
    off_table = ~bare.move_mask[bare.key(cells)] | closed_move  # (the world's edge, and the constraint)
    np.testing.assert_array_equal(off_table[:, 1:], ~built.move_mask[built.key(cells)][:, 1:])
