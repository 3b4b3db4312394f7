"""geo.py: WGS-84 <-> ENU, checked against pymap3d and an independent ECEF formula."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmgcs.geo import MissionFrame, enu_to_geodetic, geodetic_to_enu, ned_to_enu

A = 6378137.0
F = 1 / 298.257223563
E2 = F * (2 - F)


def ecef(lat, lon, h):
    """Geodetic -> ECEF, written out (Bowring/textbook closed form)."""
    la, lo = np.radians(lat), np.radians(lon)
    n = A / np.sqrt(1 - E2 * np.sin(la) ** 2)
    return np.stack(
        [
            (n + h) * np.cos(la) * np.cos(lo),
            (n + h) * np.cos(la) * np.sin(lo),
            (n * (1 - E2) + h) * np.sin(la),
        ],
        axis=-1,
    )


def enu_independent(lat, lon, h, lat0, lon0, h0):
    d = ecef(lat, lon, h) - ecef(lat0, lon0, h0)
    la, lo = np.radians(lat0), np.radians(lon0)
    r = np.array(
        [
            [-np.sin(lo), np.cos(lo), 0.0],
            [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
            [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)],
        ]
    )
    return d @ r.T


ORIGINS = [
    (47.397742, 8.545594, 488.0),
    (-33.86, 151.21, 20.0),
    (64.1, -21.9, 0.0),
    (0.0, 0.0, 0.0),
]


def cloud(lat0, lon0, h0, n=2000, radius=10_000.0, seed=0):
    rng = np.random.default_rng(seed)
    e = rng.uniform(-radius, radius, n)
    no = rng.uniform(-radius, radius, n)
    u = rng.uniform(-50.0, 500.0, n)
    return pymap3d.enu2geodetic(e, no, u, lat0, lon0, h0)


@pytest.mark.parametrize("origin", ORIGINS)
def test_round_trip_within_a_millimetre_over_ten_km(origin):
    lat, lon, h = cloud(*origin)
    e, n, u = geodetic_to_enu(lat, lon, h, *origin)
    assert float(np.max(np.hypot(e, n))) > 9_000  # the cloud spans 10 km
    lat2, lon2, h2 = enu_to_geodetic(e, n, u, *origin)
    back = ecef(lat2, lon2, h2) - ecef(lat, lon, h)
    assert float(np.max(np.linalg.norm(back, axis=1))) < 1e-3


@pytest.mark.parametrize("origin", ORIGINS)
def test_enu_agrees_with_pymap3d_and_an_independent_formula(origin):
    lat, lon, h = cloud(*origin, seed=1)
    ours = np.stack(geodetic_to_enu(lat, lon, h, *origin), axis=-1)
    theirs = np.stack(pymap3d.geodetic2enu(lat, lon, h, *origin), axis=-1)
    indep = enu_independent(lat, lon, h, *origin)
    assert float(np.max(np.abs(ours - theirs))) < 1e-3
    assert float(np.max(np.abs(ours - indep))) < 1e-3


def test_enu_axes_point_east_north_up():
    lat0, lon0, h0 = ORIGINS[0]
    e, n, u = geodetic_to_enu([lat0, lat0 + 0.001, lat0], [lon0 + 0.001, lon0, lon0],
                              [h0, h0, h0 + 5.0], lat0, lon0, h0)  # fmt: skip
    assert e[0] == pytest.approx(75.5, abs=0.5) and abs(n[0]) < 0.01
    assert n[1] == pytest.approx(111.2, abs=0.5) and abs(e[1]) < 1e-6
    assert u[2] == pytest.approx(5.0, abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    lat0=st.floats(-80, 80),
    lon0=st.floats(-180, 180),
    x=st.floats(-10_000, 10_000),
    y=st.floats(-10_000, 10_000),
    z=st.floats(0, 500),
)
def test_mission_frame_round_trip(lat0, lon0, x, y, z):
    f = MissionFrame(lat0, lon0, 100.0)
    lat, lon, alt = f.from_local([[x, y, z]])
    xyz = f.to_local(lat, lon, alt)
    np.testing.assert_allclose(xyz[0], [x, y, z], atol=1e-3)


def test_mission_frame_z_is_altitude_above_home_and_xy_ignore_it():
    f = MissionFrame(*ORIGINS[0])
    lat = np.array([47.45, 47.45])
    lon = np.array([8.60, 8.60])
    xyz = f.to_local(lat, lon, np.array([0.0, 100.0]))
    assert xyz[:, 2].tolist() == [0.0, 100.0]
    assert np.array_equal(xyz[0, :2], xyz[1, :2])  # climbing straight up keeps x, y
    # x, y are the true-ENU east/north of the footprint at the origin's height
    e, n, u = geodetic_to_enu(lat, lon, ORIGINS[0][2], *ORIGINS[0])
    np.testing.assert_allclose(xyz[:, 0], e, atol=1e-9)
    np.testing.assert_allclose(xyz[:, 1], n, atol=1e-9)
    assert u[0] < -0.5  # 7 km away the footprint is below the origin's horizon


def test_mission_frame_is_vectorised_and_rejects_bad_origin():
    f = MissionFrame(*ORIGINS[0])
    pts = np.random.default_rng(3).uniform(-5000, 5000, (1000, 3))
    lat, lon, alt = f.from_local(pts)
    assert lat.shape == (1000,)
    np.testing.assert_allclose(f.to_local(lat, lon, alt), pts, atol=1e-3)
    enu = f.to_enu(lat, lon, alt + 488.0)
    lat2, lon2, h2 = f.from_enu(enu)
    np.testing.assert_allclose(lat2, lat, atol=1e-10)
    np.testing.assert_allclose(lon2, lon, atol=1e-10)
    np.testing.assert_allclose(h2, alt + 488.0, atol=1e-6)
    with pytest.raises(ValueError, match="origin"):
        MissionFrame(123.0, 0.0)


def test_ned_to_enu():
    v = ned_to_enu(np.array([[1.0, 2.0, 3.0], [0.0, -1.0, -0.5]]))
    assert v.tolist() == [[2.0, 1.0, -3.0], [-1.0, 0.0, 0.5]]
