"""Shared dependencies: the running service, and who is calling."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket

from ..auth import INSECURE, Principal
from ..runtime import Service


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
        raise HTTPException(401, "missing bearer token (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})  # fmt: skip
    principal = svc.tokens.authenticate(token)
    if principal is None:
        raise HTTPException(401, "unknown or revoked token", headers={"WWW-Authenticate": "Bearer"})
    return principal


def principal(request: Request) -> Principal:
    return authenticate(service(request), request.headers.get("authorization"))


def ws_principal(ws: WebSocket) -> Principal:
    svc: Service = ws.app.state.service
    return authenticate(svc, ws.headers.get("authorization"), ws.query_params.get("access_token"))


def require_read(who: Principal) -> None:
    if not who.can_read():
        raise HTTPException(403, f"a {who.scope} token cannot read the airspace (needs operator or admin)")


def require_admin(who: Principal) -> None:
    if who.scope != "admin":
        raise HTTPException(403, f"a {who.scope} token cannot do this (needs admin)")


def require_uav(who: Principal, uav_id: str, read: bool = False) -> None:
    """Own UAV (or admin); ``read`` also lets operators in."""
    if who.is_uav(uav_id) or (read and who.can_read()):
        return
    if who.scope == "uav":
        raise HTTPException(403, f"this token belongs to UAV {who.uav_id!r}, not {uav_id!r}")
    raise HTTPException(403, f"a {who.scope} token cannot do this for UAV {uav_id!r}")


Svc = Annotated[Service, Depends(service)]
Who = Annotated[Principal, Depends(principal)]


async def refuse(ws: WebSocket, code: int, reason: str) -> None:
    """Close a socket with an application code (4401, 4403, 4404) and a reason the client can
    read; accepting first, since a close before the handshake reaches clients as a bare 403."""
    await ws.accept()
    await ws.close(code=code, reason=reason[:120])
