"""The telemetry encoders on their own: a VehicleStates, a World and encoders, no Fleet.

Each test sets a known state, has :class:`~sitl.telemetry.Telemetry` send a message
and decodes the bytes, so the numbers on the wire (units, NED frames, scaling) are
checked against values worked out by hand.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_imports import graph

from sitl import battery, paramtable
from sitl.geodesy import LocalTangentPlane
from sitl.modes import LandedState, Mode
from sitl.params import load_airframe
from sitl.state import VehicleStates
from sitl.telemetry import Telemetry
from sitl.world import World

M = mavlink
HOME = (-35.363262, 149.165237, 584.0)
WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3


class Outbox:
    """A pymavlink ``file`` that keeps every frame written to it."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, frame: bytes) -> None:
        self.frames.append(frame)


class Bench:
    """Three vehicles: 30 m above the origin heading north, 1 km north at 10 m heading
    east and moving, 500 m east on the ground heading north."""

    def __init__(self) -> None:
        positions = np.array([[0.0, 0.0, 30.0], [0.0, 1000.0, 10.0], [500.0, 0.0, 0.0]])
        yaw_enu = np.array([math.pi / 2, 0.0, math.pi / 2])
        self.world = World(load_airframe("f450"), positions, yaw_enu)
        self.world.velocity_enu[1] = (1.0, 2.0, -0.5)  # east, north, up
        self.world.time_s = 12.345
        sysids = [1, 2, 3]
        self.states = VehicleStates.boot(
            self.world.position_enu,
            self.world.on_ground,
            paramtable.defaults(self.world.frame, sysids),
            current_a=battery.AVIONICS_CURRENT_A,
        )
        self.outboxes = [Outbox() for _ in sysids]
        mav = [
            M.MAVLink(box, srcSystem=s, srcComponent=1)
            for box, s in zip(self.outboxes, sysids, strict=True)
        ]
        self.telemetry = Telemetry(
            self.states, self.world, LocalTangentPlane(*HOME), mav, tick_s=0.01
        )
        self.parser = M.MAVLink(None)

    def message(self, i: int, msg_id: int):
        """Vehicle i's ``msg_id``, sent now and decoded."""
        box = self.outboxes[i]
        box.frames.clear()
        assert self.telemetry.send_now(i, msg_id)
        msgs = [m for f in box.frames for m in self.parser.parse_buffer(f) or []]
        assert len(msgs) == 1 and msgs[0].get_msgId() == msg_id
        assert msgs[0].get_srcSystem() == i + 1
        return msgs[0]


def test_global_position_int_from_a_state_alone():
    bench = Bench()
    bench.states.home_enu[:, 2] = 0.0  # homes on the ground below the boot positions
    lat0, lon0, alt0 = HOME
    phi = math.radians(lat0)
    w = 1.0 - WGS84_E2 * math.sin(phi) ** 2
    north_m_per_deg = math.radians(WGS84_A_M * (1.0 - WGS84_E2) / w**1.5)
    east_m_per_deg = math.radians(WGS84_A_M / math.sqrt(w) * math.cos(phi))

    above = bench.message(0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    assert above.time_boot_ms == 12345
    assert above.lat == pytest.approx(lat0 * 1e7, abs=1)
    assert above.lon == pytest.approx(lon0 * 1e7, abs=1)
    assert above.alt == pytest.approx((alt0 + 30.0) * 1e3, abs=1)  # mm AMSL
    assert above.relative_alt == 30000  # mm above home
    assert (above.vx, above.vy, above.vz) == (0, 0, 0)
    assert above.hdg == 0  # north

    north = bench.message(1, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    # 1 km north on the tangent plane: within 0.3 m of the meridian arc (30 in 1e-7 deg)
    assert north.lat == pytest.approx((lat0 + 1000.0 / north_m_per_deg) * 1e7, abs=30)
    assert north.lon == pytest.approx(lon0 * 1e7, abs=1)
    assert north.relative_alt == 10000
    assert (north.vx, north.vy, north.vz) == (200, 100, 50)  # cm/s north, east, down
    assert north.hdg == 9000  # east, in cdeg

    east = bench.message(2, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    assert east.lat == pytest.approx(lat0 * 1e7, abs=30)
    assert east.lon == pytest.approx((lon0 + 500.0 / east_m_per_deg) * 1e7, abs=30)
    assert east.relative_alt == 0


def test_sys_status_reports_the_battery_and_the_pre_arm_checks_of_the_state():
    bench = Bench()
    fresh = bench.message(0, M.MAVLINK_MSG_ID_SYS_STATUS)
    # full 3S pack, 0.3 A of avionics through 0.02 ohm: 12.6 V - 6 mV
    assert (fresh.voltage_battery, fresh.current_battery, fresh.battery_remaining) == (
        12594,
        30,
        100,
    )
    assert fresh.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK

    s = bench.states
    s.battery_used_mah[1] = 2500.0  # half of BATT_CAPACITY 5000 mAh
    s.battery_current_a[1] = 10.0
    s.failsafe_gcs[1] = True
    half = bench.message(1, M.MAVLINK_MSG_ID_SYS_STATUS)
    # 10.5 V + half of 2.1 V, less 10 A * 0.02 ohm
    assert (half.voltage_battery, half.current_battery, half.battery_remaining) == (
        11350,
        1000,
        50,
    )
    assert not half.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    assert half.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS

    s.params["SIM_GPS_DISABLE"][2] = 1.0
    no_fix = bench.message(2, M.MAVLINK_MSG_ID_GPS_RAW_INT)
    assert no_fix.fix_type == M.GPS_FIX_TYPE_NO_FIX
    assert (no_fix.lat, no_fix.lon, no_fix.satellites_visible) == (0, 0, 0)
    health = bench.message(2, M.MAVLINK_MSG_ID_SYS_STATUS).onboard_control_sensors_health
    assert not health & M.MAV_SYS_STATUS_SENSOR_GPS


def test_heartbeat_and_extended_sys_state_follow_the_state_arrays():
    bench = Bench()
    s = bench.states
    s.mode[0] = Mode.GUIDED
    s.armed[0] = True
    s.landed_state[0] = LandedState.IN_AIR
    flying = bench.message(0, M.MAVLINK_MSG_ID_HEARTBEAT)
    assert flying.custom_mode == Mode.GUIDED
    assert flying.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert flying.base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED
    assert flying.system_status == M.MAV_STATE_ACTIVE
    landed = bench.message(2, M.MAVLINK_MSG_ID_HEARTBEAT)
    assert not landed.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert landed.system_status == M.MAV_STATE_STANDBY
    ext = bench.message(0, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
    assert ext.landed_state == M.MAV_LANDED_STATE_IN_AIR


def test_neither_the_state_nor_the_telemetry_imports_the_vehicle_layer():
    g = graph()
    assert "sitl.vehicle" not in g["sitl.telemetry"] and "sitl.vehicle" not in g["sitl.state"]
    assert "sitl.telemetry" not in g["sitl.state"]


def test_a_vehicles_streams_share_ticks_so_its_messages_share_datagrams():
    # GLOBAL_POSITION_INT asked at 10 Hz at an odd moment, the rest at their defaults
    # (1, 2, 4 and 0.2 Hz): the vehicle sends on at most 12 ticks a second (10 on the
    # 100 ms grid, 2 more for the 4 Hz streams), not one tick per message (25 a second)
    bench = Bench()
    tel = bench.telemetry
    assert tel.set_interval(0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000) == 0
    t0 = bench.world.time_s
    busy = np.zeros(3, dtype=int)
    for box in bench.outboxes:
        box.frames.clear()
    counts = np.zeros(3, dtype=int)
    for step in range(1000):  # 10 s
        now = t0 + 0.01 * (step + 1)
        bench.world.time_s = now
        before = [len(b.frames) for b in bench.outboxes]
        tel.tick(now)
        for i, b in enumerate(bench.outboxes):
            busy[i] += len(b.frames) > before[i]
            counts[i] += len(b.frames) - before[i]
    gpi = [m for f in bench.outboxes[0].frames for m in bench.parser.parse_buffer(f) or []]
    gpi = [m for m in gpi if m.get_msgId() == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
    assert len(gpi) == pytest.approx(100, abs=1)  # 10 Hz kept
    assert busy[0] <= 12 * 10 + 1, busy
    assert busy[1] <= 4 * 10 + 1 and counts[1] >= 2.5 * busy[1]  # defaults: 4 ticks/s
    # one grid for every vehicle: a message type falls due for all at once (batched)
    assert set(tel.phase.tolist()) == {0.0}
