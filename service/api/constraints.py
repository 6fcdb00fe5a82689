"""Operators' controls: ``/v1/constraints`` (restricted volumes), ``/v1/commands`` (hold, land,
resume) and ``/v1/audit`` (who changed what)."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Depends, Query

from .. import actions
from ..auth import Principal
from ..engine import EngineError
from ..schemas import (
    AuditLog,
    CommandDone,
    CommandIn,
    Constraint,
    ConstraintCreate,
    Constraints,
    Error,
    UavId,
)
from ..volume4d import constraint_volumes
from .deps import ERRORS, Svc, Who, require_scope

router = APIRouter(prefix="/v1", tags=["constraints"], responses=ERRORS)
Operator = Annotated[Principal, Depends(require_scope("operator", "admin", to="change constraints"))]
Commander = Annotated[Principal, Depends(require_scope("operator", "admin", to="command UAVs"))]
Reader = Annotated[Principal, Depends(require_scope("operator", "admin", to="read the audit log"))]


def _entry(svc, constraint_id: str):
    entry = svc.constraints.entries.get(constraint_id)
    if entry is None or entry.end <= time.time():
        raise EngineError(404, "constraint_id", f"unknown constraint {constraint_id!r}")
    return entry


@router.post(
    "/constraints",
    status_code=201,
    response_model=Constraint,
    summary="Close a volume of airspace (operator token)",
    operation_id="create_constraint",
    responses={
        409: {"model": Error, "description": "The id is taken"},
        503: {"model": Error, "description": "The store is unreachable (nothing changed; retry)"},
    },
)
async def create_constraint(body: ConstraintCreate, svc: Svc, who: Operator):
    return await actions.create_constraint(svc, body, who)


@router.get(
    "/constraints",
    response_model=Constraints,
    summary="Every constraint in force or to come (any token)",
    operation_id="list_constraints",
)
async def list_constraints(svc: Svc, who: Who):
    return {"constraints": svc.constraints.views(time.time())}


@router.get(
    "/constraints/{constraint_id}",
    response_model=Constraint,
    summary="One constraint (any token)",
    operation_id="get_constraint",
    responses={404: {"model": Error, "description": "No such constraint (or it is over)"}},
)
async def get_constraint(constraint_id: UavId, svc: Svc, who: Who):
    return svc.constraints.view(_entry(svc, constraint_id), time.time())


@router.get(
    "/constraints/{constraint_id}/volume4d",
    summary="The constraint as ASTM F3548 Volume4D (any token)",
    operation_id="get_constraint_volume4d",
    responses={404: {"model": Error, "description": "No such constraint, or the map has no geodetic origin"}},
)
async def get_constraint_volume4d(constraint_id: UavId, svc: Svc, who: Who):
    entry = _entry(svc, constraint_id)
    if entry.record["geo"] is None:
        raise EngineError(404, "constraint_id", "this map has no geodetic origin: no Volume4D")
    return constraint_volumes(entry.record)


@router.delete(
    "/constraints/{constraint_id}",
    response_model=Constraint,
    summary="Open a closed volume again (operator token)",
    operation_id="delete_constraint",
    responses={
        404: {"model": Error, "description": "No such constraint"},
        503: {"model": Error, "description": "The store is unreachable (nothing changed; retry)"},
    },
)
async def delete_constraint(constraint_id: UavId, svc: Svc, who: Operator):
    return await actions.delete_constraint(svc, constraint_id, who)


@router.post(
    "/commands",
    response_model=CommandDone,
    summary="Hold, land or resume UAVs: listed, in a zone, or all (operator token)",
    operation_id="command",
    responses={
        404: {"model": Error, "description": "A listed UAV is unknown (nothing changed)"},
        503: {"model": Error, "description": "The store is unreachable (nothing changed; retry)"},
    },
)
async def command(body: CommandIn, svc: Svc, who: Commander):
    return {"command": body.command, "uavs": await actions.command(svc, body, who)}


@router.get(
    "/audit",
    response_model=AuditLog,
    summary="Who changed what, newest first (operator token)",
    operation_id="audit",
)
async def audit(svc: Svc, who: Reader, count: Annotated[int, Query(ge=1, le=1000)] = 100):
    return {"entries": await svc.store.audit(count)}
