"""The simulated fleet and pedestrian feed against a real server: 50 UAVs never share space and
never leave their leases, however slow the machine; the feed's batches arrive."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from fleet_thread import FleetThread
from service_server import ROOT, Server

from clients.fleet import Fleet, FleetConfig, SimUav
from clients.sdk import Lease, LeaseLogEntry, PharosClient

TICK_MS = 100
CLI = "import typer; from clients.cli import register; app = typer.Typer(); register(app); app()"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("fleet"), tick_ms=TICK_MS) as s:
        yield s


def fleet_process(server: Server, *args: str) -> subprocess.Popen:
    """``pharos fleet ARGS`` against ``server``, the admin token from the environment."""
    cmd = [sys.executable, "-c", CLI, "fleet", "--server", server.url, *args]
    env = {**os.environ, "PHAROS_ADMIN_TOKEN": server.admin_token}
    return subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def overlapping_pairs(a: list, b: list, same_tick: bool) -> list[tuple[str, str]]:
    """Pairs of leases of different UAVs, one from ``a`` and one from ``b``, whose cuboids share
    interior (positive volume)."""
    if not a or not b:
        return []
    lo_a, hi_a = np.array([x.min for x in a]), np.array([x.max for x in a])
    lo_b, hi_b = np.array([x.min for x in b]), np.array([x.max for x in b])
    gap = np.minimum(hi_a[:, None], hi_b[None]) - np.maximum(lo_a[:, None], lo_b[None])  # (A, B, 3)
    meet = np.all(gap > 1e-9, axis=-1)
    ids_a, ids_b = [x.uav_id for x in a], [x.uav_id for x in b]
    return [
        (ids_a[i], ids_b[j])
        for i, j in zip(*np.nonzero(meet), strict=True)
        if ids_a[i] != ids_b[j] and (not same_tick or i < j)
    ]


def test_fifty_uavs_fly_without_overlaps_or_leaving_their_leases(server):
    """50 UAVs fly until the lease log holds 300 ticks of them and one has arrived (30 s on an idle
    machine; a slow one takes longer, its UAVs hold longer, and nothing else changes): no two
    leases valid together overlap, no report lies outside the lease it names, on either side."""
    admin = PharosClient(server.url, server.admin_token)
    fleet = FleetThread(FleetConfig(server.url, 50, server.admin_token, seed=7))
    lines = fleet.lines
    log: dict[int, LeaseLogEntry] = {}
    deadline = time.monotonic() + 240  # bounds a hang only
    fleet.start()
    # the log answers at most 100 ticks: page through it meanwhile, each page as long as the time
    # since the last one asked for (small pages while the machine keeps up: a page of 100 ticks of
    # 50 UAVs keeps the server's event loop busy for ~300 ms, and its ticks wait)
    asked = time.monotonic()
    try:
        while fleet.is_alive() and time.monotonic() < deadline:
            fleet.join(0.6)
            now = time.monotonic()
            count = min(100, int((now - asked) * 1000 / TICK_MS) + 10)
            asked = now
            log.update((e.tick, e) for e in admin.lease_log(count))
            ticks = sum(any(x.uav_id.startswith("sim-") for x in e.leases) for e in log.values())
            if ticks >= 300 and fleet.fleet.report.arrivals > 0:
                break
    finally:
        fleet.stop()
        fleet.join(60)
    log.update((e.tick, e) for e in admin.lease_log(min(100, int((time.monotonic() - asked) * 10) + 10)))
    assert fleet.error is None, repr(fleet.error)
    assert fleet.result is not None, "the fleet did not finish:\n" + "\n".join(lines[-20:])
    report = fleet.result

    assert len(report.uav_ids) == 50
    latency = "lease latency p50/p99/max {:.0f}/{:.0f}/{:.0f} ms".format(*report.latency_ms())
    assert report.violations == [], "\n".join([latency, *map(str, report.violations[:10])])
    assert report.lost == {} and report.refused == []
    assert report.arrivals > 0, "no arrival in 240 s:\n" + "\n".join(lines[-5:])
    assert sum("violations" in line for line in lines) >= 2, "status lines while it flies, and at the end"
    m = admin.metrics()
    warned = [ln for ln in server.log().splitlines() if "outside its leases" in ln or "conflict" in ln]
    assert m.conflicts_total == 0 and m.violations_total == 0, "\n".join([str(m), *warned[:10]])
    assert m.telemetry_rejected == 0, m

    flown = [e for _, e in sorted(log.items()) if any(x.uav_id in report.uav_ids for x in e.leases)]
    ticks = [e.tick for e in flown]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), "the pages missed ticks"
    assert len(ticks) >= 300
    assert {x.uav_id for e in flown for x in e.leases} >= set(report.uav_ids), "a UAV without a lease"
    for e in flown:
        assert not overlapping_pairs(e.leases, e.leases, same_tick=True), f"tick {e.tick}"
    # a lease is valid for two ticks: those of consecutive ticks hold together and are disjoint too
    for prev, cur in zip(flown, flown[1:], strict=False):
        assert not overlapping_pairs(prev.leases, cur.leases, same_tick=False), (
            f"ticks {prev.tick}/{cur.tick}"
        )
    assert admin.list_uavs() == [], "the fleet deregisters its UAVs"


def test_the_fleet_flies_by_the_client_rule():
    """A lease the UAV is not inside, or cannot reach the target of before it lapses, is not
    flown: the UAV holds in the lease it has and goes on naming it (the server issues the late
    one again with a fresh validity, and that copy is flown); where it is always lies in the lease
    it names. Simulated time: nothing here depends on how fast the machine is."""
    fleet = Fleet(FleetConfig("http://127.0.0.1:9", 1, "-"), None)
    t0 = 1_000.0
    uav = SimUav(fleet, "u", "-", (0.5, 0.5, 10.5), (9.5, 0.5, 10.5), t0)

    def lease(version, valid_from, lo, hi, target):
        return Lease(uav_id="u", tick=version, version=version, kind="normal", action="+x",
                     issued_at=valid_from, valid_from=valid_from, valid_until=valid_from + 0.2,
                     min=lo, max=hi, target=target)  # fmt: skip

    first = lease(1, t0 - 0.05, (0, 0, 10), (2, 1, 11), (1.5, 0.5, 10.5))
    uav.on_lease(first, None, t0)
    assert uav.follower.lease is first and fleet.report.too_late == 0
    t1 = t0 + 0.1  # it is at the first one's target
    late = lease(2, t1 - 0.19, (1, 0, 10), (3, 1, 11), (2.5, 0.5, 10.5))  # 10 ms of it left: too late
    uav.on_lease(late, None, t1)
    assert uav.follower.lease is first and uav.follower.version == 1 and fleet.report.too_late == 1
    away = lease(3, t1, (5, 0, 10), (7, 1, 11), (6.5, 0.5, 10.5))  # not where the UAV is
    uav.on_lease(away, None, t1)
    assert uav.follower.lease is first and fleet.report.too_late == 2
    again = late.model_copy(update={"tick": 4, "valid_from": t1, "valid_until": t1 + 0.2})
    uav.on_lease(again, None, t1)
    uav.on_lease(again, None, t1 + 0.01)  # a copy of the one it flies: nothing changes
    assert uav.follower.lease is again and uav.follower.version == 2 and fleet.report.too_late == 2
    for t in np.linspace(t1, t1 + 1.0, 101):  # through the lease and past its end: it holds in it
        p = uav.follower.position(t)
        assert again.contains(p), (t, p)
        uav.check(p, t)
    assert fleet.report.violations == []
    np.testing.assert_allclose(uav.follower.position(t1 + 1.0), again.target)
    uav.check((5.0, 0.5, 10.5), t1)  # the self-check is the protocol's compliance rule
    assert [v.lease_version for v in fleet.report.violations] == [2]


def wait_until(check, timeout: float, what: str, proc: subprocess.Popen | None = None, period: float = 0.2):
    """Poll ``check`` until it is true; ``timeout`` bounds a hang only (passing never needs speed)."""
    deadline = time.monotonic() + timeout
    while not (value := check()):
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the process ended while waiting for {what}:\n{proc.communicate()[0]}")
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} in {timeout} s")
        time.sleep(period)
    return value


def test_pedestrian_feed_posts_batches_that_the_server_keeps(server, tmp_path):
    admin = PharosClient(server.url, server.admin_token)
    tokens_before = {t.id for t in admin.list_tokens()}
    cmd = [sys.executable, "-c", CLI, "pedestrians", "--count", "30", "--rate", "5",
           "--server", server.url, "--token", server.admin_token, "--seed", "3"]  # fmt: skip
    out_path = tmp_path / "pedestrians.out"
    with out_path.open("w") as out_file:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out_file, stderr=subprocess.STDOUT, text=True)
    try:
        seen, humans = [], []

        def all_there() -> bool:
            seen[:] = admin.list_pedestrians()
            humans.append(admin.metrics().humans)
            return len(seen) == 30 and humans[-1] == 30

        wait_until(all_there, 120, "30 pedestrians on the server", proc)
        wait_until(lambda: "batches" in out_path.read_text(), 120, "a status line", proc)
        proc.send_signal(signal.SIGINT)
        proc.wait(120)
    finally:
        proc.kill()
    out = out_path.read_text()
    assert proc.returncode == 0, out
    box = admin.map()
    for h in seen:
        assert box.min[0] <= h.position[0] < box.max[0] and box.min[1] <= h.position[1] < box.max[1]
        assert 0 <= np.hypot(*h.velocity) < 10
    assert len({h.id for h in seen}) == 30
    # the feed token it made for itself is revoked at the end
    assert {t.id for t in admin.list_tokens()} == tokens_before


def test_fleet_command_stops_cleanly_on_sigint(server):
    admin = PharosClient(server.url, server.admin_token)
    proc = fleet_process(server, "--uavs", "3", "--seed", "5")
    try:
        flying = lambda: [u for u in admin.list_uavs() if u.lease is not None and u.id.startswith("sim-")]  # noqa: E731
        wait_until(lambda: len(flying()) == 3, 120, "3 UAVs with leases", proc)
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=120)[0]
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    assert "3 UAVs" in out and "0 violations" in out, out  # the status line it ends with
    assert admin.list_uavs() == [], "deregistered on the way out"


def test_a_fleet_that_stalls_past_stale_ticks_gets_contingency_volumes_and_flies_on_inside_them(server):
    """A busy client machine: the fleet's process is stopped (SIGSTOP) until the server has made
    its UAVs stale (past ``stale_ticks``), twice. Its UAVs get contingency volumes; when it
    resumes they fly from there into their next leases, and neither side counts a report outside
    a lease."""
    admin = PharosClient(server.url, server.admin_token)
    before = admin.metrics()
    proc = fleet_process(server, "--uavs", "20", "--seed", "11")
    stale = []

    def count(state: str) -> int:
        return admin.metrics().by_state[state]

    try:
        wait_until(lambda: count("active") >= 10, 120, "10 active UAVs", proc)
        for _ in range(2):
            proc.send_signal(signal.SIGSTOP)
            try:
                stale.append(wait_until(lambda: (k := count("stale")) >= 10 and k, 120, "10 stale UAVs"))
            finally:
                proc.send_signal(signal.SIGCONT)
            # on again: every UAV reports, and some fly on
            wait_until(lambda: count("stale") == 0, 120, "the UAVs reporting again", proc)
            wait_until(lambda: count("active") >= 1, 120, "an active UAV", proc)
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=120)[0]
    finally:
        proc.kill()
    after = admin.metrics()
    assert proc.returncode == 0, out
    assert min(stale) >= 10, f"the stalls made {stale} UAVs stale"
    assert "20 UAVs" in out and "0 violations" in out, out
    warned = [line for line in server.log().splitlines() if "outside its leases" in line]
    assert after.violations_total == before.violations_total, "\n".join(warned[-10:])
    assert after.conflicts_total == before.conflicts_total
