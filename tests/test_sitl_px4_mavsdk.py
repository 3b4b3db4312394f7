"""MAVSDK (the PX4-native client, PyPI ``mavsdk``) flies a PX4-personality SITL vehicle.

MAVSDK talks to a PX4 autopilot its own way (MIS_TAKEOFF_ALT by PARAM_SET, NAV_TAKEOFF
without an altitude, DO_SET_MODE with PX4's main/sub modes, the Offboard plugin's
SET_POSITION_TARGET_LOCAL_NED stream at 20 Hz, Hold on stop, NAV_LAND); the SITL has to
answer like PX4 for this to work.
"""

from __future__ import annotations

import asyncio
import math

import pytest
from test_sitl_cli import sitl_processes

mavsdk = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    OffboardAsync,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

pytestmark = pytest.mark.slow  # a real-time flight over real sockets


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


async def fly(port: int) -> dict:
    out: dict = {"corners": []}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        await first(
            tel.subscribe_health(),
            lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable,
            20,
        )
        out["mode_at_start"] = await first(tel.subscribe_flight_mode(), lambda m: True, 5)
        await act.set_takeoff_altitude(5.0)  # PX4: PARAM_SET MIS_TAKEOFF_ALT
        await act.arm()
        await first(tel.subscribe_armed(), lambda a: a, 5)
        await act.takeoff()
        out["mode_taking_off"] = await first(
            tel.subscribe_flight_mode(), lambda m: m == FlightMode.TAKEOFF, 5
        )
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 30)
        pv = await first(tel.subscribe_position_velocity_ned(), lambda p: True, 5)
        out["after_takeoff_down"] = pv.position.down_m
        n0, e0 = pv.position.north_m, pv.position.east_m

        # Offboard: an initial setpoint, start, a square of four corners.
        await off.set_position_ned(PositionNedYaw(n0, e0, -5.0, 0.0))
        await off.start()
        out["mode_offboard"] = await first(
            tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5
        )
        side = 8.0
        for dn, de in ((side, 0.0), (side, side), (0.0, side), (0.0, 0.0)):
            target = (n0 + dn, e0 + de, -6.0)
            await off.set_position_ned(PositionNedYaw(*target, 0.0))

            def near(p, target=target) -> bool:
                d = p.position
                return (
                    math.dist((d.north_m, d.east_m, d.down_m), target) < 1.0
                    and math.hypot(p.velocity.north_m_s, p.velocity.east_m_s) < 0.5
                )

            reached = await first(tel.subscribe_position_velocity_ned(), near, 30)
            d = reached.position
            out["corners"].append((target, (d.north_m, d.east_m, d.down_m)))

        # A velocity setpoint: 1 m/s east for 3 s.
        await off.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 0.0))
        fast = await first(
            tel.subscribe_position_velocity_ned(), lambda p: p.velocity.east_m_s > 0.8, 10
        )
        out["velocity_east"] = fast.velocity.east_m_s
        await asyncio.sleep(3.0)
        await off.stop()  # MAVSDK: Hold
        out["mode_after_stop"] = await first(
            tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5
        )
        await act.land()
        await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND, 5)
        await first(tel.subscribe_in_air(), lambda a: not a, 40)
        await first(tel.subscribe_armed(), lambda a: not a, 15)  # COM_DISARM_LAND
        last = await first(tel.subscribe_position(), lambda p: True, 5)
        out["landed_rel_alt"] = last.relative_altitude_m
    return out


@pytest.mark.timeout(240)
def test_mavsdk_offboard_flies_a_square_then_lands(sitl_factory):
    sitl = sitl_factory(2, "--autopilot", "px4")
    out = asyncio.run(fly(sitl.port(2)))
    assert out["mode_at_start"] == FlightMode.HOLD
    assert out["mode_taking_off"] == FlightMode.TAKEOFF
    assert out["after_takeoff_down"] == pytest.approx(-5.0, abs=0.5)
    assert out["mode_offboard"] == FlightMode.OFFBOARD
    assert len(out["corners"]) == 4
    for target, got in out["corners"]:
        assert math.dist(target, got) < 1.0
    assert out["velocity_east"] == pytest.approx(1.0, abs=0.2)
    assert out["mode_after_stop"] == FlightMode.HOLD
    assert abs(out["landed_rel_alt"]) < 0.2
