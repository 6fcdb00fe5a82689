"""``pharos bench tick``: the engine's tick in-process (no sockets, no store), N UAVs flying their
leases by the client contract in simulated time, with and without an operator's constraint that
closes part of the map, and with an emergency crossing it: step time median and p99, and the
checks (leases into closed cells, overlapping leases) that must stay 0."""

from __future__ import annotations

import time

import numpy as np

from airspace.leases import check_cover

from .auth import Principal
from .constraints import ConstraintBook, check
from .engine import Engine
from .schemas import ConstraintCreate


def run_tick_benchmark(map_path: str, model: str, uavs: int, ticks: int, box: list[float], seed: int) -> None:
    from airspace.osm import load_map
    from airspace.policy import load_policy

    world, policy = load_map(map_path), load_policy(model)
    print(f"pharos bench tick: {uavs} UAVs, {ticks} ticks per case, {map_path}")
    for case in ("plain", "constraint", "constraint+emergency"):
        rng = np.random.default_rng(seed)
        e = Engine(world, policy)
        if case != "plain":
            e.constraint_book = ConstraintBook(world)
            request = ConstraintCreate(
                id="bench", volume={"box": {"min": box[:3], "max": box[3:]}}, reason="bench"
            )
            e.constraint_book.add(check(request, world, None, Principal("admin", None, "bench"), time.time()))
        starts = world.cell_centre(world.sample_cells(rng, uavs, destinations=False))
        dests = world.cell_centre(world.sample_cells(rng, uavs))
        pos = {}
        for i in range(uavs):
            e.register(f"u{i}")
            e.set_destination(f"u{i}", dests[i].tolist())
            pos[f"u{i}"] = starts[i].tolist()
        if case.endswith("emergency"):
            e.set_emergency("u0", True)
        now, took, overlaps = 1_000.0, [], 0
        for _ in range(ticks):
            for u, p in pos.items():
                e.ingest(u, p, [0.0, 0.0, 0.0], now, now=now)
            t0 = time.perf_counter()
            e.step(now)
            took.append(time.perf_counter() - t0)
            lo, hi = e.leases.lo[: e.capacity], e.leases.hi[: e.capacity]
            slots = np.array(list(e.slot_of.values()))
            overlaps += check_cover(world, lo[slots], hi[slots]).overlaps
            for u, s in e.slot_of.items():
                d = e.lease_dict(s)
                if d is not None:
                    pos[u] = d["target"]
            now = round(now + e.period, 3)
        ms = np.array(took[10:]) * 1e3
        print(f"  {case:22s} closed cells {len(e.closures.keys):7d}  step median {np.median(ms):6.2f} ms"
              f"  p99 {np.percentile(ms, 99):6.2f} ms  into closed cells {e.intrusions_total}  "
              f"overlapping cells {overlaps}  arrived {e.arrivals_total}")  # fmt: skip
