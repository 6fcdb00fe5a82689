"""A throwaway local Redis Cluster: N masters from the ``redis-server`` binary, on free loopback
ports, in a temporary directory, keeping nothing on disk; every process stopped by its own PID.

    with local_cluster(3) as cluster:
        client = redis.cluster.RedisCluster.from_url(cluster.url)

Used by the tests (``tests/redis_cluster.py``) and by benchmarks.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from loadgen.processes import RedisProcess, find_redis_server

HOST = "127.0.0.1"
SLOTS = 16384


def free_ports(count: int) -> list[int]:
    """``count`` distinct loopback ports nothing listens on (at the moment of asking): all bound at
    once, so no two are the same."""
    sockets: list[socket.socket] = []
    try:
        for _ in range(count):
            s = socket.socket()
            s.bind((HOST, 0))
            sockets.append(s)
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def find_redis_cli() -> str:
    found = shutil.which("redis-cli")
    if found:
        return found
    raise RuntimeError(
        "a local Redis Cluster needs the redis-cli binary on PATH (`apt-get install redis-tools`)"
    )


def _command(port: int, *args: str, timeout: float = 1.0) -> str | None:
    """One inline command to the node, its reply as text; None if it does not answer."""
    try:
        with socket.create_connection((HOST, port), timeout=timeout) as sock:
            sock.sendall((" ".join(args) + "\r\n").encode())
            data = b""
            while True:
                chunk = sock.recv(65536)
                if not chunk:
                    break
                data += chunk
                if data.startswith((b"+", b"-", b":")) and data.endswith(b"\r\n"):
                    break
                if data.startswith(b"$"):
                    header, _, rest = data.partition(b"\r\n")
                    if int(header[1:]) < 0 or len(rest) >= int(header[1:]) + 2:
                        break
            return data.decode(errors="replace")
    except (OSError, ValueError):
        return None


def cluster_info(port: int) -> dict[str, str]:
    """The node's ``CLUSTER INFO`` as a dict ({} if it does not answer)."""
    reply = _command(port, "CLUSTER", "INFO")
    if not reply or not reply.startswith("$"):
        return {}
    lines = reply.split("\r\n")[1:]
    return dict(line.split(":", 1) for line in lines if ":" in line)


@dataclass
class ClusterNode:
    port: int
    bus_port: int
    process: subprocess.Popen[bytes]
    log: Path

    @property
    def address(self) -> str:
        return f"{HOST}:{self.port}"

    def running(self) -> bool:
        return self.process.poll() is None

    def signal(self, sig: int) -> None:
        if self.process.poll() is None:
            os.kill(self.process.pid, sig)

    def kill(self) -> None:
        """SIGKILL, as a crash would."""
        self.signal(signal.SIGKILL)
        self.process.wait(10)

    def stop(self) -> None:
        self.signal(signal.SIGCONT)  # a node a test froze must see the SIGTERM
        self.signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.signal(signal.SIGKILL)
            self.process.wait()


@dataclass
class LocalCluster:
    nodes: list[ClusterNode]
    workdir: Path
    creation_log: str = field(default="", repr=False)

    @property
    def url(self) -> str:
        """A startup node's URL (``RedisCluster.from_url`` discovers the others)."""
        return f"redis://{self.nodes[0].address}"

    @property
    def ports(self) -> list[int]:
        return [n.port for n in self.nodes]

    def node_of_port(self, port: int) -> ClusterNode:
        return next(n for n in self.nodes if n.port == port)

    def stop(self) -> None:
        for node in self.nodes:
            node.stop()


def _start_node(
    executable: str, workdir: Path, port: int, bus_port: int, node_timeout_ms: int
) -> ClusterNode:
    directory = workdir / str(port)
    directory.mkdir()
    log = directory / "redis.log"
    args = [executable, "--port", str(port), "--bind", HOST, "--dir", str(directory),
            "--cluster-enabled", "yes", "--cluster-config-file", str(directory / "nodes.conf"),
            "--cluster-port", str(bus_port), "--cluster-node-timeout", str(node_timeout_ms),
            "--save", "", "--appendonly", "no"]  # fmt: skip
    with log.open("wb") as log_file:
        process = subprocess.Popen(args, stdout=log_file, stderr=subprocess.STDOUT)
    return ClusterNode(port, bus_port, process, log)


def _logs(nodes: list[ClusterNode]) -> str:
    return "\n".join(f"--- node {n.port}:\n{n.log.read_text(errors='replace')[-2000:]}" for n in nodes)


def _wait(what: str, ready, nodes: list[ClusterNode], deadline: float, timeout_s: float) -> None:
    while True:
        pending = [n for n in nodes if not ready(n)]
        if not pending:
            return
        dead = [n for n in nodes if not n.running()]
        if dead or time.monotonic() > deadline:
            state = (
                f"node {dead[0].port} exited with {dead[0].process.returncode}"
                if dead
                else f"nodes {', '.join(str(n.port) for n in pending)} not ready after {timeout_s:g} s"
            )
            raise RuntimeError(
                f"local Redis Cluster: {what} failed ({state}); the nodes' logs:\n{_logs(nodes)}"
            )
        time.sleep(0.05)


def _cluster_ok(node: ClusterNode, masters: int) -> bool:
    info = cluster_info(node.port)
    return (
        info.get("cluster_state") == "ok"
        and info.get("cluster_slots_assigned") == str(SLOTS)
        and info.get("cluster_slots_ok") == str(SLOTS)
        and info.get("cluster_known_nodes") == str(masters)
    )


@contextmanager
def local_cluster(
    masters: int = 3, timeout_s: float = 30.0, node_timeout_ms: int = 5000
) -> Iterator[LocalCluster]:
    """Start ``masters`` cluster-enabled redis-servers (no replicas, no persistence) and join them
    with ``redis-cli --cluster create``; yields once every node reports ``cluster_state:ok`` with
    all 16384 slots covered (at most ``timeout_s``, else RuntimeError with the nodes' logs).
    Every process is stopped on exit, by its own PID."""
    if masters < 3:
        raise ValueError(
            f"a Redis Cluster needs at least 3 masters (redis-cli --cluster create); got {masters}"
        )
    executable, cli = find_redis_server(), find_redis_cli()
    deadline = time.monotonic() + timeout_s
    with tempfile.TemporaryDirectory(prefix="pharos-redis-cluster-") as tmp:
        workdir = Path(tmp)
        ports = free_ports(2 * masters)  # a client port and a cluster bus port per node
        nodes: list[ClusterNode] = []
        cluster = LocalCluster(nodes, workdir)
        try:
            for i in range(masters):
                nodes.append(
                    _start_node(executable, workdir, ports[2 * i], ports[2 * i + 1], node_timeout_ms)
                )
            _wait(
                "starting the nodes",
                lambda n: _command(n.port, "PING") == "+PONG\r\n",
                nodes,
                deadline,
                timeout_s,
            )
            create = [cli, "--cluster", "create", *(n.address for n in nodes), "--cluster-replicas", "0",
                      "--cluster-yes"]  # fmt: skip
            try:
                done = subprocess.run(
                    create, capture_output=True, text=True, timeout=max(1.0, deadline - time.monotonic())
                )
            except subprocess.TimeoutExpired as exc:
                raise RuntimeError(
                    f"local Redis Cluster: `redis-cli --cluster create` did not finish in {timeout_s:g} s; "
                    f"its output:\n{exc.stdout or ''}\nthe nodes' logs:\n{_logs(nodes)}"
                ) from None
            cluster.creation_log = done.stdout + done.stderr
            if done.returncode != 0:
                raise RuntimeError(
                    f"local Redis Cluster: `redis-cli --cluster create` exited with {done.returncode}:\n"
                    f"{cluster.creation_log}\nthe nodes' logs:\n{_logs(nodes)}"
                )
            _wait("joining the cluster", lambda n: _cluster_ok(n, masters), nodes, deadline, timeout_s)
            yield cluster
        finally:
            for node in nodes:
                with contextlib.suppress(OSError):
                    node.stop()


def throwaway_redis(stack: contextlib.ExitStack, workdir: Path, cluster: bool) -> str:
    """The URL of a throwaway store for a benchmark: a 3-master local Cluster, or one
    ``redis-server`` in ``workdir``; stopped when ``stack`` closes."""
    if cluster:
        return stack.enter_context(local_cluster(3)).url
    redis = RedisProcess(workdir)
    redis.start()
    stack.callback(redis.stop)
    return redis.url


def main() -> None:
    """``python -m loadgen.redis_cluster [masters]``: a cluster until Ctrl-C, its URL printed."""
    import sys

    masters = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    with local_cluster(masters) as cluster:
        print(f"Redis Cluster of {masters} masters: {' '.join(n.address for n in cluster.nodes)}")
        print(f"startup URL: {cluster.url}  (Ctrl-C stops it)", flush=True)
        with contextlib.suppress(KeyboardInterrupt):
            signal.pause()


if __name__ == "__main__":
    main()
