"""`pharos bench decision`: the service's per-tick decision path with the shipped policy —
observe, one batched ONNX call, shield — on the paper's scenarios."""

from __future__ import annotations

import time

import numpy as np
from rich.console import Console
from rich.table import Table

from airspace.env import EnvConfig, VectorEnv
from airspace.observation import observe
from airspace.policy import load_policy
from airspace.scenario import paper_scenario
from airspace.shield import shield


def decision_times(model: str, fleets: tuple[int, ...], ticks: int, seed: int) -> dict[int, dict[str, float]]:
    """Median and p99 ms of observe + policy + shield per tick, flying the fleet with the policy."""
    policy = load_policy(model)
    out = {}
    for n in fleets:
        env = VectorEnv(EnvConfig(num_envs=1, num_uavs=n, fleet_size=policy.fleet_size, obs_spec=policy.spec))
        env.reset(seed=seed, scenario=paper_scenario(n, seed))
        times = []
        for _ in range(ticks + 10):
            start = time.perf_counter()
            o = observe(
                policy.spec,
                env.world,
                env.positions,
                env.velocity,
                env.destinations,
                env.human_pos,
                env.human_vel,
                policy.fleet_size,
                env.params,
            )
            probs = policy(o.obs, o.action_mask)
            shield(
                env.world,
                env.cells,
                probs,
                env.mission_age,
                env.human_pos,
                env.human_vel,
                env.params,
                observation=o,
            )
            times.append(time.perf_counter() - start)
            env.step(probs)
        t = np.array(times[10:]) * 1e3
        out[n] = {"median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99))}
    return out


def run_decision_benchmark(model: str, ticks: int, seed: int) -> dict[int, dict[str, float]]:
    result = decision_times(model, (10, 20, 30), ticks, seed)
    table = Table(title=f"Decision path: observe + ONNX ({model}) + shield, one tick")
    for col in ("UAVs", "median", "p99"):
        table.add_column(col)
    for n, r in result.items():
        table.add_row(str(n), f"{r['median_ms']:.3f} ms", f"{r['p99_ms']:.3f} ms")
    Console().print(table)
    return result
