"""The sockets' side of the fan-out: one-slot mailboxes (a slow client skips to the newest lease
instead of queueing old ones or holding up the tick), text frames written straight to a uvicorn
transport, and the registry of open sockets that the tick and the actions address."""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .engine import TickResult


class RawFrames:
    """Text frames written straight to the transport of one uvicorn ``websockets-sansio`` socket.

    The fan-out writes ~10^4 lease frames a second; through the ASGI ``send`` each costs a
    coroutine, an event wait, a websockets ``Frame`` and its serialisation (~9 µs of Python on top
    of the ~4 µs system call). A server-to-client text frame is just a 2–10 byte header and the
    UTF-8 text (RFC 6455 §5.2: FIN, opcode 1, no mask), so it is built here and written whole,
    between any of the server's own frames (pings, closes). A connection with permessage-deflate
    still reads it: a frame without RSV1 is an uncompressed message (RFC 7692 §6), and the
    compressor's context never sees it.
    """

    __slots__ = ("conn", "open", "proto", "transport")

    def __init__(self, proto) -> None:
        from websockets.protocol import State

        self.proto = proto
        self.conn = proto.conn
        self.transport = proto.transport
        self.open = State.OPEN

    @classmethod
    def of(cls, send) -> RawFrames | None:
        """For the ``send`` of a uvicorn sansio socket, None for anything else."""
        proto = getattr(send, "__self__", None)
        needed = ("conn", "transport", "writable", "close_sent", "disconnected")
        if proto is None or not all(hasattr(proto, a) for a in needed) or proto.transport is None:
            return None
        if not hasattr(proto.conn, "state"):
            return None
        return cls(proto)

    def write(self, text: str) -> bool:
        """Write one text frame now; False (nothing written) when the socket is paused by a slow
        reader, closing or gone."""
        p = self.proto
        if p.disconnected or p.close_sent or not p.writable.is_set() or self.conn.state is not self.open:
            return False
        data = text.encode()
        n = len(data)
        if n < 126:
            head = bytes((0x81, n))
        elif n < 65536:
            head = b"\x81\x7e" + n.to_bytes(2, "big")
        else:
            head = b"\x81\x7f" + n.to_bytes(8, "big")
        try:
            self.transport.write(head + data)
        except (OSError, RuntimeError):
            return False  # the connection is going away: the sender task finds out and ends
        return True


class Mailbox:
    """The newest message for one socket, and a flag that there is one."""

    __slots__ = ("busy", "closing", "event", "latest", "raw", "send", "tick", "token_id")

    def __init__(self, token_id: str = "", send=None) -> None:
        self.event = asyncio.Event()
        self.latest: str | None = None
        #: the operator stream's: the tick of the frame last put here (-1: due a snapshot)
        self.tick = -1
        self.token_id = token_id
        self.closing: tuple[int, str] | None = None
        #: the raw ASGI send of a uvicorn ``websockets-sansio`` socket, for ``try_send``
        self.send = send
        self.raw = RawFrames.of(send) if send is not None else None
        #: its sender task is sending (or has a message waiting): keep to the mailbox, in order
        self.busy = False

    def try_send(self, text: str) -> bool:
        """Send at once, without a task switch, if the socket takes it right away.

        uvicorn's sansio ``send`` writes to the transport synchronously unless the transport is
        paused (a slow reader), in which case it suspends at its very first ``await``, before
        doing anything. So: run the coroutine one step; if it finished, the frame is written; if
        it suspended, close it (nothing was sent) and let the mailbox carry the message.
        (With ``RawFrames`` for the socket, the frame is written straight to the transport.)"""
        if self.raw is not None:
            return self.raw.write(text)
        coro = self.send({"type": "websocket.send", "text": text})
        try:
            coro.send(None)
        except StopIteration:
            return True
        except Exception:
            return False  # a closed socket: the sender task finds out and ends
        coro.close()
        return False

    def put(self, text: str) -> None:
        self.latest = text
        self.busy = True
        self.event.set()

    def close(self, code: int, reason: str) -> None:
        """Ask the socket's sender to close it (deregistered UAV, revoked token)."""
        self.closing = (code, reason)
        self.event.set()

    async def get(self) -> str | None:
        """The newest message, or None once the socket is to be closed (see ``closing``)."""
        self.busy = False
        await self.event.wait()
        self.busy = True
        self.event.clear()
        if self.closing is not None:
            return None
        text, self.latest = self.latest, None
        assert text is not None
        return text


class Sockets:
    """The mailboxes of the open sockets: each UAV's, by slot, and the operators'."""

    def __init__(self) -> None:
        self.uavs: dict[int, set[Mailbox]] = {}
        self.operators: set[Mailbox] = set()

    def add_uav(self, slot: int, box: Mailbox) -> None:
        self.uavs.setdefault(slot, set()).add(box)

    def remove_uav(self, slot: int, box: Mailbox) -> None:
        boxes = self.uavs.get(slot)
        if boxes is not None:
            boxes.discard(box)
            if not boxes:
                del self.uavs[slot]

    def deliver(self, result: TickResult, slot_of: dict[str, int]) -> None:
        """A tick's leases to their UAVs' sockets: at once where the socket takes it, else through
        its mailbox; not to a slot whose UAV left since the tick (another may have it now)."""
        boxes = self.uavs
        if not boxes:
            return
        for slot, uav, text in zip(result.slots.tolist(), result.uav_ids, result.texts, strict=True):
            if slot in boxes and slot_of.get(uav) == slot:
                for box in boxes[slot]:
                    if box.send is None or box.busy or not box.try_send(text):
                        box.put(text)

    def close_uav(self, slot: int, *, code: int, reason: str) -> None:
        """Close (and forget) the sockets of the UAV in ``slot``."""
        for box in self.uavs.pop(slot, ()):
            box.close(code, reason)

    def close_token(self, token_id: str, *, code: int, reason: str) -> None:
        """Close the sockets opened with a token."""
        for box in [*self.operators, *(b for bs in self.uavs.values() for b in bs)]:
            if box.token_id == token_id:
                box.close(code, reason)

    def count(self) -> tuple[int, int]:
        """(UAV sockets, operator sockets) open now."""
        return sum(map(len, self.uavs.values())), len(self.operators)
