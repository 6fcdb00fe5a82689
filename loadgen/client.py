"""A lean RFC 6455 WebSocket client on a raw ``asyncio.Protocol``, and the load generator of
``pharos bench service`` built on it.

Why not the ``websockets`` library here: the benchmark runs 1,000 simulated UAVs in one process,
and that library's per-message cost (frame objects, a queue and a task switch per ``recv``, ~30-40
µs) means the 1,000 lease frames of one tick take tens of milliseconds just to be dequeued, which
the benchmark then reports as server latency. Real UAVs are each their own device. This client
does the minimum RFC 6455 asks of a client (handshake and accept check, masked frames, control
frames, fragmentation, closing handshake) with callbacks instead of queues and tasks, and stamps
each message with the time its bytes reached the process, before any parsing.

``loadgen.service_bench`` runs ``client_entry`` in each load-generator process: a spec file in
(server URL, UAVs with their tokens and starts, rate and phase lengths), a result file out.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import json
import os
import random
import socket
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import cast
from urllib.parse import urlsplit

from airspace.leases import SIM_MAX_SPEED, LeaseFollower, LeaseMessage, contains_one, widened_one

#: RFC 6455 §1.3: appended to the client's key before hashing, for ``Sec-WebSocket-Accept``
GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"

OP_CONT, OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA

#: close codes this client sends when the server breaks the protocol (RFC 6455 §7.4.1)
CLOSE_PROTOCOL_ERROR, CLOSE_INVALID_DATA, CLOSE_TOO_BIG = 1002, 1007, 1009
#: "no status code was present" in a close frame (reported, never sent)
CLOSE_NO_STATUS = 1005

MAX_MESSAGE = 16 * 2**20  # bytes: a lease is ~300; refuse a runaway server before buffering it
MAX_HEADERS = 16 * 2**10  # bytes of HTTP response head

_H2, _H4, _H10 = struct.Struct("!BB"), struct.Struct("!BBH"), struct.Struct("!BBQ")


# --- masking ---------------------------------------------------------------------------------


def mask_python(data: bytes, key: bytes) -> bytes:
    """XOR ``data`` with the 4-byte ``key`` repeated (RFC 6455 §5.3), as one big-integer XOR:
    no per-byte Python loop, so usable where the C speedup is missing."""
    n = len(data)
    if n == 0:
        return b""
    k = (key * (n // 4 + 1))[:n]
    return (int.from_bytes(data, "little") ^ int.from_bytes(k, "little")).to_bytes(n, "little")


try:
    from websockets.speedups import apply_mask as _c_apply_mask
except ImportError:  # websockets missing or built without its C extension
    _c_apply_mask = None

#: the fastest masking function available (same bytes either way; the tests check)
apply_mask: Callable[[bytes, bytes], bytes] = _c_apply_mask or mask_python


class _MaskKeys:
    """Fresh masking keys from the OS's strong random source, 4 bytes per frame as RFC 6455
    §5.3 asks, but fetched 4 KiB at a time: one ``getrandom`` call per 1,024 frames instead of
    one per frame."""

    __slots__ = ("_i", "_pool")

    def __init__(self) -> None:
        self._pool = b""
        self._i = 0

    def take(self) -> bytes:
        i = self._i
        if i >= len(self._pool):
            self._pool, i = os.urandom(4096), 0
        self._i = i + 4
        return self._pool[i : i + 4]


_keys = _MaskKeys()


def encode_frame(opcode: int, payload: bytes, fin: bool = True, key: bytes | None = None) -> bytes:
    """One client-to-server frame: always masked (§5.1), with a fresh key unless one is given
    (the tests give one to compare bytes)."""
    key = key if key is not None else _keys.take()
    b0 = (0x80 if fin else 0) | opcode
    n = len(payload)
    if n < 126:
        head = _H2.pack(b0, 0x80 | n)
    elif n < 65536:
        head = _H4.pack(b0, 0xFE, n)
    else:
        head = _H10.pack(b0, 0xFF, n)
    return head + key + apply_mask(payload, key)


def close_payload(code: int, reason: str = "") -> bytes:
    """A close frame's body: the code, then a UTF-8 reason cut to fit the 125-byte limit."""
    return struct.pack("!H", code) + reason.encode()[:123]


def accept_key(key: str) -> str:
    """The ``Sec-WebSocket-Accept`` a server must answer ``key`` with (§4.2.2)."""
    return base64.b64encode(hashlib.sha1((key + GUID).encode()).digest()).decode()


# --- the connection --------------------------------------------------------------------------


class HandshakeError(Exception):
    """The server did not upgrade the connection; ``status`` is the HTTP status (None when the
    response was not HTTP at all, or the connection ended first)."""

    def __init__(self, message: str, status: int | None = None, status_line: str = "") -> None:
        super().__init__(message)
        self.status = status
        self.status_line = status_line


class ProtocolError(Exception):
    """The server broke RFC 6455; ``code`` is the close code we answer with."""

    def __init__(self, message: str, code: int = CLOSE_PROTOCOL_ERROR) -> None:
        super().__init__(message)
        self.code = code


class ConnectionClosed(Exception):
    """``recv`` on a closed connection: ``code``/``reason`` from the server's close frame (1006
    when the connection ended without one)."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(f"connection closed: {code} {reason}".rstrip())
        self.code = code
        self.reason = reason


def _retrieve(future: asyncio.Future) -> None:
    if not future.cancelled():
        future.exception()


#: on_message(message, receipt time): str for text messages, bytes for binary ones
MessageHandler = Callable[[str | bytes, float], None]


class WebSocket(asyncio.Protocol):
    """One client connection. Messages go to ``on_message`` when set (the benchmark: no queue,
    no task switch), else to a queue that ``recv`` reads (tests, simple callers).

    State the caller reads: ``close_code``/``close_reason`` (the server's close frame, None
    until one arrives), ``error`` (what went wrong on our side: a protocol error, the connection
    lost without a close frame), ``paused`` (the transport's write buffer is above its high-water
    mark: hold further sends until ``on_writable`` is called)."""

    def __init__(self, host: str, path: str, headers: dict[str, str] | None = None,
                 on_message: MessageHandler | None = None) -> None:  # fmt: skip
        self.host = host
        self.path = path
        self.headers = headers or {}
        self.on_message = on_message
        self.on_writable: Callable[[], None] | None = None
        self.on_closed: Callable[[WebSocket], None] | None = None
        self.key = base64.b64encode(os.urandom(16)).decode()
        self.transport: asyncio.Transport | None = None
        loop = asyncio.get_running_loop()
        self.opened: asyncio.Future[None] = loop.create_future()
        self.opened.add_done_callback(_retrieve)  # a failed handshake nobody awaits is no warning
        self.closed: asyncio.Future[None] = loop.create_future()
        self.close_code: int | None = None
        self.close_reason = ""
        self.error: str | None = None
        self.paused = False
        self.pongs: list[bytes] = []
        self._open = False
        self._close_sent = False
        self._done = False  # a close frame or a protocol error: ignore whatever bytes follow
        self._head = bytearray()
        self._buf = bytearray()  # the start of a frame still arriving
        self._need = 0  # bytes ``_buf`` must hold before that frame can be parsed further
        self._frag_op: int | None = None
        self._frags: list[bytes] = []
        self._frag_size = 0
        self._queue: asyncio.Queue[str | bytes | None] = asyncio.Queue()

    # asyncio.Protocol

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)  # uvloop's is one, though no subclass
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):  # small frames, latency measured: no Nagle delay
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        lines = [
            f"GET {self.path} HTTP/1.1",
            f"Host: {self.host}",
            "Upgrade: websocket",
            "Connection: Upgrade",
            f"Sec-WebSocket-Key: {self.key}",
            "Sec-WebSocket-Version: 13",
            *(f"{k}: {v}" for k, v in self.headers.items()),
        ]
        transport.write(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))

    def data_received(self, data: bytes) -> None:
        now = time.time()  # when these bytes reached the process: before any parsing
        if self._done:
            return
        if not self._open:
            data = self._handshake(data)
            if not self._open or not data:
                return
        try:
            self._parse(data, now)
        except ProtocolError as e:
            self._fail(e)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.opened.done():
            self.opened.set_exception(HandshakeError(f"connection closed during the handshake ({exc})"))
        elif self.close_code is None and self.error is None and not self._close_sent:
            self.error = f"connection lost without a close frame ({exc or 'EOF'})"
        self._done = True
        self._queue.put_nowait(None)
        if not self.closed.done():
            self.closed.set_result(None)
        if self.on_closed is not None:
            self.on_closed(self)

    def pause_writing(self) -> None:
        self.paused = True

    def resume_writing(self) -> None:
        self.paused = False
        if self.on_writable is not None:
            self.on_writable()

    # handshake

    def _handshake(self, data: bytes) -> bytes:
        """Collect the response head; on a valid 101 switch to frames and return the bytes after
        the head (frames the server sent at once), else fail ``opened`` and close."""
        head = self._head
        head += data
        end = head.find(b"\r\n\r\n")
        if end < 0:
            if len(head) > MAX_HEADERS:
                self._reject(HandshakeError("the server's response head is too long"))
            return b""
        rest = bytes(head[end + 4 :])
        lines = head[:end].decode("latin-1").split("\r\n")
        status_line = lines[0]
        parts = status_line.split(" ", 2)
        status = int(parts[1]) if len(parts) >= 2 and parts[1].isdigit() else None
        if not status_line.startswith("HTTP/1.1 ") or status != 101:
            body = rest[:200].decode("utf-8", "replace")
            msg = f"the server refused the WebSocket upgrade: {status_line!r}" + (
                f" ({body})" if body else ""
            )
            self._reject(HandshakeError(msg, status, status_line))
            return b""
        fields: dict[str, str] = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            name = name.strip().lower()
            fields[name] = f"{fields[name]}, {value.strip()}" if name in fields else value.strip()
        problem = self._check_upgrade(fields)
        if problem:
            self._reject(
                HandshakeError(f"invalid WebSocket upgrade response: {problem}", status, status_line)
            )
            return b""
        self._open = True
        self._head = bytearray()
        self.opened.set_result(None)
        return rest

    def _check_upgrade(self, fields: dict[str, str]) -> str | None:
        """What is wrong with a 101 response's headers (§4.1, client's checks 1-6), or None."""
        if fields.get("upgrade", "").lower() != "websocket":
            return f"Upgrade is {fields.get('upgrade')!r}"
        if "upgrade" not in [t.strip().lower() for t in fields.get("connection", "").split(",")]:
            return f"Connection is {fields.get('connection')!r}"
        if fields.get("sec-websocket-accept") != accept_key(self.key):
            return f"Sec-WebSocket-Accept {fields.get('sec-websocket-accept')!r} does not match the key"
        if "sec-websocket-extensions" in fields:  # we offered none
            return f"unrequested extension {fields['sec-websocket-extensions']!r}"
        if "sec-websocket-protocol" in fields:  # we asked for no subprotocol
            return f"unrequested subprotocol {fields['sec-websocket-protocol']!r}"
        return None

    def _reject(self, error: HandshakeError) -> None:
        self._done = True
        self.error = str(error)
        if not self.opened.done():
            self.opened.set_exception(error)
        assert self.transport is not None
        self.transport.close()

    # frames in

    def _parse(self, data: bytes, now: float) -> None:
        """Every complete frame in the buffered bytes, in order; a partial one waits for more.
        Usually nothing is buffered and ``data`` is parsed where it lies, without a copy; a big
        frame arriving in many chunks is collected (amortised O(1) a chunk) until it is whole."""
        if self._buf:
            self._buf += data
            if len(self._buf) < self._need:
                return
            buf, self._buf = bytes(self._buf), bytearray()
        else:
            buf = data
        n, i = len(buf), 0
        need = 0
        frame = self._frame
        while n - i >= 2:
            b1 = buf[i + 1]
            if b1 & 0x80:
                raise ProtocolError("the server masked a frame (§5.1: servers must not)")
            size, h = b1 & 0x7F, 2
            if size == 126:
                if n - i < 4:
                    break
                size, h = int.from_bytes(buf[i + 2 : i + 4], "big"), 4
            elif size == 127:
                if n - i < 10:
                    break
                size, h = int.from_bytes(buf[i + 2 : i + 10], "big"), 10
            if size > MAX_MESSAGE:
                raise ProtocolError(f"a {size}-byte frame", CLOSE_TOO_BIG)
            end = i + h + size
            if end > n:
                need = end - i
                break
            frame(buf[i], buf[i + h : end], now)
            i = end
            if self._done:
                return
        if i < n:
            self._buf, self._need = bytearray(buf[i:]), need

    def _frame(self, b0: int, payload: bytes, now: float) -> None:
        if b0 & 0x70:
            raise ProtocolError("reserved bits set, but no extension was negotiated")
        op, fin = b0 & 0x0F, b0 & 0x80
        if op >= 8:
            if not fin or len(payload) > 125:
                raise ProtocolError("a control frame fragmented or over 125 bytes (§5.5)")
            if op == OP_CLOSE:
                self._on_close_frame(payload)
            elif op == OP_PING:
                self._write(encode_frame(OP_PONG, payload))
            elif op == OP_PONG:
                self.pongs.append(payload)
            else:
                raise ProtocolError(f"reserved opcode {op:#x}")
            return
        if op == OP_CONT:
            if self._frag_op is None:
                raise ProtocolError("a continuation frame with no message to continue")
            self._frags.append(payload)
            self._frag_size += len(payload)
            if self._frag_size > MAX_MESSAGE:
                raise ProtocolError(f"a message over {MAX_MESSAGE} bytes", CLOSE_TOO_BIG)
            if not fin:
                return
            op, payload = self._frag_op, b"".join(self._frags)
            self._frag_op, self._frags, self._frag_size = None, [], 0
        elif op == OP_TEXT or op == OP_BINARY:
            if self._frag_op is not None:
                raise ProtocolError("a new message began inside a fragmented one")
            if not fin:
                self._frag_op, self._frags, self._frag_size = op, [payload], len(payload)
                return
        else:
            raise ProtocolError(f"reserved opcode {op:#x}")
        if op == OP_TEXT:
            try:
                message: str | bytes = payload.decode()
            except UnicodeDecodeError as e:
                raise ProtocolError("a text message that is not UTF-8", CLOSE_INVALID_DATA) from e
        else:
            message = payload
        if self.on_message is not None:
            self.on_message(message, now)
        else:
            self._queue.put_nowait(message)

    def _on_close_frame(self, payload: bytes) -> None:
        """Record the server's code and reason, answer (§5.5.1: echo the code), close the TCP
        connection."""
        if len(payload) == 1:
            raise ProtocolError("a close frame with a 1-byte body")
        code = int.from_bytes(payload[:2], "big") if payload else CLOSE_NO_STATUS
        if payload and not (1000 <= code <= 1003 or 1007 <= code <= 1014 or 3000 <= code <= 4999):
            raise ProtocolError(f"close code {code} may not be sent (§7.4)")
        try:
            reason = payload[2:].decode()
        except UnicodeDecodeError as e:
            raise ProtocolError("a close reason that is not UTF-8", CLOSE_INVALID_DATA) from e
        self.close_code, self.close_reason = code, reason
        if not self._close_sent:
            self._close_sent = True
            self._write(encode_frame(OP_CLOSE, b"" if code == CLOSE_NO_STATUS else close_payload(code)))
        self._done = True
        assert self.transport is not None
        self.transport.close()

    def _fail(self, error: ProtocolError) -> None:
        self.error = f"protocol error: {error}"
        if not self._close_sent:
            self._close_sent = True
            self._write(encode_frame(OP_CLOSE, close_payload(error.code, str(error))))
        self._done = True
        assert self.transport is not None
        self.transport.close()

    # frames out

    def _write(self, data: bytes) -> None:
        t = self.transport
        if t is not None and not t.is_closing():
            t.write(data)

    def send_text(self, text: str | bytes) -> None:
        """One unfragmented text frame (the hot path: header built inline); ``bytes`` are taken
        as already UTF-8 encoded."""
        if self._close_sent:
            return
        data = text.encode() if isinstance(text, str) else text
        n, key = len(data), _keys.take()
        if n < 126:
            head = _H2.pack(0x81, 0x80 | n)
        elif n < 65536:
            head = _H4.pack(0x81, 0xFE, n)
        else:
            head = _H10.pack(0x81, 0xFF, n)
        self._write(head + key + apply_mask(data, key))

    def send_frame(self, opcode: int, payload: bytes, fin: bool = True) -> None:
        """Any one frame (binary messages, fragments, pings)."""
        if not self._close_sent:
            self._write(encode_frame(opcode, payload, fin))

    def ping(self, payload: bytes = b"") -> None:
        self.send_frame(OP_PING, payload)

    def close(self, code: int = 1000, reason: str = "") -> None:
        """Start the closing handshake; the server's close frame then closes the connection
        (see ``wait_closed``)."""
        if not self._close_sent and self.transport is not None:
            self._write(encode_frame(OP_CLOSE, close_payload(code, reason)))
            self._close_sent = True

    async def wait_closed(self, timeout: float = 5.0) -> None:
        """Until the connection is gone; after ``timeout`` it is dropped (no answer to our close)."""
        try:
            await asyncio.wait_for(asyncio.shield(self.closed), timeout)
        except TimeoutError:
            if self.transport is not None:
                self.transport.abort()
            await self.closed

    async def recv(self) -> str | bytes:
        """The next message (only when no ``on_message`` is set)."""
        message = await self._queue.get()
        if message is None:
            self._queue.put_nowait(None)  # later calls see the end too
            raise ConnectionClosed(self.close_code or 1006, self.close_reason)
        return message


async def connect(url: str, headers: dict[str, str] | None = None, on_message: MessageHandler | None = None,
                  timeout: float = 10.0) -> WebSocket:  # fmt: skip
    """Open ``ws://host:port/path`` and finish the handshake; raises ``HandshakeError`` when the
    server does not upgrade (the status line in the message)."""
    parts = urlsplit(url)
    if parts.scheme != "ws":
        raise ValueError(f"only ws:// URLs are supported, not {url!r}")
    host, port = parts.hostname or "127.0.0.1", parts.port or 80
    path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
    netloc = parts.netloc.rpartition("@")[2]
    loop = asyncio.get_running_loop()
    transport, ws = await asyncio.wait_for(
        loop.create_connection(lambda: WebSocket(netloc, path, headers, on_message), host, port), timeout
    )
    try:
        await asyncio.wait_for(asyncio.shield(ws.opened), timeout)
    except BaseException:
        transport.abort()
        raise
    return ws


# --- the load generator ----------------------------------------------------------------------

FLOOD_BURST = 20  # frames one UAV writes per turn when flat out (as the old generator: then yield)
MAX_ERRORS = 20
SLOTS = 100  # the ticker's send phases per period (1 ms apart at 10 Hz)

_scan = json.JSONDecoder().scan_once  # json.loads without its whitespace-skipping wrapper


class _Fleet:
    """What all simulated UAVs of this process share: counters, the phase, the send scheduler,
    and the messages received but not yet looked at.

    Checks are deferred: ``data_received`` only stamps and queues a lease, and the JSON work runs
    once the loop has read every socket that was ready. Otherwise the 1,000th socket of a tick
    would be stamped only after 999 leases had been parsed and checked, and the benchmark would
    report this process's own work as delivery latency."""

    def __init__(self, rate: float, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.period = 1.0 / rate
        self.latencies: list[float] = []
        self.outside = 0
        """Reports outside the lease they name (the protocol's compliance rule)."""
        self.refused = 0
        """Newer leases not flown by the client rule (the UAV not in them yet, or too late)."""
        self.missed = 0
        self.received = 0
        self.sent = 0
        self.errors: list[str] = []
        self.phase = "steady"  # → "flood" → "stop"
        self.pending: list[tuple[_Uav, str | bytes, float]] = []
        self.slots: list[list[_Uav]] = [[] for _ in range(SLOTS)]
        self.base = loop.time()
        self.next_slot = 0
        self.ticker: asyncio.TimerHandle | None = None

    def error(self, text: str) -> None:
        if len(self.errors) < MAX_ERRORS:
            self.errors.append(text)

    def received_message(self, uav: _Uav, message: str | bytes, now: float) -> None:
        if not self.pending:
            self.loop.call_soon(self._check_pending)
        self.pending.append((uav, message, now))

    def _check_pending(self) -> None:
        batch, self.pending = self.pending, []
        for uav, message, now in batch:
            uav.check(message, now)

    def schedule(self, uav: _Uav) -> None:
        """Steady reports for ``uav`` from a random phase of the period, as real UAVs' spread:
        one of ``SLOTS`` phases, all served by one timer. Measured at 1,000 UAVs: ~10% less CPU
        than a ``call_at`` per UAV and report (10,000 timer handles a second), ~25% less than a
        sleeping coroutine per UAV."""
        self.slots[random.randrange(SLOTS)].append(uav)
        if self.ticker is None:
            self.base = self.loop.time()
            self.next_slot = 0
            self.ticker = self.loop.call_at(self.base, self._tick)

    def _tick(self) -> None:
        """One timer for the whole fleet: every slot whose time has come (all of them since the
        last run, so a late wake-up catches up, as a late ``sleep`` did), then the next slot's."""
        self.ticker = None
        if self.phase != "steady":
            return
        # at least the slot this timer was set for: a timer may fire a little early (uvloop's
        # clock counts whole milliseconds), and waiting again for it would spin
        due = max(self.next_slot, int((self.loop.time() - self.base) / self.period * SLOTS))
        while self.next_slot <= due:
            now = time.time()
            for uav in self.slots[self.next_slot % SLOTS]:
                uav.report(now)
            self.next_slot += 1
        self.ticker = self.loop.call_at(self.base + self.next_slot * self.period / SLOTS, self._tick)

    def stop_steady(self) -> None:
        if self.ticker is not None:
            self.ticker.cancel()
            self.ticker = None


class _Uav:
    """One simulated UAV: reports its position at ``rate`` Hz (no coroutine of its own), and flies
    its leases by the protocol's client rule (``LeaseFollower``), so every report lies in the lease
    it names; that is checked too (``contains_one``, the core's compliance test)."""

    __slots__ = ("box", "encoded", "fleet", "flooding", "follower", "id", "payload", "tick", "token", "ws")

    def __init__(self, fleet: _Fleet, spec: dict, period: float) -> None:
        self.fleet = fleet
        self.id: str = spec["id"]
        self.token: str = spec["token"]
        self.follower = LeaseFollower(spec["start"], time.time(), SIM_MAX_SPEED, period)
        self.box: tuple[float, ...] | None = None  # the lease flown, widened by TOL, for ``contains_one``
        self.tick: int | None = None  # of the newest lease received
        self.ws: WebSocket | None = None
        self.payload: bytes | None = None  # the newest report, encoded
        self.encoded = 0.0  # when the payload's position was taken
        self.flooding = False

    async def run(self, url: str) -> None:
        """Connect, then join the send schedule."""
        f = self.fleet
        try:
            ws = await connect(
                f"{url}/v1/uavs/{self.id}/ws",
                {"Authorization": f"Bearer {self.token}"},
                lambda message, now: f.received_message(self, message, now),
            )
        except (OSError, HandshakeError, TimeoutError) as e:
            f.error(f"{self.id}: {str(e) or type(e).__name__}")
            return
        self.ws = ws
        ws.on_writable = self._writable
        ws.on_closed = self._closed
        if ws.closed.done():  # closed in the same breath as the 101 (Pharos's auth failures)
            self._closed(ws)
            return
        if f.phase == "stop":
            ws.close()
        elif f.phase == "flood":
            self.flood()
        else:
            f.schedule(self)

    def report(self, now: float | None = None) -> None:
        """One telemetry message, unless the socket is closed or its buffer full (a server that
        is not reading: skip the report rather than queue it): where the UAV is at ``now``, or,
        flat out (no ``now``), the last report again while it flies the same lease (inside it, so
        it still complies; encoding every one would cost the flood most of its rate)."""
        ws = self.ws
        if ws is None or ws.paused or ws.closed.done():
            return
        payload, f = self.payload, self.follower
        # where it is, and the lease it flies; a UAV holding since the last one: that one again
        if payload is None or (now is not None and self.encoded < f.holds_from):
            t = time.time() if now is None else now
            p, v = f.position(t), f.version
            if self.box is not None and not contains_one(self.box, *p):
                self.fleet.outside += 1
            payload = self.payload = f'{{"position":[{p[0]},{p[1]},{p[2]}],"lease_version":{v}}}'.encode()
            self.encoded = t
        ws.send_text(payload)
        self.fleet.sent += 1

    def flood(self) -> None:
        if not self.flooding:
            self.flooding = True
            self.fleet.loop.call_soon(self._burst)

    def _burst(self) -> None:
        """Flood phase: a burst of reports, then give the loop back (leases get read) and come
        again, until the transport says its buffer is full (``resume_writing`` restarts it)."""
        ws = self.ws
        if ws is None or ws.closed.done() or self.fleet.phase != "flood":
            self.flooding = False
            return
        for _ in range(FLOOD_BURST):
            if ws.paused:
                self.flooding = False
                return
            self.report()
        self.fleet.loop.call_soon(self._burst)

    def _writable(self) -> None:
        if self.fleet.phase == "flood" and not self.flooding:
            self.flooding = True
            self.fleet.loop.call_soon(self._burst)

    def stop(self) -> None:
        if self.ws is not None:
            self.ws.close()

    def _closed(self, ws: WebSocket) -> None:
        """Report a socket that ended before we asked it to (auth failure, deregistered, a
        protocol error, the server gone)."""
        if ws.error is not None:
            self.fleet.error(f"{self.id}: {ws.error}")
        elif ws.close_code is not None and not (self.fleet.phase == "stop" and ws.close_code == 1000):
            self.fleet.error(
                f"{self.id}: closed by the server with {ws.close_code} {ws.close_reason}".rstrip()
            )

    def check(self, message: str | bytes, now: float) -> None:
        """A message from the server, ``now`` being when its bytes arrived: count it, time it, and
        offer a lease to the follower (from then on the reports name it, if it took it)."""
        f = self.fleet
        text = message.decode() if isinstance(message, bytes) else message
        try:
            d = _scan(text, 0)[0]
        except (StopIteration, ValueError):
            d = None
        if not isinstance(d, dict) or d.get("type") != "lease":
            f.error(f"{self.id}: {text[:200]}")
            return
        f.received += 1
        f.latencies.append(now - d["issued_at"])
        if self.tick is not None and d["tick"] > self.tick + 1:
            f.missed += d["tick"] - self.tick - 1  # a slow socket gets only the newest lease
        self.tick = d["tick"]
        follower = self.follower
        if d["version"] <= follower.version:
            return  # the lease it flies, issued again (or a duplicate): nothing to do
        if follower.offer(LeaseMessage(d), now):  # (adopted when its bytes came)
            self.box = widened_one(d["min"], d["max"])
            self.payload = None
        else:
            f.refused += 1


async def client_main(spec: dict) -> dict:
    """The load generator: warm-up, ``seconds`` at ``rate`` Hz per UAV, ``flood_seconds`` flat out
    → per-phase counts and lease latencies, reports outside the lease they name, leases the client
    rule refused, ticks skipped, and errors. The warm-up starts once every socket is open;
    ``tick_ms`` (default 100) is the server's tick."""
    fleet = _Fleet(spec["rate"], asyncio.get_running_loop())
    period = spec.get("tick_ms", 100.0) / 1000  # the server's tick: a lease is flown in one
    uavs = [_Uav(fleet, u, period) for u in spec["uavs"]]
    # every socket open (or refused) before the warm-up starts, however long that takes
    await asyncio.gather(*(u.run(spec["url"]) for u in uavs), return_exceptions=True)
    await asyncio.sleep(spec["warmup"])
    fleet.latencies.clear()
    t0, sent0, recv0 = time.time(), fleet.sent, fleet.received
    await asyncio.sleep(spec["seconds"])
    t1, sent1, recv1 = time.time(), fleet.sent, fleet.received
    steady = {
        "latencies": list(fleet.latencies),
        "sent": sent1 - sent0,
        "received": recv1 - recv0,
        "t": [t0, t1],
    }
    fleet.phase = "flood"
    fleet.stop_steady()
    for u in uavs:
        if u.ws is not None:
            u.flood()
    f0, fs0 = time.time(), fleet.sent
    await asyncio.sleep(spec["flood_seconds"])
    f1, fs1 = time.time(), fleet.sent
    fleet.phase = "stop"
    for u in uavs:
        u.stop()
    await asyncio.gather(*(u.ws.wait_closed() for u in uavs if u.ws is not None))
    return {
        "steady": steady,
        "flood": {"sent": fs1 - fs0, "t": [f0, f1]},
        "outside": fleet.outside,
        "refused": fleet.refused,
        "missed": fleet.missed,
        "errors": fleet.errors,
    }


def client_entry(spec_path: str, out_path: str) -> None:
    """Run ``client_main`` on the spec in ``spec_path`` (on uvloop when installed), write its
    result to ``out_path`` as JSON."""
    spec = json.loads(Path(spec_path).read_text())
    try:
        import uvloop

        uvloop.install()
    except ImportError:
        pass
    result = asyncio.run(client_main(spec))
    Path(out_path).write_text(json.dumps(result))
