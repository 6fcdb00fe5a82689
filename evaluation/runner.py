"""Run one scenario with one controller → a ``pharos.trajectory/1`` file and its metrics.

>>> result = run(load_scenario("s.json"), make_controller("pharos"), out="runs/eval")
>>> result.metrics["hf"], result.metrics["executed"]["uav_overlap"]
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from airspace import EnvConfig, VectorEnv
from airspace.entropy import spatial_entropy
from airspace.fear import human_fear
from airspace.scenario import Scenario

from .controllers import ControllerSpec
from .trajectory import HumanState, Step, TrajectoryWriter, UavState

CONFLICT_KINDS = ("uav_overlap", "building", "out_of_world", "human")
REWARD_PARTS = ("total", "collision", "fear", "arrival", "progress")


@dataclass
class RunResult:
    metrics: dict[str, Any]
    reward: np.ndarray
    """(T,) team reward of each step."""
    step_ms: np.ndarray
    """(T,) decision time of each step (controller + env step, which holds the shield)."""


def make_env(scenario: Scenario, spec: ControllerSpec, steps: int) -> VectorEnv:
    return VectorEnv(
        EnvConfig(
            num_envs=1,
            num_uavs=len(scenario.uavs),
            num_humans=len(scenario.humans),
            humans=bool(scenario.humans),
            shield=spec.shielded,
            obs_spec=spec.obs_spec,
            fleet_size=spec.fleet_size,
            max_steps=steps,
            autoreset=False,
        )
    )


def run(
    scenario: Scenario,
    spec: ControllerSpec,
    steps: int | None = None,
    seed: int | None = None,
    out: str | os.PathLike[str] | None = None,
    scenario_name: str = "",
    progress: Callable[[int], None] | None = None,
) -> RunResult:
    """Simulate ``steps`` (default: the scenario's) steps of one scenario. With ``out``, writes
    ``out/trajectory.jsonl`` and ``out/metrics.json``. ``seed`` (default: the scenario's) drives
    human motion and new destinations; ``progress(t)`` is called after each step."""
    steps = scenario.steps if steps is None else steps
    env = make_env(scenario, spec, steps)
    obs, _, mask = env.reset(seed=seed, scenario=scenario)
    uav_ids = [str(u.id) for u in scenario.uavs]
    human_ids = [str(h.id) for h in scenario.humans]
    writer = None
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        writer = TrajectoryWriter(Path(out) / "trajectory.jsonl", scenario_name, spec.name, spec.model)
    T, N, H = steps, env.num_uavs, env.num_humans
    cells = np.empty((T, N, 3), dtype=np.int64)
    parts = {k: np.zeros(T) for k in REWARD_PARTS}
    fear = np.zeros(T)
    proposed = dict.fromkeys(CONFLICT_KINDS, 0)
    executed = dict.fromkeys(CONFLICT_KINDS, 0)
    step_ms = np.zeros(T)
    control_ms = np.zeros(T)
    arrivals = 0
    try:
        for t in range(T):
            cells[t] = env.cells[0]
            start_pos, start_vel = env.positions[0].copy(), env.velocity[0].copy()
            start_dest = env.destinations[0].copy()
            start_hpos, start_hvel = env.human_pos[0].copy(), env.human_vel[0].copy()
            start = time.perf_counter()
            prefs = spec.control(obs, mask, env)
            decided = time.perf_counter()
            r = env.step(prefs)
            done = time.perf_counter()
            control_ms[t] = 1e3 * (decided - start)
            step_ms[t] = 1e3 * (done - start)
            obs, mask = r.obs, r.action_mask
            for k in REWARD_PARTS:
                parts[k][t] = getattr(r.reward, k)[0]
            fear[t] = -r.reward.fear[0] / env.params.beta_f  # Σ_u P^f at the post-step state
            for k in CONFLICT_KINDS:
                proposed[k] += int(getattr(r.proposed, k)[0])
                executed[k] += int(getattr(r.executed, k)[0])
            arrived = np.flatnonzero(r.arrivals[0])
            arrivals += len(arrived)
            if writer is not None:
                writer.write(
                    Step(
                        t=t,
                        uavs=[
                            UavState(
                                uav_ids[u],
                                start_pos[u].tolist(),
                                start_vel[u].tolist(),
                                start_dest[u].tolist(),
                                int(r.actions[0, u]),
                                {"min": r.lease_min[0, u].tolist(), "max": r.lease_max[0, u].tolist()},
                            )
                            for u in range(N)
                        ],
                        humans=[
                            HumanState(human_ids[h], start_hpos[h].tolist(), start_hvel[h].tolist())
                            for h in range(H)
                        ],
                        arrivals=[uav_ids[u] for u in arrived],
                        step_ms=round(float(step_ms[t]), 4),
                    )
                )
            if progress is not None:
                progress(t)
    finally:
        if writer is not None:
            writer.close()
    raw, normalised = (v + 0.0 for v in spatial_entropy(cells))  # no "-0.0" for a single cell
    metrics = {
        "controller": spec.name,
        "model": spec.model,
        "shielded": spec.shielded,
        "scenario": scenario_name,
        "uavs": N,
        "humans": H,
        "buildings": len(scenario.buildings),
        "steps": T,
        "seed": scenario.seed if seed is None else seed,
        "hf": human_fear(float(fear.mean()), H),
        "spatial_entropy": raw,
        "spatial_entropy_normalised": normalised,
        "reward_per_step": {k: float(v.mean()) for k, v in parts.items()},
        "executed": {**executed, "total": sum(executed.values())},
        "proposed": {**proposed, "total": sum(proposed.values())},
        "arrivals": arrivals,
        "progress_m": float(parts["progress"].sum() / env.params.alpha_g),
        "step_ms": {"median": float(np.median(step_ms)), "p99": float(np.percentile(step_ms, 99))},
        "control_ms": {"median": float(np.median(control_ms)), "p99": float(np.percentile(control_ms, 99))},
    }
    if out is not None:
        (Path(out) / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    return RunResult(metrics, parts["total"], step_ms)
