"""``pharos serve`` and ``pharos openapi``."""

from __future__ import annotations

import errno
import gc
import json
import logging
import os
from pathlib import Path
from typing import Annotated

import typer

from . import startup
from .settings import ROOT, Settings

log = logging.getLogger("pharos.service")
Opt = typer.Option


def settings_from(**given) -> Settings:
    """PHAROS_* environment variables, overridden by the options actually given."""
    return Settings(**{k: v for k, v in given.items() if v is not None})


def ensure_admin_token(settings: Settings) -> Settings:
    """Without an admin token (and with auth on), read ``admin_token_file`` or write a new one
    there (mode 0600). The token itself is never printed or logged."""
    if settings.admin_token or settings.insecure_no_auth:
        return settings
    from .auth import new_token

    path = settings.admin_token_file
    if path.exists():
        token = path.read_text().strip()
        where = f"read the admin token from {path}"
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        token = new_token()
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(token + "\n")
        where = f"wrote a new admin token to {path} (mode 0600)"
    typer.echo(f"pharos: {where}; use it as 'Authorization: Bearer <token>'", err=True)
    return settings.model_copy(update={"admin_token": token})


def _opt(name: str, help: str | None = None, flag: str | None = None):
    """The ``pharos serve`` option of setting ``name``: its help (the setting's description unless
    given), the default the settings have, and the environment variable that sets it too."""
    field = Settings.model_fields[name]
    default = field.default_factory() if field.default_factory is not None else field.default
    if isinstance(default, Path) and default.is_relative_to(ROOT):
        default = default.relative_to(ROOT)
    shown = {None: "none", False: "off"}.get(default, default) if not isinstance(default, list) else "none"
    env = f"PHAROS_{name.upper()}"
    return Opt(
        flag or f"--{name.replace('_', '-')}",
        help=f"{help or field.description} (env {env})",
        show_default=str(shown),
    )


def register(app: typer.Typer) -> None:
    @app.command("serve")
    def serve(
        map: Annotated[Path | None, _opt("map")] = None,
        model: Annotated[Path | None, _opt("model")] = None,
        redis_url: Annotated[str | None, _opt("redis_url")] = None,
        zone_size: Annotated[float | None, _opt("zone_size")] = None,
        zone_ttl_ms: Annotated[int | None, _opt("zone_ttl_ms")] = None,
        instance_id: Annotated[str | None, _opt("instance_id")] = None,
        host: Annotated[str | None, _opt("host", "bind address")] = None,
        port: Annotated[int | None, _opt("port", "TCP port")] = None,
        tick_ms: Annotated[float | None, _opt("tick_ms", "tick period in ms")] = None,
        release_after: Annotated[float | None, _opt("release_after")] = None,
        route_fear: Annotated[float | None, _opt("route_fear")] = None,
        admin_token_file: Annotated[
            Path | None, _opt("admin_token_file", "the admin token's file (read, or written when missing)")
        ] = None,
        insecure_no_auth: Annotated[
            bool | None, _opt("insecure_no_auth", "DEVELOPMENT ONLY: no tokens, every request is admin")
        ] = None,
        supervise: Annotated[bool | None, _opt("supervise", flag="--supervise/--no-supervise")] = None,
        replay: Annotated[
            list[Path] | None,
            _opt("replay", "pharos.trajectory/1 file the dashboard may replay (repeatable)"),
        ] = None,
        log_level: Annotated[str | None, _opt("log_level", "debug, info, warning, error")] = None,
    ) -> None:
        """Run the airspace coordination server (REST + WebSocket, one lease per UAV per tick)."""
        startup.begin("`pharos serve` began")
        # no collections until it serves: what starting allocates all lives on, and the passes over
        # it (pydantic-core's validators are traversed whole) cost ~20% of the start
        # (``Service.start`` freezes it and turns collection on again)
        gc.disable()
        settings = ensure_admin_token(
            settings_from(
                map=map,
                model=model,
                redis_url=redis_url,
                zone_size=zone_size,
                zone_ttl_ms=zone_ttl_ms,
                instance_id=instance_id,
                host=host,
                port=port,
                tick_ms=tick_ms,
                release_after=release_after,
                route_fear=route_fear,
                admin_token_file=admin_token_file,
                insecure_no_auth=insecure_no_auth,
                supervise=supervise,
                log_level=log_level,
                replay=replay or None,
            )  # fmt: skip
        )
        startup.log_to_stderr(settings.log_level)
        from . import supervisor

        try:
            sock = supervisor.bind(settings.host, settings.port)
        except OSError as e:
            why = (
                "is taken (another server?); try --port"
                if e.errno == errno.EADDRINUSE
                else f"failed: {e.strerror}"
            )
            typer.echo(f"pharos serve: port {settings.port} on {settings.host} {why}", err=True)
            raise typer.Exit(2) from None
        # (a random port is chosen once: every worker serves, and names itself, by the same one)
        settings = settings.model_copy(update={"port": sock.getsockname()[1]})
        if settings.supervise and supervisor.can_supervise():
            _serving(settings, "supervised: a worker that dies is replaced at once")
            raise typer.Exit(supervisor.supervise(settings, sock))
        supervisor.release()
        _serving(settings, "one process")
        from .app import run_server

        startup.step("imports")
        raise typer.Exit(run_server(settings, sock, None))

    @app.command("openapi")
    def openapi(out: Annotated[Path, Opt("--out")] = Path("openapi/openapi.json")) -> None:
        """Write the service's OpenAPI document (checked for drift by the tests)."""
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(openapi_text())
        typer.echo(f"wrote {out}")

    @app.command("asyncapi")
    def asyncapi(out: Annotated[Path, Opt("--out")] = Path("openapi/asyncapi.yaml")) -> None:
        """Write the AsyncAPI document of the WebSocket channels (checked for drift by the tests)."""
        from .asyncapi import asyncapi_text

        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(asyncapi_text())
        typer.echo(f"wrote {out}")


def _serving(settings: Settings, how: str) -> None:
    typer.echo(f"pharos: serving on http://{settings.host}:{settings.port}  (API docs at /docs; {how})",
               err=True)  # fmt: skip


def openapi_text() -> str:
    from .app import create_app

    doc = create_app(Settings(insecure_no_auth=True)).openapi()
    return json.dumps(doc, indent=2, sort_keys=True) + "\n"
