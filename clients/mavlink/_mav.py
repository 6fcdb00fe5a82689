"""pymavlink set up for MAVLink 2 (dialect ardupilotmega), and the geofence encoding that the bridge
writes and the simulator reads, kept in one place so the two cannot drift apart.

Geofence plan (``MAV_MISSION_TYPE_FENCE``): at most one inclusion polygon (the lease, fence mode),
then one exclusion polygon per active constraint, one ``MISSION_ITEM_INT`` per vertex with
consecutive ``seq``, ``frame = MAV_FRAME_GLOBAL_INT``, ``param1`` = the vertex count of the
polygon the item belongs to, ``x``/``y`` = lat/lon · 1e7. Since an upload replaces the whole fence
plan, every upload carries all of it.

* Inclusion: ``command = MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION``, ``param2`` = 0 (inclusion
  group). The altitude limits travel in the same items, so a fence and its limits are one
  transaction with one ``MISSION_ACK``: ``z`` (the item's altitude) is the ceiling and ``param3``
  (reserved in common.xml) the floor, metres above mean sea level, the same on every vertex.
* Exclusion: ``command = MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION``, ``param2``–``param4`` and
  ``z`` 0. A polygon fence is 2-D: an exclusion has no altitude band, it fences the whole column
  above and below its outline.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

os.environ["MAVLINK20"] = "1"  # before mavutil is imported: it picks the wire protocol at import

from pymavlink import mavutil  # noqa: E402

DIALECT = "ardupilotmega"
mavutil.set_dialect(DIALECT)
mavlink = mavutil.mavlink

#: SET_POSITION_TARGET_GLOBAL_INT carries a position only: velocity, acceleration and yaw ignored.
POSITION_ONLY = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
POSITION_BITS = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)

#: The mission protocol's recommended timeouts and retries (mavlink.io, "Timeouts and Retries").
TIMEOUT = 1.5
ITEM_TIMEOUT = 0.25
RETRIES = 5


def connect(device: str, source_system: int, source_component: int) -> mavutil.mavfile:
    """A MAVLink 2 connection (any pymavlink string: ``udpin:127.0.0.1:14550``, ``udpout:…``, ``tcp:…``)."""
    return mavutil.mavlink_connection(
        device, source_system=source_system, source_component=source_component, dialect=DIALECT
    )


def deg_e7(deg: float) -> int:
    return int(round(deg * 1e7))


@dataclass(frozen=True)
class Fence:
    """An inclusion polygon with altitude limits: ``vertices`` (V, 2) lat°, lon°; ``floor`` and
    ``ceiling`` metres above mean sea level."""

    vertices: np.ndarray
    floor: float
    ceiling: float


@dataclass(frozen=True)
class Exclusion:
    """An exclusion polygon (one constraint): ``vertices`` ``((lat°, lon°), ...)``, the whole column."""

    id: str
    vertices: tuple[tuple[float, float], ...]


def _item(target_system: int, target_component: int, seq: int, command: int, n: int, lat: float,
          lon: float, param3: float = 0.0, z: float = 0.0):  # fmt: skip
    return mavlink.MAVLink_mission_item_int_message(
        target_system=target_system,
        target_component=target_component,
        seq=seq,
        frame=mavlink.MAV_FRAME_GLOBAL_INT,
        command=command,
        current=0,
        autocontinue=0,
        param1=float(n),  # vertex count
        param2=0.0,  # inclusion group (inclusion), empty (exclusion)
        param3=float(param3),
        param4=0.0,
        x=deg_e7(lat),
        y=deg_e7(lon),
        z=float(z),
        mission_type=mavlink.MAV_MISSION_TYPE_FENCE,
    )


def plan_items(
    fence: Fence | None,
    exclusions: Sequence[Exclusion | np.ndarray | Sequence[Sequence[float]]],
    target_system: int,
    target_component: int,
) -> list:
    """The ``MISSION_ITEM_INT`` messages of a whole fence plan: the inclusion ``fence`` (if any),
    then each exclusion polygon (an ``Exclusion``, or (V, 2) lat°, lon°), see the module docstring."""
    items = []
    inclusion = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
    exclusion = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
    ts, tc = target_system, target_component
    if fence is not None:
        n = len(fence.vertices)
        for lat, lon in np.asarray(fence.vertices).tolist():
            items.append(_item(ts, tc, len(items), inclusion, n, lat, lon, fence.floor, fence.ceiling))
    for polygon in exclusions:
        vertices = polygon.vertices if isinstance(polygon, Exclusion) else polygon
        vertices = np.asarray(vertices, dtype=float).reshape(-1, 2).tolist()
        for lat, lon in vertices:
            items.append(_item(ts, tc, len(items), exclusion, len(vertices), lat, lon))
    return items


def fence_items(fence: Fence, target_system: int, target_component: int) -> list:
    """The ``MISSION_ITEM_INT`` messages that upload ``fence`` alone (see the module docstring)."""
    return plan_items(fence, (), target_system, target_component)
