"""Controllers: decision functions from the env's state to (E, N, 7) preferences for the shield.
The hover-all and greedy references, a random walk, and a policy as a controller, shared by the
model card's evaluation (``policy_export``) and the evaluation runner (``evaluation``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .env import VectorEnv
from .params import ACTIONS, HOVER

#: controller(obs (E, N, D), action_mask (E, N, 7), env) → preferences (E, N, 7) for the shield
Controller = Callable[[np.ndarray, np.ndarray, VectorEnv], np.ndarray]


def hover_all(obs: np.ndarray, mask: np.ndarray, env: VectorEnv) -> np.ndarray:
    prefs = np.zeros(mask.shape)
    prefs[..., HOVER] = 1.0
    return prefs


def greedy(obs: np.ndarray, mask: np.ndarray, env: VectorEnv) -> np.ndarray:
    """Each UAV prefers the statically feasible move that most reduces its distance to its
    destination; hover when none does. The rest of the ranking (for the shield) is by progress."""
    to_goal = env.destinations - env.positions  # (E, N, 3)
    after = to_goal[..., None, :] - ACTIONS * env.world.cell  # (E, N, 7, 3)
    progress = np.linalg.norm(to_goal, axis=-1)[..., None] - np.linalg.norm(after, axis=-1)
    return np.where(mask, progress, -10.0)


def random_feasible(seed: int) -> Controller:
    """Uniformly random preferences over the statically feasible actions (a random walk)."""
    rng = np.random.default_rng(seed)

    def control(obs: np.ndarray, mask: np.ndarray, env: VectorEnv) -> np.ndarray:
        return np.where(mask, rng.random(mask.shape), -1.0)

    return control


def policy_controller(policy: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> Controller:
    """A policy's action probabilities are the shield's preferences (as in the service)."""

    def control(obs: np.ndarray, mask: np.ndarray, env: VectorEnv) -> np.ndarray:
        return policy(obs, mask).astype(np.float64)

    return control
