"""The benchmark's own WebSocket client (loadgen/websocket.py): against the ``websockets`` library's
server as an independent RFC 6455 implementation, on hand-made frames for the parser's corner
cases; and the load generator on it (loadgen/client.py) against a real ``pharos serve``."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import random
import subprocess
import sys
from http import HTTPStatus

import numpy as np
import pytest
from service_server import ROOT, Server
from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed as LibConnectionClosed

from loadgen import client as bc
from loadgen import websocket as wsc

pytestmark = pytest.mark.anyio

WAIT = 30.0
"""Seconds that bound a wait for something that must happen (a hang), never how fast it does."""


async def until(check, what: str) -> None:
    """Yield to the loop until ``check()`` is true (``WAIT`` bounds a hang only)."""
    deadline = asyncio.get_running_loop().time() + WAIT
    while not check():
        assert asyncio.get_running_loop().time() < deadline, f"no {what} in {WAIT} s"
        await asyncio.sleep(0.01)


@pytest.fixture
def anyio_backend():
    return "asyncio"


# --- masking and frames ----------------------------------------------------------------------


def test_python_mask_matches_the_c_speedup():
    from websockets.speedups import apply_mask as c_mask

    rng = random.Random(0)
    for n in [0, 1, 2, 3, 4, 5, 7, 8, 125, 126, 1000, 65537]:
        data, key = rng.randbytes(n), rng.randbytes(4)
        assert wsc.mask_python(data, key) == c_mask(data, key)
        assert wsc.mask_python(wsc.mask_python(data, key), key) == data
    assert wsc.apply_mask is c_mask  # the fast one is the one in use


def test_masking_keys_are_fresh_per_frame():
    keys = {wsc.encode_frame(wsc.OP_TEXT, b"x")[2:6] for _ in range(3000)}  # crosses a pool refill
    assert len(keys) > 2990


def test_accept_key_is_rfc_6455s_example():
    assert wsc.accept_key("dGhlIHNhbXBsZSBub25jZQ==") == "s3pPLMBiTxaQ9kYGzzhZRbK+xOo="


class FakeTransport(asyncio.Transport):
    def __init__(self) -> None:
        super().__init__()
        self.out = bytearray()
        self.closing = False

    def write(self, data) -> None:
        self.out += data

    def is_closing(self) -> bool:
        return self.closing

    def close(self) -> None:
        self.closing = True

    def abort(self) -> None:
        self.closing = True

    def get_extra_info(self, name, default=None):
        return default


def server_frame(op: int, payload: bytes, fin: bool = True, masked: bool = False) -> bytes:
    """A server-to-client frame, built by hand (unmasked unless told)."""
    n = len(payload)
    b1 = 0x80 if masked else 0
    head = bytes([(0x80 if fin else 0) | op])
    if n < 126:
        head += bytes([b1 | n])
    elif n < 65536:
        head += bytes([b1 | 126]) + n.to_bytes(2, "big")
    else:
        head += bytes([b1 | 127]) + n.to_bytes(8, "big")
    if masked:
        head += b"\0\0\0\0"
    return head + payload


def opened_socket() -> tuple[wsc.WebSocket, FakeTransport]:
    """A client after a valid 101, on a fake transport."""
    ws = wsc.WebSocket("example:80", "/", None)
    t = FakeTransport()
    ws.connection_made(t)
    ws.data_received(
        b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        + f"Sec-WebSocket-Accept: {wsc.accept_key(ws.key)}\r\n\r\n".encode()
    )
    assert ws.opened.done() and ws.opened.exception() is None
    t.out.clear()
    return ws, t


def unmask_client_frames(data: bytes) -> list[tuple[int, bytes]]:
    """Client frames (each must be masked) as (first byte, payload)."""
    out, i = [], 0
    while i < len(data):
        b0, b1 = data[i], data[i + 1]
        assert b1 & 0x80, "a client frame must be masked"
        n, h = b1 & 0x7F, 2
        if n == 126:
            n, h = int.from_bytes(data[i + 2 : i + 4], "big"), 4
        elif n == 127:
            n, h = int.from_bytes(data[i + 2 : i + 10], "big"), 10
        key = data[i + h : i + h + 4]
        out.append((b0, wsc.mask_python(data[i + h + 4 : i + h + 4 + n], key)))
        i += h + 4 + n
    return out


async def test_parser_reassembles_fragments_across_any_chunking():
    """A fragmented text message with a ping between its fragments, plus 16- and 64-bit lengths,
    fed in chunks of every size from 1 byte: the same messages, one pong per ping, and all
    messages of one chunk share that chunk's receipt time."""
    big, huge = "b" * 300, "h" * 70_000
    stream = (
        server_frame(wsc.OP_TEXT, b"frag", fin=False)
        + server_frame(wsc.OP_PING, b"p1")
        + server_frame(wsc.OP_CONT, "mént".encode(), fin=False)
        + server_frame(wsc.OP_CONT, b"ed", fin=True)
        + server_frame(wsc.OP_TEXT, big.encode())
        + server_frame(wsc.OP_BINARY, b"\x00\xff")
        + server_frame(wsc.OP_TEXT, huge.encode())
    )
    for size in [1, 2, 3, 7, 126, 4096, len(stream)]:
        ws, t = opened_socket()
        got: list[tuple[str | bytes, float]] = []
        ws.on_message = lambda m, now, got=got: got.append((m, now))
        for i in range(0, len(stream), size):
            ws.data_received(stream[i : i + size])
        assert [m for m, _ in got] == ["fragménted", big, b"\x00\xff", huge], size
        assert unmask_client_frames(bytes(t.out)) == [(0x80 | wsc.OP_PONG, b"p1")]
        assert ws.error is None
    assert len({now for _, now in got}) == 1  # one chunk: one receipt time


@pytest.mark.parametrize(
    ("frame", "code"),
    [
        (server_frame(wsc.OP_TEXT, b"x", masked=True), 1002),  # servers must not mask
        (server_frame(wsc.OP_CONT, b"x"), 1002),  # nothing to continue
        (server_frame(wsc.OP_PING, b"x", fin=False), 1002),  # fragmented control frame
        (server_frame(0x3, b"x"), 1002),  # reserved opcode
        (bytes([0xC1, 0x01]) + b"x", 1002),  # RSV1 without an extension
        (server_frame(wsc.OP_TEXT, b"\xff\xfe"), 1007),  # not UTF-8
        (server_frame(wsc.OP_TEXT, b"a", fin=False) + server_frame(wsc.OP_TEXT, b"b"), 1002),
        (server_frame(wsc.OP_CLOSE, (1005).to_bytes(2, "big")), 1002),  # a code for reports only
        (server_frame(wsc.OP_CLOSE, b"\x03"), 1002),  # a 1-byte close body
        (bytes([0x81, 127]) + (wsc.MAX_MESSAGE + 1).to_bytes(8, "big"), 1009),  # refused before it comes
    ],
)
async def test_protocol_errors_close_with_the_right_code(frame, code):
    ws, t = opened_socket()
    ws.data_received(frame)
    assert ws.error and ws.error.startswith("protocol error")
    (b0, payload), *_ = unmask_client_frames(bytes(t.out))
    assert b0 == 0x80 | wsc.OP_CLOSE and int.from_bytes(payload[:2], "big") == code
    assert t.closing


async def test_bad_upgrade_responses_are_refused():
    upgrade = b"HTTP/1.1 101 OK\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
    for response, words in [
        (upgrade + b"Sec-WebSocket-Accept: nope\r\n\r\n", "Accept"),
        (upgrade + b"Sec-WebSocket-Accept: {a}\r\nSec-WebSocket-Extensions: permessage-deflate\r\n\r\n",
         "extension"),
        (b"HTTP/1.1 101 OK\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {a}\r\n\r\n", "Upgrade"),
        (b"HTTP/1.1 500 Internal Server Error\r\nContent-Length: 4\r\n\r\noops", "'HTTP/1.1 500"),
    ]:  # fmt: skip
        ws = wsc.WebSocket("example:80", "/", None)
        t = FakeTransport()
        ws.connection_made(t)
        ws.data_received(response.replace(b"{a}", wsc.accept_key(ws.key).encode()))
        with pytest.raises(wsc.HandshakeError, match=words):
            ws.opened.result()
        assert t.closing


# --- against the websockets library's server -------------------------------------------------


@pytest.fixture
async def lib_server():
    """A ``websockets`` server: echoes, and on request fragments, pings or closes."""
    seen: dict = {"go": asyncio.Event()}

    async def handler(conn) -> None:
        seen["headers"] = dict(conn.request.headers.raw_items())
        try:
            async for msg in conn:
                if msg == "fragment":
                    await conn.send(["one ", "two ", "three"])
                elif msg == "ping":
                    await (await conn.ping(b"are you there"))
                    await conn.send("ponged")
                elif msg == "close":
                    await conn.close(4001, "bye now")
                elif msg == "stall":  # stop reading until told (our sends back up), then drain
                    await seen["go"].wait()
                    async for _ in conn:
                        seen["drained"] = seen.get("drained", 0) + 1
                else:
                    await conn.send(msg)
        except LibConnectionClosed:
            pass
        seen["close_rcvd"] = conn.protocol.close_rcvd

    def process_request(conn, request):
        if request.path == "/forbidden":
            return conn.respond(HTTPStatus.FORBIDDEN, "go away\n")
        return None

    async with serve(handler, "127.0.0.1", 0, process_request=process_request, max_size=None) as server:
        port = server.sockets[0].getsockname()[1]
        try:
            yield f"ws://127.0.0.1:{port}", seen
        finally:
            seen["go"].set()  # a stalled handler must end for the server to close


async def test_handshake_and_masked_frames_both_ways(lib_server):
    url, seen = lib_server
    ws = await wsc.connect(url + "/echo", {"Authorization": "Bearer secret"})
    for n in [0, 1, 125, 126, 65535, 65536, 200_000]:  # 7-, 16- and 64-bit lengths, each way
        text = "".join(random.choice("aé€😀") for _ in range(n // 4)) if n else ""
        ws.send_text(text)
        assert await asyncio.wait_for(ws.recv(), WAIT) == text
    blob = os.urandom(1000)
    ws.send_frame(wsc.OP_BINARY, blob)
    assert await asyncio.wait_for(ws.recv(), WAIT) == blob
    headers = {k.lower(): v for k, v in seen["headers"].items()}
    assert headers["authorization"] == "Bearer secret"
    assert (
        len(base64.b64decode(headers["sec-websocket-key"])) == 16 and headers["sec-websocket-key"] == ws.key
    )
    assert "sec-websocket-extensions" not in headers  # no permessage-deflate offered
    ws.close()
    await ws.wait_closed(WAIT)
    assert ws.close_code == 1000 and ws.error is None
    await until(lambda: "close_rcvd" in seen, "close frame at the server")
    assert seen["close_rcvd"].code == 1000


async def test_fragmented_message_and_ping(lib_server):
    url, _ = lib_server
    ws = await wsc.connect(url)
    ws.send_text("fragment")
    assert await asyncio.wait_for(ws.recv(), WAIT) == "one two three"
    ws.send_text("ping")  # the server answers only after our pong
    assert await asyncio.wait_for(ws.recv(), WAIT) == "ponged"
    ws.close()
    await ws.wait_closed(WAIT)


async def test_server_close_code_is_reported_and_echoed(lib_server):
    url, seen = lib_server
    ws = await wsc.connect(url)
    ws.send_text("close")
    with pytest.raises(wsc.ConnectionClosed) as e:
        await asyncio.wait_for(ws.recv(), WAIT)
    assert (e.value.code, e.value.reason) == (4001, "bye now")
    assert (ws.close_code, ws.close_reason) == (4001, "bye now")
    await ws.wait_closed(WAIT)
    await until(lambda: "close_rcvd" in seen, "close frame at the server")
    assert seen["close_rcvd"].code == 4001  # our answer echoed the code


async def test_flood_stops_at_a_full_buffer_and_resumes(lib_server):
    """Flat out against a server that stopped reading: the writer pauses with a bounded buffer
    instead of growing it, and goes on once the server reads again."""
    url, seen = lib_server
    fleet = bc._Fleet(10.0, asyncio.get_running_loop())
    uav = bc._Uav(fleet, {"id": "u", "token": "t", "start": [1.0, 2.0, 3.0]}, 0.1)
    ws = await wsc.connect(url)
    uav.ws, ws.on_writable = ws, uav._writable
    uav.payload = b'{"position":[1.0,2.0,3.0]}' + b" " * 16_000  # fill the socket buffers sooner
    ws.send_text("stall")
    fleet.phase = "flood"
    uav.flood()
    sizes, last, still = [], -1, 0
    for _ in range(500):  # until no send for 0.2 s: the kernel's buffers are full too
        await asyncio.sleep(0.01)
        sizes.append(ws.transport.get_write_buffer_size())
        still, last = (still + 1 if fleet.sent == last else 0), fleet.sent
        if still >= 20:
            break
    assert still >= 20 and ws.paused, "the flood did not stop at a full buffer"
    assert max(sizes) < 128 * 2**10  # the high-water mark (64 KiB) and at most one more frame
    sent = fleet.sent
    seen["go"].set()
    await until(lambda: fleet.sent > sent and seen.get("drained", 0) > 0, "sends after the server read")
    # (resume_writing restarted the bursts)
    fleet.phase = "stop"
    ws.close()
    await ws.wait_closed(WAIT)


async def test_refused_upgrade_gives_the_status_line(lib_server):
    url, _ = lib_server
    with pytest.raises(wsc.HandshakeError, match="HTTP/1.1 403 Forbidden") as e:
        await wsc.connect(url + "/forbidden")
    assert e.value.status == 403


# --- against a real pharos serve -------------------------------------------------------------


@pytest.fixture(scope="module")
def pharos(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("bench-client")) as s:
        yield s


def fleet(server: Server, n: int, prefix: str) -> list[dict]:
    """``n`` registered UAVs at free cells of the default map, as ``run_one`` places them."""
    from airspace.osm import load_map
    from service.settings import DEFAULT_MAP

    world = load_map(DEFAULT_MAP)
    rng = np.random.default_rng(1)
    starts = world.cell_centre(world.sample_cells(rng, n, destinations=False))
    dests = world.cell_centre(world.sample_cells(rng, n))
    admin, uavs = server.client(), []
    for i in range(n):
        r = admin.post(
            "/v1/uavs", json={"id": f"{prefix}-{i}", "destination": {"position": dests[i].tolist()}}
        )
        assert r.status_code == 201, r.text
        uavs.append({"id": f"{prefix}-{i}", "token": r.json()["token"], "start": starts[i].tolist()})
    return uavs


async def test_load_generator_against_pharos(pharos):
    uavs = fleet(pharos, 5, "lg")
    spec = {"url": pharos.url.replace("http", "ws"), "uavs": uavs, "rate": 10.0, "seconds": 2.0,
            "flood_seconds": 0.3, "warmup": 0.5}  # fmt: skip
    r = await bc.client_main(spec)
    assert r["errors"] == []
    assert r["outside"] == 0  # every report lies in the lease it names, however slow the machine
    steady = r["steady"]
    # frames flow both ways (how many in 2 s is the machine's speed, not the client's)
    assert steady["sent"] > 0 and steady["received"] > 0 and r["flood"]["sent"] > 0
    lat = np.array(steady["latencies"])
    assert len(lat) == steady["received"] and (lat > -1e-3).all()  # issued_at is rounded to the ms
    assert set(r) == {"steady", "flood", "outside", "refused", "missed", "errors"}
    json.dumps(r)


async def test_wrong_token_is_close_code_4401(pharos):
    (uav,) = fleet(pharos, 1, "wrong")
    url = f"{pharos.url.replace('http', 'ws')}/v1/uavs/{uav['id']}/ws"
    ws = await wsc.connect(url, {"Authorization": "Bearer not-a-token"})
    with pytest.raises(wsc.ConnectionClosed) as e:
        await asyncio.wait_for(ws.recv(), WAIT)
    assert e.value.code == 4401
    spec = {"url": pharos.url.replace("http", "ws"), "uavs": [uav | {"token": "not-a-token"}], "rate": 10.0,
            "seconds": 0.2, "flood_seconds": 0.1, "warmup": 0.3}  # fmt: skip
    r = await bc.client_main(spec)
    assert len(r["errors"]) == 1 and "4401" in r["errors"][0], r["errors"]
    assert r["steady"]["received"] == 0


def test_client_entry_runs_on_uvloop_as_run_one_starts_it(pharos, tmp_path):
    """The process ``run_one`` starts: spec file in, result file out, on uvloop."""
    spec = {"url": pharos.url.replace("http", "ws"), "uavs": fleet(pharos, 3, "entry"), "rate": 10.0,
            "seconds": 2.0, "flood_seconds": 0.2, "warmup": 0.5}  # fmt: skip
    sp, op = tmp_path / "spec.json", tmp_path / "out.json"
    sp.write_text(json.dumps(spec))
    code = (
        "import asyncio, uvloop; from loadgen import client as bc; "
        f"bc.client_entry({str(sp)!r}, {str(op)!r}); "
        "assert isinstance(asyncio.get_event_loop_policy(), uvloop.EventLoopPolicy)"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=120)
    r = json.loads(op.read_text())
    assert r["errors"] == [] and r["outside"] == 0 and r["steady"]["received"] > 0
