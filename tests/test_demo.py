"""`pharos demo` end to end: server, fleet, pedestrian feed and a MAVLink vehicle through the
bridge come up, fly without a conflict, and all stop cleanly."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from service_server import ROOT, free_port

from clients.demo import Patrol

WAIT = 300.0
"""Seconds that bound the wait for everything to be up (a hang), never how fast it comes up."""


def everything_up(line: str) -> bool:
    return (
        re.search(r"UAVs 7 \(", line) is not None  # 6 simulated + the MAVLink vehicle
        and "humans 6" in line
        and re.search(r"mav-1 (active|arrived|idle)", line) is not None
    )


def patrolled(lines: list[str]) -> bool:
    """The MAVLink vehicle arrived once and flies again: it got its next destination."""
    states = [m.group(1) for line in lines if (m := re.search(r"mav-1 (\w+)", line))]
    return "arrived" in states and "active" in states[states.index("arrived") :]


def test_the_mavlink_vehicle_patrols():
    """It gets a new destination each time it arrives (there), west and back, never idling."""
    patrol = Patrol(leg=20.0)
    assert patrol.next("pending", None) is None
    first = patrol.next("idle", [5.5, 0.0, 30.5])
    assert first == (-14.5, 0.0, 30.5)
    patrol.sent(first)
    assert patrol.next("arrived", [5.5, 0.0, 30.5]) is None  # (the state before the new leg)
    assert patrol.next("active", [-3.0, 0.0, 30.5]) is None
    back = patrol.next("arrived", [-14.5, 0.0, 30.5])
    assert back == (5.5, 0.0, 30.5)
    patrol.sent(back)
    assert patrol.next("arrived", [5.5, 0.0, 30.5]) == first


def test_demo_runs_everything_and_stops_cleanly(tmp_path):
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "pharos.cli", "demo", "--port", str(port), "--uavs", "6",
         "--pedestrians", "6"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    lines: queue.Queue[str | None] = queue.Queue()

    def read() -> None:
        for line in proc.stdout:
            lines.put(line.rstrip("\n"))
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    out: list[str] = []
    try:
        # its status lines until one shows every part up (however long that takes here), then Ctrl-C
        deadline = time.monotonic() + WAIT
        while not (out and everything_up(out[-1]) and patrolled(out)):
            left = deadline - time.monotonic()
            assert left > 0, "not everything up in time:\n" + "\n".join(out[-20:])
            try:
                line = lines.get(timeout=left)
            except queue.Empty:
                continue
            assert line is not None, "the demo ended:\n" + "\n".join(out[-40:])
            out.append(line)
        # the admin token reaches the children by environment, never by command line (ps shows those)
        token = (tmp_path / ".pharos" / "admin-token").read_text().strip()
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        assert len(children) == 5
        for pid in children:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            assert token not in cmdline and "--token" not in cmdline, cmdline
        proc.send_signal(signal.SIGINT)
        assert proc.wait(WAIT) == 0, "\n".join(out[-40:])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    while (line := lines.get(timeout=WAIT)) is not None:
        out.append(line)
    text = "\n".join(out)
    assert f"dashboard http://127.0.0.1:{port}/" in text
    status = [line for line in out if line.startswith("tick ")]
    assert status and all("conflicts 0" in line for line in status), text
    logs = tmp_path / ".pharos" / "demo-logs"
    for name in ("server", "fleet", "pedestrians", "bridge", "sim-vehicle"):
        log = (logs / f"{name}.log").read_text(errors="replace")
        assert "Traceback" not in log, f"{name}:\n{log[-3000:]}"
    assert "Pharos demo: stopping" in text
