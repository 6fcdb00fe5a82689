"""The shared, persistent store: state in one Redis, so a restart or a second instance loses nothing."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from contextlib import contextmanager
from itertools import chain
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import redis
import redis.asyncio as aioredis
from hiredis import pack_command
from redis.exceptions import NoScriptError, RedisError, ResponseError

from .base import (
    AUDIT_MAX,
    LOG_PAGE_BYTES,
    Commit,
    Fence,
    LeaderLost,
    LogPage,
    Record,
    StoredState,
    StoreError,
    StoreWiped,
    to_json,
)

SCHEMA = "pharos.store/1"

# Atomic on the server, so two instances cannot both believe they hold the lead. KEYS: leader,
# epoch; ARGV: instance, ttl ms. Taken when free or held under this instance's own name (its
# previous run, killed: no wait for the key to lapse); each taking gets a new fencing epoch, so a
# previous run still alive under the same name is fenced off. Returns the epoch, or 0.
_ACQUIRE = """
local holder = redis.call('GET', KEYS[1])
if holder == ARGV[1] or redis.call('SET', KEYS[1], ARGV[1], 'NX', 'PX', ARGV[2]) then
  redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
  return redis.call('INCR', KEYS[2])
end
return 0
"""

_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then
  return redis.call('DEL', KEYS[1])
end
return 0
"""

# One commit, atomic, fenced. KEYS: leader, epoch, schema, telemetry, leases, pedestrians, tick,
# lease-log, uavs, tokens, constraints. ARGV: instance ('' = no fence), epoch, ttl ms, log max length, tick,
# pedestrians JSON ('' = unchanged), schema ('' unless rewriting a wiped store), then counts of
# telemetry pairs, lease pairs, log entries, UAV pairs, token pairs, constraint pairs, and those
# values in turn.
# A commit whose tick the store has already (sent again after a timeout that hid its success, or
# overtaken by a later one) writes nothing, and log entries of ticks stored already are skipped:
# re-sending is idempotent. Returns 1 written, -1 fenced off (another instance took the lead:
# nothing written), -2 the store lost everything (nothing written; the caller rewrites it with the
# registry).
_COMMIT = """
local n = 14
if redis.call('EXISTS', KEYS[3]) == 0 and ARGV[7] == '' then return -2 end
if ARGV[1] ~= '' then
  local epoch = redis.call('GET', KEYS[2])
  if epoch and epoch ~= ARGV[2] then return -1 end
  local holder = redis.call('GET', KEYS[1])
  if holder and holder ~= ARGV[1] then return -1 end
  if not epoch and ARGV[7] == '' then return -2 end
  redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[3])
  redis.call('SET', KEYS[2], ARGV[2])
end
if ARGV[7] ~= '' then redis.call('SET', KEYS[3], ARGV[7]) end
-- a commit sent again (its first try timed out here but ran) or overtaken: written already
local stored = tonumber(redis.call('GET', KEYS[7]) or '0')
if tonumber(ARGV[5]) <= stored and ARGV[7] == '' then return 1 end
local function hset(key, pairs)
  local first, last = n, n + 2 * pairs - 1
  while first <= last do
    local upto = math.min(first + 999, last)
    redis.call('HSET', key, unpack(ARGV, first, upto))
    first = upto + 1
  end
  n = n + 2 * pairs
end
hset(KEYS[4], tonumber(ARGV[8]))
hset(KEYS[5], tonumber(ARGV[9]))
local entries = tonumber(ARGV[10])
for i = 0, entries - 1 do
  if tonumber(ARGV[n + 2 * i]) > stored then
    redis.call('XADD', KEYS[8], 'MAXLEN', ARGV[4], '*',
               'tick', ARGV[n + 2 * i], 'leases', ARGV[n + 2 * i + 1])
  end
end
n = n + 2 * entries
hset(KEYS[9], tonumber(ARGV[11]))
hset(KEYS[10], tonumber(ARGV[12]))
hset(KEYS[11], tonumber(ARGV[13]))
if ARGV[6] ~= '' then redis.call('SET', KEYS[6], ARGV[6]) end
redis.call('SET', KEYS[7], ARGV[5])
return 1
"""
_COMMIT_SHA = hashlib.sha1(_COMMIT.encode()).hexdigest()


def _dumps(value: Any) -> bytes:
    """A record as JSON bytes (redis-py passes bytes through untouched)."""
    return to_json(value).encode()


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
    strings ``pedestrians`` (JSON), ``tick``, ``leader`` (holder, with a TTL), ``leader-epoch``
    (the fencing token), ``schema``, and the stream ``lease-log``.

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
        #: a request's own store calls (registration, destination, tokens) give up after this: a
        #: frozen Redis answers 503 instead of holding the request (and its socket) forever
        self._request_timeout = max(2.0, commit_timeout)
        self._redis: aioredis.Redis | None = None
        self._sync: redis.Redis | None = None  # commits and log pages, from threads (see ``write``)
        self._uavs = f"{prefix}uavs"
        self._tokens = f"{prefix}tokens"
        self._telemetry = f"{prefix}telemetry"
        self._leases = f"{prefix}leases"
        self._pedestrians = f"{prefix}pedestrians"
        self._tick = f"{prefix}tick"
        self._log = f"{prefix}lease-log"
        self._leader = f"{prefix}leader"
        self._schema = f"{prefix}schema"
        self._epoch = f"{prefix}leader-epoch"
        self._constraints = f"{prefix}constraints"
        self._audit = f"{prefix}audit"
        self._commit_keys = [
            k.encode()
            for k in (self._leader, self._epoch, self._schema, self._telemetry, self._leases,
                      self._pedestrians, self._tick, self._log, self._uavs, self._tokens,
                      self._constraints)
        ]  # fmt: skip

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
            client = aioredis.from_url(
                self._url,
                decode_responses=False,
                socket_connect_timeout=2,
                socket_timeout=self._request_timeout,
            )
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
            self._url, decode_responses=False, socket_connect_timeout=self._commit_timeout,
            socket_timeout=self._commit_timeout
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
                pipe.hgetall(self._constraints)
                uavs, tokens, telemetry, leases, pedestrians, tick, constraints = await pipe.execute()
        return StoredState(
            uavs=_decode_hash(uavs),
            tokens=_decode_hash(tokens),
            telemetry=_decode_hash(telemetry),
            leases=_decode_hash(leases),
            pedestrians=json.loads(pedestrians) if pedestrians is not None else {},
            constraints=_decode_hash(constraints),
            tick=int(tick) if tick is not None else 0,
        )

    async def put_uav(self, uav: Record) -> None:
        await self.put_uavs([uav])

    async def put_uavs(self, uavs: list[Record]) -> None:
        if not uavs:
            return
        with self._errors("storing UAVs" if len(uavs) > 1 else "storing a UAV"):
            await self._client.hset(self._uavs, mapping={u["id"]: _dumps(u) for u in uavs})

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

    async def put_constraint(self, constraint: Record, audit: Record) -> None:
        with self._errors("storing a constraint"):
            async with self._client.pipeline(transaction=True) as pipe:
                pipe.hset(self._constraints, constraint["id"], _dumps(constraint))
                pipe.lpush(self._audit, _dumps(audit))
                pipe.ltrim(self._audit, 0, AUDIT_MAX - 1)
                await pipe.execute()

    async def delete_constraint(self, constraint_id: str, audit: Record) -> None:
        with self._errors("deleting a constraint"):
            async with self._client.pipeline(transaction=True) as pipe:
                pipe.hdel(self._constraints, constraint_id)
                pipe.lpush(self._audit, _dumps(audit))
                pipe.ltrim(self._audit, 0, AUDIT_MAX - 1)
                await pipe.execute()

    async def append_audit(self, entry: Record) -> None:
        with self._errors("writing the audit log"):
            async with self._client.pipeline(transaction=True) as pipe:
                pipe.lpush(self._audit, _dumps(entry))
                pipe.ltrim(self._audit, 0, AUDIT_MAX - 1)
                await pipe.execute()

    async def audit(self, count: int = 100) -> list[Record]:
        with self._errors("reading the audit log"):
            raw = await self._client.lrange(self._audit, 0, count - 1)
        return [json.loads(x) for x in raw]

    def write(self, commit: Commit, fence: Fence | None) -> None:
        """The commit as one Lua script (``_COMMIT``): the fence is checked and the leader key
        renewed in the same atomic step as the writes, so a deposed instance writes nothing.
        Packed by hiredis and sent in one write on a blocking connection (at most
        ``commit_timeout`` seconds); the service calls it from its writer thread, off the event
        loop. Redis restarted since the script was loaded: EVAL instead of EVALSHA, once."""
        if self._sync is None:
            raise StoreError(f"Redis store at {self._safe_url} is not open (call `await store.open()`)")
        uavs, tokens = commit.registry or ({}, {})
        args: list[bytes | str] = [
            fence.instance.encode() if fence else b"",
            b"%d" % (fence.epoch if fence else 0),
            b"%d" % (fence.ttl_ms if fence else 0),
            b"%d" % self._lease_log_max,
            b"%d" % commit.tick,
            commit.pedestrians.encode() if commit.pedestrians is not None else b"",
            SCHEMA.encode() if commit.registry is not None else b"",
            b"%d" % len(commit.telemetry),
            b"%d" % len(commit.leases),
            b"%d" % len(commit.log),
            b"%d" % len(uavs),
            b"%d" % len(tokens),
            b"%d" % len(commit.constraints),
        ]
        # (str as they are: hiredis encodes them in C, no Python loop over thousands of texts)
        for mapping in (commit.telemetry, commit.leases):
            args += chain.from_iterable(mapping.items())
        for tick, text in commit.log:
            args += [b"%d" % tick, text]
        for mapping in (uavs, tokens, commit.constraints):
            args += chain.from_iterable(mapping.items())
        keys = self._commit_keys
        with self._errors(f"committing tick {commit.tick}"):
            try:
                reply = self._call((b"EVALSHA", _COMMIT_SHA.encode(), b"%d" % len(keys), *keys, *args))
            except NoScriptError:
                reply = self._call((b"EVAL", _COMMIT.encode(), b"%d" % len(keys), *keys, *args))
        if reply == -1:
            raise LeaderLost(
                f"Redis at {self._safe_url}: tick {commit.tick} refused, another instance took the lead "
                f"(this one held epoch {fence.epoch if fence else '?'})"
            )
        if reply == -2:
            raise StoreWiped(f"Redis at {self._safe_url} holds no Pharos state any more (restarted empty?)")

    def _call(self, command: tuple) -> object:
        """Send one command packed by hiredis in one write and read its reply (redis-py's own
        packing spent 1.6 ms a tick on 2,000 arguments that are bytes already)."""
        pool = self._sync.connection_pool
        conn = pool.get_connection()
        try:
            conn.send_packed_command([pack_command(command)])
            reply = conn.read_response()
        except ResponseError:
            raise  # a whole reply was read: the connection is still in step
        except BaseException:
            conn.disconnect()  # whatever is still unread must not reach the next command
            raise
        finally:
            pool.release(conn)
        return reply

    def lease_log_page(
        self, count: int, before: str | None = None, max_bytes: int = LOG_PAGE_BYTES
    ) -> LogPage:
        """Read on the blocking connection in chunks (each entry may be ~250 B × the fleet), so
        a page stops near ``max_bytes``; the cursor is the stream id of the page's oldest entry."""
        if self._sync is None:
            raise StoreError(f"Redis store at {self._safe_url} is not open (call `await store.open()`)")
        newest_first: list[tuple[int, str]] = []
        size, top, oldest = 0, "+" if before is None else f"({before}", None
        with self._errors("reading the lease log"):
            while len(newest_first) < count and (not newest_first or size < max_bytes):
                chunk = self._sync.xrevrange(
                    self._log, max=top, min="-", count=min(50, count - len(newest_first))
                )
                if not chunk:
                    oldest = None  # nothing older than this page
                    break
                for stream_id, fields in chunk:
                    text = fields[b"leases"].decode()
                    newest_first.append((int(fields[b"tick"]), text))
                    size += len(text)
                    oldest = stream_id.decode()
                    if size >= max_bytes:
                        break
                top = f"({oldest}"
            if oldest is not None and not self._sync.xrevrange(self._log, max=top, min="-", count=1):
                oldest = None
        return LogPage(newest_first[::-1], oldest)

    async def lease_log(self, count: int = 100) -> list[Record]:
        if count <= 0:
            return []
        with self._errors("reading the lease log"):
            entries = await self._client.xrevrange(self._log, count=count)
        return [
            {"tick": int(fields[b"tick"]), "leases": json.loads(fields[b"leases"])}
            for _, fields in reversed(entries)
        ]

    async def acquire_leadership(self, instance: str, ttl_ms: int) -> int:
        client = self._client  # the scripts exist once open
        with self._errors("acquiring leadership"):
            return int(
                await self._acquire(keys=[self._leader, self._epoch], args=[instance, ttl_ms], client=client)
            )

    async def release_leadership(self, instance: str) -> None:
        client = self._client
        with self._errors("releasing leadership"):
            await self._release(keys=[self._leader], args=[instance], client=client)
