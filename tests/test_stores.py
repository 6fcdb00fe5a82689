"""The store contract, run against MemoryStore and RedisStore (a throwaway redis-server, never 6379)."""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import AsyncIterator
from uuid import uuid4

import anyio
import pytest
import redis.asyncio as aioredis
from redis_server import free_port, redis_url  # noqa: F401  (redis_url is the session fixture)

from service.store import Commit, Fence, LeaderLost, MemoryStore, Store, StoredState, StoreError, StoreWiped
from service.store.redis import SCHEMA, RedisStore

pytestmark = pytest.mark.anyio

LOG_MAX = 5


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
def prefix() -> str:
    return f"test-{uuid4().hex}:"


@pytest.fixture(params=["memory", "redis"])
async def store(request: pytest.FixtureRequest, prefix: str, anyio_backend: str) -> AsyncIterator[Store]:
    if request.param == "memory":
        opened: Store = MemoryStore(lease_log_max=LOG_MAX)
    else:
        opened = RedisStore(request.getfixturevalue("redis_url"), prefix=prefix, lease_log_max=LOG_MAX)
    await opened.open()
    yield opened
    await opened.close()


def write_tick(store: Store, tick: int, telemetry: dict, leases: dict, pedestrians: dict | None) -> None:
    """One tick's commit, unfenced (the service writes through its Committer, fenced)."""
    store.write(Commit.of_tick(tick, telemetry, leases, pedestrians), None)


def uav(uav_id: str) -> dict:
    return {"id": uav_id, "registered_at": 1.5, "destination": [10.0, 20.0, 30.0], "mission_tick": 0}


def telemetry(t: float) -> dict:
    return {"position": [1.0, 2.0, 3.0], "velocity": [0.5, 0.0, -0.25], "t": t, "received_at": t + 0.01}


def lease(uav_id: str, tick: int) -> dict:
    return {
        "uav_id": uav_id,
        "tick": tick,
        "cells": [[tick + i, i, 2] for i in range(8)],
        "issued_at": tick * 0.1,
        "expires_at": tick * 0.1 + 0.5,
    }


async def test_fresh_store_is_empty(store: Store) -> None:
    assert await store.load() == StoredState()
    assert await store.lease_log() == []


async def test_put_load_delete_uav(store: Store) -> None:
    await store.put_uav(uav("a"))
    await store.put_uav(uav("b"))
    write_tick(
        store, 1, {"a": telemetry(1.0), "b": telemetry(1.0)}, {"a": lease("a", 1), "b": lease("b", 1)}, None
    )
    assert (await store.load()).uavs == {"a": uav("a"), "b": uav("b")}

    await store.delete_uav("a")
    await store.delete_uav("never-registered")
    state = await store.load()
    assert state.uavs == {"b": uav("b")}
    assert state.telemetry == {"b": telemetry(1.0)}
    assert state.leases == {"b": lease("b", 1)}


async def test_put_uav_replaces(store: Store) -> None:
    await store.put_uav(uav("a"))
    await store.put_uav({**uav("a"), "mission_tick": 7})
    assert (await store.load()).uavs["a"]["mission_tick"] == 7


async def test_tokens_put_delete(store: Store) -> None:
    tokens = [
        {"id": f"t{i}", "hash": f"h{i}", "scope": "uav", "uav_id": "a", "created_at": 2.0, "name": None}
        for i in range(2)
    ]
    for token in tokens:
        await store.put_token(token)
    assert (await store.load()).tokens == {"t0": tokens[0], "t1": tokens[1]}
    await store.delete_token("t0")
    await store.delete_token("missing")
    assert (await store.load()).tokens == {"t1": tokens[1]}


async def test_a_tick_s_commit_replaces_per_uav(store: Store) -> None:
    write_tick(
        store, 1, {"a": telemetry(1.0), "b": telemetry(1.0)}, {"a": lease("a", 1), "b": lease("b", 1)}, None
    )
    write_tick(store, 2, {"a": telemetry(2.0)}, {"a": lease("a", 2)}, None)
    write_tick(store, 3, {}, {}, None)
    state = await store.load()
    assert state.telemetry == {"a": telemetry(2.0), "b": telemetry(1.0)}
    assert state.leases == {"a": lease("a", 2), "b": lease("b", 1)}
    assert state.tick == 3


async def test_pedestrians_none_keeps_previous(store: Store) -> None:
    pedestrians = {"feed-1:p7": {"position": [4.0, 5.0, 0.0], "velocity": [1.0, 0.0, 0.0], "expires_at": 9.0}}
    write_tick(store, 1, {}, {}, pedestrians)
    write_tick(store, 2, {}, {}, None)
    assert (await store.load()).pedestrians == pedestrians
    write_tick(store, 3, {}, {}, {})
    assert (await store.load()).pedestrians == {}


async def test_lease_log_order_count_and_trimming(store: Store) -> None:
    for tick in range(1, 9):
        write_tick(store, tick, {}, {"a": lease("a", tick), "b": lease("b", tick)}, None)
    # trimming is exact in both stores: the newest LOG_MAX entries remain
    log = await store.lease_log(100)
    assert [entry["tick"] for entry in log] == [4, 5, 6, 7, 8]
    assert log[-1] == {"tick": 8, "leases": [lease("a", 8), lease("b", 8)]}
    assert [entry["tick"] for entry in await store.lease_log(2)] == [7, 8]
    assert await store.lease_log(0) == []


async def test_commit_timing_1000_leases(store: Store) -> None:
    ids = [f"uav-{i:04d}" for i in range(1000)]
    fixes = {uav_id: telemetry(0.5) for uav_id in ids}
    for with_telemetry in (False, True):
        durations = []
        for tick in range(1 + 40 * with_telemetry, 41 + 40 * with_telemetry):  # (ticks only increase)
            leases = {uav_id: lease(uav_id, tick) for uav_id in ids}
            started = time.perf_counter()
            write_tick(store, tick, fixes if with_telemetry else {}, leases, None)
            durations.append(time.perf_counter() - started)
        timed = durations[5:]  # the first commits grow the hashes and warm the connection
        print(
            f"\n{store.name}: a tick's commit, 1000 leases{' + 1000 telemetry' if with_telemetry else ''}: "
            f"median {statistics.median(timed) * 1e3:.2f} ms, max {max(timed) * 1e3:.2f} ms"
        )
    state = await store.load()
    assert len(state.leases) == len(state.telemetry) == 1000
    assert state.leases[ids[-1]] == lease(ids[-1], 80)


async def test_second_redis_store_sees_everything(redis_url: str, prefix: str, anyio_backend: str) -> None:  # noqa: F811
    first = RedisStore(redis_url, prefix=prefix, lease_log_max=LOG_MAX)
    await first.open()
    await first.put_uav(uav("a"))
    await first.put_token({"id": "t0", "hash": "h", "scope": "uav", "uav_id": "a", "created_at": 1.0})
    for tick in range(1, 4):
        write_tick(
            first, tick, {"a": telemetry(tick)}, {"a": lease("a", tick)}, {"p": {"position": [0, 0, 0]}}
        )
    written, written_log = await first.load(), await first.lease_log()
    await first.close()

    second = RedisStore(redis_url, prefix=prefix, lease_log_max=LOG_MAX)
    await second.open()
    try:
        assert written.tick == 3 and written.uavs and written.tokens and written.pedestrians
        assert await second.load() == written
        assert await second.lease_log() == written_log
        assert [entry["tick"] for entry in written_log] == [1, 2, 3]
    finally:
        await second.close()


async def test_redis_schema_written_and_checked(redis_url: str, prefix: str, anyio_backend: str) -> None:  # noqa: F811
    raw = aioredis.from_url(redis_url)
    try:
        store = RedisStore(redis_url, prefix=prefix)
        await store.open()
        await store.close()
        assert await raw.get(f"{prefix}schema") == SCHEMA.encode()

        await raw.set(f"{prefix}schema", "pharos.store/999")
        with pytest.raises(StoreError, match=r"pharos\.store/999"):
            await RedisStore(redis_url, prefix=prefix).open()
    finally:
        await raw.aclose()


@pytest.mark.parametrize("userinfo", [":secret", "pharos:secret"])
async def test_redis_unreachable_raises_without_password(userinfo: str, anyio_backend: str) -> None:
    port = free_port()
    store = RedisStore(f"redis://{userinfo}@127.0.0.1:{port}/0?password=secret")
    started = time.monotonic()
    with pytest.raises(StoreError) as raised:
        await store.open()
    assert time.monotonic() - started < 3
    message = str(raised.value)
    assert f"redis://127.0.0.1:{port}/0" in message
    assert "secret" not in message


async def test_redis_not_open_raises(redis_url: str, anyio_backend: str) -> None:  # noqa: F811
    with pytest.raises(StoreError, match="not open"):
        await RedisStore(redis_url).load()


async def test_redis_leadership(redis_url: str, prefix: str, anyio_backend: str) -> None:  # noqa: F811
    a = RedisStore(redis_url, prefix=prefix)
    b = RedisStore(redis_url, prefix=prefix)
    await a.open()
    await b.open()
    try:
        assert await a.acquire_leadership("A", 100)
        assert not await b.acquire_leadership("B", 10_000)
        assert await a.acquire_leadership("A", 10_000)  # renewal extends the TTL past 100 ms
        await anyio.sleep(0.25)
        assert not await b.acquire_leadership("B", 10_000)
        await b.release_leadership("B")  # not the holder: A keeps the lead
        assert not await b.acquire_leadership("B", 10_000)
        await a.release_leadership("A")
        assert await b.acquire_leadership("B", 10_000)
        assert not await a.acquire_leadership("A", 10_000)
    finally:
        await a.close()
        await b.close()


async def test_redis_leadership_expires(redis_url: str, prefix: str, anyio_backend: str) -> None:  # noqa: F811
    a = RedisStore(redis_url, prefix=prefix)
    b = RedisStore(redis_url, prefix=prefix)
    await a.open()
    await b.open()
    try:
        assert await a.acquire_leadership("A", 100)
        assert not await b.acquire_leadership("B", 100)
        await anyio.sleep(0.25)
        assert await b.acquire_leadership("B", 10_000)
    finally:
        await a.close()
        await b.close()


async def test_redis_commit_that_stalls_fails_within_its_timeout(
    redis_url: str,  # noqa: F811
    prefix: str,
    anyio_backend: str,
) -> None:
    """A commit runs on a blocking connection (in the service's writer thread), so a stalled
    Redis must cost it at most ``commit_timeout``; the failed tick stores nothing, the next one all."""
    raw = aioredis.from_url(redis_url)
    store = RedisStore(redis_url, prefix=prefix, lease_log_max=LOG_MAX, commit_timeout=0.3)
    await store.open()
    try:
        write_tick(store, 1, {}, {"a": lease("a", 1)}, None)
        await raw.execute_command("CLIENT", "PAUSE", 1500, "WRITE")
        started = time.monotonic()
        with pytest.raises(StoreError, match="committing tick 2"):
            write_tick(store, 2, {}, {"a": lease("a", 2), "b": lease("b", 2)}, None)
        assert time.monotonic() - started < 1.0
        await raw.execute_command("CLIENT", "UNPAUSE")
        assert (await store.load()).leases == {"a": lease("a", 1)}  # not half of tick 2
        write_tick(store, 3, {}, {"a": lease("a", 3), "b": lease("b", 3)}, None)
        state = await store.load()
        assert state.tick == 3 and state.leases == {"a": lease("a", 3), "b": lease("b", 3)}
    finally:
        await raw.execute_command("CLIENT", "UNPAUSE")
        await store.close()
        await raw.aclose()


async def test_redis_commit_refused_by_redis_is_a_store_error(
    redis_url: str,  # noqa: F811
    prefix: str,
    anyio_backend: str,
) -> None:
    """A command of the commit's script that Redis refuses (here: the leases key holds a string)
    fails the commit as a StoreError naming Redis's complaint, and the connection stays usable.
    A Lua script has no rollback: what it wrote before the failing command stays (the next
    commit writes it all again)."""
    raw = aioredis.from_url(redis_url)
    store = RedisStore(redis_url, prefix=prefix, lease_log_max=LOG_MAX)
    await store.open()
    try:
        write_tick(store, 1, {"a": telemetry(1.0)}, {"a": lease("a", 1)}, None)
        await raw.delete(f"{prefix}leases")
        await raw.set(f"{prefix}leases", "not a hash")
        with pytest.raises(StoreError, match="committing tick 2.*WRONGTYPE"):
            write_tick(store, 2, {"a": telemetry(2.0)}, {"a": lease("a", 2)}, None)
        await raw.delete(f"{prefix}leases")
        write_tick(store, 3, {"a": telemetry(3.0)}, {"a": lease("a", 3)}, None)
        state = await store.load()
        assert state.tick == 3 and state.leases == {"a": lease("a", 3)}
        assert state.telemetry == {"a": telemetry(3.0)}
    finally:
        await store.close()
        await raw.aclose()


# --- fencing, a wiped store, the log's pages -------------------------------------------------


async def test_redis_commit_is_fenced_by_the_epoch(redis_url: str, prefix: str, anyio_backend: str) -> None:  # noqa: F811
    """An instance paused past its TTL wakes up after another took the lead: its commit is
    refused atomically (LeaderLost) and writes nothing, even once the new holder let go (the
    epoch, not only the key, fences it). A lapsed key nobody took is taken back by its commit."""
    a = RedisStore(redis_url, prefix=prefix, lease_log_max=LOG_MAX)
    b = RedisStore(redis_url, prefix=prefix, lease_log_max=LOG_MAX)
    await a.open()
    await b.open()
    try:
        epoch_a = await a.acquire_leadership("A", 100)
        assert epoch_a >= 1
        fence_a = Fence("A", epoch_a, 100)
        a.write(Commit.of_tick(1, {}, {"u": lease("u", 1)}, None), fence_a)
        await anyio.sleep(0.25)  # lapsed, nobody took it: A's next commit takes it back
        a.write(Commit.of_tick(2, {}, {"u": lease("u", 2)}, None), fence_a)
        assert not await b.acquire_leadership("B", 10_000)
        a.write(Commit.of_tick(3, {}, {"u": lease("u", 3)}, None), Fence("A", epoch_a, 100))
        await anyio.sleep(0.25)
        epoch_b = await b.acquire_leadership("B", 10_000)
        assert epoch_b == epoch_a + 1
        b.write(Commit.of_tick(4, {}, {"u": lease("u", 4)}, None), Fence("B", epoch_b, 10_000))
        with pytest.raises(LeaderLost, match="tick 5 refused"):
            a.write(Commit.of_tick(5, {}, {"u": lease("u", 5), "v": lease("v", 5)}, None), fence_a)
        await b.release_leadership("B")
        with pytest.raises(LeaderLost):  # the key is free, but A's epoch is not the newest
            a.write(Commit.of_tick(6, {}, {"v": lease("v", 6)}, None), fence_a)
        state = await b.load()
        assert state.tick == 4 and state.leases == {"u": lease("u", 4)}
        assert [e["tick"] for e in await b.lease_log()] == [1, 2, 3, 4]
    finally:
        await a.close()
        await b.close()


async def test_redis_wiped_store_is_rewritten_with_the_registry(
    redis_url: str,  # noqa: F811
    prefix: str,
    anyio_backend: str,
) -> None:
    """A Redis that restarted empty (here: its keys deleted, its scripts flushed) refuses a
    tick's commit with StoreWiped and writes nothing; the same commit with the registry writes
    everything again, schema and leader key included."""
    raw = aioredis.from_url(redis_url)
    store = RedisStore(redis_url, prefix=prefix, lease_log_max=LOG_MAX)
    await store.open()
    try:
        epoch = await store.acquire_leadership("A", 10_000)
        fence = Fence("A", epoch, 10_000)
        store.write(Commit.of_tick(1, {}, {"a": lease("a", 1)}, None), fence)
        keys = await raw.keys(f"{prefix}*")
        await raw.delete(*keys)
        await raw.script_flush()
        commit = Commit.of_tick(2, {"a": telemetry(2.0)}, {"a": lease("a", 2)}, None)
        with pytest.raises(StoreWiped):
            store.write(commit, fence)
        assert await raw.keys(f"{prefix}*") == []
        commit.registry = ({"a": json.dumps(uav("a"))}, {"t1": json.dumps({"id": "t1", "scope": "admin"})})
        store.write(commit, fence)
        state = await store.load()
        assert state.uavs == {"a": uav("a")} and state.tokens == {"t1": {"id": "t1", "scope": "admin"}}
        assert state.leases == {"a": lease("a", 2)} and state.telemetry == {"a": telemetry(2.0)}
        assert state.tick == 2
        assert await raw.get(f"{prefix}schema") == SCHEMA.encode()
        assert await raw.get(f"{prefix}leader") == b"A"
    finally:
        await store.close()
        await raw.aclose()


def test_commit_merge_keeps_the_newest_and_every_log_entry() -> None:
    first = Commit.of_tick(1, {"a": telemetry(1.0)}, {"a": lease("a", 1), "b": lease("b", 1)}, {"p": {}})
    first.merge(Commit.of_tick(2, {}, {"a": lease("a", 2)}, None))
    first.merge(Commit(tick=2))  # a heartbeat: no tick of its own
    assert first.tick == 2 and [t for t, _ in first.log] == [1, 2]
    assert json.loads(first.leases["a"]) == lease("a", 2) and json.loads(first.leases["b"]) == lease("b", 1)
    assert first.pedestrians == '{"p":{}}' and json.loads(first.telemetry["a"]) == telemetry(1.0)


@pytest.mark.parametrize("max_bytes", [1, 700, 1 << 20])
async def test_lease_log_pages_walk_the_whole_log_in_order(store: Store, max_bytes: int) -> None:
    """Following ``next_before`` from the newest page gives every entry the log holds, oldest
    first once reversed, each page within its count and (past its first entry) its byte budget."""
    for tick in range(1, 12):
        write_tick(store, tick, {}, {f"u{i}": lease(f"u{i}", tick) for i in range(tick % 3 + 1)}, None)
    kept = [e["tick"] for e in await store.lease_log(100)]
    assert kept == list(range(12 - LOG_MAX, 12))
    pages, before = [], None
    while True:
        page = store.lease_log_page(2, before, max_bytes=max_bytes)
        assert 1 <= len(page.entries) <= 2
        assert len(page.entries) == 1 or sum(len(t) for _, t in page.entries[1:]) < max_bytes
        pages.append(page)
        if page.next_before is None:
            break
        before = page.next_before
    walked = [tick for page in reversed(pages) for tick, _ in page.entries]
    assert walked == kept
    newest = store.lease_log_page(1)
    assert newest.entries[0][0] == 11 and json.loads(newest.entries[0][1])[0]["tick"] == 11


async def test_redis_commit_sent_again_is_idempotent(redis_url: str, prefix: str, anyio_backend: str) -> None:  # noqa: F811
    """A commit whose first try timed out on the client but ran in Redis is sent again, merged
    with what queued meanwhile: each tick's log entry is there once, and an overtaken commit
    never puts older leases back."""
    store = RedisStore(redis_url, prefix=prefix, lease_log_max=LOG_MAX)
    await store.open()
    try:
        first = Commit.of_tick(1, {}, {"a": lease("a", 1)}, None)
        first.merge(Commit.of_tick(2, {}, {"a": lease("a", 2)}, None))
        store.write(first, None)
        again = Commit.of_tick(1, {}, {"a": lease("a", 1)}, None)
        again.merge(Commit.of_tick(2, {}, {"a": lease("a", 2)}, None))
        again.merge(Commit.of_tick(3, {}, {"a": lease("a", 3)}, None))
        store.write(again, None)
        store.write(Commit.of_tick(2, {}, {"a": lease("a", 2)}, None), None)  # overtaken
        assert [e["tick"] for e in await store.lease_log()] == [1, 2, 3]
        state = await store.load()
        assert state.tick == 3 and state.leases == {"a": lease("a", 3)}
    finally:
        await store.close()
