"""Pharos core: the airspace model (geometry, world, humans, fear, reward, observation, shield,
spatial entropy) and the vectorised environment, in batch-first numpy.

The names below are loaded when first used: the service imports ``airspace.world`` and friends
without paying for the training environment (a cold start is on the path of every restart)."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

_WHERE = {
    "EnvConfig": "env", "StepResult": "env", "VectorEnv": "env",
    "ACTION_NAMES": "params", "ACTIONS": "params", "DEFAULT_PARAMS": "params", "HOVER": "params",
    "NUM_ACTIONS": "params", "Params": "params",
    "GeoOrigin": "world", "World": "world", "WorldBatch": "world",
}  # fmt: skip

if TYPE_CHECKING:
    from .env import EnvConfig, StepResult, VectorEnv
    from .params import ACTION_NAMES, ACTIONS, DEFAULT_PARAMS, HOVER, NUM_ACTIONS, Params
    from .world import GeoOrigin, World, WorldBatch


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'airspace' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


__all__ = [
    "ACTIONS", "ACTION_NAMES", "DEFAULT_PARAMS", "HOVER", "NUM_ACTIONS", "EnvConfig", "GeoOrigin", "Params",
    "StepResult", "VectorEnv", "World", "WorldBatch",
]  # fmt: skip
