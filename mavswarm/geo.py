"""WGS-84 geodetic position -> local NED metres at a shared origin.

Every vehicle's GLOBAL_POSITION_INT goes through this at telemetry rate;
``pymap3d.geodetic2ned`` (the reference the tests compare against, to well
under a millimetre) costs several microseconds of generic code per call, this
is the same transformation in plain float arithmetic with the origin's ECEF
position and rotation computed once.
"""

from __future__ import annotations

import math

__all__ = ["NedFrame"]

_A_M = 6378137.0  # WGS-84 semi-major axis
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)


def _ecef_m(lat_deg: float, lon_deg: float, h_m: float) -> tuple[float, float, float]:
    phi, lam = math.radians(lat_deg), math.radians(lon_deg)
    sphi, cphi = math.sin(phi), math.cos(phi)
    n = _A_M / math.sqrt(1.0 - _E2 * sphi * sphi)  # prime vertical radius of curvature
    r = (n + h_m) * cphi
    return r * math.cos(lam), r * math.sin(lam), (n * (1.0 - _E2) + h_m) * sphi


class NedFrame:
    """North-east-down tangent plane at ``(lat_deg, lon_deg, h_m)`` (ellipsoidal height)."""

    def __init__(self, lat_deg: float, lon_deg: float, h_m: float) -> None:
        self.origin = (float(lat_deg), float(lon_deg), float(h_m))
        self._x0, self._y0, self._z0 = _ecef_m(*self.origin)
        phi, lam = math.radians(lat_deg), math.radians(lon_deg)
        sp, cp, sl, cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
        self._north = (-sp * cl, -sp * sl, cp)
        self._east = (-sl, cl, 0.0)
        self._down = (-cp * cl, -cp * sl, -sp)

    def ned_m(self, lat_deg: float, lon_deg: float, h_m: float) -> tuple[float, float, float]:
        x, y, z = _ecef_m(lat_deg, lon_deg, h_m)
        dx, dy, dz = x - self._x0, y - self._y0, z - self._z0
        n, e, d = self._north, self._east, self._down
        return (n[0] * dx + n[1] * dy + n[2] * dz, e[0] * dx + e[1] * dy,
                d[0] * dx + d[1] * dy + d[2] * dz)
