"""The per-UAV WebSocket ``/v1/uavs/{id}/ws``, as raw ASGI.

Telemetry in (one JSON ``Telemetry`` per message), this UAV's lease out every tick. It carries
most of the service's messages (10 per UAV per second each way), so it skips Starlette's
WebSocket wrapper and the middleware stack: an ASGI layer in front of the app takes these
connections and talks to the server's ``receive``/``send`` directly.

Bad messages get ``{"type": "error", ...}`` and the socket stays open; auth failures close it
with code 4401 (no/unknown token), 4403 (another UAV's token) or 4404 (unknown UAV); a
deregistered UAV's socket closes with 4410, a revoked token's with 4401.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
from urllib.parse import parse_qs

from fastapi import HTTPException
from pydantic import ValidationError

from .. import actions
from ..engine import EngineError
from ..runtime import Service
from ..schemas import Telemetry
from ..sockets import Mailbox
from .deps import authenticate, uav_access

PATH = re.compile(r"/v1/uavs/([A-Za-z0-9._:-]{1,64})/ws")
#: messages per socket per tick handled without yielding (a UAV at 10 Hz sends one)
BURST = 20


class UavSockets:
    """ASGI wrapper: ``/v1/uavs/{id}/ws`` here, everything else to ``app``."""

    def __init__(self, app, fastapi_app):
        self.app = app
        self.fastapi_app = fastapi_app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "websocket" and (m := PATH.fullmatch(scope["path"])):
            svc: Service | None = getattr(self.fastapi_app.state, "service", None)
            if svc is not None:
                return await serve(svc, m[1], scope, receive, send)
        return await self.app(scope, receive, send)


async def _close(send, code: int, reason: str) -> None:
    await send({"type": "websocket.close", "code": code, "reason": reason[:120]})


async def serve(svc: Service, uav_id: str, scope, receive, send) -> None:
    message = await receive()
    if message["type"] != "websocket.connect":
        return
    headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
    query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
    await send({"type": "websocket.accept"})  # accept first: clients then read our close code
    try:
        token = (query.get("access_token") or [None])[0]
        who = uav_access(uav_id, authenticate(svc, headers.get("authorization"), token))
        if svc.zoned:
            from ..zoned import serve_socket

            return await serve_socket(svc, uav_id, who, scope, receive, send)
        slot = svc.engine.slot(uav_id)
    except HTTPException as e:
        return await _close(send, 4000 + e.status_code, str(e.detail))
    except EngineError as e:
        return await _close(send, 4404, e.message)
    direct = svc.settings.ws == "websockets-sansio"  # see Mailbox.try_send
    box = Mailbox(who.token_id, send if direct else None)
    svc.sockets.add_uav(slot, box)
    if (lease := svc.engine.lease_text(slot)) is not None:
        box.put(lease)
    sender = asyncio.create_task(_send_leases(send, box))
    engine, ticker = svc.engine, svc.ticker
    validate = Telemetry.model_validate_json
    tick, count = -1, 0
    clock = asyncio.get_running_loop().time
    try:
        while True:
            # a socket with a backlog (far above 10 Hz) takes turns with the others and gives way
            # to the tick: queued messages come back from receive() without a task switch, so a
            # flood on 1,000 sockets would otherwise run for a long time before the tick's turn.
            # Giving way before receive(): the server reads more from a socket only once its
            # queue is empty, so a socket waiting here does not make the loop parse new frames
            if clock() >= ticker.tick_due:
                await ticker.passed()
            message = await receive()
            if engine.tick != tick:
                tick, count = engine.tick, 0
            count += 1
            if count > BURST and count % 4 == 0:  # past the burst, a turn every 4 messages
                await asyncio.sleep(0)
            if message["type"] != "websocket.receive":
                break  # websocket.disconnect
            text = message.get("text")
            if text is None:
                text = (message.get("bytes") or b"").decode("utf-8", "replace")

            try:
                actions.ingest(svc, uav_id, validate(text))
            except ValidationError as e:
                errors = [(".".join(map(str, x["loc"])), x["msg"]) for x in e.errors()]
                await send({"type": "websocket.send", "text": _error(422, errors)})
            except EngineError as e:
                await send({"type": "websocket.send", "text": _error(e.status, [(e.field, e.message)])})
            if box.closing is not None:
                break  # deregistered (that closes its mailboxes) or its token revoked meanwhile
    except OSError:
        pass
    finally:
        if box.closing is not None and not sender.done():
            with contextlib.suppress(Exception):
                await asyncio.wait_for(sender, 1.0)  # let it send the close frame
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender
        svc.sockets.remove_uav(slot, box)


async def _send_leases(send, box: Mailbox) -> None:
    while True:
        text = await box.get()
        if text is None:
            code, reason = box.closing or (1000, "")
            await _close(send, code, reason)
            return
        await send({"type": "websocket.send", "text": text})


def _error(status: int, items: list[tuple[str, str]]) -> str:
    return json.dumps(
        {"type": "error", "status": status, "detail": [{"field": f, "message": m} for f, m in items]}
    )
