"""Operators' constraints (restricted volumes): checking a request, the stored record, and the book
of every constraint the service knows. What a constraint does to leases is the lease module's
(``airspace.leases.closures``); the engine applies it each tick to the active ones."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from airspace.leases.closures import Volume, volume_cells

from .engine import EngineError
from .schemas import ConstraintCreate
from .volume4d import rfc3339, unix_seconds

if TYPE_CHECKING:
    from airspace.geodesy import EnuFrame
    from airspace.world import World

    from .auth import Principal


@dataclass(frozen=True)
class Entry:
    record: dict[str, Any]
    """What the store keeps and the API shows (without ``active``, which depends on the time)."""
    volume: Volume
    start: float
    end: float
    keys: np.ndarray
    """The sorted keys of the cells it closes."""

    def closes(self, key: int, now: float) -> bool:
        if not self.start <= now < self.end:
            return False
        i = int(np.searchsorted(self.keys, key))
        return i < len(self.keys) and int(self.keys[i]) == key


class ConstraintBook:
    """Every constraint the service knows, by id (active, future, or past until it is swept)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.entries: dict[str, Entry] = {}
        #: counts changes (the engine rebuilds its closed cells when it moved on)
        self.version = 0
        #: ids being stored right now
        self.pending: set[str] = set()

    def add(self, record: dict[str, Any]) -> Entry:
        """A stored record back into the book (at restore, and after ``check`` for a new one)."""
        volume = Volume(np.asarray(record["enu"]["outline"], dtype=np.float64), tuple(record["enu"]["z"]))
        start = _seconds(record["start"], -math.inf)
        end = _seconds(record["end"], math.inf)
        keys = np.unique(self.world.key(volume_cells(self.world, volume)))
        entry = Entry(record, volume, start, end, keys)
        self.entries[record["id"]] = entry
        self.version += 1
        return entry

    def remove(self, constraint_id: str) -> Entry | None:
        self.version += 1
        return self.entries.pop(constraint_id, None)

    def closing(self, key: int, now: float) -> Entry | None:
        """An active constraint that closes cell ``key`` (None: it is open)."""
        return next((e for e in self.entries.values() if e.closes(key, now)), None)

    def active(self, now: float) -> dict[str, Volume]:
        return {c: e.volume for c, e in self.entries.items() if e.start <= now < e.end}

    def view(self, entry: Entry, now: float) -> dict[str, Any]:
        return {**entry.record, "active": entry.start <= now < entry.end}

    def views(self, now: float) -> list[dict[str, Any]]:
        """Every constraint not yet over, by id."""
        return [self.view(e, now) for _, e in sorted(self.entries.items()) if e.end > now]


def _seconds(text: str | None, default: float) -> float:
    return default if text is None else unix_seconds(text)


def check(
    request: ConstraintCreate, world: World, frame: EnuFrame | None, who: Principal, now: float
) -> dict[str, Any]:
    """The record of a new constraint, or ``EngineError`` (422) naming the field at fault."""
    v = request.volume
    if v.box is not None:
        mn, mx = np.asarray(v.box.min, dtype=np.float64), np.asarray(v.box.max, dtype=np.float64)
        flat = [a for a, lo, hi in zip("xyz", mn, mx, strict=True) if hi <= lo]
        if flat:
            raise EngineError(
                422, "volume.box", f"max must exceed min on every axis (not on {', '.join(flat)})"
            )
        if np.any(mx <= world.p_min) or np.any(mn >= world.p_max):
            raise EngineError(
                422, "volume.box", f"lies outside the world {world.p_min.tolist()}–{world.p_max.tolist()}"
            )
        enu = Volume.box(mn, mx)
        geo = None if frame is None else _box_geo(frame, mn, mx)
    else:
        if frame is None:
            raise EngineError(422, "volume.polygon", "this map has no geodetic origin: give an ENU box")
        lower, upper = v.altitude
        if upper <= lower:
            raise EngineError(422, "volume.altitude", "upper must exceed lower")
        ring = [tuple(p) for p in v.polygon]
        if ring[0] == ring[-1]:
            ring = ring[:-1]  # (a closed ring's repeated first vertex)
        for i, (lat, lon) in enumerate(ring):
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                raise EngineError(422, f"volume.polygon.{i}", f"[{lat}, {lon}] is not a WGS84 [lat, lon]")
        try:
            low = frame.to_enu([[lat, lon, lower] for lat, lon in ring])
            high = frame.to_enu([[lat, lon, upper] for lat, lon in ring])
        except ValueError as e:
            raise EngineError(422, "volume.polygon", str(e)) from None
        outline = low[:, :2]
        crossing = _self_crossing(outline)
        if crossing is not None:
            raise EngineError(
                422, "volume.polygon", f"crosses itself (edges {crossing[0]} and {crossing[1]})"
            )
        if len(outline) < 3 or abs(_area(outline)) < 1e-6:
            raise EngineError(
                422, "volume.polygon", "has no area (fewer than 3 distinct vertices, or all in a line)"
            )
        z0, z1 = float(low[:, 2].min()), float(high[:, 2].max())
        if z1 <= world.p_min[2] or z0 >= world.p_max[2]:
            raise EngineError(
                422, "volume.altitude", f"[{lower}, {upper}] m lies outside the world's altitudes "
                f"(ENU z {world.p_min[2]:g}–{world.p_max[2]:g} m)",
            )  # fmt: skip
        if _area(outline) < 0:
            outline, ring = outline[::-1], ring[::-1]
        enu = Volume(outline, (z0, z1))
        geo = {"outline": [list(p) for p in ring], "altitude": [lower, upper]}
    start = None if request.start is None else request.start.timestamp()
    end = None if request.end is None else request.end.timestamp()
    if start is not None and end is not None and end <= start:
        raise EngineError(422, "end", "is not after start")
    if end is not None and end <= now:
        raise EngineError(422, "end", "has passed already")
    cells = volume_cells(world, enu)
    keys = world.key(cells)
    free = int(np.count_nonzero(~world.blocked[keys])) if len(keys) else 0
    if free == 0:
        raise EngineError(422, "volume", "closes no free cell (it lies in buildings or outside the world)")
    if free >= len(world.free_keys):
        raise EngineError(422, "volume", "closes the whole world: no UAV could fly anywhere")
    return {
        "id": request.id,
        "volume": v.model_dump(exclude_none=True),
        "enu": {"outline": enu.outline.tolist(), "z": list(enu.z)},
        "geo": geo,
        "cells": free,
        "start": None if start is None else rfc3339(start),
        "end": None if end is None else rfc3339(end),
        "reason": request.reason,
        "created_by": who.token_id,
        "created_at": rfc3339(now),
    }


def _box_geo(frame: EnuFrame, mn: np.ndarray, mx: np.ndarray) -> dict[str, Any]:
    corners = Volume.box(mn, mx).outline
    low = frame.to_geodetic([[x, y, mn[2]] for x, y in corners])
    high = frame.to_geodetic([[x, y, mx[2]] for x, y in corners])
    return {
        "outline": [[float(lat), float(lon)] for lat, lon, _ in low],
        "altitude": [float(low[:, 2].min()), float(high[:, 2].max())],
    }


def _area(p: np.ndarray) -> float:
    """Signed area (counter-clockwise positive)."""
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _self_crossing(p: np.ndarray) -> tuple[int, int] | None:
    """Two edges of the ring that meet, other than neighbours at their shared vertex."""
    n = len(p)
    edges = [(p[i], p[(i + 1) % n]) for i in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue
            if _segments_meet(*edges[i], *edges[j]):
                return i, j
    return None


def _segments_meet(a, b, c, d) -> bool:
    def orient(p, q, r) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    def on(p, q, r) -> bool:  # r on segment p–q, given collinear
        return min(p[0], q[0]) <= r[0] <= max(p[0], q[0]) and min(p[1], q[1]) <= r[1] <= max(p[1], q[1])

    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    if (o1 > 0) != (o2 > 0) and (o3 > 0) != (o4 > 0) and o1 and o2 and o3 and o4:
        return True
    return any(
        o == 0 and on(*s) for o, s in ((o1, (a, b, c)), (o2, (a, b, d)), (o3, (c, d, a)), (o4, (c, d, b)))
    )


def audit_entry(who: Principal, action: str, target: str, now: float, **detail: Any) -> dict[str, Any]:
    return {"at": rfc3339(now), "by": who.token_id, "action": action, "target": target, "detail": detail}
