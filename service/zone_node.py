"""``pharos zone-node``: one instance ticking its share of a zoned airspace on a Redis (single or
Cluster), at the airspace's tick rate, without the HTTP service.

Several run side by side, each a ``ZoneOwner``: what arrives for a UAV goes into the inbox of the
zone it is in (``ZoneStore.post``), the zone's owner reads it, ticks, commits, and publishes the
leases it may send on ``<prefix>leases`` (one message per tick: ``{"instance", "tick", "leases"}``),
where whoever talks to the UAVs picks them up. Kill one: its zones lapse after ``ttl_ms`` and the
others take them. ``pharos bench failover`` runs a fleet against several and kills one.

Ticks are numbered alike by every instance: periods since ``TICK_EPOCH`` on the wall clock (the
instances' clocks must agree, as they must for the leases' times anyway).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import signal
import sys
import time
from pathlib import Path

from airspace.leases import Tiling
from airspace.policy import load_policy

from .runtime import load_world
from .store.base import StoreError
from .store.zones import RedisZones
from .zone_owner import ZoneOwner

log = logging.getLogger("pharos.zones")

#: tick 0 of a zoned airspace: 2026-01-01T00:00:00Z (ticks fit 31 bits for 6 years at 10 Hz,
#: which the lease versions need: ``tick << 32 | zone << 20 | count``)
TICK_EPOCH = 1_767_225_600.0


def airspace_tick(now: float, period: float) -> int:
    return int(math.floor((now - TICK_EPOCH) / period + 1e-6))


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    ordered = sorted(values)
    p50, p99 = (ordered[min(len(ordered) - 1, int(q * len(ordered)))] for q in (0.5, 0.99))
    return {"p50": round(p50, 3), "p99": round(p99, 3), "max": round(ordered[-1], 3)}


def leases_channel(prefix: str) -> str:
    return f"{prefix}leases"


def agree(store, map_path: Path, world, tiling: Tiling, tick_ms: float) -> None:
    """Every instance of one airspace must tick the same map, zones and period (the boundary
    rule reads the tick before only: ``lease_ticks`` 2). The first one to start records its
    settings in the store; a later one that differs refuses to start, naming what differs."""
    ours = {
        "map": hashlib.sha256(Path(map_path).read_bytes()).hexdigest()[:16], "cell": world.cell,
        "zone_size": tiling.metres, "tick_ms": float(tick_ms), "lease_ticks": 2,
    }  # fmt: skip
    theirs = json.loads(store.settle("airspace", json.dumps(ours, sort_keys=True)))
    differ = [f"{k} {theirs.get(k)!r} there, {v!r} here" for k, v in ours.items() if theirs.get(k) != v]
    if differ:
        raise SystemExit(
            "zone-node: this airspace's instances run other settings (" + "; ".join(differ) + "): "
            "start it with theirs, or use another --prefix"
        )


def run_node(
    redis_url: str,
    instance: str,
    *,
    map_path: Path,
    model: Path,
    zone_size: float,
    ttl_ms: int = 500,
    share: int | None = None,
    prefix: str = "pharos:",
    tick_ms: float = 100.0,
    echo=print,
) -> None:
    """Tick until SIGTERM or SIGINT, then give the zones up (so others take them at once)."""
    world = load_world(map_path)
    tiling = Tiling(world, zone_size)
    store = RedisZones.from_url(redis_url, prefix, timeout=min(0.5, ttl_ms / 2000))
    agree(store, map_path, world, tiling, tick_ms)
    owner = ZoneOwner(instance, world, load_policy(model), tiling, store, ttl_ms=ttl_ms, share=share)
    channel = leases_channel(prefix)
    stop = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.append(True))
    period = tick_ms / 1000.0
    echo(f"zone-node {instance}: {tiling.count} zones of {tiling.metres:g} m, TTL {ttl_ms} ms, ticking")
    failing = None
    ticks = late = 0
    worst = 0.0
    took_ms: list[float] = []  # each tick's work (its sleep not counted), and the engine's part
    step_ms: list[float] = []
    held: list[int] = []
    while not stop:
        now = time.time()
        tick = airspace_tick(now, period)
        time.sleep(max(0.0, TICK_EPOCH + (tick + 1) * period - now))
        now = time.time()
        tick = airspace_tick(now, period)
        ticks += 1
        try:
            out = owner.tick(now, tick)
            if out.sent:
                texts = ",".join(text for _, text in out.sent)
                head = '{"instance":' + json.dumps(instance) + ',"tick":' + str(tick)
                store.client.publish(channel, head + ',"leases":[' + texts + "]}")
        except StoreError as exc:
            if failing is None:
                echo(f"zone-node {instance}: the store fails ({exc}); trying on every tick")
                failing = now
            continue
        if failing is not None:
            echo(f"zone-node {instance}: the store answers again after {now - failing:.1f} s")
            failing = None
        took = time.time() - now
        worst = max(worst, took)
        if took > period:
            late += 1
        if out.result is not None:
            took_ms.append(took * 1000)
            step_ms.append(out.result.compute_ms)
            held.append(len(out.result.uav_ids))
        names = [tiling.name(z) for z in out.taken]
        if names:
            echo(f"zone-node {instance}: took zones {', '.join(names)} (tick {tick})")
        if out.lost:
            lost = ", ".join(tiling.name(z) for z in out.lost)
            echo(f"zone-node {instance}: gave up zones {lost}: another instance holds them (tick {tick})")
        sys.stdout.flush()
    for z, token in list(owner.tokens.items()):
        try:
            store.release(tiling.name(z), instance, token)
        except StoreError:
            break
    echo(f"zone-node {instance}: stopped after {ticks} ticks ({late} longer than a period, the longest "
         f"{worst * 1000:.0f} ms), its zones released")  # fmt: skip
    stats = {
        "instance": instance, "ticks": ticks, "late": late, "zones": len(owner.tokens),
        "tick_ms": _percentiles(took_ms), "step_ms": _percentiles(step_ms), "uavs": _percentiles(held),
        "handoffs": owner.engine.zones.handoffs_total if owner.engine.zones else 0,
        "messages": owner.messages_total, "rejected": owner.messages_rejected,
        "dropped": owner.messages_dropped,
    }  # fmt: skip
    echo("zone-node-stats " + json.dumps(stats))
