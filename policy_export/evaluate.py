"""Evaluate a controller the way the paper's headline table is computed, with the shield on:
200 steps of the paper's setting (30×30×10 m, 10 buildings, 10 humans) at 10, 20 and 30 UAVs, on
scenarios no training run sees (``paper_scenario(n, seed)`` at held-out seeds; training draws its
worlds from 63-bit seeds of its own generator).

Torch-free: a policy runs through ``airspace.policy.load_policy``; the controllers are
``airspace.controllers``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from airspace import EnvConfig, VectorEnv
from airspace.controllers import Controller
from airspace.entropy import spatial_entropy
from airspace.fear import human_fear
from airspace.scenario import EVAL_SEEDS, paper_scenario

FLEET_SIZES: tuple[int, ...] = (10, 20, 30)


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
        "hf": human_fear(fear / steps, H),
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
