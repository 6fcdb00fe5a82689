"""The zone store's contract (service/store/zones.py), run against MemoryZones, RedisZones on a
throwaway redis-server (never 6379) and RedisZones on a local 3-master Redis Cluster; the fencing
of a paused owner, with a real process frozen by SIGSTOP; a Redis that dies or freezes."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from uuid import uuid4

import pytest
import redis
from redis_cluster import redis_cluster  # noqa: F401  (the session fixture)
from redis_server import redis_server, redis_url  # noqa: F401  (redis_url is the session fixture)

from loadgen.processes import free_port
from loadgen.redis_cluster import LocalCluster, local_cluster
from service.store import StoreError
from service.store.zones import FENCED, WRITTEN, Edge, MemoryZones, Owner, RedisZones, ZoneStore

ROOT = Path(__file__).resolve().parent.parent
LOG_MAX = 5
#: the short TTL of the lapse tests (for Redis, real milliseconds)
SHORT_TTL_MS = 200
LONG_TTL_MS = 60_000


class FakeClock:
    """Simulated seconds for MemoryZones."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@dataclass
class Backend:
    kind: str
    store: ZoneStore
    clock: FakeClock | None = None
    cluster: LocalCluster | None = None

    def lapse(self, zone: str) -> None:
        """Until the zone's owner key has run out: simulated time for memory, a bounded poll for Redis."""
        if self.clock is not None:
            self.clock.now += SHORT_TTL_MS / 1000
            assert self.store.owners([zone])[zone] is None
            return
        deadline = time.monotonic() + 5.0
        while self.store.owners([zone])[zone] is not None:
            assert time.monotonic() < deadline, f"the owner key of zone {zone} did not lapse in 5 s"
            time.sleep(0.01)


@pytest.fixture(params=["memory", "redis", "cluster"])
def backend(request: pytest.FixtureRequest) -> Iterator[Backend]:
    prefix = f"test-{uuid4().hex}:"
    if request.param == "memory":
        clock = FakeClock()
        yield Backend("memory", MemoryZones(clock=clock, log_max=LOG_MAX), clock=clock)
        return
    if request.param == "redis":
        store = RedisZones.from_url(request.getfixturevalue("redis_url"), prefix, log_max=LOG_MAX)
        assert not isinstance(store.client, redis.cluster.RedisCluster)
        yield Backend("redis", store)
    else:
        cluster: LocalCluster = request.getfixturevalue("redis_cluster")
        store = RedisZones.from_url(cluster.url, prefix, log_max=LOG_MAX)
        assert isinstance(store.client, redis.cluster.RedisCluster)
        yield Backend("cluster", store, cluster=cluster)
    store.close()


def lease(uav_id: str, tick: int) -> str:
    return json.dumps(
        {"uav_id": uav_id, "tick": tick, "cells": [[tick, 1, 2]], "expires_at": tick * 0.1 + 0.5}
    )


def telemetry(uav_id: str, t: float) -> str:
    return json.dumps({"position": [t, 2.0, 3.0], "velocity": [0.5, 0.0, 0.0], "t": t})


def tick_of(store: ZoneStore, zone: str, instance: str, token: int, tick: int, uavs=(), **kw) -> int:
    """Commit one tick: a lease and telemetry for each of ``uavs``, the edge and log naming the writer."""
    return store.commit(
        zone, instance, token, kw.pop("ttl_ms", LONG_TTL_MS), tick,
        leases={u: lease(u, tick) for u in uavs},
        telemetry={u: telemetry(u, tick) for u in uavs},
        edge=kw.pop("edge", f"edge of {instance} at {tick}"),
        log=kw.pop("log", json.dumps({"by": instance, "tick": tick})),
        **kw,
    )  # fmt: skip


# --- ownership ----------------------------------------------------------------------------------


def test_acquire_renew_release(backend: Backend) -> None:
    store = backend.store
    a = store.acquire("3.4", "alpha", LONG_TTL_MS)
    assert a > 0
    assert store.acquire("3.4", "beta", LONG_TTL_MS) == 0  # held by a live instance
    owner = store.owners(["3.4"])["3.4"]
    assert owner is not None and (owner.instance, owner.token) == ("alpha", a)
    assert 0 < owner.ms_left <= LONG_TTL_MS
    assert isinstance(owner, Owner) and owner == ("alpha", a, owner.ms_left)  # a plain tuple too

    assert store.renew("3.4", "alpha", a, LONG_TTL_MS)
    assert not store.renew("3.4", "alpha", a + 1, LONG_TTL_MS)  # not its token
    assert not store.renew("3.4", "beta", a, LONG_TTL_MS)  # not its zone
    assert not store.release("3.4", "beta", a)
    assert store.owners(["3.4"])["3.4"].instance == "alpha"  # nothing changed

    assert store.release("3.4", "alpha", a)
    assert store.owners(["3.4"]) == {"3.4": None}
    assert not store.renew("3.4", "alpha", a, LONG_TTL_MS)  # released is released
    assert tick_of(store, "3.4", "alpha", a, 1) == FENCED

    b = store.acquire("3.4", "beta", LONG_TTL_MS)
    assert b > a  # the counter survives a release
    assert store.owners(["3.4"])["3.4"][:2] == ("beta", b)


def test_the_same_instance_name_takes_its_zone_again_under_a_new_token(backend: Backend) -> None:
    """A restarted instance (same name) does not wait for its earlier run's TTL; that run, if still
    alive, is fenced off."""
    store = backend.store
    first = store.acquire("0.0", "alpha", LONG_TTL_MS)
    again = store.acquire("0.0", "alpha", LONG_TTL_MS)
    assert again > first
    assert not store.renew("0.0", "alpha", first, LONG_TTL_MS)
    assert tick_of(store, "0.0", "alpha", first, 1, ["u1"]) == FENCED
    assert store.zone_leases("0.0") == {} and store.zone_tick("0.0") == 0
    assert tick_of(store, "0.0", "alpha", again, 1, ["u1"]) == WRITTEN


def test_tokens_strictly_increase_per_zone(backend: Backend) -> None:
    store = backend.store
    seen = {"1.1": [], "1.2": []}
    for i in range(12):
        for zone, tokens in seen.items():
            instance = f"instance-{i % 3}"
            token = store.acquire(zone, instance, LONG_TTL_MS)
            assert token > 0
            tokens.append(token)
            if i % 2:
                assert store.release(zone, instance, token)
            else:  # a renewal keeps the token; the next taking (same name or not) gets a new one
                assert store.renew(zone, instance, token, LONG_TTL_MS)
                assert store.owners([zone])[zone].token == token
                store.release(zone, instance, token)
    for tokens in seen.values():
        assert all(later > earlier for earlier, later in zip(tokens, tokens[1:], strict=False)), tokens


def test_a_zone_nobody_holds_is_visible(backend: Backend) -> None:
    store = backend.store
    token = store.acquire("2.2", "alpha", LONG_TTL_MS)
    owners = store.owners(["2.2", "2.3", "9.9"])
    assert owners["2.2"][:2] == ("alpha", token)
    assert owners["2.3"] is None and owners["9.9"] is None
    assert store.owners([]) == {}


def test_a_holder_whose_ttl_lapsed_writes_nothing_after_a_takeover(backend: Backend) -> None:
    store = backend.store
    old = store.acquire("5.5", "alpha", SHORT_TTL_MS)
    assert tick_of(store, "5.5", "alpha", old, 1, ["u1", "u2"], ttl_ms=SHORT_TTL_MS) == WRITTEN
    backend.lapse("5.5")
    new = store.acquire("5.5", "beta", LONG_TTL_MS)
    assert new > old
    assert tick_of(store, "5.5", "beta", new, 2, ["u1"]) == WRITTEN

    # the paused holder wakes up: everything it sends is refused, nothing of it written
    assert not store.renew("5.5", "alpha", old, LONG_TTL_MS)
    assert tick_of(store, "5.5", "alpha", old, 3, ["u1", "u3"], removed=["u2"], edge="stale") == FENCED
    assert store.zone_tick("5.5") == 2
    assert store.zone_leases("5.5") == {"u1": lease("u1", 2), "u2": lease("u2", 1)}
    assert store.zone_telemetry("5.5") == {"u1": telemetry("u1", 2), "u2": telemetry("u2", 1)}
    assert store.edges(["5.5"]) == {"5.5": Edge(2, "edge of beta at 2")}
    assert [json.loads(text)["by"] for _, text in store.zone_log("5.5")] == ["alpha", "beta"]
    assert not store.release("5.5", "alpha", old)
    assert store.owners(["5.5"])["5.5"][:2] == ("beta", new)


def test_a_lapsed_holder_must_take_the_zone_again_even_if_nobody_else_did(backend: Backend) -> None:
    """Past its TTL an owner no longer holds the zone: it steps down and acquires it again (a new
    token), rather than writing on after a gap in which another instance could have taken it."""
    store = backend.store
    old = store.acquire("6.6", "alpha", SHORT_TTL_MS)
    backend.lapse("6.6")
    assert tick_of(store, "6.6", "alpha", old, 1, ["u1"]) == FENCED
    assert not store.renew("6.6", "alpha", old, LONG_TTL_MS)
    assert store.zone_tick("6.6") == 0 and store.zone_leases("6.6") == {}
    again = store.acquire("6.6", "alpha", LONG_TTL_MS)
    assert again > old
    assert tick_of(store, "6.6", "alpha", again, 1, ["u1"]) == WRITTEN


def test_commit_renews_the_ttl(backend: Backend) -> None:
    store = backend.store
    token = store.acquire("7.7", "alpha", SHORT_TTL_MS)
    assert tick_of(store, "7.7", "alpha", token, 1, ttl_ms=LONG_TTL_MS) == WRITTEN
    if backend.clock is not None:
        backend.clock.now += 2 * SHORT_TTL_MS / 1000
    else:
        time.sleep(2 * SHORT_TTL_MS / 1000)  # the short TTL must not be what holds it now
    owner = store.owners(["7.7"])["7.7"]
    assert owner is not None and owner.token == token and owner.ms_left > SHORT_TTL_MS


# --- state --------------------------------------------------------------------------------------


def test_a_tick_sent_again_is_written_once(backend: Backend) -> None:
    store = backend.store
    token = store.acquire("1.0", "alpha", LONG_TTL_MS)
    assert tick_of(store, "1.0", "alpha", token, 5, ["u1"]) == WRITTEN
    # a re-send (its first try timed out but ran), and a late older tick: written already
    assert tick_of(store, "1.0", "alpha", token, 5, ["u1", "u2"], edge="other", log="[]") == WRITTEN
    assert tick_of(store, "1.0", "alpha", token, 4, ["u3"], removed=["u1"]) == WRITTEN
    assert store.zone_tick("1.0") == 5
    assert store.zone_leases("1.0") == {"u1": lease("u1", 5)}
    assert store.edges(["1.0"])["1.0"] == Edge(5, "edge of alpha at 5")
    assert store.zone_log("1.0") == [(5, json.dumps({"by": "alpha", "tick": 5}))]


def test_handed_off_uavs_leave_the_zone(backend: Backend) -> None:
    store = backend.store
    west = store.acquire("0.1", "alpha", LONG_TTL_MS)
    east = store.acquire("1.1", "beta", LONG_TTL_MS)
    assert tick_of(store, "0.1", "alpha", west, 1, ["u1", "u2", "u3"]) == WRITTEN
    # u1 and u3 cross into the east zone: its owner takes them, the west zone drops them
    assert tick_of(store, "1.1", "beta", east, 2, ["u1", "u3"]) == WRITTEN
    assert tick_of(store, "0.1", "alpha", west, 2, ["u2"], removed=["u1", "u3", "never-here"]) == WRITTEN
    assert store.zone_leases("0.1") == {"u2": lease("u2", 2)}
    assert store.zone_telemetry("0.1") == {"u2": telemetry("u2", 2)}
    assert store.zone_leases("1.1") == {"u1": lease("u1", 2), "u3": lease("u3", 2)}
    # removal wins over a lease of the same tick (the UAV belongs to the other zone now)
    assert tick_of(store, "0.1", "alpha", west, 3, ["u2"], removed=["u2"]) == WRITTEN
    assert store.zone_leases("0.1") == {} and store.zone_telemetry("0.1") == {}


@pytest.mark.parametrize("backend", ["redis", "cluster"], indirect=True)
def test_scripts_a_restarted_redis_lost_are_loaded_again(backend: Backend) -> None:
    store = backend.store
    token = store.acquire("8.1", "alpha", LONG_TTL_MS)
    assert tick_of(store, "8.1", "alpha", token, 1) == WRITTEN
    if backend.cluster is not None:
        for port in backend.cluster.ports:
            redis.Redis(host="127.0.0.1", port=port).script_flush()
    else:
        store.client.script_flush()
    assert tick_of(store, "8.1", "alpha", token, 2) == WRITTEN
    assert store.renew("8.1", "alpha", token, LONG_TTL_MS)
    assert store.acquire("8.2", "alpha", LONG_TTL_MS) > 0
    assert store.zone_tick("8.1") == 2


def test_records_may_be_dicts(backend: Backend) -> None:
    store = backend.store
    token = store.acquire("4.4", "alpha", LONG_TTL_MS)
    record = {"uav_id": "u1", "cells": [[1, 2, 3]]}
    reply = store.commit(
        "4.4", "alpha", token, LONG_TTL_MS, 1,
        leases={"u1": record}, telemetry={"u1": {"t": 1.0}}, edge="[]", log=[(1, [record])],
    )  # fmt: skip
    assert reply == WRITTEN
    assert json.loads(store.zone_leases("4.4")["u1"]) == record
    assert json.loads(store.zone_telemetry("4.4")["u1"]) == {"t": 1.0}
    assert [(t, json.loads(text)) for t, text in store.zone_log("4.4")] == [(1, [record])]


def test_edges_of_many_zones_in_one_call(backend: Backend) -> None:
    store = backend.store
    grid = [f"{c}.{r}" for c in range(4) for r in range(4)]
    for i, zone in enumerate(grid):
        token = store.acquire(zone, f"instance-{i % 3}", LONG_TTL_MS)
        if zone != "3.3":  # one zone never committed
            assert (
                tick_of(store, zone, f"instance-{i % 3}", token, 10 + i, edge=json.dumps({"zone": zone}))
                == WRITTEN
            )
    asked = [*grid, "8.8"]
    edges = store.edges(asked)
    assert list(edges) == asked
    for i, zone in enumerate(grid[:-1]):
        assert edges[zone] == Edge(10 + i, json.dumps({"zone": zone}))
    assert edges["3.3"] is None and edges["8.8"] is None
    assert store.edges([]) == {}
    # an edge of None leaves the snapshot as it was
    token = store.owners(["0.0"])["0.0"].token
    assert store.commit("0.0", "instance-0", token, LONG_TTL_MS, 50, leases={}, log="[]") == WRITTEN
    assert store.edges(["0.0"])["0.0"] == Edge(10, json.dumps({"zone": "0.0"}))


def test_the_lease_log(backend: Backend) -> None:
    store = backend.store
    token = store.acquire("2.0", "alpha", LONG_TTL_MS)
    for tick in (1, 2, 3):
        assert tick_of(store, "2.0", "alpha", token, tick, log=f"[{tick}]") == WRITTEN
    # ticks the writer merged into one commit: each its own entry, those stored already skipped
    merged = [(3, "[3 again]"), (4, "[4]"), (5, "[5]"), (6, "[6]")]
    assert tick_of(store, "2.0", "alpha", token, 6, log=merged) == WRITTEN
    assert store.zone_log("2.0", 2) == [(5, "[5]"), (6, "[6]")]
    # the newest LOG_MAX kept
    assert store.zone_log("2.0", 100) == [(t, f"[{t}]") for t in range(2, 7)]
    assert store.zone_log("2.0", 2, before=5) == [(3, "[3]"), (4, "[4]")]
    assert store.zone_log("2.0", 10, before=2) == []
    assert store.zone_log("2.0", 0) == [] and store.zone_log("9.0") == []
    with pytest.raises(ValueError, match="increasing ticks"):
        tick_of(store, "2.0", "alpha", token, 9, log=[(8, "[]"), (7, "[]")])
    with pytest.raises(ValueError, match="increasing ticks"):
        tick_of(store, "2.0", "alpha", token, 9, log=[(10, "[]")])
    assert store.zone_tick("2.0") == 6


def test_zones_lists_every_zone_that_had_state(backend: Backend) -> None:
    store = backend.store
    assert store.zones() == []
    for zone in ("10.2", "0.0", "3.14"):
        token = store.acquire(zone, "alpha", LONG_TTL_MS)
        assert tick_of(store, zone, "alpha", token, 1, ["u1"]) == WRITTEN
    store.acquire("7.0", "alpha", LONG_TTL_MS)  # held, never written
    assert store.zones() == ["0.0", "10.2", "3.14"]
    for zone in ("0.0", "3.14", "10.2"):
        assert store.zone_leases(zone) == {"u1": lease("u1", 1)}
    assert (
        store.zone_tick("7.0") == 0 and store.zone_leases("7.0") == {} and store.zone_telemetry("7.0") == {}
    )


def test_commits_of_many_zones_together_are_each_fenced_and_atomic(backend: Backend) -> None:
    store = backend.store
    zones = [f"{i}.{j}" for i in range(3) for j in range(3)]
    tokens = {z: store.acquire(z, "a", 10_000) for z in zones}
    stolen = zones[4]  # (another instance holds it now)
    store.release(stolen, "a", tokens[stolen])
    assert store.acquire(stolen, "b", 10_000)
    commits = [
        dict(zone=z, instance="a", token=tokens[z], ttl_ms=10_000, tick=7,
             leases={f"u-{z}": lease(f"u-{z}", 7)}, edge=f"edge {z}", log="[]")
        for z in zones
    ]  # fmt: skip
    got = store.commit_many(commits)
    assert got == [FENCED if z == stolen else WRITTEN for z in zones]
    for z in zones:
        assert (f"u-{z}" in store.zone_leases(z)) == (z != stolen)
        assert store.zone_tick(z) == (0 if z == stolen else 7)
    assert store.commit_many(commits) == got  # (sent again: idempotent)
    assert store.commit_many([]) == []


def test_the_first_settings_stay(backend: Backend) -> None:
    store = backend.store
    assert store.settle("airspace", '{"zone_size": 40}') == '{"zone_size": 40}'
    assert store.settle("airspace", '{"zone_size": 80}') == '{"zone_size": 40}'


def test_the_inbox_keeps_order_and_reads_on_from_a_position(backend: Backend) -> None:
    store = backend.store
    store.post("0.0", [json.dumps({"n": n}) for n in range(5)])
    store.post("0.1", ['{"n":"x"}'])
    got = store.inbox({"0.0": "0", "0.1": "0", "9.9": "0"})
    assert [json.loads(t)["n"] for _, t in got["0.0"]] == [0, 1, 2, 3, 4]
    assert [t for _, t in got["0.1"]] == ['{"n":"x"}'] and got["9.9"] == []
    at = got["0.0"][2][0]  # read up to the third: a new owner reads on from there
    store.post("0.0", ['{"n":5}'])
    assert [json.loads(t)["n"] for _, t in store.inbox({"0.0": at})["0.0"]] == [3, 4, 5]
    assert store.inbox({"0.0": got["0.0"][-1][0]})["0.0"][0][1] == '{"n":5}'


@pytest.mark.parametrize("zone", ["", "a{b", "a}b", "a b", "x\n"])
def test_zone_ids_that_would_break_the_keys_are_refused(backend: Backend, zone: str) -> None:
    with pytest.raises(ValueError, match="invalid zone id"):
        backend.store.acquire(zone, "alpha", LONG_TTL_MS)


def test_a_prefix_with_braces_is_refused(request: pytest.FixtureRequest) -> None:
    with pytest.raises(ValueError, match="braces"):
        RedisZones(redis.Redis.from_url(request.getfixturevalue("redis_url")), "pharos{x}:")


# --- the cluster --------------------------------------------------------------------------------


def test_zones_spread_over_the_cluster_nodes(request: pytest.FixtureRequest) -> None:
    cluster: LocalCluster = request.getfixturevalue("redis_cluster")
    store = RedisZones.from_url(cluster.url, f"test-{uuid4().hex}:")
    zones = [f"{c}.{r}" for c in range(4) for r in range(4)]
    for zone in zones:
        token = store.acquire(zone, "alpha", LONG_TTL_MS)
        assert tick_of(store, zone, "alpha", token, 1, ["u1"]) == WRITTEN
    node = redis.Redis(host="127.0.0.1", port=cluster.ports[0], decode_responses=True)
    ranges = []  # (first slot, last slot, port)
    for address, info in node.execute_command("CLUSTER NODES").items():
        port = int(address.split("@")[0].rsplit(":", 1)[1])
        ranges += [(int(first), int(last), port) for first, last in info["slots"]]
    assert sum(last - first + 1 for first, last, _ in ranges) == 16384
    holders = {}
    for zone in zones:
        slots = {node.execute_command("CLUSTER", "KEYSLOT", store.key(zone, name))
                 for name in ("owner", "token", "tick", "leases", "telemetry", "edge", "log")}  # fmt: skip
        assert len(slots) == 1, f"the keys of zone {zone} are in slots {slots}: its script would cross slots"
        (slot,) = slots
        holders[zone] = next(port for first, last, port in ranges if first <= slot <= last)
        # and the data is there, on that node
        on_node = redis.Redis(host="127.0.0.1", port=holders[zone])
        assert on_node.exists(store.key(zone, "leases"), store.key(zone, "log"), store.key(zone, "edge")) == 3
    assert len(set(holders.values())) > 1, holders
    assert len(set(holders.values())) == 3, holders  # 16 zones: every node holds some (as it happens)
    node.close()
    store.close()


# --- faults -------------------------------------------------------------------------------------


def bounded(seconds: float, call, *args, **kwargs) -> StoreError:
    """``call`` raises StoreError within ``seconds``; returns it."""
    started = time.monotonic()
    with pytest.raises(StoreError) as caught:
        call(*args, **kwargs)
    took = time.monotonic() - started
    assert took < seconds, f"{call.__name__} took {took:.1f} s to fail"
    assert "Traceback" not in str(caught.value)
    return caught.value


def test_an_unreachable_redis_is_a_store_error() -> None:
    port = free_port()
    error = bounded(5.0, RedisZones.from_url, f"redis://127.0.0.1:{port}/0", "x:", timeout=0.5)
    assert f"127.0.0.1:{port}" in str(error) and "connecting failed" in str(error)
    error = bounded(5.0, RedisZones.from_url, f"redis://127.0.0.1:{port}", "x:", cluster=True, timeout=0.5)
    assert f"127.0.0.1:{port}" in str(error)
    # a client made elsewhere, pointing nowhere: the first call fails clearly
    timeouts = dict(socket_connect_timeout=0.5, socket_timeout=0.5, retry=None)  # (default: 3 retries)
    client = redis.Redis(host="127.0.0.1", port=port, **timeouts)
    store = RedisZones(client, "x:")
    error = bounded(5.0, store.acquire, "1.1", "alpha", 1000)
    assert f"Redis at 127.0.0.1:{port}/0: acquiring zone 1.1 failed" in str(error)


def test_a_redis_that_dies_or_freezes_is_a_store_error_not_a_hang() -> None:
    with redis_server() as server:
        store = RedisZones.from_url(server.url, "faults:", timeout=0.5)
        token = store.acquire("1.1", "alpha", LONG_TTL_MS)
        assert tick_of(store, "1.1", "alpha", token, 1, ["u1"]) == WRITTEN

        os.kill(server.process.pid, signal.SIGSTOP)
        try:
            error = bounded(4.0, tick_of, store, "1.1", "alpha", token, 2, ["u1"])
            assert f"127.0.0.1:{server.port}" in str(error) and "committing tick 2 of zone 1.1" in str(error)
            bounded(4.0, store.edges, ["1.1", "1.2"])
        finally:
            os.kill(server.process.pid, signal.SIGCONT)
        # it answers again: so does the store (the re-sent tick is written once)
        assert tick_of(store, "1.1", "alpha", token, 2, ["u1"]) == WRITTEN
        assert store.zone_tick("1.1") == 2

        server.process.kill()
        server.process.wait(5)
        for call, args in [
            (tick_of, (store, "1.1", "alpha", token, 3, ["u1"])),
            (store.edges, (["1.1"],)),
            (store.owners, (["1.1"],)),
            (store.acquire, ("1.2", "alpha", 1000)),
            (store.renew, ("1.1", "alpha", token, 1000)),
            (store.zone_leases, ("1.1",)),
            (store.zones, ()),
        ]:
            error = bounded(4.0, call, *args)
            assert f"Redis at 127.0.0.1:{server.port}/0" in str(error)
        store.close()


def test_a_cluster_node_that_dies_or_freezes_is_a_store_error_not_a_hang() -> None:
    with local_cluster(3, node_timeout_ms=60_000) as cluster:
        store = RedisZones.from_url(cluster.url, "faults:", timeout=0.5)
        by_node: dict[int, str] = {}
        for c in range(8):
            zone = f"{c}.0"
            by_node.setdefault(store.client.get_node_from_key(store.key(zone, "owner")).port, zone)
        assert len(by_node) >= 2
        (frozen_port, frozen_zone), (dead_port, dead_zone) = list(by_node.items())[:2]
        tokens = {}
        for zone in (frozen_zone, dead_zone):
            tokens[zone] = store.acquire(zone, "alpha", LONG_TTL_MS)
            assert tick_of(store, zone, "alpha", tokens[zone], 1) == WRITTEN

        frozen = cluster.node_of_port(frozen_port)
        frozen.signal(signal.SIGSTOP)
        try:
            error = bounded(8.0, tick_of, store, frozen_zone, "alpha", tokens[frozen_zone], 2)
            assert "Redis Cluster" in str(error) and f"zone {frozen_zone}" in str(error)
            bounded(8.0, store.edges, [frozen_zone, dead_zone])
            # the zones of the other nodes go on (until the cluster itself fails the node)
            assert tick_of(store, dead_zone, "alpha", tokens[dead_zone], 2) == WRITTEN
        finally:
            frozen.signal(signal.SIGCONT)
        assert tick_of(store, frozen_zone, "alpha", tokens[frozen_zone], 2) == WRITTEN
        assert store.edges([frozen_zone])[frozen_zone].tick == 2

        cluster.node_of_port(dead_port).kill()
        bounded(8.0, tick_of, store, dead_zone, "alpha", tokens[dead_zone], 3)
        bounded(8.0, store.edges, [frozen_zone, dead_zone])
        bounded(8.0, store.owners, [dead_zone])
        store.close()


# --- a paused owner, for real -------------------------------------------------------------------

# The owner: takes the zone (TTL 1 s) and commits every 100 ms on a 10 Hz wall clock (a tick it
# computes from the time, so one that wakes from a pause sends a tick later than any its successor
# wrote: only the fence can stop it). Naive on purpose: it never checks its TTL itself. Prints
# what it did; steps down (exits) when a commit is refused.
CHILD = r"""
import json, sys, time
from service.store.zones import FENCED, RedisZones
url, cluster, prefix, zone = sys.argv[1], sys.argv[2] == "cluster", sys.argv[3], sys.argv[4]
store = RedisZones.from_url(url, prefix, cluster=cluster)
token = store.acquire(zone, "child", 1000)
print("token", token, flush=True)
tick, until = 0, time.monotonic() + 60
while time.monotonic() < until:
    tick = max(tick + 1, int(time.time() * 10))
    reply = store.commit(zone, "child", token, 1000, tick, leases={"u1": json.dumps({"tick": tick})},
                         edge="child", log=json.dumps({"by": "child", "tick": tick}))
    if reply == FENCED:
        print("stepped down at", tick, flush=True)
        sys.exit(0)
    print("committed", tick, flush=True)
    time.sleep(0.1)
print("never refused", flush=True)
sys.exit(3)
"""


def lines_of(process: subprocess.Popen[str]) -> queue.Queue[str]:
    lines: queue.Queue[str] = queue.Queue()

    def read() -> None:
        for line in process.stdout:
            lines.put(line.strip())

    threading.Thread(target=read, daemon=True).start()
    return lines


def next_line(lines: queue.Queue[str], timeout: float = 10.0) -> str:
    try:
        return lines.get(timeout=timeout)
    except queue.Empty:
        raise AssertionError(f"the child printed nothing for {timeout:g} s") from None


@pytest.mark.parametrize("kind", ["redis", "cluster"])
def test_a_paused_owner_is_fenced_off_after_a_takeover(kind: str, request: pytest.FixtureRequest) -> None:
    url = (
        request.getfixturevalue("redis_url")
        if kind == "redis"
        else request.getfixturevalue("redis_cluster").url
    )
    prefix, zone = f"test-{uuid4().hex}:", "4.2"
    store = RedisZones.from_url(url, prefix)
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, url, kind, prefix, zone],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        lines = lines_of(child)
        first = next_line(lines, 30.0)
        assert first.startswith("token "), first
        child_token = int(first.split()[1])
        before = [next_line(lines) for _ in range(3)]
        assert all(line.startswith("committed ") for line in before), before

        child.send_signal(signal.SIGSTOP)
        # past its TTL: the zone is free, and this instance takes it
        deadline = time.monotonic() + 10
        while (owner := store.owners([zone])[zone]) is not None:
            assert owner.instance == "child"
            assert time.monotonic() < deadline, "the frozen owner's key did not lapse"
            time.sleep(0.02)
        token = store.acquire(zone, "successor", 5000)
        assert token > child_token
        taken_at = store.zone_tick(zone)  # the child's last written tick
        for tick in (taken_at + 1, taken_at + 2):
            reply = store.commit(
                zone, "successor", token, 5000, tick, leases={"u1": json.dumps({"tick": tick})},
                edge="successor", log=json.dumps({"by": "successor", "tick": tick}),
            )  # fmt: skip
            assert reply == WRITTEN

        child.send_signal(signal.SIGCONT)
        rest = []
        while not (rest and rest[-1].startswith(("stepped down", "never refused"))):
            rest.append(next_line(lines))
        assert child.wait(10) == 0, rest
        # what the child did after it woke: its first commit was refused, and it stepped down
        refused = [line for line in rest if not line.startswith("committed ")]
        assert len(refused) == 1 and refused[0].startswith("stepped down at "), rest
        refused_tick = int(refused[0].split()[-1])
        assert refused_tick > taken_at + 2  # a tick the store would have taken but for the fence
        committed = [int(line.split()[1]) for line in before + rest if line.startswith("committed ")]
        assert max(committed) <= taken_at  # each commit it saw succeed was in before the takeover

        # the zone holds no tick of the child past the takeover, and nothing overlaps
        log = [(tick, json.loads(text)) for tick, text in store.zone_log(zone, 1000)]
        ticks = [tick for tick, _ in log]
        assert ticks == sorted(set(ticks)) and ticks[-2:] == [taken_at + 1, taken_at + 2]
        assert all(
            entry["by"] == "child" and entry["tick"] == tick for tick, entry in log if tick <= taken_at
        )
        assert [entry["by"] for tick, entry in log if tick > taken_at] == ["successor", "successor"]
        assert store.zone_tick(zone) == taken_at + 2
        assert store.zone_leases(zone) == {"u1": json.dumps({"tick": taken_at + 2})}
        assert store.edges([zone])[zone] == Edge(taken_at + 2, "successor")
        assert store.owners([zone])[zone][:2] == ("successor", token)
    finally:
        if child.poll() is None:
            child.send_signal(signal.SIGCONT)
            child.kill()
            child.wait()
        store.close()
