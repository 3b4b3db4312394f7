"""WGS-84 geodetic coordinates <-> a local East-North-Up tangent plane, vectorised.

The simulator's world is a flat ENU frame in metres about one origin (the
``--home`` point); MAVLink speaks latitude, longitude and altitude above mean sea
level. :class:`LocalTangentPlane` converts between the two through Earth-centred
Earth-fixed (ECEF) coordinates with the exact WGS-84 ellipsoid, so a vehicle
1 km from the origin is placed where a real GPS would put it, to well under a
millimetre. Altitudes are treated as heights above the ellipsoid: the SITL has
no geoid model, so "AMSL" and ellipsoidal height are the same number here.

Closed-form numpy on arrays of any length (no Python loop, no pyproj call in the
hot path); tests check it against pyproj. This module must not import swarmgcs.
"""

from __future__ import annotations

import numpy as np

WGS84_A_M = 6378137.0
"""m: semi-major axis."""
WGS84_F = 1.0 / 298.257223563
"""Flattening."""
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
"""First eccentricity squared."""


def geodetic_to_ecef(lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray) -> np.ndarray:
    """(N,) latitude, longitude (deg) and height (m) -> (N, 3) ECEF (m)."""
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    h = np.asarray(alt_m, dtype=float)
    s, c = np.sin(lat), np.cos(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)
    return np.stack(
        [(n + h) * c * np.cos(lon), (n + h) * c * np.sin(lon), (n * (1.0 - WGS84_E2) + h) * s],
        axis=-1,
    )


def ecef_to_geodetic(ecef: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) ECEF (m) -> (N,) latitude (deg), longitude (deg), height (m).

    Fixed-point iteration on the latitude from Bowring's start; three rounds are
    exact to micrometres for heights from the sea floor to low orbit.
    """
    x, y, z = ecef[..., 0], ecef[..., 1], ecef[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(3):
        s = np.sin(lat)
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)
        lat = np.arctan2(z + WGS84_E2 * n * s, p)
    s, c = np.sin(lat), np.cos(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)
    # Height without dividing by cos(lat), so the poles are fine.
    h = p * c + z * s - WGS84_A_M * np.sqrt(1.0 - WGS84_E2 * s * s)
    return np.degrees(lat), np.degrees(lon), h


class LocalTangentPlane:
    """An ENU frame (x east, y north, z up; m) tangent to WGS-84 at one origin."""

    def __init__(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
            raise ValueError(f"origin {lat_deg}, {lon_deg} is not a latitude/longitude")
        self.lat_deg = float(lat_deg)
        self.lon_deg = float(lon_deg)
        self.alt_m = float(alt_m)
        """m: the origin's height (the ground of the simulated world is at z = 0)."""
        self._origin_ecef = geodetic_to_ecef(
            np.array([lat_deg]), np.array([lon_deg]), np.array([alt_m])
        )[0]
        la, lo = np.radians(lat_deg), np.radians(lon_deg)
        sla, cla, slo, clo = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
        self._ecef_to_enu = np.array(
            [
                [-slo, clo, 0.0],
                [-sla * clo, -sla * slo, cla],
                [cla * clo, cla * slo, sla],
            ]
        )
        """(3, 3): rotates an ECEF difference vector into ENU."""

    def geodetic_to_enu(
        self, lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray
    ) -> np.ndarray:
        """(N,) latitude, longitude (deg), height (m) -> (N, 3) ENU (m) about the origin."""
        d = geodetic_to_ecef(lat_deg, lon_deg, alt_m) - self._origin_ecef
        return d @ self._ecef_to_enu.T

    def enu_to_geodetic(self, enu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) ENU (m) -> (N,) latitude (deg), longitude (deg), height (m)."""
        ecef = np.asarray(enu, dtype=float) @ self._ecef_to_enu + self._origin_ecef
        return ecef_to_geodetic(ecef)
