"""Human fear (Eq. 2) and the UAV–human pairs it is evaluated on.

Fear only reaches r̄ metres, so it is summed over sparse (UAV, human) pairs found by a dense
distance test on small batches or a k-d tree on large fleets, never over all UAV × human products.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import dot3, kd_tree
from .params import ACTIONS, DEFAULT_PARAMS, Params

HF_SCALE = 25.0
"""The paper's unit of h.f. (the original experiments' fear weight 10·β^f, SPEC.md):
h.f. = HF_SCALE · Σ_u P_u^f / |H| per step (its Table 2 values)."""


def human_fear(fear_sum, humans: int):
    """h.f., the paper's human-fear metric: ``HF_SCALE`` · Σ_u P_u^f / |H| for a step's (or the
    mean step's) fear summed over UAVs and humans (``fear_sum``: a number or an array of them)."""
    return HF_SCALE * fear_sum / max(humans, 1)


#: Above this many UAV × human products per env, pairs come from a k-d tree instead.
DENSE_PAIR_LIMIT = 16_384


def human_centres(human_pos: np.ndarray, height: float) -> np.ndarray:
    """(..., 2) ground positions → (..., 3) centres of gravity at height h̄."""
    return np.concatenate([human_pos, np.full(human_pos.shape[:-1] + (1,), height)], axis=-1)


@dataclass(frozen=True)
class Pairs:
    """UAV–human pairs within ``radius``, as flat indices into (E·N) UAVs and (E·H) humans."""

    uav: np.ndarray
    human: np.ndarray
    radius: float
    """Every pair of UAV and (unmoved) human centre closer than this is listed."""


def human_pairs(uav_pos: np.ndarray, human_pos: np.ndarray, radius: float, height: float) -> Pairs:
    """All pairs with centre distance ≤ radius. uav_pos (E, N, 3), human_pos (E, H, 2)."""
    E, N, _ = uav_pos.shape
    H = human_pos.shape[1]
    if N == 0 or H == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Pairs(empty, empty, radius)
    if N * H <= DENSE_PAIR_LIMIT:
        dx = human_pos[:, None, :, 0] - uav_pos[:, :, None, 0]
        dy = human_pos[:, None, :, 1] - uav_pos[:, :, None, 1]
        dz = height - uav_pos[:, :, None, 2]
        d2 = dx * dx + dy * dy + dz * dz
        e, n, h = np.nonzero(d2 <= radius * radius)
        return Pairs(e * N + n, e * H + h, radius)
    uavs, humans = [], []
    centres = human_centres(human_pos, height)
    for e in range(E):  # large fleets come one env at a time; the work inside is a tree query
        low = np.flatnonzero(np.abs(uav_pos[e, :, 2] - height) <= radius)  # humans are on the ground
        if len(low) == 0:
            continue
        got = kd_tree(uav_pos[e, low]).sparse_distance_matrix(
            kd_tree(centres[e]), radius, output_type="ndarray"
        )
        uavs.append(low[got["i"]] + e * N)
        humans.append(got["j"].astype(np.int64) + e * H)
    if not uavs:
        empty = np.zeros(0, dtype=np.int64)
        return Pairs(empty, empty, radius)
    return Pairs(np.concatenate(uavs), np.concatenate(humans), radius)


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
    pairs: Pairs
    """The UAV–human pairs within r̄ + cell these came from (reused by the shield's clearance)."""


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
        hc = human_centres(human_pos.reshape(-1, 2)[pairs.human], params.human_height)
        hv = human_centres(human_vel.reshape(-1, 2)[pairs.human], 0.0)
        delta = hc - p  # (P, 3): from the UAV to the human
        d2 = dot3(delta, delta)
        terms = np.empty((len(p), 7))
        terms[:, 0] = fear_terms(p, uav_vel.reshape(-1, 3)[pairs.uav], hc, hv, params)
        terms[:, 1:] = _move_fear(delta, d2, hv, cell, params)
        slot = pairs.uav[:, None] * 7 + np.arange(7)
        features = np.bincount(slot.ravel(), terms.ravel(), minlength=E * N * 7).reshape(E * N, 7)
        hit = d2 <= (params.mu / 2) ** 2
        collisions = np.bincount(pairs.uav, hit.astype(np.float64), minlength=E * N)
    return HumanContext(features.reshape(E, N, 7), collisions.reshape(E, N), pairs)


def _move_fear(
    delta: np.ndarray, d2: np.ndarray, human_vel: np.ndarray, cell: float, params: Params
) -> np.ndarray:
    """Eq. 2 summands for the six unit moves at once: (P, 3) pairs → (P, 6).

    For move k with unit direction u_k the UAV ends at p + e·u_k with velocity along u_k, so
    d_k² = |δ|² − 2e(u_k·δ) + e², cos φ_k = (u_k·δ − e)/d_k and cos θ_k = u_k·a/|a|, with
    δ = p_h − p — the same as ``fear_terms`` at (p + e·u_k, e·u_k/Δt), in fewer operations.
    """
    units = ACTIONS[1:].T.astype(np.float64)  # (3, 6)
    proj = delta @ units  # (P, 6): u_k·δ
    d = np.maximum(
        np.sqrt(np.maximum(d2[:, None] - 2 * cell * proj + cell * cell, 0.0)), params.distance_floor
    )
    cos_phi = (proj - cell) / d
    a_norm = np.sqrt(dot3(human_vel, human_vel))[:, None]
    cos_theta = np.where(a_norm > 0, (human_vel @ units) / np.where(a_norm > 0, a_norm, 1.0), 0.0)
    term = (1.0 - cos_theta) * np.maximum(cos_phi, 0.0) / d
    return np.where(d <= params.fear_radius, term, 0.0)


def fear(
    uav_pos: np.ndarray,
    uav_vel: np.ndarray,
    human_pos: np.ndarray,
    human_vel: np.ndarray,
    params: Params = DEFAULT_PARAMS,
) -> np.ndarray:
    """P^f_u of Eq. 2 for every UAV: uav_pos, uav_vel (E, N, 3); humans (E, H, 2) → (E, N)."""
    E, N, _ = uav_pos.shape
    # a little slack: whether d ≤ r̄ is decided by fear_terms alone, as for the fear features
    pairs = human_pairs(uav_pos, human_pos, params.fear_radius * (1 + 1e-9) + 1e-9, params.human_height)
    hc = human_centres(human_pos.reshape(-1, 2)[pairs.human], params.human_height)
    hv = human_centres(human_vel.reshape(-1, 2)[pairs.human], 0.0)
    terms = fear_terms(uav_pos.reshape(-1, 3)[pairs.uav], uav_vel.reshape(-1, 3)[pairs.uav], hc, hv, params)
    return np.bincount(pairs.uav, terms, minlength=E * N).reshape(E, N)
