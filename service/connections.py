"""Limits on the server's connections that uvicorn does not set itself: a deadline for a request to
arrive whole, and a cap on the connections open at once from one remote address
(docs/protocol.md, "Connection limits")."""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections import Counter
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .settings import Settings

log = logging.getLogger("pharos.connections")

#: seconds between two warnings about refused connections (the ones between are counted)
REFUSED_LOG_EVERY = 10.0


class Limits:
    """The connections open per remote address, shared by the protocols of one server."""

    def __init__(self, request_timeout: float, per_ip: int) -> None:
        self.request_timeout = request_timeout
        self.per_ip = per_ip
        self.open: Counter[str] = Counter()
        #: the address each counted connection's transport was counted for (an upgrade hands the
        #: transport to a WebSocket protocol, whose end releases it)
        self.counted: dict[asyncio.BaseTransport, str] = {}
        self.refused = 0
        self.logged_at = -REFUSED_LOG_EVERY

    def admit(self, transport: asyncio.BaseTransport, ip: str | None) -> bool:
        """Count a new connection; False (not counted) when its address has ``per_ip`` open."""
        if ip is None or not self.per_ip:
            return True
        if self.open[ip] >= self.per_ip:
            self.refused += 1
            now = time.monotonic()
            if now - self.logged_at >= REFUSED_LOG_EVERY:
                log.warning("refused %d connection(s) over max_connections_per_ip=%d (the last from %s)",
                            self.refused, self.per_ip, ip)  # fmt: skip
                self.refused, self.logged_at = 0, now
            return False
        self.open[ip] += 1
        self.counted[transport] = ip
        return True

    def release(self, transport: asyncio.BaseTransport) -> None:
        ip = self.counted.pop(transport, None)
        if ip is not None:
            self.open[ip] -= 1
            if not self.open[ip]:
                del self.open[ip]

    def refusal(self, ip: str) -> bytes:
        """The whole HTTP response to a connection over the cap (then the server closes it)."""
        detail = f"too many connections from {ip}: at most {self.per_ip} at once (max_connections_per_ip)"
        body = json.dumps({"detail": detail}).encode()
        head = (
            "HTTP/1.1 429 Too Many Requests\r\ncontent-type: application/json\r\n"
            f"content-length: {len(body)}\r\nretry-after: 1\r\nconnection: close\r\n\r\n"
        )
        return head.encode() + body


def guarded(limits: Limits, http: type[asyncio.Protocol], ws: type[asyncio.Protocol] | None):
    """Subclasses of uvicorn's HTTP and WebSocket protocol classes (``http`` and ``ws``, for
    ``uvicorn.run(http=..., ws=...)``) that keep ``limits``.

    uvicorn's ``timeout_keep_alive`` closes a connection that sends nothing *after* a response,
    and any byte disarms it, so one that never sends a whole request stays open for good. Here
    each request must arrive whole (head and body) within ``request_timeout``: counted from the
    connection's start for the first, from its first byte for the next ones on a keep-alive
    connection (idle time between requests stays ``timeout_keep_alive``'s). A WebSocket upgrade
    counts as a whole request; from then on the protocol's pings find a dead peer."""

    class GuardedHttp(http):  # type: ignore[misc, valid-type]
        # its own names start with pharos_: uvicorn's classes have a `deadline` of their own

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            ip = self.client[0] if self.client else None
            self.pharos_refused = None if limits.admit(transport, ip) else ip
            self.pharos_between = False  # a response was sent and the next request has not begun
            self.pharos_request = None  # the cycle of the last request that arrived whole
            self.pharos_deadline = self.loop.call_later(limits.request_timeout, self.pharos_too_slow)

        def data_received(self, data: bytes) -> None:
            if self.pharos_refused is not None:
                self.transport.write(limits.refusal(self.pharos_refused))
                self.pharos_refused = None
                self.transport.close()
                return
            if self.pharos_between:  # the first byte of the next request
                self.pharos_between = False
                self.pharos_deadline = self.loop.call_later(limits.request_timeout, self.pharos_too_slow)
            super().data_received(data)
            cycle = self.cycle
            if self.transport.get_protocol() is not self or (
                cycle is not None and cycle is not self.pharos_request and not cycle.more_body
            ):
                self.pharos_request = cycle
                self.pharos_deadline.cancel()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self.pharos_between = True

        def pharos_too_slow(self) -> None:
            if not self.transport.is_closing() and self.transport.get_protocol() is self:
                log.debug("closed a connection from %s: no whole request in %g s", self.client,
                          limits.request_timeout)  # fmt: skip
                self.transport.close()

        def connection_lost(self, exc) -> None:
            self.pharos_deadline.cancel()
            limits.release(self.transport)
            super().connection_lost(exc)

    if ws is None:
        return GuardedHttp, None

    class GuardedWs(ws):  # type: ignore[misc, valid-type]
        def connection_lost(self, exc) -> None:
            limits.release(self.transport)
            super().connection_lost(exc)

    return GuardedHttp, GuardedWs


def protocols(settings: Settings) -> tuple[type[asyncio.Protocol], type[asyncio.Protocol] | None]:
    """uvicorn's own protocol classes (its ``auto`` HTTP one, the ``ws`` setting's WebSocket one),
    kept by one server's limits: ``http`` and ``ws`` for ``uvicorn.run``."""
    from uvicorn.config import WS_PROTOCOLS
    from uvicorn.importer import import_from_string
    from uvicorn.protocols.http.auto import AutoHTTPProtocol

    ws = WS_PROTOCOLS.get(settings.ws, settings.ws)
    limits = Limits(settings.request_timeout, settings.max_connections_per_ip)
    return guarded(limits, AutoHTTPProtocol, import_from_string(ws) if ws else None)
