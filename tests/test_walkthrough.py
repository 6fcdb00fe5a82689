"""The README's walk-through as a newcomer follows it: register a UAV (admin), fly it with its
own token (``pharos uav``) to its destination while it prints its leases; and a UAV that never
reports is released instead of holding its space forever."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time

import pytest
from service_server import ROOT, Server

WAIT = 120.0
"""Seconds that bound a wait for something that must happen (a hang), never how fast it does."""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("walkthrough")) as s:
        yield s


@pytest.fixture(scope="module")
def releasing(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("release"), release_after=1.0, log_level="info") as s:
        yield s


def test_pharos_uav_flies_to_the_destination_with_its_own_token(server):
    with server.client() as admin:
        r = admin.post("/v1/uavs", json={"id": "u1", "position": {"position": [0, 0, 30]},
                                         "destination": {"position": [40, 20, 30]}})  # fmt: skip
        assert r.status_code == 201, r.text
        token = r.json()["token"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PHAROS_")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "pharos.cli", "uav", "u1", "--server", server.url],
        cwd=ROOT, env={**env, "PHAROS_TOKEN": token}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    lines: queue.Queue[str | None] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x.rstrip("\n")) for x in proc.stdout] + [lines.put(None)],
                     daemon=True).start()  # fmt: skip
    out: list[str] = []
    try:
        deadline = time.monotonic() + WAIT
        while not any("arrived at" in line for line in out):
            line = lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            assert line is not None, "pharos uav ended:\n" + "\n".join(out)
            out.append(line)
        with server.client(token) as uav:  # its own token reads it: flying, never stale
            view = uav.get("/v1/uavs/u1").json()
        assert view["state"] == "arrived" and view["violations"] == 0
        proc.send_signal(signal.SIGINT)
        assert proc.wait(WAIT) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    while (line := lines.get(timeout=WAIT)) is not None:
        out.append(line)
    leases = [line for line in out if line.startswith("tick ")]
    # (the first may be the contingency it held since its registration, before its first report)
    assert len(leases) > 1 and all(" normal " in line for line in leases[1:]), "\n".join(out)
    assert "hover" in leases[-1] and "→ (40, 20, 30.5)" in leases[-1]  # the centre of its destination's cell
    assert out[-1].startswith("u1: ") and "reports" in out[-1]


def test_pharos_uav_without_a_position_says_what_to_give(server):
    with server.client() as admin:
        assert admin.post("/v1/uavs", json={"id": "nowhere"}).status_code == 201
    env = {**os.environ, "PHAROS_TOKEN": server.admin_token}
    r = subprocess.run([sys.executable, "-m", "pharos.cli", "uav", "nowhere", "--server", server.url],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=WAIT)  # fmt: skip
    assert r.returncode == 1 and "give --position" in r.stderr, r.stderr


def test_a_uav_that_never_reports_is_released(releasing):
    server = releasing
    with server.client() as admin:
        r = admin.post("/v1/uavs", json={"id": "parked", "position": {"position": [10, 0, 30]}})
        assert r.status_code == 201, r.text
        deadline = time.monotonic() + WAIT
        while "released 1 UAV(s) silent for more than 1 s" not in server.log():
            assert time.monotonic() < deadline, server.log()
            time.sleep(0.1)
        view = admin.get("/v1/uavs/parked").json()
        assert view["state"] == "pending"
        assert view["lease"] is None
        assert admin.get("/v1/uavs/parked/lease").status_code == 404
    assert "for more than 1 s, their space is free" in server.log() and "next report): parked" in server.log()
