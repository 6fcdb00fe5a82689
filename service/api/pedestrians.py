"""Crowdsourced pedestrian feeds: batches of anonymous positions that expire after their TTL."""

from __future__ import annotations

import time

from fastapi import APIRouter, HTTPException

from .. import actions
from ..schemas import Human, PedestrianBatch, PedestriansAccepted
from .deps import Svc, Who, require_read

router = APIRouter(prefix="/v1/pedestrians", tags=["pedestrians"])


@router.post("", response_model=PedestriansAccepted, summary="Post a batch of pedestrians (feed token)")
async def post_pedestrians(body: PedestrianBatch, svc: Svc, who: Who):
    if who.scope not in ("feed", "admin"):
        raise HTTPException(403, f"a {who.scope} token cannot post pedestrians (needs feed or admin)")
    accepted, total = actions.add_pedestrians(svc, who.token_id, body)
    return {"accepted": accepted, "total": total}


@router.get("", response_model=list[Human], summary="Live pedestrians (operator)")
async def list_pedestrians(svc: Svc, who: Who):
    require_read(who)
    now = time.time()
    return [
        {"id": k, "position": [h[0], h[1]], "velocity": [h[2], h[3]], "expires_at": h[4]}
        for k, h in svc.engine.humans.items()
        if h[4] > now
    ]
