"""Constraints as MAVLink exclusion fences: the simulator's side of a fence plan with inclusion and
exclusion polygons, the bridge's uploads as the active set changes (against a scripted
``GET /v1/constraints``, so without the server), and end to end through a real server: a
constraint created by REST shows up in the vehicle as an exclusion polygon, and deleting it clears it."""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
from service_server import Server
from test_mavlink import HOME, Gcs, running_bridge, running_sim, udp_port, wait_for

from airspace.geodesy import EnuFrame
from airspace.world import GeoOrigin
from clients.mavlink import BridgeConfig, Exclusion, constraint_exclusion, lease_fence
from clients.mavlink._mav import mavlink, plan_items
from clients.sdk import Constraint

FENCE = mavlink.MAV_MISSION_TYPE_FENCE
EXCLUSION = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
DEADLINE = 20.0
"""Seconds within which a change of the constraints must reach the vehicle (a hang bound: the
bridge polls every 0.2 s here)."""
WAIT = 60.0


def square(frame: EnuFrame, x0: float, y0: float, size: float) -> np.ndarray:
    """(4, 2) lat°, lon° of an ENU square, counter-clockwise."""
    corners = [[x0, y0, 0], [x0 + size, y0, 0], [x0 + size, y0 + size, 0], [x0, y0 + size, 0]]
    return frame.to_geodetic(corners)[:, :2]


def same_polygons(got: list[np.ndarray], want: list, atol: float = 1e-7) -> bool:
    return len(got) == len(want) and all(
        g.shape == np.shape(w) and np.allclose(g, w, atol=atol, rtol=0)
        for g, w in zip(got, want, strict=True)
    )


# --- the simulator's side ------------------------------------------------------------------------


def test_simulator_takes_a_plan_of_inclusion_and_exclusion_polygons():
    gcs = Gcs()
    frame = EnuFrame(HOME)
    with running_sim(f"udpout:127.0.0.1:{gcs.port}", 1, HOME.lat, HOME.lon, HOME.alt) as sim:
        gcs.recv("HEARTBEAT", timeout=3)
        lease = lease_fence([-2, -2, -1], [2, 2, 3], frame)
        a, b = square(frame, 10, 10, 5), square(frame, -30, 5, 8)
        hexagon = frame.to_geodetic(
            [[20 * np.cos(t), 20 * np.sin(t) - 60, 0] for t in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
        )[:, :2]

        items = plan_items(lease, [a, Exclusion("b", tuple(map(tuple, b))), hexagon], 1, 1)
        assert len(items) == 4 + 4 + 4 + 6 and [m.seq for m in items] == list(range(18))
        assert {m.command for m in items[4:]} == {EXCLUSION} and all(m.z == m.param3 == 0 for m in items[4:])
        assert [m.param1 for m in items] == [4] * 12 + [6] * 6
        assert gcs.upload(items) == mavlink.MAV_MISSION_ACCEPTED
        np.testing.assert_allclose(sim.fence.vertices, lease.vertices, atol=1e-7)
        assert same_polygons(sim.exclusions, [a, b, hexagon])

        # the download gives the whole plan back
        gcs.send(mavlink.MAVLink_mission_request_list_message(1, 1, FENCE))
        assert gcs.recv("MISSION_COUNT", mission_type=FENCE).count == 18
        gcs.send(mavlink.MAVLink_mission_request_int_message(1, 1, 13, FENCE))
        item = gcs.recv("MISSION_ITEM_INT", seq=13)
        assert (item.x, item.y, item.command, item.param1) == (items[13].x, items[13].y, EXCLUSION, 6)

        # exclusions alone (guided mode: no lease fence), then malformed plans: refused, kept
        assert gcs.upload(plan_items(None, [b], 1, 1)) == mavlink.MAV_MISSION_ACCEPTED
        assert sim.fence is None and same_polygons(sim.exclusions, [b])

        def bad(items, seq: int, **changes):
            for name, value in changes.items():
                setattr(items[seq], name, value)
            return items

        bow_tie = plan_items(None, [a[[0, 2, 1, 3]]], 1, 1)
        cases = [
            (plan_items(None, [a[:2]], 1, 1), mavlink.MAV_MISSION_INVALID_PARAM1),  # two vertices
            (bad(plan_items(None, [a, b], 1, 1), 2, param1=5.0), mavlink.MAV_MISSION_INVALID_PARAM1),
            (bad(plan_items(None, [a], 1, 1), 3, command=mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION),
             mavlink.MAV_MISSION_UNSUPPORTED),  # a polygon of two kinds
            (bad(plan_items(None, [a], 1, 1), 1, y=1_810_000_000), mavlink.MAV_MISSION_INVALID_PARAM6_Y),
            (plan_items(lease, [], 1, 1) + plan_items(lease, [], 1, 1), mavlink.MAV_MISSION_UNSUPPORTED),
            (bow_tie, mavlink.MAV_MISSION_INVALID),
        ]  # fmt: skip
        for plan, result in cases:
            for seq, m in enumerate(plan):
                m.seq = seq
            assert gcs.upload(plan) == result, mavlink.enums["MAV_MISSION_RESULT"][result].name
            assert sim.fence is None and same_polygons(sim.exclusions, [b])
        assert gcs.upload(plan_items(None, [a] * 17, 1, 1)) == mavlink.MAV_MISSION_NO_SPACE  # 64 + 4

        # an empty plan clears everything, and so does MISSION_CLEAR_ALL
        assert gcs.upload([]) == mavlink.MAV_MISSION_ACCEPTED
        assert sim.fence is None and sim.exclusions == []
        assert gcs.upload(plan_items(lease, [a], 1, 1)) == mavlink.MAV_MISSION_ACCEPTED
        gcs.send(mavlink.MAVLink_mission_clear_all_message(1, 1, FENCE))
        assert gcs.recv("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
        assert sim.fence is None and sim.exclusions == []
    gcs.conn.close()


# --- the bridge against a scripted constraints endpoint --------------------------------------------


def constraint(cid: str, outline, *, active: bool = True, geo: bool = True) -> dict:
    outline = np.asarray(outline).tolist()
    return {
        "id": cid,
        "volume": {"polygon": outline, "altitude": [0.0, 100.0]},
        "enu": {"outline": [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]], "z": [0.0, 100.0]},  # (not used)
        "geo": {"outline": outline, "altitude": [0.0, 100.0]} if geo else None,
        "cells": 10,
        "start": None,
        "end": None,
        "active": active,
        "reason": "test",
        "created_by": "admin",
        "created_at": "2026-01-01T00:00:00Z",
    }


class ConstraintsEndpoint:
    """``GET /v1/constraints`` on loopback answering ``constraints`` (or ``status``); every other
    path 404, so that the bridge's registrations fail and it only uploads fences."""

    def __init__(self):
        self.constraints: list[dict] = []
        self.status = 200
        self.reads = 0
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802
                if self.path.startswith("/v1/constraints"):
                    outer.reads += 1
                    status, doc = outer.status, {"constraints": outer.constraints}
                else:
                    status, doc = 404, {"error": "not here", "detail": []}
                if status != 200:
                    doc = {"error": f"scripted {status}", "detail": []}
                body = json.dumps(doc).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            do_POST = do_GET  # noqa: N815

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self) -> ConstraintsEndpoint:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def test_constraint_exclusion_drops_a_closing_vertex_and_skips_no_geo():
    ring = [[60.0, 24.0], [60.001, 24.0], [60.001, 24.001], [60.0, 24.0]]
    e = constraint_exclusion(Constraint.model_validate(constraint("c", ring)))
    assert e == Exclusion("c", ((60.0, 24.0), (60.001, 24.0), (60.001, 24.001)))
    assert constraint_exclusion(Constraint.model_validate(constraint("c", ring, geo=False))) is None


@pytest.mark.parametrize("mode", ["guided", "fence"])
def test_bridge_uploads_the_active_constraints_as_exclusion_fences(mode, caplog):
    caplog.set_level(logging.INFO, logger="pharos.mavlink.bridge")
    frame = EnuFrame(HOME)
    a, b, c = square(frame, 10, 10, 5), square(frame, -30, 5, 8), square(frame, 0, -40, 3)
    port = udp_port()
    with contextlib.ExitStack() as stack:
        api = stack.enter_context(ConstraintsEndpoint())
        api.constraints = [
            constraint("b", b),
            constraint("later", c, active=False),
            constraint("x", a, geo=False),
        ]
        config = BridgeConfig(f"udpin:127.0.0.1:{port}", api.url, "token", mode=mode, origin=HOME,
                              constraints_every=0.2)  # fmt: skip
        bridge = stack.enter_context(running_bridge(config))
        sim = stack.enter_context(running_sim(f"udpout:127.0.0.1:{port}", 3, HOME.lat, HOME.lon, HOME.alt))

        # the active one with an outline; not the future one, not the one without geo
        wait_for(lambda: same_polygons(sim.exclusions, [b]), DEADLINE, "the exclusion fence of b")
        assert sim.fence is None  # (no lease: nothing to include)
        v = bridge.vehicles[3]
        wait_for(lambda: not v.uploading, WAIT, "the upload's end")
        assert [e.id for e in v.exclusions_held] == ["b"]

        # a change of the set goes up (sorted by id); an unchanged set does not go up again
        uploads = sim.fence_uploads
        api.constraints = [constraint("b", b), constraint("later", c), constraint("a", a)]
        wait_for(lambda: same_polygons(sim.exclusions, [a, b, c]), DEADLINE, "a, b and later")
        reads = api.reads
        wait_for(lambda: api.reads >= reads + 5, WAIT, "more reads")
        assert sim.fence_uploads == uploads + 1

        # the server away: the fences stay, said once; back: a change goes up again
        api.status = 503
        reads = api.reads
        wait_for(lambda: api.reads >= reads + 6, WAIT, "failed reads")
        assert same_polygons(sim.exclusions, [a, b, c])
        api.constraints, api.status = [constraint("a", a)], 200
        wait_for(lambda: same_polygons(sim.exclusions, [a]), DEADLINE, "a alone")

        # an empty set clears the exclusions
        api.constraints = []
        wait_for(lambda: sim.exclusions == [] and not v.uploading, DEADLINE, "no exclusions")
        assert v.exclusions_held == ()
    said = [r.getMessage() for r in caplog.records]
    assert sum("constraints not read" in m for m in said) == 1, said
    assert sum("constraints read again" in m for m in said) == 1
    assert sum("'x' has no WGS84 outline" in m for m in said) == 1


def test_a_vehicle_without_room_keeps_flying_without_exclusions(caplog):
    """More exclusion items than the vehicle holds (64): said once, and the plan goes up without them."""
    frame = EnuFrame(HOME)
    port = udp_port()
    squares = [square(frame, 10 * i, 50, 5) for i in range(17)]  # 68 items
    with contextlib.ExitStack() as stack:
        api = stack.enter_context(ConstraintsEndpoint())
        api.constraints = [constraint(f"c{i:02}", s) for i, s in enumerate(squares)]
        config = BridgeConfig(f"udpin:127.0.0.1:{port}", api.url, "token", mode="guided", origin=HOME,
                              constraints_every=0.2)  # fmt: skip
        bridge = stack.enter_context(running_bridge(config))
        sim = stack.enter_context(running_sim(f"udpout:127.0.0.1:{port}", 4, HOME.lat, HOME.lon, HOME.alt))
        wait_for(lambda: 4 in bridge.vehicles and len(bridge.vehicles[4].exclusions_held) == 17, DEADLINE,
                 "the bridge to give up on the exclusions")  # fmt: skip
        assert sim.exclusions == []
        api.constraints = api.constraints[:16]  # 64 items: they fit
        wait_for(lambda: same_polygons(sim.exclusions, squares[:16]), DEADLINE, "16 exclusions")
    assert sum("has no room" in r.getMessage() for r in caplog.records) == 1


# --- end to end through a real server ----------------------------------------------------------------


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("mavlink-fences")) as s:
        yield s


@pytest.mark.parametrize("mode", ["guided", "fence"])
def test_a_constraint_made_by_rest_becomes_an_exclusion_fence(server, mode):
    """In fence mode the plan also carries the lease's inclusion polygon, which stays."""
    sysid = {"guided": 31, "fence": 32}[mode]
    admin = server.client()
    origin = GeoOrigin(**admin.get("/v1/airspace/map").json()["origin"])
    frame = EnuFrame(origin)
    port = udp_port()
    config = BridgeConfig(f"udpin:127.0.0.1:{port}", server.url, server.admin_token, mode=mode,
                          constraints_every=0.5)  # fmt: skip
    with contextlib.ExitStack() as stack:
        stack.enter_context(running_bridge(config))
        start = frame.to_geodetic([0.0, -20.0, 28.5])
        sim = stack.enter_context(running_sim(f"udpout:127.0.0.1:{port}", sysid, *start, speed=19.0))
        uav = f"mav-{sysid}"
        wait_for(lambda: admin.get(f"/v1/uavs/{uav}").status_code == 200, WAIT, "the registration", 0.1)
        if mode == "fence":
            wait_for(lambda: sim.fence is not None, WAIT, "the lease's fence")

        box = admin.post(
            "/v1/constraints",
            json={"id": "fence-box", "volume": {"box": {"min": [20, 20, 25], "max": [30, 28, 33]}},
                  "reason": "crane lift"},
        )  # fmt: skip
        assert box.status_code == 201, box.text
        lat, lon = frame.to_geodetic([[-40, 30, 0], [-30, 30, 0], [-35, 40, 0]])[:, :2].T
        ring = [[float(y), float(x)] for y, x in zip(lat, lon, strict=True)]
        polygon = admin.post(
            "/v1/constraints",
            json={"id": "fence-poly", "reason": "event",
                  "volume": {"polygon": ring, "altitude": [origin.alt + 25, origin.alt + 33]}},
        )  # fmt: skip
        assert polygon.status_code == 201, polygon.text
        made = sorted([box.json(), polygon.json()], key=lambda c: c["id"])
        want = [constraint_exclusion(Constraint.model_validate(c)).vertices for c in made]
        assert [len(w) for w in want] == [4, 3]
        began = time.monotonic()
        wait_for(lambda: same_polygons(sim.exclusions, want), DEADLINE, "the exclusion fences")
        # to 1e-7° (the items' resolution), the server's own geo.outline
        for got, c in zip(sim.exclusions, made, strict=True):
            np.testing.assert_allclose(got, np.asarray(c["geo"]["outline"])[: len(got)], atol=1e-7, rtol=0)
        assert time.monotonic() - began < DEADLINE

        assert admin.delete("/v1/constraints/fence-box").status_code == 200
        wait_for(lambda: same_polygons(sim.exclusions, want[1:]), DEADLINE, "fence-box gone")
        assert admin.delete("/v1/constraints/fence-poly").status_code == 200
        wait_for(lambda: sim.exclusions == [], DEADLINE, "no exclusion fences")
        assert (sim.fence is not None) == (mode == "fence")  # the lease's fence stays
        if mode == "fence":
            lease = admin.get(f"/v1/uavs/{uav}/lease").json()
            assert lease["kind"] == "normal" and admin.get(f"/v1/uavs/{uav}").json()["violations"] == 0
    assert admin.delete(f"/v1/uavs/{uav}").status_code == 204
