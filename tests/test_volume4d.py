"""Lease → F3548 Volume4D: against a per-corner reference (pyproj geocentric steps, rotation by hand),
containment of the cuboid, the wire shape, RFC 3339 times, and clear errors."""

from __future__ import annotations

import json
import math
import re
from datetime import UTC, datetime, timedelta
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from pyproj import Transformer

from airspace.geodesy import EnuFrame
from airspace.world import GeoOrigin
from service.volume4d import Volume4D, lease_volume4d

HELSINKI = GeoOrigin(60.17, 24.94, 28.0)
FRAME = EnuFrame(HELSINKI)

# EPSG:4979 is WGS84 (lat°, lon°, ellipsoidal height m); EPSG:4978 its Earth-centred frame.
_TO_ECEF = Transformer.from_crs("EPSG:4979", "EPSG:4978")
_FROM_ECEF = Transformer.from_crs("EPSG:4978", "EPSG:4979")
_PHI, _LAM = math.radians(HELSINKI.lat), math.radians(HELSINKI.lon)
_ENU_ROWS = np.array(  # east, north, up at the origin, in ECEF
    [
        [-math.sin(_LAM), math.cos(_LAM), 0.0],
        [-math.sin(_PHI) * math.cos(_LAM), -math.sin(_PHI) * math.sin(_LAM), math.cos(_PHI)],
        [math.cos(_PHI) * math.cos(_LAM), math.cos(_PHI) * math.sin(_LAM), math.sin(_PHI)],
    ]
)
_ECEF_0 = np.array(_TO_ECEF.transform(HELSINKI.lat, HELSINKI.lon, HELSINKI.alt))
_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)
_MS = re.compile(r"\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}\.\d{3}Z")


def reference_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """One ENU point → (lat, lon, h): origin ECEF plus the rotated offset, then back to geodetic."""
    ecef = _ECEF_0 + _ENU_ROWS.T @ np.array([x, y, z])
    lat, lon, h = _FROM_ECEF.transform(*ecef)
    return float(lat), float(lon), float(h)


def reference_enu(lat: float, lon: float, h: float) -> np.ndarray:
    return _ENU_ROWS @ (np.array(_TO_ECEF.transform(lat, lon, h)) - _ECEF_0)


def reference_volume(lo, hi) -> dict:
    """Scalar loop over the 8 corners: floor footprint (SW, SE, NE, NW) and the corner heights."""
    footprint = [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])]
    vertices = [reference_geodetic(x, y, lo[2])[:2] for x, y in footprint]
    floor = [reference_geodetic(x, y, lo[2])[2] for x, y in footprint]
    ceiling = [reference_geodetic(x, y, hi[2])[2] for x, y in footprint]
    return {"footprint": footprint, "vertices": vertices, "floor": floor, "ceiling": ceiling}


def unix_ms(time_value: str) -> int:
    return (datetime.fromisoformat(time_value) - _EPOCH) // timedelta(milliseconds=1)


@st.composite
def leases(draw):
    """Cuboids of 1 cm to 200 m per side, all corners within about 2 km of the origin."""
    lo = [draw(st.floats(-1400, 1200)), draw(st.floats(-1400, 1200)), draw(st.floats(-50, 300))]
    hi = [c + draw(st.floats(0.01, 200)) for c in lo]
    start = draw(st.floats(0, 4e9))
    return lo, hi, start, start + draw(st.floats(1e-3, 3600))


@settings(max_examples=200, deadline=None)
@given(leases())
def test_matches_the_reference_and_contains_the_lease(case):
    lo, hi, t0, t1 = case
    v = lease_volume4d(lo, hi, FRAME, t0, t1)
    ref = reference_volume(lo, hi)
    vertices = v.volume.outline_polygon.vertices
    lower, upper = v.volume.altitude_lower.value, v.volume.altitude_upper.value

    assert len(vertices) == 4
    for p, (lat, lon), (x, y) in zip(vertices, ref["vertices"], ref["footprint"], strict=True):
        assert p.lat == pytest.approx(lat, abs=1e-10) and p.lng == pytest.approx(lon, abs=1e-10)
        back = reference_enu(p.lat, p.lng, lower)
        assert math.hypot(back[0] - x, back[1] - y) < 1e-3

    # Containment, to the reference's precision, then exactly against the frame's own heights.
    heights = ref["floor"] + ref["ceiling"]
    assert all(lower - 1e-6 <= h <= upper + 1e-6 for h in heights)
    corners = [(x, y, z) for z in (lo[2], hi[2]) for x, y in ref["footprint"]]
    frame_heights = [FRAME.to_geodetic(c)[2] for c in corners]
    assert all(lower <= h <= upper for h in frame_heights)
    # ... rounded outward to the millimetre, and by no more than that.
    for value in (lower, upper):
        assert abs(value * 1000 - round(value * 1000)) < 1e-6
    assert min(ref["floor"]) - 1e-3 - 1e-6 < lower and upper < max(ref["ceiling"]) + 1e-3 + 1e-6

    # Counter-clockwise seen from above: positive shoelace area in (lng, lat), taken about the first
    # vertex so that a centimetre-wide lease's area is not lost to cancellation.
    ring = [(p.lng - vertices[0].lng, p.lat - vertices[0].lat) for p in vertices]
    area = sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(ring, ring[1:] + ring[:1], strict=True))
    assert area > 0

    # Times: millisecond RFC 3339 in UTC, start floored and end ceiled (compared exactly).
    start_ms, end_ms = unix_ms(v.time_start.value), unix_ms(v.time_end.value)
    assert _MS.fullmatch(v.time_start.value) and _MS.fullmatch(v.time_end.value)
    assert Fraction(start_ms, 1000) <= Fraction(t0) < Fraction(start_ms + 1, 1000)
    assert Fraction(end_ms - 1, 1000) < Fraction(t1) <= Fraction(end_ms, 1000)

    assert Volume4D.model_validate_json(v.model_dump_json()) == v


def test_wire_shape_is_f3548():
    v = lease_volume4d([-5.0, -5.0, 10.0], [5.0, 5.0, 40.0], FRAME, 1797119999.5, 1797120059.5)
    doc = json.loads(v.model_dump_json())
    assert doc.keys() == {"volume", "time_start", "time_end"}
    assert doc["volume"].keys() == {"outline_polygon", "altitude_lower", "altitude_upper"}
    assert doc["volume"]["altitude_lower"].keys() == {"value", "reference", "units"}
    assert {doc["volume"][k]["reference"] for k in ("altitude_lower", "altitude_upper")} == {"W84"}
    assert {doc["volume"][k]["units"] for k in ("altitude_lower", "altitude_upper")} == {"M"}
    assert doc["time_start"] == {"value": "2026-12-12T23:59:59.500Z", "format": "RFC3339"}
    assert doc["time_end"] == {"value": "2026-12-13T00:00:59.500Z", "format": "RFC3339"}
    vertices = doc["volume"]["outline_polygon"]["vertices"]
    assert [p.keys() for p in vertices] == [{"lat", "lng"}] * 4
    assert vertices[0] != vertices[-1]  # F3548 polygons are implicitly closed
    sw, _, ne, _ = vertices
    assert sw["lat"] < HELSINKI.lat < ne["lat"] and sw["lng"] < HELSINKI.lon < ne["lng"]


@pytest.mark.parametrize(
    ("t", "floored", "ceiled"),
    [
        # 1797119999 s = 20799 days + 86399 s; 20799 = 56·365 + 14 leap days (1972…2024) to
        # 2026-01-01, then 334 days of January to November and 11 of December: 2026-12-12 23:59:59.
        (1797119999.1235, "2026-12-12T23:59:59.123Z", "2026-12-12T23:59:59.124Z"),
        (1797119999.5, "2026-12-12T23:59:59.500Z", "2026-12-12T23:59:59.500Z"),
        # The double nearest 1797119999.123 is 0.09 µs short of it; nearest …124 is 0.07 µs past it.
        (1797119999.123, "2026-12-12T23:59:59.122Z", "2026-12-12T23:59:59.123Z"),
        (1797119999.124, "2026-12-12T23:59:59.124Z", "2026-12-12T23:59:59.125Z"),
        (0.0, "1970-01-01T00:00:00.000Z", "1970-01-01T00:00:00.000Z"),
        (-0.0005, "1969-12-31T23:59:59.999Z", "1970-01-01T00:00:00.000Z"),
    ],
)
def test_known_timestamps(t, floored, ceiled):
    lo, hi = [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]
    assert lease_volume4d(lo, hi, FRAME, t, t + 10).time_start.value == floored
    assert lease_volume4d(lo, hi, FRAME, t - 10, t).time_end.value == ceiled


GOOD = ([0.0, 0.0, 0.0], [10.0, 10.0, 10.0], 1.8e9, 1.8e9 + 1)


@pytest.mark.parametrize(
    "change",
    [
        {0: [math.nan, 0.0, 0.0]},
        {1: [10.0, math.inf, 10.0]},
        {0: [0.0, 0.0, -math.inf]},
        {1: [10.0, 0.0, 10.0]},  # min == max on y
        {1: [10.0, 10.0, -1.0]},  # min > max on z
        {0: [0.0, 0.0]},
        {2: math.nan},
        {3: math.inf},
        {3: 1.8e9},  # end == start
        {3: 1.8e9 - 1},  # end before start
        {0: [200_000.0, 0.0, 0.0], 1: [200_010.0, 10.0, 10.0]},  # outside the local frame
    ],
)
def test_bad_input_raises(change):
    args = [change.get(i, a) for i, a in enumerate(GOOD)]
    with pytest.raises(ValueError):
        lease_volume4d(args[0], args[1], FRAME, args[2], args[3])


VALID = {
    "volume": {
        "outline_polygon": {
            "vertices": [{"lat": 60.0, "lng": 24.0}, {"lat": 60.0, "lng": 24.1}, {"lat": 60.1, "lng": 24.1}]
        },
        "altitude_lower": {"value": 30.0, "reference": "W84", "units": "M"},
        "altitude_upper": {"value": 40.0, "reference": "W84", "units": "M"},
    },
    "time_start": {"value": "2027-01-15T08:00:00.000Z", "format": "RFC3339"},
    "time_end": {"value": "2027-01-15T08:00:00.52Z", "format": "RFC3339"},
}


def _wire(**volume) -> dict:
    return {**VALID, "volume": {**VALID["volume"], **volume}}


def test_wire_models_accept_f3548():
    assert Volume4D.model_validate(VALID).time_end.value == "2027-01-15T08:00:00.52Z"


@pytest.mark.parametrize(
    "doc",
    [
        _wire(altitude_lower={"value": 50.0, "reference": "W84", "units": "M"}),  # above upper
        _wire(altitude_upper={"value": 50.0, "reference": "SFC", "units": "M"}),
        _wire(altitude_upper={"value": 50.0, "reference": "W84", "units": "FT"}),
        _wire(outline_polygon={"vertices": [{"lat": 60.0, "lng": 24.0}, {"lat": 60.1, "lng": 24.0}]}),
        _wire(
            outline_polygon={
                "vertices": [
                    {"lat": 60.0, "lng": 24.0},
                    {"lat": 60.1, "lng": 24.0},
                    {"lat": 60.1, "lng": 24.1},
                    {"lat": 60.0, "lng": 24.0},
                ]
            }
        ),
        _wire(
            outline_polygon={
                "vertices": [
                    {"lat": 91.0, "lng": 24.0},
                    {"lat": 60.1, "lng": 24.0},
                    {"lat": 60.1, "lng": 24.1},
                ]
            }
        ),
        {**_wire(), "time_start": {"value": "2027-01-15T08:00:00.000+02:00", "format": "RFC3339"}},
        {**_wire(), "time_end": {"value": "2027-01-15T07:59:59.000Z", "format": "RFC3339"}},
        {**_wire(), "time_end": {"value": "2027-13-15T08:00:00.000Z", "format": "RFC3339"}},
        {**_wire(), "time_end": {"value": "2027-01-15T08:00:01.000Z", "format": "ISO8601"}},
    ],
)
def test_wire_models_refuse_what_f3548_forbids(doc):
    with pytest.raises(ValidationError):
        Volume4D.model_validate(doc)
