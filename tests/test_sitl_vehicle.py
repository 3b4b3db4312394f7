"""The vehicle layer in process: modes, commands, guided targets, failsafe, telemetry.

A :class:`Rig` runs the real server tick (``Server.tick``) on an in-memory link,
so everything but the sockets is what the UDP process runs, deterministic and
fast. Messages go in as encoded bytes through the same datagram parser.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import autopilot, dynamics, prearm
from sitl.environment import GpsNoise
from sitl.geodesy import LocalTangentPlane
from sitl.modes import MODES, LandedState, Mode
from sitl.params import load_airframe
from sitl.paramtable import PARAM_INDEX, PARAMS
from sitl.server import Link, LinkStats, Server, parse_datagram
from sitl.vehicle import FS_GCS_CHECK_PERIOD_S, Fleet
from sitl.world import Motors, World

pytestmark = pytest.mark.slow  # real-time flights over real sockets

M = mavlink
HOME = (-35.363262, 149.165237, 584.0)
FRAME = load_airframe("f450")
TICK_S = 0.01
"""s: the server tick the Rig runs (Server's default)."""
PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM


def next_check(t: float) -> float:
    """s: the tick at which the first 3 Hz GCS failsafe check after time ``t`` runs (the
    first tick at or after the next multiple of 1/3 s)."""
    boundary = (math.floor(t / FS_GCS_CHECK_PERIOD_S + 1e-9) + 1) * FS_GCS_CHECK_PERIOD_S
    return math.ceil(boundary / TICK_S - 1e-9) * TICK_S


class MemoryLink(Link):
    """The server's link without sockets: every frame sent is decoded into ``received``."""

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        self.stats = LinkStats()
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list[tuple[int, object]] = []

    def filenos(self) -> list[int]:
        return []

    def flush(self) -> None:
        for i in self.fleet.dirty:
            for fr in self.fleet.outbox[i].frames:
                msgs, bad = parse_datagram(self.parser, fr)
                assert bad == 0
                self.received += [(i, m) for m in msgs]
            self.fleet.outbox[i].frames.clear()
        self.fleet.dirty.clear()

    def close(self) -> None:
        pass


class Rig:
    def __init__(
        self, n: int = 2, positions=None, spacing: float = 10.0, gps: GpsNoise | None = None
    ) -> None:
        pos = (
            np.column_stack([np.arange(n) * spacing, np.zeros(n), np.zeros(n)])
            if positions is None
            else np.asarray(positions, dtype=float)
        )
        self.world = World(FRAME, pos, np.full(n, np.pi / 2), rng=np.random.default_rng(0), gps=gps)
        self.ltp = LocalTangentPlane(*HOME)
        self.fleet = Fleet(self.world, self.ltp, list(range(1, n + 1)))
        self.link = MemoryLink(self.fleet)
        self.server = Server(self.fleet, self.link)
        self.enc = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True

    @property
    def t(self) -> float:
        return self.world.time_s

    def send(self, i: int, msg) -> None:
        msgs, _ = parse_datagram(self.parser, msg.pack(self.enc))
        for m in msgs:
            self.fleet.handle(i, m)
        self.link.flush()

    def command(self, i: int, cmd: int, *p: float) -> int:
        p = list(p) + [0.0] * (7 - len(p))
        self.link.received.clear()
        self.send(i, self.enc.command_long_encode(i + 1, 1, cmd, 0, *p))
        acks = [m for r, m in self.link.received if r == i and m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == cmd
        return acks[0].result

    def mode(self, i: int, mode: int) -> int:
        return self.command(i, M.MAV_CMD_DO_SET_MODE, 1, mode)

    def param(self, i: int, name: str, value: float) -> float:
        self.link.received.clear()
        self.send(i, self.enc.param_set_encode(i + 1, 1, name.encode(), value, 9))
        vals = [m for r, m in self.link.received if m.get_type() == "PARAM_VALUE"]
        assert vals and vals[-1].param_id == name
        return vals[-1].param_value

    def heartbeat(self, i: int, sysid: int = 255) -> None:
        enc = self.enc if sysid == 255 else M.MAVLink(None, srcSystem=sysid, srcComponent=190)
        msgs, _ = parse_datagram(self.parser, enc.heartbeat_encode(6, 8, 0, 0, 0).pack(enc))
        self.fleet.handle(i, msgs[0])

    def run(self, seconds: float, every=None) -> None:
        for _ in range(round(seconds / self.server.tick_s)):
            self.server.tick()
            if every is not None:
                every()

    def run_until(self, cond, timeout: float) -> float:
        end = self.t + timeout
        while self.t < end:
            self.server.tick()
            if cond():
                return self.t
        raise AssertionError(f"condition not met within {timeout} s (t = {self.t:.2f})")

    def take_off(self, i: int, alt: float = 10.0) -> None:
        assert self.mode(i, Mode.GUIDED) == M.MAV_RESULT_ACCEPTED
        assert self.command(i, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert self.command(i, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == 0
        self.run_until(lambda: self.fleet.states.landed_state[i] == LandedState.IN_AIR, 15)

    def target_enu(self, i: int, enu, vel=(0.0, 0.0, 0.0), mask: int = 0x0DF8) -> None:
        lat, lon, alt = self.ltp.enu_to_geodetic(np.atleast_2d(enu))
        ve, vn, vu = vel
        self.send(
            i,
            self.enc.set_position_target_global_int_encode(
                0,
                i + 1,
                1,
                M.MAV_FRAME_GLOBAL_INT,
                mask,
                round(lat[0] * 1e7),
                round(lon[0] * 1e7),
                float(alt[0]),
                vn,
                ve,
                -vu,
                0,
                0,
                0,
                0,
                0,
            ),
        )

    def last(self, i: int, mtype: str):
        for r, m in reversed(self.link.received):
            if r == i and m.get_type() == mtype:
                return m
        raise AssertionError(f"no {mtype} from vehicle {i}")

    def pos(self, i: int) -> np.ndarray:
        return self.world.position_enu[i].copy()

    def speed(self, i: int) -> float:
        return float(np.linalg.norm(self.world.velocity_enu[i]))


# ---- geodesy and world -----------------------------------------------------------------


@given(
    lat=st.floats(-80, 80),
    lon=st.floats(-179, 179),
    enu=st.tuples(st.floats(-5e3, 5e3), st.floats(-5e3, 5e3), st.floats(-100, 3e3)),
)
@settings(max_examples=60, deadline=None)
def test_local_tangent_plane_matches_pyproj_and_round_trips(lat, lon, enu):
    import pyproj

    ltp = LocalTangentPlane(lat, lon, 100.0)
    la, lo, h = ltp.enu_to_geodetic(np.array([enu]))
    back = ltp.geodetic_to_enu(la, lo, h)
    assert np.abs(back[0] - enu).max() < 1e-5
    to_ecef = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    x0 = np.array(to_ecef.transform(lon, lat, 100.0))
    x = np.array(to_ecef.transform(lo[0], la[0], h[0]))
    assert abs(np.linalg.norm(x - x0) - np.linalg.norm(enu)) < 1e-5


def test_world_step_with_cached_matrices_is_bit_for_bit_the_plain_step():
    rng = np.random.default_rng(3)
    pos = np.column_stack([rng.uniform(-20, 20, (6, 2)), rng.uniform(0, 10, 6)])
    w = World(FRAME, pos)
    w.motors[:] = [Motors.ACTIVE] * 4 + [Motors.IDLE, Motors.OFF]
    w.setpoints.position_enu[:] = pos + rng.uniform(-5, 5, pos.shape)
    state, rotor = w.state.copy(), w.rotor_speed.copy()
    accel = w.acceleration_enu.copy()
    sp = autopilot.Setpoints(
        w.setpoints.position_enu.copy(),
        w.setpoints.velocity_enu.copy(),
        w.setpoints.yaw_rad.copy(),
        w.setpoints.position_valid.copy(),
    )
    w.step(200)
    for _ in range(200):  # the step as sitl.world wrote it before the cache
        cmd = autopilot.run_cascade(state, rotor, sp, FRAME, accel)
        cmd[4] = w._idle_speed
        cmd[5] = 0.0
        v0 = state[:, dynamics.V]
        state, rotor, _ = dynamics.step(state, rotor, cmd, FRAME, w.dt, None)
        accel = (state[:, dynamics.V] - v0) / w.dt
    np.testing.assert_array_equal(w.state, state)
    np.testing.assert_array_equal(w.rotor_speed, rotor)


def test_a_world_at_rest_skips_the_physics_exactly():
    pos = np.column_stack([np.arange(3) * 5.0, np.zeros(3), np.zeros(3)])
    rested, stepped = World(FRAME, pos), World(FRAME, pos)
    stepped._all_resting = lambda: False
    rested.step(400)
    stepped.step(400)
    assert rested.time_s == stepped.time_s == pytest.approx(1.0)
    np.testing.assert_allclose(rested.state, stepped.state, atol=1e-12)
    np.testing.assert_allclose(rested.landed_timer_s, stepped.landed_timer_s)
    assert rested.landed.all() and rested.on_ground.all()
    rested.motors[1] = Motors.IDLE  # anything armed: the physics runs again
    assert not rested._all_resting()


def test_a_speed_limit_parameter_applies_to_its_vehicle_only():
    rig = Rig(2)
    for i in (0, 1):
        rig.take_off(i, 5.0)
    assert rig.param(1, "WPNAV_SPEED", 200.0) == 200.0
    assert rig.world._cascade_groups is not None
    for i in (0, 1):
        rig.target_enu(i, rig.pos(i) + (0, 60, 0))
    top = [0.0, 0.0]

    def watch():
        for i in (0, 1):
            top[i] = max(top[i], math.hypot(*rig.world.velocity_enu[i, :2]))

    rig.run(8.0, watch)
    assert top[0] == pytest.approx(5.0, abs=0.2)
    assert top[1] == pytest.approx(2.0, abs=0.1)
    assert rig.param(1, "WPNAV_SPEED", 500.0) == 500.0
    assert rig.world._cascade_groups is None  # back in one batch
    assert rig.param(1, "CSC_POS_KD", 0.0) == pytest.approx(3.0)  # refused: kd must be > 0


# ---- modes and commands ----------------------------------------------------------------


def test_mode_table_arming_and_takeoff_rules():
    rig = Rig(1)
    assert {int(m) for m in MODES} == {0, 4, 5, 6, 9, 17}
    arm = M.MAV_CMD_COMPONENT_ARM_DISARM
    for mode, spec in MODES.items():
        assert rig.mode(0, mode) == M.MAV_RESULT_ACCEPTED
        result = rig.command(0, arm, 1)
        assert result == (M.MAV_RESULT_ACCEPTED if spec.allows_arming else M.MAV_RESULT_FAILED)
        if result == M.MAV_RESULT_ACCEPTED:
            takeoff = rig.command(0, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3)
            ok = M.MAV_RESULT_ACCEPTED if spec.user_takeoff else M.MAV_RESULT_FAILED
            assert takeoff == ok, mode
            if ok == M.MAV_RESULT_ACCEPTED:
                assert rig.command(0, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3) == 4  # again
                rig.run_until(lambda: rig.fleet.states.landed_state[0] == LandedState.IN_AIR, 10)
                assert rig.pos(0)[2] == pytest.approx(3.0, abs=0.15)
                assert rig.command(0, M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
                rig.run_until(lambda: not rig.fleet.states.armed[0], 20)
            else:
                assert rig.command(0, arm, 0) == M.MAV_RESULT_ACCEPTED
        assert rig.mode(0, Mode.STABILIZE) == M.MAV_RESULT_ACCEPTED


def test_a_position_mode_needs_gps_once_armed():
    rig = Rig(1)
    assert rig.command(0, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0  # STABILIZE needs no fix
    rig.param(0, "SIM_GPS_DISABLE", 1)
    assert rig.mode(0, Mode.GUIDED) == M.MAV_RESULT_FAILED
    assert any(
        m.get_type() == "STATUSTEXT" and "requires position" in m.text for _, m in rig.link.received
    )
    assert rig.fleet.states.mode[0] == Mode.STABILIZE


def test_an_armed_idle_copter_disarms_after_disarm_delay():
    rig = Rig(2)
    rig.param(1, "DISARM_DELAY", 0)
    for i in (0, 1):
        rig.mode(i, Mode.GUIDED)
        rig.command(i, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    t_arm = rig.t
    assert rig.world.motors[0] == Motors.IDLE
    t = rig.run_until(lambda: not rig.fleet.states.armed[0], 15)
    assert t - t_arm == pytest.approx(10.0, abs=0.02)
    assert rig.fleet.states.armed[1]  # DISARM_DELAY 0: never


def test_velocity_target_stops_when_not_renewed_within_guid_timeout():
    rig = Rig(1)
    rig.take_off(0, 5.0)
    vel_only = 0x0DC7
    rig.run(
        4.0,
        lambda: (
            rig.target_enu(0, (0, 0, 0), (0.0, 2.0, 0.0), vel_only)
            if round(rig.t * 100) % 20 == 0
            else None
        ),
    )
    assert rig.world.velocity_enu[0, 1] == pytest.approx(2.0, abs=0.1)
    t_last = rig.t
    rig.run(2.8)  # still within the 3 s GUID_TIMEOUT: keeps going
    assert rig.world.velocity_enu[0, 1] == pytest.approx(2.0, abs=0.1)
    stopped = rig.run_until(lambda: rig.speed(0) < 0.05, 5.0)
    assert stopped - t_last > 3.0
    here = rig.pos(0)
    rig.run(2.0)
    assert np.linalg.norm(rig.pos(0) - here) < 0.05  # and holds there
    assert rig.pos(0)[2] == pytest.approx(5.0, abs=0.2)


def test_a_position_and_velocity_target_moves_with_its_velocity():
    rig = Rig(1)
    rig.take_off(0, 5.0)
    start = rig.pos(0)
    rig.target_enu(0, start, (1.0, 0.0, 0.0), 0x0DC0)
    rig.run(2.5)
    # The target started at the vehicle and moves east at 1 m/s; the vehicle tracks it.
    target = rig.world.setpoints.position_enu[0]
    assert target[0] - start[0] == pytest.approx(2.5, abs=0.02)
    assert rig.pos(0)[0] - start[0] == pytest.approx(2.5, abs=0.4)
    assert rig.world.velocity_enu[0, 0] == pytest.approx(1.0, abs=0.25)
    rig.run(4.0)  # 3 s after the target: it stops moving
    assert rig.pos(0)[0] - start[0] == pytest.approx(3.0, abs=0.3)
    assert rig.speed(0) < 0.1


def test_local_ned_targets_in_origin_offset_and_body_frames():
    rig = Rig(1)
    rig.take_off(0, 5.0)
    enc = rig.enc
    # LOCAL_NED: 8 m north, 4 m east of the EKF origin (the boot position), 6 m up.
    rig.send(
        0,
        enc.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DF8, 8, 4, -6, 0, 0, 0, 0, 0, 0, 0, 0
        ),
    )
    rig.run(8.0)
    np.testing.assert_allclose(rig.pos(0), (4, 8, 6), atol=0.1)
    # BODY_OFFSET_NED: 3 m forward (the nose points north) and 2 m right (east).
    rig.send(
        0,
        enc.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_BODY_OFFSET_NED, 0x0DF8, 3, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0
        ),
    )
    rig.run(6.0)
    np.testing.assert_allclose(rig.pos(0), (6, 11, 6), atol=0.1)


def test_rtl_climbs_returns_loiters_then_lands_at_home():
    rig = Rig(1)
    rig.param(0, "RTL_LOITER_TIME", 1000)
    rig.take_off(0, 5.0)
    rig.target_enu(0, (25.0, 0.0, 5.0))
    rig.run_until(lambda: rig.pos(0)[0] > 24.9, 15)
    assert rig.command(0, M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    trace = []
    rig.run_until(lambda: trace.append(rig.pos(0)) or not rig.fleet.states.armed[0], 60)
    trace = np.array(trace)
    at_alt = np.argmax(trace[:, 2] > 14.5)
    assert np.abs(trace[:at_alt, 0] - 25.0).max() < 0.5  # climbs before it returns
    assert trace[:, 2].max() == pytest.approx(15.0, abs=0.3)  # RTL_ALT 15 m
    home_reached = np.argmax(np.hypot(trace[:, 0], trace[:, 1]) < 1.0)
    assert trace[home_reached, 2] == pytest.approx(15.0, abs=0.3)
    assert np.linalg.norm(trace[-1, :2]) < 0.3 and trace[-1, 2] == pytest.approx(0.0, abs=0.01)


def test_brake_stops_without_coming_back():
    rig = Rig(1)
    rig.take_off(0, 5.0)
    rig.target_enu(0, (0.0, 100.0, 5.0))
    rig.run(6.0)
    assert rig.world.velocity_enu[0, 1] > 4.5
    assert rig.mode(0, Mode.BRAKE) == M.MAV_RESULT_ACCEPTED
    ys = []
    rig.run(6.0, lambda: ys.append(rig.pos(0)[1]))
    assert np.all(np.diff(ys) >= -1e-3)  # never backs up
    assert rig.speed(0) < 0.05


def test_stabilize_in_the_air_has_no_pilot_so_it_sinks_and_lands():
    rig = Rig(1)
    rig.take_off(0, 4.0)
    assert rig.mode(0, Mode.STABILIZE) == M.MAV_RESULT_ACCEPTED
    rig.run(2.0)
    assert rig.world.velocity_enu[0, 2] == pytest.approx(-0.5, abs=0.05)
    rig.run_until(lambda: rig.fleet.states.landed_state[0] == LandedState.ON_GROUND, 15)
    assert rig.fleet.states.armed[0]  # not a landing mode: it disarms after DISARM_DELAY
    rig.run_until(lambda: not rig.fleet.states.armed[0], 11)


def test_reposition_and_change_speed():
    rig = Rig(1)
    rig.mode(0, Mode.LOITER)
    rig.command(0, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert rig.command(0, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == 0  # LOITER takes off
    rig.run_until(lambda: rig.fleet.states.landed_state[0] == LandedState.IN_AIR, 10)
    lat, lon, _ = rig.ltp.enu_to_geodetic(np.array([[0.0, 40.0, 0.0]]))
    assert rig.command(0, M.MAV_CMD_DO_CHANGE_SPEED, 1, 2.0) == M.MAV_RESULT_FAILED  # LOITER
    rig.link.received.clear()
    rig.send(
        0,
        rig.enc.command_int_encode(
            1,
            1,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            M.MAV_CMD_DO_REPOSITION,
            0,
            0,
            -1,
            M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE,
            0,
            0,
            round(lat[0] * 1e7),
            round(lon[0] * 1e7),
            8,
        ),
    )
    assert rig.last(0, "COMMAND_ACK").result == M.MAV_RESULT_ACCEPTED
    assert rig.fleet.states.mode[0] == Mode.GUIDED
    assert rig.command(0, M.MAV_CMD_DO_CHANGE_SPEED, 1, 2.0) == M.MAV_RESULT_ACCEPTED
    assert rig.command(0, M.MAV_CMD_DO_CHANGE_SPEED, 1, -1.0) == M.MAV_RESULT_DENIED
    top = []
    rig.run(25.0, lambda: top.append(math.hypot(*rig.world.velocity_enu[0, :2])))
    assert max(top) == pytest.approx(2.0, abs=0.1)
    np.testing.assert_allclose(rig.pos(0), (0, 40, 8), atol=0.15)


# ---- failsafe ---------------------------------------------------------------------------


def test_gcs_failsafe_rtl_counts_only_sysid_mygcs_and_clears():
    rig = Rig(2)
    for i in (0, 1):
        rig.param(i, "FS_GCS_ENABLE", 1)  # RTL
        rig.take_off(i, 5.0)
    rig.heartbeat(0)  # vehicle 0 has heard its GCS once; vehicle 1 never has
    t_hb = rig.t
    for _ in range(8):  # heartbeats from system 200 are not SYSID_MYGCS's
        rig.run(1.0)
        rig.heartbeat(0, sysid=200)
        rig.heartbeat(1, sysid=200)
    assert rig.fleet.states.mode[0] == Mode.RTL and rig.fleet.states.failsafe_gcs[0]
    assert rig.fleet.states.mode[1] == Mode.GUIDED and not rig.fleet.states.failsafe_gcs[1]
    texts = [
        (r, m.text, m.get_header().seq)
        for r, m in rig.link.received
        if m.get_type() == "STATUSTEXT"
    ]
    assert (0, "GCS Failsafe") in [(r, t) for r, t, _ in texts]
    hb = rig.last(0, "HEARTBEAT")
    assert hb.system_status == M.MAV_STATE_CRITICAL and hb.custom_mode == Mode.RTL
    assert rig.fleet.states.gcs_seen[0] == pytest.approx(t_hb)
    rig.heartbeat(0)
    t_back = rig.t
    t_clear = rig.run_until(lambda: not rig.fleet.states.failsafe_gcs[0], 1.0)
    assert t_clear == pytest.approx(next_check(t_back), abs=1e-9)  # the next 3 Hz check
    assert any(
        m.get_type() == "STATUSTEXT" and m.text == "GCS Failsafe Cleared"
        for r, m in rig.link.received
        if r == 0
    )
    assert rig.fleet.states.mode[0] == Mode.RTL  # the mode is not given back


def test_gcs_failsafe_on_the_ground_disarms():
    rig = Rig(1)
    rig.param(0, "FS_GCS_ENABLE", 5)
    rig.mode(0, Mode.GUIDED)
    rig.heartbeat(0)
    rig.command(0, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    rig.run(5.0 + FS_GCS_CHECK_PERIOD_S + TICK_S)
    assert not rig.fleet.states.armed[0]
    assert any(
        m.get_type() == "STATUSTEXT" and m.text == "GCS Failsafe - Disarming"
        for _, m in rig.link.received
    )


def replies(rig: Rig, i: int) -> list[tuple[str, object]]:
    """What vehicle i sent since the last command, in order: (type, text or result)."""
    out = []
    for r, m in rig.link.received:
        if r != i:
            continue
        if m.get_type() == "STATUSTEXT":
            out.append(("STATUSTEXT", m.text, m.severity))
        elif m.get_type() == "COMMAND_ACK":
            out.append(("COMMAND_ACK", m.result))
    return out


def sys_status(rig: Rig, i: int):
    """Vehicle i's next SYS_STATUS (its 1 Hz stream)."""
    rig.link.received.clear()
    rig.run_until(
        lambda: any(r == i and m.get_type() == "SYS_STATUS" for r, m in rig.link.received), 1.5
    )
    return rig.last(i, "SYS_STATUS")


def silence_until_failsafe(rig: Rig, i: int) -> float:
    """Heartbeats from 255 for 2 s, then none until vehicle i is in its GCS failsafe:
    returns the time of the last heartbeat."""
    rig.run(2.0, lambda: rig.heartbeat(i) if round(rig.t / TICK_S) % 50 == 0 else None)
    t_last = float(rig.fleet.states.gcs_seen[i])
    rig.run_until(lambda: rig.fleet.states.failsafe_gcs[i], 10.0)
    return t_last


def test_a_disarmed_vehicle_in_gcs_failsafe_refuses_to_arm_until_its_gcs_is_back():
    rig = Rig(2)
    fleet = rig.fleet
    rig.param(0, "FS_GCS_ENABLE", 5)  # vehicle 1 (row 1) keeps 0: never in failsafe
    for i in (0, 1):
        assert rig.mode(i, Mode.GUIDED) == M.MAV_RESULT_ACCEPTED
    timeout = rig.param(0, "FS_GCS_TIMEOUT", 5.0)
    rig.link.received.clear()
    t_last = silence_until_failsafe(rig, 0)
    # Disarmed, it enters the failsafe at the first 3 Hz check after FS_GCS_TIMEOUT.
    assert rig.t == pytest.approx(next_check(t_last + timeout), abs=1e-6)
    assert rig.t - t_last > timeout
    assert [t for k, t, *_ in replies(rig, 0) if k == "STATUSTEXT"] == ["GCS Failsafe"]
    assert not fleet.states.failsafe_gcs[1] and not fleet.states.armed.any()
    assert prearm.ok(fleet.states).tolist() == [False, True]
    st0, st1 = sys_status(rig, 0), sys_status(rig, 1)
    for status in (st0, st1):
        assert status.onboard_control_sensors_present & PREARM
        assert status.onboard_control_sensors_enabled & PREARM
    assert not st0.onboard_control_sensors_health & PREARM
    assert st1.onboard_control_sensors_health & PREARM
    # Refused with its reason first, then FAILED; it stays in the failsafe, silent.
    assert rig.command(0, ARM, 1) == M.MAV_RESULT_FAILED
    assert replies(rig, 0) == [
        ("STATUSTEXT", "Arm: GCS failsafe on", M.MAV_SEVERITY_CRITICAL),
        ("COMMAND_ACK", M.MAV_RESULT_FAILED),
    ]
    assert rig.command(1, ARM, 1) == M.MAV_RESULT_ACCEPTED  # the other one arms
    rig.link.received.clear()
    rig.run(20.0)
    assert fleet.states.failsafe_gcs[0] and not fleet.states.armed[0]
    assert not [m for r, m in rig.link.received if r == 0 and m.get_type() == "STATUSTEXT"]
    # Its GCS is back just after a 3 Hz check: until the next one, arming is still refused.
    slot = math.floor(rig.t / FS_GCS_CHECK_PERIOD_S + 1e-9)
    rig.run_until(lambda: math.floor(rig.t / FS_GCS_CHECK_PERIOD_S + 1e-9) > slot, 1.0)
    rig.heartbeat(0)
    t_back = rig.t
    assert rig.command(0, ARM, 1) == M.MAV_RESULT_FAILED
    assert ("STATUSTEXT", "Arm: GCS failsafe on", M.MAV_SEVERITY_CRITICAL) in replies(rig, 0)
    rig.link.received.clear()
    t_clear = rig.run_until(lambda: not fleet.states.failsafe_gcs[0], 1.0)
    assert t_clear == pytest.approx(next_check(t_back), abs=1e-6)
    assert FS_GCS_CHECK_PERIOD_S - TICK_S < t_clear - t_back <= FS_GCS_CHECK_PERIOD_S + TICK_S
    assert ("STATUSTEXT", "GCS Failsafe Cleared", M.MAV_SEVERITY_WARNING) in replies(rig, 0)
    assert prearm.ok(fleet.states)[0]
    assert rig.command(0, ARM, 1) == M.MAV_RESULT_ACCEPTED
    assert replies(rig, 0) == [
        ("STATUSTEXT", "Arming motors", M.MAV_SEVERITY_INFO),
        ("COMMAND_ACK", M.MAV_RESULT_ACCEPTED),
    ]


def test_a_forced_arm_skips_the_gcs_failsafe_check_and_does_not_clear_it():
    rig = Rig(1)
    rig.param(0, "FS_GCS_ENABLE", 5)
    rig.mode(0, Mode.GUIDED)
    silence_until_failsafe(rig, 0)
    assert rig.command(0, ARM, 1, 2989) == M.MAV_RESULT_ACCEPTED
    states = rig.fleet.states
    assert states.armed[0] and states.failsafe_gcs[0]  # arming does not clear it
    assert prearm.ok(rig.fleet.states)[0]  # ArduCopter stops the pre-arm checks once armed
    assert sys_status(rig, 0).onboard_control_sensors_health & PREARM
    assert rig.command(0, ARM, 0) == M.MAV_RESULT_ACCEPTED
    assert not prearm.ok(rig.fleet.states)[0]


def test_a_gcs_failsafe_stays_on_while_fs_gcs_enable_is_0_as_arducopter():
    rig = Rig(1)
    rig.param(0, "FS_GCS_ENABLE", 5)
    silence_until_failsafe(rig, 0)
    rig.param(0, "FS_GCS_ENABLE", 0)  # failsafe_gcs_check returns early: nothing clears it
    rig.run(2.0, lambda: rig.heartbeat(0))
    assert rig.fleet.states.failsafe_gcs[0]
    assert rig.command(0, ARM, 1) == M.MAV_RESULT_FAILED
    rig.param(0, "FS_GCS_ENABLE", 5)
    t_on = rig.t
    t_clear = rig.run_until(lambda: not rig.fleet.states.failsafe_gcs[0], 1.0)
    assert t_clear - t_on <= FS_GCS_CHECK_PERIOD_S + TICK_S
    assert rig.command(0, ARM, 1) == M.MAV_RESULT_ACCEPTED


def test_batt_arm_volt_above_the_battery_refuses_arming_until_it_is_lowered():
    rig = Rig(2)
    rig.mode(0, Mode.GUIDED)
    volts = sys_status(rig, 0).voltage_battery / 1000.0
    assert volts == pytest.approx(12.594, abs=0.002)  # full 3S at the avionics' 0.3 A
    assert rig.param(0, "BATT_ARM_VOLT", -1.0) == 0.0  # refused: below 0
    assert rig.param(0, "BATT_ARM_VOLT", 14.0) == 14.0
    assert prearm.ok(rig.fleet.states).tolist() == [False, True]
    assert not sys_status(rig, 0).onboard_control_sensors_health & PREARM
    assert rig.command(0, ARM, 1) == M.MAV_RESULT_FAILED
    assert replies(rig, 0) == [
        ("STATUSTEXT", "Arm: Battery 1 below minimum arming voltage", M.MAV_SEVERITY_CRITICAL),
        ("COMMAND_ACK", M.MAV_RESULT_FAILED),
    ]
    rig.run(5.0)
    assert rig.command(0, ARM, 1) == M.MAV_RESULT_FAILED  # it does not clear by itself
    assert rig.command(0, ARM, 1, 2989) == M.MAV_RESULT_ACCEPTED  # forced: skipped
    assert rig.command(0, ARM, 0) == M.MAV_RESULT_ACCEPTED
    assert rig.param(0, "BATT_ARM_VOLT", 12.5) == 12.5  # below 12.59 V: passes
    assert rig.command(0, ARM, 1) == M.MAV_RESULT_ACCEPTED
    assert rig.command(0, ARM, 0) == M.MAV_RESULT_ACCEPTED
    assert rig.param(0, "BATT_ARM_VOLT", 0.0) == 0.0  # off
    assert sys_status(rig, 0).onboard_control_sensors_health & PREARM
    assert rig.command(0, ARM, 1) == M.MAV_RESULT_ACCEPTED


def test_every_failing_pre_arm_check_is_reported_before_the_ack():
    rig = Rig(1)
    rig.param(0, "FS_GCS_ENABLE", 5)
    rig.param(0, "BATT_ARM_VOLT", 13.0)
    silence_until_failsafe(rig, 0)
    assert rig.command(0, ARM, 1) == M.MAV_RESULT_FAILED
    assert [r[1] for r in replies(rig, 0)] == [
        "Arm: GCS failsafe on",
        "Arm: Battery 1 below minimum arming voltage",
        M.MAV_RESULT_FAILED,
    ]


def test_sys_status_prearm_bit_per_vehicle():
    rig = Rig(4)
    rig.mode(1, Mode.GUIDED)
    rig.param(1, "SIM_GPS_DISABLE", 1)  # GUIDED needs a fix
    rig.param(2, "BATT_ARM_VOLT", 20.0)
    rig.param(3, "BATT_ARM_VOLT", 20.0)
    assert rig.command(3, ARM, 1, 2989) == M.MAV_RESULT_ACCEPTED  # armed: checks not run
    rig.link.received.clear()
    rig.run(1.05)
    health = {}
    for i in range(4):
        status = rig.last(i, "SYS_STATUS")
        assert status.onboard_control_sensors_present & PREARM == PREARM
        assert status.onboard_control_sensors_enabled & PREARM == PREARM
        health[i] = bool(status.onboard_control_sensors_health & PREARM)
    assert health == {0: True, 1: False, 2: False, 3: True}
    assert prearm.ok(rig.fleet.states).tolist() == [True, False, False, True]


# ---- parameters -------------------------------------------------------------------------


def read_param(rig: Rig, i: int, name: str):
    """PARAM_REQUEST_READ by name -> vehicle i's PARAM_VALUE (the only reply)."""
    rig.link.received.clear()
    rig.send(i, rig.enc.param_request_read_encode(i + 1, 1, name.encode(), -1))
    vals = [m for r, m in rig.link.received if r == i and m.get_type() == "PARAM_VALUE"]
    assert len(vals) == 1
    return vals[0]


def test_ardupilot_4_7_parameter_names_are_aliases_of_the_old_ones():
    rig = Rig(2)
    saved = []
    rig.fleet.on_param_set = lambda i, name, value: saved.append((i, name, value))
    mygcs, thismav = PARAM_INDEX["SYSID_MYGCS"], PARAM_INDEX["SYSID_THISMAV"]
    v = read_param(rig, 1, "MAV_GCS_SYSID")
    assert (v.param_id, v.param_value, v.param_index) == ("MAV_GCS_SYSID", 255.0, mygcs)
    v = read_param(rig, 1, "MAV_SYSID")
    assert (v.param_id, v.param_value, v.param_index) == ("MAV_SYSID", 2.0, thismav)
    # Set by the new name: the echo carries it; the old name reads the new value.
    assert rig.param(1, "MAV_GCS_SYSID", 250) == 250.0
    assert rig.last(1, "PARAM_VALUE").param_id == "MAV_GCS_SYSID"
    assert read_param(rig, 1, "SYSID_MYGCS").param_value == 250.0
    assert read_param(rig, 0, "SYSID_MYGCS").param_value == 255.0  # its own vehicle only
    assert rig.param(1, "MAV_GCS_SYSID", 0) == 250.0  # out of range: refused, old value
    assert rig.param(1, "MAV_SYSID", 42) == 42.0
    assert read_param(rig, 1, "SYSID_THISMAV").param_value == 42.0
    assert saved == [(1, "SYSID_MYGCS", 250.0), (1, "SYSID_THISMAV", 42.0)]
    # The failsafe now listens to system 250, not 255.
    rig.heartbeat(1, sysid=255)
    assert not np.isfinite(rig.fleet.states.gcs_seen[1])
    rig.heartbeat(1, sysid=250)
    assert rig.fleet.states.gcs_seen[1] == pytest.approx(rig.t)
    # The list keeps the old names only.
    rig.link.received.clear()
    rig.send(1, rig.enc.param_request_list_encode(2, 1))
    names = [m.param_id for r, m in rig.link.received if m.get_type() == "PARAM_VALUE"]
    assert names == [p.name for p in PARAMS] and "MAV_GCS_SYSID" not in names
    assert "BATT_ARM_VOLT" in names


# ---- telemetry --------------------------------------------------------------------------


def test_telemetry_speaks_ned_and_frd():
    rig = Rig(1)
    rig.take_off(0, 5.0)
    rig.target_enu(0, (60.0, 0.0, 5.0))  # due east
    rig.run(1.0)  # accelerating east with the nose north: rolling right
    att = rig.last(0, "ATTITUDE")
    assert att.roll > 0.05 and abs(att.pitch) < 0.02 and abs(att.yaw) < 0.02
    rig.run(4.0)
    g = rig.last(0, "GLOBAL_POSITION_INT")
    assert g.vy > 450 and abs(g.vx) < 10 and abs(g.vz) < 10  # east, north, down in cm/s
    assert g.hdg < 100 or g.hdg > 35900  # facing north
    assert g.relative_alt == pytest.approx(5000, abs=60)
    assert g.alt == pytest.approx((HOME[2] + 5.0) * 1000, abs=60)
    lp = rig.last(0, "LOCAL_POSITION_NED")
    assert lp.y == pytest.approx(rig.pos(0)[0], abs=3) and abs(lp.x) < 0.1 and lp.z < -4.9
    es = rig.last(0, "EXTENDED_SYS_STATE")
    assert es.landed_state == M.MAV_LANDED_STATE_IN_AIR
    hb = rig.last(0, "HEARTBEAT")
    assert hb.system_status == M.MAV_STATE_ACTIVE and hb.base_mode & 128
    assert hb.custom_mode == Mode.GUIDED
    tgt = rig.last(0, "POSITION_TARGET_GLOBAL_INT")
    e, n, _ = rig.ltp.geodetic_to_enu(tgt.lat_int * 1e-7, tgt.lon_int * 1e-7, tgt.alt)
    assert (e, n) == pytest.approx((60.0, 0.0), abs=0.02)


def test_gps_raw_int_carries_the_noisy_fix_and_global_position_the_estimate():
    rig = Rig(1, gps=GpsNoise())
    rig.run(30.0)
    raw = [m for _, m in rig.link.received if m.get_type() == "GPS_RAW_INT"]
    est = [m for _, m in rig.link.received if m.get_type() == "GLOBAL_POSITION_INT"]
    assert len(raw) == pytest.approx(60, abs=2) and len(est) == pytest.approx(120, abs=2)
    assert {g.lat for g in est} == {est[0].lat}  # at rest: the estimate does not wander
    north_err = np.array([(g.lat - est[0].lat) * 1e-7 * 111_132.0 for g in raw])
    assert 0.1 < north_err.std() < 2.0 and np.abs(north_err).max() < 5.0
    assert all(g.fix_type == M.GPS_FIX_TYPE_3D_FIX and g.satellites_visible == 10 for g in raw)


def test_battery_drains_with_thrust():
    rig = Rig(2)
    rig.take_off(0, 5.0)
    rig.run(20.0)
    used_flying, used_idle = rig.fleet.states.battery_used_mah
    assert rig.fleet.states.battery_current_a[0] == pytest.approx(8.3, abs=1.0)  # hover
    assert used_flying > 15 * used_idle
    st_fly = [m for r, m in rig.link.received if r == 0 and m.get_type() == "SYS_STATUS"][-1]
    st_idle = [m for r, m in rig.link.received if r == 1 and m.get_type() == "SYS_STATUS"][-1]
    assert st_fly.current_battery > 700 and st_idle.current_battery < 50
    assert st_fly.voltage_battery < st_idle.voltage_battery
    assert st_fly.battery_remaining < st_idle.battery_remaining <= 100


def test_request_messages_and_timesync():
    rig = Rig(1)
    rig.link.received.clear()
    assert rig.command(0, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == 0
    kinds = [m.get_type() for _, m in rig.link.received]
    assert kinds == ["COMMAND_ACK", "HOME_POSITION"]  # ack first, as ArduPilot
    rig.link.received.clear()
    rig.send(0, rig.enc.timesync_encode(0, 12345))
    ts = rig.last(0, "TIMESYNC")
    assert ts.ts1 == 12345 and ts.tc1 == round(rig.t * 1e9)
    rig.link.received.clear()
    rig.send(0, rig.enc.param_request_list_encode(1, 1))
    names = [m.param_id for _, m in rig.link.received if m.get_type() == "PARAM_VALUE"]
    assert names == [p.name for p in PARAMS]
    assert {
        "SYSID_THISMAV",
        "SYSID_MYGCS",
        "FS_GCS_ENABLE",
        "FS_GCS_TIMEOUT",
        "WPNAV_SPEED",
        "CSC_POS_KP",
        "CSC_ATT_KD",
    } <= set(names)


# ---- the parser and hostile input ---------------------------------------------------------


def test_parse_datagram_counts_truncated_and_bad_frames():
    enc = M.MAVLink(None, srcSystem=255, srcComponent=190)
    p = M.MAVLink(None)
    p.robust_parsing = True
    a = enc.heartbeat_encode(6, 8, 0, 0, 0).pack(enc)
    b = enc.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc)
    msgs, bad = parse_datagram(p, a + b)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "COMMAND_LONG"] and bad == 0
    msgs, bad = parse_datagram(p, b[:-3])
    assert msgs == [] and bad == 1
    msgs, bad = parse_datagram(p, a)  # the truncated frame does not poison the next one
    assert len(msgs) == 1 and bad == 0
    corrupt = bytearray(b)
    corrupt[12] ^= 0x55
    msgs, bad = parse_datagram(p, b"\x01\x02garbage" + bytes(corrupt) + a)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"] and bad >= 2


@given(st.lists(st.binary(min_size=0, max_size=400), min_size=1, max_size=20))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_no_bytes_can_raise(datagrams):
    rig = _shared_rig()
    for data in datagrams:
        msgs, _ = parse_datagram(rig.parser, data)
        for m in msgs:
            rig.fleet.handle(0, m)
    rig.server.tick()


_RIG: list[Rig] = []


def _shared_rig() -> Rig:
    if not _RIG:
        _RIG.append(Rig(2))
    return _RIG[0]


wild = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.sampled_from([0.0, 1.0, -1.0, 4.0, 9.0, 21196.0, 2989.0, 1e9, -1e9]),
)


@given(
    kind=st.sampled_from(["long", "int", "global", "local", "param", "mode", "stream"]),
    cmd=st.sampled_from([400, 22, 21, 20, 17, 176, 178, 192, 241, 510, 511, 512, 520, 31000]),
    f=st.lists(wild, min_size=8, max_size=8),
    i=st.lists(st.integers(-(2**31), 2**31 - 1), min_size=3, max_size=3),
    mask=st.integers(0, 0xFFFF),
    frame=st.integers(0, 21),
)
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_wild_but_well_formed_messages_cannot_raise_or_touch_another_vehicle(
    kind, cmd, f, i, mask, frame
):
    rig = _fuzz_rig()
    enc = rig.enc
    if kind == "long":
        msg = enc.command_long_encode(1, 1, cmd, 0, *f[:7])
    elif kind == "int":
        msg = enc.command_int_encode(1, 1, frame, cmd, 0, 0, *f[:4], i[0], i[1], f[4])
    elif kind == "global":
        msg = enc.set_position_target_global_int_encode(
            0, 1, 1, frame, mask, i[0], i[1], f[0], *f[1:7], f[7], f[0]
        )
    elif kind == "local":
        msg = enc.set_position_target_local_ned_encode(
            0, 1, 1, frame, mask, *f[:6], f[6], f[7], f[0], f[1], f[2]
        )
    elif kind == "param":
        name = PARAMS[abs(i[0]) % len(PARAMS)].name
        msg = enc.param_set_encode(1, 1, name.encode(), f[0], 9)
    elif kind == "mode":
        msg = enc.set_mode_encode(1, i[0] & 0xFF, i[1] & 0xFFFFFFFF)
    else:
        msg = enc.request_data_stream_encode(1, 1, i[0] & 0xFF, i[1] & 0xFFFF, i[2] & 1)
    rig.send(0, msg)
    rig.run(0.05)
    # Vehicle 2 (row 1), untouched, flies exactly as its twin in a world nobody fuzzes.
    twin = _fuzz_rig.twin
    while twin.t < rig.t - 1e-9:
        twin.server.tick()
    np.testing.assert_allclose(rig.world.state[1], twin.world.state[1], atol=1e-6)


def _fuzz_rig() -> Rig:
    if not hasattr(_fuzz_rig, "rig"):
        rigs = []
        for _ in range(2):
            r = Rig(2)
            r.take_off(1, 3.0)
            r.target_enu(1, (10.0, 40.0, 3.0))
            rigs.append(r)
        _fuzz_rig.rig, _fuzz_rig.twin = rigs
    return _fuzz_rig.rig
