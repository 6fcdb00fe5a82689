"""The operator stream's frames: a full ``snapshot`` of the airspace, then one ``diff`` per tick
with the UAV rows that changed (docs/protocol.md and openapi/asyncapi.yaml describe them)."""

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
        #: each UAV's row in the last diff (its key: state, kind and the row without its age)
        self._prev: dict[str, tuple] = {}

    def publish(self, tick: int, boxes: set[Mailbox]) -> None:
        """Tick ``tick``'s frame to every operator socket: the diff to those that were given the
        tick before and have sent it, a snapshot to the others (just connected, or so slow that
        the frame before still waits in the mailbox: a diff would overwrite it, and the socket
        would miss a tick's changes for good)."""
        if not boxes:
            self._prev.clear()
            return
        diff = self.frame(diff=True)
        snapshot = None
        for box in boxes:
            if box.tick == tick - 1 and box.latest is None:
                box.put(diff)
            else:
                if snapshot is None:
                    snapshot = self.frame(diff=False)
                box.put(snapshot)
            box.tick = tick

    def frame(self, diff: bool) -> str:
        """This tick's message: a full ``snapshot``, or a ``diff`` with the UAVs whose row changed
        since the previous diff (telemetry age alone does not count) and the ids removed since.
        Only ``publish`` builds diffs.

        ``uavs`` is columnar: ``id``, ``state``, ``kind`` lists and ``rows`` of ``UAV_FIELDS``
        numbers (null where unknown: no telemetry, no lease, no destination)."""
        e = self.engine
        now = time.time()
        ids = list(e.slot_of)
        slots = np.fromiter(e.slot_of.values(), dtype=np.int64, count=len(ids))
        m, state, kind = self.engine.uav_columns(slots, now)
        if diff:
            key = np.nan_to_num(np.delete(m, ROW_AGE, axis=1), nan=1e300).tolist()
            cur = {u: (st, k, *row) for u, st, k, row in zip(ids, state, kind, key, strict=True)}
            prev = self._prev
            pick = [i for i, u in enumerate(ids) if prev.get(u) != cur[u]]
            removed = [u for u in prev if u not in cur]
            self._prev = cur
        else:
            pick, removed = list(range(len(ids))), []
        rows = json.dumps(m[pick].tolist(), separators=(",", ":")).replace("NaN", "null")
        humans = json.dumps(
            [
                [k, round(h[0], 2), round(h[1], 2), round(h[2], 2), round(h[3], 2)]
                for k, h in e.humans.items()
            ],
            separators=(",", ":"),
        )
        head: dict[str, Any] = {
            "type": "diff" if diff else "snapshot",
            "tick": e.tick,
            "time": round(now, 3),
            "removed": removed,
            "metrics": self.metrics(),
        }
        if not diff:
            head["uav_fields"] = UAV_FIELDS
            head["human_fields"] = HUMAN_FIELDS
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
