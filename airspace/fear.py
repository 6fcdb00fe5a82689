"""Human fear (Eq. 2) and the UAV–human pairs it is evaluated on.

Fear only reaches r̄ metres, so it is summed over sparse (UAV, human) pairs found by a dense
distance test on small batches or a k-d tree on large fleets, never over all UAV × human products.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .geometry import dot3
from .params import ACTIONS, DEFAULT_PARAMS, Params

#: Above this many UAV × human products per env, pairs come from a k-d tree instead.
DENSE_PAIR_LIMIT = 16_384


def human_centres(human_pos: np.ndarray, height: float) -> np.ndarray:
    """(..., 2) ground positions → (..., 3) centres of gravity at height h̄."""
    return np.concatenate([human_pos, np.full(human_pos.shape[:-1] + (1,), height)], axis=-1)


@dataclass(frozen=True)
class Pairs:
    """UAV–human pairs within some radius, as flat indices into (E·N) UAVs and (E·H) humans."""

    uav: np.ndarray
    human: np.ndarray


def human_pairs(uav_pos: np.ndarray, human_pos: np.ndarray, radius: float, height: float) -> Pairs:
    """All pairs with centre distance ≤ radius. uav_pos (E, N, 3), human_pos (E, H, 2)."""
    E, N, _ = uav_pos.shape
    H = human_pos.shape[1]
    if N == 0 or H == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Pairs(empty, empty)
    if N * H <= DENSE_PAIR_LIMIT:
        dx = human_pos[:, None, :, 0] - uav_pos[:, :, None, 0]
        dy = human_pos[:, None, :, 1] - uav_pos[:, :, None, 1]
        dz = height - uav_pos[:, :, None, 2]
        d2 = dx * dx + dy * dy + dz * dz
        e, n, h = np.nonzero(d2 <= radius * radius)
        return Pairs(e * N + n, e * H + h)
    uavs, humans = [], []
    centres = human_centres(human_pos, height)
    for e in range(E):  # large fleets come one env at a time; the work inside is a tree query
        got = cKDTree(uav_pos[e]).sparse_distance_matrix(cKDTree(centres[e]), radius, output_type="ndarray")
        uavs.append(got["i"].astype(np.int64) + e * N)
        humans.append(got["j"].astype(np.int64) + e * H)
    return Pairs(np.concatenate(uavs), np.concatenate(humans))


def fear_terms(
    uav_pos: np.ndarray,
    uav_vel: np.ndarray,
    human_centre: np.ndarray,
    human_vel: np.ndarray,
    params: Params = DEFAULT_PARAMS,
) -> np.ndarray:
    """One summand of Eq. 2 per (UAV, human); all arguments broadcast, last axis 3.

    (1 − cos θ)·max(0, cos φ)/d within r̄, θ between v_u and a_h, φ between v_u and p_h − p_u.
    A hovering UAV causes 0; a standing human counts cos θ = 0; d is floored.
    """
    delta = human_centre - uav_pos
    d = np.maximum(np.sqrt(dot3(delta, delta)), params.distance_floor)
    v_norm = np.sqrt(dot3(uav_vel, uav_vel))
    a_norm = np.sqrt(dot3(human_vel, human_vel))
    moving = v_norm > 0
    safe_v = np.where(moving, v_norm, 1.0)
    cos_phi = dot3(uav_vel, delta) / (safe_v * d)
    walking = a_norm > 0
    cos_theta = np.where(walking, dot3(uav_vel, human_vel) / (safe_v * np.where(walking, a_norm, 1.0)), 0.0)
    term = (1.0 - cos_theta) * np.maximum(cos_phi, 0.0) / d
    return np.where(moving & (d <= params.fear_radius), term, 0.0)


@dataclass(frozen=True)
class HumanContext:
    """What the observation and the reward need to know about humans for one batch state."""

    fear_features: np.ndarray
    """(E, N, 7): F_i — fear of the current motion, then of each of the six moves (SPEC.md)."""
    collisions: np.ndarray
    """(E, N): Σ_h A_{u,h} — humans within μ/2 of the UAV's centre."""


def human_context(
    uav_pos: np.ndarray,
    uav_vel: np.ndarray,
    human_pos: np.ndarray,
    human_vel: np.ndarray,
    cell: float,
    params: Params = DEFAULT_PARAMS,
) -> HumanContext:
    """Fear features F (E, N, 7) and human collisions (E, N) from UAV and human states.

    uav_pos, uav_vel: (E, N, 3); human_pos, human_vel: (E, H, 2).
    """
    E, N, _ = uav_pos.shape
    pairs = human_pairs(uav_pos, human_pos, params.fear_radius + cell, params.human_height)
    features = np.zeros((E * N, 7))
    collisions = np.zeros(E * N)
    if len(pairs.uav):
        p = uav_pos.reshape(-1, 3)[pairs.uav]
        v = uav_vel.reshape(-1, 3)[pairs.uav]
        hc = human_centres(human_pos.reshape(-1, 2)[pairs.human], params.human_height)
        hv = human_centres(human_vel.reshape(-1, 2)[pairs.human], 0.0)
        moves = ACTIONS[1:] * cell  # (6, 3)
        positions = np.concatenate([p[:, None, :], p[:, None, :] + moves], axis=1)  # (P, 7, 3)
        velocities = np.concatenate(
            [v[:, None, :], np.broadcast_to(moves / params.dt, (len(p), 6, 3))], axis=1
        )
        terms = fear_terms(positions, velocities, hc[:, None, :], hv[:, None, :], params)
        slot = pairs.uav[:, None] * 7 + np.arange(7)
        features = np.bincount(slot.ravel(), terms.ravel(), minlength=E * N * 7).reshape(E * N, 7)
        delta = hc - p
        hit = dot3(delta, delta) <= (params.mu / 2) ** 2
        collisions = np.bincount(pairs.uav, hit.astype(np.float64), minlength=E * N)
    return HumanContext(features.reshape(E, N, 7), collisions.reshape(E, N))


def fear(
    uav_pos: np.ndarray,
    uav_vel: np.ndarray,
    human_pos: np.ndarray,
    human_vel: np.ndarray,
    params: Params = DEFAULT_PARAMS,
) -> np.ndarray:
    """P^f_u of Eq. 2 for every UAV: uav_pos, uav_vel (E, N, 3); humans (E, H, 2) → (E, N)."""
    E, N, _ = uav_pos.shape
    pairs = human_pairs(uav_pos, human_pos, params.fear_radius, params.human_height)
    hc = human_centres(human_pos.reshape(-1, 2)[pairs.human], params.human_height)
    hv = human_centres(human_vel.reshape(-1, 2)[pairs.human], 0.0)
    terms = fear_terms(uav_pos.reshape(-1, 3)[pairs.uav], uav_vel.reshape(-1, 3)[pairs.uav], hc, hv, params)
    return np.bincount(pairs.uav, terms, minlength=E * N).reshape(E, N)
