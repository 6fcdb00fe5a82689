"""Zone ownership and zone state: the map cut into tiles ("zones", ids such as ``"3.4"`` = column
3, row 4), any number of instances sharing them, each zone ticked by one instance at a time.

One interface (``ZoneStore``), two implementations: ``MemoryZones`` (in-process; its clock is
injectable, so a simulation drives the TTLs with simulated time) and ``RedisZones`` (a single
Redis or a Redis Cluster). Every call is synchronous and blocking.

Ownership. A zone's owner key holds ``"<token> <instance>"`` with a TTL. ``acquire`` takes a zone
that is free, or held under the caller's own instance name (its earlier run, killed: no wait for
the TTL), and each taking gets a new, strictly higher fencing token. The holder keeps its token
with ``renew`` or ``commit`` (each renews the TTL); once the TTL has run out the zone is no longer
held, even by the same instance under the same token, until an ``acquire`` takes it again under a
new token: an instance that could not renew in time steps down, whether or not another took the
zone meanwhile (``renew`` False, ``commit`` FENCED).

State, per zone, written only by ``commit`` (atomic, fenced by the token): the leases and the
telemetry of the UAVs in the zone (uav id → JSON), the zone's tick, the edge snapshot
``(tick, text)`` that the neighbours read every tick, and the zone's lease log (one entry per tick:
the tick and the JSON text of its leases list; the newest ``log_max`` kept).

Redis keys. Every key of zone z carries the hash tag of z, ``<prefix>{z:<zone>}:<name>``, so a
Redis Cluster spreads the zones over its nodes and each zone's script touches only keys of one
slot: ``owner`` (string ``"<token> <instance>"``, PX), ``token`` (the fencing counter, never reset),
``tick``, ``leases``/``telemetry`` (hashes), ``edge`` (string ``"<tick> <text>"``) and ``log`` (a
stream whose entry ids are ``<tick>-0``: ordered by tick, never twice the same).
"""

from __future__ import annotations

import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from itertools import chain, islice
from typing import Any, NamedTuple, Protocol

import redis
import redis.cluster
from hiredis import pack_command
from redis.exceptions import ConnectionError, NoScriptError, RedisClusterException, RedisError, ResponseError

from .base import Record, StoreError, to_json

#: ``commit``: written (or a re-send of a tick written already: idempotent)
WRITTEN = 1
#: ``commit``: refused, nothing written: the caller does not hold the zone under that token
FENCED = -1

#: lease-log entries a zone keeps by default (at 10 Hz: about 83 minutes)
LOG_MAX = 50_000
#: inbox messages a zone keeps (at 1,000 UAVs reporting at 10 Hz in one zone: 10 s)
INBOX_MAX = 100_000
#: inbox messages one read returns per zone at most
INBOX_BATCH = 10_000


class Owner(NamedTuple):
    """Who holds a zone: ``instance`` under fencing ``token``, for ``ms_left`` more ms unless renewed."""

    instance: str
    token: int
    ms_left: int


class Edge(NamedTuple):
    """A zone's edge snapshot: the text its owner committed with ``tick``."""

    tick: int
    text: str


LogArg = str | Sequence[tuple[int, str]]
"""A commit's lease-log entries: the JSON text of the tick's leases list (one entry, for the commit's
tick), or several ``(tick, text)`` in increasing tick order, the last no later than the commit's
tick (ticks the writer merged into one commit); entries of ticks stored already are skipped."""


def check_zone(zone: str) -> str:
    """A zone id fit for a key: not empty, no braces (they would move the hash tag), no spaces."""
    if not isinstance(zone, str) or not zone or any(c in zone for c in "{} \r\n"):
        raise ValueError(f"invalid zone id {zone!r} (a non-empty string without braces or spaces)")
    return zone


def _log_entries(tick: int, log: LogArg) -> list[tuple[int, str]]:
    entries = [(tick, log)] if isinstance(log, str) else [(int(t), to_json(text)) for t, text in log]
    previous = 0
    for t, _ in entries:
        if t <= previous or t > tick:
            raise ValueError(
                f"lease-log entries of a commit must have increasing ticks from 1 up to the commit's "
                f"tick {tick}; got ticks {[t for t, _ in entries]}"
            )
        previous = t
    return entries


class ZoneStore(Protocol):
    """What the zone engine needs of a store. Records are JSON text (``str``) or JSON-ready dicts on
    the way in; reads give JSON text back."""

    def acquire(self, zone: str, instance: str, ttl_ms: int) -> int:
        """Take the zone if no live owner holds it, or it is held under ``instance`` (its earlier
        run): a new fencing token, higher than any the zone gave before; 0 if another instance
        holds it. (The holder keeps its token with ``renew``: acquiring again fences off its own
        commits still in flight.)"""

    def renew(self, zone: str, instance: str, token: int, ttl_ms: int) -> bool:
        """Extend the holder's TTL to ``ttl_ms`` from now; False if it does not hold the zone under
        ``token`` any more (the caller steps down)."""

    def release(self, zone: str, instance: str, token: int) -> bool:
        """Give the zone up (an orderly stop): True if it was held under ``token``, else nothing changes."""

    def owners(self, zones: Iterable[str]) -> dict[str, Owner | None]:
        """Each zone's owner, None for a zone nobody holds (one round trip)."""

    def commit(
        self,
        zone: str,
        instance: str,
        token: int,
        ttl_ms: int,
        tick: int,
        *,
        leases: Mapping[str, Record | str],
        removed: Iterable[str] = (),
        telemetry: Mapping[str, Record | str] | None = None,
        edge: str | None = None,
        log: LogArg = (),
    ) -> int:
        """One tick of the zone, atomically: FENCED (nothing written) unless ``instance`` holds the
        zone under ``token``; else the TTL renewed, and WRITTEN, having written nothing more if the
        zone's stored tick is ``tick`` or later (a re-send), else: ``leases`` and ``telemetry`` set,
        ``removed`` UAVs (handed to another zone) deleted from both, the edge snapshot set to
        ``(tick, edge)`` (None: unchanged), the lease-log entries appended and the tick stored."""

    def commit_many(self, commits: Sequence[Mapping[str, Any]]) -> list[int]:
        """Several zones' ``commit``s (each the keyword arguments of one), sent together (one
        round trip per Redis node); each is atomic and fenced on its own, as ``commit``."""

    def edges(self, zones: Iterable[str]) -> dict[str, Edge | None]:
        """The zones' edge snapshots (None: the zone never committed one), in one round trip."""

    def zone_tick(self, zone: str) -> int:
        """The zone's stored tick (0: never committed); a new owner goes on from there."""

    def zone_leases(self, zone: str) -> dict[str, str]:
        """The zone's leases, uav id → JSON."""

    def zone_telemetry(self, zone: str) -> dict[str, str]:
        """The zone's telemetry, uav id → JSON."""

    def zone_log(self, zone: str, count: int = 100, before: int | None = None) -> list[tuple[int, str]]:
        """The newest ``count`` lease-log entries of the zone with a tick before ``before`` (None:
        the newest), oldest first: ``(tick, JSON text of its leases list)``."""

    def zones(self) -> list[str]:
        """Every zone that ever committed state, sorted."""

    def post(self, zone: str, messages: Sequence[str]) -> None:
        """Append messages (JSON text) to the zone's inbox, in order: what any instance receives
        for a UAV in the zone (its telemetry, its registration) on its way to the zone's owner.
        The newest ``INBOX_MAX`` are kept."""

    def post_many(self, by_zone: Mapping[str, Sequence[str]]) -> None:
        """``post`` for several zones at once (one round trip per store node)."""

    def inbox(self, after: Mapping[str, str]) -> dict[str, list[tuple[str, str]]]:
        """Per zone, the inbox messages after the position ``after[zone]`` (``"0"``: from the
        start), oldest first, as ``(position, text)``, at most ``INBOX_BATCH`` each (one round
        trip). The owner keeps the position it has read up to in the zone's committed state, so a
        new owner reads on from there: a message is never lost, and may be read twice."""

    def announce(self, instance: str, ttl_ms: int) -> list[str]:
        """Say this instance is alive for ``ttl_ms``; returns the instances alive now (itself
        included), so each can take its fair share of the zones."""

    def settle(self, name: str, value: str) -> str:
        """Store ``value`` under ``name`` unless a value is there already; return the stored one
        (the first instance's settings, which every later one must match)."""

    def close(self) -> None: ...


# --- in-process ---------------------------------------------------------------------------------


@dataclass
class _Zone:
    holder: str | None = None
    holder_token: int = 0
    expires_at: float = 0.0
    counter: int = 0
    tick: int = 0
    committed: bool = False
    leases: dict[str, str] = field(default_factory=dict)
    telemetry: dict[str, str] = field(default_factory=dict)
    edge: Edge | None = None
    log: deque[tuple[int, str]] = field(default_factory=deque)
    inbox: deque[tuple[int, str]] = field(default_factory=lambda: deque(maxlen=INBOX_MAX))
    posted: int = 0


class MemoryZones:
    """Zones in this process (several simulated instances may share one). ``clock`` gives seconds
    (``time.monotonic`` by default); a simulation passes its own to drive the TTLs. Thread-safe."""

    name = "memory"

    def __init__(self, clock: Callable[[], float] = time.monotonic, log_max: int = LOG_MAX) -> None:
        if log_max < 1:
            raise ValueError(f"log_max must be at least 1, got {log_max}")
        self._clock = clock
        self._log_max = log_max
        self._zones: dict[str, _Zone] = {}
        self._alive: dict[str, float] = {}
        self._settled: dict[str, str] = {}
        self._lock = threading.Lock()

    def _zone(self, zone: str) -> _Zone:
        found = self._zones.get(zone)
        if found is None:
            found = self._zones[check_zone(zone)] = _Zone(log=deque(maxlen=self._log_max))
        return found

    def _holder(self, z: _Zone, now: float) -> tuple[str, int] | None:
        if z.holder is not None and now < z.expires_at:
            return z.holder, z.holder_token
        return None

    def acquire(self, zone: str, instance: str, ttl_ms: int) -> int:
        with self._lock:
            z, now = self._zone(zone), self._clock()
            held = self._holder(z, now)
            if held is not None and held[0] != instance:
                return 0
            z.counter += 1
            z.holder, z.holder_token, z.expires_at = instance, z.counter, now + ttl_ms / 1000
            return z.counter

    def _holds(self, zone: str, instance: str, token: int) -> _Zone | None:
        z = self._zones.get(zone)
        if z is None or self._holder(z, self._clock()) != (instance, token):
            return None
        return z

    def renew(self, zone: str, instance: str, token: int, ttl_ms: int) -> bool:
        with self._lock:
            z = self._holds(zone, instance, token)
            if z is None:
                return False
            z.expires_at = self._clock() + ttl_ms / 1000
            return True

    def release(self, zone: str, instance: str, token: int) -> bool:
        with self._lock:
            z = self._holds(zone, instance, token)
            if z is None:
                return False
            z.holder, z.holder_token, z.expires_at = None, 0, 0.0
            return True

    def owners(self, zones: Iterable[str]) -> dict[str, Owner | None]:
        with self._lock:
            now, found = self._clock(), {}
            for zone in zones:
                z = self._zones.get(check_zone(zone))
                held = None if z is None else self._holder(z, now)
                found[zone] = (
                    None
                    if held is None
                    else Owner(held[0], held[1], max(0, round((z.expires_at - now) * 1000)))
                )
            return found

    def commit(
        self,
        zone: str,
        instance: str,
        token: int,
        ttl_ms: int,
        tick: int,
        *,
        leases: Mapping[str, Record | str],
        removed: Iterable[str] = (),
        telemetry: Mapping[str, Record | str] | None = None,
        edge: str | None = None,
        log: LogArg = (),
    ) -> int:
        entries = _log_entries(tick, log)
        lease_texts = {k: to_json(v) for k, v in leases.items()}
        telemetry_texts = {k: to_json(v) for k, v in (telemetry or {}).items()}
        removed = list(removed)
        with self._lock:
            z = self._holds(zone, instance, token)
            if z is None:
                return FENCED
            z.expires_at = self._clock() + ttl_ms / 1000
            if tick <= z.tick:
                return WRITTEN
            z.log.extend(e for e in entries if e[0] > z.tick)
            z.leases.update(lease_texts)
            z.telemetry.update(telemetry_texts)
            for uav_id in removed:
                z.leases.pop(uav_id, None)
                z.telemetry.pop(uav_id, None)
            if edge is not None:
                z.edge = Edge(tick, edge)
            z.tick, z.committed = tick, True
            return WRITTEN

    def commit_many(self, commits: Sequence[Mapping[str, Any]]) -> list[int]:
        return [self.commit(**c) for c in commits]

    def edges(self, zones: Iterable[str]) -> dict[str, Edge | None]:
        with self._lock:
            return {zone: (z.edge if (z := self._zones.get(check_zone(zone))) else None) for zone in zones}

    def zone_tick(self, zone: str) -> int:
        with self._lock:
            z = self._zones.get(check_zone(zone))
            return z.tick if z else 0

    def zone_leases(self, zone: str) -> dict[str, str]:
        with self._lock:
            z = self._zones.get(check_zone(zone))
            return dict(z.leases) if z else {}

    def zone_telemetry(self, zone: str) -> dict[str, str]:
        with self._lock:
            z = self._zones.get(check_zone(zone))
            return dict(z.telemetry) if z else {}

    def zone_log(self, zone: str, count: int = 100, before: int | None = None) -> list[tuple[int, str]]:
        with self._lock:
            z = self._zones.get(check_zone(zone))
            if z is None or count <= 0:
                return []
            entries = [e for e in z.log if before is None or e[0] < before]
            return entries[-count:]

    def zones(self) -> list[str]:
        with self._lock:
            return sorted(zone for zone, z in self._zones.items() if z.committed)

    def post(self, zone: str, messages: Sequence[str]) -> None:
        with self._lock:
            z = self._zone(zone)
            for text in messages:
                z.posted += 1
                z.inbox.append((z.posted, text))

    def post_many(self, by_zone: Mapping[str, Sequence[str]]) -> None:
        for zone, messages in by_zone.items():
            self.post(zone, messages)

    def inbox(self, after: Mapping[str, str]) -> dict[str, list[tuple[str, str]]]:
        with self._lock:
            out = {}
            for zone, at in after.items():
                z = self._zones.get(check_zone(zone))
                n = int(at.split("-", 1)[0])
                found = []
                if z is not None and z.inbox:  # (positions are consecutive: start where n + 1 is)
                    first = max(0, n + 1 - z.inbox[0][0])
                    found = [(f"{i}-0", t) for i, t in islice(z.inbox, first, first + INBOX_BATCH)]
                out[zone] = found
            return out

    def announce(self, instance: str, ttl_ms: int) -> list[str]:
        with self._lock:
            now = self._clock()
            self._alive[instance] = now + ttl_ms / 1000
            self._alive = {k: t for k, t in self._alive.items() if t > now}
            return sorted(self._alive)

    def settle(self, name: str, value: str) -> str:
        with self._lock:
            return self._settled.setdefault(name, value)

    def close(self) -> None:
        return None


# --- Redis --------------------------------------------------------------------------------------

# KEYS: owner, token. ARGV: instance, ttl ms. Taken when free or held under this instance's own
# name; each taking gets a new token. A zone whose counter is missing (never taken, or a Redis that
# restarted empty) seeds it from the server's clock in ms, so tokens stay higher than any given
# before a wipe (a paused holder of an old token can never match a new one). Returns the token or 0.
_ACQUIRE = """
local cur = redis.call('GET', KEYS[1])
if cur then
  local space = string.find(cur, ' ', 1, true)
  if string.sub(cur, space + 1) ~= ARGV[1] then return 0 end
end
local token
if redis.call('EXISTS', KEYS[2]) == 1 then
  token = redis.call('INCR', KEYS[2])
else
  local now = redis.call('TIME')
  token = tonumber(now[1]) * 1000 + math.floor(tonumber(now[2]) / 1000)
  redis.call('SET', KEYS[2], string.format('%d', token))
end
redis.call('SET', KEYS[1], string.format('%d', token) .. ' ' .. ARGV[1], 'PX', ARGV[2])
return token
"""

# KEYS: owner. ARGV: '<token> <instance>', ttl ms. 1 renewed, 0 not held so.
_RENEW = """
if redis.call('GET', KEYS[1]) == ARGV[1] then
  redis.call('PEXPIRE', KEYS[1], ARGV[2])
  return 1
end
return 0
"""

# KEYS: owner. ARGV: '<token> <instance>'. 1 released, 0 not held so.
_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then
  redis.call('DEL', KEYS[1])
  return 1
end
return 0
"""

# One tick of one zone, atomic, fenced. KEYS: owner, tick, leases, telemetry, edge, log.
# ARGV: '<token> <instance>', ttl ms, tick, log max length, edge ('<tick> <text>', '' = unchanged),
# counts of lease pairs, telemetry pairs, removed ids and log entries, then those in turn (log
# entries as tick, text). The checks come before any write, and the log (XADD, which could refuse an
# id) before the other writes: a refusal writes nothing. Returns 1 written (or already: a re-send),
# -1 fenced off.
_COMMIT = """
if redis.call('GET', KEYS[1]) ~= ARGV[1] then return -1 end
redis.call('PEXPIRE', KEYS[1], ARGV[2])
local stored = tonumber(redis.call('GET', KEYS[2]) or '0')
if tonumber(ARGV[3]) <= stored then return 1 end
local nleases, ntelemetry = tonumber(ARGV[6]), tonumber(ARGV[7])
local nremoved, nlog = tonumber(ARGV[8]), tonumber(ARGV[9])
local n = 10
local lease_at, telemetry_at, removed_at, log_at = n, n + 2 * nleases, n + 2 * nleases + 2 * ntelemetry,
  n + 2 * nleases + 2 * ntelemetry + nremoved
for i = 0, nlog - 1 do
  local t = ARGV[log_at + 2 * i]
  if tonumber(t) > stored then
    redis.call('XADD', KEYS[6], 'MAXLEN', ARGV[4], t .. '-0', 'tick', t, 'leases', ARGV[log_at + 2 * i + 1])
  end
end
local function each(command, key, first, count)
  local last = first + count - 1
  while first <= last do
    local upto = math.min(first + 999, last)
    redis.call(command, key, unpack(ARGV, first, upto))
    first = upto + 1
  end
end
each('HSET', KEYS[3], lease_at, 2 * nleases)
each('HSET', KEYS[4], telemetry_at, 2 * ntelemetry)
each('HDEL', KEYS[3], removed_at, nremoved)
each('HDEL', KEYS[4], removed_at, nremoved)
if ARGV[5] ~= '' then redis.call('SET', KEYS[5], ARGV[5]) end
redis.call('SET', KEYS[2], ARGV[3])
return 1
"""

_KEY_NAMES = ("owner", "token", "tick", "leases", "telemetry", "edge", "log", "inbox")


def _describe(client: Any) -> str:
    """Where the client points, without credentials, for error messages."""
    try:
        if isinstance(client, redis.cluster.RedisCluster):
            nodes = client.get_nodes() or client.nodes_manager.startup_nodes.values()
            shown = ",".join(sorted(f"{n.host}:{n.port}" for n in nodes)[:4])
            return f"Redis Cluster at {shown}"
        kwargs = client.connection_pool.connection_kwargs
        if "path" in kwargs:
            return f"Redis at unix:{kwargs['path']}"
        return f"Redis at {kwargs.get('host', '?')}:{kwargs.get('port', '?')}/{kwargs.get('db', 0)}"
    except Exception:  # noqa: BLE001 (a description must never be what fails)
        return "Redis"


def _text(value: bytes | str) -> str:
    return value.decode() if isinstance(value, bytes) else value


def _field(fields: dict, name: str) -> bytes | str:
    """A stream entry's field, whether the client decodes replies or not."""
    return fields[name.encode()] if name.encode() in fields else fields[name]


def _owner(raw: bytes | str | None, ms_left: int) -> Owner | None:
    if raw is None or ms_left == -2:
        return None
    token, _, instance = _text(raw).partition(" ")
    return Owner(instance, int(token), max(0, ms_left))


def _edge(raw: bytes | str | None) -> Edge | None:
    if raw is None:
        return None
    tick, _, text = _text(raw).partition(" ")
    return Edge(int(tick), text)


def _send(pool: Any, command: bytes) -> Any:
    """One packed command on a connection of ``pool``, and its reply."""
    conn = pool.get_connection()
    try:
        conn.send_packed_command([command])
        return conn.read_response()
    except ResponseError:
        raise  # a whole reply was read: the connection is still in step
    except BaseException:
        conn.disconnect()  # whatever is still unread must not reach the next command
        raise
    finally:
        pool.release(conn)


_GLOB = re.compile(r"([*?\[\]\\])")


class RedisZones:
    """Zones in a Redis or a Redis Cluster, through ``client``: a *sync* ``redis.Redis`` or
    ``redis.cluster.RedisCluster`` (give it socket timeouts: a Redis that stops answering then
    raises ``StoreError`` instead of hanging; ``from_url`` does). ``prefix`` must not hold braces
    (the zone's hash tag must be the key's first)."""

    name = "redis"

    def __init__(self, client: redis.Redis | redis.cluster.RedisCluster, prefix: str = "pharos:",
                 log_max: int = LOG_MAX) -> None:  # fmt: skip
        if "{" in prefix or "}" in prefix:
            raise ValueError(
                f"a zone store prefix must not hold braces (the zone's hash tag comes first): {prefix!r}"
            )
        if log_max < 1:
            raise ValueError(f"log_max must be at least 1, got {log_max}")
        self._client = client
        self._prefix = prefix
        self._log_max = log_max
        self._cluster = isinstance(client, redis.cluster.RedisCluster)
        self._where = _describe(client)
        self._acquire = client.register_script(_ACQUIRE)
        self._renew = client.register_script(_RENEW)
        self._release = client.register_script(_RELEASE)
        self._commit = client.register_script(_COMMIT)
        self._keys: dict[str, tuple[str, ...]] = {}

    @classmethod
    def from_url(cls, url: str, prefix: str = "pharos:", *, cluster: bool | None = None, timeout: float = 1.0,
                 log_max: int = LOG_MAX) -> RedisZones:  # fmt: skip
        """A store on its own client: ``timeout`` seconds for connecting and for each reply, and one
        retry, at once, after a connection error or a timeout (a pooled connection broken by a
        Redis restart; in a cluster, after a refresh of the slot map), so a Redis that is down or
        frozen is a ``StoreError`` within about two timeouts (redis-py's default retries three
        times with backoff: seconds). ``cluster`` None: asks the server whether it is a cluster node."""
        from redis.backoff import NoBackoff
        from redis.retry import Retry

        from .redis import _safe_url

        options = dict(socket_connect_timeout=timeout, socket_timeout=timeout, retry=Retry(NoBackoff(), 1))
        try:
            if cluster is None:
                probe = redis.Redis.from_url(url, **options)
                try:
                    cluster = probe.info("cluster").get("cluster_enabled") == 1
                finally:
                    probe.close()
            kind = redis.cluster.RedisCluster if cluster else redis.Redis
            client: Any = kind.from_url(url, **options)
        except ValueError as exc:
            raise StoreError(f"invalid Redis URL {_safe_url(url)}: {exc}") from None
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"Redis at {_safe_url(url)}: connecting failed: {exc}") from exc
        return cls(client, prefix, log_max)

    @property
    def where(self) -> str:
        """Which Redis, in words (its address, and whether a cluster)."""
        return self._where

    @property
    def client(self) -> redis.Redis | redis.cluster.RedisCluster:
        return self._client

    def key(self, zone: str, name: str) -> str:
        """The key ``name`` (one of owner, token, tick, leases, telemetry, edge, log, inbox) of ``zone``."""
        return self._zone_keys(zone)[_KEY_NAMES.index(name)]

    def _zone_keys(self, zone: str) -> tuple[str, ...]:
        keys = self._keys.get(zone)
        if keys is None:
            base = f"{self._prefix}{{z:{check_zone(zone)}}}:"
            keys = tuple(base + name for name in _KEY_NAMES)
            if len(self._keys) < 100_000:
                self._keys[zone] = keys
        return keys

    @contextmanager
    def _errors(self, doing: str) -> Iterator[None]:
        try:
            yield
        except (RedisError, RedisClusterException) as exc:
            raise StoreError(f"{self._where}: {doing} failed: {type(exc).__name__}: {exc}") from exc

    def acquire(self, zone: str, instance: str, ttl_ms: int) -> int:
        owner, token = self._zone_keys(zone)[:2]
        with self._errors(f"acquiring zone {zone}"):
            return int(self._acquire(keys=[owner, token], args=[instance, int(ttl_ms)]))

    def renew(self, zone: str, instance: str, token: int, ttl_ms: int) -> bool:
        owner = self._zone_keys(zone)[0]
        with self._errors(f"renewing zone {zone}"):
            return self._renew(keys=[owner], args=[f"{int(token)} {instance}", int(ttl_ms)]) == 1

    def release(self, zone: str, instance: str, token: int) -> bool:
        owner = self._zone_keys(zone)[0]
        with self._errors(f"releasing zone {zone}"):
            return self._release(keys=[owner], args=[f"{int(token)} {instance}"]) == 1

    def owners(self, zones: Iterable[str]) -> dict[str, Owner | None]:
        zones = list(zones)
        with self._errors("reading the zones' owners"):
            pipe = self._client.pipeline(transaction=False)
            for zone in zones:
                owner = self._zone_keys(zone)[0]
                pipe.get(owner)
                pipe.pttl(owner)
            replies = pipe.execute() if zones else []
        return {zone: _owner(replies[2 * i], replies[2 * i + 1]) for i, zone in enumerate(zones)}

    def commit(
        self,
        zone: str,
        instance: str,
        token: int,
        ttl_ms: int,
        tick: int,
        *,
        leases: Mapping[str, Record | str],
        removed: Iterable[str] = (),
        telemetry: Mapping[str, Record | str] | None = None,
        edge: str | None = None,
        log: LogArg = (),
    ) -> int:
        keys, args = self._commit_call(zone, instance, token, ttl_ms, tick, leases=leases, removed=removed,
                                       telemetry=telemetry, edge=edge, log=log)  # fmt: skip
        with self._errors(f"committing tick {tick} of zone {zone}"):
            reply = self._fast(self._commit, keys, args)
        return WRITTEN if reply == 1 else FENCED

    def commit_many(self, commits: Sequence[Mapping[str, Any]]) -> list[int]:
        calls = [self._commit_call(**c) for c in commits]
        if not calls:
            return []
        with self._errors(f"committing zones {', '.join(c['zone'] for c in commits[:4])}"):
            try:
                packed = [pack_command((b"EVALSHA", self._commit.sha, len(k), *k, *a)) for k, a in calls]
                replies = self._batch(packed, [k[0] for k, _ in calls])
            except (RedisError, RedisClusterException):
                # (a script the server lost, a moved slot, a broken connection: one by one, through
                # the path that recovers; a commit sent twice is idempotent)
                replies = [self._commit(keys=k, args=a) for k, a in calls]
        return [WRITTEN if r == 1 else FENCED for r in replies]

    def _commit_call(
        self,
        zone: str,
        instance: str,
        token: int,
        ttl_ms: int,
        tick: int,
        *,
        leases: Mapping[str, Record | str],
        removed: Iterable[str] = (),
        telemetry: Mapping[str, Record | str] | None = None,
        edge: str | None = None,
        log: LogArg = (),
    ) -> tuple[list[str], list[Any]]:
        """The commit script's keys and arguments."""
        entries = _log_entries(tick, log)
        removed = list(removed)
        telemetry = telemetry or {}
        keys = self._zone_keys(zone)
        args: list[Any] = [
            f"{int(token)} {instance}", int(ttl_ms), int(tick), self._log_max,
            "" if edge is None else f"{int(tick)} {edge}",
            len(leases), len(telemetry), len(removed), len(entries),
        ]  # fmt: skip
        for mapping in (leases, telemetry):
            args += chain.from_iterable((k, to_json(v)) for k, v in mapping.items())
        args += removed
        args += chain.from_iterable(entries)
        return [keys[0], keys[2], keys[3], keys[4], keys[5], keys[6]], args

    def _fast(self, script: Any, keys: list[str], args: list[Any]) -> Any:
        """``script`` run by EVALSHA packed by hiredis and sent in one write on a connection to the
        node of the keys' slot (redis-py's own packing of a commit's ~400 arguments costs 0.4 ms).
        Whatever redis-py knows how to recover from (a script the server does not have, a broken
        connection; in a cluster also a moved slot, a node down or slow) goes through the
        ``register_script`` path once: it loads the script, reconnects, refreshes the slot map and
        retries as the client was configured to. A commit sent twice is idempotent (the tick)."""
        command = pack_command((b"EVALSHA", script.sha, len(keys), *keys, *args))
        try:
            if self._cluster:
                node = self._client.get_node_from_key(keys[0])
                pool = self._client.get_redis_connection(node).connection_pool
            else:
                pool = self._client.connection_pool
            return _send(pool, command)
        except (RedisError, RedisClusterException) as exc:
            if not (self._cluster or isinstance(exc, (NoScriptError, ConnectionError))):
                raise
        return script(keys=keys, args=args)

    def edges(self, zones: Iterable[str]) -> dict[str, Edge | None]:
        zones = list(zones)
        if not zones:
            return {}
        names = [self._zone_keys(zone)[5] for zone in zones]
        with self._errors("reading the zones' edges"):
            if self._cluster:
                try:
                    raw = self._gets_by_node(names)
                except (RedisError, RedisClusterException):
                    # redis-py's pipeline, which follows moved slots and refreshes the slot map
                    pipe = self._client.pipeline(transaction=False)
                    for name in names:
                        pipe.get(name)
                    raw = pipe.execute()
            else:
                raw = self._client.mget(names)
        return {zone: _edge(value) for zone, value in zip(zones, raw, strict=True)}

    def _batch(self, commands: list[bytes], keys: list[str]) -> list[Any]:
        """Packed commands, each on the node of its key, all sent before any reply is read (one
        round trip per node); raises on any error, for the caller to fall back."""
        if not self._cluster:
            pool = self._client.connection_pool
            conn = pool.get_connection()
            try:
                conn.send_packed_command([b"".join(commands)])
                replies, failed = [], None
                for _ in commands:
                    try:
                        replies.append(conn.read_response())
                    except ResponseError as exc:  # (the rest is still read: the connection stays in step)
                        failed = exc
                if failed is not None:
                    raise failed
                return replies
            except BaseException as exc:
                if not isinstance(exc, ResponseError):
                    conn.disconnect()
                raise
            finally:
                pool.release(conn)
        return self._by_node(commands, keys)

    def _gets_by_node(self, names: list[str]) -> list[Any]:
        """GET of each key, in a cluster: one batch to each node holding some, all sent (packed by
        hiredis) before any is read, so the round trips overlap (redis-py's pipeline spends ~0.7 ms
        of Python on 8 keys). Raises on any error or redirection, for the caller to fall back."""
        return self._by_node([pack_command((b"GET", name)) for name in names], names)

    def _by_node(self, commands: list[bytes], keys: list[str]) -> list[Any]:
        """Packed commands in a cluster, each to the node of its key, in one batch per node."""
        batches: dict[str, tuple[Any, list[int]]] = {}
        for i, name in enumerate(keys):
            node = self._client.get_node_from_key(name)
            batch = batches.get(node.name)
            if batch is None:
                batch = batches[node.name] = (self._client.get_redis_connection(node).connection_pool, [])
            batch[1].append(i)
        raw: list[Any] = [None] * len(keys)
        taken: list[tuple[Any, Any, list[int]]] = []
        try:
            for pool, indices in batches.values():
                conn = pool.get_connection()
                taken.append((pool, conn, indices))
                conn.send_packed_command([b"".join(commands[i] for i in indices)])
            failed: BaseException | None = None
            for _, conn, indices in taken:
                for i in indices:
                    try:
                        raw[i] = conn.read_response()
                    except ResponseError as exc:  # e.g. MOVED: the rest of the batch is still read
                        failed = exc
            if failed is not None:
                raise failed
        except BaseException as exc:
            if not isinstance(exc, ResponseError):
                for _, conn, _ in taken:
                    conn.disconnect()  # replies still unread must not reach the next command
            raise
        finally:
            for pool, conn, _ in taken:
                pool.release(conn)
        return raw

    def zone_tick(self, zone: str) -> int:
        with self._errors(f"reading the tick of zone {zone}"):
            raw = self._client.get(self._zone_keys(zone)[2])
        return int(raw) if raw is not None else 0

    def _hash(self, zone: str, index: int, what: str) -> dict[str, str]:
        with self._errors(f"reading the {what} of zone {zone}"):
            raw = self._client.hgetall(self._zone_keys(zone)[index])
        return {_text(k): _text(v) for k, v in raw.items()}

    def zone_leases(self, zone: str) -> dict[str, str]:
        return self._hash(zone, 3, "leases")

    def zone_telemetry(self, zone: str) -> dict[str, str]:
        return self._hash(zone, 4, "telemetry")

    def zone_log(self, zone: str, count: int = 100, before: int | None = None) -> list[tuple[int, str]]:
        if count <= 0:
            return []
        top = "+" if before is None else f"({int(before)}-0"
        with self._errors(f"reading the lease log of zone {zone}"):
            raw = self._client.xrevrange(self._zone_keys(zone)[6], max=top, min="-", count=count)
        return [(int(_field(fields, "tick")), _text(_field(fields, "leases"))) for _, fields in reversed(raw)]

    def post(self, zone: str, messages: Sequence[str]) -> None:
        self.post_many({zone: messages})

    def post_many(self, by_zone: Mapping[str, Sequence[str]]) -> None:
        by_zone = {zone: messages for zone, messages in by_zone.items() if messages}
        if not by_zone:
            return
        names = ", ".join(list(by_zone)[:4]) + (" …" if len(by_zone) > 4 else "")
        with self._errors(f"posting to the inboxes of zones {names}"):
            pipe = self._client.pipeline(transaction=False)
            for zone, messages in by_zone.items():
                key = self._zone_keys(zone)[7]
                for text in messages:
                    pipe.xadd(key, {"m": text}, maxlen=INBOX_MAX, approximate=True)
            pipe.execute()

    def inbox(self, after: Mapping[str, str]) -> dict[str, list[tuple[str, str]]]:
        zones = list(after)
        if not zones:
            return {}
        with self._errors(
            f"reading the inboxes of zones {', '.join(zones[:4])}{' …' if len(zones) > 4 else ''}"
        ):
            pipe = self._client.pipeline(transaction=False)
            for zone in zones:
                pipe.xrange(self._zone_keys(zone)[7], min=f"({after[zone]}", max="+", count=INBOX_BATCH)
            replies = pipe.execute()
        return {
            zone: [(_text(i), _text(_field(fields, "m"))) for i, fields in raw]
            for zone, raw in zip(zones, replies, strict=True)
        }

    def announce(self, instance: str, ttl_ms: int) -> list[str]:
        key = self._prefix + "instances"
        with self._errors("announcing this instance"):
            now_ms = int(time.time() * 1000)
            pipe = self._client.pipeline(transaction=False)
            pipe.hset(key, instance, now_ms + int(ttl_ms))
            pipe.hgetall(key)
            _, alive = pipe.execute()
            gone = [k for k, until in alive.items() if int(until) < now_ms]
            if gone:
                self._client.hdel(key, *gone)
        return sorted(_text(k) for k, until in alive.items() if int(until) >= now_ms)

    def settle(self, name: str, value: str) -> str:
        key = self._prefix + name
        with self._errors(f"settling {name}"):
            self._client.set(key, value, nx=True)
            stored = self._client.get(key)
        return value if stored is None else _text(stored)

    def zones(self) -> list[str]:
        pattern = _GLOB.sub(r"\\\1", self._prefix) + "{z:*}:tick"
        start, end = len(self._prefix) + 3, -len("}:tick")
        with self._errors("listing the zones"):
            found = {_text(key)[start:end] for key in self._client.scan_iter(match=pattern, count=1000)}
        return sorted(found)

    def close(self) -> None:
        self._client.close()
