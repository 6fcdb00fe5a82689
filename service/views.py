"""The operators' big reads (``GET /v1/uavs``, ``/v1/airspace``, ``/v1/metrics/history``) as
JSON text built off the event loop.

At 1,000 UAVs building and validating those responses on the loop took 40–60 ms each, and the
tick waited behind them. Here the loop only takes a snapshot (copies of the engine's arrays and
references to its immutable lease texts: well under a millisecond), and a thread writes the text.
A thread holds the GIL for at most the interpreter's switch interval (5 ms) while the loop wants
it, so a tick waits that long at most (each piece encoded in one C call is kept small for
that: a UAV's row, a column of the history). The text matches the documented models (``UavView``,
``Airspace``, ``MetricsHistory``; the schemathesis conformance test checks it)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .engine import COMMAND_LABELS, STATE_LABELS, Engine

_LEASE_HEAD = '{"type":"lease",'
_dumps = json.JSONEncoder(separators=(",", ":")).encode


@dataclass(frozen=True)
class UavSnapshot:
    now: float
    ids: list[str]
    state: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    dest: np.ndarray
    has_dest: np.ndarray
    tel_rx: np.ndarray
    violations: np.ndarray
    leases: list[str | None]
    priority: np.ndarray
    emergency: np.ndarray
    command: np.ndarray

    @classmethod
    def of(cls, e: Engine, now: float) -> UavSnapshot:
        """On the event loop: what the views need, copied (fancy indexing copies)."""
        ids = list(e.slot_of)
        slots = np.fromiter(e.slot_of.values(), dtype=np.int64, count=len(ids))
        texts = e.lease_texts
        return cls(now, ids, e.state[slots], e.pos[slots], e.vel[slots], e.dest[slots], e.has_dest[slots],
                   e.tel_rx[slots], e.violations[slots], [texts[s] for s in slots.tolist()],
                   e.priority[slots], e.emergency[slots], e.command[slots])  # fmt: skip


def _lease(text: str | None) -> str:
    """A lease message as the ``Lease`` model (its ``type`` dropped) in JSON."""
    if text is None:
        return "null"
    if text.startswith(_LEASE_HEAD):
        return "{" + text[len(_LEASE_HEAD) :]
    d = json.loads(text)  # (a text restored from a store that re-encoded it)
    d.pop("type", None)
    return _dumps(d)


def uavs_json(s: UavSnapshot) -> str:
    """``list[UavView]`` as JSON text (in a thread)."""
    parts = []
    pos, vel, dest, rx = s.pos.tolist(), s.vel.tolist(), s.dest.tolist(), s.tel_rx.tolist()
    for i, uav_id in enumerate(s.ids):
        told = not math.isnan(rx[i])
        view = {
            "id": uav_id,
            "state": STATE_LABELS[int(s.state[i])],
            "position": pos[i] if told else None,
            "velocity": vel[i] if told else None,
            "destination": dest[i] if s.has_dest[i] else None,
            "telemetry_age": round(s.now - rx[i], 3) if told else None,
            "violations": int(s.violations[i]),
            "priority": int(s.priority[i]),
            "emergency": bool(s.emergency[i]),
            "command": COMMAND_LABELS[int(s.command[i])],
        }
        parts.append(_dumps(view)[:-1] + ',"lease":' + _lease(s.leases[i]) + "}")
    return "[" + ",".join(parts) + "]"


def airspace_json(head: dict[str, Any], uavs: UavSnapshot, humans: list[tuple], metrics: dict) -> str:
    """``Airspace`` as JSON text (in a thread): ``head`` holds tick, time, bounds and cell."""
    rows = [
        {"id": k, "position": [h[0], h[1]], "velocity": [h[2], h[3]], "expires_at": h[4]} for k, h in humans
    ]
    return (
        _dumps(head)[:-1]
        + ',"uavs":' + uavs_json(uavs)
        + ',"humans":' + _dumps(rows)
        + ',"metrics":' + _dumps(metrics) + "}"
    )  # fmt: skip


def history_json(fields: tuple[str, ...], rows: list[tuple]) -> str:
    """``MetricsHistory`` (one list per field) as JSON text (in a thread). One column at a time:
    one encode of all 10 minutes is a single C call that holds the GIL (43 ms at 6,000 rows)."""
    cols = list(zip(*rows, strict=True)) or [()] * len(fields)
    return "{" + ",".join(f"{_dumps(f)}:{_dumps(list(c))}" for f, c in zip(fields, cols, strict=True)) + "}"
