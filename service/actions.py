"""What the service does on request, each rule written once: the REST routes, the UAV socket and
restart call these. An action raises ``EngineError`` (status, field, message) for what it refuses;
the app turns that into the response, the socket into an error message."""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from . import constraints
from .engine import Command, EngineError
from .schemas import (
    CommandIn,
    ConstraintCreate,
    Destination,
    Geodetic,
    Geodetic2,
    PedestrianBatch,
    Telemetry,
    TokenCreate,
    UavCreate,
)
from .store import as_record, as_text

if TYPE_CHECKING:
    from .auth import Principal
    from .runtime import Service

log = logging.getLogger("pharos.service")


@dataclass(frozen=True)
class Registered:
    slot: int
    token: str
    """The UAV's own token: shown this once, never stored."""
    token_id: str


async def register(svc: Service, request: UavCreate) -> Registered:
    """A new UAV and a token bound to it. With ``position`` it holds that cell from now on, with
    ``destination`` it is on a mission. If the store refuses it, engine and tokens forget it again."""
    e = svc.engine
    dest = here = None
    if request.destination is not None:
        dest = _enu(svc, request.destination.position, request.destination.geodetic, "destination")
        e.check_open(e.check_position(dest, "destination.position"), "destination")
    if request.position is not None:
        here = _enu(svc, request.position.position, request.position.geodetic, "position")
        e.check_position(here, "position.position")
    slot = e.register(request.id)
    e.priority[slot] = request.priority
    if dest is not None:
        e.set_destination(request.id, dest)
    if here is not None:
        _accept(svc, request.id, here, [0.0, 0.0, 0.0], None, None, registration=True)
    token, rec = svc.tokens.create("uav", request.id, name=f"uav {request.id}")
    try:
        await svc.store.put_uav(registry_record(svc, slot, mission_tick=e.tick))
        await svc.store.put_token(rec)
    except Exception:
        e.deregister(request.id)
        svc.ticker.pending_telemetry.pop(request.id, None)
        svc.tokens.revoke(rec["id"])
        raise
    log.info("registered UAV %s (token %s)", request.id, rec["id"])
    return Registered(slot, token, rec["id"])


async def deregister(svc: Service, uav_id: str) -> None:
    """Forget a UAV: its sockets close (4410), its tokens are revoked, the store drops it. Its
    last lease stays reserved until it would have lapsed (the aircraft is still there)."""
    slot = svc.engine.slot(uav_id)
    # the engine first (no await in between): no tick can lease it or persist it again
    svc.engine.deregister(uav_id)
    svc.ticker.pending_telemetry.pop(uav_id, None)
    svc.sockets.close_uav(slot, code=4410, reason=f"UAV {uav_id} deregistered")
    tokens = svc.tokens.of_uav(uav_id)
    for token_id in tokens:
        svc.tokens.revoke(token_id)
    # a write still on its way may hold the UAV's lease: it is over before the records go
    await asyncio.wrap_future(svc.committer.forget(uav_id))
    await svc.store.delete_uav(uav_id)
    for token_id in tokens:
        await svc.store.delete_token(token_id)


def ingest(svc: Service, uav_id: str, report: Telemetry) -> None:
    """One telemetry report, by REST or socket: in ENU metres into the engine (which checks it
    and counts it), and kept for the store's next commit."""
    position = report.position
    if position is None:
        position = _enu(svc, None, report.geodetic, "geodetic")
    _accept(svc, uav_id, position, report.velocity, report.t, report.lease_version)


def _accept(
    svc: Service,
    uav_id: str,
    position: list[float],
    velocity: list[float],
    t: float | None,
    lease_version: int | None,
    registration: bool = False,
) -> None:
    now = time.time()
    t = now if t is None else t
    svc.engine.ingest(
        uav_id, position, velocity, t, now=now, lease_version=lease_version, registration=registration
    )
    if svc.store.persistent:  # (the memory store keeps no telemetry: nothing to free in the tick)
        svc.ticker.pending_telemetry[uav_id] = (position, velocity, t, now)


async def set_destination(svc: Service, uav_id: str, destination: Destination) -> int:
    """Send the UAV to ``destination`` (its mission starts now); returns its slot."""
    point = _enu(svc, destination.position, destination.geodetic, "geodetic")
    return await _destination(svc, uav_id, point)


async def clear_destination(svc: Service, uav_id: str) -> int:
    """No destination: the UAV holds where it is; returns its slot."""
    return await _destination(svc, uav_id, None)


async def _destination(svc: Service, uav_id: str, point: list[float] | None) -> int:
    """Set (or clear) the destination in the engine and the store; if the store refuses it, the
    engine has the one before again (the client is told nothing changed, and may retry)."""
    e = svc.engine
    slot = e.slot(uav_id)
    if point is not None:
        e.check_open(e.check_position(point, "position"), "destination")
    before = e.dest[slot].copy(), bool(e.has_dest[slot]), int(e.mission_tick[slot])
    e.set_destination(uav_id, point)
    try:
        await svc.store.put_uav(registry_record(svc, slot, mission_tick=e.tick if point is not None else 0))
    except Exception:
        e.dest[slot], e.has_dest[slot], e.mission_tick[slot] = before
        raise
    return slot


#: constraints the service keeps at most (each closes its cells every tick while active)
MAX_CONSTRAINTS = 1000


async def create_constraint(svc: Service, request: ConstraintCreate, who: Principal) -> dict[str, Any]:
    """A new constraint: checked (off the loop: a large polygon takes a while), stored with its
    audit entry, then in force from the next tick. An id whose constraint is over may be reused."""
    book, now = svc.constraints, time.time()
    check_new_constraint(book, request.id, now)
    book.pending.add(request.id)  # (a second request for the id while this one is checked or stored: 409)
    try:
        record = await asyncio.to_thread(constraints.check, request, svc.world, svc.frame, who, now)
        audit = constraints.audit_entry(who, "constraint.create", request.id, now, reason=request.reason)
        await svc.store.put_constraint(record, audit)
    finally:
        book.pending.discard(request.id)
    entry = book.add(record)
    log.info("constraint %s created by %s: %d cells (%s)", request.id, who.token_id, record["cells"],
             request.reason)  # fmt: skip
    return book.view(entry, now)


def check_new_constraint(book: constraints.ConstraintBook, constraint_id: str, now: float) -> None:
    """Refuse (409) an id in use (by a constraint not over, or one being stored) and a new
    constraint past ``MAX_CONSTRAINTS``."""
    old = book.entries.get(constraint_id)
    if (old is not None and old.end > now) or constraint_id in book.pending:
        raise EngineError(409, "id", f"constraint {constraint_id!r} exists already")
    if sum(e.end > now for e in book.entries.values()) >= MAX_CONSTRAINTS:
        raise EngineError(
            409, "id", f"the airspace has {MAX_CONSTRAINTS} constraints already: delete some first"
        )


def live_constraint(book: constraints.ConstraintBook, constraint_id: str, now: float):
    """The constraint's entry, if it is not over and not being deleted (else 404)."""
    entry = book.entries.get(constraint_id)
    if entry is None or entry.end <= now or constraint_id in book.pending:
        raise EngineError(404, "constraint_id", f"unknown constraint {constraint_id!r}")
    return entry


async def delete_constraint(svc: Service, constraint_id: str, who: Principal) -> dict[str, Any]:
    book, now = svc.constraints, time.time()
    entry = live_constraint(book, constraint_id, now)
    reason = entry.record["reason"]
    audit = constraints.audit_entry(who, "constraint.delete", constraint_id, now, reason=reason)
    book.pending.add(constraint_id)  # (a second delete meanwhile: 404)
    try:
        await svc.store.delete_constraint(constraint_id, audit)
    finally:
        book.pending.discard(constraint_id)
    book.remove(constraint_id)
    log.info("constraint %s deleted by %s", constraint_id, who.token_id)
    return book.view(entry, now)


#: an operator's command, as the engine's
COMMAND_CODES = {"hold": Command.HOLD, "land": Command.LAND, "resume": Command.NONE}


async def command(svc: Service, request: CommandIn, who: Principal) -> list[str]:
    """An operator's hold, land or resume for some UAVs, a zone's or all; returns the UAVs it
    applies to. The engine has it at once; each UAV's registry record and the audit entry are
    stored next, and if the store refuses, the engine is set back (the caller may retry)."""
    e = svc.engine
    if request.all:
        uavs, target = list(e.slot_of), "all"
    elif request.box is not None:
        uavs = e.uavs_in(np.asarray(request.box.min), np.asarray(request.box.max))
        target = f"box {request.box.min}–{request.box.max}"
    else:
        for uav_id in request.uavs:
            e.slot(uav_id)  # 404 for an unknown one, before anything changes
        uavs, target = list(dict.fromkeys(request.uavs)), ",".join(request.uavs[:10])
    code = COMMAND_CODES[request.command]
    before = {u: int(e.command[e.slot(u)]) for u in uavs}
    e.set_command(uavs, code)
    try:
        await svc.store.put_uavs(
            [registry_record(svc, e.slot(u), int(e.mission_tick[e.slot(u)])) for u in uavs]
        )
        await svc.store.append_audit(
            constraints.audit_entry(
                who,
                f"command.{request.command}",
                target,
                time.time(),
                uavs=uavs[:1000],
                reason=request.reason,
            )  # fmt: skip
        )
    except Exception:
        for u, c in before.items():
            if u in e.slot_of:
                e.command[e.slot(u)] = c
        raise
    log.info("%s for %d UAV(s) (%s) by %s", request.command, len(uavs), target, who.token_id)
    return uavs


async def set_priority(svc: Service, uav_id: str, priority: int, who: Principal) -> int:
    e = svc.engine
    slot = e.slot(uav_id)
    before = int(e.priority[slot])
    e.set_priority(uav_id, priority)
    try:
        await svc.store.put_uav(registry_record(svc, slot, int(e.mission_tick[slot])))
        await svc.store.append_audit(
            constraints.audit_entry(who, "uav.priority", uav_id, time.time(), priority=priority, was=before)
        )
    except Exception:
        e.priority[slot] = before
        raise
    return slot


async def set_emergency(svc: Service, uav_id: str, reason: str | None, who: Principal) -> int:
    """Declare (``reason``) or end (None) a UAV's emergency."""
    e = svc.engine
    slot = e.slot(uav_id)
    before = bool(e.emergency[slot])
    e.set_emergency(uav_id, reason is not None)
    try:
        await svc.store.put_uav(registry_record(svc, slot, int(e.mission_tick[slot])))
        action = "uav.emergency" if reason is not None else "uav.emergency_end"
        await svc.store.append_audit(constraints.audit_entry(who, action, uav_id, time.time(), reason=reason))
    except Exception:
        e.emergency[slot] = before
        raise
    if reason is not None:
        log.warning("UAV %s declared an emergency (by %s): %s", uav_id, who.token_id, reason)
    return slot


def registry_record(svc: Service, slot: int, mission_tick: int) -> dict[str, Any]:
    """The UAV's entry in the store's registry. ``mission_tick``: the tick its destination was
    set in (the engine's priority for older missions; unused without a destination)."""
    view = svc.engine.uav_view(slot, time.time())
    return {
        "id": view["id"],
        "registered_at": round(time.time(), 3),
        "destination": view["destination"],
        "mission_tick": int(mission_tick) if view["destination"] is not None else 0,
        "priority": view["priority"],
        "emergency": view["emergency"],
        "command": view["command"],
    }


def add_pedestrians(svc: Service, feed: str, batch: PedestrianBatch) -> tuple[int, int]:
    """A feed's batch of pedestrians (ENU or WGS84), each kept for ``ttl`` seconds under the
    feed's own key; returns (accepted, live pedestrians in all)."""
    rows = pedestrian_rows(svc, batch)
    return len(rows), svc.engine.add_pedestrians(feed, rows, batch.ttl)


def pedestrian_rows(svc, batch: PedestrianBatch) -> list[tuple[str, float, float, float, float]]:
    """A batch's pedestrians as (id, x, y, vx, vy) in ENU metres."""
    rows = []
    for i, p in enumerate(batch.pedestrians):
        if p.position is not None:
            x, y = p.position
        else:
            x, y, _ = _enu(svc, None, p.geodetic, f"pedestrians.{i}.geodetic")
        rows.append((p.id, x, y, p.velocity[0], p.velocity[1]))
    return rows


async def create_token(svc: Service, request: TokenCreate) -> tuple[str, dict[str, Any]]:
    """A new token (shown this once) and its record, durable in the store."""
    if request.uav_id is not None:
        svc.engine.slot(request.uav_id)  # an unknown UAV is refused (404, uav_id)
    token, rec = svc.tokens.create(request.scope, request.uav_id, request.name)
    await svc.store.put_token(rec)
    return token, rec


async def revoke_token(svc: Service, token_id: str) -> None:
    """Revoke a token; the sockets opened with it close (4401)."""
    if svc.tokens.get(token_id) is None:
        raise EngineError(404, "token_id", f"unknown token {token_id!r}")
    await svc.store.delete_token(token_id)  # the store first: a failure leaves it fully in place
    svc.tokens.revoke(token_id)
    svc.sockets.close_token(token_id, code=4401, reason="token revoked")


async def restore(svc: Service) -> None:
    """At start-up, take back what the store kept from a previous run: tokens, UAVs (destination,
    last telemetry, last lease), pedestrians, and the tick count."""
    state = await svc.store.load()
    svc.tokens.load({k: as_record(v) for k, v in state.tokens.items()})
    e = svc.engine
    for uav in map(as_record, state.uavs.values()):
        uav_id = uav["id"]
        telemetry = state.telemetry.get(uav_id)
        lease = state.leases.get(uav_id)
        e.restore_uav(
            uav_id,
            destination=uav.get("destination"),
            mission_tick=uav.get("mission_tick", 0),
            telemetry=None if telemetry is None else as_record(telemetry),
            lease_text=None if lease is None else as_text(lease),
        )
        slot = e.slot_of[uav_id]
        e.priority[slot] = int(uav.get("priority", 0))
        e.emergency[slot] = bool(uav.get("emergency", False))
        e.command[slot] = {"hold": Command.HOLD, "land": Command.LAND}.get(uav.get("command"), Command.NONE)
    for record in state.constraints.values():
        svc.constraints.add(as_record(record))
    for key, h in state.pedestrians.items():
        h = as_record(h)
        e.restore_pedestrian(key, h["position"], h["velocity"], h["expires_at"])
    e.resume_at(state.tick)
    if state.uavs:
        log.info(
            "resumed from the %s store: %d UAVs, %d leases, %d tokens, tick %d",
            svc.store.name,
            len(state.uavs),
            len(state.leases),
            len(state.tokens),
            state.tick,
        )


def _enu(
    svc: Service, position: list[float] | None, geodetic: Geodetic | Geodetic2 | None, field: str
) -> list[float]:
    """ENU metres of a point given as ``position`` (metres already) or ``geodetic`` (WGS84, its
    altitude the map origin's where it has none); ``field`` names the input in errors."""
    if position is not None:
        return position
    if svc.frame is None:
        raise EngineError(422, field, "this map has no geodetic origin: give ENU metres as 'position'")
    alt = getattr(geodetic, "alt", None)
    point = [geodetic.lat, geodetic.lon, alt if alt is not None else svc.world.origin.alt]
    try:
        return svc.frame.to_enu(point).reshape(3).tolist()
    except ValueError as err:
        # (the core names an array's entry by its index: here there is one point, the one given)
        where = f"({geodetic.lat:g}, {geodetic.lon:g})"
        raise EngineError(422, field, str(err).replace("entry () lies", f"{where} lies")) from None
