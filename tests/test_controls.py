"""Operators' controls in the engine, in simulated time: hold, land, resume; right of way by
priority and for emergencies, whose way ahead is cleared; and the REST surface with its audit."""

from __future__ import annotations

from unittest import mock

import numpy as np
import pytest
from service_server import Server

import service.engine as engine_mod
from airspace.osm import load_map
from airspace.policy import load_policy
from service.engine import (
    COMMANDED_PRIORITY,
    EMERGENCY_PRIORITY,
    LEAVING_PRIORITY,
    PRIORITY_STEP,
    TOP_PRIORITY,
    Command,
    Engine,
)
from service.settings import DEFAULT_MAP, DEFAULT_MODEL

WORLD = load_map(DEFAULT_MAP)
POLICY = load_policy(DEFAULT_MODEL)
DT = 0.1
T0 = 5_000.0


def step(e: Engine, pos: dict[str, list[float]], now: float) -> None:
    """Every UAV reports where it is, the engine ticks, each flies to its lease's target."""
    for uav, p in pos.items():
        e.ingest(uav, p, [0.0, 0.0, 0.0], now, now=now)
    e.step(now)
    for uav in pos:
        d = e.lease_dict(e.slot_of[uav])
        if d is not None:
            pos[uav] = d["target"]


def overlaps(e: Engine, now: float) -> list[tuple[str, str]]:
    """Reference: pairs of valid leases with a common interior (every pair, no grids)."""
    ls = [(u, e.lease_dict(s)) for u, s in e.slot_of.items()]
    ls = [(u, d) for u, d in ls if d is not None and d["valid_until"] > now]
    lo = np.array([d["min"] for _, d in ls]).reshape(-1, 3)
    hi = np.array([d["max"] for _, d in ls]).reshape(-1, 3)
    common = np.all(np.minimum(hi[:, None], hi[None]) - np.maximum(lo[:, None], lo[None]) > 1e-9, axis=-1)
    i, j = np.nonzero(np.triu(common, 1))
    return [(ls[a][0], ls[b][0]) for a, b in zip(i.tolist(), j.tolist(), strict=True)]


def open_cell(x: float, y: float, z: float) -> list[float]:
    cell = WORLD.cell_index(np.array([x, y, z]))
    assert not WORLD.blocked[WORLD.key(cell)], (x, y, z)
    return WORLD.cell_centre(cell).tolist()


def test_hold_keeps_a_uav_where_it_is_and_resume_lets_it_go_on():
    e = Engine(WORLD, POLICY)
    e.register("u")
    e.set_destination("u", open_cell(40, -52, 20))
    pos, now = {"u": open_cell(-40, -52, 20)}, T0
    for _ in range(5):
        step(e, pos, now)
        now += DT
    e.set_command(["u"], Command.HOLD)
    step(e, pos, now)
    held_at = list(pos["u"])
    for _ in range(20):
        now += DT
        step(e, pos, now)
        d = e.lease_dict(e.slot_of["u"])
        assert pos["u"] == held_at and d["target"] == held_at, d
        assert np.prod(np.subtract(d["max"], d["min"])) == pytest.approx(WORLD.cell**3)  # just its cell
        assert e.uav_view(e.slot_of["u"], now)["state"] == "held"
    e.set_command(["u"], Command.NONE)
    for _ in range(200):
        now += DT
        step(e, pos, now)
        if e.uav_view(e.slot_of["u"], now)["state"] == "arrived":
            break
    assert e.uav_view(e.slot_of["u"], now)["state"] == "arrived"


def test_land_takes_uavs_straight_down_to_the_ground_or_a_roof_one_above_the_other():
    e = Engine(WORLD, POLICY)
    roof = WORLD.buildings[int(np.argmax(WORLD.buildings[:, 1, 2] - WORLD.buildings[:, 0, 2]))]
    over_roof = [(roof[0, 0] + roof[1, 0]) / 2, (roof[0, 1] + roof[1, 1]) / 2, roof[1, 2] + 5.5]
    starts = {"low": open_cell(0, -60, 10), "high": open_cell(0, -60, 20), "roof": open_cell(*over_roof)}
    pos = dict(starts)
    for uav in pos:
        e.register(uav)
    now = T0
    step(e, pos, now)
    e.set_command(list(pos), Command.LAND)
    for _ in range(60):
        now += DT
        before = {u: list(p) for u, p in pos.items()}
        step(e, pos, now)
        assert not overlaps(e, now)
        for u in pos:  # straight down, never up or sideways
            assert pos[u][:2] == before[u][:2] and pos[u][2] <= before[u][2], u
    states = {u: e.uav_view(e.slot_of[u], now)["state"] for u in pos}
    assert states["low"] == "landed" and pos["low"][2] == WORLD.cell / 2  # on the ground
    assert states["roof"] == "landed"
    key = WORLD.key(WORLD.cell_index(np.array(pos["roof"])))
    assert WORLD.blocked[key + WORLD.action_offsets[engine_mod.DOWN]] and pos["roof"][2] > roof[1, 2]
    # the upper one waits on the lower one's cell above it (it cannot land into it)
    assert pos["high"][2] == pos["low"][2] + WORLD.cell and states["high"] == "landing"


def test_right_of_way_emergency_then_commands_then_leaving_then_priority_then_mission_age():
    """The shield's priorities as the engine composes them (the shield never lets a UAV be
    pushed by one of lower priority: tests/test_shield.py)."""
    e = Engine(WORLD, POLICY)
    ids = ["old-p0", "new-p0", "new-p3", "emergency-p0", "held-p9", "idle"]
    pos = {u: open_cell(-60 + 8 * i, -52, 20) for i, u in enumerate(ids)}
    now = T0
    for i, u in enumerate(ids):
        e.register(u)
        if u != "idle":
            e.set_destination(u, open_cell(60, -60 + i, 20))
    for u in ids:
        e.ingest(u, pos[u], [0.0, 0.0, 0.0], now, now=now)
    e.step(now)
    e.mission_tick[e.slot_of["old-p0"]] -= 50  # an older mission
    e.set_priority("new-p3", 3)
    e.set_priority("held-p9", 9)
    e.set_emergency("emergency-p0", True)
    e.set_command(["held-p9"], Command.HOLD)
    seen = {}
    real = engine_mod.shield

    def spy(batch, cells, prefs, priority, *a, **kw):
        seen["priority"] = priority[0].copy()
        return real(batch, cells, prefs, priority, *a, **kw)

    now += DT
    for u in ids:
        e.ingest(u, pos[u], [0.0, 0.0, 0.0], now, now=now)
    with mock.patch.object(engine_mod, "shield", spy):
        e.step(now)
    order = np.flatnonzero(~np.isnan(e.tel_rx[: e.capacity]))
    pr = {e.ids[s]: seen["priority"][i] for i, s in enumerate(order.tolist())}
    assert pr["emergency-p0"] >= EMERGENCY_PRIORITY and pr["emergency-p0"] < TOP_PRIORITY
    assert pr["held-p9"] == COMMANDED_PRIORITY
    assert LEAVING_PRIORITY > pr["new-p3"] >= 3 * PRIORITY_STEP
    assert 3 * PRIORITY_STEP > pr["old-p0"] > pr["new-p0"] > 0 == pr["idle"]


def test_an_emergency_crosses_a_busy_street_on_its_direct_way():
    """100 UAVs cross a street back and forth, north to south and back; an emergency flies along
    it, west to east: every tick it moves one cell east (its way ahead is cleared of them), and
    no two leases overlap. Without the clearing it has to wait for them (4 hover steps here)."""
    rng = np.random.default_rng(3)
    e = Engine(WORLD, POLICY)
    c = WORLD.cell_centre(WORLD.key_to_index(WORLD.free_keys))
    band = (c[:, 2] > 17) & (c[:, 2] < 23) & (np.abs(c[:, 0]) < 60)
    south = WORLD.free_keys[band & (c[:, 1] > -60) & (c[:, 1] < -55)]
    north = WORLD.free_keys[band & (c[:, 1] > -49) & (c[:, 1] < -44)]
    a, b = rng.choice(south, 100, replace=False), rng.choice(north, 100, replace=False)
    going_north = rng.random(100) < 0.5
    starts = WORLD.key_to_index(np.where(going_north, a, b))
    dests = WORLD.key_to_index(np.where(going_north, b, a))
    pos = {}
    for i in range(100):
        e.register(f"u{i}")
        e.set_destination(f"u{i}", WORLD.cell_centre(dests[i]).tolist())
        pos[f"u{i}"] = WORLD.cell_centre(starts[i]).tolist()
    e.register("ems")
    start, goal = open_cell(-70, -52, 20), open_cell(70, -52, 20)
    e.set_destination("ems", goal)
    e.set_emergency("ems", True)
    pos["ems"] = start
    north_of = {f"u{i}": bool(going_north[i]) for i in range(100)}

    def back_across() -> None:
        for u, s in e.slot_of.items():
            if u != "ems" and e.uav_view(s, now)["state"] == "arrived":
                north_of[u] = not north_of[u]
                e.set_destination(
                    u,
                    WORLD.cell_centre(
                        WORLD.key_to_index(rng.choice(north if north_of[u] else south))
                    ).tolist(),
                )

    now = T0
    e.set_command(["ems"], Command.HOLD)
    for _ in range(10):  # the traffic starts (the emergency holds meanwhile)
        step(e, pos, now)
        back_across()
        now += DT
    e.set_command(["ems"], Command.NONE)
    xs = [pos["ems"][0]]
    for _ in range(int(goal[0] - start[0]) + 10):
        step(e, pos, now)
        assert not overlaps(e, now)
        back_across()
        xs.append(pos["ems"][0])
        now += DT
        if pos["ems"] == goal:
            break
    assert pos["ems"] == goal, xs
    assert np.all(np.diff(xs) == WORLD.cell), xs  # no hover, no detour
    assert e.violations_total == 0


# --- REST -----------------------------------------------------------------------------------------


def test_commands_priority_emergency_over_rest_with_audit(tmp_path):
    with Server(tmp_path) as s, s.client() as admin:
        r = admin.post("/v1/tokens", json={"scope": "operator", "name": "control room"})
        op_token, op_id = r.json()["token"], r.json()["id"]
        made = {u: admin.post("/v1/uavs", json={"id": u, "priority": 2}).json() for u in ("a", "b")}
        assert made["a"]["uav"]["priority"] == 2 and made["a"]["uav"]["command"] is None
        with s.client(op_token) as op, s.client(made["a"]["token"]) as a:
            r = op.post("/v1/commands", json={"command": "hold", "all": True, "reason": "drill"})
            assert r.status_code == 200 and sorted(r.json()["uavs"]) == ["a", "b"]
            assert a.get("/v1/uavs/a").json()["command"] == "hold"
            assert op.post("/v1/commands", json={"command": "land", "uavs": ["a", "nope"]}).status_code == 404
            assert a.get("/v1/uavs/a").json()["command"] == "hold"  # (nothing changed)
            r = op.post("/v1/commands", json={"command": "land", "uavs": ["a"], "all": True})
            assert r.status_code == 422 and "exactly one" in r.text
            assert a.post("/v1/commands", json={"command": "resume", "all": True}).status_code == 403
            assert op.post("/v1/commands", json={"command": "resume", "uavs": ["a"]}).json()["uavs"] == ["a"]
            assert op.put("/v1/uavs/a/priority", json={"priority": 7}).json()["priority"] == 7
            assert op.put("/v1/uavs/a/priority", json={"priority": 1001}).status_code == 422
            assert a.put("/v1/uavs/a/priority", json={"priority": 9}).status_code == 403  # not its own call
            assert a.post("/v1/uavs/a/emergency", json={"reason": "low battery"}).json()["emergency"] is True
            assert a.post("/v1/uavs/b/emergency", json={"reason": "x"}).status_code == 403
            assert op.delete("/v1/uavs/a/emergency").json()["emergency"] is False
            entries = op.get("/v1/audit").json()["entries"]
            assert [(x["action"], x["target"]) for x in entries][:5] == [
                ("uav.emergency_end", "a"), ("uav.emergency", "a"), ("uav.priority", "a"),
                ("command.resume", "a"), ("command.hold", "all"),
            ]  # fmt: skip
            assert entries[0]["by"] == op_id and entries[1]["by"] == made["a"]["token_id"]
            assert entries[4]["detail"]["reason"] == "drill"
