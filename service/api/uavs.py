"""UAVs: registry, telemetry, destination, lease (JSON and Volume4D), and the per-UAV socket."""

from __future__ import annotations

import asyncio
import time
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Response

from .. import actions
from ..auth import Principal
from ..runtime import Service
from ..schemas import (
    Destination,
    EmergencyIn,
    Error,
    Lease,
    PriorityIn,
    Telemetry,
    UavCreate,
    UavCreated,
    UavId,
    UavView,
)
from ..views import UavSnapshot, uavs_json
from ..volume4d import Volume4D, lease_volume4d
from .deps import ERRORS, Svc, require_admin, require_operator, require_scope, uav_access, uav_read_access

router = APIRouter(prefix="/v1/uavs", tags=["uavs"], responses=ERRORS)


# what a client does next with the UAV it registered (OpenAPI links: also how a fuzzer reaches
# the per-UAV operations with real ids)
_NEXT = {
    "GetUav": "get_uav",
    "SendTelemetry": "telemetry",
    "SetDestination": "set_destination",
    "ClearDestination": "clear_destination",
    "GetLease": "get_lease",
    "GetLeaseVolume4D": "get_lease_volume4d",
    "Deregister": "deregister",
}


@router.post(
    "",
    status_code=201,
    response_model=UavCreated,
    summary="Register a UAV (admin)",
    dependencies=[Depends(require_admin)],
    responses={
        201: {
            "links": {
                name: {"operationId": op, "parameters": {"uav_id": "$response.body#/uav/id"}}
                for name, op in _NEXT.items()
            }
        },
        409: {"model": Error, "description": "The id is taken, or the airspace has max_uavs UAVs"},
    },
)
async def register(body: UavCreate, svc: Svc):
    new = await actions.register(svc, body)
    return {"uav": svc.engine.uav_view(new.slot, time.time()), "token": new.token, "token_id": new.token_id}


@router.get(
    "",
    response_model=list[UavView],
    summary="Every registered UAV (operator)",
    dependencies=[Depends(require_operator)],
)
async def list_uavs(svc: Svc):
    text = await asyncio.to_thread(uavs_json, UavSnapshot.of(svc.engine, time.time()))
    return Response(text, media_type="application/json")


@router.get(
    "/{uav_id}",
    response_model=UavView,
    summary="One UAV (its own token, or operator)",
    dependencies=[Depends(uav_read_access)],
    operation_id="get_uav",
)
async def get_uav(uav_id: UavId, svc: Svc):
    return svc.engine.uav_view(svc.engine.slot(uav_id), time.time())


@router.delete(
    "/{uav_id}",
    status_code=204,
    summary="Deregister a UAV and revoke its tokens (admin)",
    dependencies=[Depends(require_admin)],
    operation_id="deregister",
)
async def deregister(uav_id: UavId, svc: Svc):
    await actions.deregister(svc, uav_id)


@router.post(
    "/{uav_id}/telemetry",
    status_code=204,
    summary="Report position and velocity (own token)",
    dependencies=[Depends(uav_access)],
    operation_id="telemetry",
    responses={409: {"model": Error, "description": "Older (t) than the last report accepted"}},
)
async def telemetry(uav_id: UavId, body: Telemetry, svc: Svc):
    actions.ingest(svc, uav_id, body)


@router.put(
    "/{uav_id}/destination",
    response_model=UavView,
    summary="Set the UAV's destination",
    dependencies=[Depends(uav_access)],
    operation_id="set_destination",
)
async def set_destination(uav_id: UavId, body: Destination, svc: Svc):
    slot = await actions.set_destination(svc, uav_id, body)
    return svc.engine.uav_view(slot, time.time())


@router.delete(
    "/{uav_id}/destination",
    response_model=UavView,
    summary="Clear the destination (hold)",
    dependencies=[Depends(uav_access)],
    operation_id="clear_destination",
)
async def clear_destination(uav_id: UavId, svc: Svc):
    slot = await actions.clear_destination(svc, uav_id)
    return svc.engine.uav_view(slot, time.time())


@router.get(
    "/{uav_id}/lease",
    response_model=Lease,
    summary="The UAV's current lease",
    dependencies=[Depends(uav_read_access)],
    operation_id="get_lease",
)
async def get_lease(uav_id: UavId, svc: Svc):
    return _lease(svc, uav_id)


@router.get(
    "/{uav_id}/lease/volume4d",
    response_model=Volume4D,
    summary="The current lease as an ASTM F3548 Volume4D (maps with a geodetic origin)",
    dependencies=[Depends(uav_read_access)],
    operation_id="get_lease_volume4d",
    responses={409: {"model": Error, "description": "This map has no geodetic origin"}},
)
async def get_lease_volume4d(uav_id: UavId, svc: Svc):
    lease = _lease(svc, uav_id)
    if svc.frame is None:
        raise HTTPException(409, "this map has no geodetic origin, so leases have no WGS84 form")
    return lease_volume4d(lease["min"], lease["max"], svc.frame, lease["valid_from"], lease["valid_until"])


def _lease(svc: Service, uav_id: str) -> dict:
    lease = svc.engine.lease_dict(svc.engine.slot(uav_id))
    if lease is None:
        message = f"UAV {uav_id!r} has no lease yet (one comes with the tick after its first report)"
        raise HTTPException(404, [{"field": "uav_id", "message": message}])
    return lease


Controller = Annotated[Principal, Depends(require_scope("operator", "admin", to="change a UAV's priority"))]


@router.put(
    "/{uav_id}/priority",
    response_model=UavView,
    summary="Set the UAV's right of way (operator token)",
    operation_id="set_priority",
)
async def set_priority(uav_id: UavId, body: PriorityIn, svc: Svc, who: Controller):
    slot = await actions.set_priority(svc, uav_id, body.priority, who)
    return svc.engine.uav_view(slot, time.time())


@router.post(
    "/{uav_id}/emergency",
    response_model=UavView,
    summary="Declare an emergency (own or operator token): planned first, ahead of every priority",
    operation_id="declare_emergency",
)
async def declare_emergency(
    uav_id: UavId, body: EmergencyIn, svc: Svc, who: Annotated[Principal, Depends(uav_read_access)]
):
    slot = await actions.set_emergency(svc, uav_id, body.reason, who)
    return svc.engine.uav_view(slot, time.time())


@router.delete(
    "/{uav_id}/emergency",
    response_model=UavView,
    summary="End the UAV's emergency (own or operator token)",
    operation_id="end_emergency",
)
async def end_emergency(uav_id: UavId, svc: Svc, who: Annotated[Principal, Depends(uav_read_access)]):
    slot = await actions.set_emergency(svc, uav_id, None, who)
    return svc.engine.uav_view(slot, time.time())
