"""The shared, persistent store: state in one Redis, so a restart or a second instance loses nothing."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import redis
import redis.asyncio as aioredis
from hiredis import pack_command
from redis.exceptions import RedisError, ResponseError

from .base import Record, StoredState, StoreError

SCHEMA = "pharos.store/1"

# Atomic on the server, so two instances cannot both believe they hold the lead.
_ACQUIRE = """
local holder = redis.call('GET', KEYS[1])
if holder == ARGV[1] then
  redis.call('PEXPIRE', KEYS[1], ARGV[2])
  return 1
elseif redis.call('SET', KEYS[1], ARGV[1], 'NX', 'PX', ARGV[2]) then
  return 1
end
return 0
"""

_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then
  return redis.call('DEL', KEYS[1])
end
return 0
"""


_encoder = json.JSONEncoder(separators=(",", ":"))


def _flat(mapping: dict[bytes, bytes]) -> list[bytes]:
    return [x for pair in mapping.items() for x in pair]


def _dumps(value: Any) -> bytes:
    """A record as JSON bytes; a ``str`` is taken as JSON the engine already encoded (leases,
    telemetry: built once per tick for the sockets too). Bytes, not str: redis-py passes bytes
    through untouched, which matters at thousands of fields a tick."""
    if isinstance(value, str):
        return value.encode()
    return _encoder.encode(value).encode()


def _safe_url(url: str) -> str:
    """The URL without userinfo or query (either may carry a password), fit for an error message."""
    try:
        parts = urlsplit(url)
        netloc = parts.netloc.rpartition("@")[2]
        return urlunsplit((parts.scheme, netloc, parts.path, "", ""))
    except ValueError:
        return "<unparsable URL>"


def _decode_hash(raw: dict[bytes, bytes]) -> dict[str, Record]:
    return {key.decode(): json.loads(value) for key, value in raw.items()}


class RedisStore:
    """Keys live under ``prefix``: hashes ``uavs``, ``tokens``, ``telemetry``, ``leases`` (id → JSON),
    strings ``pedestrians`` (JSON), ``tick``, ``leader``, ``schema``, and the stream ``lease-log``.

        store = RedisStore("redis://127.0.0.1:6379/0")
        await store.open()
    """

    name = "redis"
    persistent = True

    def __init__(
        self, url: str, prefix: str = "pharos:", lease_log_max: int = 100_000, commit_timeout: float = 1.0
    ) -> None:
        self._url = url
        self._safe_url = _safe_url(url)
        self._lease_log_max = lease_log_max
        self._commit_timeout = commit_timeout
        self._redis: aioredis.Redis | None = None
        self._sync: redis.Redis | None = None  # the tick's commit (see ``commit_tick``)
        self._uavs = f"{prefix}uavs"
        self._tokens = f"{prefix}tokens"
        self._telemetry = f"{prefix}telemetry"
        self._leases = f"{prefix}leases"
        self._pedestrians = f"{prefix}pedestrians"
        self._tick = f"{prefix}tick"
        self._log = f"{prefix}lease-log"
        self._leader = f"{prefix}leader"
        self._schema = f"{prefix}schema"

    @contextmanager
    def _errors(self, doing: str) -> Iterator[None]:
        try:
            yield
        except RedisError as exc:
            raise StoreError(f"Redis at {self._safe_url}: {doing} failed: {exc}") from exc

    @property
    def _client(self) -> aioredis.Redis:
        if self._redis is None:
            raise StoreError(f"Redis store at {self._safe_url} is not open (call `await store.open()`)")
        return self._redis

    async def open(self) -> None:
        if self._redis is not None:
            return
        try:
            client = aioredis.from_url(self._url, decode_responses=False, socket_connect_timeout=5)
        except ValueError as exc:
            raise StoreError(f"invalid Redis URL {self._safe_url}: {exc}") from None
        try:
            with self._errors("connecting"):
                await client.ping()
                if not await client.set(self._schema, SCHEMA, nx=True):
                    found = await client.get(self._schema)
                    if found != SCHEMA.encode():
                        shown = found.decode(errors="replace") if found is not None else None
                        raise StoreError(
                            f"Redis at {self._safe_url} holds store schema {shown!r} under "
                            f"{self._schema!r}; this version reads {SCHEMA!r}"
                        )
        except BaseException:
            await client.aclose()
            raise
        self._redis = client
        self._sync = redis.Redis.from_url(
            self._url, decode_responses=False, socket_connect_timeout=5, socket_timeout=self._commit_timeout
        )  # fmt: skip
        self._acquire = client.register_script(_ACQUIRE)
        self._release = client.register_script(_RELEASE)

    async def close(self) -> None:
        if self._sync is not None:
            sync, self._sync = self._sync, None
            sync.close()
        if self._redis is not None:
            client, self._redis = self._redis, None
            await client.aclose()

    async def load(self) -> StoredState:
        with self._errors("loading state"):
            async with self._client.pipeline(transaction=True) as pipe:
                pipe.hgetall(self._uavs)
                pipe.hgetall(self._tokens)
                pipe.hgetall(self._telemetry)
                pipe.hgetall(self._leases)
                pipe.get(self._pedestrians)
                pipe.get(self._tick)
                uavs, tokens, telemetry, leases, pedestrians, tick = await pipe.execute()
        return StoredState(
            uavs=_decode_hash(uavs),
            tokens=_decode_hash(tokens),
            telemetry=_decode_hash(telemetry),
            leases=_decode_hash(leases),
            pedestrians=json.loads(pedestrians) if pedestrians is not None else {},
            tick=int(tick) if tick is not None else 0,
        )

    async def put_uav(self, uav: Record) -> None:
        with self._errors("storing a UAV"):
            await self._client.hset(self._uavs, uav["id"], _dumps(uav))

    async def delete_uav(self, uav_id: str) -> None:
        with self._errors("deleting a UAV"):
            async with self._client.pipeline(transaction=True) as pipe:
                pipe.hdel(self._uavs, uav_id)
                pipe.hdel(self._telemetry, uav_id)
                pipe.hdel(self._leases, uav_id)
                await pipe.execute()

    async def put_token(self, token: Record) -> None:
        with self._errors("storing a token"):
            await self._client.hset(self._tokens, token["id"], _dumps(token))

    async def delete_token(self, token_id: str) -> None:
        with self._errors("deleting a token"):
            await self._client.hdel(self._tokens, token_id)

    async def commit_tick(
        self,
        tick: int,
        telemetry: dict[str, Record],
        leases: dict[str, Record],
        pedestrians: dict[str, Record] | None,
    ) -> None:
        """One MULTI/EXEC, sent and awaited *blocking* (at most ``commit_timeout`` seconds; past
        that the tick fails, is logged and the next one commits again). The tick's leases go out
        only once they are stored, and awaiting the reply on the event loop let it first serve a
        round of every socket's telemetry: in ``pharos bench service`` at 1,000 UAVs the tick
        took 15.7/33.2 ms p50/p99 that way against 9.6/17.5 ms blocking (the commit itself
        is about 3 ms)."""
        # each lease is encoded once; the log entry is the same JSON texts joined into a list
        lease_json = {uav_id.encode(): _dumps(lease) for uav_id, lease in leases.items()}
        commands: list[tuple] = [(b"MULTI",)]
        if telemetry:
            encoded = {k.encode(): _dumps(v) for k, v in telemetry.items()}
            commands.append((b"HSET", self._telemetry.encode(), *_flat(encoded)))
        if lease_json:
            commands.append((b"HSET", self._leases.encode(), *_flat(lease_json)))
        if pedestrians is not None:
            commands.append((b"SET", self._pedestrians.encode(), _dumps(pedestrians)))
        commands.append((b"SET", self._tick.encode(), b"%d" % tick))
        # exact trimming: once full, each entry pushes one out (cheap); the log matches MemoryStore's
        log_entry = b"[" + b",".join(lease_json.values()) + b"]"
        commands.append((b"XADD", self._log.encode(), b"MAXLEN", b"%d" % self._lease_log_max, b"*",
                         b"tick", b"%d" % tick, b"leases", log_entry))  # fmt: skip
        commands.append((b"EXEC",))
        self._client  # noqa: B018  (raises unless open)
        with self._errors(f"committing tick {tick}"):
            self._transaction(commands)

    def _transaction(self, commands: list[tuple]) -> None:
        """Send MULTI … EXEC packed by hiredis in one write and read every reply (redis-py's
        pipeline spent 1.6 ms a tick encoding 2,000 arguments one by one, already bytes)."""
        pool = self._sync.connection_pool
        conn = pool.get_connection()
        try:
            conn.send_packed_command([b"".join([pack_command(c) for c in commands])])
            failed = None
            for _ in commands[:-1]:  # +OK, then +QUEUED each: all read, so the connection stays in step
                try:
                    conn.read_response()
                except ResponseError as exc:
                    failed = failed or exc
            replies = conn.read_response()  # EXEC: one reply per command, or EXECABORT
            if failed is not None:
                raise failed
            for reply in replies:
                if isinstance(reply, ResponseError):
                    raise reply
        except BaseException:
            conn.disconnect()  # whatever is still unread must not reach the next command
            raise
        finally:
            pool.release(conn)

    async def lease_log(self, count: int = 100) -> list[Record]:
        if count <= 0:
            return []
        with self._errors("reading the lease log"):
            entries = await self._client.xrevrange(self._log, count=count)
        return [
            {"tick": int(fields[b"tick"]), "leases": json.loads(fields[b"leases"])}
            for _, fields in reversed(entries)
        ]

    async def acquire_leadership(self, instance: str, ttl_ms: int) -> bool:
        client = self._client  # the scripts exist once open
        with self._errors("acquiring leadership"):
            return bool(await self._acquire(keys=[self._leader], args=[instance, ttl_ms], client=client))

    async def release_leadership(self, instance: str) -> None:
        client = self._client
        with self._errors("releasing leadership"):
            await self._release(keys=[self._leader], args=[instance], client=client)
