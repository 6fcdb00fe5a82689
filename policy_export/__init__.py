"""Offline training of the Pharos policy (torch MAPPO, HAPPO, HATRPO on the vectorised core
environment) and its ONNX export with a model card (the card's contract and the torch-free loader
are the core's ``airspace.policy``).

Importing this package imports neither torch nor onnxruntime; the modules that need them do.
"""

from importlib import import_module
from types import ModuleType

ALGORITHMS = ("mappo", "happo", "hatrpo")


def algorithm(name: str) -> ModuleType:
    """The module of a training algorithm: its ``Args``, ``train(args, out, ...)`` and
    ``policy(checkpoint, trained=True)`` (the actor as forward(obs, mask) → probabilities)."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(ALGORITHMS)}")
    return import_module(f"{__name__}.{name}")
