"""The operator stream's frames: a full ``snapshot`` of the airspace, then one ``diff`` per tick
with the UAV rows that changed since the frame it names (docs/protocol.md and
openapi/asyncapi.yaml describe them)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .engine import UAV_COLUMNS, Engine
from .sockets import Mailbox

UAV_FIELDS = UAV_COLUMNS
ROW_AGE = UAV_FIELDS.index("telemetry_age")
HUMAN_FIELDS = ("id", "x", "y", "vx", "vy")


class OperatorStream:
    """Builds the frames; ``publish`` gives each operator socket its frame for a tick."""

    def __init__(self, engine: Engine, metrics: Callable[[], dict[str, Any]]) -> None:
        self.engine = engine
        self.metrics = metrics
        #: each UAV's row at the last publish (its key: state, kind and the row without its age)
        self._prev: dict[str, tuple] = {}
        #: the tick of the last publish: the frame the next diff applies to (its ``after``)
        self._tick: int | None = None

    def publish(self, tick: int, boxes: set[Mailbox]) -> None:
        """Tick ``tick``'s frame to every operator socket: the diff to those whose last frame is
        the last publish's and was taken for sending, a snapshot to the others (just connected,
        asking to resync, or so slow that their last frame still waits in the mailbox: a diff
        would overwrite it, and the socket would miss that frame's changes for good)."""
        if not boxes:
            self._prev.clear()
            self._tick = None
            return
        now = time.time()
        ids, m, state, kind = self._columns(now)
        key = np.nan_to_num(np.delete(m, ROW_AGE, axis=1), nan=1e300).tolist()
        cur = {u: (st, k, *row) for u, st, k, row in zip(ids, state, kind, key, strict=True)}
        diff = snapshot = None
        for box in boxes:
            if box.tick == self._tick and box.latest is None:
                if diff is None:
                    prev = self._prev
                    pick = [i for i, u in enumerate(ids) if prev.get(u) != cur[u]]
                    removed = [u for u in prev if u not in cur]
                    head = {"type": "diff", "tick": tick, "after": self._tick}
                    if self.engine.constraints_tick > (self._tick or 0):  # (changed since that frame)
                        head["constraints"] = self._constraints(now)
                    diff = self._text(head, now, ids, m, state, kind, pick, removed)
                box.put(diff)
            else:
                if snapshot is None:
                    snapshot = self._snapshot(tick, now, ids, m, state, kind)
                box.put(snapshot)
            box.tick = tick
        self._prev, self._tick = cur, tick

    def snapshot_now(self, box: Mailbox) -> None:
        """The airspace as it is now, for a socket that no publish has served yet (no tick ran
        since it opened). Diffs apply to publishes only, so the socket stays due a snapshot."""
        now = time.time()
        box.put(self._snapshot(self.engine.tick, now, *self._columns(now)))
        box.tick = -1

    def _columns(self, now: float) -> tuple[list[str], np.ndarray, list[str], list[str]]:
        """Every UAV's id, its ``UAV_FIELDS`` row (NaN where unknown), state and lease kind."""
        e = self.engine
        ids = list(e.slot_of)
        slots = np.fromiter(e.slot_of.values(), dtype=np.int64, count=len(ids))
        return ids, *e.uav_columns(slots, now)

    def _snapshot(self, tick: int, now: float, ids, m, state, kind) -> str:
        head = {"type": "snapshot", "tick": tick, "constraints": self._constraints(now)}
        fields = {"uav_fields": UAV_FIELDS, "human_fields": HUMAN_FIELDS}
        return self._text(head, now, ids, m, state, kind, range(len(ids)), [], fields)

    def _constraints(self, now: float) -> list[dict]:
        book = self.engine.constraint_book
        return [] if book is None else book.views(now)

    def _text(self, head, now, ids, m, state, kind, pick, removed, fields=None) -> str:
        """A frame's JSON: ``head``, then the UAVs ``pick`` (columnar: ``id``, ``state``, ``kind``
        lists and ``rows`` of ``UAV_FIELDS`` numbers, null where unknown: no telemetry, no lease,
        no destination), the ids ``removed`` and every pedestrian."""
        pick = list(pick)
        rows = json.dumps(m[pick].tolist(), separators=(",", ":")).replace("NaN", "null")
        humans = json.dumps(
            [
                [k, round(h[0], 2), round(h[1], 2), round(h[2], 2), round(h[3], 2)]
                for k, h in self.engine.humans.items()
            ],
            separators=(",", ":"),
        )
        head = head | {"time": round(now, 3), "removed": removed, "metrics": self.metrics()} | (fields or {})
        uavs = json.dumps(
            {
                "id": [ids[i] for i in pick],
                "state": [state[i] for i in pick],
                "kind": [kind[i] for i in pick],
            },
            separators=(",", ":"),
        )
        return (
            json.dumps(head, separators=(",", ":"))[:-1]
            + f',"uavs":{uavs[:-1]},"rows":{rows}}},"humans":{humans}}}'
        )
