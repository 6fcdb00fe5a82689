"""`pharos bench decision`: the service's per-tick decision path with the shipped policy —
observe, one batched ONNX call, the fear-aware routes (``airspace.route``, the service's
``route_*`` settings), shield — on the paper's scenarios."""

from __future__ import annotations

import time

import numpy as np
from rich.console import Console
from rich.table import Table

from airspace.env import EnvConfig, VectorEnv
from airspace.observation import observe
from airspace.policy import load_policy
from airspace.route import FearRoutes, RouteSettings, route_preferences
from airspace.scenario import paper_scenario
from airspace.shield import shield


def decision_times(
    model: str, fleets: tuple[int, ...], ticks: int, seed: int, route: RouteSettings | None = None
) -> dict[int, dict[str, float]]:
    """Median and p99 ms of observe + policy (+ routes) + shield per tick, flying the fleet
    with what it decides; the routes' own share is timed too."""
    policy = load_policy(model)
    out = {}
    for n in fleets:
        env = VectorEnv(EnvConfig(num_envs=1, num_uavs=n, fleet_size=policy.fleet_size, obs_spec=policy.spec))
        env.reset(seed=seed, scenario=paper_scenario(n, seed))
        world = env.world.worlds[0]
        routes = None
        if route is not None:
            routes = FearRoutes(world, route.fear, env.params, route.max_age, route.rebuild_limit)
        times, route_times = [], []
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
            prefs = policy(o.obs, o.action_mask).astype(np.float64)
            if routes is not None:
                mid = time.perf_counter()
                costs = routes.costs(
                    world.key(env.cells[0]), world.key(env.dest_cells[0]), env.human_pos[0], env.human_vel[0]
                )
                prefs[0] = route_preferences(costs, route.sharpness, prefs[0], route.temper)
                route_times.append(time.perf_counter() - mid)
            shield(
                env.world,
                env.cells,
                prefs,
                env.mission_age,
                env.human_pos,
                env.human_vel,
                env.params,
                observation=o,
            )
            times.append(time.perf_counter() - start)
            env.step(prefs)
        t = np.array(times[10:]) * 1e3
        out[n] = {"median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99))}
        if route_times:
            r = np.array(route_times[10:]) * 1e3
            out[n] |= {"route_median_ms": float(np.median(r)), "route_p99_ms": float(np.percentile(r, 99))}
    return out


def run_decision_benchmark(model: str, ticks: int, seed: int, fleets=(10, 20, 30, 100)) -> dict[str, dict]:
    console = Console()
    with console.status("policy alone (route_fear 0)"):
        alone = decision_times(model, fleets, ticks, seed)
    with console.status("with the fear-aware routes (the service's default)"):
        routed = decision_times(model, fleets, ticks, seed, RouteSettings())
    table = Table(title=f"Decision path, one tick: observe + ONNX ({model}) [+ routes] + shield")
    for col in (
        "UAVs",
        "policy alone: median / p99",
        "with routes: median / p99",
        "the routes alone: median / p99",
    ):
        table.add_column(col)
    for n in fleets:
        a, r = alone[n], routed[n]
        table.add_row(
            str(n),
            f"{a['median_ms']:.2f} / {a['p99_ms']:.2f} ms",
            f"{r['median_ms']:.2f} / {r['p99_ms']:.2f} ms",
            f"{r['route_median_ms']:.2f} / {r['route_p99_ms']:.2f} ms",
        )
    console.print(table)
    return {"alone": alone, "routes": routed}
