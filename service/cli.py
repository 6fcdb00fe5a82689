"""``pharos serve`` and ``pharos openapi``."""

from __future__ import annotations

import json
import logging
import os
import socket
from pathlib import Path
from typing import Annotated

import typer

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


def _port_taken(host: str, port: int) -> bool:
    """Whether something listens on ``host:port`` already (bound as uvicorn binds: SO_REUSEADDR)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def _opt(name: str, help: str | None = None):
    """The ``pharos serve`` option of setting ``name``: its help (the setting's description unless
    given), the default the settings have, and the environment variable that sets it too."""
    field = Settings.model_fields[name]
    default = field.default_factory() if field.default_factory is not None else field.default
    if isinstance(default, Path) and default.is_relative_to(ROOT):
        default = default.relative_to(ROOT)
    shown = {None: "none", False: "off"}.get(default, default) if not isinstance(default, list) else "none"
    env = f"PHAROS_{name.upper()}"
    return Opt(
        f"--{name.replace('_', '-')}",
        help=f"{help or field.description} (env {env})",
        show_default=str(shown),
    )


def register(app: typer.Typer) -> None:
    @app.command("serve")
    def serve(
        map: Annotated[Path | None, _opt("map")] = None,
        model: Annotated[Path | None, _opt("model")] = None,
        redis_url: Annotated[str | None, _opt("redis_url")] = None,
        host: Annotated[str | None, _opt("host", "bind address")] = None,
        port: Annotated[int | None, _opt("port", "TCP port")] = None,
        tick_ms: Annotated[float | None, _opt("tick_ms", "tick period in ms")] = None,
        release_after: Annotated[float | None, _opt("release_after")] = None,
        admin_token_file: Annotated[
            Path | None, _opt("admin_token_file", "the admin token's file (read, or written when missing)")
        ] = None,
        insecure_no_auth: Annotated[
            bool | None, _opt("insecure_no_auth", "DEVELOPMENT ONLY: no tokens, every request is admin")
        ] = None,
        replay: Annotated[
            list[Path] | None,
            _opt("replay", "pharos.trajectory/1 file the dashboard may replay (repeatable)"),
        ] = None,
        log_level: Annotated[str | None, _opt("log_level", "debug, info, warning, error")] = None,
    ) -> None:
        """Run the airspace coordination server (REST + WebSocket, one lease per UAV per tick)."""
        import uvicorn

        from .app import create_app
        from .connections import protocols

        settings = ensure_admin_token(
            settings_from(
                map=map,
                model=model,
                redis_url=redis_url,
                host=host,
                port=port,
                tick_ms=tick_ms,
                release_after=release_after,
                admin_token_file=admin_token_file,
                insecure_no_auth=insecure_no_auth,
                log_level=log_level,
                replay=replay or None,
            )  # fmt: skip
        )
        logging.basicConfig(
            level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
        )
        if settings.port and _port_taken(settings.host, settings.port):
            typer.echo(f"pharos serve: port {settings.port} on {settings.host} is taken (another server?); "
                       "try --port", err=True)  # fmt: skip
            raise typer.Exit(2)
        typer.echo(
            f"pharos: serving on http://{settings.host}:{settings.port}  (API docs at /docs)", err=True
        )
        http, ws = protocols(settings)
        uvicorn.run(
            create_app(settings),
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


def openapi_text() -> str:
    from .app import create_app

    doc = create_app(Settings(insecure_no_auth=True)).openapi()
    return json.dumps(doc, indent=2, sort_keys=True) + "\n"
