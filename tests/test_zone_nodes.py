"""Zoned instances as real processes (``pharos zone-node``) on a Redis of their own and on a local
3-master Redis Cluster, a fleet in this process (``loadgen.failover_bench``): one instance is
killed, or paused past its TTL and woken up. What only real processes show: the fencing and
the takeover in real time, the inbox and the lease channel through Redis. Asserted: the failed
instance's zones are taken over, no two leases valid at one time overlap, no UAV is lost, every
zone's lease log holds each tick once, and a woken instance gives its zones up. How fast is the
benchmark's to print (``pharos bench failover``), not asserted here: it depends on the machine."""

from __future__ import annotations

import pytest
from redis_server import redis_url  # noqa: F401  (fixture)

from airspace.leases import Tiling
from loadgen.failover_bench import run_failover_benchmark
from service.runtime import load_world
from service.settings import DEFAULT_MAP
from service.store.zones import RedisZones
from service.zone_node import agree

# (a TTL well above a stall of a busy machine: an instance that misses it loses its zones, which
# is safe, but makes the run about something else)
TTL_MS = 1500


@pytest.mark.parametrize(
    ("fault", "cluster"),
    [("kill", False), ("pause", True)],
    ids=["kill-9 on a Redis", "SIGSTOP past the TTL on a Redis Cluster"],
)
def test_an_instance_fails_and_the_others_take_its_zones(fault, cluster):
    lines = []
    report = run_failover_benchmark(
        nodes=3, uavs=30, seconds=9.0, fault_at=3.0, fault=fault, pause_s=2.0 * TTL_MS / 1000,
        cluster=cluster, ttl_ms=TTL_MS, seed=3, lost_after_s=3.0, echo=lines.append,
    )  # fmt: skip
    print("\n".join(lines))
    assert not report.failures(), "\n".join(lines)
    assert report.victim_zones and report.takeover_s > 0


def test_an_instance_with_other_settings_than_the_airspace_refuses_to_start(redis_url):  # noqa: F811
    world = load_world(DEFAULT_MAP)
    store = RedisZones.from_url(redis_url, "settings-test:")
    agree(store, DEFAULT_MAP, world, Tiling(world, 40.0), 100.0)  # the first one
    agree(store, DEFAULT_MAP, world, Tiling(world, 40.0), 100.0)  # the same: fine
    with pytest.raises(SystemExit, match=r"zone_size 40\.0 there, 20\.0 here.*--prefix"):
        agree(store, DEFAULT_MAP, world, Tiling(world, 20.0), 100.0)
    with pytest.raises(SystemExit, match="tick_ms"):
        agree(store, DEFAULT_MAP, world, Tiling(world, 40.0), 50.0)
