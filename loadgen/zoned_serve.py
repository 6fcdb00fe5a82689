"""``pharos bench zoned-serve``: ``pharos serve --zone-size`` instances on a Redis of their own, a
fleet of UAVs on WebSockets and an operator, over loopback.

Each UAV registers through one instance and keeps its socket on another one (round robin), so
most of its leases reach it from an instance that does not tick its zone: through its zone's
inbox, the owner's tick and ``<prefix>leases``. It flies every lease it gets, reports each with
its version, and takes a new destination on arrival. Optionally one instance is killed (SIGKILL):
the UAVs on its sockets connect to the next instance, the others take its zones over.

Printed: lease delivery (issue → received) p50/p99, split by whether the UAV's socket is on the
instance that ticks its zone; the takeover (kill → first lease issued in a zone the victim held);
overlapping leases (an independent check, ``shared_cells``); UAVs lost (no lease in the last
``lost_after_s``); leases missed per UAV (ticks without one, after its first), before and after
the kill (the first ``WARMUP_S`` left out)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import secrets
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import websockets

from airspace.leases.check import shared_cells
from airspace.world import World
from service.runtime import load_world

from .processes import MAP, ServerProcess
from .redis_cluster import throwaway_redis

ADMIN = "bench-admin-" + secrets.token_hex(8)
#: the first seconds of flight are left out of the delivery and missed-lease figures
WARMUP_S = 2.0


@dataclass
class ZonedServeReport:
    instances: int
    uavs: int
    seconds: float
    leases: int = 0
    same_ms: list[float] = field(default_factory=list)
    """Delivery of leases to sockets on the instance that ticks the UAV's zone (before any kill)."""
    other_ms: list[float] = field(default_factory=list)
    """Delivery to sockets on another instance (inbox → owner → lease channel → this one)."""
    after_ms: list[float] = field(default_factory=list)
    """Delivery after the kill (every socket on a survivor)."""
    overlaps: int = 0
    lost: list[str] = field(default_factory=list)
    missed: dict[str, int] = field(default_factory=dict)
    """Per UAV: ticks without a lease, after ``WARMUP_S`` and before the kill."""
    missed_after: dict[str, int] = field(default_factory=dict)
    """The same from the kill on, for the UAVs in the zones of the instance killed."""
    missed_after_elsewhere: dict[str, int] = field(default_factory=dict)
    """The same for the others (their socket may have been on the instance killed)."""
    killed: str | None = None
    victim_zones: list[str] = field(default_factory=list)
    takeover_s: float | None = None
    operator_frames: int = 0
    operator_uavs: int = 0
    unowned_seen: list[str] = field(default_factory=list)
    #: per instance alive at the end: (resident MB, proportional set MB: shared pages divided
    #: among the processes that map them, so the instances' sum is what they take together)
    memory: dict[str, tuple[float, float]] = field(default_factory=dict)
    #: per instance alive at the end: its ticks' p50 and p99 (ms), ticks longer than a period,
    #: zones held
    ticks: dict[str, tuple[float, float, int, int]] = field(default_factory=dict)
    silent_seen: list[str] = field(default_factory=list)
    log: list[str] = field(default_factory=list)

    def failures(self) -> list[str]:
        bad = []
        if self.overlaps:
            bad.append(f"{self.overlaps} cells covered by the valid leases of two UAVs")
        if self.lost:
            bad.append(f"UAVs without a lease at the end: {', '.join(self.lost)}")
        if self.killed and self.takeover_s is None:
            bad.append(f"nobody took over the zones of {self.killed}")
        if self.operator_uavs < self.uavs:
            bad.append(f"the operator stream showed {self.operator_uavs} of {self.uavs} UAVs")
        return bad


class SocketUav:
    """One UAV on a socket to one of the instances (the next one, should its instance go)."""

    def __init__(self, uid: str, token: str, start: list[float], urls: list[str], first: int) -> None:
        self.id, self.token, self.urls, self.at = uid, token, urls, first
        self.pos = start
        self.leases: list[dict] = []
        self.received: list[tuple[float, dict, str]] = []  # (when, lease, the socket's instance)
        self.dest: list[float] | None = None
        self.dead: set[str] = set()

    async def fly(self, stop: asyncio.Event, on_lease) -> None:
        while not stop.is_set():
            url = self.urls[self.at % len(self.urls)]
            if url in self.dead:
                self.at += 1
                continue
            ws_url = url.replace("http://", "ws://") + f"/v1/uavs/{self.id}/ws?access_token={self.token}"
            try:
                async with websockets.connect(ws_url, open_timeout=5) as ws:
                    await ws.send(json.dumps({"position": self.pos, "velocity": [0, 0, 0]}))
                    while not stop.is_set():
                        try:
                            text = await asyncio.wait_for(ws.recv(), 0.5)
                        except TimeoutError:
                            continue
                        msg = json.loads(text)
                        if msg.get("type") != "lease":
                            continue
                        if self.leases and msg["version"] <= self.leases[-1]["version"]:
                            continue
                        self.leases = [*self.leases[-1:], msg]
                        self.pos = msg["target"]
                        self.received.append((time.time(), msg, url))
                        await on_lease(self, msg)
                        await ws.send(json.dumps({"position": self.pos, "velocity": [0, 0, 0],
                                                  "lease_version": msg["version"]}))  # fmt: skip
            except (TimeoutError, OSError, websockets.WebSocketException):
                self.at += 1  # (its instance went: the next one)
                await asyncio.sleep(0.2)


def _cells_at(world: World, rng: np.random.Generator, n: int) -> list[list[float]]:
    """``n`` different free cells' centres between 18 and 30 m up (drawn in samples: a city has
    10^8 free cells, too many to take the centres of all)."""
    keys, picked = world.destination_keys, {}
    while len(picked) < n:
        sample = keys[rng.integers(0, len(keys), 16 * n)]
        c = world.cell_centre(world.key_to_index(sample))
        for key, centre in zip(sample.tolist(), c.tolist(), strict=True):
            if 18 < centre[2] < 30 and len(picked) < n:
                picked.setdefault(key, centre)
    return list(picked.values())


async def _zones(client: httpx.AsyncClient, url: str) -> dict[str, str | None]:
    r = await client.get(url + "/v1/zones", timeout=5)
    r.raise_for_status()
    return {z["zone"]: z["owner"] for z in r.json()}


async def _operator(url: str, report: ZonedServeReport, stop: asyncio.Event) -> None:
    """An operator socket: counts frames and the UAVs of the view they build."""
    ws_url = url.replace("http://", "ws://") + f"/v1/airspace/ws?access_token={ADMIN}"
    ids: set[str] = set()
    with contextlib.suppress(OSError, websockets.WebSocketException):
        async with websockets.connect(ws_url, open_timeout=5, max_size=2**24) as ws:
            while not stop.is_set():
                try:
                    frame = json.loads(await asyncio.wait_for(ws.recv(), 0.5))
                except TimeoutError:
                    continue
                if frame["type"] == "snapshot":
                    ids = set(frame["uavs"]["id"])
                else:
                    ids = (ids | set(frame["uavs"]["id"])) - set(frame["removed"])
                report.operator_frames += 1
                report.operator_uavs = max(report.operator_uavs, len(ids))
                zones = frame["metrics"].get("zones") or {}
                report.unowned_seen = sorted(set(report.unowned_seen) | set(zones.get("unowned", [])))
                report.silent_seen = sorted(set(report.silent_seen) | set(zones.get("silent", {})))


async def run_zoned_serve(
    instances: int = 2,
    uavs: int = 20,
    seconds: float = 12.0,
    kill_at: float | None = None,
    ttl_ms: int = 1000,
    zone_size: float = 40.0,
    seed: int = 1,
    lost_after_s: float = 3.0,
    city: tuple[int, int, int] | None = None,
    cluster: bool = False,
    echo=print,
) -> ZonedServeReport:
    """Run it (see the module's docstring); ``kill_at``: seconds in, kill -9 the last instance;
    ``city``: on a generated street-grid city of that many metres (1 m cells) instead of the
    Helsinki block, the first instance started alone (it builds the grid cache the others map);
    ``cluster``: on a local 3-master Redis Cluster instead of one Redis."""
    report = ZonedServeReport(instances, uavs, seconds)

    def say(line: str) -> None:
        report.log.append(line)
        echo(line)

    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory(prefix="pharos-zoned-serve-") as tmp, contextlib.ExitStack() as stack:
        work = Path(tmp)
        map_path = MAP if city is None else write_city_map(work / "city.json", city, seed)
        world = load_world(map_path)
        if city is not None:
            say(f"generated a {city[0]}×{city[1]}×{city[2]} m city: {len(world.buildings)} buildings, "
                f"{world.npad:,} cells")  # fmt: skip
        url = throwaway_redis(stack, work, cluster)
        prefix = f"zs-{secrets.token_hex(4)}:"
        zoned = {"zone_size": zone_size, "zone_ttl_ms": ttl_ms, "redis_prefix": prefix, "supervise": "false",
                 "log_level": "warning"}  # fmt: skip
        servers = [
            ServerProcess(
                work, url, 100.0, ADMIN, name=f"i{k}", instance_id=f"i{k}", map_path=map_path, **zoned
            )  # fmt: skip
            for k in range(instances)
        ]
        urls = [s.url for s in servers]
        headers = {"authorization": f"Bearer {ADMIN}"}
        async with httpx.AsyncClient(headers=headers, timeout=10) as client:
            for k, s in enumerate(servers):
                started = s.start()
                stack.callback(s.stop)
                if city is not None and k == 0:  # (it builds the grids' cache: the others map it)
                    took = await s.ready(client, timeout=600) - started
                    say(f"i0 ready in {took:.1f} s")
            for s in servers:
                await s.ready(client, timeout=600 if city else 60)
            deadline = time.monotonic() + 30
            while not all((owners := await _zones(client, urls[0])).values()):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the instances did not take every zone in 30 s: {owners}")
                await asyncio.sleep(0.2)
            while True:  # (and in fair shares: the first to start holds them all for a moment)
                held = [list(owners.values()).count(s.name) for s in servers]
                if all(owners.values()) and max(held) <= -(-len(owners) // instances):
                    break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the zones not split into fair shares in 30 s: {held}")
                await asyncio.sleep(0.2)
                owners = await _zones(client, urls[0])
            say(f"{instances} instances hold {len(owners)} zones of {zone_size:g} m")
            starts, dests = _cells_at(world, rng, uavs), _cells_at(world, rng, 4 * uavs)
            fleet = []
            for k in range(uavs):
                body = {"id": f"u{k}", "position": {"position": starts[k]},
                        "destination": {"position": dests.pop()}}  # fmt: skip
                r = await client.post(urls[k % instances] + "/v1/uavs", json=body)
                r.raise_for_status()
                uav = SocketUav(f"u{k}", r.json()["token"], starts[k], urls, first=k + 1)
                uav.dest = body["destination"]["position"]
                fleet.append(uav)
            stop = asyncio.Event()
            owner_of_zone: dict[str, str | None] = dict(owners)
            url_of = {s.name: s.url for s in servers}

            async def on_lease(uav: SocketUav, lease: dict) -> None:
                at = time.time()
                report.leases += 1
                far = world.cell_index(np.asarray(lease["target"]))
                zone = _zone_name(world, zone_size, far)
                owner = owner_of_zone.get(zone)
                ms = (at - lease["issued_at"]) * 1000
                if at - t0 < WARMUP_S:
                    pass  # (the first leases: registrations and first reports all at once)
                elif report.killed:
                    report.after_ms.append(ms)
                elif owner is not None and url_of.get(owner) == uav.received[-1][2]:
                    report.same_ms.append(ms)
                else:
                    report.other_ms.append(ms)
                if np.allclose(lease["target"], uav.dest) and dests:
                    uav.dest = dests.pop()
                    live = next(u for u in urls if u not in uav.dead)
                    with contextlib.suppress(httpx.HTTPError):
                        await client.put(f"{live}/v1/uavs/{uav.id}/destination", json={"position": uav.dest})

            t0 = time.time()
            tasks = [asyncio.create_task(u.fly(stop, on_lease)) for u in fleet]
            tasks.append(asyncio.create_task(_operator(urls[0], report, stop)))  # (never the one killed)

            async def check_overlaps() -> None:
                while not stop.is_set():
                    report.overlaps += len(shared_cells(world, {u.id: u.leases for u in fleet}, time.time()))
                    await asyncio.sleep(0.05)

            async def watch_owners() -> None:
                while not stop.is_set():
                    with contextlib.suppress(httpx.HTTPError):
                        live = [u for u in urls if u not in fleet[0].dead]
                        owner_of_zone.update(await _zones(client, live[0]))
                    await asyncio.sleep(0.25)

            tasks += [asyncio.create_task(check_overlaps()), asyncio.create_task(watch_owners())]
            killed_at = None
            while time.time() - t0 < seconds:
                await asyncio.sleep(0.1)
                if kill_at is not None and killed_at is None and time.time() - t0 >= kill_at:
                    victim = servers[-1]
                    report.killed = victim.name
                    report.victim_zones = sorted(z for z, o in owner_of_zone.items() if o == victim.name)
                    for u in fleet:
                        u.dead.add(victim.url)
                    victim.kill()
                    killed_at = time.time()
                    say(
                        f"killed {victim.name} (SIGKILL), which ticked zones {', '.join(report.victim_zones)}"
                    )
            report.memory = {s.name: _memory(s.proc.pid) for s in servers if s.proc.poll() is None}
            for s in servers:  # (each instance's own ticks, the last minute)
                with contextlib.suppress(httpx.HTTPError, ValueError):
                    if s.proc.poll() is None:
                        m = (await client.get(s.url + "/v1/metrics")).json()
                        report.ticks[s.name] = (m["tick_ms_p50"], m["tick_ms_p99"], m["ticks_overrun"],
                                                len(m["zones"]["here"]))  # fmt: skip
            stop.set()
            await asyncio.gather(*tasks, return_exceptions=True)
            end = time.time()
        for u in fleet:
            if not u.received or end - u.received[-1][0] > lost_after_s:
                report.lost.append(u.id)
            before = [(lease["tick"], lease["target"]) for at, lease, _ in u.received
                      if at - t0 >= WARMUP_S and (killed_at is None or at < killed_at)]  # fmt: skip
            report.missed[u.id] = _gaps([t for t, _ in before])
            if killed_at is not None:
                after = [lease["tick"] for at, lease, _ in u.received if at >= killed_at]
                where = (
                    _zone_name(world, zone_size, world.cell_index(np.asarray(before[-1][1])))
                    if before
                    else None
                )
                into = report.missed_after if where in report.victim_zones else report.missed_after_elsewhere
                into[u.id] = _gaps([t for t, _ in before[-1:]] + after)
            if killed_at is not None:
                after = [lease["issued_at"] for _, lease, _ in u.received if lease["issued_at"] > killed_at
                         and _zone_name(world, zone_size, world.cell_index(np.asarray(lease["target"])))
                         in report.victim_zones]  # fmt: skip
                if after:
                    took = min(after) - killed_at
                    report.takeover_s = took if report.takeover_s is None else min(report.takeover_s, took)
    _print(report, say)
    return report


def write_city_map(path: Path, size: tuple[int, int, int], seed: int) -> Path:
    """A generated street-grid city (``airspace.generate.city_world``) as a ``pharos.map/1``
    file (its origin is Helsinki's: any will do), for instances to load by path."""
    from airspace.generate import city_world

    w = city_world(seed, size=size)
    doc = {
        "format": "pharos.map/1",
        "world": {
            "min": w.p_min.tolist(),
            "max": w.p_max.tolist(),
            "cell": w.cell,
            "origin": {"lat": 60.1706, "lon": 24.9476, "alt": 0.0},
        },  # fmt: skip
        "buildings": [
            {"id": f"b{i}", "min": b[0].tolist(), "max": b[1].tolist()} for i, b in enumerate(w.buildings)
        ],
        "source": {
            "command": f"pharos bench zoned-serve --city {','.join(map(str, size))} --seed {seed}",
            "generator": "airspace.generate.city_world",
        },  # fmt: skip
    }
    path.write_text(json.dumps(doc))
    return path


def _memory(pid: int) -> tuple[float, float]:
    """(resident, proportional set) MB of a process (Linux ``smaps_rollup``; 0 where unknown)."""
    found = {"Rss": 0.0, "Pss": 0.0}
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            key, _, rest = line.partition(":")
            if key in found:
                found[key] = int(rest.split()[0]) / 1024
    return round(found["Rss"], 1), round(found["Pss"], 1)


def _gaps(ticks: list[int]) -> int:
    return sum(max(0, b - a - 1) for a, b in zip(ticks, ticks[1:], strict=False))


def _zone_name(world: World, zone_size: float, cell: np.ndarray) -> str:
    size = int(round(zone_size / world.cell))
    return f"{int(cell[0]) // size}.{int(cell[1]) // size}"


def _pct(values: list[float]) -> str:
    if not values:
        return "—"
    v = sorted(values)
    return (
        f"p50 {statistics.median(v):.1f} ms, p99 {v[min(len(v) - 1, int(0.99 * len(v)))]:.1f} ms ({len(v)})"
    )


def _spread(missed: dict[str, int]) -> str:
    v = sorted(missed.values()) or [0]
    return f"median {statistics.median(v):.0f}, max {v[-1]}"


def _print(r: ZonedServeReport, say) -> None:
    say(f"leases received: {r.leases}")
    say(f"delivery, socket on the zone's owner: {_pct(r.same_ms)}")
    say(f"delivery, socket on another instance: {_pct(r.other_ms)}")
    say(f"leases missed per UAV{' before the kill' if r.killed else ''}: {_spread(r.missed)}")
    if r.killed:
        took = "none" if r.takeover_s is None else f"{r.takeover_s * 1000:.0f} ms"
        say(f"takeover of {r.killed}'s zones: {took}")
        say(f"zones seen without a ticking owner on the operator stream: unowned {r.unowned_seen or '—'}, "
            f"silent {r.silent_seen or '—'}")  # fmt: skip
        say(f"after the kill: delivery {_pct(r.after_ms)}")
        say(f"after the kill, leases missed per UAV in its zones: {_spread(r.missed_after)} "
            f"({len(r.missed_after)} UAVs); elsewhere: {_spread(r.missed_after_elsewhere)}")  # fmt: skip
    say(f"overlapping leases: {r.overlaps}; UAVs lost: {len(r.lost)}")
    say(f"operator stream: {r.operator_frames} frames, {r.operator_uavs} of {r.uavs} UAVs")
    for name, (p50, p99, over, zones) in r.ticks.items():
        say(f"ticks of {name} ({zones} zones): p50 {p50:.1f} ms, p99 {p99:.1f} ms, {over} over a period")
    for name, (rss, pss) in r.memory.items():
        say(f"memory of {name}: resident {rss:.0f} MB, proportional {pss:.0f} MB")
    if r.memory:
        say(f"memory of the instances together (proportional): {sum(p for _, p in r.memory.values()):.0f} MB")
    for line in r.failures():
        say("FAIL: " + line)
