"""WGS84 ↔ the local ENU frame (x east, y north, z up; metres) of a world's geodetic origin.

The frame is the plane tangent to the WGS84 ellipsoid at the origin (PROJ's ``topocentric``
conversion through Earth-centred coordinates), so a round trip is exact to far below a millimetre.

>>> frame = EnuFrame(GeoOrigin(60.1699, 24.9384, 30.0))
>>> enu = frame.to_enu([[60.1700, 24.9400, 35.0]])     # (N, 3) lat°, lon°, alt m → (N, 3) x, y, z m
>>> frame.to_geodetic(enu)                              # (N, 3) back to lat, lon, alt
"""

from __future__ import annotations

import math
from functools import cached_property, lru_cache

import numpy as np
from numpy.typing import ArrayLike

from .world import GeoOrigin

#: Points further than this from the origin are refused: the frame is meant for one city, and the
#: tangent plane's height error (≈ d²/2R, 8 m at 10 km) makes "up" meaningless far away.
MAX_DISTANCE = 100_000.0


def _check_origin(origin: GeoOrigin) -> None:
    lat, lon, alt = origin.lat, origin.lon, origin.alt
    if not all(math.isfinite(v) for v in (lat, lon, alt)):
        raise ValueError(f"origin must be finite, got lat={lat}, lon={lon}, alt={alt}")
    if not -90.0 <= lat <= 90.0:
        raise ValueError(f"origin latitude must lie in [-90, 90] degrees, got {lat}")
    if not -180.0 <= lon <= 180.0:
        raise ValueError(f"origin longitude must lie in [-180, 180] degrees, got {lon}")


def _as_points(points: ArrayLike, what: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 0 or p.shape[-1] != 3:
        raise ValueError(f"{what} must have shape (..., 3), got {p.shape}")
    bad = ~np.all(np.isfinite(p), axis=-1)
    if np.any(bad):
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{what} must be finite; entry {first} is {p[first].tolist()}")
    return p


class EnuFrame:
    """Conversions between WGS84 (lat°, lon°, metres above the ellipsoid) and the ENU frame of
    ``origin``. All methods take and return ``(..., 3)`` arrays."""

    def __init__(self, origin: GeoOrigin):
        _check_origin(origin)
        self.origin = origin

    @cached_property
    def _transformer(self):
        """The PROJ pipeline, built on first use (pyproj's import is ~0.1 s of a server's start)."""
        from pyproj import Transformer

        o = self.origin
        return Transformer.from_pipeline(
            "+proj=pipeline"
            " +step +proj=axisswap +order=2,1"
            " +step +proj=unitconvert +xy_in=deg +xy_out=rad"
            " +step +proj=cart +ellps=WGS84"
            f" +step +proj=topocentric +ellps=WGS84 +lat_0={o.lat!r} +lon_0={o.lon!r}"
            f" +h_0={o.alt!r}"
        )

    def to_enu(self, geodetic: ArrayLike) -> np.ndarray:
        """(..., 3) ``[lat, lon, alt]`` → (..., 3) ``[x, y, z]`` metres."""
        p = _as_points(geodetic, "geodetic points [lat, lon, alt]")
        lat, lon = p[..., 0], p[..., 1]
        for name, values, limit in (("latitude", lat, 90.0), ("longitude", lon, 180.0)):
            outside = np.abs(values) > limit
            if np.any(outside):
                first = tuple(int(i) for i in np.argwhere(outside)[0])
                raise ValueError(
                    f"{name} must lie in [-{limit:g}, {limit:g}] degrees; entry {first} is {values[first]}"
                )
        x, y, z = self._transformer.transform(lat, lon, p[..., 2])
        enu = np.stack(np.broadcast_arrays(x, y, z), axis=-1)
        self._check_distance(enu)
        return enu

    def to_geodetic(self, enu: ArrayLike) -> np.ndarray:
        """(..., 3) ``[x, y, z]`` metres → (..., 3) ``[lat, lon, alt]``."""
        p = _as_points(enu, "ENU points [x, y, z]")
        self._check_distance(p)
        lat, lon, alt = self._transformer.transform(p[..., 0], p[..., 1], p[..., 2], direction="INVERSE")
        return np.stack(np.broadcast_arrays(lat, lon, alt), axis=-1)

    def _check_distance(self, enu: np.ndarray) -> None:
        far = np.linalg.norm(enu, axis=-1) > MAX_DISTANCE
        if np.any(far):
            first = tuple(int(i) for i in np.argwhere(far)[0])
            raise ValueError(
                f"entry {first} lies {np.linalg.norm(enu[first]) / 1000:.0f} km from the origin "
                f"({self.origin.lat}, {self.origin.lon}); a local frame covers at most "
                f"{MAX_DISTANCE / 1000:.0f} km"
            )


@lru_cache(maxsize=64)
def enu_frame(origin: GeoOrigin) -> EnuFrame:
    """The (cached) frame of ``origin``: building a PROJ pipeline costs about a millisecond."""
    return EnuFrame(origin)


def geodetic_to_enu(geodetic: ArrayLike, origin: GeoOrigin) -> np.ndarray:
    """(..., 3) ``[lat, lon, alt]`` → (..., 3) ENU metres of ``origin``'s frame."""
    return enu_frame(origin).to_enu(geodetic)


def enu_to_geodetic(enu: ArrayLike, origin: GeoOrigin) -> np.ndarray:
    """(..., 3) ENU metres of ``origin``'s frame → (..., 3) ``[lat, lon, alt]``."""
    return enu_frame(origin).to_geodetic(enu)
