"""Model constants (the paper's Table 1) and the action set, shared by every user of the core."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Action index -> unit move in cells. Index order is the wire format (ONNX output, trajectory files).
ACTIONS: np.ndarray = np.array(
    [[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.int64
)
ACTIONS.setflags(write=False)
ACTION_NAMES: tuple[str, ...] = ("hover", "+x", "-x", "+y", "-y", "+z", "-z")
HOVER = 0
NUM_ACTIONS = 7


@dataclass(frozen=True)
class Params:
    """Model parameters; defaults are the paper's Table 1 (see SPEC.md)."""

    dt: float = 0.1
    """Decision step Δt in seconds (10 Hz)."""
    delta: float = 0.02
    """Arrival threshold δ in metres."""
    mu: float = 0.5
    """Edge μ of the UAV's volume cube in metres."""
    human_height: float = 1.7
    """Height h̄ of a human's centre of gravity in metres."""
    fear_radius: float = 5.0
    """Radius r̄ within which a UAV causes fear, metres."""
    epsilon: float = 0.3
    """ε of the neighbour velocity feature σ."""
    lookahead: int = 2
    """Λ: how many cells the σ feature looks along each direction."""
    beta_s: float = 100.0
    """Weight β^s of the collision penalty."""
    beta_f: float = 2.5
    """Weight β^f of the fear penalty."""
    alpha_l: float = 3.0
    """Weight α^l of the arrival bonus."""
    alpha_g: float = 1.0
    """Weight α^g of the progress reward."""
    distance_floor: float = 1e-6
    """Distances are floored here before dividing by them."""
    human_clearance: float = 1.0
    """Shield: minimum distance from a UAV's next cell centre to a human's predicted centre, metres."""
    apf_radius: float = 20.0
    """Building potential field (pharos-v1): Σ_b max(0, 1/(1 + d) − 1/(1 + R)) over buildings within
    R metres. Beyond SPEC.md's formula (no cutoff) so it stays local and cheap in large cities; for
    R beyond the world's diagonal the move differences equal SPEC's exactly."""
    destination_clearance: float = 1.0
    """Simulated destinations lie at least this far from every building, metres."""


DEFAULT_PARAMS = Params()
