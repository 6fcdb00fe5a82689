"""``pharos bench cluster``: how a zoned airspace scales. For each configuration (instances, UAVs,
zone size) it starts zone-node instances on a store of their own with a fleet crossing the map
(``failover_bench.zoned_airspace``), flies for a while, and prints per instance the tick's work
(its whole tick: inbox, neighbours' edges, engine, commits, publish; and the engine's part) at
p50/p99, the UAVs and zones it held, the handoffs per second, the delivery latency of a lease
(from its tick's start to the fleet), and the overlapping leases. ``--plot`` draws the tick's work
against the UAVs per zone and against the zones per instance (log-log), with a CSV beside it.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .failover_bench import zoned_airspace

#: the default sweep: one instance, more UAVs (40 m zones: 16 of them); one instance, smaller
#: zones (200 UAVs); and 2 and 3 instances sharing 16 zones (400 UAVs)
DEFAULT_RUNS = (
    (1, 50, 40.0), (1, 100, 40.0), (1, 200, 40.0), (1, 400, 40.0), (1, 800, 40.0),
    (1, 200, 80.0), (1, 200, 20.0), (1, 200, 10.0),
    (2, 400, 40.0), (3, 400, 40.0),
)  # fmt: skip


@dataclass
class ClusterRow:
    instances: int
    uavs: int
    zone_m: float
    zones: int
    tick_p50_ms: float  # the busiest instance's
    tick_p99_ms: float
    step_p50_ms: float
    uavs_per_instance: float
    zones_per_instance: float
    handoffs_per_s: float
    delivery_p50_ms: float
    delivery_p99_ms: float
    overlaps: int
    late_ticks: int


def run_one(instances: int, uavs: int, zone_m: float, seconds: float, cluster: bool, seed: int) -> ClusterRow:
    with zoned_airspace(instances, uavs, cluster, 1000, zone_m, seed) as air:
        fleet = air.fleet
        delays: list[float] = []
        fleet.on_lease = lambda lease, at: delays.append(at - lease["issued_at"])
        start = time.time()
        while time.time() - start < seconds:
            now = time.time()
            fleet.take(now)
            fleet.report(now)
            time.sleep(max(0.0, 0.1 - (time.time() - now)))
        fleet.take(time.time())
        air.stop_nodes()
        stats = [json.loads(line.split(" ", 1)[1]) for k in range(instances) for line in air.log(k)
                 if line.startswith("zone-node-stats ")]  # fmt: skip
        zones = air.tiling.count
    if len(stats) != instances:
        raise RuntimeError(f"{instances - len(stats)} of the instances did not report their numbers")
    busiest = max(stats, key=lambda s: s["tick_ms"]["p50"])
    ticks = max(s["ticks"] for s in stats)
    d = np.array(delays) * 1000 if delays else np.array([math.nan])
    return ClusterRow(
        instances, uavs, zone_m, zones,
        busiest["tick_ms"]["p50"], busiest["tick_ms"]["p99"], busiest["step_ms"]["p50"],
        float(np.mean([s["uavs"]["p50"] for s in stats])), zones / instances,
        sum(s["handoffs"] for s in stats) / max(ticks * 0.1, 1e-9),
        float(np.percentile(d, 50)), float(np.percentile(d, 99)), fleet.overlaps,
        sum(s["late"] for s in stats),
    )  # fmt: skip


def run_cluster_benchmark(runs=DEFAULT_RUNS, seconds: float = 10.0, cluster: bool = False, seed: int = 1,
                          plot: Path | None = None, echo=print) -> list[ClusterRow]:  # fmt: skip
    store = "a local 3-master Redis Cluster" if cluster else "one Redis"
    echo(f"cluster: zone-node instances on {store}, the Helsinki block, {seconds:g} s per run")
    echo(f"{'inst':>4} {'UAVs':>5} {'zone':>5} {'zones':>5} | {'tick p50':>8} {'p99':>7} {'engine':>7} | "
         f"{'UAVs/inst':>9} {'zones/inst':>10} | {'handoffs/s':>10} | {'delivery p50':>12} {'p99':>7} | "
         "overlaps")  # fmt: skip
    rows = []
    for instances, uavs, zone_m in runs:
        r = run_one(instances, uavs, zone_m, seconds, cluster, seed)
        rows.append(r)
        echo(f"{r.instances:>4} {r.uavs:>5} {r.zone_m:>4g}m {r.zones:>5} | {r.tick_p50_ms:>6.1f}ms "
             f"{r.tick_p99_ms:>5.1f}ms {r.step_p50_ms:>5.1f}ms | {r.uavs_per_instance:>9.0f} "
             f"{r.zones_per_instance:>10.1f} | "
             f"{r.handoffs_per_s:>10.1f} | {r.delivery_p50_ms:>10.1f}ms {r.delivery_p99_ms:>5.1f}ms | "
             f"{r.overlaps}")  # fmt: skip
    if plot is not None:
        _plot(rows, plot)
        echo(f"cluster: wrote {plot} and {plot.with_suffix('.csv')}")
    return rows


def _plot(rows: list[ClusterRow], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    with path.with_suffix(".csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(asdict(rows[0])))
        w.writeheader()
        w.writerows(asdict(r) for r in rows)
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    one = [r for r in rows if r.instances == 1 and r.zone_m == 40.0]
    a.loglog([r.uavs / r.zones for r in one], [r.tick_p50_ms for r in one], "o-", label="tick p50")
    a.loglog([r.uavs / r.zones for r in one], [r.step_p50_ms for r in one], "s--", label="engine p50")
    a.set_xlabel("UAVs per zone (one instance, 16 zones of 40 m)")
    a.set_ylabel("work per tick (ms)")
    a.legend()
    a.grid(True, which="both", alpha=0.3)
    sweep = sorted(
        (r for r in rows if r.instances == 1 and r.uavs == 200), key=lambda r: r.zones_per_instance
    )
    b.loglog([r.zones_per_instance for r in sweep], [r.tick_p50_ms for r in sweep], "o-",
             label="1 instance, 200 UAVs")  # fmt: skip
    for r in (r for r in rows if r.instances > 1):
        b.loglog(
            [r.zones_per_instance], [r.tick_p50_ms], "s", label=f"{r.instances} instances, {r.uavs} UAVs"
        )
    b.set_xlabel("zones per instance")
    b.set_ylabel("work per tick, busiest instance (ms)")
    b.legend()
    b.grid(True, which="both", alpha=0.3)
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    for ax in (a, b):  # (plain numbers at 1, 2, 5 × 10ⁿ on the log axes)
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
            axis.set_major_formatter(ScalarFormatter())
            axis.set_minor_formatter(NullFormatter())
    fig.suptitle("pharos bench cluster: a zoned airspace's tick cost")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
