"""Leases as ASTM F3548-21 ``Volume4D`` (the UTM API's wire shape) for exchange with other USSs.

Field names and constraints follow the F3548-21 OpenAPI (``utm.yaml`` 1.0.0, as in
interuss/astm-utm-protocol). The models cover the polygon form only; an exported volume always
carries its altitudes and times, as F3548 requires of operational-intent volumes.

>>> frame = enu_frame(GeoOrigin(60.17, 24.94, 28.0))
>>> v = lease_volume4d([0, 0, 10], [20, 10, 40], frame, 1.8e9, 1.8e9 + 0.2)   # ENU m, unix s
>>> v.model_dump_json()    # {"volume": {"outline_polygon": {"vertices": [{"lat": ..., "lng": ...}, ...
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from datetime import UTC, datetime, timedelta
from fractions import Fraction
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from airspace.geodesy import EnuFrame
from airspace.leases import wgs84_footprint

_RFC3339_UTC = re.compile(r"\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d+)?Z")
_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


class _Wire(BaseModel):
    # F3548: fields a message has but the API does not declare must be ignored.
    model_config = ConfigDict(frozen=True, allow_inf_nan=False, extra="ignore")


class LatLngPoint(_Wire):
    """Point on the earth's surface (degrees, WGS84)."""

    lat: float = Field(ge=-90, le=90)
    lng: float = Field(ge=-180, le=180)


class Polygon(_Wire):
    """Enclosed area; implicitly closed (the last vertex must not repeat the first), edges are the
    shortest paths between consecutive vertices, and the winding is the one giving the smaller area."""

    vertices: list[LatLngPoint] = Field(min_length=3)

    @field_validator("vertices")
    @classmethod
    def _distinct(cls, vertices: list[LatLngPoint]) -> list[LatLngPoint]:
        if len({(v.lat, v.lng) for v in vertices}) != len(vertices):
            raise ValueError("polygon vertices may not be duplicated (nor the first repeated at the end)")
        return vertices


class Altitude(_Wire):
    """Height in metres above the WGS84 ellipsoid."""

    value: float = Field(ge=-8000, le=100000)
    reference: Literal["W84"] = "W84"
    units: Literal["M"] = "M"


class Time(_Wire):
    """RFC 3339 instant in UTC ('Z')."""

    value: str
    format: Literal["RFC3339"] = "RFC3339"

    @field_validator("value")
    @classmethod
    def _rfc3339_utc(cls, value: str) -> str:
        if not _RFC3339_UTC.fullmatch(value):
            raise ValueError(f"time must be RFC 3339 in UTC ending in 'Z', got {value!r}")
        datetime.fromisoformat(value)  # rejects impossible dates such as month 13
        return value

    @property
    def instant(self) -> datetime:
        return datetime.fromisoformat(self.value)


class Volume3D(_Wire):
    """Vertically extruded polygon between two ellipsoidal altitudes."""

    outline_polygon: Polygon
    altitude_lower: Altitude
    altitude_upper: Altitude

    @model_validator(mode="after")
    def _ordered(self) -> Volume3D:
        if not self.altitude_lower.value < self.altitude_upper.value:
            raise ValueError(
                f"altitude_lower ({self.altitude_lower.value}) must be below "
                f"altitude_upper ({self.altitude_upper.value})"
            )
        return self


class Volume4D(_Wire):
    """Contiguous block of geographic spacetime: a Volume3D over [time_start, time_end]."""

    volume: Volume3D
    time_start: Time
    time_end: Time

    @model_validator(mode="after")
    def _ordered(self) -> Volume4D:
        if not self.time_start.instant < self.time_end.instant:
            raise ValueError(
                f"time_start ({self.time_start.value}) must be before time_end ({self.time_end.value})"
            )
        return self


def lease_volume4d(
    lease_min: Sequence[float],
    lease_max: Sequence[float],
    frame: EnuFrame,
    time_start: float,
    time_end: float,
) -> Volume4D:
    """The Volume4D that contains the lease cuboid ``[lease_min, lease_max]`` (ENU metres of
    ``frame``) over ``[time_start, time_end]`` (unix seconds).

    The outline and altitudes are ``airspace.leases.wgs84_footprint`` (the protocol's one rule),
    altitudes rounded outward to millimetres; times
    are rounded outward to milliseconds. The cuboid's vertical edges follow the origin's normal, so
    its ceiling is shifted horizontally from the outline by about height·distance/R (3 cm for a
    100 m tall lease 2 km out); that shift is not added to the outline.
    """
    lo = _as_corner(lease_min, "lease_min")
    hi = _as_corner(lease_max, "lease_max")
    if np.any(lo >= hi):
        axis = "xyz"[int(np.argmax(lo >= hi))]
        raise ValueError(
            f"lease_min must be below lease_max on every axis; {axis}: {lo.tolist()} vs {hi.tolist()}"
        )
    for name, t in (("time_start", time_start), ("time_end", time_end)):
        if not math.isfinite(t):
            raise ValueError(f"{name} must be finite, got {t}")
    if not time_end > time_start:
        raise ValueError(f"time_end ({time_end}) must be after time_start ({time_start})")

    outline, lower, upper = wgs84_footprint(lo, hi, frame)

    # Outward rounding in exact arithmetic: in floats, h·1000 or t·1000 can round up onto a whole
    # mm or ms just above the true value, and flooring that would round inward.
    return Volume4D(
        volume=Volume3D(
            outline_polygon=Polygon(
                vertices=[LatLngPoint(lat=float(lat), lng=float(lng)) for lat, lng in outline]
            ),
            altitude_lower=Altitude(value=math.floor(Fraction(lower) * 1000) / 1000),
            altitude_upper=Altitude(value=math.ceil(Fraction(upper) * 1000) / 1000),
        ),
        time_start=Time(value=_rfc3339_ms(math.floor(Fraction(time_start) * 1000))),
        time_end=Time(value=_rfc3339_ms(math.ceil(Fraction(time_end) * 1000))),
    )


def _as_corner(point: Sequence[float], name: str) -> np.ndarray:
    p = np.asarray(point, dtype=np.float64)
    if p.shape != (3,):
        raise ValueError(f"{name} must be [x, y, z], got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite, got {p.tolist()}")
    return p


def _rfc3339_ms(ms: int) -> str:
    """Whole unix milliseconds → ``YYYY-MM-DDTHH:MM:SS.mmmZ`` (integer arithmetic, no float rounding)."""
    try:
        t = _EPOCH + timedelta(milliseconds=ms)
    except OverflowError:
        raise ValueError(f"time {ms / 1000} s lies outside the years 1 to 9999") from None
    return t.replace(tzinfo=None).isoformat(timespec="milliseconds") + "Z"


#: how far ahead a constraint without an end is said to last (F3548 volumes carry an end time)
OPEN_END_S = 24 * 3600.0


def constraint_volumes(record: dict) -> list[Volume4D]:
    """A constraint (``service.constraints``' record, with its WGS84 ``geo``) as the Volume4D list of
    an F3548 constraint reference: its outline and altitude band, from its start (or creation)
    to its end (or, without one, ``OPEN_END_S`` from now: asked again, it moves on)."""
    geo = record["geo"]
    lower, upper = geo["altitude"]
    start = unix_seconds(record["start"] or record["created_at"])
    end = (
        unix_seconds(record["end"])
        if record["end"]
        else max(start, datetime.now(UTC).timestamp()) + OPEN_END_S
    )
    return [
        Volume4D(
            volume=Volume3D(
                outline_polygon=Polygon(
                    vertices=[LatLngPoint(lat=lat, lng=lon) for lat, lon in geo["outline"]]
                ),
                altitude_lower=Altitude(value=math.floor(Fraction(lower) * 1000) / 1000),
                altitude_upper=Altitude(value=math.ceil(Fraction(upper) * 1000) / 1000),
            ),
            time_start=Time(value=_rfc3339_ms(math.floor(Fraction(start) * 1000))),
            time_end=Time(value=_rfc3339_ms(math.ceil(Fraction(end) * 1000))),
        )
    ]


def unix_seconds(text: str) -> float:
    """An RFC 3339 time (``Z`` or an offset) → unix seconds."""
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def rfc3339(t: float) -> str:
    """Unix seconds → RFC 3339 in UTC to the millisecond (``…Z``)."""
    return _rfc3339_ms(round(Fraction(t) * 1000))
