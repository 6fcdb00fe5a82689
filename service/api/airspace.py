"""The airspace as a whole: snapshot, map, metrics, the lease audit log, the operator stream."""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Response, WebSocket, WebSocketDisconnect

from ..runtime import Service
from ..schemas import Airspace, Error, MapView, Metrics, MetricsHistory
from ..sockets import Mailbox
from ..store.base import LOG_PAGE_BYTES
from ..ticker import HISTORY_FIELDS
from ..views import UavSnapshot, airspace_json, history_json
from .deps import ERRORS, Svc, principal, refuse, require_operator, ws_principal

router = APIRouter(prefix="/v1", tags=["airspace"], responses=ERRORS)
#: a lease-log page's cursor, as its ``next`` link names it
LogCursor = Annotated[
    str | None,
    Query(
        max_length=64, pattern=r"^[0-9]{1,20}-[0-9]{1,20}$", description="the cursor of a page's next link"
    ),
]
#: seconds an operator socket waits for its first tick before it gets the airspace as it is
FIRST_FRAME_S = 1.0


@router.get(
    "/airspace",
    response_model=Airspace,
    summary="Snapshot: UAVs, leases, humans, metrics",
    dependencies=[Depends(require_operator)],
)
async def airspace(svc: Svc):
    e, now = svc.engine, time.time()
    head = {
        "tick": e.tick,
        "time": now,
        "bounds": {"min": svc.world.p_min.tolist(), "max": svc.world.p_max.tolist()},
        "cell": svc.world.cell,
        "constraints": svc.constraints.views(now),
    }
    snap, humans, metrics = UavSnapshot.of(e, now), list(e.humans.items()), svc.ticker.metrics()
    text = await asyncio.to_thread(airspace_json, head, snap, humans, metrics)
    return Response(text, media_type="application/json")


# static and public knowledge, but only for callers the service knows
@router.get(
    "/airspace/map",
    response_model=MapView,
    summary="The static map (any token)",
    dependencies=[Depends(principal)],
)
async def airspace_map(svc: Svc):
    w = svc.world
    origin = None if w.origin is None else {"lat": w.origin.lat, "lon": w.origin.lon, "alt": w.origin.alt}
    return {
        "min": w.p_min.tolist(),
        "max": w.p_max.tolist(),
        "cell": w.cell,
        "origin": origin,
        "buildings": [
            {"id": i, "min": b[0].tolist(), "max": b[1].tolist()}
            for i, b in zip(w.building_ids, w.buildings, strict=True)
        ],
    }


@router.get(
    "/metrics",
    response_model=Metrics,
    summary="Live metrics: h.f., spatial entropy, conflicts, tick",
    dependencies=[Depends(require_operator)],
)
async def live_metrics(svc: Svc):
    return svc.ticker.metrics()


@router.get(
    "/metrics/history",
    response_model=MetricsHistory,
    summary="Per-tick metrics, last 10 minutes",
    dependencies=[Depends(require_operator)],
)
async def metrics_history(svc: Svc):
    rows = list(svc.ticker.history)  # (rows are tuples: the copy is all the loop does)
    text = await asyncio.to_thread(history_json, HISTORY_FIELDS, rows)
    return Response(text, media_type="application/json")


@router.get(
    "/leases/log",
    summary="Entries of the append-only lease log (audit), newest page first",
    dependencies=[Depends(require_operator)],
    responses={
        200: {
            "description": "Up to ``count`` entries, oldest first, and at most about 4 MiB of leases; "
            'a ``Link: <…>; rel="next"`` header names the page of older entries, if any'
        },
        503: {"model": Error, "description": "The store is unreachable (retry)"},
    },
)
async def lease_log(
    svc: Svc,
    count: Annotated[int, Query(ge=1, le=1000, description="entries in the page, at most")] = 10,
    before: LogCursor = None,
):
    """Read and joined off the event loop (the Redis store's pages on its blocking connection, in
    a thread): a page may hold 10^4 leases, and the ticks run meanwhile. The stored leases are
    JSON already: joined, never decoded and encoded again."""
    store = svc.store
    if store.persistent:  # (the in-process store's log is the tick's own deque: read it here)
        page = await asyncio.to_thread(store.lease_log_page, count, before, LOG_PAGE_BYTES)
    else:
        page = store.lease_log_page(count, before, LOG_PAGE_BYTES)
    body = await asyncio.to_thread(_join_page, page.entries)
    headers = {}
    if page.next_before is not None:
        headers["Link"] = f'</v1/leases/log?count={count}&before={page.next_before}>; rel="next"'
    return Response(body, media_type="application/json", headers=headers)


def _join_page(entries: list[tuple[int, str]]) -> bytes:
    return ("[" + ",".join(f'{{"tick":{tick},"leases":{text}}}' for tick, text in entries) + "]").encode()


@router.websocket("/airspace/ws")
async def operator_socket(ws: WebSocket):
    """Operator stream: a ``snapshot`` first (and whenever this socket fell behind or asked with
    ``{"type": "resync"}``), then one ``diff`` per tick with the UAV rows that changed since the
    frame its ``after`` names (``uav_fields`` names the columns)."""
    svc: Service = ws.app.state.service
    try:
        who = require_operator(ws_principal(ws))
    except HTTPException as e:
        await refuse(ws, 4000 + e.status_code, str(e.detail))
        return
    await ws.accept()
    box = Mailbox(who.token_id)
    svc.sockets.operators.add(box)  # the next tick's publish gives it its snapshot
    # no tick soon (this instance does not tick, or its ticks fail): the airspace as it is
    early = asyncio.get_running_loop().call_later(FIRST_FRAME_S, svc.operators.snapshot_now, box)

    async def read() -> None:  # a resync request, or the client leaving
        with contextlib.suppress(WebSocketDisconnect, RuntimeError):
            while (message := await ws.receive())["type"] != "websocket.disconnect":
                if _is_resync(message.get("text")):
                    box.tick = -1  # the next publish sends it a snapshot

    reader = asyncio.create_task(read())
    try:
        while not reader.done():
            getter = asyncio.create_task(box.get())
            done, _ = await asyncio.wait({getter, reader}, return_when=asyncio.FIRST_COMPLETED)
            if getter not in done:
                getter.cancel()
                break
            text = getter.result()
            early.cancel()
            if text is None:  # its token was revoked
                code, reason = box.closing or (1000, "")
                await ws.close(code=code, reason=reason)
                break
            await ws.send_text(text)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        early.cancel()
        svc.sockets.operators.discard(box)
        reader.cancel()


def _is_resync(text: str | None) -> bool:
    """Whether an operator's message is ``{"type": "resync"}`` (anything else is ignored)."""
    try:
        message = json.loads(text or "")
    except ValueError:
        return False
    return isinstance(message, dict) and message.get("type") == "resync"
