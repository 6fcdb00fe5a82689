"""A MAVLink 2 vehicle for tests and demos: it reports where it is, takes a geofence through the
mission protocol and position targets, and flies toward its target without leaving its fence.

>>> sim = SimVehicle("udpout:127.0.0.1:14550", sysid=1, lat=60.1706, lon=24.9476, alt=56.5)
>>> threading.Thread(target=sim.run).start(); ...; sim.geodetic(); sim.stop()

Out: HEARTBEAT at 1 Hz; GLOBAL_POSITION_INT (and LOCAL_POSITION_NED about its start) at 10 Hz.
In: a ``MAV_MISSION_TYPE_FENCE`` upload in MISSION_ITEM_INT items (at most one inclusion polygon
with altitude limits in its items, then any exclusion polygons; see ``_mav``), its download and
MISSION_CLEAR_ALL,
SET_POSITION_TARGET_GLOBAL_INT (frames GLOBAL_INT and GLOBAL_RELATIVE_ALT_INT), and COMMAND_LONG
``MAV_CMD_NAV_LAND`` and ``MAV_CMD_DO_SET_MODE`` (each answered with COMMAND_ACK; any other
command is ``MAV_RESULT_UNSUPPORTED``). Altitudes are
metres above the WGS84 ellipsoid and reported as if they were above mean sea level: the simulator
has no geoid, so its "MSL" is the ellipsoid (the bridge's ``geoid_height`` is 0 for it).

The motion is exact in continuous time: a straight line at ``speed`` toward the goal, re-planned
whenever anything changes. The goal is the target, or its nearest point inside the fence; a step
that would cross the fence's edge stops on it; a vehicle outside its (new) fence heads for the
nearest point inside first. Exclusion polygons are stored and reported (``exclusions``, the
download) but not flown around: the server's leases keep a vehicle out of its constraints.

Landing. ``MAV_CMD_NAV_LAND`` stops it where it is and takes it straight down at ``land_speed``
(m/s) to ``ground`` (metres above the ellipsoid; the simulator knows no buildings), fence or not
(autopilots do not fence a landing); position targets are ignored meanwhile (counted in
``targets_ignored``). EXTENDED_SYS_STATE (1 Hz, and at each change) reports ``landed_state``:
``MAV_LANDED_STATE_IN_AIR``, ``_LANDING`` on the way down, ``_ON_GROUND`` once down. Any
``MAV_CMD_DO_SET_MODE`` ends the landing (as a switch back to GUIDED would): it flies to the next
target again. (It stays armed: a real vehicle on the ground would need arming and a take-off.)
"""

from __future__ import annotations

import collections
import logging
import math
import select
import signal
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from airspace.geodesy import EnuFrame
from airspace.world import GeoOrigin

from ._mav import ITEM_TIMEOUT, POSITION_BITS, RETRIES, Fence, connect, deg_e7, mavlink, plan_items

log = logging.getLogger("pharos.mavlink.sim")

MAX_VERTICES = 64
"""Most items (vertices of all polygons together) a fence plan may have (MAV_MISSION_NO_SPACE beyond)."""
HEARTBEAT_PERIOD = 1.0
POSITION_PERIOD = 0.1
TRACK_LENGTH = 20_000
"""Points of the true trajectory kept for ``track()`` (one per re-plan: tens of seconds)."""
_EPS = 1e-9

FENCE = mavlink.MAV_MISSION_TYPE_FENCE
GLOBAL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
INCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION


@dataclass
class _Upload:
    """A fence upload in progress: who sends it, what arrived, when the last request went out."""

    sysid: int
    compid: int
    count: int
    items: list
    requested_at: float
    retries: int = 0


class SimVehicle:
    """One simulated vehicle on a pymavlink connection ``conn``; ``run()`` blocks until ``stop()``.

    ``lat``/``lon`` degrees, ``alt`` metres above the ellipsoid: where it starts (its home);
    ``speed`` m/s. Safe to read from other threads: ``geodetic()``, ``track()``, ``fence``,
    ``exclusions``, ``fence_uploads``.
    """

    def __init__(
        self,
        conn: str,
        sysid: int = 1,
        lat: float = 60.1706,
        lon: float = 24.9476,
        alt: float = 56.5,
        speed: float = 12.0,
        local_position: bool = True,
        ground: float | None = None,
        land_speed: float = 1.5,
    ):
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid must lie in [1, 255], got {sysid}")
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive number of m/s, got {speed}")
        if not (math.isfinite(land_speed) and land_speed > 0):
            raise ValueError(f"land_speed must be a positive number of m/s, got {land_speed}")
        self.sysid = sysid
        self.compid = mavlink.MAV_COMP_ID_AUTOPILOT1
        self.speed = float(speed)
        self.local_position = local_position
        self.home = GeoOrigin(float(lat), float(lon), float(alt))
        self._frame = EnuFrame(self.home)  # the simulation runs in the ENU frame of its home
        self.ground = self.home.alt if ground is None else float(ground)
        """Metres above the ellipsoid where a landing touches down (default: its home's altitude)."""
        self.land_speed = float(land_speed)
        self._landing = False  # on a MAV_CMD_NAV_LAND, until a MAV_CMD_DO_SET_MODE
        self._landed_state = mavlink.MAV_LANDED_STATE_IN_AIR
        self.commands: list[int] = []
        """The COMMAND_LONG commands received, in order (MAV_CMD_… numbers)."""
        self.targets_ignored = 0
        """Position targets that came while it was landing."""
        self._conn = connect(conn, sysid, self.compid)
        self._wake_r, self._wake_w = socket.socketpair()  # stop() wakes the loop's select
        self._wake_w.setblocking(False)
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._boot = time.monotonic()
        self._unix = time.time() - self._boot  # monotonic → unix seconds, for the track
        self._t = self._boot
        self._p = np.zeros(3)  # local ENU metres
        self._v = np.zeros(3)
        self._target: np.ndarray | None = None  # local ENU
        self._fence: Fence | None = None
        self._polygon: np.ndarray | None = None  # (V, 2) local x, y of the fence's vertices
        self._slab = (-math.inf, math.inf)  # local z of the fence's floor and ceiling
        self._exclusions: tuple[np.ndarray, ...] = ()  # (V, 2) lat°, lon° of each exclusion polygon
        self.fence_uploads = 0
        """Fence plans accepted so far (uploads, empty ones and MISSION_CLEAR_ALL included)."""
        self._upload: _Upload | None = None
        self._last_ack: tuple[int, int, int, int] | None = None  # (sysid, compid, count, result)
        self._track: collections.deque = collections.deque(maxlen=TRACK_LENGTH)
        self._record()

    # --- what tests read ----------------------------------------------------------------------

    def geodetic(self) -> np.ndarray:
        """(3,) true ``[lat°, lon°, alt m]`` now."""
        with self._lock:
            self._advance(time.monotonic())
            return self._frame.to_geodetic(self._p)

    def track(self) -> np.ndarray:
        """(T, 4) ``[unix time, lat°, lon°, alt m]``: the true trajectory. From one point to the
        next it flies straight at ``speed``, then waits at the second until its time."""
        with self._lock:
            self._advance(time.monotonic())
            rows = np.array(self._track)
        return np.concatenate([rows[:, :1], self._frame.to_geodetic(rows[:, 1:])], axis=1)

    @property
    def fence(self) -> Fence | None:
        """The inclusion fence on board (of the last upload that was accepted), or None."""
        return self._fence

    @property
    def landed_state(self) -> int:
        """``MAV_LANDED_STATE_IN_AIR``, ``_LANDING`` or ``_ON_GROUND`` (as EXTENDED_SYS_STATE says)."""
        with self._lock:
            self._advance(time.monotonic())
            return self._landed_state

    @property
    def exclusions(self) -> list[np.ndarray]:
        """The exclusion polygons on board (of the last upload that was accepted), in plan order:
        (V, 2) ``[lat°, lon°]`` each, as the items carried them (1e-7° steps)."""
        return [p.copy() for p in self._exclusions]

    # --- the loop -----------------------------------------------------------------------------

    def run(self) -> None:
        """Serve until ``stop()`` (or SIGINT/SIGTERM through ``serve``), then close the link."""
        conn, fd = self._conn, self._conn.fd
        next_heartbeat = next_position = time.monotonic()
        try:
            while not self._stopping.is_set():
                now = time.monotonic()
                deadline = min(next_heartbeat, next_position)
                if self._upload is not None:
                    deadline = min(deadline, self._upload.requested_at + ITEM_TIMEOUT)
                ready, _, _ = select.select([fd, self._wake_r], [], [], max(0.0, deadline - now))
                now = time.monotonic()
                if self._wake_r in ready:
                    self._wake_r.recv(64)
                if fd in ready:
                    while (msg := conn.recv_msg()) is not None:
                        with self._lock:
                            self._advance(time.monotonic())
                            self._handle(msg)
                now = time.monotonic()
                if now >= next_heartbeat:
                    self._send_heartbeat()
                    self._send_landed_state()
                    next_heartbeat = max(next_heartbeat + HEARTBEAT_PERIOD, now)
                if now >= next_position:
                    with self._lock:
                        self._advance(now)
                        self._send_position(now)
                    next_position = max(next_position + POSITION_PERIOD, now)
                if self._upload is not None and now >= self._upload.requested_at + ITEM_TIMEOUT:
                    self._upload_timeout()
        finally:
            conn.close()
            self._wake_r.close()
            self._wake_w.close()

    def stop(self) -> None:
        """Ask ``run()`` to return (from any thread or a signal handler)."""
        self._stopping.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass  # already woken, or already closed

    # --- motion -------------------------------------------------------------------------------

    def _record(self) -> None:
        self._track.append((self._t + self._unix, *self._p.tolist()))

    def _advance(self, now: float) -> None:
        """Fly from the last update to ``now`` (monotonic seconds) toward the goal."""
        dt = now - self._t
        if dt <= 0:
            return
        self._t = now
        if self._landing:
            self._descend(dt)
            return
        goal = self._goal()
        d = np.zeros(3) if goal is None else goal - self._p
        dist = float(np.linalg.norm(d))
        self._v = np.zeros(3)
        if dist > _EPS:
            step = min(self.speed * dt, dist)
            q = self._p + d * (step / dist)
            free = 1.0
            if self._polygon is not None and _inside(self._polygon, self._p[:2]):
                free = _exit_fraction(self._polygon, self._p[:2], q[:2])
                q = self._p + (q - self._p) * free
            if step < dist and free == 1.0:  # still on its way (neither there nor stopped by the fence)
                self._v = d * (self.speed / dist)
            self._p = q
        self._record()

    def _descend(self, dt: float) -> None:
        """Straight down at ``land_speed`` to the ground (no fence: a landing is not fenced)."""
        ground = float(self._frame.to_enu([self.home.lat, self.home.lon, self.ground])[2])
        left = self._p[2] - ground
        step = min(self.land_speed * dt, max(left, 0.0))
        self._v = np.array([0.0, 0.0, -self.land_speed if step < left else 0.0])
        self._p = self._p + np.array([0.0, 0.0, -step])
        state = (
            mavlink.MAV_LANDED_STATE_ON_GROUND if left - step <= _EPS else mavlink.MAV_LANDED_STATE_LANDING
        )
        if state != self._landed_state:
            self._landed_state = state
            self._send_landed_state()
        self._record()

    def _goal(self) -> np.ndarray | None:
        if self._polygon is None:
            return None if self._target is None else self._target
        lo, hi = self._slab
        if not (_inside(self._polygon, self._p[:2]) and lo - _EPS <= self._p[2] <= hi + _EPS):
            aim = self._p  # outside its fence: back in by the shortest way first
        elif self._target is None:
            return None
        else:
            aim = self._target
        xy = aim[:2] if _inside(self._polygon, aim[:2]) else _nearest_on_boundary(self._polygon, aim[:2])
        return np.array([xy[0], xy[1], min(max(aim[2], lo), hi)])

    # --- messages -----------------------------------------------------------------------------

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA" or getattr(msg, "target_system", self.sysid) not in (0, self.sysid):
            return
        if getattr(msg, "target_component", 0) not in (0, self.compid):
            return
        if kind == "SET_POSITION_TARGET_GLOBAL_INT":
            self._on_position_target(msg)
        elif kind == "MISSION_COUNT":
            self._on_mission_count(msg)
        elif kind == "MISSION_ITEM_INT":
            self._on_mission_item(msg)
        elif kind == "MISSION_REQUEST_LIST":
            self._on_request_list(msg)
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._on_item_request(msg)
        elif kind == "MISSION_CLEAR_ALL":
            self._on_clear_all(msg)
        elif kind == "COMMAND_LONG":
            self._on_command(msg)

    def _on_command(self, msg) -> None:
        self.commands.append(msg.command)
        if msg.command == mavlink.MAV_CMD_NAV_LAND:
            if not self._landing:
                log.info("vehicle %d: landing", self.sysid)
            self._landing, self._target = True, None
            result = mavlink.MAV_RESULT_ACCEPTED
        elif msg.command == mavlink.MAV_CMD_DO_SET_MODE:
            if self._landing:
                log.info("vehicle %d: landing ended (mode change)", self.sysid)
            self._landing, self._target = False, None
            result = mavlink.MAV_RESULT_ACCEPTED
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self._conn.mav.command_ack_send(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        self._send_landed_state()

    def _on_position_target(self, msg) -> None:
        if self._landing:
            self.targets_ignored += 1
            return
        if msg.type_mask & POSITION_BITS:
            log.warning("vehicle %d: position target without a position (type_mask %#x) ignored",
                        self.sysid, msg.type_mask)  # fmt: skip
            return
        if msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_INT:
            alt = msg.alt
        elif msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
            alt = msg.alt + self.home.alt
        else:
            log.warning("vehicle %d: position target in unsupported frame %d ignored",
                        self.sysid, msg.coordinate_frame)  # fmt: skip
            return
        try:
            self._target = self._frame.to_enu([msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt])
        except ValueError as e:
            log.warning("vehicle %d: position target ignored: %s", self.sysid, e)

    def _ack(self, sysid: int, compid: int, result: int, mission_type: int = FENCE) -> None:
        self._conn.mav.mission_ack_send(sysid, compid, result, mission_type)

    def _on_mission_count(self, msg) -> None:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.mission_type != FENCE:
            return self._ack(src, comp, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
        up = self._upload
        if up is not None and (up.sysid, up.compid) != (src, comp):
            return self._ack(src, comp, mavlink.MAV_MISSION_DENIED)  # someone else is uploading
        self._upload = None
        if msg.count == 0:  # an empty plan clears the fence
            self._set_fence(None)
            self.fence_uploads += 1
            return self._finish(src, comp, 0, mavlink.MAV_MISSION_ACCEPTED)
        if msg.count > MAX_VERTICES:
            return self._finish(src, comp, msg.count, mavlink.MAV_MISSION_NO_SPACE)
        self._upload = _Upload(src, comp, msg.count, [], time.monotonic())
        self._request(0)

    def _request(self, seq: int) -> None:
        up = self._upload
        up.requested_at = time.monotonic()
        self._conn.mav.mission_request_int_send(up.sysid, up.compid, seq, FENCE)

    def _upload_timeout(self) -> None:
        up = self._upload
        up.retries += 1
        if up.retries > RETRIES:
            log.warning("vehicle %d: fence upload abandoned, item %d never came", self.sysid, len(up.items))
            self._upload = None
            return self._ack(up.sysid, up.compid, mavlink.MAV_MISSION_OPERATION_CANCELLED)
        self._request(len(up.items))

    def _finish(self, sysid: int, compid: int, count: int, result: int) -> None:
        self._upload = None
        self._last_ack = (sysid, compid, count, result)
        self._ack(sysid, compid, result)

    def _on_mission_item(self, msg) -> None:
        if msg.mission_type != FENCE:
            return
        src, comp, up = msg.get_srcSystem(), msg.get_srcComponent(), self._upload
        if up is None or (up.sysid, up.compid) != (src, comp):
            last = self._last_ack
            if last is not None and last[:2] == (src, comp) and msg.seq == last[2] - 1:
                self._ack(src, comp, last[3])  # our ACK was lost and the last item came again
            return
        if msg.seq != len(up.items):  # out of sequence: dropped, the expected one asked for again
            return self._request(len(up.items))
        result = _check_item(msg, up.count, up.items)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            log.warning("vehicle %d: fence item %d refused (%s)", self.sysid, msg.seq,
                        mavlink.enums["MAV_MISSION_RESULT"][result].name)  # fmt: skip
            return self._finish(src, comp, up.count, result)
        up.items.append(msg)
        if len(up.items) < up.count:
            return self._request(len(up.items))
        fence = polygon = None
        exclusions = []
        for group in _polygons(up.items):
            vertices = np.array([[m.x * 1e-7, m.y * 1e-7] for m in group])
            first = group[0]
            alt = float(first.param3) if first.command == INCLUSION else self.home.alt
            try:
                local = self._frame.to_enu(np.c_[vertices, np.full(len(vertices), alt)])[:, :2]
            except ValueError:
                return self._finish(src, comp, up.count, mavlink.MAV_MISSION_INVALID_PARAM5_X)
            if not _simple(local):
                return self._finish(src, comp, up.count, mavlink.MAV_MISSION_INVALID)
            if first.command == EXCLUSION:
                exclusions.append(vertices)
            elif fence is not None:  # one inclusion polygon: the motion model knows no union
                return self._finish(src, comp, up.count, mavlink.MAV_MISSION_UNSUPPORTED)
            else:
                fence, polygon = Fence(vertices, float(first.param3), float(first.z)), local
        self._set_fence(fence, polygon, exclusions)
        self.fence_uploads += 1
        self._finish(src, comp, up.count, mavlink.MAV_MISSION_ACCEPTED)

    def _set_fence(
        self, fence: Fence | None, polygon: np.ndarray | None = None, exclusions: list | tuple = ()
    ) -> None:
        self._fence, self._polygon, self._exclusions = fence, polygon, tuple(exclusions)
        if fence is None:
            self._slab = (-math.inf, math.inf)
            return
        lat, lon = fence.vertices.mean(axis=0)
        z = self._frame.to_enu([[lat, lon, fence.floor], [lat, lon, fence.ceiling]])[:, 2]
        self._slab = (float(z[0]), float(z[1]))

    def _plan(self, sysid: int, compid: int) -> list:
        return plan_items(self._fence, self._exclusions, sysid, compid)

    def _on_request_list(self, msg) -> None:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        n = len(self._plan(src, comp)) if msg.mission_type == FENCE else 0
        self._conn.mav.mission_count_send(src, comp, n, msg.mission_type)

    def _on_item_request(self, msg) -> None:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        plan = self._plan(src, comp) if msg.mission_type == FENCE else []
        if msg.seq >= len(plan):
            return self._ack(src, comp, mavlink.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)
        self._conn.mav.send(plan[msg.seq])

    def _on_clear_all(self, msg) -> None:
        if msg.mission_type == FENCE:
            self._upload = None
            self._set_fence(None)
            self.fence_uploads += 1
        self._ack(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED, msg.mission_type)

    def _send_heartbeat(self) -> None:
        mode = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        self._conn.mav.heartbeat_send(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, mode, 0, mavlink.MAV_STATE_ACTIVE
        )

    def _send_landed_state(self) -> None:
        if not self._landing and self._landed_state != mavlink.MAV_LANDED_STATE_IN_AIR:
            ground = float(self._frame.to_enu([self.home.lat, self.home.lon, self.ground])[2])
            if self._p[2] - ground > 0.1 or self._target is not None:  # (off again)
                self._landed_state = mavlink.MAV_LANDED_STATE_IN_AIR
        self._conn.mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_MC, self._landed_state)

    def _send_position(self, now: float) -> None:
        boot_ms = int((now - self._boot) * 1000) & 0xFFFFFFFF
        lat, lon, alt = self._frame.to_geodetic(self._p).tolist()
        ve, vn, vu = self._v.tolist()
        hdg = round(math.degrees(math.atan2(ve, vn)) % 360 * 100) % 36000 if ve or vn else 65535
        self._conn.mav.global_position_int_send(
            boot_ms, deg_e7(lat), deg_e7(lon), round(alt * 1000), round((alt - self.home.alt) * 1000),
            round(vn * 100), round(ve * 100), round(-vu * 100), hdg,
        )  # fmt: skip
        if self.local_position:
            x, y, z = self._p.tolist()
            self._conn.mav.local_position_ned_send(boot_ms, y, x, -z, vn, ve, -vu)


# --- fence geometry (polygons (V, 2), local metres) --------------------------------------------


def _polygons(items: list) -> list[list]:
    """The items of a plan cut into polygons: each starts a run of ``param1`` items (the last
    run may be short while the upload is under way)."""
    out, start = [], 0
    while start < len(items):
        n = max(int(items[start].param1), 1)
        out.append(items[start : start + n])
        start += n
    return out


def _check_item(msg, count: int, before: list) -> int:
    """The MAV_MISSION_RESULT of one fence vertex, given the upload's items ``before`` it: it
    opens a polygon of ``param1`` vertices, or continues the one open (same command, count and,
    for an inclusion, the same floor and ceiling)."""
    m = mavlink
    groups = _polygons(before)
    first = groups[-1][0] if groups and len(groups[-1]) < int(groups[-1][0].param1) else None
    if msg.command not in (INCLUSION, EXCLUSION) or (first is not None and msg.command != first.command):
        return m.MAV_MISSION_UNSUPPORTED
    if msg.frame not in GLOBAL_FRAMES:
        return m.MAV_MISSION_UNSUPPORTED_FRAME
    if first is not None:
        if msg.param1 != first.param1:  # every vertex names its polygon's vertex count
            return m.MAV_MISSION_INVALID_PARAM1
    elif msg.param1 != int(msg.param1) or msg.param1 < 3 or len(before) + msg.param1 > count:
        return m.MAV_MISSION_INVALID_PARAM1
    if msg.param2 < 0 or msg.param2 != int(msg.param2):
        return m.MAV_MISSION_INVALID_PARAM2
    if abs(msg.x) > 900_000_000:
        return m.MAV_MISSION_INVALID_PARAM5_X
    if abs(msg.y) > 1_800_000_000:
        return m.MAV_MISSION_INVALID_PARAM6_Y
    if msg.command == EXCLUSION:
        return m.MAV_MISSION_ACCEPTED  # the whole column: no altitudes
    if not math.isfinite(msg.param3) or (first is not None and msg.param3 != first.param3):
        return m.MAV_MISSION_INVALID_PARAM3
    if not math.isfinite(msg.z) or msg.z <= msg.param3 or (first is not None and msg.z != first.z):
        return m.MAV_MISSION_INVALID_PARAM7
    return m.MAV_MISSION_ACCEPTED


def _edges(polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, 2) starts and (V, 2) ends of the polygon's edges."""
    return polygon, np.roll(polygon, -1, axis=0)


def _inside(polygon: np.ndarray, p: np.ndarray) -> bool:
    """Whether ``p`` (2,) lies in the polygon or on its boundary (within a nanometre)."""
    a, b = _edges(polygon)
    if _distance_to_boundary(polygon, p) <= _EPS:
        return True
    crosses = (a[:, 1] > p[1]) != (b[:, 1] > p[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x = a[:, 0] + (p[1] - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return bool(np.count_nonzero(crosses & (p[0] < x)) % 2)


def _closest_on_edges(polygon: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(V, 2): the point of each edge closest to ``p``."""
    a, b = _edges(polygon)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300), 0, 1)
    return a + t[:, None] * ab


def _distance_to_boundary(polygon: np.ndarray, p: np.ndarray) -> float:
    return float(np.min(np.linalg.norm(_closest_on_edges(polygon, p) - p, axis=1)))


def _nearest_on_boundary(polygon: np.ndarray, p: np.ndarray) -> np.ndarray:
    c = _closest_on_edges(polygon, p)
    return c[np.argmin(np.linalg.norm(c - p, axis=1))]


def _exit_fraction(polygon: np.ndarray, p: np.ndarray, q: np.ndarray) -> float:
    """How far along p → q (0–1) the segment stays in the polygon (``p`` inside): 1 unless it
    crosses an edge to the outside first."""
    a, b = _edges(polygon)
    d, e = q - p, b - a
    den = d[0] * e[:, 1] - d[1] * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((a[:, 0] - p[0]) * e[:, 1] - (a[:, 1] - p[1]) * e[:, 0]) / den
        u = ((a[:, 0] - p[0]) * d[1] - (a[:, 1] - p[1]) * d[0]) / den
    hits = np.sort(t[(np.abs(den) > 1e-300) & (t > _EPS) & (t < 1 - _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)])
    span = float(np.linalg.norm(d))
    for t_hit in hits.tolist():  # the first crossing that leads outside
        if not _inside(polygon, p + d * min(1.0, t_hit + 1e-6 / span)):
            return t_hit
    return 1.0


def _simple(polygon: np.ndarray) -> bool:
    """A polygon with area whose edges meet only at shared vertices (not self-intersecting)."""
    x, y = polygon[:, 0], polygon[:, 1]
    if abs(float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))) < 1e-6:
        return False
    a, b = _edges(polygon)
    n = len(polygon)
    for i in range(n):  # O(V²) over at most MAX_VERTICES edges, once per upload
        for j in range(i + 2, n):
            if i == 0 and j == n - 1:
                continue  # neighbours through the closing vertex
            if _segments_cross(a[i], b[i], a[j], b[j]):
                return False
    return True


def _segments_cross(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    o1, o2, o3, o4 = orient(p1, p2, q1), orient(p1, p2, q2), orient(q1, q2, p1), orient(q1, q2, p2)
    return bool(o1 != o2 and o3 != o4)


# --- command line -------------------------------------------------------------------------------


def serve(vehicle: SimVehicle) -> None:
    """Run ``vehicle`` in this (main) thread until SIGINT or SIGTERM."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: vehicle.stop())
    log.info("vehicle %d at %.7f, %.7f, %.2f m; speed %g m/s", vehicle.sysid, vehicle.home.lat,
             vehicle.home.lon, vehicle.home.alt, vehicle.speed)  # fmt: skip
    vehicle.run()
    log.info("vehicle %d stopped", vehicle.sysid)
