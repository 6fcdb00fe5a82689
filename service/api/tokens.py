"""Token management (admin): create, list (never the secrets), revoke."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from ..schemas import TokenCreate, TokenCreated, TokenView
from .deps import Svc, Who, require_admin

router = APIRouter(prefix="/v1/tokens", tags=["tokens"])


def _view(rec: dict) -> dict:
    return {k: rec[k] for k in ("id", "scope", "uav_id", "name", "created_at")}


@router.post("", status_code=201, response_model=TokenCreated, summary="Create a token (shown once)")
async def create_token(body: TokenCreate, svc: Svc, who: Who):
    require_admin(who)
    if body.uav_id is not None and body.uav_id not in svc.engine.slot_of:
        raise HTTPException(404, [{"field": "uav_id", "message": f"unknown UAV {body.uav_id!r}"}])
    token, rec = svc.tokens.create(body.scope, body.uav_id, body.name)
    await svc.store.put_token(rec)
    return {**_view(rec), "token": token}


@router.get("", response_model=list[TokenView], summary="Every token (without secrets)")
async def list_tokens(svc: Svc, who: Who):
    require_admin(who)
    return [_view(r) for r in svc.tokens.records()]


@router.delete("/{token_id}", status_code=204, summary="Revoke a token")
async def revoke_token(token_id: str, svc: Svc, who: Who):
    require_admin(who)
    if svc.tokens.get(token_id) is None:
        raise HTTPException(404, [{"field": "token_id", "message": f"unknown token {token_id!r}"}])
    await svc.store.delete_token(token_id)  # the store first: a failure leaves it fully in place
    svc.tokens.revoke(token_id)
    svc.close_sockets(token_id, code=4401, reason="token revoked")
