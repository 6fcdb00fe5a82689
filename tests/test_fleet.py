"""The simulated fleet and pedestrian feed against a real server: 50 UAVs for 30 s never share
space and never leave their leases; the feed's batches arrive."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from service_server import ROOT, Server

from clients.fleet import Fleet, FleetConfig, FleetReport, SimUav, run_fleet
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


def test_fifty_uavs_fly_thirty_seconds_without_overlaps_or_leaving_their_leases(server):
    admin = PharosClient(server.url, server.admin_token)
    lines: list[str] = []
    result: list[FleetReport] = []
    fleet = threading.Thread(
        target=lambda: result.append(
            run_fleet(server.url, 50, server.admin_token, seconds=30, seed=7, echo=lines.append)
        )
    )
    log: dict[int, LeaseLogEntry] = {}
    fleet.start()
    # the log answers at most 100 ticks: page through it meanwhile, in small pages (a page of 100
    # ticks of 50 UAVs keeps the server's event loop busy for ~300 ms, and its ticks wait)
    while fleet.is_alive():
        fleet.join(0.6)
        log.update((e.tick, e) for e in admin.lease_log(15))
    log.update((e.tick, e) for e in admin.lease_log(15))
    assert result, "the fleet did not finish:\n" + "\n".join(lines[-20:])
    report = result[0]

    assert len(report.uav_ids) == 50
    latency = "lease latency p50/p99/max {:.0f}/{:.0f}/{:.0f} ms".format(*report.latency_ms())
    assert report.violations == [], "\n".join([latency, *map(str, report.violations[:10])])
    assert report.lost == {} and report.refused == []
    assert report.arrivals > 0, "\n".join(lines[-5:])
    assert report.leases > 50 * 25 * 10 * 0.9, report  # ~ one lease per UAV per tick
    assert sum("violations" in line for line in lines) >= 25, "a status line every second"
    m = admin.metrics()
    warned = [ln for ln in server.log().splitlines() if "outside its leases" in ln or "conflict" in ln]
    assert m.conflicts_total == 0 and m.violations_total == 0, "\n".join([str(m), *warned[:10]])
    assert m.telemetry_rejected == 0, m

    flown = [e for _, e in sorted(log.items()) if any(x.uav_id in report.uav_ids for x in e.leases)]
    ticks = [e.tick for e in flown]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), "the pages missed ticks"
    assert len(ticks) >= 25 * 1000 / TICK_MS
    leases = sum(len(e.leases) for e in flown)
    assert leases >= 0.9 * 50 * len(ticks)
    for e in flown:
        assert not overlapping_pairs(e.leases, e.leases, same_tick=True), f"tick {e.tick}"
    # a lease is valid for two ticks: those of consecutive ticks hold together and are disjoint too
    for prev, cur in zip(flown, flown[1:], strict=False):
        assert not overlapping_pairs(prev.leases, cur.leases, same_tick=False), (
            f"ticks {prev.tick}/{cur.tick}"
        )
    assert admin.list_uavs() == [], "the fleet deregisters its UAVs"


def test_a_lease_too_late_to_fly_is_not_taken():
    """A lease that reaches the UAV too late to get to its target while it is valid is not
    flown: the UAV holds in the lease it has and goes on naming it (the server issues the late
    one again with a fresh validity, and that copy is flown)."""
    fleet = Fleet(FleetConfig("http://127.0.0.1:9", 1, "-"), None)
    now = time.time()
    start = (0.5, 0.5, 10.5)
    uav = SimUav(fleet, "u", "-", start, (9.5, 0.5, 10.5))

    def lease(version, valid_from, lo, hi, target):
        return Lease(uav_id="u", tick=version, version=version, kind="normal", action="+x",
                     issued_at=valid_from, valid_from=valid_from, valid_until=valid_from + 0.2,
                     min=lo, max=hi, target=target)  # fmt: skip

    first = lease(1, now - 0.05, (0, 0, 10), (2, 1, 11), (1.5, 0.5, 10.5))
    uav.on_lease(first, client=None)
    assert uav.lease is first and fleet.report.too_late == 0
    late = lease(2, now - 0.19, (1, 0, 10), (3, 1, 11), (2.5, 0.5, 10.5))  # 10 ms of it left
    uav.on_lease(late, client=None)
    assert uav.lease is first and fleet.report.too_late == 1  # kept to the first one
    again = late.model_copy(update={"tick": 3, "valid_from": now, "valid_until": now + 0.2})
    uav.on_lease(again, client=None)
    assert uav.lease is again and uav.before is first and fleet.report.too_late == 1


def test_pedestrian_feed_posts_batches_that_the_server_keeps(server):
    admin = PharosClient(server.url, server.admin_token)
    tokens_before = {t.id for t in admin.list_tokens()}
    cmd = [sys.executable, "-c", CLI, "pedestrians", "--count", "30", "--rate", "5", "--seconds", "3",
           "--server", server.url, "--token", server.admin_token, "--seed", "3"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        seen, humans = [], []
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and proc.poll() is None:
            seen = admin.list_pedestrians()
            humans.append(admin.metrics().humans)
            if len(seen) == 30 and len(humans) >= 3:
                break
            time.sleep(0.3)
        out = proc.communicate(timeout=20)[0]
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    assert len(seen) == 30 and humans[-1] == 30, (len(seen), humans, out)
    box = admin.map()
    for h in seen:
        assert box.min[0] <= h.position[0] < box.max[0] and box.min[1] <= h.position[1] < box.max[1]
        assert 0 <= np.hypot(*h.velocity) < 10
    assert len({h.id for h in seen}) == 30
    assert "batches" in out
    # the feed token it made for itself is revoked at the end
    assert {t.id for t in admin.list_tokens()} == tokens_before


def test_fleet_command_stops_cleanly_on_sigint(server):
    admin = PharosClient(server.url, server.admin_token)
    proc = fleet_process(server, "--uavs", "3", "--seed", "5")
    try:
        flying = lambda: [u for u in admin.list_uavs() if u.lease is not None and u.id.startswith("sim-")]  # noqa: E731
        deadline = time.monotonic() + 20
        while len(flying()) < 3 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert len(flying()) == 3
        time.sleep(1.2)  # a status line
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=20)[0]
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    assert "3 UAVs" in out and "0 violations" in out, out
    assert admin.list_uavs() == [], "deregistered on the way out"


def test_a_fleet_that_stalls_past_stale_ticks_gets_contingency_volumes_and_flies_on_inside_them(server):
    """A busy client machine: the fleet's process is stopped for 0.5 s (five ticks, past
    ``stale_ticks``) twice. Its UAVs go stale and get contingency volumes; when it resumes they
    fly from there into their next leases, and neither side counts a report outside a lease."""
    admin = PharosClient(server.url, server.admin_token)
    before = admin.metrics()
    proc = fleet_process(server, "--uavs", "20", "--seed", "11", "--seconds", "9")
    stale = []
    try:
        deadline = time.monotonic() + 20
        while admin.metrics().by_state["active"] < 10 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        for _ in range(2):
            time.sleep(1.5)
            proc.send_signal(signal.SIGSTOP)
            try:
                time.sleep(0.5)
                stale.append(admin.metrics().by_state["stale"])
            finally:
                proc.send_signal(signal.SIGCONT)
        out = proc.communicate(timeout=30)[0]
    finally:
        proc.kill()
    after = admin.metrics()
    assert proc.returncode == 0, out
    assert min(stale) >= 10, f"the stalls made {stale} UAVs stale"
    assert "20 UAVs" in out and "0 violations" in out, out
    warned = [line for line in server.log().splitlines() if "outside its leases" in line]
    assert after.violations_total == before.violations_total, "\n".join(warned[-10:])
    assert after.conflicts_total == before.conflicts_total
