"""State stores: the in-process default and Redis (shared, persistent)."""

from __future__ import annotations

from .base import (
    Commit,
    Fence,
    LeaderLost,
    LogPage,
    Store,
    StoredState,
    StoreError,
    StoreWiped,
    as_record,
    as_text,
)
from .memory import MemoryStore


def open_store(
    redis_url: str | None, prefix: str = "pharos:", lease_log_max: int = 100_000, commit_timeout: float = 1.0
) -> Store:
    """The store the settings ask for (not yet connected: call ``await store.open()``)."""
    if redis_url:
        from .redis import RedisStore

        return RedisStore(redis_url, prefix, lease_log_max=lease_log_max, commit_timeout=commit_timeout)
    return MemoryStore(lease_log_max=lease_log_max)


__all__ = [
    "Commit",
    "Fence",
    "LogPage",
    "StoreWiped",
    "LeaderLost",
    "MemoryStore",
    "Store",
    "StoreError",
    "StoredState",
    "as_record",
    "as_text",
    "open_store",
]
