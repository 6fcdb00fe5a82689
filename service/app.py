"""The app factory: ``create_app(settings)`` → a FastAPI app with the service inside; and
``run_server``: that app on a listening socket, under uvicorn."""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from airspace.world import World

from . import __doc__ as _doc
from . import startup
from .api import airspace, constraints, dashboard, docs, pedestrians, tokens, uavs
from .api.deps import ERROR_CODES
from .api.uav_socket import UavSockets
from .engine import EngineError
from .logs import install_redaction
from .runtime import Service, load_world
from .schemas import Error
from .settings import Settings
from .store import StoreError
from .supervisor import STARTUP_FAILED, notify_ready, worker_starts

log = logging.getLogger("pharos.service")
VERSION = "1"


class BodyLimit:
    """ASGI middleware: bodies over ``limit`` bytes get 413 before the app reads them (whether
    Content-Length says so up front or a chunked body grows past it)."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for k, v in scope["headers"]:
            if k == b"content-length":
                try:
                    size = int(v)
                except ValueError:
                    size = -1
                if size > self.limit or size < 0:
                    return await _too_large(send, self.limit)
        seen = 0
        refused = False
        started = False

        async def limited():
            nonlocal seen, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    refused = True
                    if not started:
                        await _too_large(send, self.limit)
                    return {"type": "http.disconnect"}  # the app stops reading: the client "left"
            return message

        async def guarded_send(message):
            nonlocal started
            if refused:
                return  # our 413 went out instead
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        await self.app(scope, limited, guarded_send)


async def _too_large(send, limit: int) -> None:
    body = Error(error=f"request body larger than {limit} bytes").model_dump_json().encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": 413, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def create_app(
    settings: Settings | None = None,
    service: Service | None = None,
    world: Callable[[], World | None] | None = None,
) -> FastAPI:
    """The ASGI app. ``service``: one built already (tests); ``world``: asked for the map's world
    when the service starts (a supervisor's, loaded already; None from it: load the map)."""
    settings = settings or Settings()
    install_redaction(settings.admin_token)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        svc = service or _service(settings, world)
        app.state.service = svc
        app.state.registry = None  # (made at the first scrape of /metrics: prometheus_client loads then)
        await svc.start()
        startup.step("start")
        try:
            yield
        finally:
            await svc.stop()

    app = FastAPI(
        title="Pharos",
        version=VERSION,
        summary="Airspace coordination for UAV fleets: exclusive-space leases every tick",
        description=_doc,
        lifespan=lifespan,
        docs_url=None,  # served from the app's own files, below: /docs works offline
        redoc_url=None,
        # (its own few routes' errors by model, as FastAPI documents them: in each route's media type)
        responses={code: {"model": Error, "description": said} for code, said in ERROR_CODES.items()},
    )
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    if settings.zone_size is not None:  # one of the instances of a zoned airspace
        from .api import zoned

        routers = [zoned.router, dashboard.router]
        app.router.routes.extend(zoned.SHARED)
    else:
        routers = [uavs.router, pedestrians.router, airspace.router, constraints.router, tokens.router,
                   dashboard.router]  # fmt: skip
    for r in routers:
        # their routes as they were built when their modules were imported (once per process, and
        # a later worker inherits them from the supervisor): ``include_router`` builds each again
        # for every app, on its first request, which was 0.1–0.2 s of CPU before a worker's first answer
        app.router.routes.extend(r.routes)
    docs.install(app)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        detail = []
        content_type = request.headers.get("content-type", "")
        for err in exc.errors():
            loc = [str(x) for x in err.get("loc", ())]
            if loc and loc[0] in ("body", "query", "path", "header"):
                loc = loc[1:] if loc[0] == "body" else loc
            body = exc.body if isinstance(exc.body, dict) else {}
            if len(loc) > 1 and loc[0] not in body and loc[0] in {str(v) for v in body.values()}:
                loc = loc[1:]  # a tagged union's tag (the token's scope), not a field of the body
            if err.get("type") == "json_invalid":
                loc = []  # the position in the text is in the message's context, not a field
            message = err.get("msg", "invalid")
            if err.get("type") == "value_error":
                message = message.removeprefix("Value error, ")  # our validators' own words
            if not loc and err.get("type") == "model_attributes_type" and "json" not in content_type:
                # without a JSON content-type the body is not parsed: say so, not "not a dictionary"
                message = (
                    "the body must be a JSON object sent with 'content-type: application/json' (this one's "
                    f"content-type: {content_type or 'none'})"
                )
            detail.append({"field": ".".join(loc) or "body", "message": message})
        return JSONResponse({"error": "invalid request", "detail": detail}, status_code=422)

    @app.exception_handler(EngineError)
    async def engine_error(request: Request, exc: EngineError):
        return JSONResponse(
            {"error": exc.message, "detail": [{"field": exc.field, "message": exc.message}]},
            status_code=exc.status,
        )

    @app.exception_handler(StoreError)
    async def store_error(request: Request, exc: StoreError):
        # what was asked is not durable, so not done: the client may send it again as it is
        message = f"store unreachable, nothing was changed; retry: {exc}"
        return JSONResponse(
            {"error": message, "detail": [{"field": "store", "message": str(exc)}]},
            status_code=503,
            headers={"Retry-After": "1"},
        )

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        status, headers = exc.status_code, getattr(exc, "headers", None)
        if status == 400 and exc.detail == "There was an error parsing the body":
            # (a body that is not UTF-8 text): bad input like any other, for the field it was
            status, exc.detail = 422, [{"field": "body", "message": "the body is not JSON text (UTF-8)"}]
        if status == 405:  # every method of the path, not only those of the route that matched first
            headers = {**(headers or {}), "Allow": ", ".join(_allowed(app, request.scope))}
        if isinstance(exc.detail, list):
            body = {"error": exc.detail[0]["message"] if exc.detail else "error", "detail": exc.detail}
        else:
            body = {"error": str(exc.detail), "detail": []}
        return JSONResponse(body, status_code=status, headers=headers)

    @app.get("/healthz", tags=["health"], summary="The process is alive")
    async def healthz():
        # (the worker's pid and how many the supervisor has started: 0 when it runs unsupervised)
        return {"status": "ok", "pid": os.getpid(), "worker_starts": worker_starts()}

    @app.get(
        "/readyz",
        tags=["health"],
        summary="Map and model loaded, store reachable, ticking",
        responses={
            503: {
                "model": Error,
                "description": "Starting, degraded (the store is unreachable: the error says since when and "
                "whether leases still flow), the last tick failed, or another instance leads",
            }
        },
    )
    async def readyz(request: Request):
        svc: Service | None = getattr(request.app.state, "service", None)
        if svc is None:
            raise HTTPException(503, "not ready: starting")
        if not svc.ready:
            raise HTTPException(503, svc.not_ready())
        return svc.readiness()

    @app.get("/metrics", tags=["health"], summary="Prometheus metrics", response_class=PlainTextResponse)
    async def prometheus(request: Request):
        from prometheus_client import CONTENT_TYPE_LATEST, generate_latest  # (not needed to start)

        from .metrics import registry_for

        state = request.app.state
        if state.registry is None:
            state.registry = registry_for(state.service)
        return PlainTextResponse(generate_latest(state.registry), media_type=CONTENT_TYPE_LATEST)

    app.add_middleware(UavSockets, fastapi_app=app)  # outermost: the busiest path skips the rest
    openapi = app.openapi

    def served_openapi() -> dict:
        if app.openapi_schema is None:
            svc = getattr(app.state, "service", None)
            describe_world(openapi(), svc.world if svc is not None else load_world(settings.map))
        return app.openapi_schema

    app.openapi = served_openapi
    return app


def _service(settings: Settings, world: Callable[[], World | None] | None) -> Service:
    """The service on the map's world: ``world``'s, or loaded here (its answer None, or no ``world``)."""
    loaded = world() if world is not None else None
    if loaded is None:
        loaded = load_world(settings.map)
    startup.step("map")
    if settings.zone_size is not None:
        from .zoned import ZonedService

        return ZonedService(settings, loaded)
    svc = Service(settings, loaded)
    startup.step("model and engine")
    return svc


def serving(app: FastAPI) -> None:
    """(Called once the app's service started and its socket is served.) Say so in the log, with
    how long the start took, and tell a supervisor."""
    svc: Service = app.state.service
    startup.step("serving")
    log.info(
        "Pharos serving %s (%d buildings) with %s on the %s store, tick %g ms; %s",
        svc.settings.map,
        len(svc.world.buildings),
        svc.settings.model,
        svc.store.name,
        svc.settings.tick_ms,
        startup.summary(),
    )
    notify_ready()


def run_server(settings: Settings, sock: socket.socket, world: Callable[[], World | None] | None) -> int:
    """The service on ``sock`` until it is stopped: 0, or ``STARTUP_FAILED`` when it did not start.
    ``world``: asked for the map's world when the service starts (the supervisor's; None: load it)."""
    import uvicorn

    from .connections import protocols

    startup.log_to_stderr(settings.log_level)  # (a worker forked before the options were parsed)

    class Server(uvicorn.Server):
        async def startup(self, sockets: list[socket.socket] | None = None) -> None:
            await super().startup(sockets)
            if self.started:  # (the service started, and the socket is served)
                serving(app)

    http, ws = protocols(settings)
    app = create_app(settings, world=world)
    startup.step("app")
    server = Server(
        uvicorn.Config(
            app,
            host=settings.host,
            port=settings.port,
            log_level=settings.log_level,
            http=http,
            ws=ws or "none",
            ws_max_size=settings.max_body_bytes,
            ws_ping_interval=settings.ws_ping_interval,
            ws_ping_timeout=settings.ws_ping_interval,
            timeout_keep_alive=settings.idle_timeout,
            timeout_graceful_shutdown=5,
        )
    )
    server.run(sockets=[sock])
    return 0 if server.started else STARTUP_FAILED


METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def _allowed(app: FastAPI, scope) -> list[str]:
    """The methods some route answers at the request's path (what a 405's ``Allow`` lists)."""
    routes = app.router.routes
    return [m for m in METHODS if any(r.matches({**scope, "method": m})[0] == Match.FULL for r in routes)]


def describe_world(doc: dict, world: World) -> None:
    """Say in the document where the served world is: a JSON Schema cannot state the rules a
    position must also meet (inside the world box, not in a building's cell), so the position
    fields' descriptions do."""
    lo, hi = (", ".join(f"{v:g}" for v in p) for p in (world.p_min, world.p_max))
    where = (
        f"ENU metres inside this airspace's world box [{lo}] to [{hi}) (x east, y north, z up; cells of "
        f"{world.cell:g} m), and not in a cell of one of its {len(world.buildings)} buildings "
        "(GET /v1/airspace/map): any other position is refused with 422 naming the field."
    )
    schemas = doc["components"]["schemas"]
    for name, field in (("Telemetry", "position"), ("Destination", "position")):
        schemas[name]["properties"][field]["description"] = where
    lo2, hi2 = (", ".join(f"{v:g}" for v in p[:2]) for p in (world.p_min, world.p_max))
    schemas["Pedestrian"]["properties"]["position"]["description"] = (
        f"ENU metres (x east, y north) on the world's footprint [{lo2}] to [{hi2}): else 422."
    )
