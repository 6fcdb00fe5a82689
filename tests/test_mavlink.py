"""The MAVLink vehicle simulator and bridge: the simulator's mission protocol and fence keeping
against a bare pymavlink ground station, then simulator + bridge + a real ``pharos serve`` end to
end over UDP loopback (directly, and through MAVProxy as a router)."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from service_server import ROOT, Server

from airspace.geodesy import EnuFrame
from airspace.leases import wgs84_footprint
from airspace.world import GeoOrigin
from clients.mavlink import Bridge, BridgeConfig, Fence, SimVehicle, lease_fence
from clients.mavlink._mav import POSITION_ONLY, connect, fence_items, mavlink
from clients.mavlink.bridge import Vehicle
from clients.sdk import Lease

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"
CLI = [
    sys.executable,
    "-c",
    "import typer; from clients.mavlink.cli import register; t = typer.Typer(); register(t); t()",
]
SPEED = 19.0  # m/s: a 1 m cell per 100 ms tick with margin, under the server's 20 m/s limit
FENCE = mavlink.MAV_MISSION_TYPE_FENCE
WAIT = 60.0
"""Seconds that bound a wait for something that must happen (a hang), never how fast it does."""


def udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def running_sim(*args, **kwargs):
    sim = SimVehicle(*args, **kwargs)
    thread = threading.Thread(target=sim.run, daemon=True)
    thread.start()
    try:
        yield sim
    finally:
        sim.stop()
        thread.join(WAIT)
        assert not thread.is_alive(), "the simulator did not stop"


@contextlib.contextmanager
def running_bridge(config: BridgeConfig):
    bridge = Bridge(config)
    errors: list[BaseException] = []

    def main() -> None:
        try:
            asyncio.run(bridge.run())
        except BaseException as e:  # surfaced in the test's thread
            errors.append(e)

    thread = threading.Thread(target=main, daemon=True)
    thread.start()
    assert bridge.ready.wait(WAIT), f"the bridge did not start: {errors}"
    try:
        yield bridge
    finally:
        bridge.stop()
        thread.join(WAIT)
        assert not thread.is_alive(), "the bridge did not stop"
        assert not errors, errors


def wait_for(check, timeout: float, what: str, period: float = 0.02):
    """Poll ``check`` until it is true; ``timeout`` bounds a hang only (passing never needs speed)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if result := check():
            return result
        time.sleep(period)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


# --- the simulator against a bare ground station ------------------------------------------------


class Gcs:
    """A pymavlink ground station on ``udpin`` that the simulator talks to."""

    def __init__(self):
        self.conn = connect("udpin:127.0.0.1:0", 255, 190)
        self.port = self.conn.port.getsockname()[1]

    def recv(self, *kinds: str, timeout: float = 30.0, **fields):
        """The next message of one of ``kinds`` whose ``fields`` have the given values (``timeout``
        bounds a hang only)."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            select.select([self.conn.fd], [], [], left)
            while (m := self.conn.recv_msg()) is not None:
                if m.get_type() in kinds and all(getattr(m, k) == v for k, v in fields.items()):
                    return m
        raise AssertionError(f"no {kinds} {fields} within {timeout} s")

    def send(self, msg) -> None:
        self.conn.mav.send(msg)

    def request(self, past: int | None = None) -> int:
        """The seq of the next MISSION_REQUEST_INT, skipping requests again for ``past`` (the
        simulator asks again when an item is slow to come: that may be us on a busy machine)."""
        while (seq := self.recv("MISSION_REQUEST_INT").seq) == past:
            pass
        return seq

    def upload(self, items: list, count: int | None = None) -> int:
        """Upload ``items`` as the simulator asks for them; the MISSION_ACK result."""
        self.send(mavlink.MAVLink_mission_count_message(1, 1, len(items) if count is None else count, FENCE))
        while (m := self.recv("MISSION_REQUEST_INT", "MISSION_ACK")).get_type() != "MISSION_ACK":
            self.send(items[m.seq])
        return m.type


HOME = GeoOrigin(60.1706, 24.9476, 56.5)


def local(sim: SimVehicle, frame: EnuFrame) -> np.ndarray:
    return frame.to_enu(sim.geodetic())


def test_simulator_mission_protocol_accepts_retries_and_refuses():
    gcs = Gcs()
    frame = EnuFrame(HOME)
    with running_sim(f"udpout:127.0.0.1:{gcs.port}", 1, HOME.lat, HOME.lon, HOME.alt) as sim:
        gcs.recv("HEARTBEAT", timeout=3)
        gcs.recv("GLOBAL_POSITION_INT")
        gcs.recv("LOCAL_POSITION_NED")
        good = lease_fence([-2, -2, -1], [2, 2, 3], frame)
        items = fence_items(good, 1, 1)

        # a clean upload; then the download gives back the same vertices
        assert gcs.upload(items) == mavlink.MAV_MISSION_ACCEPTED
        np.testing.assert_allclose(sim.fence.vertices, good.vertices, atol=1e-7)
        assert (sim.fence.floor, sim.fence.ceiling) == pytest.approx((good.floor, good.ceiling), abs=1e-4)
        gcs.send(mavlink.MAVLink_mission_request_list_message(1, 1, FENCE))
        assert gcs.recv("MISSION_COUNT", mission_type=FENCE).count == 4
        gcs.send(mavlink.MAVLink_mission_request_int_message(1, 1, 2, FENCE))
        item = gcs.recv("MISSION_ITEM_INT", seq=2)
        assert (item.x, item.y, item.command) == (items[2].x, items[2].y, items[2].command)

        # a lost item is asked for again after the item timeout, an out-of-sequence one dropped
        moved = lease_fence([-3, -3, -1], [3, 3, 3], frame)
        items = fence_items(moved, 1, 1)
        gcs.send(mavlink.MAVLink_mission_count_message(1, 1, 4, FENCE))
        assert gcs.recv("MISSION_REQUEST_INT").seq == 0
        t0 = time.monotonic()
        assert gcs.recv("MISSION_REQUEST_INT").seq == 0  # nothing sent: re-requested
        assert time.monotonic() - t0 >= 0.2  # not before the item timeout (any later is a busy machine)
        gcs.send(items[0])
        assert gcs.request(past=0) == 1
        gcs.send(items[2])
        assert gcs.request() == 1  # dropped: seq 1 asked for again
        for seq in (1, 2, 3):
            gcs.send(items[seq])
            if seq < 3:
                assert gcs.request(past=seq) == seq + 1
        assert gcs.recv("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
        gcs.send(items[3])  # as if the ACK had been lost: it comes again
        assert gcs.recv("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
        np.testing.assert_allclose(sim.fence.vertices, moved.vertices, atol=1e-7)

        # malformed uploads are refused with the field that was wrong, and the fence stays
        def bad(seq: int, **changes):
            out = fence_items(good, 1, 1)
            for name, value in changes.items():
                setattr(out[seq], name, value)
            return out

        cases = [
            (bad(1, command=mavlink.MAV_CMD_NAV_WAYPOINT), mavlink.MAV_MISSION_UNSUPPORTED),
            (bad(0, frame=mavlink.MAV_FRAME_LOCAL_NED), mavlink.MAV_MISSION_UNSUPPORTED_FRAME),
            (bad(2, param1=5.0), mavlink.MAV_MISSION_INVALID_PARAM1),
            (bad(0, param2=-1.0), mavlink.MAV_MISSION_INVALID_PARAM2),
            (bad(3, param3=good.floor + 1), mavlink.MAV_MISSION_INVALID_PARAM3),
            (bad(1, x=910_000_000), mavlink.MAV_MISSION_INVALID_PARAM5_X),
            (bad(1, y=-1_810_000_000), mavlink.MAV_MISSION_INVALID_PARAM6_Y),
            (bad(2, z=good.ceiling + 1), mavlink.MAV_MISSION_INVALID_PARAM7),
            (bad(0, z=good.floor - 1), mavlink.MAV_MISSION_INVALID_PARAM7),
        ]
        bow_tie = fence_items(good, 1, 1)
        bow_tie[1].x, bow_tie[2].x = bow_tie[2].x, bow_tie[1].x
        bow_tie[1].y, bow_tie[2].y = bow_tie[2].y, bow_tie[1].y
        cases.append((bow_tie, mavlink.MAV_MISSION_INVALID))
        two = fence_items(Fence(good.vertices[:2], good.floor, good.ceiling), 1, 1)
        cases.append((two, mavlink.MAV_MISSION_INVALID_PARAM1))
        for items, result in cases:
            assert gcs.upload(items) == result, mavlink.enums["MAV_MISSION_RESULT"][result].name
            np.testing.assert_allclose(sim.fence.vertices, moved.vertices, atol=1e-7)
        assert gcs.upload(items, count=65) == mavlink.MAV_MISSION_NO_SPACE
        gcs.send(mavlink.MAVLink_mission_count_message(1, 1, 4, mavlink.MAV_MISSION_TYPE_MISSION))
        assert gcs.recv("MISSION_ACK").type == mavlink.MAV_MISSION_UNSUPPORTED
        np.testing.assert_allclose(sim.fence.vertices, moved.vertices, atol=1e-7)
    gcs.conn.close()


def send_target(gcs: Gcs, frame: EnuFrame, enu) -> None:
    lat, lon, alt = frame.to_geodetic(enu).tolist()
    gcs.conn.mav.set_position_target_global_int_send(
        0, 1, 1, mavlink.MAV_FRAME_GLOBAL_INT, POSITION_ONLY, round(lat * 1e7), round(lon * 1e7), alt,
        0, 0, 0, 0, 0, 0, 0, 0,
    )  # fmt: skip


def inside(points: np.ndarray, lo, hi, tol: float) -> np.ndarray:
    """(N, 3) points → (N,) whether each lies in the box [lo, hi] (``tol`` metres of slack)."""
    return np.all((points >= np.asarray(lo) - tol) & (points <= np.asarray(hi) + tol), axis=1)


def test_simulator_flies_to_its_target_without_leaving_its_fence():
    gcs = Gcs()
    frame = EnuFrame(HOME)
    first, second = ([-1, -1, -1], [1, 1, 1]), ([-4, 2, -1], [-2, 4, 2])
    with running_sim(f"udpout:127.0.0.1:{gcs.port}", 1, HOME.lat, HOME.lon, HOME.alt, speed=20.0) as sim:
        gcs.recv("HEARTBEAT", timeout=3)
        assert gcs.upload(fence_items(lease_fence(*first, frame), 1, 1)) == mavlink.MAV_MISSION_ACCEPTED
        start = time.time()
        # a target outside the fence: it goes to the nearest point inside and holds there
        send_target(gcs, frame, [5.0, 0.5, 3.0])
        wait_for(lambda: np.allclose(local(sim, frame), [1, 0.5, 1], atol=0.01), WAIT, "the fence's edge")
        pos = wait_for(
            lambda: (m := gcs.recv("GLOBAL_POSITION_INT")).vx == m.vy == m.vz == 0 and m, WAIT, "a hold"
        )
        assert pos.relative_alt == pytest.approx(1000, abs=2)
        # a new fence that no longer holds it: back in by the shortest way, then on to the target
        switch = time.time()
        assert gcs.upload(fence_items(lease_fence(*second, frame), 1, 1)) == mavlink.MAV_MISSION_ACCEPTED
        send_target(gcs, frame, [-3.0, 3.0, 0.5])
        wait_for(lambda: np.allclose(local(sim, frame), [-3, 3, 0.5], atol=0.01), WAIT, "the target")
        track = sim.track()
    gcs.conn.close()
    t, enu = track[:, 0], frame.to_enu(track[:, 1:])
    assert np.all(inside(enu[(t >= start) & (t < switch)], *first, 0.01)), "it left its first fence"
    after = enu[t >= switch]
    back = np.argmax(inside(after, *second, 0.01))
    np.testing.assert_allclose(after[back], [-2, 2, 1], atol=0.01)  # the nearest point of the new fence
    assert np.all(inside(after[back:], *second, 0.01)), "it left its second fence"


def test_bridge_flies_a_lease_only_by_the_client_rule():
    """Guided mode, straight into a pymavlink ground station: a newer lease the vehicle is not in,
    or whose target is farther than ``speed`` covers before it lapses, is not flown (no target, not
    named by the telemetry); a lease flown gets its target clamped to its box."""
    gcs = Gcs()
    frame = EnuFrame(HOME)
    bridge = Bridge(
        BridgeConfig("udpin:127.0.0.1:0", "http://127.0.0.1:9", "token", mode="guided", speed=10.0)
    )
    bridge.frame, bridge._conn = frame, connect(f"udpout:127.0.0.1:{gcs.port}", 255, 190)
    v = Vehicle(1, 1, "mav-1", time.monotonic(), position=(0.0, 0.0, 30.0))

    def lease(version: int, target_x: float, lapses_in: float, low_x: float = -0.5) -> Lease:
        now = time.time()
        return Lease(
            uav_id="mav-1", tick=version, version=version, kind="normal", action="+x", issued_at=now,
            valid_from=now - 0.02, valid_until=now + lapses_in, min=(low_x, -0.5, 29.5),
            max=(target_x + 0.5, 0.5, 30.5), target=(target_x, 0.0, 30.0),
        )  # fmt: skip

    def target(sent: bool) -> np.ndarray | None:
        # one that was sent is in the socket already (``timeout`` bounds a hang); one that was
        # not would have been sent in the same call
        try:
            m = gcs.recv("SET_POSITION_TARGET_GLOBAL_INT", timeout=WAIT if sent else 0.3)
        except AssertionError:
            return None
        return frame.to_enu([m.lat_int * 1e-7, m.lon_int * 1e-7, m.alt])

    try:
        bridge._on_lease(v, lease(1, 1.0, 30.0))  # 1 m at 10 m/s: 100 ms, 30 s left
        np.testing.assert_allclose(target(sent=True), [1.0, 0.0, 30.0], atol=0.02)
        assert (v.flying_version, v.too_late) == (1, 0)
        bridge._on_lease(v, lease(2, 2.0, 0.15))  # 2 m: 200 ms, and less than 150 ms left
        assert target(sent=False) is None and (v.flying_version, v.too_late) == (1, 1)
        bridge._on_lease(v, lease(2, 0.0, -0.01))  # lapsed, however near
        assert target(sent=False) is None and (v.flying_version, v.too_late) == (1, 2)
        bridge._on_lease(v, lease(2, 3.0, 30.0, low_x=1.5))  # not where the vehicle is
        assert target(sent=False) is None and (v.flying_version, v.too_late) == (1, 3)
        bridge._on_lease(v, lease(2, 2.0, 30.0))  # issued again with a fresh validity: flown
        np.testing.assert_allclose(target(sent=True), [2.0, 0.0, 30.0], atol=0.02)
        assert (v.flying_version, v.too_late) == (2, 3)
        bridge._on_lease(v, lease(1, 1.0, 30.0))  # an older one: ignored, not counted
        assert target(sent=False) is None and (v.flying_version, v.too_late) == (2, 3)
    finally:
        bridge._conn.close()
        gcs.conn.close()
    with pytest.raises(ValueError, match="speed"):
        Bridge(BridgeConfig("udpin:127.0.0.1:0", "http://127.0.0.1:9", "token", speed=0.0))


def test_a_fence_is_the_protocols_wgs84_footprint():
    frame = EnuFrame(HOME)
    lo, hi = (-3.0, 2.0, 10.0), (40.0, 9.0, 14.0)
    fence = lease_fence(lo, hi, frame, geoid_height=18.0)
    vertices, lower, upper = wgs84_footprint(lo, hi, frame)
    np.testing.assert_array_equal(fence.vertices, vertices)
    assert (fence.floor, fence.ceiling) == (lower - 18.0, upper - 18.0)


# --- end to end through a real server -----------------------------------------------------------


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("mavlink")) as s:
        yield s


@pytest.fixture(scope="module")
def frame(server) -> EnuFrame:
    return EnuFrame(GeoOrigin(**server.client().get("/v1/airspace/map").json()["origin"]))


def contains(lease: dict, p: np.ndarray, tol: float) -> bool:
    return bool(np.all(np.asarray(lease["min"]) - tol <= p) and np.all(p <= np.asarray(lease["max"]) + tol))


def assert_within_leases(
    sim: SimVehicle, since: float, frame: EnuFrame, leases: list[dict], tol=0.01
) -> None:
    """The true trajectory since ``since`` keeps to the client rule: it lies in the leases issued
    to the UAV, one after the other, never back to an older version and never in one before its
    issue. (Not "in a lease still valid": a real vehicle that got its target late arrives late,
    which the server's reservations allow for; the timing is the simulation's to test.)

    Between two points of ``sim.track()`` the vehicle flies straight at ``sim.speed`` and then
    waits, so where it is at any time is known exactly. Cut at every lease's issue, each piece must
    lie in one lease issued by then (cuboids are convex: both ends inside means the whole piece
    is), of a version no older than the piece before's."""
    track = sim.track()
    track = track[track[:, 0] >= since]
    t, enu = track[:, 0], frame.to_enu(track[:, 1:])
    events = np.array(sorted({x["valid_from"] for x in leases}))
    version = 0
    for i in range(len(t) - 1):
        a, b = enu[i], enu[i + 1]
        flight = np.linalg.norm(b - a) / sim.speed
        inner = events[(events > t[i]) & (events < t[i + 1])]
        cuts = np.unique(np.r_[t[i], min(t[i] + flight, t[i + 1]), t[i + 1], inner])
        done = np.clip((cuts - t[i]) / flight, 0, 1) if flight > 0 else np.ones(len(cuts))
        where = a + done[:, None] * (b - a)
        for j in range(len(cuts) - 1):
            mid = (cuts[j] + cuts[j + 1]) / 2
            fits = [
                x["version"] for x in leases
                if x["valid_from"] <= mid and x["version"] >= version
                and contains(x, where[j], tol) and contains(x, where[j + 1], tol)
            ]  # fmt: skip
            assert fits, (
                f"{where[j]} → {where[j + 1]} at t = {cuts[j]:.3f}…{cuts[j + 1]:.3f}: in no lease of "
                f"version {version} or newer issued by then"
            )
            version = min(fits)


class LeaseLog:
    """The server's lease log, paged through while a test waits (it answers at most 100 ticks):
    each page as long as the time since the last one asked for."""

    def __init__(self, admin):
        self.admin, self.entries, self.asked = admin, {}, -math.inf

    def poll(self) -> None:
        now = time.monotonic()
        count = int(min(100, (now - self.asked) / 0.1 + 10))  # the server's 100 ms ticks, and some
        self.asked = now
        for e in self.admin.get("/v1/leases/log", params={"count": count}).json():
            self.entries[e["tick"]] = e

    def leases(self, uav_id: str, since: float) -> list[dict]:
        """Every lease of ``uav_id`` the log holds, which must reach back to ``since``."""
        self.poll()
        ticks = sorted(self.entries)
        assert ticks == list(range(ticks[0], ticks[-1] + 1)), "the pages missed ticks"
        leases = [x for t in ticks for x in self.entries[t]["leases"] if x["uav_id"] == uav_id]
        assert leases and min(x["valid_from"] for x in leases) <= since, "the lease log does not reach back"
        return leases


def assert_position_matches(admin, uav_id: str, sim: SimVehicle, frame: EnuFrame) -> None:
    """While it holds: the server comes to have the simulator's true position (±0.1 m)."""

    def holding():
        before = frame.to_enu(sim.geodetic())
        time.sleep(0.05)
        return np.allclose(frame.to_enu(sim.geodetic()), before, atol=1e-6)

    wait_for(holding, WAIT, "a hold")
    truth = frame.to_enu(sim.geodetic())

    def known() -> bool:
        position = admin.get(f"/v1/uavs/{uav_id}").json()["position"]
        return position is not None and np.allclose(position, truth, atol=0.1)

    wait_for(known, WAIT, f"the server to have {uav_id} at {truth}", period=0.1)
    assert holding(), "it did not hold"
    np.testing.assert_allclose(frame.to_enu(sim.geodetic()), truth, atol=1e-6)


def assert_fence_is_lease(admin, uav_id: str, sim: SimVehicle, bridge: Bridge, sysid: int, frame) -> None:
    """The fence the vehicle holds, back in ENU, is the server's current lease (±1 cm)."""

    def fenced():  # the lease (it may still change once after an arrival: hover) and its fence
        lease = admin.get(f"/v1/uavs/{uav_id}/lease").json()
        if bridge.vehicles[sysid].fence_confirmed_version != lease["version"]:
            return None
        fence = sim.fence
        moved = admin.get(f"/v1/uavs/{uav_id}/lease").json()["version"] != lease["version"]
        return None if moved else (lease, fence)

    lease, fence = wait_for(fenced, WAIT, "the fence of the current lease", period=0.1)
    corners = frame.to_enu(np.c_[fence.vertices, np.full(4, fence.floor)])
    lat, lon = fence.vertices.mean(axis=0)
    floor, ceiling = frame.to_enu([[lat, lon, fence.floor], [lat, lon, fence.ceiling]])[:, 2]
    (x0, y0, z0), (x1, y1, z1) = lease["min"], lease["max"]
    np.testing.assert_allclose(corners[:, :2], [[x0, y0], [x1, y0], [x1, y1], [x0, y1]], atol=0.01)
    np.testing.assert_allclose([floor, ceiling], [z0, z1], atol=0.01)


def fly(admin, uav_id: str, destination: list[float], timeout: float = 2 * WAIT) -> tuple[float, LeaseLog]:
    """Send the UAV to ``destination``; wait until the server says it arrived (``timeout`` bounds a
    hang only). Its start time, and the lease log meanwhile."""
    log = LeaseLog(admin)
    log.poll()
    start = time.time()
    assert admin.put(f"/v1/uavs/{uav_id}/destination", json={"position": destination}).status_code == 200

    def arrived() -> bool:
        log.poll()
        return admin.get(f"/v1/uavs/{uav_id}").json()["state"] == "arrived"

    wait_for(arrived, timeout, f"{uav_id} to arrive", period=0.1)
    return start, log


@contextlib.contextmanager
def mavproxy(tmp_path: Path, master: int, out: int):
    log = open(tmp_path / "mavproxy.log", "wb")
    proc = subprocess.Popen(
        [str(MAVPROXY), f"--master=udpin:127.0.0.1:{master}", f"--out=udpout:127.0.0.1:{out}",
         "--daemon", "--non-interactive", "--no-state"],
        cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        log.close()


@pytest.mark.parametrize("route", ["direct", "mavproxy"])
def test_fence_mode_end_to_end(server, frame, tmp_path, route):
    sysid, y = {"direct": (11, -30.0), "mavproxy": (12, 30.0)}[route]
    uav = f"mav-{sysid}"
    admin = server.client()
    bridge_port = udp_port()
    with contextlib.ExitStack() as stack:
        if route == "mavproxy":
            vehicle_port = udp_port()
            stack.enter_context(mavproxy(tmp_path, vehicle_port, bridge_port))
        else:
            vehicle_port = bridge_port
        bridge = stack.enter_context(
            running_bridge(
                BridgeConfig(f"udpin:127.0.0.1:{bridge_port}", server.url, server.admin_token, speed=SPEED)
            )
        )
        start = frame.to_geodetic([0.3, y + 0.2, 28.2])  # off the cell centre: it flies there first
        sim = stack.enter_context(running_sim(f"udpout:127.0.0.1:{vehicle_port}", sysid, *start, speed=SPEED))

        wait_for(lambda: admin.get(f"/v1/uavs/{uav}").status_code == 200, WAIT, "the registration", 0.1)
        wait_for(lambda: admin.get(f"/v1/uavs/{uav}").json()["lease"], WAIT, "a first lease", 0.1)
        assert_fence_is_lease(admin, uav, sim, bridge, sysid, frame)
        assert_position_matches(admin, uav, sim, frame)
        at = [0, y, 28.5]  # (the cell centre: it flies there after its first lease, at --speed)
        wait_for(
            lambda: np.allclose(frame.to_enu(sim.geodetic()), at, atol=0.01), WAIT, "the cell centre", 0.1
        )

        began, log = fly(admin, uav, [5.0, y + 1.0, 29.5])
        assert_within_leases(sim, began, frame, log.leases(uav, began))
        assert_fence_is_lease(admin, uav, sim, bridge, sysid, frame)
        assert_position_matches(admin, uav, sim, frame)
        at = [5, y + 1, 29.5]  # (arrived is the lease's word: the vehicle flies on to it)
        wait_for(
            lambda: np.allclose(frame.to_enu(sim.geodetic()), at, atol=0.01), WAIT, "the destination", 0.1
        )
        assert admin.get(f"/v1/uavs/{uav}").json()["violations"] == 0
    assert admin.delete(f"/v1/uavs/{uav}").status_code == 204


def test_guided_mode_moves_only_within_leases(server, frame):
    admin = server.client()
    port = udp_port()
    rows = {21: -10.0, 22: 10.0}
    config = BridgeConfig(
        f"udpin:127.0.0.1:{port}", server.url, server.admin_token, mode="guided", speed=SPEED
    )
    with contextlib.ExitStack() as stack:
        bridge = stack.enter_context(running_bridge(config))
        sims = {
            s: stack.enter_context(
                running_sim(f"udpout:127.0.0.1:{port}", s, *frame.to_geodetic([-3.0, y, 28.5]), speed=SPEED)
            )
            for s, y in rows.items()
        }
        for s in rows:
            wait_for(
                lambda s=s: admin.get(f"/v1/uavs/mav-{s}").status_code == 200, WAIT, "the registrations", 0.1
            )
            wait_for(lambda s=s: admin.get(f"/v1/uavs/mav-{s}").json()["lease"], WAIT, "first leases", 0.1)
        log = LeaseLog(admin)
        log.poll()
        began = time.time()
        for s, y in rows.items():
            assert (
                admin.put(f"/v1/uavs/mav-{s}/destination", json={"position": [3.0, y, 27.5]}).status_code
                == 200
            )

        def arrived(s: int) -> bool:
            log.poll()
            return admin.get(f"/v1/uavs/mav-{s}").json()["state"] == "arrived"

        for s in rows:
            wait_for(lambda s=s: arrived(s), 2 * WAIT, "arrivals", 0.1)
        for s, y in rows.items():  # (the server calls it arrived from its lease: the vehicle flies on to it)

            def there(s=s, y=y) -> bool:
                log.poll()
                return np.allclose(frame.to_enu(sims[s].geodetic()), [3, y, 27.5], atol=0.01)

            wait_for(there, WAIT, f"mav-{s} at its destination", 0.1)
        for s in rows:
            uav, sim = f"mav-{s}", sims[s]
            assert_within_leases(sim, began, frame, log.leases(uav, began))
            assert_position_matches(admin, uav, sim, frame)
            assert admin.get(f"/v1/uavs/{uav}").json()["violations"] == 0
            assert sim.fence is None  # guided: targets only
            assert bridge.vehicles[s].fence_confirmed_version is None
    for s in rows:
        assert admin.delete(f"/v1/uavs/mav-{s}").status_code == 204


def test_vehicle_without_heartbeats_goes_stale(server, frame):
    """A vehicle whose HEARTBEATs stop (its positions still come) is stale after 3 s: the bridge
    stops its telemetry and the server gives it a contingency lease."""
    admin = server.client()
    port = udp_port()
    with running_bridge(BridgeConfig(f"udpin:127.0.0.1:{port}", server.url, server.admin_token)) as bridge:
        vehicle = connect(f"udpout:127.0.0.1:{port}", 31, 1)
        lat, lon, alt = frame.to_geodetic([-40.0, 0.0, 28.5]).tolist()

        def position() -> None:
            vehicle.mav.global_position_int_send(
                0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 0, 0, 0, 0, 0
            )

        # HEARTBEATs and positions until its telemetry flows (registration may take a while)
        deadline = time.monotonic() + WAIT  # bounds a hang only
        while not ((v := bridge.vehicles.get(31)) is not None and v.telemetry_sent >= 3):
            assert time.monotonic() < deadline, "no telemetry of mav-31"
            last_heartbeat = time.monotonic()  # before it is sent: the bridge counts from its arrival
            vehicle.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 0)
            position()
            time.sleep(0.1)
        # then positions only
        while not v.stale:
            assert time.monotonic() < last_heartbeat + WAIT, "not stale"
            position()
            time.sleep(0.1)
        went_stale, sent = time.monotonic() - last_heartbeat, v.telemetry_sent
        for _ in range(10):  # a second more of positions
            position()
            time.sleep(0.1)
        vehicle.close()
        assert went_stale >= 3.0, went_stale  # not before its 3 s (any later is a busy machine)
        assert v.telemetry_sent <= sent + 1, "telemetry went on"  # + the one on its way, if any

        def contingency():
            view = admin.get("/v1/uavs/mav-31").json()
            return view["state"] == "stale" and view["lease"]["kind"] == "contingency" and view

        wait_for(contingency, WAIT, "a stale mav-31 with a contingency lease", 0.1)
    assert admin.delete("/v1/uavs/mav-31").status_code == 204


def test_uav_token_serves_only_its_own_vehicle(server, frame):
    admin = server.client()
    body = {"id": "mav-41", "position": {"position": [-20.0, -50.0, 28.5]}}
    token = admin.post("/v1/uavs", json=body).json()["token"]
    port = udp_port()
    config = BridgeConfig(f"udpin:127.0.0.1:{port}", server.url, token)  # any token may read the map
    with contextlib.ExitStack() as stack:
        bridge = stack.enter_context(running_bridge(config))
        own, other = (
            stack.enter_context(
                running_sim(f"udpout:127.0.0.1:{port}", s, *frame.to_geodetic([x, -50.0, 28.5]))
            )
            for s, x in ((41, -20.0), (42, -17.0))
        )
        sent = lambda: bridge.vehicles.get(41) and bridge.vehicles[41].telemetry_sent  # noqa: E731
        wait_for(sent, WAIT, "telemetry of mav-41")
        wait_for(lambda: admin.get("/v1/uavs/mav-41").json()["lease"], WAIT, "a lease", 0.1)
        assert_fence_is_lease(admin, "mav-41", own, bridge, 41, frame)
        assert_position_matches(admin, "mav-41", own, frame)
        wait_for(
            lambda: 42 in bridge.vehicles and not bridge.vehicles[42].tasks, WAIT, "vehicle 42 turned away"
        )
        assert admin.get("/v1/uavs/mav-42").status_code == 404
        assert other.fence is None
    assert admin.delete("/v1/uavs/mav-41").status_code == 204


def test_command_line_serves_and_stops_on_signals(server, frame, tmp_path):
    admin = server.client()
    port = udp_port()
    lat, lon, alt = frame.to_geodetic([20.0, -50.0, 28.5]).tolist()
    env = {**os.environ, "PHAROS_TOKEN": server.admin_token}
    logs = {name: tmp_path / f"{name}.log" for name in ("bridge", "sim")}
    commands = {
        "bridge": ["bridge", "--mavlink", f"udpin:127.0.0.1:{port}", "--server", server.url,
                   "--mode", "guided"],
        "sim": ["sim-vehicle", "--mavlink", f"udpout:127.0.0.1:{port}", "--sysid", "51", "--lat", str(lat),
                "--lon", str(lon), "--alt", str(alt), "--speed", str(SPEED)],
    }  # fmt: skip
    procs = {
        name: subprocess.Popen(
            CLI + args, cwd=ROOT, env=env, stdout=logs[name].open("wb"), stderr=subprocess.STDOUT
        )
        for name, args in commands.items()
    }
    try:
        wait_for(
            lambda: admin.get("/v1/uavs/mav-51").json().get("lease"),
            2 * WAIT,
            "mav-51 through the command line",
            0.1,
        )
        fly(admin, "mav-51", [23.0, -50.0, 28.5])
        for name, sig in (("bridge", signal.SIGINT), ("sim", signal.SIGTERM)):
            procs[name].send_signal(sig)
            assert procs[name].wait(WAIT) == 0, logs[name].read_text()
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
    assert (
        "registered mav-51" in logs["bridge"].read_text() and "bridge stopped" in logs["bridge"].read_text()
    )
    assert "vehicle 51 stopped" in logs["sim"].read_text()
    assert admin.delete("/v1/uavs/mav-51").status_code == 204
