"""WGS84 ↔ ENU: the pyproj frame against the textbook formulas, round trips, and clear errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from airspace.geodesy import EnuFrame, enu_frame, enu_to_geodetic, geodetic_to_enu
from airspace.world import GeoOrigin

A = 6378137.0  # WGS84 semi-major axis
F = 1 / 298.257223563
E2 = F * (2 - F)


def reference_ecef(lat: float, lon: float, alt: float) -> np.ndarray:
    """Geodetic → Earth-centred, Earth-fixed (the closed form), one point."""
    phi, lam = math.radians(lat), math.radians(lon)
    n = A / math.sqrt(1 - E2 * math.sin(phi) ** 2)
    return np.array(
        [
            (n + alt) * math.cos(phi) * math.cos(lam),
            (n + alt) * math.cos(phi) * math.sin(lam),
            (n * (1 - E2) + alt) * math.sin(phi),
        ]
    )


def reference_enu(point: tuple[float, float, float], origin: GeoOrigin) -> np.ndarray:
    """ENU of one point: its ECEF offset from the origin, rotated onto east, north, up."""
    phi, lam = math.radians(origin.lat), math.radians(origin.lon)
    east = [-math.sin(lam), math.cos(lam), 0.0]
    north = [-math.sin(phi) * math.cos(lam), -math.sin(phi) * math.sin(lam), math.cos(phi)]
    up = [math.cos(phi) * math.cos(lam), math.cos(phi) * math.sin(lam), math.sin(phi)]
    d = reference_ecef(*point) - reference_ecef(origin.lat, origin.lon, origin.alt)
    return np.array([np.dot(east, d), np.dot(north, d), np.dot(up, d)])


HELSINKI = GeoOrigin(60.1699, 24.9384, 30.0)


def test_origin_is_zero_and_axes_point_east_north_up():
    frame = EnuFrame(HELSINKI)
    np.testing.assert_allclose(frame.to_enu([HELSINKI.lat, HELSINKI.lon, HELSINKI.alt]), 0, atol=1e-9)
    east, north, up = frame.to_enu(
        [[60.1699, 24.9484, 30.0], [60.1799, 24.9384, 30.0], [60.1699, 24.9384, 40.0]]
    )
    # 0.01° of longitude at 60°N is about 556 m, 0.01° of latitude about 1114 m
    assert east[0] == pytest.approx(555.6, abs=0.5) and abs(east[1]) < 0.1
    assert north[1] == pytest.approx(1114.2, abs=0.5) and abs(north[0]) < 1e-6
    np.testing.assert_allclose(up, [0, 0, 10], atol=1e-6)


def test_matches_the_closed_form_reference():
    rng = np.random.default_rng(0)
    for origin in (HELSINKI, GeoOrigin(-33.86, 151.21, 5.0), GeoOrigin(0.0, -179.99, 0.0)):
        frame = EnuFrame(origin)
        points = np.column_stack(
            [
                origin.lat + rng.uniform(-0.2, 0.2, 50),
                np.clip(origin.lon + rng.uniform(-0.2, 0.2, 50), -180, 180),
                origin.alt + rng.uniform(-50, 500, 50),
            ]
        )
        expected = np.array([reference_enu(tuple(p), origin) for p in points])
        np.testing.assert_allclose(frame.to_enu(points), expected, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    lat=st.floats(-89.0, 89.0),
    lon=st.floats(-180.0, 180.0),
    alt=st.floats(-100.0, 3000.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_round_trip_within_a_millimetre(lat, lon, alt, seed):
    origin = GeoOrigin(lat, lon, alt)
    rng = np.random.default_rng(seed)
    enu = rng.uniform([-20_000, -20_000, -100], [20_000, 20_000, 2_000], size=(64, 3))
    geodetic = enu_to_geodetic(enu, origin)
    np.testing.assert_allclose(geodetic_to_enu(geodetic, origin), enu, atol=1e-3, rtol=0)
    # and from the geodetic side: the error measured in metres on the ground
    back = enu_to_geodetic(geodetic_to_enu(geodetic, origin), origin)
    north = np.radians(back[:, 0] - geodetic[:, 0]) * A
    east = (
        np.radians((back[:, 1] - geodetic[:, 1] + 180) % 360 - 180) * A * np.cos(np.radians(geodetic[:, 0]))
    )
    assert np.all(np.hypot(north, east) < 1e-3) and np.all(np.abs(back[:, 2] - geodetic[:, 2]) < 1e-3)


def test_shapes_are_kept():
    frame = enu_frame(HELSINKI)
    assert frame is enu_frame(GeoOrigin(60.1699, 24.9384, 30.0))  # cached per origin
    batch = np.zeros((2, 5, 3)) + [60.17, 24.94, 30.0]
    assert frame.to_enu(batch).shape == (2, 5, 3)
    assert frame.to_geodetic(np.zeros(3)).shape == (3,)


@pytest.mark.parametrize(
    ("origin", "match"),
    [
        (GeoOrigin(91.0, 0.0), "latitude"),
        (GeoOrigin(0.0, 181.0), "longitude"),
        (GeoOrigin(float("nan"), 0.0), "finite"),
    ],
)
def test_bad_origins_are_refused(origin, match):
    with pytest.raises(ValueError, match=match):
        EnuFrame(origin)


@pytest.mark.parametrize(
    ("call", "points", "match"),
    [
        ("to_enu", [60.0, 25.0], r"shape \(\.\.\., 3\)"),
        ("to_enu", [[60.0, 25.0, 0.0], [95.0, 25.0, 0.0]], r"latitude .* entry \(1,\) is 95"),
        ("to_enu", [[60.0, -200.0, 0.0]], "longitude"),
        ("to_enu", [[60.0, 25.0, float("inf")]], "finite"),
        ("to_enu", [[61.5, 24.94, 0.0]], "km from the origin"),
        ("to_geodetic", [[0.0, 2e5, 0.0]], "km from the origin"),
        ("to_geodetic", [[float("nan"), 0.0, 0.0]], "finite"),
        ("to_geodetic", 5.0, "shape"),
    ],
)
def test_bad_points_are_refused(call, points, match):
    with pytest.raises(ValueError, match=match):
        getattr(EnuFrame(HELSINKI), call)(points)
