"""`pharos bench core`: environment throughput and the per-tick decision path, as printed numbers;
`pharos bench map`: what one world costs to load and to hold."""

from __future__ import annotations

import ctypes
import os
import platform
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from .env import EnvConfig, VectorEnv
from .observation import observe
from .osm import load_map
from .shield import shield

#: The shipped real map (see maps/README.md).
HELSINKI_BLOCK = Path(__file__).resolve().parent.parent / "maps" / "helsinki-block.json"


def env_throughput(envs: int, uavs: int, steps: int, seed: int, blocks: int = 5) -> dict[str, float]:
    """Agent-steps/s of VectorEnv in the paper setting (humans, buildings and shield on).

    ``steps`` are timed in ``blocks`` equal blocks (episode resets included where they fall):
    the best block is what the code can do, the median what a shared machine gave this time.
    """
    env = VectorEnv(EnvConfig(num_envs=envs, num_uavs=uavs, obs_spec="pharos-v1"))
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 7, size=(16, envs, uavs))
    for i in range(10):  # warm-up: caches, first allocations
        env.step(actions[i % 16])
    conflicts = 0
    per_block = max(1, steps // blocks)
    times = []
    for _ in range(blocks):
        start = time.perf_counter()
        for i in range(per_block):
            conflicts += int(env.step(actions[i % 16]).executed.total().sum())
        times.append((time.perf_counter() - start) / per_block)
    best, median = min(times), float(np.median(times))
    return {
        "agent_steps_per_s": envs * uavs / best,
        "agent_steps_per_s_median": envs * uavs / median,
        "step_ms": 1e3 * best,
        "executed_conflicts": conflicts,
    }


def decision_path(config: EnvConfig, ticks: int, seed: int) -> dict[str, float]:
    """Observe + shield for one fleet, as the service's tick runs them (no network, no policy:
    a stand-in for the policy's probabilities is made outside the timed part).

    The fleet flies greedily towards its destinations between ticks so the timings see a
    realistic, changing airspace.
    """
    env = VectorEnv(config)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    times = []
    conflicts = 0
    for _ in range(ticks + 5):
        # stand-in for the policy's probabilities (not timed): towards the goal, ties broken
        prefs = env.preferences_from_actions(np.zeros(env.cells.shape[:2], dtype=np.int64))
        prefs += rng.random(prefs.shape) * 1e-3
        start = time.perf_counter()
        o = observe(
            env.spec.name,
            env.world,
            env.positions,
            env.velocity,
            env.destinations,
            env.human_pos,
            env.human_vel,
            env.fleet_size,
            env.params,
        )
        result = shield(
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
        assert o.obs.shape[1] == env.num_uavs
        conflicts += int(env.step(_greedy(prefs)).executed.total().sum())
        del result
    t = np.array(times[5:]) * 1e3
    return {
        "median_ms": float(np.median(t)),
        "p99_ms": float(np.percentile(t, 99)),
        "executed_conflicts": conflicts,
    }


def _greedy(prefs: np.ndarray) -> np.ndarray:
    """Best move towards the destination, as preferences (hover ranked second)."""
    moves = prefs.copy()
    moves[..., 0] = -np.inf
    best = np.argmax(moves, axis=-1)
    out = np.zeros_like(prefs)
    out[..., 0] = 1.0
    np.put_along_axis(out, best[..., None], 2.0, axis=-1)
    return out


def run_core_benchmark(envs: int, uavs: int, steps: int, ticks: int, seed: int) -> dict:
    console = Console()
    console.print(
        f"[bold]pharos bench core[/] — {platform.processor() or platform.machine()}, "
        f"numpy {np.__version__}, single process"
    )
    with console.status(f"environment: {envs}×{uavs} agents, {steps} steps"):
        thr = env_throughput(envs, uavs, steps, seed)
    with console.status(f"decision path: 30 UAVs, {ticks} ticks"):
        small = decision_path(EnvConfig(num_envs=1, num_uavs=30, num_humans=10), ticks, seed)
    with console.status(f"decision path: 1,000 UAVs + 1,000 humans, 300 m city, {ticks} ticks"):
        large = decision_path(
            EnvConfig(
                num_envs=1,
                num_uavs=1000,
                num_humans=1000,
                layout="city",
                size=(300, 300, 60),
                fleet_size=10,
                layouts=1,
            ),
            ticks,
            seed,
        )
    with console.status(f"decision path: 200 UAVs + 200 humans, Helsinki block map, {ticks} ticks"):
        world = load_map(HELSINKI_BLOCK)
        real = decision_path(
            EnvConfig(num_envs=1, num_uavs=200, num_humans=200, world=world, fleet_size=10), ticks, seed
        )
    table = Table(title="Pharos core benchmark")
    for col in ("what", "setting", "result"):
        table.add_column(col)
    table.add_row(
        "environment throughput",
        f"paper 30×30×10 m, 10 buildings, 10 humans, shield on, E×N = {envs}×{uavs}",
        f"{thr['agent_steps_per_s']:,.0f} agent-steps/s best block, "
        f"{thr['agent_steps_per_s_median']:,.0f} median ({thr['step_ms']:.2f} ms/step, "
        f"{thr['executed_conflicts']} executed conflicts)",
    )
    table.add_row(
        "observe + shield",
        "30 UAVs, 10 humans, paper world",
        f"median {small['median_ms']:.3f} ms, p99 {small['p99_ms']:.3f} ms",
    )
    table.add_row(
        "observe + shield",
        "1,000 UAVs, 1,000 humans, 300×300×60 m city (K = 10)",
        f"median {large['median_ms']:.3f} ms, p99 {large['p99_ms']:.3f} ms",
    )
    table.add_row(
        "observe + shield",
        "200 UAVs, 200 humans, Helsinki block (OpenStreetMap, 155×135×34 m)",
        f"median {real['median_ms']:.3f} ms, p99 {real['p99_ms']:.3f} ms",
    )
    console.print(table)
    return {"env": thr, "decision_30": small, "decision_1000": large, "decision_helsinki": real}


def _resident_mb() -> float:
    """This process's resident memory (Linux), after handing freed heap back to the OS."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _grid_bytes(world) -> dict[str, int]:
    """Bytes held by each per-cell grid of a world (a ``KeySet`` of free cells shares the bits
    of ``blocked``)."""
    names = ("blocked", "outside", "centre_collisions", "potential", "potential32", "free_keys")
    names += ("destination_keys", "move_mask", "move_potential")
    seen, out = set(), {}
    for name in names:
        grid = getattr(world, name)
        if grid is not None and id(grid) not in seen:
            seen.add(id(grid))
            out[name] = int(grid.nbytes)
    return out


def run_map_benchmark(path: str | None, city: tuple[int, int, int] | None, seed: int) -> dict:
    """Load one world (a map file, or a generated street-grid city of ``city`` metres at 1 m
    cells): seconds to load, the bytes of its grids, and the process's resident memory before
    and after (with the service's per-decision scratch for it: reservations, closures, the
    shield's claimed and cover grids)."""
    from .generate import city_world
    from .leases import Reservations
    from .leases.closures import Closures
    from .world import WorldBatch

    load_map(HELSINKI_BLOCK)  # (imports and first allocations, outside the measurement)
    before = _resident_mb()
    start = time.perf_counter()
    world = load_map(path) if city is None else city_world(seed, size=city)
    seconds = time.perf_counter() - start
    after_world = _resident_mb()
    batch, reservations, closures = WorldBatch.of(world), Reservations(world.npad), Closures(world)
    after = _resident_mb()
    grids = _grid_bytes(world)
    scratch = {"reservations": reservations.owner, "closures (closed)": closures.closed_grid}
    scratch |= {
        "closures (depth)": closures.depth,
        "shield claimed": batch.claimed,
        "shield cover": batch.cover,
    }
    name = path if city is None else f"generated city {city[0]}×{city[1]}×{city[2]} m (seed {seed})"
    print(f"pharos bench map: {name}")
    print(f"  cells {world.npad:,} (padded), buildings {len(world.buildings)}, chunked {world.chunked}")
    print(f"  load {seconds:.2f} s")
    for key, nbytes in grids.items():
        print(f"  {key:22s} {nbytes / 2**20:8.1f} MB")
    print(f"  grids in all           {sum(grids.values()) / 2**20:8.1f} MB")
    for key, grid in scratch.items():
        print(f"  {key:22s} {grid.nbytes / 2**20:8.1f} MB (scratch, empty)")
    print(
        f"  resident: +{after_world - before:.1f} MB for the world, +{after - before:.1f} MB with the scratch"
    )
    return {"seconds": seconds, "grids": grids, "resident_mb": after - before}
