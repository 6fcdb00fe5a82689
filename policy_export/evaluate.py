"""Evaluate a controller the way the paper's headline table is computed, with the shield on:
200 steps of the paper's setting (30×30×10 m, 10 buildings, 10 humans) at 10, 20 and 30 UAVs, on
scenarios no training run sees (``paper_scenario(n, seed)`` at held-out seeds; training draws its
worlds from 63-bit seeds of its own generator).

Torch-free: a policy runs through ``runtime.load_policy``. Also the two reference controllers,
hover-all and greedy-to-destination.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from airspace import ACTIONS, HOVER, EnvConfig, VectorEnv
from airspace.entropy import spatial_entropy
from airspace.scenario import paper_scenario

#: Held-out scenario seeds of the shipped model's evaluation.
EVAL_SEEDS: tuple[int, ...] = (900_001, 900_002, 900_003, 900_004, 900_005)
FLEET_SIZES: tuple[int, ...] = (10, 20, 30)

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


def run_scenario(
    controller: Controller, num_uavs: int, seed: int, replicas: int, spec: str, fleet_size: int, steps: int
) -> dict[str, np.ndarray]:
    """One held-out scenario, ``replicas`` envs of it (they differ in human motion and in the
    destinations drawn after arrivals) → per-env metrics, each (replicas,)."""
    scenario = paper_scenario(num_uavs, seed)
    env = VectorEnv(
        EnvConfig(
            num_envs=replicas,
            num_uavs=num_uavs,
            num_humans=len(scenario.humans),
            obs_spec=spec,
            fleet_size=fleet_size,
            max_steps=steps,
            autoreset=False,
        )
    )
    obs, _, mask = env.reset(seed=seed, scenario=scenario)
    E, H = replicas, env.num_humans
    reward = np.zeros(E)
    fear = np.zeros(E)
    arrivals = np.zeros(E)
    proposed = np.zeros(E)
    executed = np.zeros(E)
    interventions = np.zeros(E)
    cells = np.empty((steps, E, num_uavs, 3), dtype=np.int64)
    elapsed = 0.0
    for t in range(steps):
        cells[t] = env.cells  # positions at the start of the step, as in the trajectory format
        start = time.perf_counter()
        prefs = controller(obs, mask, env)
        r = env.step(prefs)
        elapsed += time.perf_counter() - start
        obs, mask = r.obs, r.action_mask
        reward += r.reward.total
        fear += -r.reward.fear / env.params.beta_f  # Σ_u P^f
        arrivals += r.arrivals.sum(-1)
        proposed += r.proposed.total()
        executed += r.executed.total()
        interventions += (r.actions != np.argmax(prefs, axis=-1)).sum(-1)
    entropy = np.array([spatial_entropy(cells[:, e]) for e in range(E)])
    return {
        "reward_per_step": reward / steps,
        "arrivals": arrivals,
        "hf": 25.0 * fear / steps / max(H, 1),
        "spatial_entropy": entropy[:, 0],
        "spatial_entropy_normalised": entropy[:, 1],
        "proposed_conflicts": proposed,
        "executed_conflicts": executed,
        "interventions": interventions,
        "step_ms": np.full(E, 1e3 * elapsed / steps),
    }


def evaluate(
    controller: Controller,
    spec: str,
    fleet_size: int,
    fleet_sizes: Sequence[int] = FLEET_SIZES,
    seeds: Sequence[int] = EVAL_SEEDS,
    replicas: int = 4,
    steps: int = 200,
) -> dict[str, dict[str, float]]:
    """Means over scenarios × replicas per fleet size: ``{"10": {"hf": …, …}, "20": …}``.

    Per episode: arrivals, conflicts and interventions are totals over the steps and UAVs; reward
    is the mean team reward per step; h.f. = 25·mean_t(Σ_u P_u^f)/|H| (SPEC.md).
    """
    out: dict[str, dict[str, float]] = {}
    for n in fleet_sizes:
        runs = [run_scenario(controller, n, s, replicas, spec, fleet_size, steps) for s in seeds]
        out[str(n)] = {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}
        out[str(n)]["episodes"] = len(seeds) * replicas
    return out
