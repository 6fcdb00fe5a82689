"""A throwaway redis-server for tests: its own port, no persistence, stopped by its own PID.

Test modules take the session fixture with ``from redis_server import redis_url  # noqa: F401``.
"""

from __future__ import annotations

import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from loadgen.processes import find_redis_server, free_port

HOST = "127.0.0.1"


def _answers_ping(port: int) -> bool:
    try:
        with socket.create_connection((HOST, port), timeout=0.5) as sock:
            sock.sendall(b"PING\r\n")
            return sock.recv(16).startswith(b"+PONG")
    except OSError:
        return False


@dataclass
class RedisServer:
    process: subprocess.Popen[bytes]
    port: int
    log: Path

    @property
    def url(self) -> str:
        return f"redis://{HOST}:{self.port}/0"

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


@contextmanager
def redis_server(timeout_s: float = 10.0) -> Iterator[RedisServer]:
    """Start redis-server on a free port in a temporary directory; stop it on exit."""
    executable = find_redis_server()
    with tempfile.TemporaryDirectory(prefix="pharos-redis-") as tmp:
        port = free_port()
        log = Path(tmp) / "redis.log"
        # no RDB snapshots, no AOF: nothing of a test outlives the server
        args = [executable, "--port", str(port), "--bind", HOST, "--dir", tmp]
        args += ["--save", "", "--appendonly", "no"]
        with log.open("wb") as log_file:
            process = subprocess.Popen(args, stdout=log_file, stderr=subprocess.STDOUT)
        server = RedisServer(process, port, log)
        try:
            deadline = time.monotonic() + timeout_s
            while not _answers_ping(port):
                if process.poll() is not None or time.monotonic() > deadline:
                    state = f"exited with {process.returncode}" if process.poll() is not None else "no PONG"
                    raise RuntimeError(
                        f"redis-server on port {port} did not start ({state} after {timeout_s:g} s); "
                        f"its log:\n{log.read_text(errors='replace')}"
                    )
                time.sleep(0.05)
            yield server
        finally:
            server.stop()


@pytest.fixture(scope="session")
def redis_url() -> Iterator[str]:
    """URL of a throwaway Redis, one per test session (per xdist worker)."""
    with redis_server() as server:
        yield server.url
