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
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
from redis.exceptions import RedisClusterException, RedisError

from airspace.leases import Tiling
from airspace.policy import load_policy

from .engine import Engine, EngineError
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


def airspace_channel(prefix: str) -> str:
    """Where each instance publishes, per tick, the operator rows of its UAVs (``ZoneNode``)."""
    return f"{prefix}airspace"


class ZoneNode:
    """One instance's tick loop on a zoned airspace: ``pharos zone-node`` runs it in its main
    thread, ``pharos serve --zone-size`` in a thread of its own beside the HTTP service. Each tick
    it runs the ``ZoneOwner`` and publishes the leases it may send on ``<prefix>leases``; with
    ``rows``, also its UAVs' operator rows (``Engine.uav_columns``) on ``<prefix>airspace``, from
    which every instance serves the whole airspace to operators."""

    def __init__(
        self,
        owner: ZoneOwner,
        store: RedisZones,
        *,
        prefix: str,
        tick_ms: float,
        rows: bool = False,
        echo=print,
    ):
        self.owner, self.store, self.echo, self.rows = owner, store, echo, rows
        self.instance, self.tiling = owner.instance, owner.tiling
        self.channel, self.rows_channel = leases_channel(prefix), airspace_channel(prefix)
        self.period = tick_ms / 1000.0
        #: since when the store fails (unix s; None: it answers), and how
        self.failing: float | None = None
        self.error = ""
        self.ticks = self.late = 0
        self.worst = 0.0
        self.last_tick = -1
        self.last_tick_at = 0.0
        self.last_tick_ms = self.last_step_ms = 0.0
        #: the last minute's tick durations (ms), for the live percentiles
        self.recent_ms: deque[float] = deque(maxlen=int(60_000 / tick_ms))
        self.took_ms: list[float] = []  # each tick's work (its sleep not counted), and the engine's part
        self.step_ms: list[float] = []
        self.held: list[int] = []
        #: work for the engine handed over by other threads (pedestrians heard by the service):
        #: each ``job(engine)`` runs at the start of the next tick, in this thread
        self.jobs: deque[Callable[[Engine], None]] = deque()

    def run(self, stopped) -> None:
        """Tick until ``stopped()``, then give the zones up (so others take them at once)."""
        while not stopped():
            self.step()
        self.release()

    def step(self) -> None:
        """Sleep to the next tick, run it and publish what it may send."""
        owner, tiling, echo, period = self.owner, self.tiling, self.echo, self.period
        now = time.time()
        tick = airspace_tick(now, period)
        time.sleep(max(0.0, TICK_EPOCH + (tick + 1) * period - now))
        now = time.time()
        tick = airspace_tick(now, period)
        self.ticks += 1
        while self.jobs:  # (one that fails is logged: it must not end the ticks of every instance)
            try:
                self.jobs.popleft()(owner.engine)
            except EngineError as exc:
                log.warning("zone-node %s: %s", self.instance, exc.message)
            except Exception:
                log.exception("zone-node %s: a change for the engine failed", self.instance)
        try:
            out = owner.tick(now, tick)
            head = '{"instance":' + json.dumps(self.instance) + ',"tick":' + str(tick)
            # (two publishes, not a pipeline: a cluster's pipeline routes by key, and these have none)
            if out.sent:
                texts = ",".join(text for _, text in out.sent)
                self.store.client.publish(self.channel, head + ',"leases":[' + texts + "]}")
            if self.rows and out.result is not None and not out.lost:  # (its commits went through)
                self.store.client.publish(self.rows_channel, self._rows(head, now))
        except StoreError as exc:
            if self.failing is None:
                echo(f"zone-node {self.instance}: the store fails ({exc}); trying on every tick")
                self.failing, self.error = now, str(exc)
            return
        except (RedisError, RedisClusterException) as exc:  # (a publish: not fenced, the leases are stored)
            if self.failing is None:
                echo(f"zone-node {self.instance}: publishing the leases failed ({exc}); trying on every tick")
                self.failing, self.error = now, str(exc)
            return
        if self.failing is not None:
            echo(f"zone-node {self.instance}: the store answers again after {now - self.failing:.1f} s")
            self.failing = None
        took = time.time() - now
        self.worst = max(self.worst, took)
        if took > period:
            self.late += 1
        self.last_tick, self.last_tick_at, self.last_tick_ms = tick, now, took * 1000
        if out.result is not None:
            self.last_step_ms = out.result.compute_ms
            self.recent_ms.append(took * 1000)
            self.took_ms.append(took * 1000)
            self.step_ms.append(out.result.compute_ms)
            self.held.append(len(out.result.uav_ids))
            if len(self.took_ms) > 100_000:  # (a long run: the newest half)
                for kept in (self.took_ms, self.step_ms, self.held):
                    del kept[:50_000]
        names = [tiling.name(z) for z in out.taken]
        if names:
            echo(f"zone-node {self.instance}: took zones {', '.join(names)} (tick {tick})")
        if out.lost:
            lost = ", ".join(tiling.name(z) for z in out.lost)
            echo(f"zone-node {self.instance}: gave up zones {lost}: another holds them (tick {tick})")
        sys.stdout.flush()

    def _rows(self, head: str, now: float) -> str:
        """The operator rows of every UAV this instance holds, as the stream's columns."""
        e = self.owner.engine
        ids = list(e.slot_of)
        slots = np.fromiter(e.slot_of.values(), dtype=np.int64, count=len(ids))
        m, state, kind = e.uav_columns(slots, now)
        zones = [self.tiling.name(z) for z in sorted(self.owner.tokens)]
        rows = json.dumps(m.tolist(), separators=(",", ":")).replace("NaN", "null")
        metrics = {
            "uavs": len(ids), "conflicts": e.conflicts, "conflicts_total": e.conflicts_total,
            "violations_total": e.violations_total, "telemetry_total": e.telemetry_total,
            "telemetry_rejected": e.telemetry_rejected, "tick_ms": round(self.last_tick_ms, 3),
            "handoffs": e.zones.handoffs_total if e.zones else 0,
            "inbox_dropped": self.owner.messages_dropped, "humans": len(e.humans),
            "constraints": len(e.constraint_book.active(now)) if e.constraint_book is not None else 0,
            "human_fear": round(e.hf, 6), "human_fear_avg": round(e.window.mean_fear(), 6),
        }  # fmt: skip
        head_rest = {"time": round(now, 3), "zones": zones, "metrics": metrics}
        rest = json.dumps(head_rest | {"ids": ids, "state": state, "kind": kind}, separators=(",", ":"))
        return head + "," + rest[1:-1] + ',"rows":' + rows + "}"

    def release(self) -> None:
        """Give every zone up (the others take them at their next tick)."""
        for z, token in list(self.owner.tokens.items()):
            try:
                self.store.release(self.tiling.name(z), self.instance, token)
            except StoreError:
                break

    def stats(self) -> dict:
        owner = self.owner
        return {
            "instance": self.instance, "ticks": self.ticks, "late": self.late, "zones": len(owner.tokens),
            "tick_ms": _percentiles(self.took_ms), "step_ms": _percentiles(self.step_ms),
            "uavs": _percentiles(self.held),
            "handoffs": owner.engine.zones.handoffs_total if owner.engine.zones else 0,
            "messages": owner.messages_total, "rejected": owner.messages_rejected,
            "dropped": owner.messages_dropped,
        }  # fmt: skip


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
    node = ZoneNode(owner, store, prefix=prefix, tick_ms=tick_ms, echo=echo)
    stop = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.append(True))
    echo(f"zone-node {instance}: {tiling.count} zones of {tiling.metres:g} m, TTL {ttl_ms} ms, ticking")
    node.run(lambda: bool(stop))
    echo(f"zone-node {instance}: stopped after {node.ticks} ticks ({node.late} longer than a period, the "
         f"longest {node.worst * 1000:.0f} ms), its zones released")  # fmt: skip
    echo("zone-node-stats " + json.dumps(node.stats()))
