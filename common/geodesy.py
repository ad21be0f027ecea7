"""WGS-84 geodesy: LLA ↔ ECEF ↔ local ENU (thesis eq. 70–73; constants in docs/midg2.md).

Angles in degrees at the interface, metres everywhere. Used by the gps service (fix → ENU), the
simulator (pose → the fix the MIDG II would report) and missions given as lat/lon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

A = 6378137.0                      # WGS-84 semi-major axis [m]
F = 1.0 / 298.257223563            # flattening
B = A * (1.0 - F)                  # semi-minor axis, 6356752.314245 m
E2 = F * (2.0 - F)                 # first eccentricity squared
EP2 = (A * A - B * B) / (B * B)    # second eccentricity squared


def prime_vertical_radius(lat_rad: float) -> float:
    """Prime-vertical radius N(φ) = a / sqrt(1 − e² sin²φ), the N of eq. 70–72."""
    s = math.sin(lat_rad)
    return A / math.sqrt(1.0 - E2 * s * s)


def lla_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """Geodetic → ECEF (eq. 70–72)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = prime_vertical_radius(lat)
    cl, sl = math.cos(lat), math.sin(lat)
    x = (n + alt_m) * cl * math.cos(lon)
    y = (n + alt_m) * cl * math.sin(lon)
    z = (n * (1.0 - E2) + alt_m) * sl
    return x, y, z


def ecef_to_lla(x: float, y: float, z: float) -> tuple[float, float, float]:
    """ECEF → geodetic (Bowring's closed form, refined by two Newton steps on latitude)."""
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    if p < 1e-9:  # on the polar axis
        lat = math.copysign(math.pi / 2, z)
        return math.degrees(lat), math.degrees(lon), abs(z) - B
    theta = math.atan2(z * A, p * B)
    lat = math.atan2(z + EP2 * B * math.sin(theta) ** 3, p - E2 * A * math.cos(theta) ** 3)
    for _ in range(2):
        n = prime_vertical_radius(lat)
        alt = p / math.cos(lat) - n
        lat = math.atan2(z, p * (1.0 - E2 * n / (n + alt)))
    n = prime_vertical_radius(lat)
    alt = p / math.cos(lat) - n
    return math.degrees(lat), math.degrees(lon), alt


def _rotation(lat_deg: float, lon_deg: float) -> tuple[float, float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    return math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)


@dataclass(frozen=True)
class EnuFrame:
    """A local East-North-Up frame about an origin (eq. 73)."""

    lat0_deg: float
    lon0_deg: float
    alt0_m: float

    @property
    def origin_ecef(self) -> tuple[float, float, float]:
        return lla_to_ecef(self.lat0_deg, self.lon0_deg, self.alt0_m)

    def ecef_to_enu(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """ECEF → local (e, n, u) about the origin: the rotation of eq. 73 applied to (x − x0, y − y0, z − z0)."""
        x0, y0, z0 = self.origin_ecef
        dx, dy, dz = x - x0, y - y0, z - z0
        sp, cp, sl, cl = _rotation(self.lat0_deg, self.lon0_deg)
        e = -sl * dx + cl * dy
        n = -sp * cl * dx - sp * sl * dy + cp * dz
        u = cp * cl * dx + cp * sl * dy + sp * dz
        return e, n, u

    def enu_to_ecef(self, e: float, n: float, u: float) -> tuple[float, float, float]:
        x0, y0, z0 = self.origin_ecef
        sp, cp, sl, cl = _rotation(self.lat0_deg, self.lon0_deg)
        dx = -sl * e - sp * cl * n + cp * cl * u
        dy = cl * e - sp * sl * n + cp * sl * u
        dz = cp * n + sp * u
        return x0 + dx, y0 + dy, z0 + dz

    def lla_to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        return self.ecef_to_enu(*lla_to_ecef(lat_deg, lon_deg, alt_m))

    def enu_to_lla(self, e: float, n: float, u: float) -> tuple[float, float, float]:
        return ecef_to_lla(*self.enu_to_ecef(e, n, u))


# How far from its origin a local ENU frame is used here (missions, simulated poses, GPS errors):
# 10 km, where the tangent plane departs from the ellipsoid by ≈ 8 m (d²/2R) — beyond a ground
# robot's mission area (the thesis's test site is a ≈ 40 m parking loop).
ENU_EXTENT_M = 10_000.0

# Default origin: the AUS parking area of the field tests (docs/models.md, "Test site").
DEFAULT_ORIGIN = EnuFrame(25.31, 55.49, 0.0)
