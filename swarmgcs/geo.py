"""WGS-84 <-> local ENU about a mission origin, vectorised over arrays (pyproj).

Two frames live here.

True ENU (``geodetic_to_enu`` / ``enu_to_geodetic``): the topocentric frame at the origin,
x east, y north, z up along the origin's ellipsoid normal, in metres; the inputs are
latitude, longitude (degrees) and ellipsoidal height (metres). It is PROJ's
``+proj=cart`` then ``+proj=topocentric`` pipeline.

The mission frame (``MissionFrame.to_local`` / ``from_local``): the frame the formation
law works in. x and y are the true-ENU east and north of the vehicle's footprint at the
origin's height, and z is the altitude relative to home (GLOBAL_POSITION_INT.relative_alt),
so a vehicle climbing straight up keeps its x, y, and z is what the autopilot flies
(MAV_FRAME_GLOBAL_RELATIVE_ALT). Over 10 km true-ENU z drops 7.8 m below the horizon
for a vehicle at constant altitude; the mission frame does not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import Transformer

__all__ = [
    "MissionFrame",
    "enu_to_geodetic",
    "enu_to_ned",
    "geodetic_to_enu",
    "ned_to_enu",
    "topocentric_transformer",
]

_INVERSE_TOL_M = 1e-7
_INVERSE_MAX_ITER = 6


@lru_cache(maxsize=64)
def topocentric_transformer(lat0: float, lon0: float, h0: float) -> Transformer:
    """The pyproj pipeline geodetic (lon, lat, h) -> ENU about (lat0, lon0, h0)."""
    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat0!r} +lon_0={lon0!r} +h_0={h0!r}"
    )


def _f64(a: ArrayLike) -> NDArray[np.float64]:
    return np.asarray(a, dtype=np.float64)


def geodetic_to_enu(
    lat: ArrayLike, lon: ArrayLike, h: ArrayLike, lat0: float, lon0: float, h0: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Latitude, longitude (deg), ellipsoidal height (m) -> true ENU east, north, up (m)."""
    lat_, lon_, h_ = np.broadcast_arrays(_f64(lat), _f64(lon), _f64(h))
    t = topocentric_transformer(float(lat0), float(lon0), float(h0))
    e, n, u = t.transform(lon_, lat_, h_)
    return _f64(e), _f64(n), _f64(u)


def enu_to_geodetic(
    e: ArrayLike, n: ArrayLike, u: ArrayLike, lat0: float, lon0: float, h0: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """True ENU east, north, up (m) -> latitude, longitude (deg), ellipsoidal height (m)."""
    e_, n_, u_ = np.broadcast_arrays(_f64(e), _f64(n), _f64(u))
    t = topocentric_transformer(float(lat0), float(lon0), float(h0))
    lon, lat, h = t.transform(e_, n_, u_, direction="INVERSE")
    return _f64(lat), _f64(lon), _f64(h)


def ned_to_enu(v_ned: ArrayLike) -> NDArray[np.float64]:
    """(..., 3) north, east, down -> (..., 3) east, north, up (same unit)."""
    v = _f64(v_ned)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def enu_to_ned(v_enu: ArrayLike) -> NDArray[np.float64]:
    """(..., 3) east, north, up -> (..., 3) north, east, down: the same swap, its own inverse."""
    return ned_to_enu(v_enu)


@dataclass(frozen=True)
class MissionFrame:
    """The mission's local frame: x east, y north (m, about the origin), z up (m, above home).

    ``alt`` is the origin's ellipsoidal height; it only sets the height at which x, y are
    measured (a metre of error in it moves x, y by less than 1e-6 m per km).
    """

    lat: float
    """Origin latitude, degrees (WGS-84)."""
    lon: float
    """Origin longitude, degrees (WGS-84)."""
    alt: float = 0.0
    """Origin ellipsoidal height, metres."""
    _t: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat <= 90.0 and -180.0 <= self.lon <= 360.0):
            raise ValueError(f"mission origin ({self.lat}, {self.lon}) is not a latitude/longitude")
        object.__setattr__(self, "_t", topocentric_transformer(self.lat, self.lon, self.alt))

    def to_local(self, lat: ArrayLike, lon: ArrayLike, alt_rel: ArrayLike) -> NDArray[np.float64]:
        """Latitude, longitude (deg) and altitude above home (m) -> (N, 3) mission x, y, z (m)."""
        lat_, lon_, z = np.broadcast_arrays(_f64(lat), _f64(lon), _f64(alt_rel))
        e, n, _ = self._t.transform(lon_, lat_, np.full_like(lat_, self.alt))
        return np.stack([_f64(e), _f64(n), z.copy()], axis=-1)

    def from_local(
        self, xyz: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(N, 3) mission x, y, z (m) -> latitude, longitude (deg), altitude above home (m).

        Finds the point with true-ENU east/north = x, y at the origin's height by Newton
        steps along the origin's vertical (each step gains about six digits).
        """
        p = _f64(xyz)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        u = -(x * x + y * y) / (2.0 * 6_371_000.0)  # the horizon's drop, first guess
        for _ in range(_INVERSE_MAX_ITER):
            lon, lat, h = self._t.transform(x, y, u, direction="INVERSE")
            dh = _f64(h) - self.alt
            if dh.size == 0 or float(np.max(np.abs(dh))) < _INVERSE_TOL_M:
                break
            u = u - dh
        return _f64(lat), _f64(lon), z.copy()

    def to_enu(self, lat: ArrayLike, lon: ArrayLike, h: ArrayLike) -> NDArray[np.float64]:
        """Latitude, longitude (deg), ellipsoidal height (m) -> (N, 3) true ENU (m)."""
        e, n, u = geodetic_to_enu(lat, lon, h, self.lat, self.lon, self.alt)
        return np.stack([e, n, u], axis=-1)

    def from_enu(
        self, enu: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(N, 3) true ENU (m) -> latitude, longitude (deg), ellipsoidal height (m)."""
        p = _f64(enu)
        return enu_to_geodetic(p[..., 0], p[..., 1], p[..., 2], self.lat, self.lon, self.alt)
