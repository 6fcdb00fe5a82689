"""``pharos serve --zone-size``: instances of one zoned airspace as real processes on a Redis of
their own, and the parts of ``service.zoned`` that need none.

What only real processes show: a UAV registered through one instance, its socket on another and
its zone ticked by a third party's thread gets its leases; tokens and the registry reach every
instance; an instance killed with -9 has its zones taken over while the UAVs on its sockets move
to the survivor, with no overlapping leases and no UAV lost. How fast is the benchmark's to print
(``pharos bench zoned-serve``), never asserted here."""

from __future__ import annotations

import asyncio
import json
import math
import time
import uuid

import httpx
import numpy as np
import pytest
import websockets
from redis_server import redis_url  # noqa: F401  (fixture)
from websockets.sync.client import connect

from airspace.leases import Tiling
from loadgen.zoned_serve import run_zoned_serve
from service.runtime import load_world
from service.settings import DEFAULT_MAP
from service.zone_mirror import ROW_TICKS, Mirror, SharedTokens
from service.zoned import ZonedService

TTL_MS = 1500  # (well above a stall of a busy machine; see test_zone_nodes)
ZONE_M = 40.0


def test_an_instance_killed_has_its_zones_and_sockets_taken_over():
    lines: list[str] = []
    run = run_zoned_serve(instances=2, uavs=12, seconds=11.0, kill_at=4.0, ttl_ms=TTL_MS, zone_size=ZONE_M,
                          seed=5, lost_after_s=3.0, echo=lines.append)  # fmt: skip
    report = asyncio.run(run)
    print("\n".join(lines))
    assert not report.failures(), "\n".join(lines)
    assert report.victim_zones, "the killed instance ticked no zone: the test tested nothing"


@pytest.fixture
def two_instances(tmp_path, redis_url):  # noqa: F811
    from service_server import Server

    prefix = f"zoned-{uuid.uuid4().hex[:8]}:"
    zoned = {"redis_url": redis_url, "redis_prefix": prefix, "zone_size": ZONE_M, "zone_ttl_ms": TTL_MS,
             "supervise": "false"}  # fmt: skip
    servers = [Server(tmp_path, instance_id=f"i{k}", **zoned) for k in range(2)]
    try:
        for s in servers:
            s.start()
        with servers[0].client() as c:  # the zones split in two fair shares (the first to start
            deadline = time.monotonic() + 30  # takes them all, then hands half back, one a tick)

            def shares() -> list[str | None]:
                return sorted((z["owner"] for z in c.get("/v1/zones").json()), key=str)

            while shares() != ["i0"] * 8 + ["i1"] * 8:
                assert time.monotonic() < deadline, f"the zones not split in 30 s: {shares()}"
                time.sleep(0.1)
        yield servers
    finally:
        for s in servers:
            s.stop()


def _cell_in(world, tiling: Tiling, zone: str, rng) -> list[float]:
    """A free cell's centre at flying height in ``zone``."""
    c = world.cell_centre(world.key_to_index(world.destination_keys))
    keys = world.destination_keys[(c[:, 2] > 18) & (c[:, 2] < 30)]
    cells = world.key_to_index(keys)
    mine = [
        k
        for k, cell in zip(keys.tolist(), cells, strict=True)
        if tiling.name(int(tiling.zone_of_cells(cell))) == zone
    ]
    return world.cell_centre(world.key_to_index(np.array([rng.choice(mine)]))[0]).tolist()


def test_any_instance_serves_a_uav_whose_zone_another_ticks(two_instances):
    a, b = two_instances
    world = load_world(DEFAULT_MAP)
    tiling = Tiling(world, ZONE_M)
    rng = np.random.default_rng(2)
    with a.client() as ca, b.client() as cb:
        owners = {z["zone"]: z["owner"] for z in ca.get("/v1/zones").json()}
        assert set(owners.values()) == {"i0", "i1"}, owners
        a_zone = next(z for z, o in owners.items() if o == "i0")
        b_zone = next(z for z, o in owners.items() if o == "i1")
        start, goal = _cell_in(world, tiling, a_zone, rng), _cell_in(world, tiling, b_zone, rng)
        # registered through B, in a zone A ticks, bound for one B ticks
        r = cb.post(
            "/v1/uavs", json={"id": "far", "position": {"position": start}, "destination": {"position": goal}}
        )
        assert r.status_code == 201, r.text
        token = r.json()["token"]
        with connect(b.url.replace("http", "ws") + f"/v1/uavs/far/ws?access_token={token}") as ws:
            ws.send(json.dumps({"position": start, "velocity": [0, 0, 0]}))
            leases = []
            deadline = time.monotonic() + 20
            while len(leases) < 30 and time.monotonic() < deadline:
                msg = json.loads(ws.recv(timeout=5))
                assert msg["type"] == "lease", msg
                leases.append(msg)
                ws.send(
                    json.dumps(
                        {"position": msg["target"], "velocity": [0, 0, 0], "lease_version": msg["version"]}
                    )
                )
            assert len(leases) >= 30, f"{len(leases)} leases in 20 s"
            assert all(x["tick"] < y["tick"] for x, y in zip(leases, leases[1:], strict=False))

            def fly(n: int) -> list[dict]:  # (the next n leases, each flown and acknowledged)
                got = []
                for _ in range(n):
                    msg = json.loads(ws.recv(timeout=5))
                    got.append(msg)
                    ws.send(json.dumps({"position": msg["target"], "velocity": [0, 0, 0],
                                        "lease_version": msg["version"]}))  # fmt: skip
                return got

            # an operator's controls through A reach the owner, whichever instance it is
            assert ca.put("/v1/uavs/far/priority", json={"priority": 7}).json()["priority"] == 7
            held = ca.post("/v1/commands", json={"command": "hold", "uavs": ["far"]})
            assert held.status_code == 200 and held.json()["uavs"] == ["far"], held.text
            deadline = time.monotonic() + 10
            while (view := cb.get("/v1/uavs/far").json())["state"] != "held":
                assert time.monotonic() < deadline, view
                fly(1)
            assert view["command"] == "hold" and view["priority"] == 7
            assert {x["action"] for x in fly(5)} == {"hover"}
            assert cb.post("/v1/commands", json={"command": "resume", "all": True}).json()["uavs"] == ["far"]
            deadline = time.monotonic() + 10
            while (view := ca.get("/v1/uavs/far").json())["state"] == "held":
                assert time.monotonic() < deadline, view
                fly(1)
            assert view["command"] is None
            # a constraint made through A around the UAV: B lists it, the owner makes the UAV leave
            here = fly(1)[-1]["target"]
            box = {"box": {"min": [here[0] - 2.5, here[1] - 2.5, here[2] - 1.5],
                           "max": [here[0] + 2.5, here[1] + 2.5, here[2] + 1.5]}}  # fmt: skip
            made = ca.post("/v1/constraints", json={"id": "crane", "volume": box, "reason": "crane lift"})
            assert made.status_code == 201 and made.json()["active"], made.text
            lo, hi = np.array(box["box"]["min"]), np.array(box["box"]["max"])
            deadline = time.monotonic() + 10
            while np.all((lo <= (at := np.array(fly(1)[-1]["target"]))) & (at <= hi)):
                assert time.monotonic() < deadline, "the UAV did not leave the constraint in 10 s"
            assert not any(np.all((lo <= x["target"]) & (np.array(x["target"]) <= hi)) for x in fly(10))
            assert [c["id"] for c in cb.get("/v1/constraints").json()["constraints"]] == ["crane"]
            deadline = time.monotonic() + 10  # (each instance's engine closes it)
            while (
                closing := [i["constraints"] for i in ca.get("/v1/metrics").json()["instances"].values()]
            ) != [1, 1]:
                assert time.monotonic() < deadline, closing
                fly(1)
            inside = cb.put("/v1/uavs/far/destination", json={"position": here})
            assert inside.status_code == 409 and "crane" in inside.text, inside.text
            assert cb.delete("/v1/constraints/crane").status_code == 200
            deadline = time.monotonic() + 5
            while ca.get("/v1/constraints").json()["constraints"]:
                assert time.monotonic() < deadline, "A still lists the constraint deleted through B"
                time.sleep(0.1)
            assert cb.put("/v1/uavs/far/destination", json={"position": goal}).status_code == 200
            # the lease log of every zone, merged by tick, paged; the lease as a Volume4D
            log = ca.get("/v1/leases/log", params={"count": 5})
            ticks = [e["tick"] for e in log.json()]
            assert ticks == list(range(ticks[0], ticks[0] + 5)), ticks
            assert any([x["uav_id"] for x in e["leases"]] == ["far"] for e in log.json()), log.text
            assert all(x["uav_id"] == "far" for e in log.json() for x in e["leases"]), log.text
            older = ca.get(log.headers["link"].split(">")[0].lstrip("<"))
            assert [e["tick"] for e in older.json()] == list(range(ticks[0] - 5, ticks[0]))
            with b.client(token) as own:
                v4d = own.get("/v1/uavs/far/lease/volume4d")
                assert v4d.status_code == 200 and v4d.json()["volume"]["outline_polygon"], v4d.text
            audit = [e["action"] for e in cb.get("/v1/audit").json()["entries"]]
            assert audit[:5] == ["constraint.delete", "constraint.create", "command.resume", "command.hold",
                                 "uav.priority"], audit  # fmt: skip
            # its token (made by B) opens A, which knows the UAV, its lease and where it is
            with a.client(token) as own:
                lease = own.get("/v1/uavs/far/lease")
                assert lease.status_code == 200, lease.text
                assert lease.json()["tick"] >= leases[0]["tick"]
            deadline = time.monotonic() + 5
            while (view := ca.get("/v1/uavs/far").json())["state"] == "pending":
                assert time.monotonic() < deadline, view
                time.sleep(0.1)
            assert view["lease"] is not None and view["destination"] is not None
            air = ca.get("/v1/airspace").json()
            assert [u["id"] for u in air["uavs"]] == ["far"] and air["metrics"]["zones"][
                "count"
            ] == tiling.count
            assert air["metrics"]["zones"]["unowned"] == []
            # bad input gets a 4xx naming the problem, on a zoned instance too
            with b.client(token) as own:
                nan = own.post("/v1/uavs/far/telemetry", content='{"position": [NaN, 0, 20]}',
                               headers={"content-type": "application/json"})  # fmt: skip
                assert nan.status_code == 422, nan.text
                out = own.post("/v1/uavs/far/telemetry", json={"position": [1e6, 0, 20]})
                assert out.status_code == 422 and "outside the world" in out.text
                old = own.post("/v1/uavs/far/telemetry", json={"position": start, "t": 1.0})
                assert old.status_code == 409 and "older" in old.text, old.text
                other = own.get("/v1/uavs/someone/lease")
                assert other.status_code == 403
                assert own.get("/v1/constraints").status_code == 200  # (any token reads them)
            assert cb.get("/v1/uavs/nobody").status_code == 404
            assert (
                httpx.get(a.url + "/v1/uavs/far", headers={"authorization": "Bearer wrong"}).status_code
                == 401
            )
            assert ca.post("/v1/uavs", json={"id": "far"}).status_code == 409
            # a feed token made on A posts pedestrians through B: both list them, A's owner counts them
            feed = ca.post("/v1/tokens", json={"scope": "feed", "name": "street"}).json()
            assert feed["id"] in [t["id"] for t in cb.get("/v1/tokens").json()]
            walkers = {"pedestrians": [{"id": "w1", "position": start[:2], "velocity": [0.5, 0]}], "ttl": 30}
            with b.client(feed["token"]) as street:
                posted = street.post("/v1/pedestrians", json=walkers)
                assert posted.status_code == 200 and posted.json()["accepted"] == 1, posted.text
                assert street.post("/v1/pedestrians", json={**walkers, "ttl": 1e6}).status_code == 422
                assert street.get("/v1/uavs/far").status_code == 403
            deadline = time.monotonic() + 10
            while [h["id"] for h in ca.get("/v1/pedestrians").json()] != [f"{feed['id']}/w1"]:
                assert time.monotonic() < deadline, ca.get("/v1/pedestrians").text
                time.sleep(0.1)
            assert ca.get("/v1/airspace").json()["metrics"]["humans"] == 1
            deadline = time.monotonic() + 10  # (and each instance's engine has it: their UAVs fear it)
            while [i["humans"] for i in ca.get("/v1/metrics").json()["instances"].values()] != [1, 1]:
                assert time.monotonic() < deadline, ca.get("/v1/metrics").json()["instances"]
                time.sleep(0.1)
            assert cb.delete(f"/v1/tokens/{feed['id']}").status_code == 204  # (revoked through B)
            deadline = time.monotonic() + 5
            revoked = {"authorization": f"Bearer {feed['token']}"}
            while httpx.post(a.url + "/v1/pedestrians", json=walkers, headers=revoked).status_code != 401:
                assert time.monotonic() < deadline, "the revoked feed token still opens A"
                time.sleep(0.1)
            assert cb.delete(f"/v1/tokens/{feed['id']}").status_code == 404
            # deregistered through A: its socket on B closes, its token opens nothing
            assert ca.delete("/v1/uavs/far").status_code == 204
            with pytest.raises(websockets.ConnectionClosed) as closed:
                for _ in range(100):
                    ws.recv(timeout=5)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 4410
        deadline = time.monotonic() + 5
        while (
            r := httpx.get(b.url + "/v1/uavs/far/lease", headers={"authorization": f"Bearer {token}"})
        ).status_code != 401:
            assert time.monotonic() < deadline, r.text
            time.sleep(0.1)
        assert cb.get("/v1/uavs/far").status_code == 404
        prom = ca.get("/metrics").text
        assert 'pharos_zones{state="unowned"} 0.0' in prom and "pharos_zones_held" in prom


def _rows(instance: str, tick: int, ids: list[str], at: float, zones=("0.0",)) -> dict:
    row = [1.0, 2.0, 3.0, 0, 0, 0, 0.5, 1.5, 2.5, 1.5, 2.5, 3.5, 7, math.nan, math.nan, math.nan, 0.1, 0]
    row = [None if isinstance(v, float) and math.isnan(v) else v for v in row]
    n = len(ids)
    return {"instance": instance, "tick": tick, "time": at, "zones": list(zones), "metrics": {"conflicts": 0},
            "ids": ids, "state": ["active"] * n, "kind": ["normal"] * n, "rows": [row] * n}  # fmt: skip


def test_the_mirror_keeps_a_silent_instances_uavs_and_drops_those_that_left():
    world = load_world(DEFAULT_MAP)
    m = Mirror(Tiling(world, ZONE_M))
    m.heard_rows(_rows("i0", 100, ["a", "b"], 10.0))
    m.heard_rows(_rows("i1", 100, ["c"], 10.0, zones=("1.0",)))
    # i0 goes on without b (handed to i1 at 101): b stays until i0 has ticked ROW_TICKS without it
    m.heard_rows(_rows("i1", 101, ["c", "b"], 10.1, zones=("1.0",)))
    for t in range(101, 100 + ROW_TICKS + 1):
        m.heard_rows(_rows("i0", t, ["a"], 10.0 + (t - 100) / 10))
    assert set(m.rows) == {"a", "b", "c"} and m.rows["b"][1] == "i1"  # (i1 reports it now)
    # i1 falls silent: its UAVs stay (their zone has no owner ticking: they hold), and show it
    m.owners = {"0.0": "i0", "1.0": "i1", "2.0": None}
    heard_i0 = m.instances["i0"][1]
    m.instances["i1"] = (*m.instances["i1"][:1], heard_i0 - 3.0, *m.instances["i1"][2:])
    assert m.silent(heard_i0, after=0.5) == {"1.0": "i1"}
    assert m.unowned() == ["2.0"]
    for t in range(100 + ROW_TICKS + 1, 130):
        m.heard_rows(_rows("i0", t, ["a"], 10.0 + (t - 100) / 10))
    assert set(m.rows) == {"a", "b", "c"}
    ids = list(m.slot_of)
    cols, state, kind = m.uav_columns(np.arange(len(ids)), now=20.0)
    assert cols.shape == (3, 18) and np.isnan(cols[0, 13]) and state == ["active"] * 3
    # a lease older than the one held (an instance late with a tick) does not replace it
    lease = {"uav_id": "a", "tick": 50, "target": [0.0, 0.0, 20.5], "version": 9}
    assert m.heard_leases([lease]) == [lease]
    assert m.heard_leases([{**lease, "tick": 49}]) == [] and m.leases["a"]["tick"] == 50
    m.drop("a")
    assert "a" not in m.rows and "a" not in m.leases


def test_a_token_made_by_one_instance_opens_another_until_revoked(redis_url):  # noqa: F811
    import redis

    client = redis.Redis.from_url(redis_url)
    prefix = f"tokens-{uuid.uuid4().hex[:8]}:"
    one, two = (SharedTokens(None, client, prefix, prefix + "control") for _ in range(2))
    token, rec = one.create("uav", "u1", name="uav u1")
    one.put(rec)
    assert one.authenticate(token).uav_id == "u1"
    assert two.authenticate(token) is not None  # (looked up in the store once, then known)
    assert two.authenticate("pharos_unknown") is None
    one.drop(rec)
    assert one.authenticate(token) is None
    assert two.forget_hash(rec["hash"]) is not None  # (what the control message does there)
    assert two.authenticate(token) is None


class FlakyStore:
    """The store's one call the posting queue makes, on a network that fails ``fails`` times."""

    def __init__(self, fails: int):
        self.fails, self.got = fails, []

    def post_many(self, batch):
        if self.fails:
            self.fails -= 1
            from service.store.base import StoreError

            raise StoreError("connection refused")
        self.got.append({z: list(m) for z, m in batch.items()})


def _queue(store: FlakyStore) -> ZonedService:
    """A zoned instance's posting queue alone (no Redis, no tick), on the running loop."""
    svc = ZonedService.__new__(ZonedService)
    svc.store, svc._loop = store, asyncio.get_running_loop()
    svc._outbox, svc._waiters, svc._queued, svc._posting = {}, [], 0, asyncio.Event()
    svc.posted_total = svc.post_failures = svc.dropped_total = 0
    return svc


def test_messages_the_store_refused_are_sent_again_in_order_and_past_the_cap_the_oldest_dropped(monkeypatch):
    """The posting queue on a store that fails twice, then answers: nothing is lost (a
    registration placed its UAV already), order is kept, a waiting request is told."""
    import service.zoned as zoned
    from service.store.base import StoreError

    async def run() -> ZonedService:
        svc = _queue(FlakyStore(2))
        flusher = asyncio.create_task(svc._flush())
        first = svc._post("0.0", {"type": "register", "id": "a"})
        svc._post("0.0", {"type": "telemetry", "id": "a", "t": 1})
        with pytest.raises(StoreError):
            await first
        svc._post("1.0", {"type": "telemetry", "id": "b", "t": 1})
        last = svc._post("0.0", {"type": "telemetry", "id": "a", "t": 2})
        with pytest.raises(StoreError):  # (the second failure: its request is told too)
            await last
        after = svc._post("0.0", {"type": "telemetry", "id": "a", "t": 3})
        await asyncio.wait_for(after, 5)  # (the third try: everything queued goes)
        flusher.cancel()
        return svc

    svc = asyncio.run(run())
    got = svc.store.got
    sent = {z: [json.loads(m) for b in got for m in b.get(z, [])] for z in ("0.0", "1.0")}
    assert [(m["type"], m.get("t")) for m in sent["0.0"]] == [
        ("register", None),
        ("telemetry", 1),
        ("telemetry", 2),
        ("telemetry", 3),
    ]
    assert [m["id"] for m in sent["1.0"]] == ["b"]
    assert svc.post_failures == 2 and svc.posted_total == 5 and svc._queued == 0 and svc.dropped_total == 0
    monkeypatch.setattr(zoned, "OUTBOX_MAX", 2)

    async def capped() -> ZonedService:
        svc = _queue(FlakyStore(10**9))
        flusher = asyncio.create_task(svc._flush())
        for t in range(5):
            svc._post("0.0", {"type": "telemetry", "id": "a", "t": t})
        while svc.post_failures < 2:
            await asyncio.sleep(0.01)
        flusher.cancel()
        return svc

    svc = asyncio.run(capped())
    assert svc.dropped_total == 3 and [json.loads(m)["t"] for m in svc._outbox["0.0"]] == [3, 4]


def test_an_instance_whose_redis_stops_answering_says_why_and_takes_its_zones_back(tmp_path):
    """Redis frozen (SIGSTOP) under one zoned instance: /readyz answers 503 naming the store and
    that its zones' UAVs hold; once Redis answers again, the instance holds every zone again."""
    import os
    import signal

    from redis_server import redis_server
    from service_server import Server

    with redis_server() as redis:
        zoned = Server(tmp_path, redis_url=redis.url, zone_size=ZONE_M, zone_ttl_ms=TTL_MS, supervise="false",
                       instance_id="alone", redis_commit_timeout=0.5)  # fmt: skip
        with zoned:
            count = Tiling(load_world(DEFAULT_MAP), ZONE_M).count

            def held() -> bool:
                r = httpx.get(zoned.url + "/readyz", timeout=5)
                return r.status_code == 200 and len(r.json()["zones"]) == count

            _until(held, 30, "the instance holding every zone")
            os.kill(redis.process.pid, signal.SIGSTOP)
            try:
                said = []

                def degraded() -> bool:
                    r = httpx.get(zoned.url + "/readyz", timeout=5)
                    said.append(r.text)
                    return r.status_code == 503 and "store unreachable" in r.text

                _until(degraded, 30, lambda: f"/readyz saying the store is away (it said {said[-1:]})")
                assert "hold" in said[-1], said[-1]
            finally:
                os.kill(redis.process.pid, signal.SIGCONT)
            _until(held, 30, "the instance holding every zone again")


def _until(check, seconds: float, what) -> None:
    """Poll ``check`` (``seconds`` bound a hang, never how fast it must be)."""
    deadline = time.monotonic() + seconds
    while not check():
        assert time.monotonic() < deadline, f"{seconds:g} s without {what() if callable(what) else what}"
        time.sleep(0.1)


def test_a_revocation_whose_notice_was_lost_is_made_good_by_reading_the_tokens_again(redis_url):  # noqa: F811
    """Pub/sub delivers at most once: an instance that missed a revocation still knows the token
    until it reads the store's tokens again (``SharedTokens.replace``, at every resync)."""
    import redis

    client = redis.Redis.from_url(redis_url)
    prefix = f"resync-{uuid.uuid4().hex[:8]}:"
    here, there = (SharedTokens(None, client, prefix, prefix + "control") for _ in range(2))
    token, rec = here.create("feed", None, name="street")
    here.put(rec)
    assert there.authenticate(token) is not None
    here.drop(rec)  # (its notice never reaches ``there``)
    assert there.authenticate(token) is not None
    gone = there.replace(there.stored())
    assert [r["id"] for r in gone] == [rec["id"]] and there.authenticate(token) is None


def test_two_instances_changing_one_uav_keep_both_changes(redis_url):  # noqa: F811
    """A registry record's fields change in one step in the store (``_MERGE``): a priority set
    through one instance and a destination through another, from stale copies, are both kept;
    a UAV gone meanwhile is not written back."""
    import redis

    from service.zoned import _MERGE

    client = redis.Redis.from_url(redis_url)
    key = f"merge-{uuid.uuid4().hex[:8]}:uavs"
    client.hset(key, "u1", json.dumps({"id": "u1", "priority": 0, "destination": None}))
    merge = client.register_script(_MERGE)
    merge(keys=[key], args=[json.dumps({"u1": {"priority": 7}})])
    got = merge(
        keys=[key], args=[json.dumps({"u1": {"destination": [1.5, 2.5, 20.5]}, "gone": {"priority": 1}})]
    )
    assert [json.loads(t)["id"] for t in got] == ["u1"] and not client.hexists(key, "gone")
    assert json.loads(client.hget(key, "u1")) == {"id": "u1", "priority": 7, "destination": [1.5, 2.5, 20.5]}
