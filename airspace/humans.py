"""Pedestrian motion model of the simulation (SPEC.md, Entities: Humans).

Speed ~ N(1.34, 0.37) m/s with a uniform heading; each step, with probability 1/100, a new heading
and speed are drawn; a human leaving the world box is clipped to it and its velocity reversed.
"""

from __future__ import annotations

import numpy as np

SPEED_MEAN = 1.34
SPEED_STD = 0.37
TURN_PROBABILITY = 0.01


def draw_velocities(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Fresh ground velocities (*shape, 2): heading uniform, speed normal (negative draws → 0)."""
    heading = rng.uniform(0.0, 2.0 * np.pi, size=shape)
    speed = np.maximum(rng.normal(SPEED_MEAN, SPEED_STD, size=shape), 0.0)
    return np.stack([np.cos(heading), np.sin(heading)], axis=-1) * speed[..., None]


def step_humans(
    rng: np.random.Generator,
    positions: np.ndarray,
    velocities: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    dt: float,
    turn_probability: float = TURN_PROBABILITY,
) -> tuple[np.ndarray, np.ndarray]:
    """Advance humans one step. positions, velocities: (..., H, 2); lo, hi: (2,) ground box.

    Returns new (positions, velocities); the inputs are not modified.
    """
    turn = rng.random(positions.shape[:-1]) < turn_probability
    vel = velocities.copy()
    vel[turn] = draw_velocities(rng, (int(turn.sum()),))
    pos = positions + vel * dt
    outside = (pos[..., 0] < lo[0]) | (pos[..., 0] > hi[0]) | (pos[..., 1] < lo[1]) | (pos[..., 1] > hi[1])
    pos = np.clip(pos, lo, hi)
    vel = np.where(outside[..., None], -vel, vel)
    return pos, vel
