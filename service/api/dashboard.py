"""The operator dashboard: the page at ``/``, its static files under ``/dashboard/``, and the
``pharos.trajectory/1`` files the server was given (``PHAROS_REPLAY``) for it to replay.

Everything under ``service/dashboard/`` is served as committed; only ``vendor/three.module.min.js``
(three.js + OrbitControls, tree-shaken) is built, and serving or testing never needs npm. After
changing ``dashboard/vendor.js`` or the versions in ``dashboard/package.json``, rebuild it with::

    cd dashboard && npm ci && npm run build    # reproducible: same versions, same bytes

(``npm run format`` / ``npm run check`` there run Prettier over the page's own sources.)
"""

from __future__ import annotations

import os
from pathlib import Path

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel
from starlette.staticfiles import StaticFiles

from .deps import ERRORS, Svc, require_operator

ASSETS = Path(__file__).resolve().parent.parent / "dashboard"
# revalidate on every load (ETag / Last-Modified make that a 304): file names carry no version, and
# an upgraded server must never run with yesterday's page
CACHE = "no-cache"
# the page fetches nothing but its own origin: no CDN, no third-party anything, no inline script
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)


class _Assets(StaticFiles):
    """Starlette's static files (conditional GET, HEAD, no way out of the folder) with our headers."""

    async def get_response(self, path: str, scope) -> FileResponse:
        response = await super().get_response(path, scope)
        response.headers["Cache-Control"] = CACHE
        response.headers["X-Content-Type-Options"] = "nosniff"
        if path == "index.html":
            response.headers["Content-Security-Policy"] = CSP
        return response


_assets = _Assets(directory=ASSETS)
router = APIRouter(tags=["dashboard"], responses=ERRORS)


@router.get("/", include_in_schema=False)
async def index(request: Request):
    return await _assets.get_response("index.html", request.scope)


@router.get("/dashboard/{path:path}", include_in_schema=False)
async def asset(path: str, request: Request):
    return await _assets.get_response(os.path.normpath(os.path.join(*path.split("/"))), request.scope)


class Replay(BaseModel):
    name: str
    """The shortest tail of the file's path that no other replay file shares."""
    url: str
    """Where ``GET`` gives the file (operator token)."""
    bytes: int | None
    """Its size; null when the file is no longer there."""


def replay_names(paths: list[Path]) -> dict[str, Path]:
    """Name each file by the shortest tail of its path no other one ends with: ``pharos evaluate``
    writes every run to ``<out>/trajectory.jsonl``, so two runs differ only in a folder."""
    parts = {tuple(Path(p).resolve().parts): Path(p) for p in paths}
    names = {}
    for key, path in parts.items():
        k = 1
        while sum(other[-k:] == key[-k:] for other in parts) > 1:
            k += 1
        names["/".join(key[-k:])] = path
    return names


@router.get(
    "/v1/replays",
    response_model=list[Replay],
    summary="Trajectory files the dashboard can replay",
    dependencies=[Depends(require_operator)],
    responses={
        200: {
            "links": {
                "GetReplay": {"operationId": "replay", "parameters": {"name": "$response.body#/0/name"}}
            }
        }
    },
)
async def replays(svc: Svc, request: Request):
    out = []
    for name, path in replay_names(svc.settings.replay).items():
        size = path.stat().st_size if path.is_file() else None
        out.append({"name": name, "url": str(request.url_for("replay", name=name)), "bytes": size})
    return out


@router.get(
    "/v1/replays/{name:path}",
    name="replay",
    operation_id="replay",
    summary="One trajectory file (pharos.trajectory/1, JSON Lines)",
    response_class=FileResponse,
    responses={200: {"content": {"application/x-ndjson": {}}}},
    dependencies=[Depends(require_operator)],
)
async def replay(name: str, svc: Svc):
    path = replay_names(svc.settings.replay).get(name)
    if path is None:
        raise HTTPException(
            404, [{"field": "name", "message": f"no replay named {name!r} (see /v1/replays)"}]
        )
    if not path.is_file():
        raise HTTPException(404, [{"field": "name", "message": f"replay {name!r}: its file is gone"}])
    return FileResponse(path, media_type="application/x-ndjson", headers={"Cache-Control": CACHE})
