"""The embedded default: everything in this process (lost on exit, nothing else to run)."""

from __future__ import annotations

import copy
from collections import deque

from .base import Record, StoredState


class MemoryStore:
    name = "memory"
    #: nothing outlives the process, so the service need not hand it telemetry or pedestrians
    persistent = False

    def __init__(self, lease_log_max: int = 100_000, lease_log_leases: int = 300_000) -> None:
        self._state = StoredState()
        self._log: deque[Record] = deque(maxlen=lease_log_max)
        self._log_leases = 0
        self._log_cap = lease_log_leases  # ~75 MB of lease text, whatever the fleet size

    async def open(self) -> None:
        return None

    async def close(self) -> None:
        return None

    async def load(self) -> StoredState:
        return copy.deepcopy(self._state)

    async def put_uav(self, uav: Record) -> None:
        self._state.uavs[uav["id"]] = copy.deepcopy(uav)

    async def delete_uav(self, uav_id: str) -> None:
        self._state.uavs.pop(uav_id, None)
        self._state.telemetry.pop(uav_id, None)
        self._state.leases.pop(uav_id, None)

    async def put_token(self, token: Record) -> None:
        self._state.tokens[token["id"]] = dict(token)

    async def delete_token(self, token_id: str) -> None:
        self._state.tokens.pop(token_id, None)

    async def commit_tick(
        self,
        tick: int,
        telemetry: dict[str, Record],
        leases: dict[str, Record],
        pedestrians: dict[str, Record] | None,
    ) -> None:
        # records are built fresh each tick by the engine and never mutated afterwards
        self._state.telemetry.update(telemetry)
        self._state.leases.update(leases)
        if pedestrians is not None:
            self._state.pedestrians = pedestrians
        self._state.tick = tick
        if len(self._log) == self._log.maxlen:
            self._log_leases -= len(self._log[0]["leases"])
        self._log.append({"tick": tick, "leases": list(leases.values())})
        self._log_leases += len(leases)
        while self._log_leases > self._log_cap and len(self._log) > 1:
            self._log_leases -= len(self._log.popleft()["leases"])

    async def lease_log(self, count: int = 100) -> list[Record]:
        return list(self._log)[-count:] if count > 0 else []

    async def acquire_leadership(self, instance: str, ttl_ms: int) -> bool:
        return True  # one process, one ticker

    async def release_leadership(self, instance: str) -> None:
        return None
