"""``pharos serve`` as two processes: a supervisor, and the worker it forks to run the airspace.

``pharos serve`` forks the first worker as it begins, before it even loads its CLI (``prefork``).
While that worker imports the service (FastAPI, NumPy, onnxruntime, ...), the supervisor parses
the options, binds the listening socket and sends both to it, then derives the map's grids and
hands them over a pipe, so the first start waits for none of that. Once the worker serves, the
supervisor imports everything a worker needs (the service's modules, SciPy, PROJ, the Redis
client) and keeps it. When the worker dies — a crash, an out-of-memory kill, ``kill -9`` —
the supervisor forks another from that: it takes its own leader key over, restores from the store
and is ready in a fraction of a second, and clients that connect meanwhile wait in the socket's
backlog instead of being refused. A forked worker shares the supervisor's grids page by page (copy on write).

- The supervisor never serves, ticks or touches the store, and it holds no thread when it forks.
- SIGTERM, SIGINT or SIGHUP to the supervisor stop the worker gracefully (SIGTERM), then it exits
  with the worker's status. A worker that ends by itself with status 0 (stopped directly, by
  SIGTERM to its own pid) ends the supervisor too: it was stopped, not lost. The worker has its
  own process group, so a terminal's Ctrl-C reaches it once, through the supervisor.
- A worker whose supervisor dies is killed (SIGKILL: Linux's parent-death signal; elsewhere it
  polls), so that killing the server kills it, and its port is free at once.
- A worker that had run for ``RAN_S`` since it started serving is replaced at once. One that died
  before that (or never started serving) is replaced after ``BACKOFF_S``, doubling with each such
  death in a row; ``MAX_EARLY_DEATHS`` in a row end the supervisor with status 1. The very first
  worker failing to start ends it with that worker's status: the same settings would fail again
  (a bad map or model, another instance leading).

Where ``os.fork`` is missing (Windows), or with ``supervise`` off, the service runs in one process.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import logging
import os
import pickle
import signal
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from . import startup

if TYPE_CHECKING:
    from airspace.world import World

    from .settings import Settings

log = logging.getLogger("pharos.supervisor")

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
#: a worker's exit status when its service did not start (uvicorn's own code for it)
STARTUP_FAILED = 3
#: a worker that served this long before it died is replaced at once
RAN_S = 1.0
#: the wait before replacing a worker that died early; it doubles with each such death in a row
BACKOFF_S = 0.5
BACKOFF_MAX_S = 8.0
#: this many early deaths in a row and the supervisor gives up
MAX_EARLY_DEATHS = 5

#: the worker's start count (1 for the first), set in each forked worker; 0 when unsupervised
_starts = 0
#: (in a worker) where it says that it serves
_ready_fd: int | None = None


def worker_starts() -> int:
    """How many workers this supervisor has started, this one included (0: not supervised)."""
    return _starts


def notify_ready() -> None:
    """(Called by the service once it serves.) Tell the supervisor when, on the monotonic clock
    (one clock for every process of the machine)."""
    global _ready_fd
    if _ready_fd is not None:
        with contextlib.suppress(OSError):
            os.write(_ready_fd, f"{time.monotonic():.6f}\n".encode())
            os.close(_ready_fd)
        _ready_fd = None


def _served_since(fd: int) -> float | None:
    """When the worker says it serves (None: it ended first); blocks until one or the other,
    then closes ``fd``."""
    try:
        with os.fdopen(fd, "rb") as f:
            said = f.read().split()
        return float(said[0]) if said else None
    except (OSError, ValueError):
        return None


def can_supervise() -> bool:
    return hasattr(os, "fork")


def bind(host: str, port: int, backlog: int = 2048) -> socket.socket:
    """The listening socket, bound as uvicorn binds (``SO_REUSEADDR``)."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.listen(backlog)
    sock.set_inheritable(True)
    return sock


def preload(settings: Settings) -> World | None:
    """The map's world (None if it does not load: the worker then says why, loading it itself)."""
    from .startup import load_world

    try:
        return load_world(settings.map)
    except Exception:
        return None


def warm_up(settings: Settings) -> None:
    """Import what a worker needs, so that a forked one starts without importing."""
    import pyproj  # noqa: F401
    import scipy.spatial  # noqa: F401  (the k-d tree of large fleets)

    from . import metrics  # noqa: F401  (prometheus_client)

    _import_service(settings.ws)
    if settings.redis_url:
        import redis.asyncio  # noqa: F401


def _import_service(ws: str) -> None:
    """What a worker imports before it serves (``ws``: the setting, uvicorn's WebSocket protocol)."""
    import onnxruntime  # noqa: F401
    import uvicorn.lifespan.on  # noqa: F401
    import uvicorn.loops.auto  # noqa: F401  (uvloop, where installed)
    import uvicorn.protocols.http.auto  # noqa: F401
    from uvicorn.config import WS_PROTOCOLS
    from uvicorn.importer import import_from_string

    from . import app  # noqa: F401  (FastAPI, the routes, the engine, the stores)

    if protocol := WS_PROTOCOLS.get(ws, ws):
        import_from_string(protocol)


WorldSource = Callable[[], "World | None"]
"""What a worker asks for the map's world: the supervisor's (None: load it yourself)."""


@dataclass
class _Preforked:
    """The first worker, forked before the options were parsed (``prefork``)."""

    pid: int
    orders: socket.socket
    """Where its settings and the listening socket go."""
    hand_over: int
    """Where the world goes (``_send_world``)."""
    ready: int
    """Where it says that it serves (``_served_since``)."""


_preforked: _Preforked | None = None


def prefork() -> None:
    """(As ``pharos serve`` begins, before its options are parsed.) Fork the first worker now: it
    imports the service (FastAPI, NumPy, onnxruntime, …) on another core while this process loads
    the CLI and the settings and binds the socket, then waits for them from ``supervise``. If this
    process does not supervise after all (``--help``, a bad option, a taken port: it exits, and
    the worker's parent-death signal ends it; or ``release``), the worker is never told anything."""
    global _preforked
    if not can_supervise():
        return
    orders, theirs = socket.socketpair()
    hand_over, ready = os.pipe(), os.pipe()
    cpu = time.process_time()

    def child() -> int:
        orders.close()
        os.close(hand_over[1])
        os.close(ready[0])
        startup.forked(cpu)
        return _preforked_worker(theirs, hand_over[0], ready[1])

    pid = _fork(child)
    theirs.close()
    os.close(hand_over[0])
    os.close(ready[1])
    _preforked = _Preforked(pid, orders, hand_over[1], ready[0])


def release() -> None:
    """(This process serves by itself after all.) End the preforked worker, if any."""
    global _preforked
    if _preforked is not None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(_preforked.pid, signal.SIGKILL)
        os.waitpid(_preforked.pid, 0)
        _preforked.orders.close()
        os.close(_preforked.hand_over)
        os.close(_preforked.ready)
        _preforked = None


def _preforked_worker(orders: socket.socket, world_fd: int, ready_fd: int) -> int:
    """The preforked worker: import, then serve with the settings and socket that come (0 if none)."""
    global _starts, _ready_fd
    from .settings import Settings

    _starts, _ready_fd = 1, ready_fd
    world = _receive_world(world_fd)
    _import_service(Settings.model_fields["ws"].default)
    startup.step("imports")
    got = _receive_orders(orders)
    if got is None:  # (the supervisor went another way)
        return 0
    settings, sock = got
    startup.step("the options")  # (waiting for them: the supervisor parsed them meanwhile)
    return _serve(settings, sock, world)


def _fork_worker(settings: Settings, sock: socket.socket, world: World | None) -> tuple[int, int]:
    """A worker forked now from this supervisor, which has imported the service and keeps the
    world: (its pid, where it says that it serves)."""
    ready_r, ready_w = os.pipe()

    def child() -> int:
        global _ready_fd
        os.close(ready_r)
        _ready_fd = ready_w
        startup.begin(f"worker {_starts} was forked")
        return _serve(settings, sock, lambda: world)

    pid = _fork(child)
    os.close(ready_w)
    return pid, ready_r


def _serve(settings: Settings, sock: socket.socket, world: WorldSource) -> int:
    from .app import run_server

    return run_server(settings, sock, world)


def _fork(child: Callable[[], int]) -> int:
    """Fork a worker that runs ``child()`` (its exit status); returns its pid."""
    startup.freeze_heap()  # what is loaded now is shared with the worker: keep collections off its pages
    # (signals wait while it forks: one that came between fork and the worker's own handlers
    # would run the supervisor's handler in the worker, and be lost)
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    pid = os.fork()
    if pid == 0:
        os._exit(_worker_main(child))
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)  # (a pending one is handled now)
    return pid


def _send_orders(orders: socket.socket, settings: Settings, sock: socket.socket) -> None:
    with contextlib.suppress(OSError), orders:  # (it died first: waitpid says how)
        socket.send_fds(orders, [pickle.dumps(settings)], [sock.fileno()])


def _receive_orders(orders: socket.socket) -> tuple[Settings, socket.socket] | None:
    """The settings and listening socket that ``_send_orders`` sent (None: the other end closed)."""
    with orders:
        data, fds, _, _ = socket.recv_fds(orders, 1 << 16, 1)
        if not fds:
            return None
        while more := orders.recv(1 << 16):
            data += more
    return pickle.loads(data), socket.socket(fileno=fds[0])


def supervise(settings: Settings, sock: socket.socket) -> int:
    """Run the service in a worker (``prefork``'s, else one forked now) and replace it whenever it
    dies; returns the exit status for the supervisor's process."""
    global _starts, _preforked
    stopping: list[int] = []
    worker = 0

    def stop(signum, _frame) -> None:
        if not stopping:
            stopping.append(signum)
            if worker:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(worker, signal.SIGTERM)

    for s in STOP_SIGNALS:
        signal.signal(s, stop)
    early = 0  # workers that died early, in a row
    world: World | None = None
    while True:
        if threading.active_count() > 1:  # (a fork copies only the forking thread)
            raise RuntimeError("the supervisor must not run threads when it forks its worker")
        first = _starts == 0
        _starts += 1
        if first:
            if _preforked is None:
                prefork()
            pid, hand_over, ready_r = _preforked.pid, _preforked.hand_over, _preforked.ready
            _send_orders(_preforked.orders, settings, sock)
            _preforked = None
        else:
            (pid, ready_r), hand_over = _fork_worker(settings, sock, world), None
        worker = pid
        if stopping:  # a signal came before the fork
            os.kill(pid, signal.SIGTERM)
        if hand_over is not None:
            world = preload(settings)
            _send_world(hand_over, world)
        served = _served_since(ready_r)  # (blocks until it serves, or dies first)
        if served is not None and first:
            warm_up(settings)  # (not before: on a busy machine that would slow its first start)
            gc.enable()  # (off ``pharos serve`` since it began)
            startup.freeze_heap()  # (a full pass now, off any worker's start)
        _, status = os.waitpid(pid, 0)
        died = time.monotonic()
        worker = 0
        code = os.waitstatus_to_exitcode(status)
        if stopping:
            return 0 if code in (0, -signal.SIGTERM) else (code if code > 0 else 128 - code)
        if code == 0:
            return 0
        how = f"was killed by {signal.Signals(-code).name}" if code < 0 else f"exited with status {code}"
        ran = f"after serving {died - served:.1f} s" if served is not None else "before it served"
        early, wait = after_death(first, None if served is None else died - served, early)
        if wait is None:
            log.error("the worker (pid %d) %s %s; stopping (see above)", pid, how, ran)
            return code if code > 0 else 1
        log.error("the worker (pid %d) %s %s; starting another%s", pid, how, ran,
                  f" in {wait:g} s" if wait else "")  # fmt: skip
        deadline = time.monotonic() + wait
        while not stopping and time.monotonic() < deadline:
            time.sleep(min(0.1, deadline - time.monotonic()))
        if stopping:
            return 0


def after_death(first: bool, served_s: float | None, early: int) -> tuple[int, float | None]:
    """A worker died, having served for ``served_s`` (None: it never served), after ``early``
    early deaths in a row → (early deaths in a row now, seconds to wait before the next worker;
    None: give up)."""
    if served_s is None and first:
        return early + 1, None
    early = 0 if served_s is not None and served_s >= RAN_S else early + 1
    if early >= MAX_EARLY_DEATHS:
        return early, None
    return early, min(BACKOFF_S * 2 ** (early - 1), BACKOFF_MAX_S) if early else 0.0


def _send_world(fd: int, world: World | None) -> None:
    """The world down the pipe to the first worker (nothing: it loads the map itself), pickled
    with its arrays apart (out-of-band buffers), so that the worker unpickles it without copying
    them: how many parts, their sizes and whether each is read-only, then the pickle and each
    array's bytes."""
    try:
        with os.fdopen(fd, "wb") as out:
            if world is not None:
                arrays: list[pickle.PickleBuffer] = []
                head = pickle.dumps(world, protocol=5, buffer_callback=arrays.append)
                parts = [memoryview(head), *(a.raw() for a in arrays)]
                n = len(parts)
                out.write(
                    struct.pack(f"<Q{n}Q{n}?", n, *(p.nbytes for p in parts), *(p.readonly for p in parts))
                )
                for part in parts:
                    out.write(part)
    except BrokenPipeError:  # (it died before it read it: waitpid says how)
        pass


def _receive_world(fd: int) -> WorldSource:
    """(In the first worker, from its fork on.) Read the world's parts from ``fd`` on a thread
    while the worker imports the service (reading a pipe releases the GIL); what it returns waits
    for them and unpickles the world."""
    parts: list[list[memoryview]] = []
    reader = threading.Thread(target=lambda: parts.append(_read_parts(fd)), name="pharos-world", daemon=True)
    reader.start()

    def world() -> World | None:
        reader.join()
        if not parts:
            raise RuntimeError("the map's world did not come from the supervisor (see the error above)")
        got = parts[0]
        return pickle.loads(got[0], buffers=got[1:]) if got else None

    return world


def _read_parts(fd: int) -> list[memoryview]:
    """What ``_send_world`` wrote: the pickle and each array's bytes, read-only where the
    supervisor's array was ([]: no world)."""
    with os.fdopen(fd, "rb", buffering=0) as f:
        count = bytearray(8)
        got = f.readinto(count)
        if not got:
            return []
        (n,) = struct.unpack("<Q", _fill(f, count, got))
        sizes = struct.unpack(f"<{n}Q", _fill(f, bytearray(8 * n)))
        readonly = struct.unpack(f"<{n}?", _fill(f, bytearray(n)))
        parts = [memoryview(_fill(f, bytearray(size))) for size in sizes]
        return [part.toreadonly() if ro else part for part, ro in zip(parts, readonly, strict=True)]


def _fill(f, buf: bytearray, got: int = 0) -> bytearray:
    """``buf`` filled from ``f``, whose first ``got`` bytes are read already."""
    view = memoryview(buf)
    while got < len(buf):
        n = f.readinto(view[got:])
        if not n:
            raise EOFError(f"the supervisor's pipe ended {len(buf) - got} bytes early")
        got += n
    return buf


def _worker_main(run: Callable[[], int]) -> int:
    """The forked worker: its own process group, default signal handlers, a parent-death signal;
    then ``run()``, its exit status."""
    try:
        os.setpgid(0, 0)
        gc.disable()  # (until it serves, as ``pharos serve`` does: ``Service.start`` turns it on)
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
        _exit_with_parent()  # (the supervisor's frozen objects stay frozen: shared pages stay shared)
        return run()
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        log.exception("the worker failed")
        return 1
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()


def _exit_with_parent() -> None:
    """SIGKILL to this process when the supervisor dies (prctl on Linux, else a polling thread)."""
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            pr_set_pdeathsig = 1
            if ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL) == 0:
                if os.getppid() != parent:  # it died before the call
                    os.kill(os.getpid(), signal.SIGKILL)
                return

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.25)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="pharos-parent-watch", daemon=True).start()
