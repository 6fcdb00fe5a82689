"""``pharos fleet`` and ``pharos pedestrians``: simulated clients of a running server."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

Opt = typer.Option
ADMIN_TOKEN_FILE = Path(".pharos/admin-token")


def resolve_token(given: str | None) -> str:
    """``--token``, else ``PHAROS_ADMIN_TOKEN``, else the file ``pharos serve`` writes
    (``.pharos/admin-token`` under the working directory)."""
    if given:
        return given
    if os.environ.get("PHAROS_ADMIN_TOKEN"):
        return os.environ["PHAROS_ADMIN_TOKEN"]
    if ADMIN_TOKEN_FILE.is_file():
        return ADMIN_TOKEN_FILE.read_text().strip()
    raise typer.BadParameter(
        f"no token: pass --token, set PHAROS_ADMIN_TOKEN, or run where {ADMIN_TOKEN_FILE} exists",
        param_hint="--token",
    )


def _fail(e: Exception) -> typer.Exit:
    typer.echo(f"pharos: {e}", err=True)
    return typer.Exit(1)


def register(app: typer.Typer) -> None:
    @app.command("fleet")
    def fleet(
        uavs: Annotated[int, Opt("--uavs", min=1, help="simulated UAVs")] = 10,
        server: Annotated[str, Opt("--server", help="the Pharos server")] = "http://127.0.0.1:8000",
        token: Annotated[
            str | None,
            Opt("--token", help="admin token (default: $PHAROS_ADMIN_TOKEN or .pharos/admin-token)"),
        ] = None,
        seconds: Annotated[
            float | None, Opt("--seconds", min=0, help="stop after this long (default: never)")
        ] = None,
        seed: Annotated[int | None, Opt("--seed", help="start cells and destinations")] = None,
        keep: Annotated[bool, Opt("--keep", help="leave the UAVs registered at the end")] = False,
        radius: Annotated[
            float, Opt("--radius", min=1, help="new destinations within this many metres")
        ] = 40.0,
    ) -> None:
        """Fly N simulated UAVs that keep to their leases (10 Hz telemetry over their sockets)."""
        from .fleet import run_fleet
        from .sdk import PharosError

        try:
            report = run_fleet(server, uavs, resolve_token(token), seconds=seconds, seed=seed, keep=keep,
                               radius=radius, echo=typer.echo)  # fmt: skip
        except PharosError as e:
            raise _fail(e) from None
        if report.violations or report.lost:
            raise typer.Exit(1)

    @app.command("pedestrians")
    def pedestrians(
        count: Annotated[int, Opt("--count", min=1, help="pedestrians walking")] = 100,
        server: Annotated[str, Opt("--server", help="the Pharos server")] = "http://127.0.0.1:8000",
        token: Annotated[
            str | None,
            Opt("--token", help="feed or admin token (default: $PHAROS_ADMIN_TOKEN or .pharos/admin-token)"),
        ] = None,
        rate: Annotated[float, Opt("--rate", min=0.01, help="batches per second")] = 2.0,
        ttl: Annotated[
            float | None, Opt("--ttl", min=0.01, max=60, help="seconds a report lives (default: 3 periods)")
        ] = None,
        seconds: Annotated[
            float | None, Opt("--seconds", min=0, help="stop after this long (default: never)")
        ] = None,
        seed: Annotated[int | None, Opt("--seed")] = None,
    ) -> None:
        """Post a simulated pedestrian feed: M people walking the map by the simulation's motion model."""
        from .pedestrians import run_pedestrians
        from .sdk import PharosError

        try:
            run_pedestrians(server, count, resolve_token(token), rate=rate, ttl=ttl, seconds=seconds,
                            seed=seed, echo=typer.echo)  # fmt: skip
        except PharosError as e:
            raise _fail(e) from None

    @app.command("demo")
    def demo(
        port: Annotated[int, Opt("--port", help="the server's port")] = 8000,
        uavs: Annotated[int, Opt("--uavs", min=1, help="simulated UAVs in the fleet")] = 20,
        pedestrians: Annotated[int, Opt("--pedestrians", min=1, help="pedestrians in the feed")] = 40,
        mavlink: Annotated[
            bool, Opt("--mavlink/--no-mavlink", help="one MAVLink vehicle via the bridge")
        ] = True,
        seconds: Annotated[
            float | None, Opt("--seconds", min=1, help="stop after this long (default: Ctrl-C)")
        ] = None,
    ) -> None:
        """Server + fleet + pedestrian feed + a MAVLink vehicle through the bridge, one command."""
        from .demo import DemoConfig, run_demo

        raise typer.Exit(run_demo(DemoConfig(port=port, uavs=uavs, pedestrians=pedestrians, mavlink=mavlink,
                                             seconds=seconds)))  # fmt: skip
