"""A lean RFC 6455 WebSocket client on a raw ``asyncio.Protocol``: the load generator's
(``loadgen.client``) connection to the server.

Why not the ``websockets`` library here: the benchmark runs 1,000 simulated UAVs in one process,
and that library's per-message cost (frame objects, a queue and a task switch per ``recv``, ~30-40
µs) means the 1,000 lease frames of one tick take tens of milliseconds just to be dequeued, which
the benchmark then reports as server latency. Real UAVs are each their own device. This client
does the minimum RFC 6455 asks of a client (handshake and accept check, masked frames, control
frames, fragmentation, closing handshake) with callbacks instead of queues and tasks, and stamps
each message with the time its bytes reached the process, before any parsing.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import os
import socket
import struct
import time
from collections.abc import Callable
from typing import cast
from urllib.parse import urlsplit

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
