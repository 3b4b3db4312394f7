"""A pymavlink ground station flies SITL vehicles over real UDP on loopback.

Every position assertion is on GLOBAL_POSITION_INT as the client receives it,
converted with pymap3d (not the simulator's own geodesy). Deadlines are in
simulated time (time_boot_ms), so the same flights run at ``--speedup 10``.
"""

from __future__ import annotations

import math
import random
import signal
import socket
import time

import pymap3d
import pytest
from test_sitl_cli import Gcs, M, enu_of, sitl_processes

pytestmark = pytest.mark.slow  # real-time flights over real sockets


@pytest.fixture
def sitl_factory():
    yield from sitl_processes()


GUIDED, LOITER, RTL, LAND, STABILIZE = 4, 5, 6, 9, 0
FLOOD_PAUSE_S = 0.03
"""s of rest after every 200 junk datagrams: a slow (2-CPU) machine running the SITL at
x10 otherwise overflows the socket buffer and drops a third of them."""
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED


def armed(hb) -> bool:
    return bool(hb.base_mode & ARMED)


def take_off(gcs: Gcs, alt: float, speedup: float) -> None:
    assert gcs.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    gcs.wait("HEARTBEAT", lambda h: h.custom_mode == GUIDED)
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    gcs.wait("HEARTBEAT", armed)
    assert gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == M.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize("speedup", [1, 10])
@pytest.mark.timeout(150)
def test_guided_flight_of_vehicle_3_of_5(sitl_factory, speedup):
    sitl = sitl_factory(5, speedup=speedup)
    gcs = Gcs(f"udpout:127.0.0.1:{sitl.port(3)}", target=3, speedup=speedup)
    try:
        gcs.beat(force=True)
        hb = gcs.wait("HEARTBEAT")
        assert hb.get_srcSystem() == 3 and hb.get_srcComponent() == 1
        assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.custom_mode == STABILIZE and not armed(hb)
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert gcs.set_rate(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10) == M.MAV_RESULT_ACCEPTED

        # On the ground where the start-up line said, at the --home altitude.
        start = gcs.wait("GLOBAL_POSITION_INT")
        v = sitl.vehicles[3]
        assert start.lat * 1e-7 == pytest.approx(v["lat"], abs=2e-7)
        assert start.lon * 1e-7 == pytest.approx(v["lon"], abs=2e-7)
        assert abs(start.relative_alt) < 50 and start.alt == pytest.approx(v["alt"] * 1e3, abs=50)
        home = (start.lat * 1e-7, start.lon * 1e-7, start.alt * 1e-3)
        # Descend at LAND_SPEED below 2 m instead of 10 m: a shorter test, same logic.
        assert gcs.set_param("LAND_ALT_LOW", 200, M.MAV_PARAM_TYPE_INT16) == 200

        take_off(gcs, 10.0, speedup)
        t_takeoff = gcs.sim_time_s
        climb = []
        up = gcs.wait(
            "GLOBAL_POSITION_INT",
            lambda g: climb.append(g) or g.relative_alt > 9800,
            sim_timeout=15,
        )
        e, n, _ = enu_of(up, home)
        assert math.hypot(e, n) < 0.5  # straight up
        # Climbs at the airframe's 2.5 m/s up limit, no faster.
        assert max(-g.vz for g in climb) <= 260
        assert max(-g.vz for g in climb) >= 200
        assert gcs.sim_time_s - t_takeoff == pytest.approx(4.9, abs=1.5)
        gcs.wait("EXTENDED_SYS_STATE", lambda s: s.landed_state == M.MAV_LANDED_STATE_IN_AIR)

        # A point 30 m away (18 m east, 24 m north), same height, position-only mask.
        tlat, tlon, _ = pymap3d.enu2geodetic(18.0, 24.0, 0.0, *home)
        gcs.m.mav.set_position_target_global_int_send(
            0,
            3,
            1,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            0x0DF8,
            round(tlat * 1e7),
            round(tlon * 1e7),
            10.0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )
        track = []

        def arrived(g) -> bool:
            track.append(g)
            e, n, _ = enu_of(g, home)
            return math.hypot(e - 18.0, n - 24.0) < 0.3 and math.hypot(g.vx, g.vy) < 20

        there = gcs.wait("GLOBAL_POSITION_INT", arrived, sim_timeout=25)
        assert all(abs(g.relative_alt - 10000) < 500 for g in track)
        assert max(math.hypot(g.vx, g.vy) for g in track) <= 520  # WPNAV_SPEED 5 m/s
        assert max(math.hypot(g.vx, g.vy) for g in track) >= 400
        # Heading is kept (north) and reported in centidegrees.
        assert min(there.hdg, 36000 - there.hdg) < 200
        tgt = gcs.wait("POSITION_TARGET_GLOBAL_INT", sim_timeout=3)
        assert tgt.lat_int == pytest.approx(tlat * 1e7, abs=2)
        assert tgt.lon_int == pytest.approx(tlon * 1e7, abs=2)

        assert gcs.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
        gcs.wait("HEARTBEAT", lambda h: h.custom_mode == LAND)
        gcs.wait("EXTENDED_SYS_STATE", lambda s: s.landed_state == M.MAV_LANDED_STATE_LANDING)
        descent = []
        down = gcs.wait(
            "GLOBAL_POSITION_INT",
            lambda g: descent.append(g) or g.relative_alt < 50,
            sim_timeout=20,
        )
        e, n, _ = enu_of(down, home)
        assert math.hypot(e - 18.0, n - 24.0) < 0.5  # landed where it was
        assert max(g.vz for g in descent) <= 160  # WPNAV_SPEED_DN 1.5 m/s
        assert max(g.vz for g in descent[-5:]) <= 60  # LAND_SPEED 0.5 m/s at the end
        gcs.wait("HEARTBEAT", lambda h: not armed(h), sim_timeout=5)
        assert "Disarming motors" in gcs.texts
        gcs.wait("EXTENDED_SYS_STATE", lambda s: s.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
    finally:
        gcs.close()


@pytest.mark.timeout(60)
def test_refused_commands_get_the_right_result(sitl_factory):
    sitl = sitl_factory(2, speedup=10)
    gcs = Gcs(f"udpout:127.0.0.1:{sitl.port(1)}", target=1, speedup=10)
    try:
        gcs.beat(force=True)
        gcs.wait("HEARTBEAT")
        arm, takeoff = M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF
        # Take-off while disarmed: FAILED (ArduPilot do_user_takeoff).
        assert gcs.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
        assert gcs.command(takeoff, 0, 0, 0, 0, 0, 0, 10) == M.MAV_RESULT_FAILED
        # Take-off with a COMMAND_INT in a frame other than relative altitude: DENIED.
        assert gcs.command_int(takeoff, M.MAV_FRAME_GLOBAL, z=10) == M.MAV_RESULT_DENIED
        # No GPS fix: GUIDED can still be selected while disarmed, arming is FAILED.
        assert gcs.set_param("SIM_GPS_DISABLE", 1, M.MAV_PARAM_TYPE_INT8) == 1
        gps = gcs.wait("GPS_RAW_INT", lambda g: g.fix_type < 3)
        assert gps.satellites_visible == 0
        st = gcs.wait("SYS_STATUS")
        assert not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS
        assert not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
        assert gcs.command(arm, 1) == M.MAV_RESULT_FAILED
        gcs.text(lambda t: "PreArm" in t)
        assert gcs.command(arm, 1, 2989) == M.MAV_RESULT_FAILED  # a position mode needs a fix
        hb = gcs.wait("HEARTBEAT")
        assert not armed(hb)
        # Modes that cannot be armed in.
        assert gcs.set_mode(LAND) == M.MAV_RESULT_ACCEPTED
        assert gcs.command(arm, 1) == M.MAV_RESULT_FAILED
        gcs.text(lambda t: t == "Arm: Mode not armable")
        # With the fix back, arming in GUIDED works; take-off in STABILIZE does not.
        assert gcs.set_param("SIM_GPS_DISABLE", 0, M.MAV_PARAM_TYPE_INT8) == 0
        assert gcs.set_mode(STABILIZE) == M.MAV_RESULT_ACCEPTED
        assert gcs.command(arm, 1) == M.MAV_RESULT_ACCEPTED
        assert gcs.command(takeoff, 0, 0, 0, 0, 0, 0, 10) == M.MAV_RESULT_FAILED
        # Calibration is for the ground with the motors safe.
        assert gcs.command(M.MAV_CMD_PREFLIGHT_CALIBRATION, 1) == (
            M.MAV_RESULT_TEMPORARILY_REJECTED
        )
        assert gcs.command(arm, 0) == M.MAV_RESULT_ACCEPTED
        assert gcs.command(M.MAV_CMD_PREFLIGHT_CALIBRATION, 1) == M.MAV_RESULT_ACCEPTED
        # Unknown things.
        assert gcs.command(M.MAV_CMD_DO_SET_SERVO, 1, 1500) == M.MAV_RESULT_UNSUPPORTED
        assert gcs.set_mode(3) == M.MAV_RESULT_FAILED  # AUTO: no such mode here
        assert gcs.set_rate(M.MAVLINK_MSG_ID_VFR_HUD, 5) == M.MAV_RESULT_DENIED
        assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_VFR_HUD) == (
            M.MAV_RESULT_FAILED
        )
        assert gcs.command(M.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, -35.36, 149.16, 20) == (
            M.MAV_RESULT_DENIED  # not in GUIDED and no change-mode flag
        )
        # Requested messages do come.
        assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == (
            M.MAV_RESULT_ACCEPTED
        )
        ver = gcs.wait("AUTOPILOT_VERSION")
        assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
        assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == (
            M.MAV_RESULT_ACCEPTED
        )
        home = gcs.wait("HOME_POSITION")
        assert home.latitude * 1e-7 == pytest.approx(sitl.vehicles[1]["lat"], abs=2e-7)
        # An unknown parameter is not answered; a bad value is answered with the old one.
        assert gcs.set_param("CSC_POS_KD", 0.0) == pytest.approx(3.0)
    finally:
        gcs.close()


@pytest.mark.timeout(90)
def test_disarm_in_the_air_needs_the_force_value(sitl_factory):
    sitl = sitl_factory(1, speedup=10)
    gcs = Gcs(f"udpout:127.0.0.1:{sitl.port(1)}", target=1, speedup=10)
    try:
        gcs.beat(force=True)
        gcs.wait("HEARTBEAT")
        take_off(gcs, 5.0, 10)
        gcs.wait("GLOBAL_POSITION_INT", lambda g: g.relative_alt > 4500, sim_timeout=10)
        arm = M.MAV_CMD_COMPONENT_ARM_DISARM
        assert gcs.command(arm, 0) == M.MAV_RESULT_FAILED
        assert armed(gcs.wait("HEARTBEAT"))
        assert gcs.command(arm, 0, 21196) == M.MAV_RESULT_ACCEPTED
        assert not armed(gcs.wait("HEARTBEAT"))
        # With the motors off it falls (a drop from 5 m is about 1 s).
        g = gcs.wait("GLOBAL_POSITION_INT", lambda g: g.relative_alt < 100, sim_timeout=3)
        assert g.relative_alt >= 0
    finally:
        gcs.close()


@pytest.mark.timeout(60)
def test_global_position_int_at_20_hz_in_real_time(sitl_factory):
    sitl = sitl_factory(3, speedup=1)
    gcs = Gcs(f"udpout:127.0.0.1:{sitl.port(2)}", target=2)
    try:
        gcs.beat(force=True)
        gcs.wait("HEARTBEAT")
        assert gcs.set_rate(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 20) == M.MAV_RESULT_ACCEPTED
        gcs.wait("GLOBAL_POSITION_INT")
        t0 = time.monotonic()
        stamps = []
        while time.monotonic() - t0 < 5.0:
            msg = gcs.recv()
            if msg is not None and msg.get_type() == "GLOBAL_POSITION_INT":
                stamps.append(msg.time_boot_ms)
        wall_hz = len(stamps) / (time.monotonic() - t0)
        assert 18.0 <= wall_hz <= 22.0
        sim_hz = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000.0)
        assert sim_hz == pytest.approx(20.0, abs=0.5)
        # The interval is reported back, and -1 stops the stream.
        assert gcs.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, 33) == M.MAV_RESULT_ACCEPTED
        mi = gcs.wait("MESSAGE_INTERVAL", lambda m: m.message_id == 33, recent=True)
        assert mi.interval_us == 50000
        assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 33, -1) == M.MAV_RESULT_ACCEPTED
        gcs.wait("HEARTBEAT")
        t1 = time.monotonic()
        late = 0
        while time.monotonic() - t1 < 1.5:
            msg = gcs.recv()
            late += msg is not None and msg.get_type() == "GLOBAL_POSITION_INT"
        assert late == 0
    finally:
        gcs.close()


@pytest.mark.timeout(60)
def test_stream_rates_by_interval_and_data_stream_in_simulated_time(sitl_factory):
    sitl = sitl_factory(1, speedup=10)
    gcs = Gcs(f"udpout:127.0.0.1:{sitl.port(1)}", target=1, speedup=10)
    try:
        gcs.beat(force=True)
        gcs.wait("HEARTBEAT")
        # REQUEST_DATA_STREAM POSITION at 5 Hz sets both position messages.
        gcs.m.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_POSITION, 5, 1)
        assert gcs.set_rate(M.MAVLINK_MSG_ID_ATTITUDE, 25) == M.MAV_RESULT_ACCEPTED
        gcs.wait("GLOBAL_POSITION_INT")
        seen: dict[str, list[int]] = {
            "GLOBAL_POSITION_INT": [],
            "LOCAL_POSITION_NED": [],
            "ATTITUDE": [],
            "SYS_STATUS": [],
            "HEARTBEAT": [],
        }
        t_start = gcs.sim_time_s
        while gcs.sim_time_s < t_start + 10.0:
            msg = gcs.recv()
            if msg is not None and msg.get_type() in seen:
                seen[msg.get_type()].append(round(gcs.sim_time_s * 1000))
        span = gcs.sim_time_s - t_start

        def hz(name: str) -> float:
            return len(seen[name]) / span

        assert hz("GLOBAL_POSITION_INT") == pytest.approx(5.0, rel=0.1)
        assert hz("LOCAL_POSITION_NED") == pytest.approx(5.0, rel=0.1)
        assert hz("ATTITUDE") == pytest.approx(25.0, rel=0.1)
        assert hz("SYS_STATUS") == pytest.approx(1.0, abs=0.25)  # default
        assert hz("HEARTBEAT") == pytest.approx(1.0, abs=0.25)
    finally:
        gcs.close()


@pytest.mark.timeout(120)
def test_gcs_failsafe_lands_a_vehicle_whose_ground_station_goes_silent(sitl_factory):
    speedup = 10
    sitl = sitl_factory(2, speedup=speedup)
    gcs = Gcs(f"udpout:127.0.0.1:{sitl.port(2)}", target=2, speedup=speedup)
    try:
        gcs.beat(force=True)
        gcs.wait("HEARTBEAT")
        timeout_s = 3.0
        assert gcs.set_param("FS_GCS_ENABLE", 5, M.MAV_PARAM_TYPE_INT8) == 5  # LAND
        assert gcs.set_param("FS_GCS_TIMEOUT", timeout_s) == timeout_s
        take_off(gcs, 10.0, speedup)
        gcs.wait("GLOBAL_POSITION_INT", lambda g: g.relative_alt > 9800, sim_timeout=15)
        # Heartbeats keep it flying in GUIDED, well past the timeout.
        t_fly = gcs.sim_time_s
        gcs.wait("HEARTBEAT", lambda h: gcs.sim_time_s > t_fly + 2 * timeout_s, sim_timeout=10)
        assert gcs.last["HEARTBEAT"].custom_mode == GUIDED
        # Silence: this ground station stops its HEARTBEAT (but still listens).
        gcs.heartbeats = False
        t_silent = gcs.sim_time_s
        lands = gcs.wait("HEARTBEAT", lambda h: h.custom_mode == LAND, sim_timeout=10)
        assert lands is not None
        t_fs = gcs.sim_time_s
        assert t_silent + timeout_s - 0.2 <= t_fs <= t_silent + timeout_s + 1.2
        assert gcs.last["HEARTBEAT"].system_status == M.MAV_STATE_CRITICAL
        gcs.text(lambda t: t.startswith("GCS Failsafe"))
        # Descent time from 10 m: 4 s pause (ArduPilot lands "with pause"), then at
        # LAND_SPEED 0.5 m/s (below LAND_ALT_LOW, 10 m), 1 s land detector.
        descent_s = 4.0 + 10.0 / 0.5 + 1.0
        down = gcs.wait(
            "HEARTBEAT", lambda h: not armed(h), sim_timeout=timeout_s + descent_s + 3.0
        )
        assert down is not None
        assert gcs.sim_time_s <= t_silent + timeout_s + descent_s + 2.0
        g = gcs.wait("GLOBAL_POSITION_INT")
        assert abs(g.relative_alt) < 100
        # Heartbeats back: the failsafe clears (the mode stays LAND).
        gcs.heartbeats = True
        gcs.text(lambda t: t == "GCS Failsafe Cleared", sim_timeout=5)
    finally:
        gcs.close()


@pytest.mark.timeout(120)
def test_ten_thousand_random_datagrams_then_a_normal_flight(sitl_factory):
    speedup = 10
    sitl = sitl_factory(3, speedup=speedup)
    port = sitl.port(1)
    rng = random.Random(1234)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other = Gcs(f"udpout:127.0.0.1:{sitl.port(2)}", target=2, speedup=speedup)
    enc = M.MAVLink(None, srcSystem=255, srcComponent=190)
    good_arm = enc.command_long_encode(
        1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
    ).pack(enc)
    misaddressed = 0
    try:
        other.beat(force=True)
        other.wait("HEARTBEAT")
        hb_other_before = other.last["HEARTBEAT"]
        for k in range(10_000):
            kind = k % 10
            if kind < 6:  # random bytes of any length
                data = rng.randbytes(rng.randint(1, 300))
            elif kind == 6:  # a real frame with a bad checksum
                b = bytearray(good_arm)
                b[-1] ^= 0xFF
                data = bytes(b)
            elif kind == 7:  # truncated frame
                data = good_arm[: rng.randint(1, len(good_arm) - 1)]
            elif kind == 8:  # a valid frame for another vehicle (system 9)
                data = enc.command_long_encode(
                    9, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                ).pack(enc)
                misaddressed += 1
            else:  # magic byte, huge length, garbage
                data = bytes([0xFD, 0xFF]) + rng.randbytes(rng.randint(0, 40))
            junk.sendto(data, ("127.0.0.1", port))
            if k % 200 == 199:
                time.sleep(FLOOD_PAUSE_S)  # pace it so loopback does not drop much of it
        # The other vehicle kept talking through the flood.
        other.wait("HEARTBEAT", lambda h: h is not hb_other_before, sim_timeout=3)
        gcs = Gcs(f"udpout:127.0.0.1:{port}", target=1, speedup=speedup)
        try:
            gcs.beat(force=True)
            hb = gcs.wait("HEARTBEAT")
            assert not armed(hb)  # neither the bad-CRC nor the misaddressed ARM armed it
            take_off(gcs, 3.0, speedup)
            gcs.wait("GLOBAL_POSITION_INT", lambda g: g.relative_alt > 2800, sim_timeout=10)
            assert gcs.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
            gcs.wait("HEARTBEAT", lambda h: not armed(h), sim_timeout=15)
        finally:
            gcs.close()
        code, rest, err = sitl.stop()
        assert code == 0 and "Traceback" not in err
        summary = next(line for line in rest if line.startswith("sitl: stopped"))
        bad = int(summary.split(" bad,")[0].rsplit(" ", 1)[1])
        wrong = int(summary.split(" misaddressed,")[0].rsplit(" ", 1)[1])
        assert bad > 3000
        assert wrong >= 0.8 * misaddressed
    finally:
        junk.close()
        other.close()


@pytest.mark.parametrize("direction", ["udpout", "udpin"])
@pytest.mark.timeout(60)
def test_all_vehicles_on_one_shared_ground_station_link(sitl_factory, direction):
    gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs_sock.bind(("127.0.0.1", 0))
    port = gcs_sock.getsockname()[1]
    gcs_sock.close()
    sitl = sitl_factory(3, "--gcs", f"{direction}:127.0.0.1:{port}", speedup=10, ports=False)
    # The ground station is the other end: it listens when the SITL sends, and vice versa.
    other_end = "udpin" if direction == "udpout" else "udpout"
    gcs = Gcs(f"{other_end}:127.0.0.1:{port}", target=2, speedup=10)
    try:
        gcs.beat(force=True)
        seen = set()
        end = time.monotonic() + 10
        while len(seen) < 3 and time.monotonic() < end:
            msg = gcs.recv()
            if msg is not None and msg.get_type() == "HEARTBEAT":
                seen.add(msg.get_srcSystem())
        assert seen == {1, 2, 3}
        # A command addressed to system 2 arms system 2 only.
        assert gcs.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
        assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        gcs.wait("HEARTBEAT", armed)
        for other in (1, 3):
            hb = gcs.wait("HEARTBEAT", source=other)
            assert not armed(hb) and hb.custom_mode == STABILIZE
        code, _, _ = sitl.stop(signal.SIGTERM)
        assert code == 0
    finally:
        gcs.close()
