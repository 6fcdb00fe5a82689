"""pymavlink set up for MAVLink 2 (dialect ardupilotmega), and the geofence encoding that the bridge
writes and the simulator reads, kept in one place so the two cannot drift apart.

Geofence plan (``MAV_MISSION_TYPE_FENCE``): one inclusion polygon, one ``MISSION_ITEM_INT`` per
vertex, ``command = MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION``, ``frame = MAV_FRAME_GLOBAL_INT``,
``param1`` = the vertex count, ``param2`` = 0 (inclusion group), ``x``/``y`` = lat/lon · 1e7. The
altitude limits travel in the same items, so a fence and its limits are one transaction with one
``MISSION_ACK``: ``z`` (the item's altitude) is the ceiling and ``param3`` (reserved in common.xml)
the floor, metres above mean sea level, the same on every vertex.
"""

from __future__ import annotations

import os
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


def fence_items(fence: Fence, target_system: int, target_component: int) -> list:
    """The ``MISSION_ITEM_INT`` messages that upload ``fence`` (see the module docstring)."""
    n = len(fence.vertices)
    return [
        mavlink.MAVLink_mission_item_int_message(
            target_system=target_system,
            target_component=target_component,
            seq=seq,
            frame=mavlink.MAV_FRAME_GLOBAL_INT,
            command=mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
            current=0,
            autocontinue=0,
            param1=float(n),  # vertex count
            param2=0.0,  # inclusion group
            param3=float(fence.floor),
            param4=0.0,
            x=deg_e7(lat),
            y=deg_e7(lon),
            z=float(fence.ceiling),
            mission_type=mavlink.MAV_MISSION_TYPE_FENCE,
        )
        for seq, (lat, lon) in enumerate(fence.vertices.tolist())
    ]
