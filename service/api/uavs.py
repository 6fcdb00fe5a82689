"""UAVs: registry, telemetry, destination, lease (JSON and Volume4D), and the per-UAV socket."""

from __future__ import annotations

import logging
import time

from fastapi import APIRouter, HTTPException

from ..engine import EngineError
from ..runtime import Service
from ..schemas import Destination, Lease, Telemetry, UavCreate, UavCreated, UavId, UavView
from ..volume4d import Volume4D, lease_volume4d
from .deps import Svc, Who, engine_error, require_admin, require_read, require_uav

router = APIRouter(prefix="/v1/uavs", tags=["uavs"])
log = logging.getLogger("pharos.api")


def _slot(svc: Service, uav_id: str) -> int:
    try:
        return svc.engine.slot(uav_id)
    except EngineError as e:
        raise engine_error(e) from None


@router.post("", status_code=201, response_model=UavCreated, summary="Register a UAV (admin)")
async def register(body: UavCreate, svc: Svc, who: Who):
    require_admin(who)
    e = svc.engine
    dest = here = None
    try:
        if body.destination is not None:
            dest = svc.to_enu(body.destination.position, body.destination.geodetic, "destination")
            e.check_position(dest, "destination.position")
        if body.position is not None:
            here = svc.to_enu(body.position.position, body.position.geodetic, "position")
            e.check_position(here, "position.position")
        slot = e.register(body.id)
    except EngineError as err:
        raise engine_error(err) from None
    if dest is not None:
        e.set_destination(body.id, dest)
    if here is not None:
        e.ingest(body.id, here, [0.0, 0.0, 0.0], None, registration=True)
        svc.dirty.add(slot)
    token, rec = svc.tokens.create("uav", body.id, name=f"uav {body.id}")
    try:
        await svc.store.put_uav(_uav_record(svc, slot))
        await svc.store.put_token(rec)
    except Exception:
        e.deregister(body.id)
        svc.tokens.revoke(rec["id"])
        raise
    log.info("registered UAV %s (token %s)", body.id, rec["id"])
    return {"uav": e.uav_view(slot, time.time()), "token": token, "token_id": rec["id"]}


@router.get("", response_model=list[UavView], summary="Every registered UAV (operator)")
async def list_uavs(svc: Svc, who: Who):
    require_read(who)
    now = time.time()
    return [svc.engine.uav_view(s, now) for s in svc.engine.slot_of.values()]


@router.get("/{uav_id}", response_model=UavView, summary="One UAV (its own token, or operator)")
async def get_uav(uav_id: UavId, svc: Svc, who: Who):
    require_uav(who, uav_id, read=True)
    return svc.engine.uav_view(_slot(svc, uav_id), time.time())


@router.delete("/{uav_id}", status_code=204, summary="Deregister a UAV and revoke its tokens (admin)")
async def deregister(uav_id: UavId, svc: Svc, who: Who):
    require_admin(who)
    slot = _slot(svc, uav_id)
    # the engine first (no await in between): no tick can lease it or persist it again
    svc.engine.deregister(uav_id)
    svc.dirty.discard(slot)
    svc.close_sockets(slot=slot, code=4410, reason=f"UAV {uav_id} deregistered")
    svc.uav_boxes.pop(slot, None)
    tokens = svc.tokens.of_uav(uav_id)
    for token_id in tokens:
        svc.tokens.revoke(token_id)
    await svc.store.delete_uav(uav_id)
    for token_id in tokens:
        await svc.store.delete_token(token_id)


@router.post("/{uav_id}/telemetry", status_code=204, summary="Report position and velocity (own token)")
async def telemetry(uav_id: UavId, body: Telemetry, svc: Svc, who: Who):
    require_uav(who, uav_id)
    _ingest(svc, uav_id, body)


def _ingest(svc: Service, uav_id: str, body: Telemetry) -> None:
    try:
        position = svc.to_enu(body.position, body.geodetic, "geodetic")
        svc.engine.ingest(uav_id, position, body.velocity, body.t, lease_version=body.lease_version)
    except EngineError as e:
        raise engine_error(e) from None
    svc.dirty.add(svc.engine.slot_of[uav_id])


@router.put("/{uav_id}/destination", response_model=UavView, summary="Set the UAV's destination")
async def set_destination(uav_id: UavId, body: Destination, svc: Svc, who: Who):
    require_uav(who, uav_id)
    slot = _slot(svc, uav_id)
    try:
        dest = svc.to_enu(body.position, body.geodetic, "geodetic")
        svc.engine.set_destination(uav_id, dest)
    except EngineError as e:
        raise engine_error(e) from None
    await svc.store.put_uav(_uav_record(svc, slot))
    return svc.engine.uav_view(slot, time.time())


@router.delete("/{uav_id}/destination", response_model=UavView, summary="Clear the destination (hold)")
async def clear_destination(uav_id: UavId, svc: Svc, who: Who):
    require_uav(who, uav_id)
    slot = _slot(svc, uav_id)
    svc.engine.set_destination(uav_id, None)
    await svc.store.put_uav(_uav_record(svc, slot))
    return svc.engine.uav_view(slot, time.time())


@router.get("/{uav_id}/lease", response_model=Lease, summary="The UAV's current lease")
async def get_lease(uav_id: UavId, svc: Svc, who: Who):
    require_uav(who, uav_id, read=True)
    lease = svc.engine.lease_dict(_slot(svc, uav_id))
    if lease is None:
        raise HTTPException(404, f"UAV {uav_id!r} has no lease yet (it has not reported telemetry)")
    return lease


@router.get(
    "/{uav_id}/lease/volume4d",
    response_model=Volume4D,
    summary="The current lease as an ASTM F3548 Volume4D (maps with a geodetic origin)",
)
async def get_lease_volume4d(uav_id: UavId, svc: Svc, who: Who):
    require_uav(who, uav_id, read=True)
    lease = svc.engine.lease_dict(_slot(svc, uav_id))
    if lease is None:
        raise HTTPException(404, f"UAV {uav_id!r} has no lease yet (it has not reported telemetry)")
    if svc.frame is None:
        raise HTTPException(409, "this map has no geodetic origin, so leases have no WGS84 form")
    return lease_volume4d(lease["min"], lease["max"], svc.frame, lease["valid_from"], lease["valid_until"])


def _uav_record(svc: Service, slot: int) -> dict:
    e = svc.engine
    return {
        "id": e.ids[slot],
        "registered_at": round(time.time(), 3),
        "destination": e.dest[slot].tolist() if e.has_dest[slot] else None,
        "mission_tick": int(e.mission_tick[slot]),
    }
