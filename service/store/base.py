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
- the lease log: one append-only entry per tick with every lease issued in it (audit)
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Protocol

Record = dict[str, Any]


def as_record(value: Any) -> Record:
    """A loaded record as a dict, whichever form the store handed back."""
    return json.loads(value) if isinstance(value, (str, bytes)) else value


def as_text(value: Any) -> str:
    """A loaded record (e.g. a lease) as its JSON text, whichever form the store handed back."""
    if isinstance(value, bytes):
        return value.decode()
    return value if isinstance(value, str) else json.dumps(value)


class StoreError(RuntimeError):
    """The store cannot be reached or holds something this version cannot read."""


class LeaderLost(StoreError):
    """Another instance holds (or took) the right to tick this airspace."""


@dataclass
class StoredState:
    uavs: dict[str, Record] = field(default_factory=dict)
    tokens: dict[str, Record] = field(default_factory=dict)
    telemetry: dict[str, Record] = field(default_factory=dict)
    leases: dict[str, Record] = field(default_factory=dict)
    pedestrians: dict[str, Record] = field(default_factory=dict)
    tick: int = 0


class Store(Protocol):
    """Async interface of a state store. Writes of the registry and tokens are durable when the
    call returns; ``commit_tick`` makes a tick's telemetry, leases and log entry durable before
    the leases are delivered."""

    name: str
    persistent: bool
    """Whether state outlives the process (else telemetry and pedestrians are not passed)."""

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    async def load(self) -> StoredState: ...

    async def put_uav(self, uav: Record) -> None: ...

    async def delete_uav(self, uav_id: str) -> None:
        """Remove the UAV with its telemetry and lease (its tokens are removed separately)."""

    async def put_token(self, token: Record) -> None: ...

    async def delete_token(self, token_id: str) -> None: ...

    async def commit_tick(
        self,
        tick: int,
        telemetry: dict[str, Record],
        leases: dict[str, Record],
        pedestrians: dict[str, Record] | None,
    ) -> None:
        """Persist one tick: changed telemetry (id → record), every lease issued in it (replacing
        each UAV's previous one and appended to the log as one entry), and the live pedestrians
        (None = unchanged)."""

    async def lease_log(self, count: int = 100) -> list[Record]:
        """The newest ``count`` log entries, oldest first: ``{"tick", "leases": [...]}``."""

    async def acquire_leadership(self, instance: str, ttl_ms: int) -> bool:
        """Take or renew the right to tick; False if another live instance holds it."""

    async def release_leadership(self, instance: str) -> None: ...
