"""``pharos chaos``: faults injected into a running airspace, and what its fleet saw.

A throwaway ``redis-server`` and a real ``pharos serve`` on it, on loopback; a fleet of simulated
UAVs in this process, each on its own WebSocket, reporting at 10 Hz, flying its leases by the
client rule (``LeaseFollower``), re-sending its destination until the server confirms it, and
reconnecting whenever its socket ends. Then one fault after another, each followed by a settle
period:

- ``redis-kill``: Redis killed (SIGKILL) for ``fault_s``, then started again, empty;
- ``redis-freeze``: Redis stopped (SIGSTOP) for ``fault_s``, then continued;
- ``worker-crash``: the server's worker (the process that ticks) killed (SIGKILL), ``restarts``
  times in a row; its supervisor starts another from what it keeps loaded;
- ``server-restart``: the whole server (the supervisor, and with it the worker) killed (SIGKILL)
  and started again on the same Redis, ``restarts`` times in a row: a cold start each time;
- ``heavy-reads``: operators read the lease log, the airspace and the metrics history as fast as
  they can for ``fault_s``;
- ``operator-sockets``: 100 operator streams opened at the same moment;
- ``idle-connections``: raw TCP connections that never send a request.

Each row: leases the fleet received during the fault and their p99 delivery latency (issue to
receipt, one clock), overlaps (two UAVs' received leases valid at one moment sharing volume,
checked here, independently of the server), violations (the server's count, plus reports this
fleet found outside the lease they name), UAVs lost (no lease in the last 2 s of the settle
period, or gone from the registry), the recovery time (fault's end → every UAV flies a lease
issued after it), the worst gap between two ticks, and the server's log lines (``pharos.*``
loggers, the access log apart) from the fault's start to the end of its settle period.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import random
import signal
import socket
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from airspace.leases import SIM_MAX_SPEED, LeaseFollower, LeaseMessage, contains_one, widened_one

from .processes import MAP, RedisProcess, ServerProcess
from .websocket import HandshakeError, WebSocket, connect

FAULTS = (
    "redis-kill",
    "redis-freeze",
    "worker-crash",
    "server-restart",
    "heavy-reads",
    "operator-sockets",
    "idle-connections",
)
#: how long after a fault's end the fleet flies on before the row is measured
SETTLE_S = 4.0


# --- the fleet -----------------------------------------------------------------------------------


@dataclass
class Receipt:
    uav: int
    at: float  # wall time its bytes arrived
    issued_at: float
    valid_until: float
    version: int
    box: tuple[float, ...]  # min x, y, z, max x, y, z


class ChaosUav:
    """One simulated UAV that comes back by itself: its socket reconnects whenever it ends, and
    its destination is sent again until the server confirms it."""

    def __init__(self, fleet: ChaosFleet, index: int, uav_id: str, token: str, start: list[float]) -> None:
        self.fleet, self.index, self.id, self.token = fleet, index, uav_id, token
        self.follower = LeaseFollower(start, time.time(), SIM_MAX_SPEED, fleet.period)
        self.box: tuple[float, ...] | None = None
        self.ws: WebSocket | None = None
        self.destination: list[float] | None = None
        self.confirmed = True  # the server has the destination
        self.last_lease = 0.0
        #: (issued_at, when) of each lease it adopted
        self.adopted: list[tuple[float, float]] = []

    async def keep_connected(self) -> None:
        f = self.fleet
        backoff = 0.1
        while not f.stopping:
            try:
                self.ws = await connect(
                    f"{f.ws_url}/v1/uavs/{self.id}/ws",
                    {"Authorization": f"Bearer {self.token}"},
                    self._message,
                    timeout=5,
                )
                backoff = 0.1
                await self.ws.closed  # (not ``wait_closed``: that one drops the connection after 5 s)
                ws = self.ws
                f.closes[f"{ws.close_code} {ws.close_reason or ''} {ws.error or ''}".strip()] += 1
            except (OSError, HandshakeError, TimeoutError):
                pass
            self.ws = None
            if f.stopping:
                return
            f.reconnects += 1
            await asyncio.sleep(backoff * (0.5 + random.random()))
            backoff = min(1.0, backoff * 2)

    def report(self, now: float) -> None:
        ws = self.ws
        if ws is None or ws.paused or ws.closed.done():
            return
        p, v = self.follower.position(now), self.follower.version
        if self.box is not None and not contains_one(self.box, *p):
            self.fleet.outside += 1
        ws.send_text(f'{{"position":[{p[0]},{p[1]},{p[2]}],"lease_version":{v}}}')

    def _message(self, message: str | bytes, now: float) -> None:
        d = json.loads(message)
        if d.get("type") != "lease":
            return
        f = self.fleet
        f.receipts.append(
            Receipt(
                self.index,
                now,
                d["issued_at"],
                d["valid_until"],
                d["version"],
                tuple(d["min"]) + tuple(d["max"]),
            )
        )
        self.last_lease = now
        if d["version"] > self.follower.version:
            if self.follower.offer(LeaseMessage(d), now):
                self.box = widened_one(d["min"], d["max"])
                self.adopted.append((d["issued_at"], now))
            else:
                f.refused.append(now)


class ChaosFleet:
    def __init__(self, url: str, admin_token: str, tick_ms: float) -> None:
        self.url, self.ws_url, self.admin_token = url, url.replace("http", "ws"), admin_token
        self.period = tick_ms / 1000
        self.uavs: list[ChaosUav] = []
        self.receipts: list[Receipt] = []
        self.outside = 0
        self.reconnects = 0
        #: when a newer lease was not adopted (the client rule: not inside it, or too late)
        self.refused: list[float] = []
        #: why sockets ended ("code reason error"), counted
        self.closes: Counter[str] = Counter()
        self.stopping = False
        self._tasks: list[asyncio.Task] = []

    async def register(self, client, n: int, seed: int) -> None:
        from airspace.osm import load_map

        world = load_map(MAP)
        rng = np.random.default_rng(seed)
        self.world, self.rng = world, rng
        starts = world.cell_centre(world.sample_cells(rng, n, destinations=False))
        for i in range(n):
            r = await client.post(
                "/v1/uavs", json={"id": f"chaos-{i}", "position": {"position": starts[i].tolist()}}
            )
            r.raise_for_status()
            self.uavs.append(ChaosUav(self, i, f"chaos-{i}", r.json()["token"], starts[i].tolist()))

    def start(self, client) -> None:
        self.client = client
        self._tasks += [asyncio.create_task(u.keep_connected()) for u in self.uavs]
        self._tasks += [asyncio.create_task(self._reports()), asyncio.create_task(self._missions())]

    async def stop(self) -> None:
        self.stopping = True
        for u in self.uavs:
            if u.ws is not None:
                u.ws.close()
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    async def _reports(self) -> None:
        """Every UAV reports once a period, spread over it."""
        slots = 10
        while True:
            t0 = time.monotonic()
            for k in range(slots):
                now = time.time()
                for u in self.uavs[k::slots]:
                    u.report(now)
                await asyncio.sleep(max(0.0, t0 + (k + 1) * self.period / slots - time.monotonic()))

    async def _missions(self) -> None:
        """A new destination for each UAV that has none or has arrived; one not confirmed yet is
        sent again (a 503 while the store is away, a refused connection while the server restarts)."""
        cell = self.world.cell
        while True:
            for u in self.uavs:
                here = u.follower.position(time.time())
                if u.destination is None or (
                    u.confirmed and max(abs(a - b) for a, b in zip(here, u.destination, strict=True)) < cell
                ):
                    u.destination = self.world.cell_centre(self.world.sample_cells(self.rng, 1))[0].tolist()
                    u.confirmed = False
                if not u.confirmed:
                    with contextlib.suppress(Exception):
                        r = await self.client.put(
                            f"/v1/uavs/{u.id}/destination", json={"position": u.destination}, timeout=2
                        )
                        u.confirmed = r.status_code in (200, 204)
            await asyncio.sleep(0.5)


# --- checks --------------------------------------------------------------------------------------


def overlaps(receipts: list[Receipt], t0: float, t1: float, step: float) -> int:
    """Moments in [t0, t1] (every ``step`` s) at which two UAVs' received leases, both valid then,
    share volume (faces may touch): counted as pairs, summed over the moments."""
    if not receipts:
        return 0
    issued = np.array([r.issued_at for r in receipts])
    until = np.array([r.valid_until for r in receipts])
    who = np.array([r.uav for r in receipts])
    boxes = np.array([r.box for r in receipts])
    order = np.argsort(issued)
    issued, until, who, boxes = issued[order], until[order], who[order], boxes[order]
    longest = float((until - issued).max())
    bad = 0
    for t in np.arange(t0, t1, step):
        lo_i, hi_i = np.searchsorted(issued, [t - longest, t], side="right")
        idx = np.arange(lo_i, hi_i)
        idx = idx[until[idx] > t]
        if len(idx) < 2:
            continue
        b = boxes[idx]
        inter = np.all(
            np.minimum(b[:, None, 3:], b[None, :, 3:]) - np.maximum(b[:, None, :3], b[None, :, :3]) > 1e-6,
            axis=2,
        )
        inter &= who[idx][:, None] != who[idx][None, :]
        bad += int(np.triu(inter, 1).sum())
    return bad


@dataclass
class Row:
    fault: str
    duration_s: float
    leases: int = 0
    p99_ms: float = float("nan")
    overlaps: int = 0
    violations: int = 0
    lost: int = 0
    recovery_s: float = float("nan")
    worst_gap_ms: float = float("nan")
    log_lines: int = 0
    note: str = ""
    extra: dict = field(default_factory=dict)


# --- the faults ----------------------------------------------------------------------------------


class Chaos:
    def __init__(
        self, uavs: int, fault_s: float, restarts: int, tick_ms: float, seed: int, out=print
    ) -> None:
        self.n, self.fault_s, self.restarts, self.tick_ms, self.seed = uavs, fault_s, restarts, tick_ms, seed
        self.out = out
        self.rows: list[Row] = []
        self._carried = 0  # violations counted by server processes a fault killed

    async def run(self, faults: list[str]) -> list[Row]:
        import httpx

        work = Path(tempfile.mkdtemp(prefix="pharos-chaos-"))
        self.redis = RedisProcess(work)
        self.redis.start()
        token = "chaos-" + str(random.getrandbits(64))
        self.server = ServerProcess(work, self.redis.url, self.tick_ms, token)
        self.server.start()
        headers = {"Authorization": f"Bearer {token}"}
        limits = httpx.Limits(max_connections=50)
        try:
            async with httpx.AsyncClient(
                base_url=self.server.url, headers=headers, timeout=10, limits=limits
            ) as c:
                self.client = c
                await self.server.ready(c)
                self.fleet = ChaosFleet(self.server.url, token, self.tick_ms)
                await self.fleet.register(c, self.n, self.seed)
                self.fleet.start(c)
                self.out(f"pharos chaos: {self.n} UAVs flying (server log: {self.server.log_path})")
                await asyncio.sleep(SETTLE_S)
                try:
                    for name in faults:
                        self.out(f"  {name} …")
                        row = await getattr(self, "_" + name.replace("-", "_"))()
                        self.rows.append(row)
                finally:
                    await self.fleet.stop()
        finally:
            self.server.stop()
            self.redis.stop()
        return self.rows

    async def _get(self, path: str):
        """GET ``path`` as JSON, tried again for 10 s (a pooled connection the server has just
        closed as idle, a restart in progress)."""
        for _ in range(50):
            with contextlib.suppress(Exception):
                r = await self.client.get(path, timeout=5)
                if r.status_code == 200:
                    return r.json()
            await asyncio.sleep(0.2)
        raise RuntimeError(f"no answer to GET {path} for 10 s")

    async def _metrics(self) -> dict:
        return await self._get("/v1/metrics")

    async def _measured(self, name: str, fault, duration: float) -> Row:
        """Run ``fault`` (a coroutine that returns the fault's end, wall time), settle, measure."""
        m0 = await self._metrics()
        mark, outside0, reconnects0 = self.server.mark(), self.fleet.outside, self.fleet.reconnects
        start = time.time()
        probe = asyncio.create_task(self._probe_health())
        end = await fault
        await asyncio.sleep(SETTLE_S)
        stop = time.time()
        probe.cancel()
        await asyncio.gather(probe, return_exceptions=True)
        m1 = await self._metrics()
        f = self.fleet
        during = [r for r in f.receipts if start <= r.at <= end]
        # latency of each lease's first receipt (a socket that reconnects is sent its lease again)
        first: dict[tuple[int, int], Receipt] = {}
        for r in during:
            first.setdefault((r.uav, r.version), r)
        lat = np.array([r.at - r.issued_at for r in first.values()]) * 1e3
        row = Row(
            name,
            duration,
            leases=len(during),
            p99_ms=float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        )
        row.overlaps = overlaps(
            [r for r in f.receipts if r.valid_until >= start - 1], start, stop, self.tick_ms / 2000
        )
        # the server's counter starts again with each process: what the killed ones counted is carried
        row.violations = (
            self._carried + m1["violations_total"] - m0["violations_total"] + (f.outside - outside0)
        )
        self._carried = 0
        row.lost = sum(1 for u in f.uavs if u.last_lease < stop - 2.0)
        registered = len(await self._get("/v1/uavs"))
        row.lost += max(0, self.n - registered)
        # received: the fault's end → the moment every UAV has a lease issued after it
        firsts = {}
        for r in f.receipts:
            if r.issued_at >= end and r.uav not in firsts:
                firsts[r.uav] = r.at
        if len(firsts) == self.n:
            row.extra["received_s"] = max(firsts.values()) - end
        hist = await self._get("/v1/metrics/history")
        times = np.array([t for t in hist["time"] if start <= t <= stop])
        if len(times) > 1:
            row.worst_gap_ms = float(np.diff(times).max() * 1e3)
        own, access = self.server.lines_since(mark)
        row.log_lines = len(own)
        row.extra["access_log_lines"] = access
        row.extra["log"] = own[:40]
        row.extra["window"] = (start, end)
        row.extra["reconnects"] = f.reconnects - reconnects0
        row.extra["refused_after"] = sum(1 for t in f.refused if end <= t <= stop)
        # the fault's end → every UAV flies a lease issued after it
        adopted = [min((at for issued, at in u.adopted if issued >= end), default=None) for u in f.uavs]
        row.extra["adopted_s"] = None if None in adopted else max(adopted) - end
        if row.extra["adopted_s"] is not None:
            row.recovery_s = row.extra["adopted_s"]
        row.extra["health"] = self._health
        if self._health["readyz"]:
            row.extra["readyz"] = self._health["readyz"]
        return row

    async def _probe_health(self) -> None:
        """/healthz every 0.2 s on a connection of its own: its slowest answer and how many
        failed (no 200 within 5 s); and the distinct /readyz answers."""
        import httpx

        self._health = {"healthz_failed": 0, "healthz_slowest_s": 0.0, "readyz": []}
        async with httpx.AsyncClient(base_url=self.server.url, timeout=5) as c:
            while True:
                t = time.monotonic()
                try:
                    ok = (await c.get("/healthz")).status_code == 200
                    ready = await c.get("/readyz", timeout=5)
                    said = ready.json().get("status") or ready.json().get("error", "")
                    said = said.split(" since ")[0]  # (the moment varies; the kind of answer matters)
                    if said not in self._health["readyz"]:
                        self._health["readyz"].append(said)
                except httpx.HTTPError:
                    ok = False
                took = time.monotonic() - t
                self._health["healthz_failed"] += not ok
                self._health["healthz_slowest_s"] = max(self._health["healthz_slowest_s"], took)
                await asyncio.sleep(0.2)

    async def _redis_kill(self) -> Row:
        async def fault() -> float:
            self.redis.kill()
            await asyncio.sleep(self.fault_s)
            self.redis.start()
            return time.time()

        return self._health_note(await self._measured("redis-kill", fault(), self.fault_s))

    async def _redis_freeze(self) -> Row:
        async def fault() -> float:
            self.redis.signal(signal.SIGSTOP)
            await asyncio.sleep(self.fault_s)
            self.redis.signal(signal.SIGCONT)
            return time.time()

        return self._health_note(await self._measured("redis-freeze", fault(), self.fault_s))

    @staticmethod
    def _health_note(row: Row) -> Row:
        h = row.extra["health"]
        degraded = any(said.startswith("degraded") for said in h["readyz"])
        row.note = (f"/healthz failed {h['healthz_failed']}×, slowest {h['healthz_slowest_s'] * 1e3:.0f} ms; "
                    f"/readyz {'said degraded' if degraded else 'never said degraded'}")  # fmt: skip
        return row

    async def _worker_crash(self) -> Row:
        warm: list[float] = []
        workers: list[int] = []

        async def fault() -> float:
            for k in range(self.restarts):
                self._carried += (await self._metrics())["violations_total"]  # (then it is killed)
                pid = (await self._get("/healthz"))["pid"]
                workers.append(pid)
                killed = time.monotonic()
                os.kill(pid, signal.SIGKILL)
                await _gone(pid)  # (so that the /readyz that answers is the next worker's)
                warm.append(await self.server.ready(self.client) - killed)
                if k < self.restarts - 1:
                    await asyncio.sleep(2.0)
            workers.append((await self._get("/healthz"))["pid"])
            return time.time()

        row = await self._measured(f"worker-crash ×{self.restarts}", fault(), 0.0)
        row.extra["ready_s"], row.extra["workers"] = warm, workers
        row.note = f"kill -9 of the worker → ready {min(warm):.2f}–{max(warm):.2f} s"
        return row

    async def _server_restart(self) -> Row:
        cold: list[float] = []

        async def fault() -> float:
            for k in range(self.restarts):
                self._carried += (await self._metrics())["violations_total"]  # (then it is killed)
                worker = (await self._get("/healthz"))["pid"]
                self.server.kill()
                await _gone(worker)  # (its supervisor's death kills it)
                started = self.server.start()
                cold.append(await self.server.ready(self.client) - started)
                if k < self.restarts - 1:
                    await asyncio.sleep(2.0)
            return time.time()

        row = await self._measured(f"server-restart ×{self.restarts}", fault(), 0.0)
        row.extra["cold_start_s"] = cold
        row.note = f"kill -9 of the server → ready {min(cold):.2f}–{max(cold):.2f} s (cold start)"
        return row

    async def _heavy_reads(self) -> Row:
        reads = {"n": 0, "slowest": 0.0}

        async def reader(path: str) -> None:
            deadline = time.monotonic() + self.fault_s
            while time.monotonic() < deadline:
                t = time.monotonic()
                with contextlib.suppress(Exception):
                    await self.client.get(path, timeout=30)
                    reads["n"] += 1
                reads["slowest"] = max(reads["slowest"], time.monotonic() - t)

        async def fault() -> float:
            paths = ["/v1/leases/log?count=1000", "/v1/airspace", "/v1/metrics/history"]
            await asyncio.gather(*(reader(p) for p in paths * 2))
            return time.time()

        row = await self._measured("heavy-reads", fault(), self.fault_s)
        row.note = f"{reads['n']} reads, slowest {reads['slowest']:.2f} s"
        return row

    async def _operator_sockets(self) -> Row:
        n = 100
        firsts: list[str] = []
        gaps = {"n": 0, "diffs": 0}

        async def operator() -> None:
            frames: list[dict] = []
            got = asyncio.Event()

            def on_message(message, now) -> None:
                frames.append(json.loads(message))
                got.set()

            try:
                ws = await connect(
                    f"{self.fleet.ws_url}/v1/airspace/ws",
                    {"Authorization": f"Bearer {self.fleet.admin_token}"},
                    on_message,
                    timeout=10,
                )
            except (OSError, HandshakeError, TimeoutError):
                firsts.append("refused")
                return
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(got.wait(), 10)
            await asyncio.sleep(2.0)
            ws.close()
            firsts.append(frames[0].get("type", "?") if frames else "none")
            for a, b in zip(frames, frames[1:], strict=False):
                if b.get("type") == "diff":
                    gaps["diffs"] += 1
                    if b.get("after") != a.get("tick"):
                        gaps["n"] += 1

        async def fault() -> float:
            await asyncio.gather(*(operator() for _ in range(n)))
            return time.time()

        row = await self._measured("operator-sockets", fault(), 0.0)
        snap = firsts.count("snapshot")
        row.note = f"{snap}/{n} began with a snapshot; {gaps['n']}/{gaps['diffs']} not after the frame before"
        row.extra.update(snapshots_first=snap, sockets=n, diff_gaps=gaps["n"])
        return row

    async def _idle_connections(self) -> Row:
        n, wait_s = 20, 30.0
        closed_after: list[float] = []

        async def idle() -> None:
            loop = asyncio.get_running_loop()
            sock = socket.create_connection(("127.0.0.1", self.server.port))
            sock.setblocking(False)
            t0 = time.monotonic()
            try:
                while time.monotonic() - t0 < wait_s:
                    try:
                        data = await asyncio.wait_for(loop.sock_recv(sock, 1024), wait_s)
                    except TimeoutError:
                        return
                    if not data:  # closed by the server
                        closed_after.append(time.monotonic() - t0)
                        return
            except OSError:
                closed_after.append(time.monotonic() - t0)
            finally:
                sock.close()

        async def fault() -> float:
            await asyncio.gather(*(idle() for _ in range(n)))
            return time.time()

        row = await self._measured("idle-connections", fault(), 0.0)
        row.note = f"{len(closed_after)}/{n} closed by the server" + (
            f" after {max(closed_after):.1f} s" if closed_after else f" within {wait_s:.0f} s"
        )
        row.extra.update(idle_closed=len(closed_after), idle=n)
        return row


# --- the command ---------------------------------------------------------------------------------


async def _gone(pid: int, timeout: float = 10.0) -> None:
    """Wait until process ``pid`` has ended (and been reaped by its parent)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        await asyncio.sleep(0.002)
    raise RuntimeError(f"process {pid} still runs {timeout} s after SIGKILL")


def table(rows: list[Row]) -> str:
    head = (
        "fault",
        "for s",
        "leases during",
        "p99 ms",
        "overlaps",
        "violations",
        "UAVs lost",
        "recovery s",
        "worst tick gap ms",
        "log lines",
        "",
    )
    cells = [
        (
            r.fault,
            f"{r.duration_s:g}" if r.duration_s else "—",
            str(r.leases),
            f"{r.p99_ms:.0f}",
            str(r.overlaps),
            str(r.violations),
            str(r.lost),
            "—" if np.isnan(r.recovery_s) else f"{r.recovery_s:.2f}",
            "—" if np.isnan(r.worst_gap_ms) else f"{r.worst_gap_ms:.0f}",
            str(r.log_lines),
            r.note,
        )
        for r in rows
    ]
    widths = [max(len(x) for x in col) for col in zip(head, *cells, strict=True)]
    lines = [
        "  ".join(x.ljust(w) for x, w in zip(row, widths, strict=True)).rstrip() for row in [head, *cells]
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def run_chaos(
    uavs: int,
    fault_s: float,
    restarts: int,
    faults: list[str],
    tick_ms: float = 100.0,
    seed: int = 0,
    out_json: Path | None = None,
) -> list[Row]:
    unknown = sorted(set(faults) - set(FAULTS))
    if unknown:
        raise ValueError(f"unknown fault(s) {', '.join(unknown)}; known: {', '.join(FAULTS)}")
    rows = asyncio.run(Chaos(uavs, fault_s, restarts, tick_ms, seed).run(faults))
    print(table(rows))
    if out_json is not None:
        out_json.write_text(json.dumps([r.__dict__ for r in rows], indent=1, default=str))
    return rows
