"""Clients ride out an outage of the server and give up cleanly when it stays away.

The retry policy, the tick clock and the fleet's registration on a fake clock or a scripted
transport (deterministic); then real servers on loopback, killed with SIGKILL and restarted on
the same port: on the same Redis (the fleet's UAVs reconnect, send their destinations again and
fly fresh leases; ``pharos uav`` sends its destination again) and on the in-process store (the
restart forgets them: the fleet registers them again, the pedestrian feed makes a new token);
and every client command pointed at a dead server, or left by a dying one, exits with status 1
and one line saying why."""

from __future__ import annotations

import asyncio
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import redis
from fleet_thread import FleetThread
from redis_server import redis_url  # noqa: F401  (fixture)
from service_server import ROOT, Server, free_port

from airspace.leases import LeaseFollower
from clients.fleet import Fleet, FleetConfig, SimUav, TickClock
from clients.sdk import (
    AsyncPharosClient,
    Lease,
    PharosClient,
    ServerError,
    TransportError,
    server_unavailable,
)
from clients.sdk._client import MAX_DELAY, MAX_RETRY_AFTER, _Call, _Retry

TICK_MS = 100
WAIT = 120.0
"""Seconds that bound a wait for something that must happen (a hang), never how fast it does."""
CLI = "import typer; from clients.cli import register; app = typer.Typer(); register(app); app()"


# --- the retry policy, on a fake clock -------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


GET = _Call("GET", "/v1/metrics")
POST_ONCE = _Call("POST", "/v1/uavs", resend=False)
REFUSED = httpx.ConnectError("connection refused")


def test_backoff_grows_jittered_to_a_cap_and_gives_up_exactly_at_the_give_up_time():
    clock = FakeClock()
    policy = _Retry(None, 0.2, 60.0, clock=clock, rng=random.Random(1))
    tries = policy.tries()
    waits: list[float] = []
    with pytest.raises(TransportError) as e:
        while True:
            wait = tries.after_error(GET, REFUSED)
            waits.append(wait)
            clock.now += wait
    assert clock.now == pytest.approx(1060.0), "the last attempt is made at the give-up time"
    assert e.value.attempts == len(waits) + 1 and "60.0 s" in str(e.value)
    assert isinstance(e.value.__cause__, httpx.ConnectError)
    for k, wait in enumerate(waits[:-1]):  # (the last one is cut to the give-up time)
        base = min(0.2 * 2**k, MAX_DELAY)
        assert base / 2 <= wait <= base, (k, wait)
    assert max(waits) <= MAX_DELAY
    # jitter: two clients that failed together do not come back together
    other = _Retry(None, 0.2, 60.0, clock=clock, rng=random.Random(2)).tries()
    assert [other.after_error(GET, REFUSED) for _ in range(5)] != waits[:5]


def test_a_retry_after_is_honoured_up_to_its_cap_and_never_past_the_give_up_time():
    clock = FakeClock()
    policy = _Retry(None, 0.2, 30.0, clock=clock, rng=random.Random(0))
    store_down = httpx.Response(503, headers={"retry-after": "5"}, json={"error": "store unreachable"})
    tries = policy.tries()
    assert tries.after_status(GET, store_down) == 5.0
    clock.now += 5.0
    huge = httpx.Response(503, headers={"retry-after": "3600"})
    assert tries.after_status(GET, huge) == MAX_RETRY_AFTER
    clock.now += 22.0  # 3 s of the give-up time left
    assert tries.after_status(GET, store_down) == pytest.approx(3.0)
    clock.now += 3.0
    assert tries.after_status(GET, store_down) is None, "past the give-up time: the 503 is the answer"
    assert policy.tries().after_status(GET, httpx.Response(500)) is None, "a 500 is never retried"
    assert policy.tries().after_status(POST_ONCE, store_down) is None, "nor a registration"


def test_a_request_that_may_have_arrived_is_resent_only_when_safe_and_a_count_still_limits():
    clock = FakeClock()
    policy = _Retry(None, 0.2, 60.0, clock=clock, rng=random.Random(0))
    timed_out = httpx.ReadTimeout("timed out")
    with pytest.raises(TransportError) as e:
        policy.tries().after_error(POST_ONCE, timed_out)
    assert e.value.attempts == 1 and "may have reached" in str(e.value)
    assert policy.tries().after_error(POST_ONCE, REFUSED) > 0, "never sent: retried"
    assert policy.tries().after_error(GET, timed_out) > 0
    counted = policy.counting(2).tries()
    assert counted.after_error(GET, REFUSED) > 0 and counted.after_error(GET, REFUSED) > 0
    with pytest.raises(TransportError) as e:
        counted.after_error(GET, REFUSED)
    assert e.value.attempts == 3


def test_server_unavailable_tells_an_outage_from_a_refusal():
    assert server_unavailable(TransportError("no answer"))
    assert server_unavailable(ServerError(503, "store unreachable since 12:00:01"))
    assert not server_unavailable(ServerError(500, "internal error"))
    assert not server_unavailable(ValueError())


def test_the_fleet_registers_a_uav_whose_registration_got_no_answer_again():
    """A registration is never resent by the SDK once it may have arrived; the fleet resends it,
    and the 409 it gets for its own id (the unanswered attempt did register it, the token went
    with the answer) makes it deregister and register again. No network: a scripted transport."""
    uav = {"id": "sim-1", "state": "pending", "position": None, "velocity": None, "destination": None,
           "telemetry_age": None, "lease": None, "violations": 0}  # fmt: skip
    answers = iter([
        ("POST", httpx.ReadTimeout("timed out")),
        ("POST", httpx.Response(503, json={"error": "store unreachable since 12:00:00"})),
        ("POST", httpx.Response(409, json={"error": "sim-1 is already registered"})),
        ("GET", httpx.Response(200, json=uav)),
        ("DELETE", httpx.Response(204)),
        ("POST", httpx.Response(201, json={"uav": uav, "token": "fresh", "token_id": "t2"})),
    ])  # fmt: skip
    asked: list[str] = []

    def handler(request: httpx.Request) -> httpx.Response:
        method, answer = next(answers)
        asked.append(request.method)
        assert request.method == method, asked
        if isinstance(answer, Exception):
            raise answer
        return answer

    async def main():
        fleet = Fleet(FleetConfig("http://pharos.test", 1, "-"), None)
        transport = httpx.MockTransport(handler)
        async with AsyncPharosClient("http://pharos.test", "-", transport=transport) as admin:
            return await fleet.register(admin, "sim-1", (0.5, 0.5, 10.5), (5.5, 0.5, 10.5))

    assert asyncio.run(main()).token == "fresh"
    assert asked == ["POST", "POST", "POST", "GET", "DELETE", "POST"]


# --- the tick clock ---------------------------------------------------------------------------------


def lease(version: int, valid_from: float, x: float) -> Lease:
    """A +x lease over the cells x..x+2 (y, z one cell), valid for two 0.1 s ticks."""
    return Lease(uav_id="u", tick=version, version=version, kind="normal", action="+x", issued_at=valid_from,
                 valid_from=valid_from, valid_until=valid_from + 0.2, min=(x, 0, 10), max=(x + 2, 1, 11),
                 target=(x + 1.5, 0.5, 10.5))  # fmt: skip


def test_late_ticks_do_not_stretch_the_tick_clock_so_fresh_leases_are_flown_at_once():
    """A store that hung made 20 ticks a second late; the ticks after it come every 0.1 s again,
    and the UAV flies each of them (a clock stretched by the late ones would make it dawdle
    behind its leases and refuse them as too late). Simulated time."""
    fleet = Fleet(FleetConfig("http://127.0.0.1:9", 1, "-"), None)
    t = 1_000.0
    uav = SimUav(fleet, "u", "-", (0.5, 0.5, 10.5), (90.5, 0.5, 10.5), t)
    gaps = [0.1] * 10 + [1.0] * 20 + [0.1] * 30
    for k, gap in enumerate(gaps, start=1):
        uav.on_lease(lease(k, t, k - 1), None, t)
        assert uav.follower.version == k, f"lease {k} (after a {gap} s gap) not flown"
        t += gap
    assert fleet.report.too_late == 0
    assert fleet.clock.period == pytest.approx(0.1)


def test_a_period_estimated_too_long_never_leaves_the_uav_short_of_its_target():
    """The first gap after an outage spans it: however long the period taken, the UAV is at the
    target when the lease lapses, so it lies in the next lease (which starts there)."""
    t = 1_000.0
    follower = LeaseFollower((0.5, 0.5, 10.5), t, 18.0, period=8.0)
    assert follower.offer(first := lease(1, t, 0), t)
    np.testing.assert_allclose(follower.position(first.valid_until), first.target)
    assert follower.offer(lease(2, first.valid_until, 1), first.valid_until)


def test_the_tick_clock_is_learnt_afresh_after_a_reconnect():
    clock = TickClock()
    before = lease(1, 1000.0, 0)
    for k in range(2, 10):  # a server ticking at 0.5 s
        clock.observe(before, after := lease(k, before.valid_from + 0.5, 0))
        before = after
    assert clock.period == pytest.approx(0.5)
    clock.reset()
    assert clock.period == clock.default and not clock.gaps


# --- real servers -------------------------------------------------------------------------------------


def until(check, what: str, timeout: float = WAIT, period: float = 0.2):
    deadline = time.monotonic() + timeout
    while not (value := check()):
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} in {timeout:g} s")
        time.sleep(period)
    return value


def kill(server: Server) -> None:
    server.proc.kill()  # a crash: sockets drop without a close frame, nothing is flushed
    server.proc.wait(10)
    server.proc = None


def same_place(server: Server) -> Server:
    again = Server(server.log_path.parent, server.admin_token)
    again.env, again.port, again.url = server.env, server.port, server.url
    return again


def fly_through_a_restart(tmp_path: Path, monkeypatch, uavs: int, down_s: float, **settings) -> tuple:
    """Fly ``uavs`` against a server, kill it while it has a destination PUT in hand, start it
    again on the same port after ``down_s`` seconds; returns (fleet, the restart's unix time,
    seconds until every UAV flew a lease of the new server)."""
    s1 = Server(tmp_path, tick_ms=TICK_MS, **settings).start(timeout=WAIT)
    s2 = same_place(s1)
    fleet = FleetThread(FleetConfig(s1.url, uavs, s1.admin_token, seed=3, radius=6.0, min_trip=2.0,
                                    give_up=WAIT))  # fmt: skip
    admin = PharosClient(s1.url, s1.admin_token)
    try:
        fleet.start()
        until(lambda: len(f := fleet.flying()) == uavs and all(u.follower.lease for u in f.values()),
              f"{uavs} UAVs flying")  # fmt: skip
        frozen = freeze_at_the_next_destination(monkeypatch, s1)
        until(
            lambda: frozen.wait(0.2) and pending_destinations(fleet),
            "a destination PUT in the server's hands",
        )
        kill(s1)
        if settings.get("redis_url"):  # the dead instance holds the leader key until its TTL ends
            leader = redis.Redis.from_url(settings["redis_url"])
            until(lambda: not leader.exists(settings["redis_prefix"] + "leader"), "the leader key to lapse")
            leader.close()
        time.sleep(down_s)
        s2.start(timeout=WAIT)
        up = time.time()
        try:
            until(lambda: flying_fresh(fleet, up), "every UAV flying a lease of the new server")
        except AssertionError as e:
            raise AssertionError(f"{e}:\n{behind(fleet, admin, up)}") from None
        recovered = time.time() - up
        until(lambda: destinations_kept(fleet, admin), "every UAV's destination on the new server")
    finally:
        fleet.stop()
        fleet.join(WAIT)
        for s in (s1, s2):
            if s.proc is not None:
                kill(s)
    assert fleet.error is None, f"{fleet.error!r}\n" + "\n".join(fleet.lines[-10:])
    return fleet, up, recovered


def freeze_at_the_next_destination(monkeypatch, server: Server) -> threading.Event:
    """Stop the server (SIGSTOP) as the fleet next sends a UAV a destination: that PUT reaches a
    server that will never answer it. The event is set once it is stopped."""
    frozen = threading.Event()
    send = SimUav.send_destination

    def freeze_then_send(uav: SimUav, client) -> None:
        if not frozen.is_set():
            server.proc.send_signal(signal.SIGSTOP)
            frozen.set()
        send(uav, client)

    monkeypatch.setattr(SimUav, "send_destination", freeze_then_send)
    return frozen


def pending_destinations(fleet: FleetThread) -> list[str]:
    return [i for i, u in fleet.flying().items() if u.mission is not None and not u.mission.done()]


def flying_fresh(fleet: FleetThread, since: float) -> bool:
    uavs = fleet.flying().values()
    return bool(uavs) and all(u.follower.lease and u.follower.lease.issued_at > since for u in uavs)


def behind(fleet: FleetThread, admin: PharosClient, since: float) -> str:
    """The UAVs not flying a lease issued ``since``, as the fleet and the server see them."""
    lines = []
    for i, u in fleet.flying().items():
        if u.follower.lease is None or u.follower.lease.issued_at <= since:
            there = admin.get_uav(i)
            lines.append(f"{i}: flies {u.follower.lease}; at {u.follower.position(time.time())}; the server: "
                         f"{there.state}, {there.lease}")  # fmt: skip
    return "\n".join(lines + fleet.lines[-5:])


def destinations_kept(fleet: FleetThread, admin: PharosClient) -> bool:
    """Each UAV's destination, as the fleet last sent it, is the server's."""
    return all(_same(admin.get_uav(i).destination, u.destination) for i, u in fleet.flying().items())


def _same(a, b) -> bool:
    return a is not None and b is not None and all(abs(a[i] - b[i]) < 1e-6 for i in range(3))


def test_the_fleet_flies_on_after_the_server_is_killed_and_restarted_on_the_same_redis(
    tmp_path,
    monkeypatch,
    redis_url,  # noqa: F811
):
    settings = {"redis_url": redis_url, "redis_prefix": f"recovery{time.monotonic_ns()}:"}
    fleet, up, recovered = fly_through_a_restart(tmp_path, monkeypatch, 8, 3.0, **settings)
    report = fleet.result
    assert report is not None and report.lost == {} and report.refused == [], fleet.lines[-10:]
    assert report.reconnections >= 8, "every UAV's socket came back"
    assert report.registered_again == 0, "the store kept them"
    assert report.violations == []
    print(f"recovered in {recovered:.2f} s after the restart; {report.too_late} leases too late in all")


def test_the_fleet_registers_its_uavs_again_when_a_restart_forgot_them(tmp_path, monkeypatch):
    fleet, up, recovered = fly_through_a_restart(tmp_path, monkeypatch, 5, 0.5)  # the in-process store
    report = fleet.result
    assert report is not None and report.lost == {} and report.refused == [], fleet.lines[-10:]
    assert report.registered_again == 5
    assert report.violations == []
    print(f"recovered in {recovered:.2f} s after the restart (registered again)")


def command(*args: str, token: str = "test-admin-token") -> subprocess.Popen:
    env = {**os.environ, "PHAROS_ADMIN_TOKEN": token}
    env.pop("PHAROS_TOKEN", None)
    return subprocess.Popen([sys.executable, "-c", CLI, *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def gives_up(proc: subprocess.Popen, url: str) -> str:
    """The process exits with 1 and ends with the one-line give-up message (no traceback)."""
    out, err = proc.communicate(timeout=WAIT)
    assert proc.returncode == 1, (out, err)
    assert "Traceback" not in out + err, err
    lines = err.strip().splitlines()
    assert lines and lines[-1].startswith(f"pharos: no answer from {url} for "), err
    assert "giving up" in lines[-1]
    return lines[-1]


@pytest.mark.parametrize(
    "args",
    [("fleet", "--uavs", "2"), ("pedestrians", "--count", "3"), ("uav", "u1")],
    ids=["fleet", "pedestrians", "uav"],
)
def test_a_command_pointed_at_a_dead_server_exits_after_its_give_up_time(args):
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    t0 = time.monotonic()
    line = gives_up(command(*args, "--server", url, "--give-up", "2"), url)
    took = time.monotonic() - t0
    assert took >= 2.0, "it tried for the give-up time"
    assert "for 2 s" in line
    print(f"{args[0]}: gave up after {took:.1f} s")


def test_a_fleet_whose_server_dies_exits_after_its_give_up_time(tmp_path):
    with Server(tmp_path, tick_ms=TICK_MS) as s:
        admin = PharosClient(s.url, s.admin_token)
        proc = command("fleet", "--uavs", "3", "--server", s.url, "--give-up", "4")
        try:
            until(lambda: len([u for u in admin.list_uavs() if u.lease is not None]) == 3, "3 UAVs flying")
            kill(s)
            died = time.monotonic()
            line = gives_up(proc, s.url)
            took = time.monotonic() - died
        finally:
            proc.kill()
            proc.wait(10)
    # (from the kill: a request answered just before it may have started its clock a little earlier)
    assert took >= 2.0 and "3 UAVs left registered" in line, line
    print(f"gave up {took:.1f} s after the server died")


def restart(server: Server, **settings) -> float:
    """Kill ``server`` and start it again on its port (after the leader key of a Redis-backed
    one lapsed); the unix time it was ready."""
    kill(server)
    if settings.get("redis_url"):
        leader = redis.Redis.from_url(settings["redis_url"])
        until(lambda: not leader.exists(settings["redis_prefix"] + "leader"), "the leader key to lapse")
        leader.close()
    server.start(timeout=WAIT)
    return time.time()


def stops_cleanly(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=WAIT)
    assert proc.returncode == 0, (out, err)
    return out


def test_a_uav_command_flies_on_after_a_restart_and_sends_its_destination_again(tmp_path, redis_url):  # noqa: F811
    settings = {"tick_ms": TICK_MS, "redis_url": redis_url, "redis_prefix": f"uav{time.monotonic_ns()}:"}
    server = Server(tmp_path, **settings).start(timeout=WAIT)
    admin = PharosClient(server.url, server.admin_token)
    proc = None
    try:
        reg = admin.register_uav("u1", position=(-60.0, 20.0, 32.5))
        proc = command("uav", "u1", "--server", server.url, "--destination", "-40,20,32.5", token=reg.token)
        until(lambda: admin.get_uav("u1").lease is not None, "a lease")
        proc.send_signal(signal.SIGSTOP)  # held off the new server until it has lost the destination
        try:
            up = restart(server, **settings)
            admin.clear_destination("u1")  # as if the PUT had died with the old instance
        finally:
            proc.send_signal(signal.SIGCONT)
        until(lambda: (u := admin.get_uav("u1")).lease and u.lease.issued_at > up and u.destination,
              "a lease of the new server and the destination again")  # fmt: skip
        assert admin.get_uav("u1").destination == (-40.0, 20.0, 32.5)
        assert proc.poll() is None, proc.communicate()
        stops_cleanly(proc)
    finally:
        if proc is not None:
            proc.kill()
            proc.wait(10)
        if server.proc is not None:
            kill(server)


def test_a_pedestrian_feed_posts_on_after_a_restart_that_forgot_its_token(tmp_path):
    server = Server(tmp_path, tick_ms=TICK_MS).start(timeout=WAIT)  # the in-process store
    admin = PharosClient(server.url, server.admin_token)
    proc = command("pedestrians", "--count", "5", "--rate", "5", "--server", server.url)
    try:
        until(lambda: len(admin.list_pedestrians()) == 5, "5 pedestrians")
        restart(server)
        until(lambda: len(admin.list_pedestrians()) == 5, "5 pedestrians on the new server")
        assert proc.poll() is None
        out = stops_cleanly(proc)
    finally:
        proc.kill()
        proc.wait(10)
        if server.proc is not None:
            kill(server)
    assert "a new one" in out, out
    # a batch fails only if the restart outlasted the feed's retries (0.6 s here); then it posts again
    assert ("batch not posted" in out) <= ("posting again" in out), out
