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
