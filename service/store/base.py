"""What the service keeps, and the interface every store implements.

Records are JSON-ready dicts, or ``str`` holding their JSON already encoded (the engine builds
each tick's leases and telemetry as JSON once, for the sockets and the store alike); ``load``
gives back what was stored (a store may hand back either form: callers accept both).
The engine holds the hot state in arrays; a store is where it survives a restart:

- ``uavs``: registry, id → ``{"id", "registered_at", "destination", "mission_tick", ...}``
- ``tokens``: token id → ``{"id", "hash", "scope", "uav_id", "created_at", "name"}`` (never the token)
- ``telemetry``: id → latest accepted telemetry ``{"position", "velocity", "t", "received_at"}``
- ``leases``: id → latest lease (the service's ``Lease`` model dumped)
- ``pedestrians``: feed-scoped key → ``{"position", "velocity", "expires_at"}``
- ``constraints``: id → an operator's restricted volume (``service/constraints.py``)
- the lease log: one append-only entry per tick with every lease issued in it (audit)
- the audit log: who did what (constraints made or deleted, commands, priorities, emergencies),
  the newest ``AUDIT_MAX`` kept
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Protocol

Record = dict[str, Any]


def as_record(value: Any) -> Record:
    """A loaded record as a dict, whichever form the store handed back."""
    return json.loads(value) if isinstance(value, (str, bytes)) else value


_encoder = json.JSONEncoder(separators=(",", ":"))


def to_json(value: Any) -> str:
    """A record as compact JSON; a ``str`` is taken as JSON the engine already encoded."""
    return value if isinstance(value, str) else _encoder.encode(value)


def as_text(value: Any) -> str:
    """A loaded record (e.g. a lease) as its JSON text, whichever form the store handed back."""
    if isinstance(value, bytes):
        return value.decode()
    return value if isinstance(value, str) else json.dumps(value)


class StoreError(RuntimeError):
    """The store cannot be reached or holds something this version cannot read."""


class LeaderLost(StoreError):
    """Another instance holds (or took) the right to tick this airspace."""


class StoreWiped(StoreError):
    """The store came back empty (e.g. a Redis restarted without persistence): the writer must
    write everything again (``Commit.registry``), not only the tick's changes."""


@dataclass(frozen=True)
class Fence:
    """Who may write: ``instance`` holding the leader key under ``epoch`` (the fencing token its
    acquisition got; each new holder gets a higher one). A commit under a stale epoch is refused
    atomically in the store, so an instance that was paused past its TTL cannot overwrite what
    its successor wrote. Each commit also renews the key for ``ttl_ms``."""

    instance: str
    epoch: int
    ttl_ms: int


@dataclass
class Commit:
    """One or more ticks' writes, merged (the writer sends whatever queued up as one
    transaction): the newest telemetry and lease per UAV, the pedestrians (None = unchanged),
    the newest tick, and one lease-log entry per tick, in order, as JSON text of its leases list.
    ``registry`` (UAVs and tokens, id → JSON) is set only when rewriting a wiped store."""

    tick: int = 0
    telemetry: dict[str, str] = field(default_factory=dict)
    leases: dict[str, str] = field(default_factory=dict)
    pedestrians: str | None = None
    log: list[tuple[int, str]] = field(default_factory=list)
    registry: tuple[dict[str, str], dict[str, str]] | None = None
    constraints: dict[str, str] = field(default_factory=dict)
    """With ``registry``: every constraint (id → JSON), rewritten with it."""

    @classmethod
    def of_tick(
        cls,
        tick: int,
        telemetry: dict[str, Record | str],
        leases: dict[str, Record | str],
        pedestrians: dict[str, Record] | None,
    ) -> Commit:
        """One tick's commit from records (or their JSON text)."""
        texts = {k: to_json(v) for k, v in leases.items()}
        return cls(
            tick=tick,
            telemetry={k: to_json(v) for k, v in telemetry.items()},
            leases=texts,
            pedestrians=None if pedestrians is None else to_json(pedestrians),
            log=[(tick, "[" + ",".join(texts.values()) + "]")],
        )

    def merge(self, later: Commit) -> None:
        """Fold a later commit into this one (later values win; log entries append)."""
        self.tick = max(self.tick, later.tick)
        self.telemetry.update(later.telemetry)
        self.leases.update(later.leases)
        if later.pedestrians is not None:
            self.pedestrians = later.pedestrians
        self.log.extend(later.log)
        if later.registry is not None:
            self.registry = later.registry
            self.constraints = later.constraints


#: entries of the audit log a store keeps (the oldest go)
AUDIT_MAX = 10_000

#: lease text a page of the log holds at most (past its first entry): ~16,000 leases
LOG_PAGE_BYTES = 4 << 20


@dataclass(frozen=True)
class LogPage:
    """A page of the lease log, newest last: ``entries`` (tick, JSON text of its leases list) and
    the cursor of the next (older) page, None when this one reaches the oldest entry."""

    entries: list[tuple[int, str]]
    next_before: str | None


@dataclass
class StoredState:
    uavs: dict[str, Record] = field(default_factory=dict)
    tokens: dict[str, Record] = field(default_factory=dict)
    telemetry: dict[str, Record] = field(default_factory=dict)
    leases: dict[str, Record] = field(default_factory=dict)
    pedestrians: dict[str, Record] = field(default_factory=dict)
    constraints: dict[str, Record] = field(default_factory=dict)
    tick: int = 0


class Store(Protocol):
    """Interface of a state store. Writes of the registry and tokens are durable when the call
    returns; ``write`` makes ticks' telemetry, leases and log entries durable (the service's
    ``Committer`` calls it)."""

    name: str
    persistent: bool
    """Whether state outlives the process (else telemetry and pedestrians are not passed)."""

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    async def load(self) -> StoredState: ...

    async def put_uav(self, uav: Record) -> None: ...

    async def put_uavs(self, uavs: list[Record]) -> None:
        """Several UAVs' records in one write."""

    async def delete_uav(self, uav_id: str) -> None:
        """Remove the UAV with its telemetry and lease (its tokens are removed separately)."""

    async def put_token(self, token: Record) -> None: ...

    async def delete_token(self, token_id: str) -> None: ...

    async def put_constraint(self, constraint: Record, audit: Record) -> None:
        """Store a constraint and its audit entry together."""

    async def delete_constraint(self, constraint_id: str, audit: Record) -> None:
        """Remove a constraint and append its audit entry, together."""

    async def append_audit(self, entry: Record) -> None: ...

    async def audit(self, count: int = 100) -> list[Record]:
        """The newest ``count`` audit entries, newest first."""

    def write(self, commit: Commit, fence: Fence | None) -> None:
        """Make ``commit`` durable, atomically, if ``fence`` still holds the lead (None: no
        check). Blocking (the Redis store's runs in the service's writer thread); raises
        ``LeaderLost`` if fenced off, ``StoreWiped`` if the store lost everything, else
        ``StoreError``."""

    def lease_log_page(
        self, count: int, before: str | None = None, max_bytes: int = LOG_PAGE_BYTES
    ) -> LogPage:
        """Up to ``count`` log entries older than the cursor ``before`` (``<n>-<n>``, as a page's
        ``next_before`` gives it; None: the newest), and at
        most about ``max_bytes`` of lease text (always at least one entry). Safe to call from a
        thread other than the event loop's."""

    async def lease_log(self, count: int = 100) -> list[Record]:
        """The newest ``count`` log entries, oldest first: ``{"tick", "leases": [...]}``."""

    async def acquire_leadership(self, instance: str, ttl_ms: int) -> int:
        """Take or renew the right to tick: the fencing epoch it holds it under, or 0 if another
        live instance holds it."""

    async def release_leadership(self, instance: str) -> None: ...
