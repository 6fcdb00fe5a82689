"""Pharos core: the airspace model (geometry, world, humans, fear, reward, observation, shield,
spatial entropy) and the vectorised environment, in batch-first numpy."""

from .env import EnvConfig, StepResult, VectorEnv
from .params import ACTION_NAMES, ACTIONS, DEFAULT_PARAMS, HOVER, NUM_ACTIONS, Params
from .world import GeoOrigin, World, WorldBatch

__all__ = [
    "ACTIONS",
    "ACTION_NAMES",
    "DEFAULT_PARAMS",
    "HOVER",
    "NUM_ACTIONS",
    "EnvConfig",
    "GeoOrigin",
    "Params",
    "StepResult",
    "VectorEnv",
    "World",
    "WorldBatch",
]
