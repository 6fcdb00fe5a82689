"""``pharos bench failover``: zone-node instances on a Redis (or a local Redis Cluster) of their
own, a fleet in this process, and one instance that fails: killed (SIGKILL), or paused (SIGSTOP)
past its TTL and woken up (SIGCONT).

The fleet keeps to its leases (each UAV is at the target of the newest lease it got by the end of
the step), reports every tick into the inbox of the zone it is in, and is given a new destination
on arrival. It prints the takeover time (from the fault until the owner key of every zone of the
failed instance names another, polled every tick), the overlapping leases (an independent check of every lease
received, pairwise among those valid at the same time), the UAVs lost (no lease in the last second),
the leases missed per UAV over the failure, and whether every zone's lease log holds each tick once.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from uuid import uuid4

import numpy as np

from airspace.leases import Tiling
from airspace.leases.check import shared_cells
from service.runtime import load_world
from service.store.zones import RedisZones
from service.zone_node import leases_channel

from .processes import MAP, ROOT
from .redis_cluster import throwaway_redis

MODEL = ROOT / "models" / "pharos-mappo.onnx"


@dataclass
class FailoverReport:
    nodes: int
    uavs: int
    fault: str
    store: str
    victim: str = ""
    victim_zones: list[str] = field(default_factory=list)
    takeover_s: float = math.nan
    overlaps: int = 0
    lost: list[str] = field(default_factory=list)
    missed: dict[str, int] = field(default_factory=dict)
    twice_logged: list[str] = field(default_factory=list)
    #: zones whose lease log misses a tick between its first and last (a takeover logs the ticks
    #: nobody ticked as empty entries)
    gaps_logged: list[str] = field(default_factory=list)
    leases: int = 0
    gave_up: bool = False
    log: list[str] = field(default_factory=list)
    events: list[str] = field(default_factory=list)

    def failures(self) -> list[str]:
        out = []
        if math.isnan(self.takeover_s):
            out.append("the failed instance's zones were not taken over")
        if self.overlaps:
            out.append(f"{self.overlaps} overlapping leases")
        if self.lost:
            out.append(f"{len(self.lost)} UAVs lost")
        if self.twice_logged:
            out.append(f"zones with a tick logged twice: {self.twice_logged}")
        if self.gaps_logged:
            out.append(f"zones whose lease log misses ticks: {self.gaps_logged}")
        if self.fault == "pause" and not self.gave_up:
            out.append("the woken instance did not give its zones up")
        return out


class Fleet:
    """UAVs that follow their leases, with an independent overlap check."""

    def __init__(self, world, tiling: Tiling, store: RedisZones, n: int, seed: int):
        self.world, self.tiling, self.store = world, tiling, store
        rng = np.random.default_rng(seed)
        c = world.cell_centre(world.key_to_index(world.destination_keys))
        pool = world.destination_keys[(c[:, 2] > 18) & (c[:, 2] < 30)]
        picks = world.key_to_index(rng.choice(pool, 6 * n, replace=False))
        self.spare = [world.cell_centre(p).tolist() for p in picks[2 * n :]]
        self.dest = {f"u{i}": world.cell_centre(picks[n + i]).tolist() for i in range(n)}
        self.pos = {f"u{i}": world.cell_centre(picks[i]).tolist() for i in range(n)}
        self.leases: dict[str, list[dict]] = {u: [] for u in self.pos}
        self.last_at: dict[str, float] = {}
        self.inbox: list[tuple[float, str]] = []  # (when it arrived, a tick's leases message)
        #: called with each lease taken and when it arrived (the cluster bench's delivery times)
        self.on_lease = lambda lease, at: None
        self.lock = threading.Lock()
        self.overlaps = 0
        self.count = 0
        #: from the fault on: each UAV's first lease after it (unix s)
        self.fault_at: float | None = None
        self.first_after: dict[str, float] = {}

    def post(self, messages: list[tuple[list[float], dict]]) -> None:
        by_zone: dict[str, list[str]] = {}
        for position, m in messages:
            z = int(self.tiling.zone_of_cells(self.world.cell_index(np.asarray(position))))
            by_zone.setdefault(self.tiling.name(z), []).append(json.dumps(m))
        for zone, texts in by_zone.items():
            self.store.post(zone, texts)

    def register(self) -> None:
        self.post([(p, {"type": "register", "id": u, "position": p, "destination": self.dest[u]})
                   for u, p in self.pos.items()])  # fmt: skip

    def take(self, now: float) -> None:
        """The leases received since the last call: each UAV flies the newest."""
        with self.lock:
            got, self.inbox = self.inbox, []
        arrived = []
        for at, payload in got:
            for lease in json.loads(payload)["leases"]:
                uav = lease["uav_id"]
                held = self.leases[uav]
                if held and held[-1]["version"] >= lease["version"]:
                    continue
                self.leases[uav] = [*held[-1:], lease]
                self.pos[uav] = lease["target"]
                self.last_at[uav] = now
                self.count += 1
                self.on_lease(lease, at)
                if self.fault_at is not None and lease["issued_at"] > self.fault_at:
                    self.first_after.setdefault(uav, now)
                if np.allclose(lease["target"], self.dest[uav]):
                    self.dest[uav] = self.spare.pop()
                    arrived.append(
                        (lease["target"], {"type": "destination", "id": uav, "position": self.dest[uav]})
                    )
        self.post(arrived)
        self.check(now)

    def report(self, now: float) -> None:
        self.post([(p, {"type": "telemetry", "id": u, "position": p, "velocity": [0.0, 0.0, 0.0], "t": now,
                        "lease_version": self.leases[u][-1]["version"]})
                   for u, p in self.pos.items() if self.leases[u]])  # fmt: skip

    def check(self, now: float) -> None:
        """Counts the cells that leases of two UAVs valid now both cover."""
        self.overlaps += len(shared_cells(self.world, self.leases, now))


def _listen(store: RedisZones, channel: str, fleet: Fleet, stop: threading.Event) -> None:
    pubsub = store.client.pubsub()
    pubsub.subscribe(channel)
    try:
        while not stop.is_set():
            m = pubsub.get_message(timeout=0.05)
            if m is not None and m["type"] == "message":
                data = m["data"].decode() if isinstance(m["data"], bytes) else m["data"]
                with fleet.lock:
                    fleet.inbox.append((time.time(), data))
    finally:
        with contextlib.suppress(Exception):
            pubsub.close()


def _start_nodes(url: str, n: int, prefix: str, ttl_ms: int, zone_size: float, workdir: Path) -> list:
    nodes = []
    for k in range(n):
        out = open(workdir / f"node{k}.log", "w")  # noqa: SIM115  (closed with the process)
        cmd = [sys.executable, "-m", "pharos.cli", "zone-node", "--redis-url", url, "--instance", f"i{k}",
               "--zone-size", str(zone_size), "--ttl-ms", str(ttl_ms), "--prefix", prefix,
               "--map", str(MAP), "--model", str(MODEL)]  # fmt: skip
        nodes.append((subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, text=True), out))
    return nodes


@dataclass
class Airspace:
    """Zone-node instances on a store of their own, with a fleet flying (``zoned_airspace``)."""

    world: object
    tiling: Tiling
    store: RedisZones
    fleet: Fleet
    procs: list
    workdir: Path
    names: list[str]

    def stop_nodes(self) -> None:
        """SIGTERM every instance (SIGCONT first: a paused one must run to stop), and wait."""
        for p, _ in self.procs:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGCONT)
                p.terminate()
        for p, out in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
            out.close()

    def log(self, k: int) -> list[str]:
        return (self.workdir / f"node{k}.log").read_text().splitlines()


@contextlib.contextmanager
def zoned_airspace(nodes: int, uavs: int, cluster: bool, ttl_ms: int, zone_size: float, seed: int):
    """Start a Redis (or a local 3-master Cluster), ``nodes`` zone-node instances on it and a
    fleet of ``uavs``; yield once every zone is held and every UAV has a lease; stop it all."""
    world = load_world(MAP)
    tiling = Tiling(world, zone_size)
    prefix = f"bench-{uuid4().hex[:8]}:"
    with tempfile.TemporaryDirectory(prefix="pharos-zones-") as tmp, contextlib.ExitStack() as stack:
        workdir = Path(tmp)
        url = throwaway_redis(stack, workdir, cluster)
        store = RedisZones.from_url(url, prefix)
        fleet = Fleet(world, tiling, store, uavs, seed)
        stop = threading.Event()
        listener = threading.Thread(
            target=_listen, args=(store, leases_channel(prefix), fleet, stop), daemon=True
        )
        listener.start()
        stack.callback(lambda: (stop.set(), listener.join(5)))
        names = [tiling.name(z) for z in range(tiling.count)]
        procs = _start_nodes(url, nodes, prefix, ttl_ms, zone_size, workdir)
        air = Airspace(world, tiling, store, fleet, procs, workdir, names)
        stack.callback(air.stop_nodes)
        deadline = time.monotonic() + 60
        while not all(store.owners(names).values()):
            if time.monotonic() > deadline:
                raise RuntimeError(
                    "the zone-nodes did not take every zone within 60 s:\n" + _tails(workdir, nodes)
                )
            time.sleep(0.1)
        fleet.register()
        t0 = time.time()
        while len(fleet.last_at) < uavs:
            if time.time() - t0 > 30:
                raise RuntimeError(f"only {len(fleet.last_at)} of {uavs} UAVs got a lease in 30 s")
            fleet.take(time.time())
            fleet.report(time.time())
            time.sleep(0.1)
        yield air


def run_failover_benchmark(
    nodes: int = 3,
    uavs: int = 60,
    seconds: float = 15.0,
    fault_at: float = 5.0,
    fault: str = "kill",
    pause_s: float = 2.0,
    cluster: bool = False,
    ttl_ms: int = 500,
    zone_size: float = 40.0,
    seed: int = 1,
    lost_after_s: float = 1.0,
    echo=print,
) -> FailoverReport:
    """Run it (see the module docstring); a UAV is lost if no lease reached it in the run's last
    ``lost_after_s`` seconds."""
    if fault not in ("kill", "pause"):
        raise ValueError(f"fault is kill or pause, got {fault!r}")
    if nodes < 2:
        raise ValueError("a failover needs at least 2 instances")
    report = FailoverReport(nodes, uavs, fault, "Redis Cluster (3 masters)" if cluster else "Redis")
    echo(f"failover: {nodes} zone-nodes on {report.store}, {uavs} UAVs, zones of {zone_size:g} m, "
         f"TTL {ttl_ms} ms, fault: {fault}")  # fmt: skip
    with zoned_airspace(nodes, uavs, cluster, ttl_ms, zone_size, seed) as air:
        world, tiling, store, fleet, procs, names = (
            air.world,
            air.tiling,
            air.store,
            air.fleet,
            air.procs,
            air.names,
        )
        start = time.time()
        faulted = taken = None
        victim_uavs: set[str] = set()
        before: dict[str, float] = {}
        while time.time() - start < seconds:
            now = time.time()
            fleet.take(now)
            fleet.report(now)
            if faulted is None and now - start >= fault_at:
                owners = store.owners(names)
                counts: dict[str, list[str]] = {}
                for z, o in owners.items():
                    if o is not None:
                        counts.setdefault(o.instance, []).append(z)
                report.victim, report.victim_zones = max(counts.items(), key=lambda kv: len(kv[1]))
                k = int(report.victim[1:])
                victim_uavs = {u for u, p in fleet.pos.items()
                               if tiling.name(int(tiling.zone_of_cells(world.cell_index(np.asarray(p)))))
                               in report.victim_zones}  # fmt: skip
                before = dict(fleet.last_at)
                fleet.fault_at = now
                procs[k][0].send_signal(signal.SIGKILL if fault == "kill" else signal.SIGSTOP)
                faulted = now
                echo(f"failover: {fault} {report.victim} (zones {', '.join(report.victim_zones)}) at "
                     f"{now - start:.1f} s, {len(victim_uavs)} UAVs in them")  # fmt: skip
            if faulted is not None and taken is None:
                owners = store.owners(report.victim_zones)
                if all(o is not None and o.instance != report.victim for o in owners.values()):
                    taken = time.time()
                    report.takeover_s = taken - faulted
            if (
                fault == "pause"
                and faulted is not None
                and now - faulted >= pause_s
                and procs[k][0].poll() is None
            ):
                procs[k][0].send_signal(signal.SIGCONT)
                fault = "pause (woken)"
            time.sleep(max(0.0, 0.1 - (time.time() - now)))
        end = time.time()
        fleet.take(end)
        report.fault = "pause" if fault.startswith("pause") else fault
        report.overlaps = fleet.overlaps
        report.leases = fleet.count
        report.lost = sorted(u for u in fleet.pos if end - fleet.last_at.get(u, 0.0) > lost_after_s)
        for u in report.lost[:5]:  # where it is, and which zone's state has it
            zone = tiling.name(int(tiling.zone_of_cells(world.cell_index(np.asarray(fleet.pos[u])))))
            stored = [(z, json.loads(store.zone_leases(z)[u])["version"], store.owners([z])[z])
                      for z in names if u in store.zone_leases(z)]  # fmt: skip
            echo(f"  lost: {u} at {fleet.pos[u]} (zone {zone}), stored in {stored or 'no zone'}, "
                 f"last lease {fleet.leases[u][-1] if fleet.leases[u] else None}")  # fmt: skip
        for u in victim_uavs:  # the wait for a lease over the failure, in ticks
            gap = fleet.first_after.get(u, end) - before.get(u, faulted)
            report.missed[u] = max(0, round(gap / 0.1) - 1)
        for z in names:
            ticks = [t for t, _ in store.zone_log(z, count=100_000)]
            if len(ticks) != len(set(ticks)) or ticks != sorted(ticks):
                report.twice_logged.append(z)
            elif ticks and ticks != list(range(ticks[0], ticks[-1] + 1)):
                report.gaps_logged.append(z)
        air.stop_nodes()
        if report.victim:
            report.log = air.log(int(report.victim[1:]))
        report.gave_up = any("gave up zones" in line for line in report.log)
        for k in range(nodes):
            for line in air.log(k):
                if line.startswith("zone-node") and (
                    "took" in line or "gave up" in line or "stopped" in line
                ):
                    report.events.append(line)
        _print(report, echo)
        return report


def _tails(workdir: Path, n: int) -> str:
    return "\n".join(f"node{k}: " + (workdir / f"node{k}.log").read_text()[-600:] for k in range(n))


def _print(r: FailoverReport, echo) -> None:
    missed = sorted(r.missed.values())
    logs = "each tick once, none missing"
    if r.twice_logged or r.gaps_logged:
        logs = f"ticks twice in {r.twice_logged or '—'}, ticks missing in {r.gaps_logged or '—'}"
    echo(f"  takeover            {r.takeover_s * 1000:7.0f} ms (from the fault to every zone of {r.victim} "
         "held by another)")  # fmt: skip
    echo(f"  overlapping leases  {r.overlaps:7d}")
    echo(f"  UAVs lost           {len(r.lost):7d}   {', '.join(r.lost[:5])}")
    if missed:
        echo(f"  leases missed       {np.median(missed):7.0f} median, {missed[-1]} max, per UAV in the "
             f"failed zones ({len(missed)})")  # fmt: skip
    echo(f"  leases received     {r.leases:7d}")
    echo(f"  lease logs          {logs}")
    if r.fault == "pause":
        echo(f"  woken instance      {'gave its zones up' if r.gave_up else 'did NOT give its zones up'}")
    for f in r.failures():
        echo(f"  FAILED: {f}")
    if r.failures():
        echo("  the instances said:")
        for line in r.events:
            echo(f"    {line}")
