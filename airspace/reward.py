"""Rewards: collision penalty (Eq. 1), flight progression (Eq. 3) and the team reward (Eq. 4)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import dot3
from .params import DEFAULT_PARAMS, Params


def collision_penalty(
    shared: np.ndarray, building_hits: np.ndarray, human_hits: np.ndarray, cell: float
) -> np.ndarray:
    """P^s_u = ½ Σ_{u'≠u} I(c_u, c_u') + Σ_{k∈H∪B} A_{u,k}, all (E, N).

    shared: per lease, Σ over its cells of the other leases covering it (``shield.shared_cells``),
    so that cell³·shared = Σ_{u'≠u} I for cell-aligned leases.
    """
    return 0.5 * shared * cell**3 + building_hits + human_hits


def progression(
    previous: np.ndarray, current: np.ndarray, destination: np.ndarray, params: Params = DEFAULT_PARAMS
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 3: arrival R^l = 1[d(p, p̃) < δ] and progress R^g = d(p_prev, p̃) − d(p, p̃); (E, N, 3) → (E, N)."""
    now, before = destination - current, destination - previous
    d_now = np.sqrt(dot3(now, now))
    d_before = np.sqrt(dot3(before, before))
    return (d_now < params.delta).astype(np.float64), d_before - d_now


@dataclass(frozen=True)
class TeamReward:
    """Eq. 4 for each env, with its weighted components (all (E,))."""

    total: np.ndarray
    collision: np.ndarray
    """−β^s Σ_u P^s_u"""
    fear: np.ndarray
    """−β^f Σ_u P^f_u"""
    arrival: np.ndarray
    """α^l Σ_u R^l_u"""
    progress: np.ndarray
    """α^g Σ_u R^g_u"""

    def as_dict(self) -> dict[str, np.ndarray]:
        return {
            "total": self.total,
            "collision": self.collision,
            "fear": self.fear,
            "arrival": self.arrival,
            "progress": self.progress,
        }


def team_reward(
    p_s: np.ndarray, p_f: np.ndarray, r_l: np.ndarray, r_g: np.ndarray, params: Params = DEFAULT_PARAMS
) -> TeamReward:
    """R = Σ_u (−β^s P^s − β^f P^f + α^l R^l + α^g R^g), per-UAV terms (E, N) → (E,)."""
    collision = -params.beta_s * p_s.sum(axis=-1)
    fear = -params.beta_f * p_f.sum(axis=-1)
    arrival = params.alpha_l * r_l.sum(axis=-1)
    progress = params.alpha_g * r_g.sum(axis=-1)
    return TeamReward(collision + fear + arrival + progress, collision, fear, arrival, progress)
