"""``pharos fleet`` and ``pharos pedestrians``: simulated clients of a running server."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

Opt = typer.Option
ADMIN_TOKEN_FILE = Path(".pharos/admin-token")


GiveUp = Annotated[
    float,
    Opt("--give-up", min=0, help="seconds the server may stay unreachable before the command exits with 1"),
]

TOKEN_HELP = (
    "default: $PHAROS_TOKEN, $PHAROS_ADMIN_TOKEN, then .pharos/admin-token; given here, it shows in ps"
)


def resolve_token(given: str | None) -> str:
    """The token a client command uses, the same way for each: ``--token``, else
    ``PHAROS_TOKEN``, else ``PHAROS_ADMIN_TOKEN``, else the file ``pharos serve`` writes
    (``.pharos/admin-token`` under the working directory). Environment and file are for secrets:
    any local user can read another's command line."""
    if given:
        return given
    for name in ("PHAROS_TOKEN", "PHAROS_ADMIN_TOKEN"):
        if os.environ.get(name, "").strip():
            return os.environ[name].strip()
    if ADMIN_TOKEN_FILE.is_file():
        return ADMIN_TOKEN_FILE.read_text().strip()
    raise typer.BadParameter(
        f"no token: set PHAROS_TOKEN (or PHAROS_ADMIN_TOKEN), run where {ADMIN_TOKEN_FILE} exists, or pass "
        "--token",
        param_hint="--token",
    )


def _fail(e: Exception) -> typer.Exit:
    typer.echo(f"pharos: {e}", err=True)
    return typer.Exit(1)


def _vec3(text: str | None, option: str) -> tuple[float, float, float] | None:
    if text is None:
        return None
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise typer.BadParameter(
            f"give X,Y,Z in metres (east, north, up), got {text!r}", param_hint=option
        ) from None
    return x, y, z


def register(app: typer.Typer) -> None:
    @app.command("fleet")
    def fleet(
        uavs: Annotated[int, Opt("--uavs", min=1, help="simulated UAVs")] = 10,
        server: Annotated[str, Opt("--server", help="the Pharos server")] = "http://127.0.0.1:8000",
        token: Annotated[
            str | None,
            Opt("--token", help=f"admin token ({TOKEN_HELP})", show_default=False),
        ] = None,
        seconds: Annotated[
            float | None, Opt("--seconds", min=0, help="stop after this long (default: never)")
        ] = None,
        seed: Annotated[int | None, Opt("--seed", help="start cells and destinations")] = None,
        keep: Annotated[bool, Opt("--keep", help="leave the UAVs registered at the end")] = False,
        radius: Annotated[
            float, Opt("--radius", min=1, help="new destinations within this many metres")
        ] = 40.0,
        give_up: GiveUp = 60.0,
    ) -> None:
        """Fly N simulated UAVs that keep to their leases (10 Hz telemetry over their sockets)."""
        from .fleet import run_fleet
        from .sdk import PharosError

        try:
            report = run_fleet(server, uavs, resolve_token(token), seconds=seconds, seed=seed, keep=keep,
                               radius=radius, give_up=give_up, echo=typer.echo)  # fmt: skip
        except PharosError as e:
            raise _fail(e) from None
        if report.violations or report.lost:
            raise typer.Exit(1)

    @app.command("uav")
    def uav(
        uav_id: Annotated[str, typer.Argument(help="a registered UAV's id", show_default=False)],
        server: Annotated[str, Opt("--server", help="the Pharos server")] = "http://127.0.0.1:8000",
        token: Annotated[
            str | None,
            Opt("--token", help=f"the UAV's own token, or admin ({TOKEN_HELP})", show_default=False),
        ] = None,
        position: Annotated[
            str | None,
            Opt("--position", help="X,Y,Z: where it starts (ENU m) [default: where it was registered]"),
        ] = None,
        destination: Annotated[
            str | None, Opt("--destination", help="X,Y,Z: send it there first [default: the one it has]")
        ] = None,
        seconds: Annotated[
            float | None, Opt("--seconds", min=0, help="stop after this long (default: Ctrl-C)")
        ] = None,
        give_up: GiveUp = 60.0,
    ) -> None:
        """Fly one registered UAV: report its position at 10 Hz by the client rule, print its leases."""
        from .sdk import PharosError
        from .uav import run_uav

        try:
            start, goal = _vec3(position, "--position"), _vec3(destination, "--destination")
            run_uav(server, uav_id, resolve_token(token), position=start, destination=goal, seconds=seconds,
                    give_up=give_up, echo=typer.echo)  # fmt: skip
        except (PharosError, ValueError) as e:
            raise _fail(e) from None

    @app.command("pedestrians")
    def pedestrians(
        count: Annotated[int, Opt("--count", min=1, help="pedestrians walking")] = 100,
        server: Annotated[str, Opt("--server", help="the Pharos server")] = "http://127.0.0.1:8000",
        token: Annotated[
            str | None,
            Opt("--token", help=f"feed or admin token ({TOKEN_HELP})", show_default=False),
        ] = None,
        rate: Annotated[float, Opt("--rate", min=0.01, help="batches per second")] = 2.0,
        ttl: Annotated[
            float | None, Opt("--ttl", min=0.01, max=60, help="seconds a report lives (default: 3 periods)")
        ] = None,
        seconds: Annotated[
            float | None, Opt("--seconds", min=0, help="stop after this long (default: never)")
        ] = None,
        seed: Annotated[int | None, Opt("--seed")] = None,
        give_up: GiveUp = 60.0,
    ) -> None:
        """Post a simulated pedestrian feed: M people walking the map by the simulation's motion model."""
        from .pedestrians import run_pedestrians
        from .sdk import PharosError

        try:
            run_pedestrians(server, count, resolve_token(token), rate=rate, ttl=ttl, seconds=seconds,
                            seed=seed, give_up=give_up, echo=typer.echo)  # fmt: skip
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
