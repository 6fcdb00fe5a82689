"""The routes of a zoned airspace's instance (``ZonedService``): the UAVs' (registration,
telemetry, destination, lease, deregistration), pedestrian feeds, tokens, the operators' controls
and constraints, their whole-airspace reads and the zones with their owners. The operator stream,
the map and the constraints' reads are the single instance's routes as they are (``SHARED``); the
UAV socket is the single instance's ASGI path, which hands a zoned instance's sockets to
``zoned.serve_socket``."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Response
from pydantic import BaseModel

from ..auth import Principal
from ..schemas import (
    AuditLog,
    CommandDone,
    CommandIn,
    Constraint,
    ConstraintCreate,
    Destination,
    EmergencyIn,
    Error,
    Human,
    Metrics,
    MetricsHistory,
    PedestrianBatch,
    PedestriansAccepted,
    PriorityIn,
    Telemetry,
    TokenCreate,
    TokenCreated,
    TokenView,
    UavCreate,
    UavCreated,
    UavId,
    UavView,
)
from ..ticker import HISTORY_FIELDS
from ..views import _dumps, history_json
from ..volume4d import Volume4D, lease_volume4d
from ..zoned import ZonedService
from . import airspace, constraints, tokens
from .deps import (
    ERRORS,
    require_admin,
    require_feed,
    require_operator,
    require_scope,
    service,
    uav_access,
    uav_read_access,
)

router = APIRouter(prefix="/v1", responses=ERRORS)
ZSvc = Annotated[ZonedService, Depends(service)]


class ZoneView(BaseModel):
    zone: str
    """``i.j``: the i-th tile east, j-th north of the world's south-west corner."""
    min: list[float]
    max: list[float]
    owner: str | None
    """The instance ticking it (None: nobody now; its UAVs hold their last leases)."""
    uavs: int
    """UAVs whose newest lease is in it."""


@router.post(
    "/uavs",
    status_code=201,
    response_model=UavCreated,
    tags=["uavs"],
    summary="Register a UAV (admin)",
    dependencies=[Depends(require_admin)],
    responses={409: {"model": Error, "description": "The id is taken, or the airspace has max_uavs UAVs"}},
)
async def register(body: UavCreate, svc: ZSvc):
    view, token, token_id = await svc.register(body)
    return {"uav": view, "token": token, "token_id": token_id}


@router.get(
    "/uavs",
    response_model=list[UavView],
    tags=["uavs"],
    summary="Every registered UAV (operator)",
    dependencies=[Depends(require_operator)],
)
async def list_uavs(svc: ZSvc):
    now = time.time()
    return Response(_dumps([svc.mirror.uav_view(u, r, now) for u, r in (await _records(svc)).items()]),
                    media_type="application/json")  # fmt: skip


async def _records(svc: ZonedService) -> dict[str, dict]:
    """Every registry record (those registered through other instances too)."""
    import json

    from redis.exceptions import RedisError

    from ..store.base import StoreError

    try:
        raw = await asyncio.to_thread(svc.client.hgetall, svc.registry_key)
    except RedisError as exc:
        raise StoreError(f"reading the UAV registry: {exc}") from exc
    records = {(k.decode() if isinstance(k, bytes) else k): json.loads(v) for k, v in raw.items()}
    svc.registry.update(records)
    return dict(sorted(records.items()))


@router.get(
    "/uavs/{uav_id}",
    response_model=UavView,
    tags=["uavs"],
    summary="One UAV (its own token, or operator)",
    dependencies=[Depends(uav_read_access)],
    operation_id="get_uav",
)
async def get_uav(uav_id: UavId, svc: ZSvc):
    return svc.mirror.uav_view(uav_id, await svc.record(uav_id), time.time())


@router.delete(
    "/uavs/{uav_id}",
    status_code=204,
    tags=["uavs"],
    summary="Deregister a UAV and revoke its tokens (admin)",
    dependencies=[Depends(require_admin)],
    operation_id="deregister",
)
async def deregister(uav_id: UavId, svc: ZSvc):
    await svc.deregister(uav_id)


@router.post(
    "/uavs/{uav_id}/telemetry",
    status_code=204,
    tags=["uavs"],
    summary="Report position and velocity (own token): into the inbox of the zone that holds the UAV",
    dependencies=[Depends(uav_access)],
    operation_id="telemetry",
    responses={409: {"model": Error, "description": "Older (t) than the last report through this instance"}},
)
async def telemetry(uav_id: UavId, body: Telemetry, svc: ZSvc):
    await svc.ingest(uav_id, body)


@router.put(
    "/uavs/{uav_id}/destination",
    response_model=UavView,
    tags=["uavs"],
    summary="Set the UAV's destination",
    dependencies=[Depends(uav_access)],
    operation_id="set_destination",
)
async def set_destination(uav_id: UavId, body: Destination, svc: ZSvc):
    return await svc.set_destination(uav_id, body)


@router.delete(
    "/uavs/{uav_id}/destination",
    response_model=UavView,
    tags=["uavs"],
    summary="Clear the destination (hold)",
    dependencies=[Depends(uav_access)],
    operation_id="clear_destination",
)
async def clear_destination(uav_id: UavId, svc: ZSvc):
    return await svc.set_destination(uav_id, None)


@router.get(
    "/uavs/{uav_id}/lease",
    tags=["uavs"],
    summary="The UAV's current lease",
    dependencies=[Depends(uav_read_access)],
    operation_id="get_lease",
)
async def get_lease(uav_id: UavId, svc: ZSvc):
    await svc.record(uav_id)
    lease = svc.mirror.leases.get(uav_id)
    if lease is None:
        message = f"UAV {uav_id!r} has no lease yet (one comes with the tick after its first report)"
        raise HTTPException(404, [{"field": "uav_id", "message": message}])
    return {k: v for k, v in lease.items() if k != "type"}


@router.get(
    "/uavs/{uav_id}/lease/volume4d",
    response_model=Volume4D,
    tags=["uavs"],
    summary="The current lease as an ASTM F3548 Volume4D (maps with a geodetic origin)",
    dependencies=[Depends(uav_read_access)],
    operation_id="get_lease_volume4d",
    responses={409: {"model": Error, "description": "This map has no geodetic origin"}},
)
async def get_lease_volume4d(uav_id: UavId, svc: ZSvc):
    lease = await get_lease(uav_id, svc)
    if svc.frame is None:
        raise HTTPException(409, "this map has no geodetic origin, so leases have no WGS84 form")
    return lease_volume4d(lease["min"], lease["max"], svc.frame, lease["valid_from"], lease["valid_until"])


@router.get(
    "/leases/log",
    tags=["airspace"],
    summary="The lease log of every zone, merged by tick, newest page first (operator)",
    dependencies=[Depends(require_operator)],
    responses={
        200: {
            "description": 'Up to ``count`` ticks, oldest first; ``Link: <…>; rel="next"`` names '
            "the page of older ticks"
        }
    },  # fmt: skip
)
async def lease_log(
    svc: ZSvc,
    count: Annotated[int, Query(ge=1, le=1000, description="ticks in the page, at most")] = 10,
    before: airspace.LogCursor = None,
):
    """Each zone's log holds the leases its owners issued in it, one entry per tick (a takeover's
    ticks empty); a page reads every zone's and joins the leases of each tick, in a thread."""
    t = svc.tiling
    names = [t.name(z) for z in range(t.count)]
    upto = None if before is None else int(before.partition("-")[0])

    def page() -> tuple[str, list[int]]:
        merged: dict[int, list[str]] = {}
        newest: list[int] = []
        for name in names:
            entries = svc.store.zone_log(name, count, upto)
            for tick, text in entries:
                if text.strip() not in ("[]", ""):
                    merged.setdefault(tick, []).append(text.strip()[1:-1])
                else:
                    merged.setdefault(tick, [])
            if entries:
                newest.append(entries[-1][0])
        # (up to the newest tick every zone's log has: the zones are read one after another
        # while their owners commit, so a later tick may lack some zones' leases yet)
        complete = min(newest, default=0)
        ticks = [t for t in sorted(merged) if t <= complete][-count:]
        entries = ",".join(f'{{"tick":{tick},"leases":[{",".join(merged[tick])}]}}' for tick in ticks)
        return "[" + entries + "]", ticks

    body, ticks = await asyncio.to_thread(page)
    headers = {}
    if len(ticks) == count:
        headers["Link"] = f'</v1/leases/log?count={count}&before={ticks[0]}-0>; rel="next"'
    return Response(body, media_type="application/json", headers=headers)


@router.get(
    "/airspace",
    tags=["airspace"],
    summary="Snapshot: every UAV of every zone, with its lease, and the metrics",
    dependencies=[Depends(require_operator)],
)
async def whole_airspace(svc: ZSvc):
    now, w = time.time(), svc.world
    uavs = [svc.mirror.uav_view(u, r, now) for u, r in (await _records(svc)).items()]
    body = {
        "tick": svc.mirror.tick, "time": now, "bounds": {"min": w.p_min.tolist(), "max": w.p_max.tolist()},
        "cell": w.cell, "constraints": svc.constraints.views(now), "uavs": uavs, "humans": _humans(svc, now),
        "metrics": svc.metrics(),
    }  # fmt: skip
    return Response(_dumps(body), media_type="application/json")


@router.post(
    "/pedestrians",
    response_model=PedestriansAccepted,
    tags=["pedestrians"],
    summary="Post a batch of pedestrians (feed token): every instance's UAVs fear them",
)
async def post_pedestrians(
    body: PedestrianBatch, svc: ZSvc, feed: Annotated[Principal, Depends(require_feed)]
):
    accepted, total = await svc.add_pedestrians(feed.token_id, body)
    return {"accepted": accepted, "total": total}


@router.get(
    "/pedestrians",
    response_model=list[Human],
    tags=["pedestrians"],
    summary="Live pedestrians, posted through any instance (operator)",
    dependencies=[Depends(require_operator)],
)
async def list_pedestrians(svc: ZSvc):
    return _humans(svc, time.time())


def _humans(svc: ZonedService, now: float) -> list[dict]:
    return [{"id": k, "position": [h[0], h[1]], "velocity": [h[2], h[3]], "expires_at": h[4]}
            for k, h in svc.mirror.humans.items() if h[4] > now]  # fmt: skip


@router.get(
    "/metrics",
    response_model=Metrics,
    response_model_exclude_none=True,
    tags=["airspace"],
    summary="Live metrics of the whole airspace, the zones' owners and each instance's last tick",
    dependencies=[Depends(require_operator)],
)
async def live_metrics(svc: ZSvc):
    return svc.metrics()


@router.get(
    "/metrics/history",
    response_model=MetricsHistory,
    tags=["airspace"],
    summary="Per-tick metrics as this instance saw them, last 10 minutes",
    dependencies=[Depends(require_operator)],
)
async def metrics_history(svc: ZSvc):
    text = await asyncio.to_thread(history_json, HISTORY_FIELDS, list(svc.history))
    return Response(text, media_type="application/json")


@router.get(
    "/zones",
    response_model=list[ZoneView],
    tags=["airspace"],
    summary="The zones: where each lies, which instance ticks it (none: its UAVs hold), its UAVs",
    dependencies=[Depends(require_operator)],
)
async def zones(svc: ZSvc):
    t, w, m = svc.tiling, svc.world, svc.mirror
    counts: dict[str, int] = {}
    for zone in m.zone_of.values():
        counts[zone] = counts.get(zone, 0) + 1
    out = []
    for z in range(t.count):
        i, j = divmod(z, t.ny)
        lo = [float(w.p_min[0] + i * t.metres), float(w.p_min[1] + j * t.metres), float(w.p_min[2])]
        hi = [min(lo[0] + t.metres, float(w.p_max[0])), min(lo[1] + t.metres, float(w.p_max[1])),
              float(w.p_max[2])]  # fmt: skip
        name = t.name(z)
        out.append(
            {"zone": name, "min": lo, "max": hi, "owner": m.owners.get(name), "uavs": counts.get(name, 0)}
        )
    return out


ADMIN = [Depends(require_admin)]
Controller = Annotated[Principal, Depends(require_scope("operator", "admin", to="change a UAV's priority"))]
Reader = Annotated[Principal, Depends(uav_read_access)]


@router.put(
    "/uavs/{uav_id}/priority",
    response_model=UavView,
    tags=["uavs"],
    summary="Set the UAV's right of way (operator token)",
    operation_id="set_priority",
)
async def set_priority(uav_id: UavId, body: PriorityIn, svc: ZSvc, who: Controller):
    return await svc.set_priority(uav_id, body.priority, who)


@router.post(
    "/uavs/{uav_id}/emergency",
    response_model=UavView,
    tags=["uavs"],
    summary="Declare an emergency (own or operator token)",
    operation_id="declare_emergency",
)
async def declare_emergency(uav_id: UavId, body: EmergencyIn, svc: ZSvc, who: Reader):
    return await svc.set_emergency(uav_id, body.reason, who)


@router.delete(
    "/uavs/{uav_id}/emergency",
    response_model=UavView,
    tags=["uavs"],
    summary="End the UAV's emergency (own or operator token)",
    operation_id="end_emergency",
)
async def end_emergency(uav_id: UavId, svc: ZSvc, who: Reader):
    return await svc.set_emergency(uav_id, None, who)


@router.post(
    "/commands",
    response_model=CommandDone,
    tags=["constraints"],
    summary="Hold, land or resume UAVs: listed, in a box, or all (operator token)",
)
async def command(body: CommandIn, svc: ZSvc, who: Annotated[Principal, Depends(require_operator)]):
    return {"command": body.command, "uavs": await svc.command(body, who)}


@router.get(
    "/audit",
    response_model=AuditLog,
    tags=["constraints"],
    summary="Who changed what, newest first (operator token)",
    dependencies=[Depends(require_operator)],
)
async def audit(svc: ZSvc, count: Annotated[int, Query(ge=1, le=1000)] = 100):
    return {"entries": await svc.audit(count)}


@router.post(
    "/tokens",
    status_code=201,
    response_model=TokenCreated,
    tags=["tokens"],
    summary="Create a token (shown once), valid on every instance",
    dependencies=ADMIN,
)
async def create_token(body: TokenCreate, svc: ZSvc):
    token, rec = await svc.create_token(body)
    return {**tokens.view(rec), "token": token}


@router.get(
    "/tokens",
    response_model=list[TokenView],
    tags=["tokens"],
    summary="Every token (no secrets)",
    dependencies=ADMIN,
)
async def list_tokens(svc: ZSvc):
    return [tokens.view(r) for r in await svc.token_records()]


@router.delete(
    "/tokens/{token_id}",
    status_code=204,
    tags=["tokens"],
    summary="Revoke a token everywhere",
    dependencies=ADMIN,
)
async def revoke_token(token_id: str, svc: ZSvc):
    await svc.revoke_token(token_id)


#: the single instance's routes a zoned instance serves as they are
SHARED = [
    r for r in airspace.router.routes if getattr(r, "path", "") in ("/v1/airspace/map", "/v1/airspace/ws")
] + [  # (the constraints' reads: they read ``svc.constraints``, as the zoned service keeps it)
    r for r in constraints.router.routes
    if getattr(r, "path", "").startswith("/v1/constraints") and getattr(r, "methods", set()) == {"GET"}
]  # fmt: skip

Operator = Annotated[Principal, Depends(require_scope("operator", "admin", to="change constraints"))]


@router.post("/constraints", status_code=201, response_model=Constraint, tags=["constraints"],
             summary="Close a volume of airspace, in every zone (operator)", operation_id="create_constraint",
             responses={409: {"model": Error, "description": "The id is taken"}})  # fmt: skip
async def create_constraint(body: ConstraintCreate, svc: ZSvc, who: Operator):
    return await svc.create_constraint(body, who)


@router.delete("/constraints/{constraint_id}", response_model=Constraint, tags=["constraints"],
               summary="Open a closed volume again (operator token)", operation_id="delete_constraint",
               responses={404: {"model": Error, "description": "No such constraint"}})  # fmt: skip
async def delete_constraint(constraint_id: UavId, svc: ZSvc, who: Operator):
    return await svc.delete_constraint(constraint_id, who)
