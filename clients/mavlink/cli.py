"""``pharos sim-vehicle`` and ``pharos bridge``: the MAVLink vehicle simulator and the MAVLink bridge."""

from __future__ import annotations

import logging
from enum import StrEnum
from typing import Annotated

import typer

from ..cli import TOKEN_HELP, resolve_token

Opt = typer.Option


class Mode(StrEnum):
    fence = "fence"
    guided = "guided"


def _logging(level: str) -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _origin(text: str | None):
    if text is None:
        return None
    from airspace.world import GeoOrigin

    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"give LAT,LON,ALT (degrees, degrees, metres), got {text!r}") from None
    return GeoOrigin(lat, lon, alt)


def register(app: typer.Typer) -> None:
    """Add ``sim-vehicle`` and ``bridge`` to ``app``."""

    @app.command("sim-vehicle")
    def sim_vehicle(
        mavlink: Annotated[str, Opt("--mavlink", help="pymavlink connection, e.g. udpout:127.0.0.1:14550")],
        sysid: Annotated[int, Opt(min=1, max=255, help="MAVLink system id (the UAV is <prefix><sysid>)")] = 1,
        lat: Annotated[float, Opt(min=-90, max=90, help="start latitude, degrees")] = 60.1706,
        lon: Annotated[float, Opt(min=-180, max=180, help="start longitude, degrees")] = 24.9476,
        alt: Annotated[float, Opt(help="start altitude, metres (ellipsoidal; reported as MSL)")] = 56.5,
        speed: Annotated[
            float, Opt(min=0.1, help="m/s; a lease is one cell per tick (1 m cells at 10 Hz need ≥ 10 m/s)")
        ] = 12.0,
        local_position: Annotated[bool, Opt(help="also send LOCAL_POSITION_NED (about the start)")] = True,
        log_level: Annotated[str, Opt(help="debug, info, warning, error")] = "info",
    ) -> None:
        """A simulated MAVLink 2 vehicle: positions out, geofence and position targets in."""
        from .sim_vehicle import SimVehicle, serve

        _logging(log_level)
        serve(SimVehicle(mavlink, sysid, lat, lon, alt, speed=speed, local_position=local_position))

    @app.command("bridge")
    def bridge(
        mavlink: Annotated[str, Opt("--mavlink", help="pymavlink connection, e.g. udpin:0.0.0.0:14550")],
        server: Annotated[str, Opt("--server", help="Pharos base URL, e.g. http://127.0.0.1:8000")],
        token: Annotated[
            str | None,
            Opt(help=f"admin (registers vehicles), or one UAV's own ({TOKEN_HELP})", show_default=False),
        ] = None,
        mode: Annotated[
            Mode, Opt(help="fence: geofence uploads + targets; guided: targets only")
        ] = Mode.fence,
        uav_prefix: Annotated[str, Opt(help="UAV id of system id N: <prefix>N")] = "mav-",
        origin: Annotated[
            str | None, Opt(help="LAT,LON,ALT of the map origin [default: GET /v1/airspace/map]")
        ] = None,
        geoid_height: Annotated[
            float, Opt(help="metres the geoid lies above the ellipsoid (ellipsoidal = MAVLink alt + this)")
        ] = 0.0,
        stale_after: Annotated[float, Opt(min=0.1, help="seconds without HEARTBEAT before stale")] = 3.0,
        speed: Annotated[
            float, Opt(min=0.1, help="cruise speed, m/s: leases the vehicles cannot fly in time are not sent")
        ] = 10.0,
        constraints_every: Annotated[
            float,
            Opt(min=0, help="seconds between reads of the constraints (exclusion fences); 0: not read"),
        ] = 2.0,
        log_level: Annotated[str, Opt(help="debug, info, warning, error")] = "info",
    ) -> None:
        """Bridge MAVLink vehicles to a Pharos server: telemetry up, leases and constraints down."""
        import asyncio

        from .bridge import BridgeConfig, BridgeError, serve

        _logging(log_level)
        config = BridgeConfig(
            mavlink, server, resolve_token(token), mode=mode.value, uav_prefix=uav_prefix,
            origin=_origin(origin), geoid_height=geoid_height, stale_after=stale_after, speed=speed,
            constraints_every=constraints_every,
        )  # fmt: skip
        try:
            asyncio.run(serve(config))
        except BridgeError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
