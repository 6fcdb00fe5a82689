"""``pharos demo``: the whole system on this machine in one command.

It starts, each as its own process: the server (embedded store, shipped model and map), a fleet
of simulated UAVs, a pedestrian feed, and one simulated MAVLink vehicle flying through the MAVLink
bridge. It prints the dashboard and API addresses and a live one-line status; Ctrl-C (or
``--seconds``) stops everything, children last-started first, each by its own PID.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from .sdk import PharosClient, PharosError

ROOT = Path(__file__).resolve().parent.parent


@dataclass
class DemoConfig:
    host: str = "127.0.0.1"
    port: int = 8000
    uavs: int = 20
    """Simulated UAVs in the fleet (besides the MAVLink vehicle)."""
    pedestrians: int = 40
    mavlink: bool = True
    """Also fly one simulated MAVLink vehicle through the bridge (fence mode)."""
    seconds: float | None = None
    """Stop by itself after this long (default: run until Ctrl-C)."""
    token_file: Path = Path(".pharos/admin-token")
    logs: Path = Path(".pharos/demo-logs")


@dataclass
class Demo:
    config: DemoConfig
    procs: list[tuple[str, subprocess.Popen]] = field(default_factory=list)

    @property
    def url(self) -> str:
        return f"http://{self.config.host}:{self.config.port}"

    def spawn(self, name: str, *args: str, token: str | None = None) -> subprocess.Popen:
        """Start ``pharos <args>``; a ``token`` goes in its environment (``PHAROS_TOKEN``), never
        on its command line, which any local user can read."""
        self.config.logs.mkdir(parents=True, exist_ok=True)
        log = open(self.config.logs / f"{name}.log", "wb")
        env = dict(os.environ)
        env.pop("PHAROS_TOKEN", None)
        if token is not None:
            env["PHAROS_TOKEN"] = token
        proc = subprocess.Popen(
            [sys.executable, "-m", "pharos.cli", *args],
            cwd=os.getcwd(),
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # Ctrl-C reaches the demo only; it stops the others in order
        )
        self.procs.append((name, proc))
        return proc

    def check_children(self) -> None:
        for name, proc in self.procs:
            if proc.poll() is not None:
                tail = (self.config.logs / f"{name}.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"{name} exited with {proc.returncode}:\n{tail}")

    def stop(self) -> None:
        for _, proc in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 10
        for _, proc in reversed(self.procs):
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


def _port_free(host: str, port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_ready(demo: Demo, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        demo.check_children()
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(demo.url + "/readyz", timeout=1).status_code == 200:
                return
        time.sleep(0.2)
    raise RuntimeError(f"the server was not ready after {timeout:g} s")


class Patrol:
    """The MAVLink vehicle's missions: from its first fix to a point ``leg`` metres west and back,
    again and again (a new destination each time it arrives, like the simulated fleet), so the
    bridge has leases to fly for as long as the demo runs."""

    def __init__(self, leg: float = 20.0):
        self.leg = leg
        self.home: tuple[float, float, float] | None = None
        self.legs = 0
        self.going: tuple[float, float, float] | None = None

    def next(self, state: str, position) -> tuple[float, float, float] | None:
        """The destination to send now, given the vehicle's state and position; None: none.
        (Arrived means there: a state read just after sending a leg may still be the last one's.)"""
        if position is None:
            return None
        if self.home is None:
            self.home = tuple(float(v) for v in position)
        if self.going is not None and (state != "arrived" or math.dist(position, self.going) > 2.0):
            return None
        x, y, z = self.home
        return (x - self.leg, y, z) if self.legs % 2 == 0 else (x, y, z)

    def sent(self, leg: tuple[float, float, float]) -> None:
        """The server took ``leg`` as the vehicle's destination."""
        self.going = leg
        self.legs += 1


def status_line(m, mav: str) -> str:
    states = ", ".join(f"{k} {v}" for k, v in m.by_state.items() if v)
    return (
        f"tick {m.tick} · UAVs {m.uavs} ({states}) · tick {m.tick_ms:.1f} ms (p99 {m.tick_ms_p99:.1f})"
        f" · h.f. {m.human_fear:.4f} · humans {m.humans} · conflicts {m.conflicts_total}{mav}"
    )


def run_demo(config: DemoConfig, out=sys.stdout) -> int:
    """Run the demo; returns the exit status (0 unless a part failed)."""
    if not _port_free(config.host, config.port):
        print(f"pharos demo: port {config.port} is taken (another server?); try --port", file=sys.stderr)
        return 2
    demo = Demo(config)
    stop = {"now": False}

    def on_signal(signum, frame) -> None:
        stop["now"] = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        demo.spawn("server", "serve", "--host", config.host, "--port", str(config.port),
                   "--admin-token-file", str(config.token_file))  # fmt: skip
        _wait_ready(demo)
        token = config.token_file.read_text().strip()
        admin = PharosClient(demo.url, token, give_up=1.0)  # the status loop asks again each second
        demo.spawn("fleet", "fleet", "--uavs", str(config.uavs), "--server", demo.url, token=token)
        demo.spawn("pedestrians", "pedestrians", "--count", str(config.pedestrians), "--server", demo.url,
                   token=token)  # fmt: skip
        mav_id = None
        if config.mavlink:
            port = _free_udp_port()
            origin = admin.map().origin
            speed = "12"  # m/s: the simulated vehicle flies it, the bridge plans with it
            demo.spawn("bridge", "bridge", "--mavlink", f"udpin:127.0.0.1:{port}", "--server", demo.url,
                       "--mode", "fence", "--speed", speed, token=token)  # fmt: skip
            # above the rooftops (buildings end below 25 m here), a little off the origin
            demo.spawn("sim-vehicle", "sim-vehicle", "--mavlink", f"udpout:127.0.0.1:{port}", "--sysid", "1",
                       "--lat", f"{origin.lat:.7f}", "--lon", f"{origin.lon + 0.0001:.7f}",
                       "--alt", f"{origin.alt + 30.5:.2f}", "--speed", speed)  # fmt: skip
            mav_id = "mav-1"
        print(f"Pharos demo: dashboard {demo.url}/ · API {demo.url}/docs · token in {config.token_file}",
              file=out)  # fmt: skip
        print(f"  {config.uavs} simulated UAVs, {config.pedestrians} pedestrians"
              + (", 1 MAVLink vehicle (mav-1) through the bridge" if mav_id else "")
              + f"; logs in {config.logs}/; Ctrl-C stops everything", file=out)  # fmt: skip
        started = time.monotonic()
        patrol = Patrol()
        interactive = out.isatty()
        while not stop["now"]:
            if config.seconds is not None and time.monotonic() - started >= config.seconds:
                break
            demo.check_children()
            mav = ""
            try:
                m = admin.metrics()
                if mav_id:
                    try:
                        v = admin.get_uav(mav_id)
                        mav = f" · {mav_id} {v.state}"
                        leg = patrol.next(v.state, v.position)
                        if leg is not None:
                            admin.set_destination(mav_id, leg)
                            patrol.sent(leg)
                    except PharosError:
                        mav = f" · {mav_id} not seen yet"
                line = status_line(m, mav)
            except PharosError as e:
                line = f"(server busy: {e})"
            if interactive:
                print("\r\033[K" + line, end="", file=out, flush=True)
            else:
                print(line, file=out, flush=True)
            time.sleep(1.0)
        if interactive:
            print(file=out)
        print("Pharos demo: stopping…", file=out, flush=True)
        return 0
    except RuntimeError as e:
        print(f"pharos demo: {e}", file=sys.stderr)
        return 1
    finally:
        demo.stop()
        for s, handler in old.items():
            signal.signal(s, handler)
