"""``pharos bench service``: a real server process and N WebSocket UAV clients on loopback.

Each client sends 10 Hz telemetry and flies its leases by the client rule
(``airspace.leases.LeaseFollower``), so the fleet really moves through the Helsinki block.
Printed: telemetry messages/s ingested (steady 10 Hz, and flat out); server side, from its
per-tick history, p50/p99 of the decision (observe → policy → shield → lease records), the tick
(that, plus the store commit and making the leases current) and the fan-out after it (writing each
lease frame to its socket); lease delivery latency p50/p99 (tick start → client receipt, both on
this machine's clock, so it includes all three), and lease overlaps (the server's own check, plus
this benchmark's check of the lease log)."""

from __future__ import annotations

import itertools
import json
import math
import os
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
#: the airspace the server is started on and the clients' starts and destinations are drawn from
MAP = ROOT / "maps" / "helsinki-block.json"


# The load generator runs in its own process: ``loadgen.client``, on ``loadgen.websocket`` (a lean
# RFC 6455 client; the websockets library's per-message cost made 1,000 UAVs in one process the
# bottleneck).


# --- the driver ------------------------------------------------------------------------------


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_ready(url: str, proc: subprocess.Popen, log: Path, timeout: float = 60.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited ({proc.returncode}):\n{log.read_text()[-3000:]}")
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError("the server did not become ready")


def _check_log(entries: list[dict], world) -> int:
    """Cells covered by two leases of one tick, counted over the given log entries (slow but
    independent of the engine: every lease's cells enumerated, then counted)."""
    from airspace.leases import box_cells

    bad = 0
    for e in entries:
        seen: dict[tuple, str] = {}
        for lease in e["leases"]:
            lo, hi = box_cells(world.p_min, world.cell, np.array(lease["min"]), np.array(lease["max"]))
            for cell in itertools.product(*map(range, lo.tolist(), hi.tolist())):
                if cell in seen:
                    bad += 1
                seen[cell] = lease["uav_id"]
    return bad


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux ``/proc``; NaN elsewhere or once it
    is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


class _CpuSampler:
    """The CPU time of the server and of the load generator, sampled twice a second in a thread,
    so the steady phase's share of a core can be read off afterwards (``share``). On a 2-core
    machine the two compete for the cores: a heavier load generator shows up as server latency."""

    def __init__(self, server: int, clients: list[int], every: float = 0.5) -> None:
        import threading

        self.pids, self.every = {"server": [server], "load generator": clients}, every
        self.samples: list[tuple[float, dict[str, float]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append(
                (time.time(), {k: sum(_cpu_seconds(p) for p in ps) for k, ps in self.pids.items()})
            )
            self._stop.wait(self.every)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def share(self, who: str, t0: float, t1: float) -> float:
        """Mean cores used by ``who`` between ``t0`` and ``t1`` (the samples just inside)."""
        inside = [(t, c[who]) for t, c in self.samples if t0 <= t <= t1 and not math.isnan(c[who])]
        if len(inside) < 2:
            return float("nan")
        (a, ca), (b, cb) = inside[0], inside[-1]
        return (cb - ca) / (b - a)


def run_one(n: int, seconds: float, flood_seconds: float, procs: int, tick_ms: float, redis_url: str | None,
            seed: int = 0) -> dict:  # fmt: skip
    import httpx

    from airspace.osm import load_map

    world = load_map(MAP)
    rng = np.random.default_rng(seed)
    starts = world.cell_centre(world.sample_cells(rng, n, destinations=False))
    dests = world.cell_centre(world.sample_cells(rng, n))
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    token = secrets.token_urlsafe(24)
    tmp = Path(tempfile.mkdtemp(prefix="pharos-bench-"))
    log = tmp / "server.log"
    env = {**os.environ, "PHAROS_ADMIN_TOKEN": token, "PHAROS_LOG_LEVEL": "warning",
           "PHAROS_TICK_MS": str(tick_ms), "PHAROS_MAX_UAVS": str(max(n, 10_000))}  # fmt: skip
    if redis_url:
        env["PHAROS_REDIS_URL"] = redis_url
        env["PHAROS_REDIS_PREFIX"] = f"bench-{secrets.token_hex(4)}:"
    with open(log, "wb") as out:
        server = subprocess.Popen(
            [sys.executable, "-m", "pharos.cli", "serve", "--port", str(port), "--map", str(MAP)],
            cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    clients: list[subprocess.Popen] = []
    try:
        _wait_ready(url, server, log)
        admin = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
        uavs = []
        for i in range(n):
            r = admin.post(  # registered where it starts: its cell is held before it connects
                "/v1/uavs",
                json={
                    "id": f"bench-{i}",
                    "position": {"position": starts[i].tolist()},
                    "destination": {"position": dests[i].tolist()},
                },
            )
            r.raise_for_status()
            uavs.append({"id": f"bench-{i}", "token": r.json()["token"], "start": starts[i].tolist()})
        warmup = 4.0
        outs = []
        for p in range(procs):
            spec = {
                "url": url.replace("http", "ws"),
                "uavs": uavs[p::procs],
                "rate": 10.0,
                "seconds": seconds,
                "flood_seconds": flood_seconds,
                "warmup": warmup,
                "tick_ms": tick_ms,
            }
            sp, op = tmp / f"spec{p}.json", tmp / f"out{p}.json"
            sp.write_text(json.dumps(spec))
            outs.append(op)
            code = f"from loadgen.client import client_entry; client_entry({str(sp)!r}, {str(op)!r})"
            clients.append(subprocess.Popen([sys.executable, "-c", code], cwd=ROOT))
        sampler = _CpuSampler(server.pid, [c.pid for c in clients])
        for c in clients:
            c.wait(warmup + seconds + flood_seconds + 120)
        sampler.stop()
        results = [json.loads(o.read_text()) for o in outs]
        hist = admin.get("/v1/metrics/history").json()
        final = admin.get("/v1/metrics").json()
        entries = admin.get("/v1/leases/log", params={"count": 20}).json()
    finally:
        for c in clients:
            if c.poll() is None:
                c.kill()
        server.terminate()
        if os.environ.get("PHAROS_BENCH_KEEP_LOG"):
            print("server log:", log)
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
    lat = np.concatenate([r["steady"]["latencies"] for r in results]) * 1e3
    sent = sum(r["steady"]["sent"] for r in results)
    received = sum(r["steady"]["received"] for r in results)
    s0 = max(r["steady"]["t"][0] for r in results)  # the window every client was in
    s1 = min(r["steady"]["t"][1] for r in results)
    span = float(np.mean([r["steady"]["t"][1] - r["steady"]["t"][0] for r in results]))
    h = {k: np.array(v) for k, v in hist.items()}
    steady = (h["time"] >= s0) & (h["time"] <= s1)
    tick_ms = h["tick_ms"][steady]
    step_ms = h["step_ms"][steady]
    fanout_ms = h["fanout_ms"][steady]
    prepare_ms = h["prepare_ms"][steady]
    ticks = h["tick"][steady]

    def ingest(t0: float, t1: float) -> float:
        inside = np.flatnonzero((h["time"] >= t0) & (h["time"] <= t1))
        if len(inside) < 2:
            return float("nan")
        a, b = inside[0], inside[-1]
        return float((h["telemetry_total"][b] - h["telemetry_total"][a]) / (h["time"][b] - h["time"][a]))

    f0 = max(r["flood"]["t"][0] for r in results)
    f1 = min(r["flood"]["t"][1] for r in results)
    return {
        "uavs": n,
        "ticks": len(ticks),
        "ticks_missing": int(ticks[-1] - ticks[0] + 1 - len(ticks)) if len(ticks) else 0,
        "tick_p50": float(np.percentile(tick_ms, 50)) if len(tick_ms) else float("nan"),
        "tick_p99": float(np.percentile(tick_ms, 99)) if len(tick_ms) else float("nan"),
        "tick_max": float(np.max(tick_ms)) if len(tick_ms) else float("nan"),
        "step_p50": float(np.percentile(step_ms, 50)) if len(step_ms) else float("nan"),
        "step_p99": float(np.percentile(step_ms, 99)) if len(step_ms) else float("nan"),
        "fanout_p50": float(np.percentile(fanout_ms, 50)) if len(fanout_ms) else float("nan"),
        "fanout_p99": float(np.percentile(fanout_ms, 99)) if len(fanout_ms) else float("nan"),
        "tick_fanout_p99": float(np.percentile(tick_ms + fanout_ms, 99)) if len(tick_ms) else float("nan"),
        "prepare_p50": float(np.percentile(prepare_ms, 50)) if len(prepare_ms) else float("nan"),
        "prepare_p99": float(np.percentile(prepare_ms, 99)) if len(prepare_ms) else float("nan"),
        "sent_per_s": sent / span,
        "ingest_steady_per_s": ingest(s0, s1),
        "ingest_flood_per_s": ingest(f0 + 0.5, f1),
        "leases_per_s": received / span,
        "lease_p50": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "lease_p99": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "conflicts": final["conflicts_total"],
        "conflicts_steady": int(h["conflicts"][steady].sum()),
        "log_overlaps": _check_log(entries, world),
        "outside": sum(r["outside"] for r in results),
        "refused": sum(r["refused"] for r in results),
        "missed": sum(r["missed"] for r in results),
        "violations": final["violations_total"],
        "rejected": final["telemetry_rejected"],
        "overruns": final["ticks_overrun"],
        "late": final["ticks_late"],
        "errors": sum((r["errors"] for r in results), []),
        "server_cpu": sampler.share("server", s0, s1),
        "loadgen_cpu": sampler.share("load generator", s0, s1),
        "store": "redis" if redis_url else "memory",
    }


def run_service_benchmark(sizes: list[int], seconds: float, flood_seconds: float, procs: int,
                          tick_ms: float, redis_url: str | None) -> list[dict]:  # fmt: skip
    from rich.console import Console
    from rich.table import Table

    console = Console()
    rows = []
    for n in sizes:
        console.print(f"[bold]{n} UAV clients[/] over WebSockets on loopback, {seconds:g} s at 10 Hz, then "
                      f"{flood_seconds:g} s flat out ({procs} client process(es))…")  # fmt: skip
        r = run_one(n, seconds, flood_seconds, procs, tick_ms, redis_url)
        rows.append(r)
        console.print(r if r["errors"] else {k: v for k, v in r.items() if k != "errors"})
    table = Table(title=f"pharos bench service ({rows[0]['store']} store, tick {tick_ms:g} ms)")
    for col in ("UAVs", "telemetry/s (10 Hz)", "ingest/s flat out", "decide p50/p99 ms", "tick p50/p99 ms",
                "fan-out p50/p99 ms", "prepare p50/p99 ms", "lease p50/p99 ms", "leases/s", "overlaps",
                "outside lease", "not adopted", "skipped", "CPU server / load gen"):  # fmt: skip
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            str(r["uavs"]), f"{r['sent_per_s']:,.0f}", f"{r['ingest_flood_per_s']:,.0f}",
            f"{r['step_p50']:.1f} / {r['step_p99']:.1f}", f"{r['tick_p50']:.1f} / {r['tick_p99']:.1f}",
            f"{r['fanout_p50']:.1f} / {r['fanout_p99']:.1f}",
            f"{r['prepare_p50']:.1f} / {r['prepare_p99']:.1f}",
            f"{r['lease_p50']:.1f} / {r['lease_p99']:.1f}",
            f"{r['leases_per_s']:,.0f}", f"{r['conflicts']}+{r['log_overlaps']}", str(r["outside"]),
            str(r["refused"]), str(r["missed"]), f"{r['server_cpu']:.0%} / {r['loadgen_cpu']:.0%}",
        )  # fmt: skip
    console.print(table)
    return rows
