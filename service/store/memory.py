"""The embedded default: everything in this process (lost on exit, nothing else to run)."""

from __future__ import annotations

import bisect
import copy
import json
from collections import deque

from .base import AUDIT_MAX, LOG_PAGE_BYTES, Commit, Fence, LogPage, Record, StoredState, as_record


class MemoryStore:
    name = "memory"
    #: nothing outlives the process, so the service need not hand it telemetry or pedestrians
    persistent = False

    def __init__(self, lease_log_max: int = 100_000, lease_log_bytes: int = 75 << 20) -> None:
        self._state = StoredState()
        #: (tick, JSON text of the tick's leases list)
        self._log: deque[tuple[int, str]] = deque(maxlen=lease_log_max)
        self._log_bytes = 0
        self._log_cap = lease_log_bytes  # whatever the fleet size
        self._audit: deque[Record] = deque(maxlen=AUDIT_MAX)

    async def open(self) -> None:
        return None

    async def close(self) -> None:
        return None

    async def load(self) -> StoredState:
        state = copy.deepcopy(self._state)
        state.telemetry = {k: as_record(v) for k, v in state.telemetry.items()}
        state.leases = {k: as_record(v) for k, v in state.leases.items()}
        return state

    async def put_uav(self, uav: Record) -> None:
        await self.put_uavs([uav])

    async def put_uavs(self, uavs: list[Record]) -> None:
        self._state.uavs.update((u["id"], copy.deepcopy(u)) for u in uavs)

    async def delete_uav(self, uav_id: str) -> None:
        self._state.uavs.pop(uav_id, None)
        self._state.telemetry.pop(uav_id, None)
        self._state.leases.pop(uav_id, None)

    async def put_token(self, token: Record) -> None:
        self._state.tokens[token["id"]] = dict(token)

    async def delete_token(self, token_id: str) -> None:
        self._state.tokens.pop(token_id, None)

    async def put_constraint(self, constraint: Record, audit: Record) -> None:
        self._state.constraints[constraint["id"]] = copy.deepcopy(constraint)
        self._audit.append(copy.deepcopy(audit))

    async def delete_constraint(self, constraint_id: str, audit: Record) -> None:
        self._state.constraints.pop(constraint_id, None)
        self._audit.append(copy.deepcopy(audit))

    async def append_audit(self, entry: Record) -> None:
        self._audit.append(copy.deepcopy(entry))

    async def audit(self, count: int = 100) -> list[Record]:
        return [copy.deepcopy(e) for e in list(self._audit)[::-1][:count]]

    def write(self, commit: Commit, fence: Fence | None) -> None:
        # (one process, one ticker: no fence to check; called on the event loop's thread)
        # texts are built fresh each tick by the engine and never mutated afterwards
        state = self._state
        state.telemetry.update(commit.telemetry)
        state.leases.update(commit.leases)
        if commit.pedestrians is not None:
            state.pedestrians = as_record(commit.pedestrians)
        if commit.registry is not None:
            uavs, tokens = commit.registry
            state.uavs.update((k, as_record(v)) for k, v in uavs.items())
            state.tokens.update((k, as_record(v)) for k, v in tokens.items())
            state.constraints.update((k, as_record(v)) for k, v in commit.constraints.items())
        state.tick = max(state.tick, commit.tick)
        for tick, text in commit.log:
            if len(self._log) == self._log.maxlen:
                self._log_bytes -= len(self._log[0][1])
            self._log.append((tick, text))
            self._log_bytes += len(text)
            while self._log_bytes > self._log_cap and len(self._log) > 1:
                self._log_bytes -= len(self._log.popleft()[1])

    def lease_log_page(
        self, count: int, before: str | None = None, max_bytes: int = LOG_PAGE_BYTES
    ) -> LogPage:
        """(Call it on the event loop's thread: the tick appends to the same deque.)"""
        end = len(self._log)
        if before is not None:  # the cursor "<tick>-0": the oldest entry of the page before
            end = bisect.bisect_left(self._log, int(before.partition("-")[0]), key=lambda entry: entry[0])
        taken, size, start = 0, 0, end
        while start > 0 and taken < count and (taken == 0 or size < max_bytes):
            start -= 1
            taken += 1
            size += len(self._log[start][1])
        entries = [self._log[i] for i in range(start, end)]
        return LogPage(entries, f"{entries[0][0]}-0" if entries and start > 0 else None)

    async def lease_log(self, count: int = 100) -> list[Record]:
        tail = list(self._log)[-count:] if count > 0 else []
        return [{"tick": tick, "leases": json.loads(text)} for tick, text in tail]

    async def acquire_leadership(self, instance: str, ttl_ms: int) -> int:
        return 1  # one process, one ticker

    async def release_leadership(self, instance: str) -> None:
        return None
