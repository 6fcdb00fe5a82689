"""``pharos serve``'s supervisor: a worker that dies is replaced from what the supervisor keeps
loaded; the supervisor's death ends its worker; a worker that cannot start stops it, once.

Real processes on loopback (the memory store: what a restarted worker serves is checked by the
chaos tests, on Redis). What is asserted never depends on this machine's speed: which process
answers, its start count, exit statuses and log lines, each awaited with a generous deadline."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest
from service_server import ROOT, Server

from loadgen.processes import free_port
from service.supervisor import (
    BACKOFF_MAX_S,
    BACKOFF_S,
    MAX_EARLY_DEATHS,
    RAN_S,
    _receive_world,
    _send_world,
    after_death,
)


def _until(what, timeout: float = 30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = what()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"not within {timeout} s")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # (a zombie, its parent not having reaped it yet, counts as ended)
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _health(server: Server) -> dict | None:
    try:
        r = httpx.get(server.url + "/healthz", timeout=2)
    except httpx.HTTPError:
        return None
    return r.json() if r.status_code == 200 else None


def _ready(server: Server) -> bool:
    try:
        return httpx.get(server.url + "/readyz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def test_a_killed_worker_is_replaced_and_the_airspace_serves_again(tmp_path):
    with Server(tmp_path) as server:
        first = _health(server)
        assert first["worker_starts"] == 1 and first["pid"] != server.proc.pid
        with server.client() as admin:
            assert admin.post("/v1/uavs", json={"id": "before"}).status_code == 201
        os.kill(first["pid"], signal.SIGKILL)
        _until(lambda: not _alive(first["pid"]))
        second = _until(lambda: (h := _health(server)) and h["pid"] != first["pid"] and h)
        assert second["worker_starts"] == 2
        _until(lambda: _ready(server))
        assert server.proc.poll() is None  # the supervisor itself goes on
        with server.client() as admin:  # (the memory store's airspace starts empty again)
            assert admin.post("/v1/uavs", json={"id": "after"}).status_code == 201
        log = server.log()
        assert f"the worker (pid {first['pid']}) was killed by SIGKILL after serving" in log, log
        assert "starting another" in log and "Traceback" not in log


def test_killing_the_supervisor_ends_its_worker(tmp_path):
    server = Server(tmp_path).start()
    try:
        worker = _health(server)["pid"]
        server.proc.kill()
        server.proc.wait(10)
        _until(lambda: not _alive(worker), timeout=10)
        # its port is free again: a new server binds it
        again = Server(tmp_path)
        again.port, again.url = server.port, server.url
        with again:
            assert _health(again)["worker_starts"] == 1
    finally:
        server.stop()


def test_sigterm_stops_worker_and_supervisor_gracefully(tmp_path):
    server = Server(tmp_path, log_level="info").start()
    worker = _health(server)["pid"]
    server.proc.send_signal(signal.SIGTERM)
    assert server.proc.wait(30) == 0, server.log()
    assert not _alive(worker)
    assert "Application shutdown complete" in server.log()
    server.proc = None


def test_a_worker_that_cannot_start_stops_the_supervisor_once(tmp_path):
    """A model that does not load: the first worker fails, and the supervisor does not loop."""
    env = {**os.environ, "PHAROS_MODEL": str(tmp_path / "missing.onnx"), "PHAROS_LOG_LEVEL": "warning"}
    serve = [sys.executable, "-m", "pharos.cli", "serve", "--port", str(free_port()), "--insecure-no-auth"]
    r = subprocess.run(serve, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0, r.stderr
    assert "missing.onnx" in r.stderr
    assert r.stderr.count("before it served; stopping") == 1, r.stderr
    assert "starting another" not in r.stderr


def test_the_world_comes_over_the_pipe_as_it_was():
    """What the first worker unpickles is the supervisor's world: its arrays equal, of the same
    dtypes, read-only where they were (the arrays go apart from the pickle, not copied into it)."""
    frozen = np.arange(12, dtype=np.int16).reshape(3, 4)
    frozen.flags.writeable = False
    world = {"grid": np.ones((64, 64, 8), np.float32), "frozen": frozen, "strided": np.arange(10.0)[::3],
             "ids": ["b1", "b2"]}  # fmt: skip
    r, w = os.pipe()
    got = _receive_world(r)
    sender = threading.Thread(target=_send_world, args=(w, world))
    sender.start()
    came = got()
    sender.join()
    assert came.keys() == world.keys() and came["ids"] == world["ids"]
    for name in ("grid", "frozen", "strided"):
        assert came[name].dtype == world[name].dtype and np.array_equal(came[name], world[name])
        assert came[name].flags.writeable == world[name].flags.writeable, name
    r, w = os.pipe()
    got = _receive_world(r)
    _send_world(w, None)  # (it could not load the map: the worker loads it itself)
    assert got() is None


def _children(pid: int) -> list[int]:
    """The live child processes of ``pid`` (pgrep: procps on Linux, the BSDs' and macOS's own)."""
    r = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True, timeout=10)
    assert r.returncode in (0, 1), r.stderr  # (1: none)
    return [int(p) for p in r.stdout.split()]


def test_unsupervised_by_the_environment_it_serves_alone(tmp_path):
    """The first worker is forked before the options are read; told not to supervise after all,
    the server ends that one and serves in its own process."""
    with Server(tmp_path, supervise="false") as server:
        health = _health(server)
        assert health == {"status": "ok", "pid": server.proc.pid, "worker_starts": 0}
        assert _children(server.proc.pid) == []


def test_a_taken_port_ends_the_server_and_its_early_worker_quietly(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        serve = [sys.executable, "-m", "pharos.cli", "serve", "--port", str(port), "--insecure-no-auth"]
        r = subprocess.run(serve, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    said = f"pharos serve: port {port} on 127.0.0.1 is taken (another server?); try --port"
    assert r.stderr.strip() == said  # (and nothing from the worker forked before)


@pytest.mark.parametrize(
    ("first", "served", "early", "expect"),
    [
        (True, None, 0, (1, None)),  # the first worker never served: the settings are wrong
        (True, RAN_S + 5, 0, (0, 0.0)),  # it served: replaced at once
        (False, RAN_S, 3, (0, 0.0)),  # served long enough: at once, the count starts again
        (False, None, 0, (1, BACKOFF_S)),  # a later worker that did not start: wait, then try
        (False, RAN_S / 2, 1, (2, 2 * BACKOFF_S)),  # died early again: the wait doubles
        (False, None, 20, (21, None)),
        (False, None, MAX_EARLY_DEATHS - 1, (MAX_EARLY_DEATHS, None)),  # ... until it gives up
    ],
)
def test_after_death(first, served, early, expect):
    assert after_death(first, served, early) == expect


def test_after_death_waits_at_most_the_cap():
    waits = [after_death(False, None, k)[1] for k in range(MAX_EARLY_DEATHS - 1)]
    assert waits == sorted(waits) and all(w <= BACKOFF_MAX_S for w in waits)
