"""Token management (admin): create, list (never the secrets), revoke."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from .. import actions
from ..schemas import TokenCreate, TokenCreated, TokenView
from .deps import ERRORS, Svc, require_admin

router = APIRouter(
    prefix="/v1/tokens", tags=["tokens"], dependencies=[Depends(require_admin)], responses=ERRORS
)


def view(rec: dict) -> dict:
    """A token's record as ``TokenView`` (no hash)."""
    return {k: rec[k] for k in ("id", "scope", "uav_id", "name", "created_at")}


@router.post("", status_code=201, response_model=TokenCreated, summary="Create a token (shown once)")
async def create_token(body: TokenCreate, svc: Svc):
    token, rec = await actions.create_token(svc, body)
    return {**view(rec), "token": token}


@router.get("", response_model=list[TokenView], summary="Every token (without secrets)")
async def list_tokens(svc: Svc):
    return [view(r) for r in svc.tokens.records()]


@router.delete("/{token_id}", status_code=204, summary="Revoke a token")
async def revoke_token(token_id: str, svc: Svc):
    await actions.revoke_token(svc, token_id)
