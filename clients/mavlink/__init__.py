"""MAVLink 2 for Pharos: a vehicle simulator (``SimVehicle``) and the bridge that makes MAVLink
vehicles UAVs of a Pharos server (``Bridge``). Command line: ``pharos sim-vehicle``, ``pharos bridge``.

    sim = SimVehicle("udpout:127.0.0.1:14550", sysid=1, lat=60.1706, lon=24.9476, alt=56.5)
    bridge = Bridge(BridgeConfig("udpin:127.0.0.1:14550", "http://127.0.0.1:8000", admin_token))

The names load on first use, so that ``pharos --help`` does not import pymavlink and the SDK.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

_HOMES = {
    "Bridge": "bridge",
    "BridgeConfig": "bridge",
    "BridgeError": "bridge",
    "lease_fence": "bridge",
    "constraint_exclusion": "bridge",
    "Exclusion": "_mav",
    "Fence": "_mav",
    "SimVehicle": "sim_vehicle",
}
__all__ = [
    "Bridge",
    "BridgeConfig",
    "BridgeError",
    "Exclusion",
    "Fence",
    "SimVehicle",
    "constraint_exclusion",
    "lease_fence",
]

if TYPE_CHECKING:
    from ._mav import Exclusion, Fence
    from .bridge import Bridge, BridgeConfig, BridgeError, constraint_exclusion, lease_fence
    from .sim_vehicle import SimVehicle


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_HOMES[name]}", __name__), name)
