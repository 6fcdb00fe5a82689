"""The ONNX policy loader and the model-card contract: what a card must say (format, observation
spec, action order, K) for this code to run its model, checked on load; onnxruntime only, no torch.

>>> policy = load_policy("models/pharos-mappo.onnx")
>>> probabilities = policy(obs, action_mask)  # (B, D) float32, (B, 7) bool → (B, 7) float32
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from airspace.observation import SPECS
from airspace.params import ACTION_NAMES, NUM_ACTIONS

CARD_FORMAT = "pharos.model/1"
INPUTS = ("obs", "action_mask")
OUTPUT = "probabilities"


class ModelCardError(ValueError):
    """The model card does not match what this code implements (spec, action order, format)."""


def card_path(model: str | os.PathLike[str]) -> Path:
    """``models/NAME.onnx`` → ``models/NAME.card.json``."""
    return Path(model).with_suffix(".card.json")


def check_card(card: dict[str, Any]) -> None:
    """Refuse a card whose format, observation spec or action order this code does not implement."""
    if card.get("format") != CARD_FORMAT:
        raise ModelCardError(f"model card format {card.get('format')!r}, expected {CARD_FORMAT!r}")
    ob = card.get("observation", {})
    spec = SPECS.get(ob.get("name"))
    if spec is None:
        raise ModelCardError(
            f"observation spec {ob.get('name')!r} is not implemented; known: {', '.join(SPECS)}"
        )
    if (ob.get("version"), ob.get("size")) != (spec.version, spec.size):
        raise ModelCardError(
            f"observation spec {spec.name}: card has version {ob.get('version')} size {ob.get('size')}, "
            f"this code implements version {spec.version} size {spec.size}"
        )
    if tuple(card.get("actions", ())) != ACTION_NAMES:
        raise ModelCardError(f"action order {card.get('actions')} differs from {list(ACTION_NAMES)}")
    if not isinstance(card.get("fleet_size"), int) or card["fleet_size"] < 1:
        raise ModelCardError(f"fleet_size (K) must be a positive integer, got {card.get('fleet_size')!r}")


@dataclass
class Policy:
    """An exported actor: ``policy(obs, mask)`` → action probabilities in ``ACTION_NAMES`` order."""

    card: dict[str, Any]
    session: Any
    """The onnxruntime InferenceSession."""

    @property
    def spec(self) -> str:
        return self.card["observation"]["name"]

    @property
    def fleet_size(self) -> int:
        """K: build observations with this fleet size (id = slot mod K, κ = K − 1)."""
        return self.card["fleet_size"]

    def __call__(self, obs: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
        """obs (B, D) or (E, N, D) float32, action_mask (B, 7) or (E, N, 7) → probabilities (…, 7)."""
        obs = np.asarray(obs, dtype=np.float32)
        lead = obs.shape[:-1]
        size = self.card["observation"]["size"]
        if obs.shape[-1] != size or np.shape(action_mask) != (*lead, NUM_ACTIONS):
            raise ValueError(
                f"expected obs (..., {size}) and action_mask (..., {NUM_ACTIONS}) with the same lead "
                f"shape, got {obs.shape} and {np.shape(action_mask)}"
            )
        feed = {
            INPUTS[0]: obs.reshape(-1, size),
            INPUTS[1]: np.asarray(action_mask, dtype=bool).reshape(-1, NUM_ACTIONS),
        }
        return self.session.run([OUTPUT], feed)[0].reshape(*lead, NUM_ACTIONS)


def load_policy(model: str | os.PathLike[str], threads: int = 1) -> Policy:
    """Load ``NAME.onnx`` and its card ``NAME.card.json``; raises ModelCardError on a mismatch."""
    import onnxruntime as ort

    path = card_path(model)
    if not path.exists():
        raise FileNotFoundError(f"no model card {path} next to {model}")
    card = json.loads(path.read_text())
    check_card(card)
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
    names = tuple(i.name for i in session.get_inputs())
    if names != INPUTS or [o.name for o in session.get_outputs()] != [OUTPUT]:
        raise ModelCardError(f"the ONNX graph has inputs {names}, expected {INPUTS} → {OUTPUT}")
    return Policy(card, session)
