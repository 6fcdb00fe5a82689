"""Shared dependencies: the running service, and who is calling."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket

from ..auth import INSECURE, Principal
from ..runtime import Service
from ..schemas import UavId

#: the errors any operation may answer with, an ``Error`` body each, which the OpenAPI document
#: lists for every operation
ERROR_CODES = {
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not Found",
    413: "The body is larger than max_body_bytes (refused unread)",
    422: "Unprocessable Entity",
}
_ERROR_SCHEMA = "#/components/schemas/Error"
#: ``ERROR_CODES`` as a router's ``responses`` (each router declares them: the app takes its
#: routers' routes as they are, see ``create_app``). The body's schema goes by reference, not
#: ``{"model": Error}``, with which FastAPI would build a serializer for each error of each route
#: (half the time of building the routes), only to document them.
ERRORS = {
    code: {"description": said, "content": {"application/json": {"schema": {"$ref": _ERROR_SCHEMA}}}}
    for code, said in ERROR_CODES.items()
}


def service(request: Request) -> Service:
    return request.app.state.service


def bearer(header: str | None) -> str | None:
    if not header:
        return None
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        return None
    return token.strip()


def authenticate(svc: Service, header: str | None, query_token: str | None = None) -> Principal:
    if svc.settings.insecure_no_auth:
        return INSECURE
    token = bearer(header) or query_token
    if token is None:
        raise HTTPException(401, _at("authorization", "missing bearer token (Authorization: Bearer <token>)"),
                            headers={"WWW-Authenticate": "Bearer"})  # fmt: skip
    principal = svc.tokens.authenticate(token)
    if principal is None:
        raise HTTPException(401, _at("authorization", "unknown or revoked token"),
                            headers={"WWW-Authenticate": "Bearer"})  # fmt: skip
    return principal


def principal(request: Request) -> Principal:
    return authenticate(service(request), request.headers.get("authorization"))


def ws_principal(ws: WebSocket) -> Principal:
    svc: Service = ws.app.state.service
    return authenticate(svc, ws.headers.get("authorization"), ws.query_params.get("access_token"))


Svc = Annotated[Service, Depends(service)]
Who = Annotated[Principal, Depends(principal)]
"""Any known token."""


def require_scope(*scopes: str, to: str = "do this") -> Callable[[Principal], Principal]:
    """A dependency that lets in tokens of one of ``scopes`` (403 for others) and gives the caller;
    ``to`` says what the others cannot do."""
    needs = " or ".join(scopes)

    def scoped(who: Who) -> Principal:
        if who.scope not in scopes:
            raise HTTPException(403, _at("authorization", f"a {who.scope} token cannot {to} (needs {needs})"))
        return who

    return scoped


require_admin = require_scope("admin")
require_operator = require_scope("operator", "admin", to="read the airspace")
require_feed = require_scope("feed", "admin", to="post pedestrians")


def uav_access(uav_id: UavId, who: Who) -> Principal:
    """A dependency for ``/v1/uavs/{uav_id}/...``: that UAV's own token, or admin."""
    if not who.is_uav(uav_id):
        raise _not_its(who, uav_id)
    return who


def uav_read_access(uav_id: UavId, who: Who) -> Principal:
    """A dependency for reading ``/v1/uavs/{uav_id}/...`` (and declaring its emergency): its own
    token, operator or admin."""
    if not (who.is_uav(uav_id) or who.can_read()):
        raise _not_its(who, uav_id)
    return who


def _not_its(who: Principal, uav_id: str) -> HTTPException:
    if who.scope == "uav":
        return HTTPException(403, _at("uav_id", f"this token belongs to UAV {who.uav_id!r}, not {uav_id!r}"))
    return HTTPException(403, _at("authorization", f"a {who.scope} token cannot do this for UAV {uav_id!r}"))


def _at(field: str, message: str) -> list[dict[str, str]]:
    """An HTTPException detail that names the input at fault (the app's error body)."""
    return [{"field": field, "message": message}]


async def refuse(ws: WebSocket, code: int, reason: str) -> None:
    """Close a socket with an application code (4401, 4403, 4404) and a reason the client can
    read; accepting first, since a close before the handshake reaches clients as a bare 403."""
    await ws.accept()
    await ws.close(code=code, reason=reason[:120])
