"""Faults injected into a real airspace (``loadgen.chaos``: a redis-server and ``pharos serve``
of our own on loopback, a fleet flying in the test's process), each bounded in time.

What is asserted never depends on this machine's speed: no overlap, no violation, no UAV lost,
leases during a store outage for at most the issue window (the server's own bound, whatever its
pace), leases again once the store is back, and a quiet log. How fast the recovery is, is
printed (``pharos chaos`` puts it in a table) and bounded only loosely here."""

from __future__ import annotations

import asyncio

import pytest

from loadgen.chaos import Chaos
from service.settings import Settings
from service.ticker import Ticker

UAVS = 20
FAULT_S = 4.0
FAULTS = ["redis-kill", "redis-freeze", "worker-crash", "server-restart", "heavy-reads"]
ISSUE_WINDOW_S = Ticker.issue_window_s(Settings(insecure_no_auth=True))


@pytest.fixture(scope="module")
def rows():
    chaos = Chaos(UAVS, FAULT_S, restarts=3, tick_ms=100.0, seed=3, out=lambda *_: None)
    found = asyncio.run(
        chaos.run(["redis-kill", "redis-freeze", "worker-crash", "server-restart", "heavy-reads"])
    )
    for row in found:
        print(row)
    return {row.fault.split()[0]: (row, chaos) for row in found}


@pytest.mark.parametrize(
    "fault", ["redis-kill", "redis-freeze", "worker-crash", "server-restart", "heavy-reads"]
)
def test_no_overlap_no_violation_no_uav_lost(rows, fault):
    row, _ = rows[fault]
    assert row.overlaps == 0, row
    assert row.violations == 0, row
    assert row.lost == 0, row
    assert row.recovery_s == row.recovery_s and row.recovery_s < 15, row  # (NaN: some UAV never got one)


@pytest.mark.parametrize("fault", ["redis-kill", "redis-freeze"])
def test_store_outage_leases_flow_for_the_issue_window_then_hold(rows, fault):
    """While Redis is away leases go on from memory, for no longer than the leader key's TTL
    less a lease (no other instance could have taken over meanwhile), then UAVs hold; the
    outage is a handful of log lines, not a traceback a tick."""
    row, chaos = rows[fault]
    assert row.leases > 0, row
    assert row.extra["reconnects"] == 0, row  # the UAV sockets stay open through it
    assert row.extra["health"]["healthz_failed"] == 0, row
    assert any(said.startswith("degraded: store unreachable") for said in row.extra["health"]["readyz"]), row
    assert row.extra["adopted_s"] is not None, row  # every UAV flies a lease issued after it
    start, end = row.extra["window"]
    issued = [r.issued_at for r in chaos.fleet.receipts if start + 0.3 <= r.issued_at < end]
    assert issued and max(issued) - start <= ISSUE_WINDOW_S + 0.3, (max(issued) - start, row)
    # (late- or long-tick warnings a busy machine adds are not the outage's)
    load = ("late (the event loop", "started late", "more than its", "longer than their", "on time again",
            "fit their period")  # fmt: skip
    outage = [line for line in row.extra["log"] if not any(word in line for word in load)]
    assert len(outage) <= 20, "\n".join(row.extra["log"])
    assert any("store unreachable" in line for line in row.extra["log"])
    assert any("store reachable again" in line for line in row.extra["log"])


def test_a_restarted_server_takes_its_own_key_over_at_once(rows):
    """kill -9 and start again on the same host and port: the leader key is its own, so it does
    not wait for it to lapse (the cold start itself is printed, not asserted)."""
    row, _ = rows["server-restart"]
    # (a bound for a hang only: a cold start on this 2-core machine under a full test run takes
    # 2–15 s; waiting for the key would add its 3 s TTL, which the log line below would show)
    assert all(s < 60 for s in row.extra["cold_start_s"]), row
    assert not any("leader key is held by another instance" in line for line in row.extra["log"])


def test_a_killed_worker_is_replaced_by_its_supervisor(rows):
    """kill -9 of the worker: the supervisor forks the next at once; each serves the restored
    airspace (no UAV lost, no violation: the first test); the readiness time is printed."""
    row, _ = rows["worker-crash"]
    workers = row.extra["workers"]
    assert len(set(workers)) == len(workers) == 3 + 1, row
    assert all(s < 60 for s in row.extra["ready_s"]), row  # (a hang guard; the time is printed)
    assert sum("was killed by SIGKILL after serving" in line for line in row.extra["log"]) == 3, row.extra[
        "log"
    ]
