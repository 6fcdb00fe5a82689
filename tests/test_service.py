"""The service end to end: a real ``pharos serve`` process on loopback (and a real, throwaway Redis
for the restart test), driven over HTTP and WebSocket."""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest
from redis_server import redis_url  # noqa: F401  (fixture)
from service_server import ROOT, Server
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

TICK_MS = 50
WAIT = 60.0
"""Seconds that bound a wait for something that must happen (a hang), never how fast it does."""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("svc"), tick_ms=TICK_MS, stale_ticks=4) as s:
        yield s


def register(admin: httpx.Client, uav: str, dest: list[float] | None = None) -> str:
    body = {"id": uav} | ({"destination": {"position": dest}} if dest else {})
    r = admin.post("/v1/uavs", json=body)
    assert r.status_code == 201, r.text
    return r.json()["token"]


def disjoint(a: dict, b: dict) -> bool:
    """Slow reference: two cuboids share no interior."""
    return any(min(a["max"][i], b["max"][i]) - max(a["min"][i], b["min"][i]) <= 1e-9 for i in range(3))


def inside(p: list[float], lease: dict) -> bool:
    return all(lease["min"][i] - 1e-9 <= p[i] <= lease["max"][i] + 1e-9 for i in range(3))


def wait_until(check, what: str, period: float = TICK_MS / 4000):
    """Poll ``check`` until it is true (``WAIT`` bounds a hang only)."""
    deadline = time.monotonic() + WAIT
    while not (value := check()):
        assert time.monotonic() < deadline, f"no {what} in {WAIT} s"
        time.sleep(period)
    return value


def wait_ticks(admin: httpx.Client, n: int) -> int:
    start = admin.get("/v1/metrics").json()["tick"]
    return wait_until(lambda: (t := admin.get("/v1/metrics").json()["tick"]) >= start + n and t, f"{n} ticks")


def ws_until(ws, check, what: str) -> dict:
    """Messages from ``ws`` until ``check(message)`` is true; that message (``WAIT`` bounds a hang)."""
    deadline = time.monotonic() + WAIT
    while not check(msg := json.loads(ws.recv(timeout=WAIT))):
        assert time.monotonic() < deadline, f"no {what} in {WAIT} s"
    return msg


def test_collision_course_gets_disjoint_leases_every_tick(server):
    admin = server.client()
    pos = {"a": [-8.0, 0.0, 28.0], "b": [8.0, 0.0, 28.0]}
    clients = {u: server.client(register(admin, u, pos["b" if u == "a" else "a"])) for u in pos}
    for u, c in clients.items():
        assert c.post(f"/v1/uavs/{u}/telemetry", json={"position": pos[u]}).status_code == 204
    first = wait_ticks(admin, 1)
    seen = {u: 0 for u in pos}
    held: dict[str, dict | None] = {u: None for u in pos}
    arrived = set()
    log: dict[int, dict] = {}
    asked = time.monotonic() - WAIT

    def page() -> None:  # the log answers at most 1,000 ticks: page through it while they fly
        nonlocal asked
        now = time.monotonic()
        count = int(min(1000, (now - asked) * 1000 / TICK_MS + 10))
        asked = now
        log.update((e["tick"], e) for e in admin.get("/v1/leases/log", params={"count": count}).json())

    page()
    deadline = time.monotonic() + 2 * WAIT  # bounds a hang only
    while len(arrived) < 2 and time.monotonic() < deadline:
        page()
        for u, c in clients.items():
            lease = c.get(f"/v1/uavs/{u}/lease").json()
            if lease["tick"] > seen[u]:  # fly to the far cell of each new lease, report there
                # it is inside this lease, or (a polling client that missed one) the one it held
                assert inside(pos[u], lease) or (held[u] and inside(pos[u], held[u])), f"{u} told elsewhere"
                seen[u], held[u] = lease["tick"], lease
                pos[u] = lease["target"]
                assert c.post(f"/v1/uavs/{u}/telemetry", json={"position": pos[u]}).status_code == 204
            if c.get(f"/v1/uavs/{u}").json()["state"] == "arrived":
                arrived.add(u)
        time.sleep(TICK_MS / 5000)
    assert arrived == {"a", "b"}, f"not both arrived: {pos}"
    last = wait_ticks(admin, 1)
    page()
    log = [e for t, e in sorted(log.items()) if first <= t <= last]
    ticks = [e["tick"] for e in log]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), "a tick is missing from the lease log"
    assert ticks[0] == first and ticks[-1] == last
    for entry in log:
        by_uav = {x["uav_id"]: x for x in entry["leases"]}
        assert set(by_uav) == {"a", "b"}, f"tick {entry['tick']} did not lease both"
        assert disjoint(by_uav["a"], by_uav["b"]), f"tick {entry['tick']}: leases overlap"
    # leases of consecutive ticks are valid together for a moment: those are disjoint too
    for prev, cur in zip(log, log[1:], strict=False):
        p = {x["uav_id"]: x for x in prev["leases"]}
        c = {x["uav_id"]: x for x in cur["leases"]}
        assert disjoint(p["a"], c["b"]) and disjoint(p["b"], c["a"])
    m = admin.get("/v1/metrics").json()
    assert m["conflicts_total"] == 0 and m["violations_total"] == 0
    for u in pos:
        admin.delete(f"/v1/uavs/{u}")


def test_stale_uav_gets_a_contingency_lease(server):
    admin = server.client()
    token = register(admin, "quiet")
    c = server.client(token)
    assert c.post("/v1/uavs/quiet/telemetry", json={"position": [20.0, 20.0, 30.0]}).status_code == 204
    wait_ticks(admin, 1)
    normal = c.get("/v1/uavs/quiet/lease").json()
    assert normal["kind"] == "normal"
    tick = wait_ticks(admin, 4 + 3)  # stale after 4 ticks; the volume grows a cell per tick
    lease = c.get("/v1/uavs/quiet/lease").json()
    view = admin.get("/v1/uavs/quiet").json()
    assert view["state"] == "stale" and lease["kind"] == "contingency"
    assert all(lease["min"][i] < normal["min"][i] and lease["max"][i] > normal["max"][i] for i in range(3))
    assert lease["tick"] >= tick  # issued again every tick, not left to lapse
    # it reports again: back to normal
    kind, deadline = None, time.monotonic() + WAIT
    while kind != "normal" and time.monotonic() < deadline:
        assert c.post("/v1/uavs/quiet/telemetry", json={"position": [20.0, 20.0, 30.0]}).status_code == 204
        time.sleep(TICK_MS / 1000)
        kind = c.get("/v1/uavs/quiet/lease").json()["kind"]
    assert kind == "normal"
    admin.delete("/v1/uavs/quiet")


def _state(admin: httpx.Client, uav: str) -> tuple:
    v = admin.get(f"/v1/uavs/{uav}").json()
    m = admin.get("/v1/metrics").json()
    return v["position"], v["velocity"], v["destination"], m["telemetry_total"]


def test_bad_inputs_get_4xx_naming_the_problem_and_change_nothing(server):
    admin = server.client()
    tok_a = register(admin, "good", [10.0, 10.0, 30.0])
    tok_b = register(admin, "other")
    feed = admin.post("/v1/tokens", json={"scope": "feed"}).json()["token"]
    a = server.client(tok_a)
    assert (
        a.post(
            "/v1/uavs/good/telemetry", json={"position": [0.0, 0.0, 30.0], "velocity": [1.0, 0, 0]}
        ).status_code
        == 204
    )
    before = _state(admin, "good")
    building = [-72.0, -18.0, 5.0]  # inside relation/1688821 (see the map)
    raw = {"content-type": "application/json"}
    cases = [
        (a, "/v1/uavs/good/telemetry", '{"position": [NaN, 0, 30]}', 422, "position.0"),
        (a, "/v1/uavs/good/telemetry", '{"position": [Infinity, 0, 30]}', 422, "position.0"),
        (a, "/v1/uavs/good/telemetry", '{"position": [1e999, 0, 30]}', 422, "position.0"),
        (a, "/v1/uavs/good/telemetry", {"position": [0, 0, -5]}, 422, "position"),
        (a, "/v1/uavs/good/telemetry", {"position": [500.0, 0, 30]}, 422, "position"),
        (a, "/v1/uavs/good/telemetry", {"position": building}, 422, "position"),
        (a, "/v1/uavs/good/telemetry", {"position": ["0", 0, 30]}, 422, "position.0"),
        (a, "/v1/uavs/good/telemetry", {"position": [0, 0]}, 422, "position"),
        (a, "/v1/uavs/good/telemetry", {"position": [0, 0, 30], "velocity": [90, 0, 0]}, 422, "velocity"),
        (a, "/v1/uavs/good/telemetry", {"position": [0, 0, 30], "t": time.time() + 3600}, 422, "t"),
        (a, "/v1/uavs/good/telemetry", {"position": [0, 0, 30], "t": 1.0}, 409, "t"),
        (a, "/v1/uavs/good/telemetry", {"position": [0, 0, 30], "wind": 3}, 422, "wind"),
        *[
            (a, "/v1/uavs/good/telemetry", {"position": [0, 0, 30], "lease_version": v}, 422, "lease_version")
            for v in (10**6, -1, "1", True)  # never issued, negative, a string, a bool
        ],
        (a, "/v1/uavs/good/telemetry", "[1, 2, 3]", 422, "body"),
        (a, "/v1/uavs/good/telemetry", "{not json", 422, "body"),
        (a, "/v1/uavs/ghost/telemetry", {"position": [0, 0, 30]}, 403, None),  # not its UAV
        (admin, "/v1/uavs/ghost/telemetry", {"position": [0, 0, 30]}, 404, "uav_id"),
        (server.client(tok_b), "/v1/uavs/good/telemetry", {"position": [1.0, 0, 30]}, 403, None),
        (server.client("pharos_wrong"), "/v1/uavs/good/telemetry", {"position": [1.0, 0, 30]}, 401, None),
        (server.client(feed), "/v1/uavs/good/telemetry", {"position": [1.0, 0, 30]}, 403, None),
        (a, "/v1/pedestrians", {"pedestrians": []}, 403, None),
        (a, "/v1/uavs/good/telemetry", "x" * 10_000_000, 413, None),
        (
            server.client(feed),
            "/v1/pedestrians",
            {"pedestrians": [{"id": "p", "position": [900.0, 0]}]},
            422,
            "pedestrians.0.position",
        ),  # fmt: skip
        (admin, "/v1/uavs", {"id": "good"}, 409, "id"),
        (admin, "/v1/uavs", {"id": "bad id with spaces"}, 422, "id"),
    ]
    for client, path, body, status, field in cases:
        if isinstance(body, str):
            r = client.post(path, content=body, headers=raw)
        else:
            r = client.post(path, json=body)
        assert r.status_code == status, (path, body if len(str(body)) < 200 else "<big>", r.text)
        err = r.json()
        assert err["error"], r.text
        if field is not None:
            assert field in [d["field"] for d in err["detail"]], (body, err)
    r = httpx.post(server.url + "/v1/uavs/good/telemetry", json={"position": [1.0, 0, 30]})
    assert r.status_code == 401 and "bearer" in r.json()["error"].lower()
    assert _state(admin, "good") == before

    # a chunked body with no Content-Length is cut off too
    def chunks():
        for _ in range(200):
            yield b" " * 65536

    r = a.post("/v1/uavs/good/telemetry", content=chunks(), headers=raw)
    assert r.status_code == 413
    assert _state(admin, "good") == before
    for u in ("good", "other"):
        admin.delete(f"/v1/uavs/{u}")


def test_sockets_uav_stream_and_operator_stream(server):
    admin = server.client()
    token = register(admin, "ws1", [30.0, 30.0, 30.0])
    url = server.url.replace("http", "ws")
    with connect(f"{url}/v1/uavs/ws1/ws", additional_headers={"Authorization": f"Bearer {token}"}) as ws:
        ws.send(json.dumps({"position": [25.0, 30.0, 30.0]}))
        ticks = []
        pos = [25.0, 30.0, 30.0]
        for _ in range(6):
            msg = json.loads(ws.recv(timeout=WAIT))
            assert msg["type"] == "lease" and msg["uav_id"] == "ws1"
            assert inside(pos, msg)
            ticks.append(msg["tick"])
            pos = msg["target"]
            ws.send(json.dumps({"position": pos}))
        assert ticks == sorted(ticks) and len(set(ticks)) == len(ticks)
        ws.send('{"position": [NaN, 0, 0]}')
        # an error comes back, between leases (of ticks before, too, on a busy machine); the socket
        # stays open
        msg = ws_until(ws, lambda m: m["type"] == "error", "error")
        assert msg["status"] == 422 and msg["detail"][0]["field"] == "position.0"
        assert json.loads(ws.recv(timeout=WAIT))["type"] == "lease"
    with connect(f"{url}/v1/airspace/ws?access_token={server.admin_token}") as op:
        snap = json.loads(op.recv(timeout=WAIT))
        assert snap["type"] == "snapshot" and "ws1" in snap["uavs"]["id"]
        row = snap["uavs"]["rows"][snap["uavs"]["id"].index("ws1")]
        assert len(row) == len(snap["uav_fields"])
        diff = json.loads(op.recv(timeout=WAIT))
        # the next tick's diff (or, to a reader too slow for the tick before, a snapshot of a later one)
        assert (diff["type"], diff["tick"]) == ("diff", snap["tick"] + 1) or (
            diff["type"] == "snapshot" and diff["tick"] > snap["tick"]
        )
        assert set(snap["metrics"]) >= {"human_fear", "spatial_entropy", "conflicts", "tick_ms"}
        # the view an operator builds from snapshot + diffs keeps up, also when a UAV leaves while
        # another operator connects (the frames of ticks before come first on a busy machine)
        view = set(snap["uavs"]["id"])

        def follow(d: dict) -> set[str]:
            nonlocal view
            if d["type"] == "snapshot":  # the reader fell behind: the whole view again
                view = set(d["uavs"]["id"])
            else:
                view = (view | set(d["uavs"]["id"])) - set(d["removed"])
            return view

        follow(diff)
        register(admin, "brief", None)
        admin.post("/v1/uavs/brief/telemetry", json={"position": [0.0, 30.0, 30.0]})
        ws_until(op, lambda d: "brief" in follow(d), "diff with brief")
        admin.delete("/v1/uavs/brief")
        with connect(f"{url}/v1/airspace/ws?access_token={server.admin_token}") as op2:
            assert "brief" not in json.loads(op2.recv(timeout=WAIT))["uavs"]["id"]
        truth = {u["id"] for u in admin.get("/v1/uavs").json()}
        ws_until(op, lambda d: follow(d) == truth, f"diffs that make the view {truth}")
    for headers, code in (({"Authorization": "Bearer nope"}, 4401), ({}, 4401)):
        with (
            connect(f"{url}/v1/uavs/ws1/ws", additional_headers=headers) as ws,
            pytest.raises(ConnectionClosed),
        ):
            ws.recv(timeout=WAIT)
        assert ws.close_code == code
    # revoking a token closes the sockets opened with it
    token3 = register(admin, "ws3")
    with connect(f"{url}/v1/uavs/ws3/ws", additional_headers={"Authorization": f"Bearer {token3}"}) as ws:
        ws.send(json.dumps({"position": [35.0, 30.0, 30.0]}))
        assert json.loads(ws.recv(timeout=WAIT))["type"] == "lease"
        token_id = next(t["id"] for t in admin.get("/v1/tokens").json() if t["uav_id"] == "ws3")
        assert admin.delete(f"/v1/tokens/{token_id}").status_code == 204
        with pytest.raises(ConnectionClosed):
            ws_until(ws, lambda m: False, "close")
    assert ws.close_code == 4401
    other = register(admin, "ws2")
    with connect(f"{url}/v1/uavs/ws1/ws", additional_headers={"Authorization": f"Bearer {other}"}) as ws:
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=WAIT)
    assert ws.close_code == 4403
    for u in ("ws1", "ws2", "ws3"):
        admin.delete(f"/v1/uavs/{u}")


def test_pedestrians_volume4d_prometheus_and_no_token_in_logs(server):
    admin = server.client()
    token = register(admin, "geo")
    c = server.client(token)
    assert (
        c.post(
            "/v1/uavs/geo/telemetry",
            json={"geodetic": {"lat": 60.1706, "lon": 24.9476, "alt": 30.5}, "velocity": [0.0, 1.0, 0.0]},
        ).status_code
        == 204
    )
    feed = admin.post("/v1/tokens", json={"scope": "feed", "name": "cams"}).json()["token"]
    p1 = {"pedestrians": [{"id": "p1", "position": [0.0, 2.0], "velocity": [0.5, 0]}]}
    r = server.client(feed).post("/v1/pedestrians", json=p1 | {"ttl": WAIT})  # lives through the checks
    assert r.status_code == 200 and r.json()["accepted"] == 1
    wait_ticks(admin, 2)
    view = admin.get("/v1/uavs/geo").json()
    assert np.allclose(view["position"], [0.0, 0.0, 2.5], atol=0.01)  # 30.5 m ellipsoidal: 2.5 m over 28
    assert len(admin.get("/v1/pedestrians").json()) == 1
    assert admin.get("/v1/metrics").json()["human_fear"] > 0
    v4 = c.get("/v1/uavs/geo/lease/volume4d").json()
    assert len(v4["volume"]["outline_polygon"]["vertices"]) == 4
    assert v4["volume"]["altitude_lower"]["reference"] == "W84" and v4["time_start"]["value"].endswith("Z")
    # reported again with a short TTL: gone once it passed, not before
    r = server.client(feed).post("/v1/pedestrians", json=p1 | {"ttl": 2.0})
    posted = time.time()
    assert r.status_code == 200 and r.json()["total"] == 1
    wait_until(lambda: admin.get("/v1/pedestrians").json() == [], "expiry", period=0.1)
    assert time.time() >= posted + 2.0
    prom = httpx.get(server.url + "/metrics").text
    assert "pharos_ticks_total" in prom and 'pharos_uavs{state="idle"}' in prom
    log = server.log()
    for secret in (server.admin_token, token, feed):
        assert secret not in log
    admin.delete("/v1/uavs/geo")


def test_openapi_document_is_current():
    from service.cli import openapi_text

    path = ROOT / "openapi" / "openapi.json"
    assert path.read_text() == openapi_text(), "openapi/openapi.json drifted: run `pharos openapi`"


def test_restart_against_redis_loses_nothing(tmp_path, redis_url):  # noqa: F811
    prefix = f"t{time.monotonic_ns()}:"
    settings = {"tick_ms": TICK_MS, "redis_url": redis_url, "redis_prefix": prefix}
    with Server(tmp_path, **settings) as s1:
        admin = s1.client()
        tokens = {u: register(admin, u, [10.0 * i, 5.0, 30.0]) for i, u in enumerate(("r1", "r2", "r3"))}
        for i, (u, t) in enumerate(tokens.items()):
            s1.client(t).post(f"/v1/uavs/{u}/telemetry", json={"position": [10.0 * i - 5, -5.0, 30.0]})
        wait_ticks(admin, 3)
        # a second instance on the same Redis must not tick the same airspace
        s2 = Server(tmp_path, **settings)
        with pytest.raises(RuntimeError, match="another Pharos instance"):
            s2.start(timeout=2 * WAIT)
        before_uavs = {v["id"]: v for v in admin.get("/v1/uavs").json()}
        before_tokens = admin.get("/v1/tokens").json()
        last_tick = admin.get("/v1/metrics").json()["tick"]
    with Server(tmp_path, **settings) as s3:
        admin = s3.client()
        after = {v["id"]: v for v in admin.get("/v1/uavs").json()}
        assert set(after) == set(before_uavs)
        assert sorted(admin.get("/v1/tokens").json(), key=str) == sorted(before_tokens, key=str)
        for u, v in after.items():
            old = before_uavs[u]
            assert v["destination"] == old["destination"]
            # where it is now, by the client rule: where its last lease takes it (the telemetry in
            # the store may be a second older)
            assert v["position"] == after_lease_target(s3, tokens[u], u) == old["lease"]["target"]
            lease = s3.client(tokens[u]).get(f"/v1/uavs/{u}/lease").json()  # its token still works
            assert lease["tick"] >= old["lease"]["tick"] and lease["version"] >= old["lease"]["version"]
            # the lease it holds now (contingency until it reports) contains the last one
            assert all(lease["min"][i] <= old["lease"]["min"][i] for i in range(3))
            assert all(lease["max"][i] >= old["lease"]["max"][i] for i in range(3))
        wait_until(lambda: admin.get("/v1/metrics").json()["tick"] > last_tick, "tick after the restart")
        r = s3.client(tokens["r1"]).post("/v1/uavs/r1/telemetry", json={"position": [-5.0, -5.0, 30.0]})
        assert r.status_code == 204


def after_lease_target(server, token: str, uav_id: str) -> list[float]:
    return server.client(token).get(f"/v1/uavs/{uav_id}/lease").json()["target"]


def test_a_model_whose_card_does_not_match_is_refused(tmp_path):
    card = json.loads((ROOT / "models" / "pharos-mappo.card.json").read_text())
    model = tmp_path / "odd.onnx"
    model.write_bytes((ROOT / "models" / "pharos-mappo.onnx").read_bytes())
    card["actions"] = list(reversed(card["actions"]))
    (tmp_path / "odd.card.json").write_text(json.dumps(card))
    with pytest.raises(RuntimeError, match="action order"):
        Server(tmp_path, model=model).start(timeout=2 * WAIT)
    card["actions"] = list(reversed(card["actions"]))
    card["observation"]["name"] = "pharos-v9"
    (tmp_path / "odd.card.json").write_text(json.dumps(card))
    with pytest.raises(RuntimeError, match="pharos-v9"):
        Server(tmp_path, model=model).start(timeout=2 * WAIT)


def test_insecure_mode_warns_and_needs_no_token(tmp_path):
    with Server(tmp_path, insecure_no_auth="true") as s:
        assert httpx.get(s.url + "/v1/metrics").status_code == 200
        assert "--insecure-no-auth" in s.log() and "never run this in production" in s.log()
