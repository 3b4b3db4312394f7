"""A third-party MAVLink client, MAVSDK (PyPI ``mavsdk``), flies a SITL vehicle.

MAVSDK decides by itself how to talk to an ArduPilot copter (DO_SET_MODE to
GUIDED, NAV_TAKEOFF, DO_REPOSITION for goto, NAV_LAND; health from SYS_STATUS
and HOME_POSITION); the SITL has to answer like ArduPilot for this to work.
"""

from __future__ import annotations

import asyncio
import math

import pymap3d
import pytest
from test_sitl_cli import sitl_processes

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

pytestmark = pytest.mark.slow  # real-time flights over real sockets


@pytest.fixture
def sitl_factory():
    yield from sitl_processes()


async def first(stream, cond, timeout: float):
    """The first item of an async generator satisfying ``cond``, within ``timeout`` s."""

    async def scan():
        async for item in stream:
            if cond(item):
                return item
        raise AssertionError("stream ended")

    try:
        return await asyncio.wait_for(scan(), timeout)
    finally:
        await stream.aclose()


async def fly(port: int, sysid: int, start: dict, speedup: float) -> dict:
    wall = lambda sim_s: sim_s / speedup * 2.0 + 10.0  # noqa: E731
    out: dict = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None
        out["sysid"] = await system.get_system_id()
        tel, act, par = TelemetryAsync(system), ActionAsync(system), ParamAsync(system)

        health = await first(
            tel.subscribe_health(),
            lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable,
            wall(10),
        )
        out["health"] = health
        pos = await first(tel.subscribe_position(), lambda p: True, wall(5))
        out["start"] = (pos.latitude_deg, pos.longitude_deg, pos.relative_altitude_m)
        home = await first(tel.subscribe_home(), lambda h: True, wall(5))
        out["home"] = (home.latitude_deg, home.longitude_deg, home.absolute_altitude_m)
        origin = out["home"]
        # A parameter through MAVSDK's own parameter client.
        await par.set_param_int("LAND_ALT_LOW", 200)
        out["land_alt_low"] = await par.get_param_int("LAND_ALT_LOW")

        await act.set_takeoff_altitude(5.0)
        await act.arm()
        await first(tel.subscribe_armed(), lambda a: a, wall(5))
        await act.takeoff()
        up = await first(tel.subscribe_position(), lambda p: p.relative_altitude_m > 4.8, wall(15))
        out["mode_after_takeoff"] = await first(
            tel.subscribe_flight_mode(), lambda m: True, wall(5)
        )
        e, n, _ = pymap3d.geodetic2enu(
            up.latitude_deg, up.longitude_deg, up.absolute_altitude_m, *origin
        )
        out["takeoff_drift"] = math.hypot(e, n)

        # Go 20 m north and 10 m west at the same height (DO_REPOSITION, AMSL).
        tlat, tlon, _ = pymap3d.enu2geodetic(-10.0, 20.0, 0.0, *origin)
        await act.goto_location(tlat, tlon, up.absolute_altitude_m, 0.0)

        def arrived(p) -> bool:
            e, n, _ = pymap3d.geodetic2enu(
                p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, *origin
            )
            return math.hypot(e + 10.0, n - 20.0) < 0.4

        there = await first(tel.subscribe_position(), arrived, wall(20))
        out["there_alt"] = there.relative_altitude_m

        await act.land()
        await first(tel.subscribe_in_air(), lambda a: not a, wall(20))
        await first(tel.subscribe_armed(), lambda a: not a, wall(10))
        last = await first(tel.subscribe_position(), lambda p: True, wall(5))
        e, n, _ = pymap3d.geodetic2enu(
            last.latitude_deg, last.longitude_deg, last.absolute_altitude_m, *origin
        )
        out["landed_at"] = (e, n, last.relative_altitude_m)
    return out


@pytest.mark.parametrize("speedup", [1, 10])
@pytest.mark.timeout(150)
def test_mavsdk_connects_checks_health_arms_takes_off_goes_and_lands(sitl_factory, speedup):
    sitl = sitl_factory(3, speedup=speedup)
    v = sitl.vehicles[2]
    out = asyncio.run(fly(sitl.port(2), 2, v, speedup))
    assert out["sysid"] == 2
    h = out["health"]
    assert h.is_global_position_ok and h.is_home_position_ok and h.is_armable
    assert h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok
    lat, lon, rel = out["start"]
    assert lat == pytest.approx(v["lat"], abs=2e-7) and lon == pytest.approx(v["lon"], abs=2e-7)
    assert abs(rel) < 0.05
    assert out["home"][0] == pytest.approx(v["lat"], abs=2e-7)
    assert out["home"][2] == pytest.approx(v["alt"], abs=0.05)
    assert out["land_alt_low"] == 200
    assert out["mode_after_takeoff"] == FlightMode.OFFBOARD  # MAVSDK's name for GUIDED
    assert out["takeoff_drift"] < 0.5
    assert out["there_alt"] == pytest.approx(5.0, abs=0.4)
    e, n, alt = out["landed_at"]
    assert math.hypot(e + 10.0, n - 20.0) < 0.6
    assert abs(alt) < 0.1
