"""Lease delivery to one socket: straight to a writable socket, through the mailbox otherwise,
never out of order and never more than the newest one queued."""

from __future__ import annotations

import asyncio
import json

from service.sockets import Mailbox


class Socket:
    """An ASGI ``send`` with uvicorn sansio's shape: waits until writable, then writes."""

    def __init__(self) -> None:
        self.writable = asyncio.Event()
        self.writable.set()
        self.frames: list[str] = []

    async def send(self, message: dict) -> None:
        await self.writable.wait()
        self.frames.append(message["text"])


def test_direct_when_writable_mailbox_when_paused_and_in_order():
    async def main() -> None:
        sock = Socket()
        box = Mailbox("t", sock.send)
        assert box.try_send("1") and sock.frames == ["1"]
        sock.writable.clear()  # a slow reader: the transport is paused
        assert not box.try_send("2") and sock.frames == ["1"]  # nothing half-sent
        box.put("2")
        box.put("3")  # coalesced: only the newest waits
        assert box.busy  # so the tick keeps to the mailbox, in order

        async def sender() -> None:
            while (text := await box.get()) is not None:
                await sock.send({"type": "websocket.send", "text": text})

        task = asyncio.create_task(sender())
        await asyncio.sleep(0)
        sock.writable.set()
        await asyncio.sleep(0.01)
        assert sock.frames == ["1", "3"] and not box.busy
        assert box.try_send("4") and sock.frames == ["1", "3", "4"]
        box.close(4410, "gone")
        await asyncio.wait_for(task, 1)
        assert box.closing == (4410, "gone")

    asyncio.run(main())


class _Transport:
    def __init__(self) -> None:
        self.data = bytearray()

    def write(self, b: bytes) -> None:
        self.data += b


class _Proto:
    """What ``RawFrames`` reads of a uvicorn sansio socket (the real one is exercised by the
    socket tests in test_service.py, read by the websockets client library)."""

    def __init__(self) -> None:
        from websockets.protocol import State

        self.conn = type("Conn", (), {"state": State.OPEN})()
        self.transport = _Transport()
        self.writable = asyncio.Event()
        self.writable.set()
        self.close_sent = False
        self.disconnected = False

    async def send(self, message: dict) -> None:  # the ASGI send RawFrames hangs off
        raise AssertionError("RawFrames must not go through the ASGI send")


def test_raw_frames_parse_as_websocket_text_frames():
    from websockets.frames import TEXT, Frame
    from websockets.streams import StreamReader

    from service.sockets import RawFrames

    proto = _Proto()
    raw = RawFrames.of(proto.send)
    assert raw is not None and RawFrames.of(lambda m: None) is None
    texts = ["x" * 10, "é" * 62 + "x", "y" * 125, "z" * 126, '{"lease": "ü"}' * 30, "w" * 65535, "v" * 70_000]
    for t in texts:
        assert raw.write(t)
    reader = StreamReader()
    reader.feed_data(bytes(proto.transport.data))
    reader.feed_eof()
    for t in texts:
        parser = Frame.parse(reader.read_exact, mask=False)
        try:
            while True:
                next(parser)
        except StopIteration as done:
            frame = done.value
        assert frame.opcode == TEXT and frame.fin and not frame.rsv1
        assert frame.data.decode() == t
    assert not reader.buffer  # nothing left over
    # paused, closing or gone: nothing written, the mailbox carries it
    for attr, value in (("close_sent", True), ("disconnected", True)):
        p = _Proto()
        setattr(p, attr, value)
        assert not RawFrames.of(p.send).write("a") and not p.transport.data
    p = _Proto()
    p.writable.clear()
    assert not RawFrames.of(p.send).write("a") and not p.transport.data


def test_socket_handlers_give_way_to_a_due_tick_and_never_wait_for_one_that_will_not_come():
    """``Ticker.passed``: once a tick is due, a socket handler waits until it has run
    (the tick opens the gate with the next due time); when the tick loop ends, nobody waits."""
    from service.runtime import Service
    from service.settings import Settings

    async def main() -> None:
        loop = asyncio.get_running_loop()
        ticker = Service(Settings()).ticker
        assert ticker.tick_due == float("inf")  # not ticking yet: nobody waits
        ticker.tick_due = loop.time() - 0.01
        first, second = asyncio.create_task(ticker.passed()), asyncio.create_task(ticker.passed())
        await asyncio.sleep(0.05)
        assert not first.done() and not second.done()
        ticker.open_gate(loop.time() + 0.1)  # what the tick loop does after each tick
        await asyncio.sleep(0)
        assert first.done() and second.done() and ticker.tick_due > loop.time()
        ticker.tick_due = loop.time() - 0.01
        stuck = asyncio.create_task(ticker.passed())
        await asyncio.sleep(0)
        ticker.stopping = True
        await ticker.run()  # ends at once (stopping): the gate stays open for good
        await asyncio.sleep(0)
        assert stuck.done() and ticker.tick_due == float("inf")

    asyncio.run(main())


def test_an_operator_socket_whose_last_frame_was_not_sent_gets_a_snapshot_not_a_diff():
    """A diff must never overwrite an unsent frame: the socket would miss that tick's changes."""
    from airspace.osm import load_map
    from airspace.policy import load_policy
    from service.engine import Engine
    from service.operator_stream import OperatorStream
    from service.settings import DEFAULT_MAP, DEFAULT_MODEL
    from service.sockets import Mailbox

    engine = Engine(load_map(DEFAULT_MAP), load_policy(DEFAULT_MODEL))
    stream = OperatorStream(engine, lambda: {})
    fast, slow = Mailbox(), Mailbox()
    stream.publish(1, {fast, slow})
    assert json.loads(fast.latest)["type"] == "snapshot" == json.loads(slow.latest)["type"]
    fast.latest = None  # its sender sent the frame; the slow one's is still waiting
    stream.publish(2, {fast, slow})
    assert (json.loads(fast.latest)["type"], json.loads(fast.latest)["after"]) == ("diff", 1)
    assert json.loads(slow.latest)["type"] == "snapshot"
