"""The bundled SITL's PX4 personality (``python -m sitl --autopilot px4``).

Logic tests run the real server tick in process (:class:`Rig`, no sockets, simulated time
as fast as the CPU goes); the last test starts a mixed process on UDP. Modes are decoded
with the ground station's own PX4 decoder, so what the SITL sends is what swarmgcs reads.
"""

from __future__ import annotations

import math
import struct
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_sitl_cli import sitl_processes

from sitl.geodesy import LocalTangentPlane
from sitl.modes import LandedState
from sitl.params import load_airframe
from sitl.server import Link, LinkStats, Server, parse_datagram
from sitl.state import PX4
from sitl.vehicle import Fleet
from sitl.world import World
from swarmgcs.link.autopilots.px4 import PX4 as PX4_FAMILY
from swarmgcs.link.autopilots.px4 import Px4Mode
from swarmgcs.link.commands import decode_param_value, encode_param_value

M = mavlink
HOME = (-35.363262, 149.165237, 584.0)
FRAME = load_airframe("f450")
ACCEPTED = M.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED
CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


class MemoryLink(Link):
    """The server's link without sockets: every frame sent is decoded into ``received``."""

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        self.stats = LinkStats()
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list[tuple[int, object]] = []
        self.texts: list[str] = []
        """Every STATUSTEXT sent, in order."""

    def filenos(self) -> list[int]:
        return []

    def flush(self) -> None:
        for i in self.fleet.dirty:
            for fr in self.fleet.outbox[i].frames:
                msgs, bad = parse_datagram(self.parser, fr)
                assert bad == 0
                self.received += [(i, m) for m in msgs]
                self.texts += [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
            self.fleet.outbox[i].frames.clear()
        self.fleet.dirty.clear()

    def close(self) -> None:
        pass


class Rig:
    """N PX4 vehicles (or the given autopilots) 10 m apart, a GCS (255/190) that sends
    heartbeats while ``beating``."""

    def __init__(self, n: int = 1, autopilots=None) -> None:
        pos = np.column_stack([np.arange(n) * 10.0, np.zeros(n), np.zeros(n)])
        self.world = World(FRAME, pos, np.full(n, np.pi / 2), rng=np.random.default_rng(0))
        self.ltp = LocalTangentPlane(*HOME)
        kinds = autopilots if autopilots is not None else [PX4] * n
        self.fleet = Fleet(self.world, self.ltp, list(range(1, n + 1)), autopilots=kinds)
        self.link = MemoryLink(self.fleet)
        self.server = Server(self.fleet, self.link)
        self.enc = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True
        self.beating = True
        self._next_beat = 0.0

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

    def texts(self) -> list[str]:
        return self.link.texts

    def set_mode(self, i: int, mode: Px4Mode) -> int:
        return self.command(i, M.MAV_CMD_DO_SET_MODE, CUSTOM, mode.main_mode, mode.sub_mode)

    def tick(self) -> None:
        if self.beating and self.t >= self._next_beat:
            self._next_beat = self.t + 1.0
            for i in range(self.fleet.n):
                self.send(i, self.enc.heartbeat_encode(M.MAV_TYPE_GCS, 8, 0, 0, 0))
        self.server.tick()

    def run(self, seconds: float, every=None) -> None:
        end = self.t + seconds
        while self.t < end - 1e-9:
            self.tick()
            if every is not None:
                every()

    def run_until(self, cond, timeout: float, every=None) -> float:
        end = self.t + timeout
        while self.t < end:
            self.tick()
            if every is not None:
                every()
            if cond():
                return self.t
        raise AssertionError(f"condition not met within {timeout} s (t = {self.t:.2f})")

    def heartbeat(self, i: int = 0):
        """The latest HEARTBEAT vehicle i sent (a fresh one: HEARTBEAT goes out at 1 Hz)."""
        self.link.received.clear()
        self.run_until(
            lambda: any(r == i and m.get_type() == "HEARTBEAT" for r, m in self.link.received),
            1.5,
        )
        return [m for r, m in self.link.received if r == i and m.get_type() == "HEARTBEAT"][-1]

    def mode_seen(self, i: int = 0) -> Px4Mode | None:
        hb = self.heartbeat(i)
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4
        return PX4_FAMILY.decode_mode(hb.custom_mode)

    def alt(self, i: int = 0) -> float:
        return float(self.world.position_enu[i, 2])

    def take_off(self, i: int = 0, rel_alt: float = 10.0) -> None:
        assert self.command(i, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
        nan = math.nan
        amsl = HOME[2] + rel_alt
        assert self.command(i, M.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, nan, nan, nan, amsl) == ACCEPTED
        self.run_until(lambda: self.fleet.states.px4_mode[i] == Px4Mode.AUTO_LOITER.custom_mode, 30)

    def setpoint_local(self, i: int, north: float, east: float, down: float) -> None:
        self.send(
            i,
            self.enc.set_position_target_local_ned_encode(
                0,
                i + 1,
                1,
                M.MAV_FRAME_LOCAL_NED,
                0x0DF8,
                north,
                east,
                down,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            ),
        )


def test_heartbeat_is_px4_and_boot_mode_is_hold():
    rig = Rig(1)
    hb = rig.heartbeat()
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4
    assert hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.base_mode & CUSTOM
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == M.MAV_STATE_STANDBY
    assert PX4_FAMILY.decode_mode(hb.custom_mode) is Px4Mode.AUTO_LOITER
    assert hb.custom_mode == (4 << 16) | (3 << 24)


@pytest.mark.parametrize(
    "mode",
    [Px4Mode.AUTO_LOITER, Px4Mode.AUTO_LAND, Px4Mode.AUTO_RTL, Px4Mode.OFFBOARD, Px4Mode.POSCTL],
)
def test_modes_decode_as_the_ground_station_reads_them(mode):
    # Disarmed, PX4 accepts every mode change (UserModeIntention::change).
    rig = Rig(1)
    assert rig.set_mode(0, mode) == ACCEPTED
    assert rig.mode_seen() is mode


def test_set_mode_message_and_unsupported_auto_sub_mode():
    rig = Rig(1)
    rig.link.received.clear()
    rig.send(0, rig.enc.set_mode_encode(1, CUSTOM, Px4Mode.AUTO_RTL.custom_mode))
    acks = [m for _, m in rig.link.received if m.get_type() == "COMMAND_ACK"]
    assert acks[-1].command == M.MAV_CMD_DO_SET_MODE and acks[-1].result == ACCEPTED
    assert rig.mode_seen() is Px4Mode.AUTO_RTL
    assert rig.command(0, M.MAV_CMD_DO_SET_MODE, CUSTOM, 4, 1) == TEMPORARILY_REJECTED
    assert "Unsupported auto mode" in rig.texts()
    # a command PX4's Commander does not take
    assert rig.command(0, M.MAV_CMD_DO_CHANGE_SPEED, 1, 5) == M.MAV_RESULT_UNSUPPORTED


def test_int32_param_round_trip_is_bytewise():
    rig = Rig(1)
    sent = encode_param_value(3, M.MAV_PARAM_TYPE_INT32, bytewise=True)
    assert sent != 3.0  # the integer's bytes, not its value (a denormal float)
    rig.link.received.clear()
    rig.send(0, rig.enc.param_set_encode(1, 1, b"NAV_DLL_ACT", sent, M.MAV_PARAM_TYPE_INT32))
    reply = [m for _, m in rig.link.received if m.get_type() == "PARAM_VALUE"][-1]
    assert reply.param_id == "NAV_DLL_ACT" and reply.param_type == M.MAV_PARAM_TYPE_INT32
    assert decode_param_value(reply.param_value, reply.param_type, bytewise=True) == 3
    assert rig.fleet.states.params["NAV_DLL_ACT"][0] == 3.0
    rig.link.received.clear()
    rig.send(0, rig.enc.param_request_read_encode(1, 1, b"COM_DL_LOSS_T", -1))
    reply = [m for _, m in rig.link.received if m.get_type() == "PARAM_VALUE"][-1]
    raw = struct.unpack("<i", struct.pack("<f", reply.param_value))[0]
    assert raw == 10  # PX4's default, bytewise
    # a float stays a float
    rig.send(0, rig.enc.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 7.5, M.MAV_PARAM_TYPE_REAL32))
    assert rig.fleet.states.params["MIS_TAKEOFF_ALT"][0] == 7.5
    # PX4's table, never ArduPilot's
    rig.link.received.clear()
    rig.send(0, rig.enc.param_request_list_encode(1, 1))
    names = {m.param_id for _, m in rig.link.received if m.get_type() == "PARAM_VALUE"}
    assert {"MAV_SYS_ID", "COM_OBL_RC_ACT", "RTL_RETURN_ALT", "MPC_XY_VEL_MAX"} <= names
    assert not names & {"SYSID_THISMAV", "FS_GCS_ENABLE", "WPNAV_SPEED", "RTL_ALT"}


def test_takeoff_enters_auto_takeoff_then_hold_at_the_asked_altitude():
    rig = Rig(1)
    assert rig.command(0, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert "Armed by external command" in rig.texts()
    nan = math.nan
    amsl = HOME[2] + 8.0
    assert rig.command(0, M.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, nan, nan, nan, amsl) == ACCEPTED
    assert rig.mode_seen() is Px4Mode.AUTO_TAKEOFF
    hb = rig.heartbeat()
    assert (
        hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.base_mode & M.MAV_MODE_FLAG_AUTO_ENABLED
    )
    t = rig.run_until(lambda: rig.mode_seen() is Px4Mode.AUTO_LOITER, 30)
    assert t < 20
    rig.run(3.0)
    assert rig.alt() == pytest.approx(8.0, abs=0.5)
    assert rig.mode_seen() is Px4Mode.AUTO_LOITER
    # take-off again while flying: accepted, already higher, holds
    lower = HOME[2] + 4.0
    assert rig.command(0, M.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, nan, nan, nan, lower) == ACCEPTED
    assert "Already higher than takeoff altitude" in rig.texts()
    rig.run(3.0)
    assert rig.alt() == pytest.approx(8.0, abs=0.5)


def test_takeoff_disarmed_waits_for_the_arm_and_uses_mis_takeoff_alt():
    rig = Rig(1)
    rig.fleet.set_param(0, "MIS_TAKEOFF_ALT", 6.0)
    nan = math.nan
    # PX4's Commander switches to AUTO.TAKEOFF; it does not arm.
    assert rig.command(0, M.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, nan, nan, nan, nan) == ACCEPTED
    rig.run(2.0)
    assert not rig.fleet.states.armed[0] and rig.alt() < 0.05
    assert rig.mode_seen() is Px4Mode.AUTO_TAKEOFF
    assert rig.command(0, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    rig.run_until(lambda: rig.mode_seen() is Px4Mode.AUTO_LOITER, 30)
    rig.run(2.0)
    assert rig.alt() == pytest.approx(6.0, abs=0.5)


def test_arming_refused_in_land_and_disarm_refused_in_the_air():
    rig = Rig(1)
    assert rig.set_mode(0, Px4Mode.AUTO_LAND) == ACCEPTED
    assert rig.command(0, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == TEMPORARILY_REJECTED
    assert any("not suitable for arming" in t for t in rig.texts())
    assert rig.set_mode(0, Px4Mode.AUTO_LOITER) == ACCEPTED
    rig.take_off(0, 5.0)
    assert rig.command(0, M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == TEMPORARILY_REJECTED
    assert "Disarming denied: not landed" in rig.texts()
    # armed, a manual mode cannot run without RC
    assert rig.set_mode(0, Px4Mode.POSCTL) == TEMPORARILY_REJECTED
    assert "Switching to Position is currently not possible" in rig.texts()


def test_preflight_auto_disarm_after_com_disarm_prflt():
    rig = Rig(1)
    assert rig.command(0, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    t0 = rig.t
    t = rig.run_until(lambda: not rig.fleet.states.armed[0], 15)
    assert t - t0 == pytest.approx(10.0, abs=0.1)  # COM_DISARM_PRFLT
    assert "Disarmed by auto preflight disarming" in rig.texts()


def test_offboard_refused_before_setpoints_accepted_after_and_left_on_loss():
    rig = Rig(1)
    rig.take_off(0, 10.0)
    assert rig.set_mode(0, Px4Mode.OFFBOARD) == TEMPORARILY_REJECTED
    assert "Switching to Offboard is currently not possible" in rig.texts()
    rig.fleet.set_param(0, "COM_OBL_RC_ACT", 5)  # Hold
    start = rig.world.position_enu[0].copy()
    north, east, up = start[1] + 5.0, start[0] + 3.0, 12.0
    last = [-1.0]

    def stream():  # 10 Hz
        if rig.t - last[0] >= 0.1 - 1e-9:
            last[0] = rig.t
            rig.setpoint_local(0, north, east, -up)

    rig.run(1.0, every=stream)
    assert rig.set_mode(0, Px4Mode.OFFBOARD) == ACCEPTED
    assert rig.mode_seen() is Px4Mode.OFFBOARD
    rig.run(10.0, every=stream)
    pos = rig.world.position_enu[0]
    assert np.hypot(pos[0] - east, pos[1] - north) < 0.5 and abs(pos[2] - up) < 0.5
    # the stream stops: COM_OF_LOSS_T (1 s) later, Hold
    stop = float(rig.fleet.states.px4_sp_last[0])  # the last setpoint
    t = rig.run_until(lambda: rig.fleet.states.px4_mode[0] != Px4Mode.OFFBOARD.custom_mode, 5)
    assert t - stop == pytest.approx(1.0, abs=0.02)
    assert rig.mode_seen() is Px4Mode.AUTO_LOITER
    assert "Offboard control signal lost" in rig.texts()
    assert "Failsafe activated: switching to Hold" in rig.texts()
    here = rig.world.position_enu[0].copy()
    rig.run(10.0)
    assert np.linalg.norm(rig.world.position_enu[0] - here) < 1.0
    assert np.hypot(here[0] - east, here[1] - north) < 1.0
    assert rig.mode_seen() is Px4Mode.AUTO_LOITER


def test_offboard_accepted_after_one_recent_setpoint_refused_after_a_stale_one():
    """offboardCheck.cpp: the signal is a setpoint less than COM_OF_LOSS_T (1 s) old, so
    one setpoint then DO_SET_MODE (what MAVSDK's Offboard plugin does) enters OFFBOARD."""
    rig = Rig(2)
    for i in (0, 1):
        rig.take_off(i, 10.0)
    here = rig.world.position_enu[0]
    rig.setpoint_local(0, here[1], here[0], -here[2])
    rig.run(0.2)
    assert rig.set_mode(0, Px4Mode.OFFBOARD) == ACCEPTED
    here = rig.world.position_enu[1]
    rig.setpoint_local(1, here[1], here[0], -here[2])
    rig.run(1.1)  # older than COM_OF_LOSS_T
    assert rig.set_mode(1, Px4Mode.OFFBOARD) == TEMPORARILY_REJECTED


def test_offboard_loss_default_action_is_return_without_rc():
    rig = Rig(1)
    rig.take_off(0, 10.0)
    last = [-1.0]

    def stream():
        if rig.t - last[0] >= 0.2 - 1e-9:
            last[0] = rig.t
            rig.setpoint_local(0, 20.0, 0.0, -10.0)

    rig.run(1.0, every=stream)
    assert rig.set_mode(0, Px4Mode.OFFBOARD) == ACCEPTED
    rig.run(3.0, every=stream)
    rig.run(1.5)
    assert rig.mode_seen() is Px4Mode.AUTO_RTL  # COM_OBL_RC_ACT 0, no RC: Return
    # the setpoints come back: the user still intends OFFBOARD
    rig.run(1.0, every=stream)
    assert rig.fleet.states.px4_mode[0] == Px4Mode.OFFBOARD.custom_mode
    assert "Failsafe cleared: back to Offboard" in rig.texts()


def test_datalink_loss_with_nav_dll_act_3_lands_and_disarms():
    rig = Rig(1)
    rig.send(
        0,
        rig.enc.param_set_encode(1, 1, b"NAV_DLL_ACT", encode_param_value(3, 6, bytewise=True), 6),
    )
    rig.take_off(0, 10.0)
    rig.beating = False
    quiet = rig.t
    t_lost = rig.run_until(lambda: bool(rig.fleet.states.failsafe_gcs[0]), 15)
    assert t_lost - quiet == pytest.approx(10.0, abs=1.1)  # COM_DL_LOSS_T, heartbeats at 1 Hz
    assert "Connection to ground station lost" in rig.texts()
    assert rig.mode_seen() is Px4Mode.AUTO_LOITER  # COM_FAIL_ACT_T of Hold first
    t_land = rig.run_until(lambda: rig.fleet.states.px4_mode[0] == Px4Mode.AUTO_LAND.custom_mode, 7)
    assert t_land - t_lost == pytest.approx(5.0, abs=0.1)
    t_down = rig.run_until(lambda: not rig.fleet.states.armed[0], 60)
    assert t_down - t_lost < 40.0
    assert rig.alt() < 0.1
    assert rig.fleet.states.landed_state[0] == LandedState.ON_GROUND
    assert "Disarmed by landing" in rig.texts()


def test_datalink_loss_disabled_by_default_keeps_holding():
    rig = Rig(1)
    rig.take_off(0, 6.0)
    rig.beating = False
    rig.run(15.0)
    assert rig.fleet.states.failsafe_gcs[0]
    assert rig.mode_seen() is Px4Mode.AUTO_LOITER and rig.fleet.states.armed[0]
    assert rig.alt() == pytest.approx(6.0, abs=0.5)


def test_rtl_climbs_returns_and_lands_at_home():
    rig = Rig(1)
    rig.fleet.set_param(0, "RTL_RETURN_ALT", 15.0)
    rig.fleet.set_param(0, "RTL_DESCEND_ALT", 8.0)
    rig.take_off(0, 5.0)
    home = rig.world.position_enu[0].copy()
    rig.fleet.world.setpoints.position_enu[0, :2] += (12.0, 0.0)  # move away in Hold
    rig.run(8.0)
    assert rig.command(0, M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACCEPTED
    assert rig.mode_seen() is Px4Mode.AUTO_RTL
    peak = [0.0]
    rig.run_until(
        lambda: not rig.fleet.states.armed[0],
        90,
        every=lambda: peak.__setitem__(0, max(peak[0], rig.alt())),
    )
    assert peak[0] == pytest.approx(15.0, abs=0.6)
    assert np.hypot(*(rig.world.position_enu[0, :2] - home[:2])) < 1.0


def test_mixed_fleet_in_process():
    rig = Rig(2, autopilots=[M.MAV_AUTOPILOT_ARDUPILOTMEGA, PX4])
    assert rig.heartbeat(0).autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert rig.heartbeat(1).autopilot == M.MAV_AUTOPILOT_PX4
    assert rig.fleet.set_param(0, "RTL_ALT", 2000) and not rig.fleet.set_param(
        0, "RTL_RETURN_ALT", 5
    )
    assert rig.fleet.set_param(1, "RTL_RETURN_ALT", 5) and not rig.fleet.set_param(
        1, "RTL_ALT", 500
    )


def test_mixed_process_reports_each_autopilot(sitl_factory):
    sitl = sitl_factory(4, "--autopilot-of", "3-4=px4")
    seen: dict[int, object] = {}
    conns = []
    try:
        for v in range(1, 5):
            conns.append(
                mavutil.mavlink_connection(
                    f"udpout:127.0.0.1:{sitl.port(v)}", source_system=255, source_component=190
                )
            )
        deadline = time.monotonic() + 15
        while len(seen) < 4 and time.monotonic() < deadline:
            for v, c in enumerate(conns, start=1):
                c.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                m = c.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
                if m is not None and m.get_srcSystem() == v:
                    seen[v] = m
    finally:
        for c in conns:
            c.close()
    assert sorted(seen) == [1, 2, 3, 4]
    assert [seen[v].autopilot for v in (1, 2)] == [M.MAV_AUTOPILOT_ARDUPILOTMEGA] * 2
    assert [seen[v].autopilot for v in (3, 4)] == [M.MAV_AUTOPILOT_PX4] * 2
    assert all(PX4_FAMILY.decode_mode(seen[v].custom_mode) is Px4Mode.AUTO_LOITER for v in (3, 4))


@pytest.fixture
def sitl_factory():
    yield from sitl_processes()
