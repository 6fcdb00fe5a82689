"""The SDK's operator controls against a real ``pharos serve``, sync and async: hold, land and
resume by list, box and all (the UAV's state follows: held, landing, landed), priority,
emergencies by the UAV's own token and by an operator, the errors (403, 404, 422, and the checks
made before sending) and the audit entries. Every wait is a hang bound, never a timing claim."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest
from service_server import Server

from clients.fleet import world_from_map
from clients.sdk import (
    COMMANDED_STATES,
    UAV_STATES,
    AsyncPharosClient,
    CommandDone,
    Forbidden,
    NotFound,
    PharosClient,
    Uav,
    ValidationFailed,
)

WAIT = 60.0
"""Seconds a state may take to show (a hang bound: it takes a few ticks)."""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("sdk-controls")) as s:
        yield s


@pytest.fixture(scope="module")
def world(server):
    with PharosClient(server.url, server.admin_token) as admin:
        return world_from_map(admin.map())


def free_cell(world, x: float, y: float, z: float) -> tuple[float, float, float]:
    """The centre of the free cell nearest to (x, y, z) with a free cell below it."""
    centres = world.cell_centre(world.key_to_index(world.destination_keys))
    order = np.argsort(np.linalg.norm(centres - np.array([x, y, z]), axis=1))
    return tuple(float(v) for v in centres[order[0]])


def operator(server) -> tuple[str, str]:
    with PharosClient(server.url, server.admin_token) as admin:
        token = admin.create_token("operator", name="control room")
    return token.token, token.id


def fly_until(uav: PharosClient, uav_id: str, start, want: str, timeout: float = WAIT) -> Uav:
    """Report and follow the leases (to each target) until the UAV's state is ``want``."""
    position, deadline = tuple(start), time.monotonic() + timeout
    while time.monotonic() < deadline:
        uav.send_telemetry(uav_id, position)
        view = uav.get_uav(uav_id)
        if view.state == want:
            return view
        if view.lease is not None and view.lease.valid_at():
            position = view.lease.target
        time.sleep(0.05)
    raise AssertionError(f"{uav_id} not {want} after {timeout} s: {uav.get_uav(uav_id)}")


def test_states_of_the_model_name_the_commanded_ones():
    assert set(COMMANDED_STATES) <= set(UAV_STATES)
    assert Uav.model_validate(
        {"id": "old", "state": "idle", "position": None, "velocity": None, "destination": None,
         "telemetry_age": None, "lease": None, "violations": 0}
    ).command is None  # (a server from before the controls)  # fmt: skip


def test_commands_priority_and_emergencies_sync(server, world):
    op_token, op_id = operator(server)
    a0, b0 = free_cell(world, -30, -52, 20), free_cell(world, -20, -52, 20)
    c0 = free_cell(world, 40, 40, 20)
    with PharosClient(server.url, server.admin_token) as admin, PharosClient(server.url, op_token) as op:
        ra = admin.register_uav("s-a", position=a0, priority=3)
        rb = admin.register_uav("s-b", position=b0)
        admin.register_uav("s-c", position=c0)
        assert ra.uav.priority == 3 and ra.uav.command is None and not ra.uav.emergency
        assert rb.uav.priority == 0
        with PharosClient(server.url, ra.token) as a, PharosClient(server.url, rb.token) as b:
            fly_until(a, "s-a", a0, "idle")

            # hold by list, resume
            done = op.command("hold", uavs=["s-a"], reason="traffic")
            assert isinstance(done, CommandDone) and done.command == "hold" and done.uavs == ["s-a"]
            held = fly_until(a, "s-a", a0, "held")
            assert held.command == "hold" and held.position == pytest.approx(a0)
            assert op.command("resume", uavs=["s-a"]).uavs == ["s-a"]
            assert fly_until(a, "s-a", a0, "idle").command is None

            # by box: the UAVs whose position lies in it, not the one outside
            lo, hi = np.minimum(a0, b0) - 1.0, np.maximum(a0, b0) + 1.0
            done = op.command("hold", box=(lo.tolist(), hi.tolist()))
            assert sorted(done.uavs) == ["s-a", "s-b"]
            assert op.get_uav("s-c").command is None
            assert b.get_uav("s-b").command == "hold"
            fly_until(a, "s-a", a0, "held")
            # all: every UAV of the server
            done = op.command("resume", all=True)
            assert {"s-a", "s-b", "s-c"} <= set(done.uavs)
            assert [op.get_uav(u).command for u in ("s-a", "s-b", "s-c")] == [None] * 3

            # land: straight down until it stands on the ground (or a roof)
            assert op.command("land", uavs=["s-a"]).uavs == ["s-a"]
            landed = fly_until(a, "s-a", a0, "landed")
            assert landed.command == "land" and landed.position[:2] == pytest.approx(a0[:2])
            assert landed.position[2] < a0[2]
            op.command("resume", uavs=["s-a"])
            assert op.get_uav("s-a").command is None

            # errors: nothing changes
            with pytest.raises(NotFound):
                op.command("land", uavs=["s-a", "nope"])
            assert op.get_uav("s-a").command is None
            with pytest.raises(ValidationFailed):
                op.command("take off", all=True)
            with pytest.raises(Forbidden):
                a.command("hold", all=True)
            for bad in ({}, {"uavs": ["s-a"], "all": True}, {"uavs": "s-a"}, {"box": ((0, 0), (1, 1))}):
                with pytest.raises(ValueError):
                    op.command("hold", **bad)

            # priority: operators only, 0–1000
            assert op.set_priority("s-a", 7).priority == 7 and a.get_uav("s-a").priority == 7
            with pytest.raises(ValidationFailed) as e:
                op.set_priority("s-a", 1001)
            assert any("priority" in f for f in e.value.fields)
            with pytest.raises(Forbidden):
                a.set_priority("s-a", 9)
            with pytest.raises(NotFound):
                op.set_priority("nope", 1)
            assert a.get_uav("s-a").priority == 7

            # emergencies: the UAV's own token or an operator's
            assert a.declare_emergency("s-a", "low battery").emergency is True
            with pytest.raises(Forbidden):
                a.declare_emergency("s-b", "not mine")
            with pytest.raises(ValidationFailed):
                a.declare_emergency("s-a", "")
            assert op.end_emergency("s-a").emergency is False
            assert op.declare_emergency("s-b", "lost link").emergency is True
            assert b.end_emergency("s-b").emergency is False
            with pytest.raises(NotFound):
                op.declare_emergency("nope", "x")
            with pytest.raises(Forbidden):
                a.audit()

        entries = op.audit(11)
        got = [(x.action, x.target, x.by) for x in entries]
        assert got[:6] == [
            ("uav.emergency_end", "s-b", rb.token_id),
            ("uav.emergency", "s-b", op_id),
            ("uav.emergency_end", "s-a", op_id),
            ("uav.emergency", "s-a", ra.token_id),
            ("uav.priority", "s-a", op_id),
            ("command.resume", "s-a", op_id),
        ]
        assert entries[3].detail["reason"] == "low battery"
        assert entries[4].detail["priority"] == 7
        actions = [x.action for x in entries[6:]]
        assert actions == ["command.land", "command.resume", "command.hold", "command.resume", "command.hold"]
        assert entries[7].target == "all" and entries[8].target.startswith("box")
        assert entries[10].detail["reason"] == "traffic" and entries[10].detail["uavs"] == ["s-a"]
        for u in ("s-a", "s-b", "s-c"):
            admin.deregister_uav(u)


def test_commands_priority_and_emergencies_async(server, world):
    op_token, op_id = operator(server)
    p0 = free_cell(world, 20, -52, 20)

    async def main() -> None:
        async with (
            AsyncPharosClient(server.url, server.admin_token) as admin,
            AsyncPharosClient(server.url, op_token) as op,
        ):
            reg = await admin.register_uav("as-a", position=p0, priority=1000)
            assert reg.uav.priority == 1000
            async with AsyncPharosClient(server.url, reg.token) as a:
                done = await op.command("hold", uavs=["as-a"], reason="async")
                assert done.uavs == ["as-a"] and (await a.get_uav("as-a")).command == "hold"
                done = await op.command("land", box=(np.subtract(p0, 1).tolist(), np.add(p0, 1).tolist()))
                assert done.uavs == ["as-a"] and (await a.get_uav("as-a")).command == "land"
                assert "as-a" in (await op.command("resume", all=True)).uavs
                assert (await a.get_uav("as-a")).command is None
                assert (await op.set_priority("as-a", 0)).priority == 0
                assert (await a.declare_emergency("as-a", "motor")).emergency
                assert not (await a.end_emergency("as-a")).emergency
                with pytest.raises(Forbidden):
                    await a.command("land", uavs=["as-a"])
                with pytest.raises(Forbidden):
                    await a.set_priority("as-a", 5)
                with pytest.raises(NotFound):
                    await op.command("hold", uavs=["missing"])
                with pytest.raises(NotFound):
                    await op.end_emergency("missing")
                with pytest.raises(ValidationFailed):
                    await op.set_priority("as-a", -1)
                with pytest.raises(ValueError):
                    await op.command("hold")
            entries = await op.audit(6)
            assert [(x.action, x.by) for x in entries] == [
                ("uav.emergency_end", reg.token_id), ("uav.emergency", reg.token_id),
                ("uav.priority", op_id), ("command.resume", op_id), ("command.land", op_id),
                ("command.hold", op_id),
            ]  # fmt: skip
            assert entries[0].target == "as-a" and entries[5].detail["reason"] == "async"
            await admin.deregister_uav("as-a")

    asyncio.run(main())


def test_the_fleet_and_pharos_uav_say_held_landed_and_resumed(server, world):
    """A simulated fleet and ``pharos uav`` under an operator's hold, land and resume: they say so,
    nobody is lost, and the fleet flies on afterwards."""
    from fleet_thread import FleetThread

    from clients.fleet import FleetConfig
    from clients.uav import fly_uav

    op_token, _ = operator(server)
    fleet = FleetThread(
        FleetConfig(server.url, 3, server.admin_token, seed=5, prefix="ctl", status_every=0.2)
    )
    fleet.start()
    lines: list[str] = []
    p0 = free_cell(world, -40, 40, 20)
    with PharosClient(server.url, server.admin_token) as admin, PharosClient(server.url, op_token) as op:
        reg = admin.register_uav("cli-u", position=p0)
        stop = threading.Event()

        async def fly() -> None:
            halt = asyncio.Event()
            task = asyncio.create_task(fly_uav(server.url, "cli-u", reg.token, stop=halt, echo=lines.append))
            while not stop.is_set():
                await asyncio.sleep(0.05)
            halt.set()
            await task

        uav_thread = threading.Thread(target=asyncio.run, args=(fly(),), daemon=True)
        uav_thread.start()
        try:

            def said(text: str) -> bool:
                return any(text in line for line in fleet.lines) and any(text in line for line in lines)

            deadline = time.monotonic() + WAIT
            while len(fleet.flying()) < 3 and time.monotonic() < deadline:
                time.sleep(0.1)
            op.command("hold", all=True)
            deadline = time.monotonic() + WAIT
            while not said(": held") and time.monotonic() < deadline:
                time.sleep(0.1)
            assert said(": held"), (fleet.lines[-10:], lines[-10:])
            op.command("land", all=True)
            while not said(": landed") and time.monotonic() < deadline + WAIT:
                time.sleep(0.1)
            assert said(": landed"), (fleet.lines[-10:], lines[-10:])
            op.command("resume", all=True)
            while not said("flies again") and time.monotonic() < deadline + 2 * WAIT:
                time.sleep(0.1)
            assert said("flies again"), (fleet.lines[-10:], lines[-10:])
            arrivals = fleet.fleet.report.arrivals
            while fleet.fleet.report.arrivals == arrivals and time.monotonic() < deadline + 3 * WAIT:
                time.sleep(0.1)
            assert fleet.fleet.report.arrivals > arrivals  # it flies its missions again
        finally:
            stop.set()
            uav_thread.join(WAIT)
            fleet.stop()
            fleet.join(WAIT)
        assert fleet.error is None, fleet.error
        assert not fleet.result.lost and not fleet.result.violations
        admin.deregister_uav("cli-u")
