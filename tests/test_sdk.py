"""The SDK against a real server (every REST method, the socket session, errors as exceptions, a
restart), and its retry rules against a scripted HTTP endpoint on loopback that counts requests."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
import redis
from hypothesis import given, settings
from hypothesis import strategies as st
from redis_server import redis_url  # noqa: F401  (fixture)
from service_server import Server, free_port

from airspace.geodesy import enu_to_geodetic
from airspace.world import GeoOrigin
from clients.sdk import (
    APIError,
    AsyncPharosClient,
    AuthError,
    Conflict,
    Forbidden,
    GeoPoint,
    Gone,
    Lease,
    NotFound,
    PayloadTooLarge,
    PharosClient,
    PharosError,
    ServerError,
    TransportError,
    ValidationFailed,
)

TICK_MS = 50
WAIT = 60.0
"""Seconds that bound a wait for something that must happen (a hang), never how fast it does."""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("sdk"), tick_ms=TICK_MS) as s:
        yield s


def until(check: Callable[[], object], timeout: float = WAIT):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := check():
            return value
        time.sleep(TICK_MS / 4000)
    raise AssertionError(f"not within {timeout} s")


def no_lease_yet(fn: Callable[[], Lease]) -> Callable[[], Lease | None]:
    def attempt() -> Lease | None:
        try:
            return fn()
        except NotFound:
            return None

    return attempt


# --- a live server ---------------------------------------------------------------------------------


def test_every_rest_method_against_a_live_server(server):
    admin = PharosClient(server.url, server.admin_token)
    assert admin.healthz().status == "ok"
    ready = admin.readyz()
    assert ready.ready and ready.store == "memory" and ready.tick >= 1

    reg = admin.register_uav("sdk-1", position=(0.0, 0.0, 30.5), destination=(6.0, 0.0, 30.5))
    assert reg.uav.id == "sdk-1" and reg.uav.destination == (6.0, 0.0, 30.5) and reg.token
    assert reg.uav.state == "pending"
    uav = admin.with_token(reg.token)
    uav.send_telemetry("sdk-1", (0.0, 0.0, 30.5), velocity=(0.0, 0.0, 0.0))
    # (a UAV placed at registration goes stale if its first report comes 3 ticks later, as it may
    # on a busy machine: its first lease is then a contingency one; the report ends it)
    got = no_lease_yet(lambda: uav.lease("sdk-1"))
    lease = until(lambda: (x := got()) is not None and x.kind == "normal" and x)
    assert lease.uav_id == "sdk-1" and lease.kind == "normal" and lease.contains(lease.target)
    assert lease.valid_from < lease.valid_until and math.isclose(
        lease.valid_until - lease.valid_from, 2 * TICK_MS / 1000, abs_tol=2e-3
    )
    v4 = uav.lease_volume4d("sdk-1")
    assert len(v4.volume.outline_polygon.vertices) == 4 and v4.time_start.value.endswith("Z")
    assert v4.volume.altitude_lower.value < v4.volume.altitude_upper.value

    # the lease stream: fly each lease's target, in order, a tick apart
    ticks = []
    for lease in uav.leases("sdk-1"):
        ticks.append(lease.tick)
        uav.send_telemetry("sdk-1", lease.target, lease_version=lease.version)  # the lease it flies
        if len(ticks) == 4:
            break
    assert ticks == sorted(set(ticks))

    got = admin.get_uav("sdk-1")
    # (stale: on a busy machine more than 3 ticks may pass between its last report and this read)
    assert got.state in ("active", "arrived", "stale") and got.lease is not None and got.violations == 0
    assert [u.id for u in admin.list_uavs()] == ["sdk-1"]
    assert uav.set_destination("sdk-1", (-4.0, 2.0, 30.2)).destination == (-4.0, 2.0, 30.5)  # a cell centre
    assert uav.clear_destination("sdk-1").destination is None

    view = admin.map()
    assert len(view.buildings) == 177 and view.origin is not None and view.cell == 1.0
    here = uav.lease("sdk-1").target  # reported in WGS84 this time, where it is
    lat, lon, alt = enu_to_geodetic(here, GeoOrigin(view.origin.lat, view.origin.lon, view.origin.alt))
    uav.send_telemetry("sdk-1", GeoPoint(lat=lat, lon=lon, alt=alt))
    assert until(lambda: math.dist(admin.get_uav("sdk-1").position, here) < 1e-3)
    assert admin.get_uav("sdk-1").violations == 0

    feed = admin.create_token("feed", name="sdk test")
    assert feed.scope == "feed" and feed.token and feed.uav_id is None
    assert feed.id in {t.id for t in admin.list_tokens()}
    accepted = admin.with_token(feed.token).post_pedestrians(
        [{"id": "p1", "position": (1.0, 2.0), "velocity": (0.5, 0.0)}], ttl=5
    )
    assert accepted.accepted == 1 and accepted.total == 1
    (human,) = admin.list_pedestrians()
    assert human.position == (1.0, 2.0) and human.id.endswith("/p1")

    snap = admin.airspace()
    assert [u.id for u in snap.uavs] == ["sdk-1"] and len(snap.humans) == 1 and snap.cell == 1.0
    assert snap.bounds.min == view.min
    m = until(lambda: (m := admin.metrics()).humans == 1 and m)
    assert m.uavs == 1 and m.conflicts_total == 0 and m.telemetry_total >= 5
    hist = admin.metrics_history()
    assert len(hist.tick) == len(hist.tick_ms) == len(hist.fanout_ms) > 0 and hist.tick == sorted(hist.tick)
    assert m.fanout_ms >= 0 and all(f >= 0 for f in hist.fanout_ms)
    assert m.prepare_ms >= 0 and len(hist.prepare_ms) == len(hist.tick)
    assert all(f >= 0 for f in hist.prepare_ms)
    log = admin.lease_log(5)
    assert len(log) == 5 and all(e.leases[0].uav_id == "sdk-1" for e in log if e.leases)
    assert "pharos_ticks_total" in admin.prometheus()

    admin.revoke_token(feed.id)
    assert feed.id not in {t.id for t in admin.list_tokens()}
    admin.deregister_uav("sdk-1")
    assert admin.list_uavs() == []
    with pytest.raises(AuthError):
        uav.get_uav("sdk-1")  # its token went with it


def test_errors_are_exceptions_of_the_matching_class(server):
    admin = PharosClient(server.url, server.admin_token)
    a = admin.with_token(admin.register_uav("err-a").token)
    b = admin.with_token(admin.register_uav("err-b").token)
    with pytest.raises(AuthError) as e:
        admin.with_token("pharos_wrong").list_uavs()
    assert e.value.status == 401 and "revoked" in e.value.error
    with pytest.raises(AuthError):
        PharosClient(server.url).metrics()  # no token at all
    with pytest.raises(Forbidden):
        b.send_telemetry("err-a", (0.0, 0.0, 30.5))  # another UAV's token
    with pytest.raises(Forbidden):
        a.list_uavs()  # a UAV token cannot read the airspace
    with pytest.raises(NotFound) as e:
        admin.get_uav("ghost")
    assert e.value.fields == ["uav_id"]
    with pytest.raises(NotFound):
        a.lease("err-a")  # no telemetry yet
    with pytest.raises(ValidationFailed) as e:
        a.send_telemetry("err-a", (0.0, 0.0, 30.5), velocity=(90.0, 0.0, 0.0))
    assert e.value.status == 422 and e.value.fields == ["velocity"]
    with pytest.raises(ValidationFailed) as e:
        a.send_telemetry("err-a", (500.0, 0.0, 30.5))  # outside the world
    assert e.value.fields == ["position"]
    with pytest.raises(ValueError, match="finite"):
        a.send_telemetry("err-a", (float("nan"), 0.0, 30.5))  # refused before it is sent
    with pytest.raises(ValidationFailed) as e:
        a.send_telemetry("err-a", (0.0, 0.0, 30.5), lease_version=10**6)  # never issued to it
    assert e.value.fields == ["lease_version"]
    with pytest.raises(ValueError, match="lease_version"):
        a.send_telemetry("err-a", (0.0, 0.0, 30.5), lease_version=-1)
    with pytest.raises(ValidationFailed) as e:
        admin.register_uav("bad id")
    assert e.value.fields == ["id"]
    with pytest.raises(ValidationFailed) as e:
        admin.create_token("uav")  # a uav token needs its uav_id
    with pytest.raises(Conflict) as e:
        admin.register_uav("err-a")
    assert e.value.fields == ["id"]
    a.send_telemetry("err-a", (0.0, 0.0, 30.5), t=time.time())
    with pytest.raises(Conflict) as e:
        a.send_telemetry("err-a", (0.0, 0.0, 30.5), t=time.time() - 60)  # older than the last
    assert e.value.fields == ["t"]
    with pytest.raises(PayloadTooLarge):
        admin.post_pedestrians([{"id": f"{k:064d}", "position": (0.0, 0.0)} for k in range(10_000)])
    with pytest.raises(NotFound):
        admin.revoke_token("tok_nope")
    assert (
        issubclass(Gone, NotFound) and issubclass(AuthError, APIError) and issubclass(APIError, PharosError)
    )
    # the lease socket: refusals are raised, not retried
    with pytest.raises(AuthError):
        next(admin.with_token("pharos_wrong").leases("err-a"))
    with pytest.raises(Forbidden):
        next(b.leases("err-a"))
    with pytest.raises(NotFound):
        next(admin.leases("ghost"))
    for u in ("err-a", "err-b"):
        admin.deregister_uav(u)


async def leases_until_raised(socket) -> None:
    """Read leases until the socket raises (``WAIT`` bounds a hang only)."""
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        await socket.next_lease(timeout=WAIT)
    raise AssertionError(f"nothing raised in {WAIT} s")


def test_async_client_and_the_uav_socket_session(server):
    async def main() -> None:
        async with AsyncPharosClient(server.url, server.admin_token) as admin:
            assert (await admin.readyz()).ready
            reg = await admin.register_uav(
                "as-1", position=(10.0, 10.0, 30.5), destination=(14.0, 10.0, 30.5)
            )
            async with admin.with_token(reg.token) as uav, uav.uav_socket("as-1") as s:
                await s.send_telemetry((10.0, 10.0, 30.5))
                here, ticks = (10.0, 10.0, 30.5), []
                for _ in range(6):  # fly to each lease's target, over the socket both ways
                    lease = await s.next_lease(timeout=WAIT)
                    assert lease.contains(here), (here, lease)
                    ticks.append(lease.tick)
                    here = lease.target
                    await s.send_telemetry(here, velocity=(0.0, 0.0, 0.0))
                assert ticks == sorted(set(ticks)) and s.latest is not None
                assert (await uav.get_uav("as-1")).violations == 0
                # a bad report comes back as its exception; the session goes on
                await s.send_telemetry(here, velocity=(90.0, 0.0, 0.0))  # over the server's max speed
                with pytest.raises(ValidationFailed) as e:
                    await leases_until_raised(s)  # (leases of ticks before may come first)
                assert e.value.fields == ["velocity"] and s.failure is None
                assert isinstance(await s.next_lease(timeout=WAIT), Lease)
                # deregistered while connected: the socket ends with Gone, without reconnecting
                await admin.deregister_uav("as-1")
                with pytest.raises(Gone):
                    await leases_until_raised(s)
                with pytest.raises(Gone):
                    await s.send_telemetry(here)
                assert s.reconnections == 0

            # the rest of the async surface, once each
            reg = await admin.register_uav("as-3", position=(14.0, 14.0, 30.5))
            await admin.send_telemetry("as-3", (14.0, 14.0, 30.5))
            assert (await admin.set_destination("as-3", (20.0, 14.0, 30.5))).destination == (20.0, 14.0, 30.5)
            assert (await admin.clear_destination("as-3")).destination is None
            deadline = time.monotonic() + WAIT
            while True:
                with contextlib.suppress(NotFound):
                    assert (await admin.lease("as-3")).uav_id == "as-3"
                    break
                assert time.monotonic() < deadline, "no lease for as-3"
                await asyncio.sleep(TICK_MS / 1000)
            assert (await admin.lease_volume4d("as-3")).time_end.value.endswith("Z")
            feed = await admin.create_token("feed")
            assert feed.id in {t.id for t in await admin.list_tokens()}
            async with admin.with_token(feed.token) as f:
                assert (await f.post_pedestrians([{"id": "q", "position": (0.0, 1.0)}], ttl=1)).accepted == 1
            assert len(await admin.list_pedestrians()) >= 1
            assert [u.id for u in await admin.list_uavs()] == ["as-3"]
            assert (await admin.airspace()).uavs[0].id == "as-3"
            assert len((await admin.map()).buildings) == 177
            assert (await admin.metrics()).uavs == 1 and (await admin.metrics_history()).tick
            assert len(await admin.lease_log(3)) == 3 and (await admin.healthz()).status == "ok"
            assert "pharos_uavs" in await admin.prometheus()
            await admin.revoke_token(feed.id)
            await admin.deregister_uav("as-3")

            # a revoked token closes its socket with 4401: AuthError
            reg = await admin.register_uav("as-2", position=(12.0, 12.0, 30.5))
            n = 0
            with pytest.raises(AuthError):
                async for _ in admin.leases("as-2", token=reg.token):
                    n += 1
                    if n == 2:
                        await admin.revoke_token(reg.token_id)
            assert n >= 2
            await admin.deregister_uav("as-2")

    asyncio.run(asyncio.wait_for(main(), 5 * WAIT))


def test_the_lease_stream_and_socket_reconnect_after_a_server_restart(tmp_path, redis_url):  # noqa: F811
    settings = {"tick_ms": TICK_MS, "redis_url": redis_url, "redis_prefix": f"sdk{time.monotonic_ns()}:"}
    s1 = Server(tmp_path, **settings).start(timeout=WAIT)
    admin = PharosClient(s1.url, s1.admin_token)
    reg = admin.register_uav("rs-1", position=(0.0, 20.0, 30.5))
    stop = threading.Event()
    got: list[Lease] = []
    errors: list[BaseException] = []

    def listen() -> None:  # the sync iterator
        try:
            for lease in PharosClient(s1.url, reg.token, backoff=0.05).leases("rs-1", reconnects=None):
                got.append(lease)
                if stop.is_set():
                    return
        except BaseException as e:  # noqa: BLE001  (reported by the test)
            errors.append(e)

    sent: list[float] = []

    async def report() -> None:  # the async session sends telemetry through the restart
        async with (
            AsyncPharosClient(s1.url, reg.token, backoff=0.05) as c,
            c.uav_socket("rs-1", reconnects=None) as s,
        ):
            while not stop.is_set():
                await s.send_telemetry((0.0, 20.0, 30.5))
                sent.append(time.time())
                await asyncio.sleep(TICK_MS / 1000)
            assert s.reconnections >= 1

    threads = [threading.Thread(target=listen), threading.Thread(target=lambda: asyncio.run(report()))]
    for t in threads:
        t.start()
    s2 = Server(tmp_path, **settings)
    s2.port, s2.url = s1.port, s1.url  # the same address
    try:
        until(lambda: len(got) >= 3)
        s1.proc.kill()  # a crash: the sockets drop without a close frame
        s1.proc.wait(5)
        down = time.time()
        # the crashed instance still holds the leader key until its TTL runs out
        leader = redis.Redis.from_url(redis_url)
        until(lambda: leader.exists(settings["redis_prefix"] + "leader") == 0)
        leader.close()
        s2.start(timeout=WAIT)
        up = time.time()
        until(lambda: sum(x.issued_at > up for x in got) >= 3)
        until(lambda: sum(t > up for t in sent) >= 3)
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        for s in (s1, s2):  # killed: a Redis-backed server sometimes keeps ticking after SIGTERM
            if s.proc is not None:
                s.proc.kill()
                s.proc.wait(5)
    assert not errors, errors
    after = [x for x in got if x.issued_at > down]
    assert after and after[0].tick > max(x.tick for x in got if x.issued_at < down)  # the tick resumed
    assert len({(x.tick, x.version) for x in got}) == len(got), "a lease repeated after the reconnect"
    assert all(x.uav_id == "rs-1" for x in got)


# --- retries, against an endpoint that does what the test says -------------------------------------


class Scripted(ThreadingHTTPServer):
    """An HTTP server on 127.0.0.1 that answers each (method, path) from a script of
    (status, body, delay) replies, the last one repeated, and records every request. A delayed
    reply waits for ``delay`` seconds or until ``release`` is set (at the end of the test)."""

    daemon_threads = True

    def __init__(self):
        super().__init__(("127.0.0.1", 0), _Handler)
        self.url = f"http://127.0.0.1:{self.server_address[1]}"
        self.script: dict[tuple[str, str], list[tuple[int, str, float]]] = {}
        self.requests: list[tuple[str, str, bytes]] = []
        self.lock = threading.Lock()
        self.release = threading.Event()
        threading.Thread(target=self.serve_forever, daemon=True).start()

    def reply(self, method: str, path: str, *replies: tuple[int, object] | tuple[int, object, float]) -> None:
        self.script[(method, path)] = [
            (r[0], r[1] if isinstance(r[1], str) else json.dumps(r[1]), r[2] if len(r) > 2 else 0.0)
            for r in replies
        ]

    def count(self, method: str, path: str) -> int:
        return sum(1 for m, p, _ in self.requests if (m, p) == (method, path))


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def _answer(self) -> None:
        srv: Scripted = self.server  # type: ignore[assignment]
        body = self.rfile.read(int(self.headers.get("content-length") or 0))
        path = self.path.split("?")[0]
        with srv.lock:
            srv.requests.append((self.command, path, body))
            replies = srv.script.get((self.command, path), [(404, '{"error": "not scripted"}', 0.0)])
            status, text, delay = replies.pop(0) if len(replies) > 1 else replies[0]
        srv.release.wait(delay)
        data = text.encode()
        self.send_response(status)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    do_GET = do_POST = do_PUT = do_DELETE = _answer

    def log_message(self, *args) -> None:
        pass


@pytest.fixture
def scripted():
    srv = Scripted()
    yield srv
    srv.release.set()
    srv.shutdown()
    srv.server_close()


OK = {"status": "ok"}
ERROR = {"error": "unavailable"}


def test_transient_statuses_are_retried_with_backoff(scripted):
    c = PharosClient(scripted.url, "t", retries=3, backoff=0.05)
    scripted.reply("GET", "/healthz", (503, ERROR), (503, ERROR), (200, OK))
    t0 = time.monotonic()
    assert c.healthz().status == "ok"
    assert scripted.count("GET", "/healthz") == 3
    assert time.monotonic() - t0 >= 0.05 / 2 + 0.1 / 2  # two backoffs, jittered to their upper half
    # a proxy's 502 page, every time: retried, then raised
    scripted.reply("GET", "/v1/metrics", (502, "<html>bad gateway</html>"))
    with pytest.raises(ServerError) as e:
        c.metrics()
    assert e.value.status == 502 and "bad gateway" in e.value.error
    assert scripted.count("GET", "/v1/metrics") == 4  # 1 + retries


def test_client_errors_are_never_retried(scripted):
    c = PharosClient(scripted.url, "t", retries=3, backoff=0.01)
    detail = {"error": "invalid request", "detail": [{"field": "velocity", "message": "too fast"}]}
    scripted.reply("POST", "/v1/uavs/u1/telemetry", (422, detail), (204, ""))
    with pytest.raises(ValidationFailed) as e:
        c.send_telemetry("u1", (0.0, 0.0, 1.0))
    assert e.value.fields == ["velocity"] and e.value.detail[0].message == "too fast"
    assert scripted.count("POST", "/v1/uavs/u1/telemetry") == 1
    for status, cls in ((401, AuthError), (403, Forbidden), (404, NotFound), (409, Conflict)):
        scripted.reply("GET", "/v1/uavs/u1", (status, {"error": "no"}), (200, {}))
        before = scripted.count("GET", "/v1/uavs/u1")
        with pytest.raises(cls):
            c.get_uav("u1")
        assert scripted.count("GET", "/v1/uavs/u1") == before + 1


def test_requests_that_may_have_arrived_are_resent_only_when_that_is_safe(scripted):
    # a reply that is to time out comes only after the test (WAIT); any other must come within
    # the client's timeout, which is long enough for a loopback reply on a busy machine
    c = PharosClient(scripted.url, "t", timeout=3.0, retries=3, backoff=0.01)
    # registering twice would fail (or mint a second token): a 503 or a timeout is final
    scripted.reply("POST", "/v1/uavs", (503, ERROR))
    with pytest.raises(ServerError):
        c.register_uav("u1")
    assert scripted.count("POST", "/v1/uavs") == 1
    scripted.reply("POST", "/v1/tokens", (201, {}, WAIT))
    with pytest.raises(TransportError) as e:
        c.create_token("feed")
    assert e.value.attempts == 1 and "may have reached" in str(e.value)
    assert scripted.count("POST", "/v1/tokens") == 1
    # a read timeout on a GET is retried
    scripted.reply("GET", "/healthz", (200, OK, WAIT), (200, OK))
    assert c.healthz().status == "ok" and scripted.count("GET", "/healthz") == 2
    # telemetry carries its t, so a resend is the same report
    scripted.reply("POST", "/v1/uavs/u1/telemetry", (502, ERROR), (204, ""))
    c.send_telemetry("u1", (1.0, 2.0, 3.0))
    bodies = [json.loads(b) for m, p, b in scripted.requests if p == "/v1/uavs/u1/telemetry"]
    assert len(bodies) == 2 and bodies[0] == bodies[1] and bodies[0]["t"] > 0
    # a DELETE retried after a gateway timeout: the 404 of the retry means the first one did it
    scripted.reply("DELETE", "/v1/uavs/u1", (504, ERROR), (404, {"error": "unknown UAV"}))
    assert c.deregister_uav("u1") is None and scripted.count("DELETE", "/v1/uavs/u1") == 2
    scripted.reply("DELETE", "/v1/uavs/u2", (404, {"error": "unknown UAV"}))
    with pytest.raises(NotFound):
        c.deregister_uav("u2")
    # readyz's 503 is its answer, not a failure to retry
    scripted.reply("GET", "/readyz", (503, {"error": "not ready: starting"}))
    ready = c.readyz()
    assert not ready.ready and "starting" in ready.reason and scripted.count("GET", "/readyz") == 1


def test_async_client_retries_the_same_way(scripted):
    async def main():
        async with AsyncPharosClient(scripted.url, "t", retries=2, backoff=0.01) as c:
            scripted.reply("GET", "/healthz", (503, ERROR), (200, OK))
            assert (await c.healthz()).status == "ok"
            scripted.reply("POST", "/v1/uavs", (502, ERROR))
            with pytest.raises(ServerError):
                await c.register_uav("u1")

    asyncio.run(main())
    assert scripted.count("GET", "/healthz") == 2 and scripted.count("POST", "/v1/uavs") == 1


def test_connection_refused_is_a_transport_error_after_the_retries():
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    c = PharosClient(url, "t", retries=3, backoff=0.05)
    t0 = time.monotonic()
    with pytest.raises(TransportError) as e:
        c.register_uav("u1")  # never sent, so even a POST is retried
    assert e.value.attempts == 4 and isinstance(e.value.__cause__, Exception)
    assert time.monotonic() - t0 >= (0.05 + 0.1 + 0.2) / 2
    with pytest.raises(TransportError) as e:
        next(PharosClient(url, "t", backoff=0.01).leases("u1", reconnects=2))
    assert e.value.attempts == 3

    async def main():
        async with AsyncPharosClient(url, "t", retries=1, backoff=0.01) as a:
            with pytest.raises(TransportError):
                await a.metrics()
            with pytest.raises(TransportError):
                async with a.uav_socket("u1", reconnects=1):
                    pass

    asyncio.run(main())


def test_requests_and_sockets_give_up_after_the_give_up_time_however_many_attempts_that_is():
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    for attempt in (
        lambda: PharosClient(url, "t", backoff=0.05, give_up=1.0).metrics(),
        lambda: next(PharosClient(url, "t", backoff=0.05, give_up=1.0).leases("u1")),
    ):
        t0 = time.monotonic()
        with pytest.raises(TransportError) as e:
            attempt()
        assert time.monotonic() - t0 >= 1.0
        assert e.value.attempts >= 2

    async def main():
        async with AsyncPharosClient(url, "t", backoff=0.05, give_up=1.0) as a:
            t0 = time.monotonic()
            with pytest.raises(TransportError) as e:
                async with a.uav_socket("u1"):
                    pass
            assert time.monotonic() - t0 >= 1.0 and "no connection after" in str(e.value)

    asyncio.run(main())


# --- lease geometry -----------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    corner=st.tuples(*[st.floats(-50, 50)] * 3),
    size=st.tuples(*[st.floats(0.5, 4)] * 3),
    point=st.tuples(*[st.floats(-60, 60)] * 3),
    where=st.tuples(*[st.floats(0, 1)] * 3),
)
def test_a_lease_path_enters_by_the_nearest_point_then_goes_to_the_target(corner, size, point, where):
    lo = np.asarray(corner)
    hi = lo + np.asarray(size)
    target = lo + np.asarray(where) * (hi - lo)
    now = time.time()
    lease = Lease(
        uav_id="u", tick=1, version=1, kind="normal", action="+x", issued_at=now, valid_from=now,
        valid_until=now + 0.2, min=tuple(lo), max=tuple(hi), target=tuple(target),
    )  # fmt: skip
    # slow reference: the nearest of a 41³ grid of the cuboid's points, by brute force
    axes = [np.linspace(lo[i], hi[i], 41) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    nearest = grid[np.argmin(np.linalg.norm(grid - point, axis=1))]
    spacing = float(np.linalg.norm((hi - lo) / 40))
    np.testing.assert_allclose(lease.entry(point), nearest, atol=spacing)
    assert lease.contains(lease.entry(point))
    reference = np.linalg.norm(nearest - point) + np.linalg.norm(target - nearest)
    assert lease.path_length(point) == pytest.approx(reference, abs=2 * spacing)
    if lease.contains(point):
        assert lease.path_length(point) == pytest.approx(math.dist(point, target))
