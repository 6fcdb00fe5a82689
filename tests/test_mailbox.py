"""Lease delivery to one socket: straight to a writable socket, through the mailbox otherwise,
never out of order and never more than the newest one queued."""

from __future__ import annotations

import asyncio

from service.runtime import Mailbox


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

    from service.runtime import RawFrames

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
