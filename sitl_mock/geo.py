"""Geodetic <-> local NED conversion used by the mock.

The mock converts positions at telemetry rate for up to hundreds of
vehicles; ``pymap3d.ned2geodetic`` costs about 85 us a call here, so this
module does the same exact transformation (WGS-84 geodetic -> ECEF ->
tangent-plane NED at the origin, and back with Bowring's closed-form
inverse) in a few microseconds of plain float arithmetic.  It agrees with
pymap3d to well below a millimetre over tens of kilometres (checked in
``tests/test_mock_fleet.py``), so a bridge that converts positions exactly sees the
positions the mock flies.
"""

from __future__ import annotations

import math

__all__ = ["LocalFrame"]

_A_M = 6378137.0
_F = 1.0 / 298.257223563
_B_M = _A_M * (1.0 - _F)
_E2 = _F * (2.0 - _F)
_EP2 = (_A_M * _A_M - _B_M * _B_M) / (_B_M * _B_M)


def _geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    lat = math.radians(lat_deg)
    lon = math.radians(lon_deg)
    sl, cl = math.sin(lat), math.cos(lat)
    n = _A_M / math.sqrt(1.0 - _E2 * sl * sl)
    return ((n + alt_m) * cl * math.cos(lon), (n + alt_m) * cl * math.sin(lon), (n * (1.0 - _E2) + alt_m) * sl)


def _ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    # Bowring (1976) closed form with one refinement: sub-millimetre near the surface.
    p = math.hypot(x, y)
    lon = math.atan2(y, x)
    theta = math.atan2(z * _A_M, p * _B_M)
    st, ct = math.sin(theta), math.cos(theta)
    lat = math.atan2(z + _EP2 * _B_M * st ** 3, p - _E2 * _A_M * ct ** 3)
    sl = math.sin(lat)
    n = _A_M / math.sqrt(1.0 - _E2 * sl * sl)
    cl = math.cos(lat)
    if abs(cl) > 1e-9:
        alt = p / cl - n
    else:
        alt = abs(z) - _B_M
    return math.degrees(lat), math.degrees(lon), alt


class LocalFrame:
    """A local NED frame anchored at a geodetic origin (WGS-84).

    Parameters
    ----------
    lat_deg, lon_deg : float
        Origin latitude and longitude in degrees.
    alt_m : float
        Origin altitude in metres (treated as ellipsoidal height; the mock
        uses one datum throughout, like pymap3d).
    """

    __slots__ = ("lat_deg", "lon_deg", "alt_m", "_x0", "_y0", "_z0", "_r")

    def __init__(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        self.lat_deg = float(lat_deg)
        self.lon_deg = float(lon_deg)
        self.alt_m = float(alt_m)
        self._x0, self._y0, self._z0 = _geodetic_to_ecef(self.lat_deg, self.lon_deg, self.alt_m)
        lat = math.radians(self.lat_deg)
        lon = math.radians(self.lon_deg)
        sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
        # rows: north, east, down unit vectors in ECEF
        self._r = (
            (-sl * co, -sl * so, cl),
            (-so, co, 0.0),
            (-cl * co, -cl * so, -sl),
        )

    def to_geodetic(self, n_m: float, e_m: float, d_m: float) -> tuple[float, float, float]:
        """Convert local NED metres to ``(lat_deg, lon_deg, alt_m)``."""
        (a, b, c), (d, e, f), (g, h, i) = self._r
        x = self._x0 + a * n_m + d * e_m + g * d_m
        y = self._y0 + b * n_m + e * e_m + h * d_m
        z = self._z0 + c * n_m + f * e_m + i * d_m
        return _ecef_to_geodetic(x, y, z)

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """Convert ``(lat_deg, lon_deg, alt_m)`` to local NED metres."""
        x, y, z = _geodetic_to_ecef(lat_deg, lon_deg, alt_m)
        dx, dy, dz = x - self._x0, y - self._y0, z - self._z0
        (a, b, c), (d, e, f), (g, h, i) = self._r
        return (a * dx + b * dy + c * dz, d * dx + e * dy + f * dz, g * dx + h * dy + i * dz)

    def offset(self, n_m: float, e_m: float, d_m: float = 0.0) -> "LocalFrame":
        """Return a new frame whose origin is this frame's point ``(n, e, d)``."""
        return LocalFrame(*self.to_geodetic(n_m, e_m, d_m))
