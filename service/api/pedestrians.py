"""Crowdsourced pedestrian feeds: batches of anonymous positions that expire after their TTL."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Depends

from .. import actions
from ..auth import Principal
from ..schemas import Human, PedestrianBatch, PedestriansAccepted
from .deps import ERRORS, Svc, require_feed, require_operator

router = APIRouter(prefix="/v1/pedestrians", tags=["pedestrians"], responses=ERRORS)


@router.post("", response_model=PedestriansAccepted, summary="Post a batch of pedestrians (feed token)")
async def post_pedestrians(
    body: PedestrianBatch, svc: Svc, feed: Annotated[Principal, Depends(require_feed)]
):
    accepted, total = actions.add_pedestrians(svc, feed.token_id, body)
    return {"accepted": accepted, "total": total}


@router.get(
    "",
    response_model=list[Human],
    summary="Live pedestrians (operator)",
    dependencies=[Depends(require_operator)],
)
async def list_pedestrians(svc: Svc):
    now = time.time()
    return [
        {"id": k, "position": [h[0], h[1]], "velocity": [h[2], h[3]], "expires_at": h[4]}
        for k, h in svc.engine.humans.items()
        if h[4] > now
    ]
