"""Connections a real server closes or refuses by itself: one that sends no whole request within
``request_timeout`` (nothing, half a request, a trickle, half a body, half a WebSocket handshake),
an idle keep-alive one, a WebSocket that leaves the server's ping unanswered, and one over the
per-address cap (429)."""

from __future__ import annotations

import base64
import contextlib
import os
import re
import socket
import time

import httpx
import pytest
from service_server import Server
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

REQUEST_TIMEOUT = 1.0
IDLE_TIMEOUT = 1.0
PING = 3.0
CAP = 5
MARGIN = 20.0
"""Seconds past a timeout by which the server must have closed: a bound on a hang, never a
measure of speed (CI runs on two busy cores)."""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(
        tmp_path_factory.mktemp("limits"), request_timeout=REQUEST_TIMEOUT, idle_timeout=IDLE_TIMEOUT,
        ws_ping_interval=PING, max_connections_per_ip=CAP,
    ) as s:  # fmt: skip
        yield s


def open_tcp(server: Server) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    s.settimeout(0.1)
    return s


def until_closed(s: socket.socket, bound: float, trickle: bytes = b"") -> tuple[float, bytes]:
    """Seconds (since now) until the server closes ``s``, and what it sent meanwhile; with
    ``trickle``, one byte of it is sent every 0.1 s (a slow client, never idle)."""
    t0, got = time.monotonic(), b""
    while (elapsed := time.monotonic() - t0) < bound:
        try:
            if trickle:
                s.send(trickle[:1])
                trickle = trickle[1:]
            data = s.recv(65536)
        except TimeoutError:
            continue
        except (ConnectionResetError, BrokenPipeError):
            return elapsed, got
        if not data:
            return elapsed, got
        got += data
    raise AssertionError(f"still open after {bound:g} s; it sent {got[:200]!r}")


@pytest.mark.parametrize(
    "sent",
    [
        b"",  # nothing at all
        b"GET /healthz HTTP/1.1\r\nHost: x\r\n",  # the head without its blank line
        b"POST /v1/uavs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 100\r\n\r\n{",  # the head and 1 byte of a 100-byte body
        b"GET /v1/airspace/ws HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Version: 13\r\n",  # a WebSocket handshake, never finished
    ],
    ids=["nothing", "half-a-head", "half-a-body", "half-a-handshake"],
)
def test_a_connection_without_a_whole_request_is_closed_after_the_request_timeout(server, sent):
    t0 = time.monotonic()
    with open_tcp(server) as s:
        s.sendall(sent)
        _, got = until_closed(s, REQUEST_TIMEOUT + MARGIN)
    assert time.monotonic() - t0 >= 0.9 * REQUEST_TIMEOUT  # not before its time
    assert got == b""  # closed, not answered


def test_a_request_trickled_byte_by_byte_is_closed_at_the_deadline(server):
    """Bytes keep coming (each would reset uvicorn's keep-alive timer), but no whole request."""
    head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 1000
    with open_tcp(server) as s:
        elapsed, got = until_closed(s, REQUEST_TIMEOUT + MARGIN, trickle=head)
    assert got == b"" and elapsed < REQUEST_TIMEOUT + MARGIN


def test_keep_alive_connections_are_closed_when_idle_and_when_the_next_request_stalls(server):
    ok = b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"
    for then in (b"", b"GET /healthz HTTP/1.1\r\n"):  # idle; the next request begun, never ended
        with open_tcp(server) as s:
            s.sendall(ok)
            deadline, got = time.monotonic() + MARGIN, b""
            while b"\r\n\r\n" not in got:
                assert time.monotonic() < deadline, "no answer to a whole request"
                try:
                    got += s.recv(65536)
                except TimeoutError:
                    pass
            assert got.startswith(b"HTTP/1.1 200")
            s.sendall(then)
            t0 = time.monotonic()
            elapsed, _ = until_closed(s, max(IDLE_TIMEOUT, REQUEST_TIMEOUT) + MARGIN)
            assert time.monotonic() - t0 >= 0.9 * min(IDLE_TIMEOUT, REQUEST_TIMEOUT)


def test_a_websocket_that_does_not_answer_pings_is_closed_with_1011(server):
    key = base64.b64encode(os.urandom(16))
    with open_tcp(server) as s:
        s.sendall(
            b"GET /v1/airspace/ws?access_token=" + server.admin_token.encode() + b" HTTP/1.1\r\nHost: x\r\n"
            b"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n"
            b"Sec-WebSocket-Key: " + key + b"\r\n\r\n"
        )  # then reads, but never answers the server's pings
        elapsed, got = until_closed(s, 2 * PING + MARGIN)
    assert got.startswith(b"HTTP/1.1 101")
    assert elapsed >= PING  # after a ping went unanswered, not before
    assert re.search(rb"\x88[\x02-\x7d]\x03\xf3", got), got[-100:]  # a close frame, code 1011


def test_connections_over_the_per_address_cap_are_refused_with_429(server):
    url = server.url.replace("http", "ws") + f"/v1/airspace/ws?access_token={server.admin_token}"
    with contextlib.ExitStack() as stack:
        held = []
        deadline = time.monotonic() + MARGIN  # earlier tests' connections may still be closing
        while len(held) < CAP:
            try:
                held.append(stack.enter_context(connect(url, open_timeout=10)))
            except InvalidStatus as e:
                assert e.response.status_code == 429 and time.monotonic() < deadline, e
                time.sleep(0.1)
        r = httpx.get(server.url + "/healthz", timeout=10)
        assert r.status_code == 429 and "max_connections_per_ip" in r.json()["detail"], r.text
        assert r.headers["retry-after"] == "1"
        with pytest.raises(InvalidStatus) as refused:
            connect(url, open_timeout=10)
        assert refused.value.response.status_code == 429
        for ws in held:  # the held sockets still stream (and answer pings: a live client stays)
            assert ws.recv(timeout=MARGIN)
        held.pop().close()
        deadline = time.monotonic() + MARGIN
        while (r := httpx.get(server.url + "/healthz", timeout=10)).status_code == 429:
            assert time.monotonic() < deadline, "a closed connection still counts"
            time.sleep(0.1)
        assert r.status_code == 200
    assert "refused" in server.log() and "max_connections_per_ip=5" in server.log()
