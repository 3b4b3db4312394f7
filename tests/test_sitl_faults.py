"""Faults on a schedule in the bundled SITL (sitl/faults.py, ``python -m sitl --faults``).

Mostly in process: a :class:`Rig` runs the real server tick (``Server.tick``) over a
recording link, with a ground station that sends every vehicle its HEARTBEAT at 2 Hz of
simulated time through ``Fleet.handle``, as the wire would. Frames are kept as sent, with
the simulated time they left at, and decoded when a test asks. One test runs the CLI as a
process on loopback ports.
"""

from __future__ import annotations

import math
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import battery
from sitl.faults import (
    DRIFT_M_S,
    REBOOT_DEFAULT_S,
    Fault,
    FaultError,
    Faults,
    active,
    load,
    parse,
    vehicle_id,
)
from sitl.geodesy import LocalTangentPlane
from sitl.impair import ChannelSpec, Impairment
from sitl.modes import LandedState, Mode
from sitl.params import load_airframe
from sitl.server import Link, LinkStats, Server, SharedPort, VehiclePorts, parse_datagram
from sitl.telemetry import PHASE_SPREAD_S
from sitl.vehicle import Fleet
from sitl.world import Motors, World

M = mavlink
HOME = (-35.363262, 149.165237, 584.0)
FRAME = load_airframe("f450")
REPO = Path(__file__).resolve().parents[1]
PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED


class Wire(Link):
    """The server's link without sockets: every frame sent is kept, with its send time."""

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        self.stats = LinkStats()
        self.frames: list[tuple[float, int, bytes]] = []

    def filenos(self) -> list[int]:
        return []

    def flush(self) -> None:
        t = self.fleet.world.time_s
        for i in self.fleet.dirty:
            box = self.fleet.outbox[i].frames
            self.frames += [(t, i, fr) for fr in box]
            box.clear()
        self.fleet.dirty.clear()

    def close(self) -> None:
        pass


class Rig:
    """``n`` vehicles (system ids 1..n) 10 m apart in a row, with ``faults`` scheduled."""

    def __init__(self, n: int, faults: list[dict] | None = None, seed: int = 0) -> None:
        pos = np.column_stack([np.arange(n) * 10.0, np.zeros(n), np.zeros(n)])
        self.world = World(FRAME, pos, np.full(n, np.pi / 2), rng=np.random.default_rng(0))
        self.ltp = LocalTangentPlane(*HOME)
        self.fleet = Fleet(self.world, self.ltp, list(range(1, n + 1)))
        self.wire = Wire(self.fleet)
        self.server = Server(self.fleet, self.wire)
        self.lines: list[str] = []
        self.faults = None
        if faults:
            self.faults = Faults(
                parse({"fault": faults}), self.fleet, seed=seed, announce=self.lines.append
            )
        self.enc = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True
        self.gcs_alive = True
        self.truth: list[tuple[float, np.ndarray]] = []
        """(t, (N, 3) true positions) after every tick."""

    @property
    def t(self) -> float:
        return self.world.time_s

    @property
    def vs(self):
        return self.fleet.states

    def send(self, i: int, msg) -> None:
        """The ground station writes ``msg`` to vehicle i (row); replies go out at once."""
        msgs, _ = parse_datagram(self.parser, msg.pack(self.enc))
        for m in msgs:
            self.fleet.handle(i, m)
        self.wire.flush()

    def command(self, i: int, cmd: int, *p: float) -> int | None:
        """COMMAND_LONG to row i -> the result of its ACK (None: no ACK came back)."""
        p = list(p) + [0.0] * (7 - len(p))
        mark = len(self.wire.frames)
        self.send(i, self.enc.command_long_encode(i + 1, 1, cmd, 0, *p))
        acks = [m for _, m in self.msgs(i, "COMMAND_ACK", frames=self.wire.frames[mark:])]
        return acks[-1].result if acks else None

    def run(self, seconds: float, every=None) -> None:
        for _ in range(round(seconds / self.server.tick_s)):
            self.server.tick()
            self.truth.append((self.t, self.world.position_enu.copy()))
            k = round(self.t / self.server.tick_s)
            if self.gcs_alive and k % 50 == 0:  # the ground station's 2 Hz HEARTBEAT
                hb = self.enc.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                for i in range(self.fleet.n):
                    self.send(i, hb)
            if every is not None:
                every()

    def run_until(self, t_end: float, every=None) -> None:
        self.run(max(0.0, t_end - self.t), every)

    def take_off(self, rows, alt: float = 5.0) -> None:
        for i in rows:
            assert self.command(i, M.MAV_CMD_DO_SET_MODE, 1, Mode.GUIDED) == 0
            assert self.command(i, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
            assert self.command(i, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == 0
        end = self.t + 15.0
        while not all(self.vs.landed_state[i] == LandedState.IN_AIR for i in rows):
            assert self.t < end, "take-off did not complete"
            self.run(0.1)

    def msgs(self, i: int, mtype: str | None = None, t0=-math.inf, t1=math.inf, frames=None):
        """(send time, message) of row i in [t0, t1), of type ``mtype`` (any if None)."""
        out = []
        for t, row, fr in self.wire.frames if frames is None else frames:
            if row != i or not t0 <= t < t1:
                continue
            for m in parse_datagram(self.parser, fr)[0]:
                if mtype is None or m.get_type() == mtype:
                    out.append((t, m))
        return out

    def texts(self, i: int, t0=-math.inf, t1=math.inf) -> list[str]:
        return [m.text for _, m in self.msgs(i, "STATUSTEXT", t0, t1)]

    def sent_in(self, i: int, t0: float, t1: float) -> int:
        """Frames row i sent in [t0, t1) of simulated time."""
        return sum(1 for t, row, _ in self.wire.frames if row == i and t0 <= t < t1)

    def truth_at(self, t: float) -> np.ndarray:
        for tt, p in self.truth:
            if abs(tt - t) < 1e-6:
                return p
        raise AssertionError(f"no tick at {t}")

    def reported_enu(self, m) -> np.ndarray:
        """GLOBAL_POSITION_INT -> ENU (m) about the simulator's home."""
        return self.ltp.geodetic_to_enu(
            np.array([m.lat / 1e7]), np.array([m.lon / 1e7]), np.array([m.alt / 1e3])
        )[0]


def first_at_or_after(t: float) -> float:
    """s: the first 10 ms tick at or after simulated time t."""
    return math.ceil(t / 0.01 - 1e-6) * 0.01


# ---- the schedule ------------------------------------------------------------------------


def test_schedule_parses_the_documented_schema_and_is_pure():
    data = {
        "fault": [
            {"kind": "link_down", "vehicles": [3, 4], "at": 20.0, "duration": 10.0},
            {"kind": "link_down", "vehicles": [1], "at": 5, "direction": "down"},
            {"kind": "motor", "vehicles": [2], "at": 1.0, "motor": 3},
            {"kind": "battery", "vehicles": [2, 2], "at": 1.0, "drop_v": 1.0},
            {"kind": "battery", "vehicles": [1], "at": 2.0, "drain": 5.0, "duration": 3.0},
            {"kind": "gps_loss", "vehicles": [1], "at": 0.0, "duration": 4.5},
            {"kind": "reboot", "vehicles": [1], "at": 30.0},
            {"kind": "refuse_arm", "vehicles": [1], "at": 0, "text": "PreArm: Hardware safety"},
        ]
    }
    f = parse(data)
    assert [x.index for x in f] == list(range(1, 9))
    assert f[0] == Fault(1, "link_down", (3, 4), 20.0, 10.0, direction="both")
    assert f[1].direction == "down" and f[1].duration_s is None and f[1].end_s == math.inf
    assert (f[1].cuts_up, f[1].cuts_down) == (False, True)
    assert (f[0].cuts_up, f[0].cuts_down) == (True, True)
    assert f[2].motor == 3 and f[3].vehicles == (2,) and f[3].drop_v == 1.0
    assert f[4].drain == 5.0 and f[4].end_s == 5.0
    assert f[6].duration_s == REBOOT_DEFAULT_S == 5.0  # a reboot's silence defaults to 5 s
    assert (f[6].cuts_up, f[6].cuts_down) == (True, True)
    assert f[7].text == "PreArm: Hardware safety"
    # active(t): started at or before t, not yet ended at t
    assert [x.index for x in active(f, 0.0)] == [6, 8]
    assert [x.index for x in active(f, 2.0)] == [3, 4, 5, 6, 8]
    assert [x.index for x in active(f, 4.5)] == [3, 4, 5, 8]  # gps_loss ended at 4.5
    assert [x.index for x in active(f, 5.0)] == [2, 3, 4, 8]  # drain ended, link_down 2 began
    assert [x.index for x in active(f, 29.99)] == [1, 2, 3, 4, 8]
    assert [x.index for x in active(f, 30.0)] == [2, 3, 4, 7, 8]  # link_down 1 ended at 30
    assert [x.index for x in active(f, 35.0)] == [2, 3, 4, 8]  # the reboot lasted 5 s


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"kind": "meteor", "vehicles": [1], "at": 1}, "fault 1: kind: 'meteor' is not one of"),
        ({"kind": "motor", "vehicles": [1], "at": 1, "speed": 2}, "fault 1: speed: unknown key"),
        ({"kind": "motor", "vehicles": [1]}, "fault 1: at: missing"),
        ({"kind": "motor", "at": 1}, "fault 1: vehicles: missing"),
        ({"kind": "motor", "vehicles": [0], "at": 1}, "fault 1: vehicles: 0 is not a system id"),
        ({"kind": "motor", "vehicles": 3, "at": 1}, "fault 1: vehicles: must be a list"),
        ({"kind": "motor", "vehicles": [1], "at": -1}, "fault 1: at: -1 is before the start"),
        ({"kind": "motor", "vehicles": [1], "at": "soon"}, "fault 1: at: 'soon' is not a number"),
        ({"kind": "motor", "vehicles": [1], "at": 1, "duration": 0}, "fault 1: duration: 0"),
        ({"kind": "motor", "vehicles": [1], "at": 1, "direction": "up"}, "fault 1: direction: "),
        ({"kind": "link_down", "vehicles": [1], "at": 1, "direction": "up!"}, "fault 1: direction"),
        ({"kind": "battery", "vehicles": [1], "at": 1}, "fault 1: drop_v: give one of"),
        ({"kind": "battery", "vehicles": [1], "at": 1, "drop_v": 1, "drain": 2}, "fault 1: drain"),
        ({"kind": "battery", "vehicles": [1], "at": 1, "drain": -2}, "fault 1: drain: -2 must"),
        ({"kind": "refuse_arm", "vehicles": [1], "at": 1, "text": "x" * 51}, "fault 1: text"),
    ],
)
def test_a_bad_fault_is_named_by_its_index_and_key(table, message):
    with pytest.raises(FaultError) as exc:
        parse({"fault": [{"kind": "gps_loss", "vehicles": [1], "at": 0}, table]})
    assert str(exc.value).startswith(message.replace("fault 1", "fault 2"))
    assert "\n" not in str(exc.value)


def test_a_bad_file_names_the_file(tmp_path):
    missing = tmp_path / "none.toml"
    with pytest.raises(FaultError, match=rf"^{missing}: No such file or directory$"):
        load(missing)
    bad = tmp_path / "bad.toml"
    bad.write_text("[[fault]]\nkind = \n")
    with pytest.raises(FaultError, match=rf"^{bad}: not TOML: .*line 2"):
        load(bad)
    other = tmp_path / "other.toml"
    other.write_text('[[faults]]\nkind = "motor"\n')
    with pytest.raises(FaultError, match=rf"^{other}: faults: unknown key"):
        load(other)
    good = tmp_path / "good.toml"
    good.write_text('[[fault]]\nkind = "motor"\nvehicles = [1]\nat = 2.5\nmotor = 2\n')
    assert load(good) == (Fault(1, "motor", (1,), 2.5, None, motor=2),)
    fleet = Rig(2).fleet
    reboot = parse({"fault": [{"kind": "reboot", "vehicles": [2, 3], "at": 1}]})
    with pytest.raises(FaultError, match=r"^F: fault 1: vehicles: no vehicle has system id 3 "):
        Faults(reboot, fleet, source="F")
    motor = parse({"fault": [{"kind": "motor", "vehicles": [1], "at": 1, "motor": 5}]})
    with pytest.raises(FaultError, match=r"^fault 1: motor: 5: the f450 has motors 1-4$"):
        Faults(motor, fleet)


def test_past_250_vehicles_a_fault_names_them_as_the_ground_station_does():
    # vehicle i (0-based) is system id i % 250 + 1 on network i // 250: id network*256 + sysid
    n = 260
    pos = np.column_stack([np.arange(n) * 3.0, np.zeros(n), np.zeros(n)])
    fleet = Fleet(World(FRAME, pos), LocalTangentPlane(*HOME), [i % 250 + 1 for i in range(n)])
    assert [vehicle_id(i, s) for i, s in enumerate(fleet.sysids)][248:253] == [
        249,
        250,
        257,
        258,
        259,
    ]
    f = Faults(parse({"fault": [{"kind": "reboot", "vehicles": [3, 259], "at": 1}]}), fleet)
    assert [r.tolist() for r in f.rows] == [[2, 252]]
    with pytest.raises(FaultError, match=r"system id 276 \(system ids 1-250,257-266\)$"):
        Faults(parse({"fault": [{"kind": "reboot", "vehicles": [276], "at": 1}]}), fleet)


def test_faults_start_and_end_at_the_first_tick_at_or_after_their_time_and_add_up():
    rig = Rig(2)
    schedule = [
        {"kind": "link_down", "vehicles": [2], "at": 1.234, "duration": 1.0, "direction": "up"},
        {"kind": "link_down", "vehicles": [2], "at": 1.5, "duration": 1.5, "direction": "down"},
        {"kind": "gps_loss", "vehicles": [1, 2], "at": 0.5, "duration": 2.0},
    ]
    faults = Faults(parse({"fault": schedule}), rig.fleet, seed=7, announce=rig.lines.append)
    fleet = rig.fleet
    cut: dict[float, tuple[bool, bool]] = {}
    for k in range(400):  # the schedule alone, tick by tick (no physics)
        t = k * 0.01
        faults.tick(t)
        cut[round(t, 2)] = (1 in fleet.deaf, fleet.outbox[1].muted)
    assert cut[1.23] == (False, False) and cut[1.24] == (True, False)  # 1.234 -> 1.24
    assert cut[1.5] == (True, True)  # the two overlap: cut both ways
    assert cut[2.23] == (True, True) and cut[2.24] == (False, True)  # 2.234 -> 2.24
    assert cut[2.99] == (False, True) and cut[3.0] == (False, False)
    assert not (0 in fleet.deaf or fleet.outbox[0].muted)
    assert rig.lines == [
        "fault 3 gps_loss vehicles 1-2 at 0.50 s (for 2 s)",
        "fault 1 link_down vehicles 2 at 1.24 s (for 1 s, direction up)",
        "fault 2 link_down vehicles 2 at 1.50 s (for 1.5 s, direction down)",
        "fault 1 link_down vehicles 2 ended at 2.24 s",
        "fault 3 gps_loss vehicles 1-2 ended at 2.50 s",
        "fault 2 link_down vehicles 2 ended at 3.00 s",
    ]

    # The dead-reckoning error's direction is fixed per vehicle and drawn from the seed.
    def directions(seed: int) -> np.ndarray:
        r = Rig(2)
        f = Faults(parse({"fault": [schedule[2]]}), r.fleet, seed=seed)
        f.tick(0.5)
        f.tick(1.5)
        d = r.fleet.telemetry.drift_enu[:, :2]
        np.testing.assert_allclose(np.hypot(*d.T), DRIFT_M_S * 1.0)
        return d / np.hypot(*d.T)[:, None]

    a, b, c = directions(7), directions(7), directions(8)
    np.testing.assert_array_equal(a, b)
    assert np.degrees(np.arccos(np.clip((a * c).sum(axis=1), -1, 1))).min() > 1.0
    assert np.degrees(np.arccos(np.clip(a[0] @ a[1], -1, 1))) > 1.0  # per vehicle


# ---- link_down -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def link_run() -> Rig:
    """Three vehicles hovering at 5 m with FS_GCS_ENABLE 5 (LAND): vehicle 2's link down
    both ways from 4 s for 8 s, vehicle 3's down only (vehicle -> ground) over the same
    window; vehicle 3 is told to LAND at 6 s. Runs to 14 s."""
    rig = Rig(
        3,
        [
            {"kind": "link_down", "vehicles": [2], "at": 4.0, "duration": 8.0},
            {"kind": "link_down", "vehicles": [3], "at": 4.0, "duration": 8.0, "direction": "down"},
        ],
    )
    for i in range(3):
        assert rig.fleet.set_param(i, "FS_GCS_ENABLE", 5)
    rig.take_off([0, 1, 2])
    assert rig.t < 4.0
    rig.modes: list[tuple[float, int]] = []
    rig.run_until(6.0, lambda: rig.modes.append((rig.t, int(rig.vs.mode[1]))))
    rig.rx_before = rig.fleet.counters["rx_messages"].copy()
    rig.land_result = rig.command(2, M.MAV_CMD_NAV_LAND)
    rig.z_land = rig.world.position_enu[2, 2]
    rig.run_until(11.99, lambda: rig.modes.append((rig.t, int(rig.vs.mode[1]))))
    rig.rx_window = rig.fleet.counters["rx_messages"] - rig.rx_before
    rig.z_end = rig.world.position_enu[2, 2]
    rig.run_until(14.0, lambda: rig.modes.append((rig.t, int(rig.vs.mode[1]))))
    return rig


def test_link_down_both_ways_silences_the_vehicle_and_its_gcs_failsafe_lands_it(link_run):
    rig = link_run
    # Nothing from vehicle 2 in [4, 12); frames again from the tick at 12 s.
    assert rig.sent_in(1, 3.0, 4.0) > 15
    assert rig.sent_in(1, 4.0, 12.0) == 0
    # (at vehicle 2's stream phase: within one phase spread of the tick)
    first = min(t for t, row, _ in rig.wire.frames if row == 1 and t >= 4.0)
    assert 12.0 - 1e-9 <= first < 12.0 + PHASE_SPREAD_S
    assert len(rig.msgs(1, "GLOBAL_POSITION_INT", 12.0, 14.0)) == 8  # 4 Hz again
    # Vehicle 1 (no fault) sent throughout: GLOBAL_POSITION_INT at 4 Hz.
    assert len(rig.msgs(0, "GLOBAL_POSITION_INT", 4.0, 12.0)) == 32
    # Nothing reached it either: 11 heartbeats (6.5 ... 11.5 s) to each, none counted.
    assert rig.rx_window[1] == 0 and rig.rx_window[0] == 11
    # Its GCS failsafe: silent > FS_GCS_TIMEOUT (5 s) since the last heartbeat that got
    # through (3.5 s), at the next 3 Hz check: LAND at 8.67 s, while still cut off.
    t_land = next(t for t, mode in rig.modes if mode == Mode.LAND)
    assert t_land == pytest.approx(first_at_or_after(26 / 3), abs=1e-6)
    assert 8.5 < t_land < 12.0
    assert rig.vs.mode[0] == Mode.GUIDED  # vehicle 1 heard its ground station all along
    hb = rig.msgs(1, "HEARTBEAT", 12.0, 12.5)[0][1]
    assert hb.custom_mode == Mode.LAND and hb.base_mode & ARMED
    assert rig.texts(1, 12.0, 14.0).count("GCS Failsafe Cleared") == 1  # heard again
    assert rig.lines[0] == "fault 1 link_down vehicles 2 at 4.00 s (for 8 s, direction both)"
    assert "fault 1 link_down vehicles 2 ended at 12.00 s" in rig.lines


def test_link_down_one_way_the_vehicle_still_obeys_commands(link_run):
    rig = link_run
    assert rig.sent_in(2, 4.0, 12.0) == 0  # no telemetry, no COMMAND_ACK
    assert rig.land_result is None
    assert rig.rx_window[2] == 11 + 1  # the heartbeats and the NAV_LAND arrived
    assert not rig.vs.failsafe_gcs[2]  # it heard its ground station throughout
    # It landed as told: LAND at once (no failsafe pause), down at 0.5 m/s below 10 m.
    assert rig.z_land - rig.z_end == pytest.approx(0.5 * 6.0, abs=0.3)
    hb = rig.msgs(2, "HEARTBEAT", 12.0, 13.0)[0][1]
    assert hb.custom_mode == Mode.LAND


@pytest.mark.parametrize("transport", ["vehicle ports", "shared port"])
def test_link_down_cuts_every_transport_even_what_is_in_flight(transport):
    """Over real loopback UDP with 200 ms of latency both ways: vehicle 2's link down both
    ways over [1, 2) s. What it sent just before is still in the air and is lost too; what
    was sent to it just before arrives into the cut and is dropped, and what was sent to it
    during the cut is lost even where it would arrive after."""
    n = 2
    pos = np.column_stack([np.arange(n) * 10.0, np.zeros(n), np.zeros(n)])
    world = World(FRAME, pos, np.full(n, np.pi / 2), rng=np.random.default_rng(0))
    fleet = Fleet(world, LocalTangentPlane(*HOME), [1, 2])
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.setblocking(False)
    if transport == "vehicle ports":
        link = VehiclePorts(fleet, "127.0.0.1", _free_udp_ports(n))
        addresses = [s.getsockname() for s in link.socks]
    else:
        link = SharedPort(fleet, f"udpout:127.0.0.1:{gcs.getsockname()[1]}")
        addresses = [("127.0.0.1", link.sock.getsockname()[1])] * n
    late = ChannelSpec(latency_ms=200.0)
    link.impair = Impairment.build([late] * n, [late] * n, seed=0)
    Faults(parse({"fault": [{"kind": "link_down", "vehicles": [2], "at": 1.0, "duration": 1.0}]}),
           fleet)  # fmt: skip
    server = Server(fleet, link)
    enc = M.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = M.MAVLink(None)
    heard: list[tuple[float, int]] = []  # (simulated time, system id) of each frame received
    rx: dict[float, np.ndarray] = {}
    try:
        for k in range(1, 301):
            server.tick()
            t = round(k * 0.01, 2)
            if k % 10 == 0:  # a heartbeat to each vehicle every 0.1 s
                for i, address in enumerate(addresses):
                    hb = enc.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                    gcs.sendto(hb.pack(enc), address)
                    if transport == "shared port" and i == 0:
                        break  # one datagram reaches both behind the shared port
            time.sleep(0.001)
            for fd in link.filenos():
                link.read(fd)
            rx[t] = fleet.counters["rx_messages"].copy()
            while True:
                try:
                    data = gcs.recv(65535)
                except BlockingIOError:
                    break
                msgs, _ = parse_datagram(parser, data)
                heard += [(t, m.get_srcSystem()) for m in msgs]
    finally:
        link.close()
        gcs.close()
    times = {sysid: [t for t, s in heard if s == sysid] for sysid in (1, 2)}
    assert [t for t in times[2] if 0.9 <= t < 1.0]  # it talked until the cut...
    assert not [t for t in times[2] if 1.0 <= t < 2.2]  # ...and none was still on its way
    assert min(t for t in times[2] if t >= 1.0) == pytest.approx(2.2, abs=0.015)
    assert len([t for t in times[1] if 1.0 <= t < 2.2]) > 10  # vehicle 1 talked throughout
    # heartbeats sent from 0.8 s arrive from 1.0 s: none counted by vehicle 2 until 2.2 s
    assert rx[2.19][1] == rx[1.0][1] and rx[2.19][0] > rx[1.0][0] + 8
    assert rx[2.5][1] > rx[2.19][1]


# ---- motor -----------------------------------------------------------------------------------


def test_a_motor_failure_makes_the_vehicle_fall_crash_and_disarm():
    rig = Rig(2, [{"kind": "motor", "vehicles": [1], "at": 4.0, "motor": 1}])
    rig.take_off([0, 1])
    rig.run_until(4.0)
    z0 = rig.world.position_enu[0, 2]
    lowest_vz = []
    rig.run(5.0, lambda: lowest_vz.append(rig.world.velocity_enu[0, 2]))
    crash = [(t, m) for t, m in rig.msgs(0, "STATUSTEXT") if m.text == "Crash: Disarming"]
    assert len(crash) == 1 and crash[0][1].severity == M.MAV_SEVERITY_EMERGENCY
    t_crash = crash[0][0]
    # From ~5 m it falls, far faster than any landing: down within 2 s of the failure.
    assert z0 == pytest.approx(5.0, abs=0.2)
    assert 4.0 < t_crash < 6.0
    assert min(lowest_vz) < -4.0
    # At rest on the ground, disarmed, motors off; its HEARTBEAT says so.
    assert not rig.vs.armed[0] and rig.world.motors[0] == Motors.OFF
    assert rig.world.position_enu[0, 2] == 0.0 and np.linalg.norm(rig.world.velocity_enu[0]) == 0
    hb = rig.msgs(0, "HEARTBEAT", 8.0, 9.0)[-1][1]
    assert not hb.base_mode & ARMED
    state = rig.msgs(0, "EXTENDED_SYS_STATE", 8.0, 9.0)[-1][1]
    assert state.landed_state == LandedState.ON_GROUND
    assert rig.world.position_enu[1, 2] == pytest.approx(5.0, abs=0.2)  # the other flies on
    assert rig.vs.armed[1]


# ---- battery ---------------------------------------------------------------------------------


def test_battery_drop_and_fast_drain_and_the_battery_failsafe():
    rig = Rig(
        3,
        [
            {"kind": "battery", "vehicles": [2], "at": 4.0, "drop_v": 1.0},
            {"kind": "battery", "vehicles": [3], "at": 4.0, "drain": 50.0},
        ],
    )
    for i in range(3):
        for name, value in (
            ("BATT_LOW_VOLT", 11.8),  # vehicle 2 is below it after its 1 V drop
            ("BATT_LOW_TIMER", 2),
            ("BATT_FS_LOW_ACT", 2),  # RTL
            ("BATT_FS_CRT_ACT", 1),  # LAND
        ):
            assert rig.fleet.set_param(i, name, value)
    for i in (0, 2):  # vehicle 3, draining x50, goes under these; vehicle 1 does not
        assert rig.fleet.set_param(i, "BATT_LOW_MAH", 4700)
        assert rig.fleet.set_param(i, "BATT_CRT_MAH", 4500)
    rig.take_off([0, 1, 2])
    rig.run_until(4.0)
    used0 = rig.vs.battery_used_mah.copy()
    rig.run_until(4.01)
    # The drop: 1 V off the pack's voltage and the matching charge, 1/2.1 of 5000 mAh.
    v = battery.voltage(rig.vs)
    assert v[1] - v[0] == pytest.approx(-1.0, abs=0.01)
    taken = rig.vs.battery_used_mah[1] - rig.vs.battery_used_mah[0]
    assert taken == pytest.approx(5000.0 / 2.1, rel=0.002)
    rig.run_until(6.0)
    # The drain: 50 times the charge of the same hover current.
    rate = (rig.vs.battery_used_mah - used0) / 2.0
    assert rate[2] / rate[0] == pytest.approx(50.0, rel=0.02)
    status = {i: rig.msgs(i, "BATTERY_STATUS", 4.5, 6.0)[-1] for i in range(3)}
    mv = {i: m.voltages[0] for i, (_, m) in status.items()}
    assert mv[1] - mv[0] == pytest.approx(-1000, abs=15)
    assert status[1][1].battery_remaining == status[0][1].battery_remaining - 48
    assert status[1][1].current_consumed - status[0][1].current_consumed == pytest.approx(
        2381, abs=5
    )
    rig.run_until(10.0)
    # Vehicle 2: below BATT_LOW_VOLT since 4 s, for more than BATT_LOW_TIMER (2 s), at the
    # 10 Hz check: "low", RTL.
    texts = rig.msgs(1, "STATUSTEXT", 4.0, 10.0)
    low = [(t, m.text) for t, m in texts if m.text.startswith("Battery 1 is low")]
    assert len(low) == 1 and low[0][0] == pytest.approx(6.1, abs=0.011)
    assert low[0][1].startswith("Battery 1 is low 11.4") and low[0][1].endswith(" mAh")
    assert "Battery Failsafe" in [m.text for _, m in texts]
    assert rig.vs.mode[1] == Mode.RTL
    # Vehicle 3: under BATT_LOW_MAH (no timer): RTL, then under BATT_CRT_MAH: LAND.
    t3 = [(t, m.text) for t, m in rig.msgs(2, "STATUSTEXT", 4.0, 10.0)]
    t_low = next(t for t, x in t3 if x.startswith("Battery 1 is low"))
    t_crit = next(t for t, x in t3 if x.startswith("Battery 1 is critical"))
    assert 4.0 < t_low < t_crit < 10.0
    assert rig.vs.mode[2] == Mode.LAND
    assert rig.msgs(2, "BATTERY_STATUS", 9.0, 10.0)[-1][1].charge_state == (
        M.MAV_BATTERY_CHARGE_STATE_CRITICAL
    )
    assert rig.msgs(1, "BATTERY_STATUS", 9.0, 10.0)[-1][1].charge_state == (
        M.MAV_BATTERY_CHARGE_STATE_LOW
    )
    sys_status = rig.msgs(1, "SYS_STATUS", 9.0, 10.0)[-1][1]
    assert not sys_status.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_BATTERY
    # Vehicle 1, with the same settings and no fault: nothing.
    assert rig.vs.mode[0] == Mode.GUIDED and rig.vs.battery_failsafe[0] == 0
    assert rig.msgs(0, "BATTERY_STATUS", 9.0, 10.0)[-1][1].charge_state == (
        M.MAV_BATTERY_CHARGE_STATE_OK
    )


# ---- gps_loss --------------------------------------------------------------------------------


def test_gps_loss_dead_reckons_away_lands_by_the_ekf_failsafe_and_recovers():
    rig = Rig(2, [{"kind": "gps_loss", "vehicles": [2], "at": 4.0, "duration": 4.0}], seed=3)
    rig.take_off([0, 1])
    modes = []
    rig.run_until(9.0, lambda: modes.append((rig.t, int(rig.vs.mode[1]))))
    # No fix in [4, 8): fix type 0, no satellites; a 3D fix with 10 again from 8 s.
    raw = rig.msgs(1, "GPS_RAW_INT", 4.0, 9.0)
    assert {(m.fix_type, m.satellites_visible) for t, m in raw if t < 8.0} == {(0, 0)}
    assert {(m.fix_type, m.satellites_visible) for t, m in raw if t >= 8.0} == {(3, 10)}
    # GLOBAL_POSITION_INT keeps coming and drifts from the truth at 0.5 m/s, one way.
    errors = []
    for t, m in rig.msgs(1, "GLOBAL_POSITION_INT", 4.0, 9.0):
        errors.append((t, (rig.reported_enu(m) - rig.truth_at(t)[1])[:2]))
    during = [(t, e) for t, e in errors if t < 8.0]
    assert len(during) == 16
    for t, e in during:
        assert np.hypot(*e) == pytest.approx(DRIFT_M_S * (t - 4.0), abs=0.03)
    unit = [e / np.hypot(*e) for t, e in during if t > 5.0]
    assert min(float(u @ unit[0]) for u in unit) > math.cos(math.radians(1.0))
    assert max(np.hypot(*e) for t, e in errors if t >= 8.0) < 0.03  # back on the truth
    # The other vehicle's report never moved from its truth.
    for t, m in rig.msgs(0, "GLOBAL_POSITION_INT", 4.0, 9.0):
        assert np.hypot(*(rig.reported_enu(m) - rig.truth_at(t)[0])[:2]) < 0.03
    # EKF failsafe 1 s after the fix went: LAND (with ArduCopter's texts).
    t_land = next(t for t, mode in modes if mode == Mode.LAND)
    assert t_land == pytest.approx(5.0, abs=1e-6)
    texts = rig.texts(1, 4.0, 9.0)
    assert texts[:2] == ["EKF variance", "EKF Failsafe: changed to LAND Mode"]
    assert "EKF Failsafe Cleared" in texts
    assert rig.vs.mode[1] == Mode.LAND and rig.vs.mode[0] == Mode.GUIDED


# ---- reboot ----------------------------------------------------------------------------------


def test_a_reboot_is_silence_then_a_fresh_vehicle_on_the_ground():
    rig = Rig(2, [{"kind": "reboot", "vehicles": [2], "at": 4.0, "duration": 3.0}])
    assert rig.fleet.set_param(1, "WPNAV_SPEED", 700.0)
    set_interval = M.MAV_CMD_SET_MESSAGE_INTERVAL
    assert rig.command(1, set_interval, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100000) == 0
    rig.take_off([0, 1])
    rig.run_until(6.99)
    assert rig.sent_in(1, 4.0, 7.0) == 0  # silent both ways
    assert rig.world.position_enu[1, 2] == 0.0  # unpowered, it fell
    rig.run_until(9.0)
    # (at vehicle 2's stream phase: within one phase spread of the tick)
    first = min(t for t, row, _ in rig.wire.frames if row == 1 and t >= 4.0)
    assert 7.0 - 1e-9 <= first < 7.0 + PHASE_SPREAD_S
    hb = rig.msgs(1, "HEARTBEAT", 7.0, 9.0)[0][1]
    assert not hb.base_mode & ARMED and hb.custom_mode == Mode.STABILIZE
    assert hb.system_status == M.MAV_STATE_STANDBY
    first = rig.msgs(1, "GLOBAL_POSITION_INT", 7.0, 9.0)[0][1]
    other = rig.msgs(0, "GLOBAL_POSITION_INT", 7.0, 9.0)[0][1]
    assert first.time_boot_ms == 0 and other.time_boot_ms == 7000  # its clock restarted
    assert abs(first.relative_alt) < 50  # mm: on the ground (home is where it booted)
    assert rig.msgs(1, "HOME_POSITION", 7.0, 7.01)  # a fresh vehicle's home at once
    # Streams at a fresh vehicle's defaults (4 Hz, not the 10 Hz set before); parameters kept.
    assert len(rig.msgs(1, "GLOBAL_POSITION_INT", 2.0, 4.0)) == 20
    assert len(rig.msgs(1, "GLOBAL_POSITION_INT", 7.0, 9.0)) == 8
    mark = len(rig.wire.frames)
    rig.send(1, rig.enc.param_request_read_encode(2, 1, b"WPNAV_SPEED", -1))
    assert rig.msgs(1, "PARAM_VALUE", frames=rig.wire.frames[mark:])[0][1].param_value == 700.0
    assert not rig.vs.armed[1] and rig.vs.landed_state[1] == LandedState.ON_GROUND
    assert rig.vs.mode[0] == Mode.GUIDED and rig.vs.armed[0]  # the other flies on
    assert rig.lines == [
        "fault 1 reboot vehicles 2 at 4.00 s (silent for 3 s, then booted)",
        "fault 1 reboot vehicles 2 ended at 7.00 s: booted",
    ]


# ---- refuse_arm ------------------------------------------------------------------------------


def test_refuse_arm_fails_the_pre_arm_check_with_its_text_for_the_window():
    text = "PreArm: Compass not calibrated"
    rig = Rig(1, [{"kind": "refuse_arm", "vehicles": [1], "at": 1.0, "duration": 2.0}])
    assert rig.command(0, M.MAV_CMD_DO_SET_MODE, 1, Mode.GUIDED) == 0
    rig.run_until(1.5)
    assert rig.msgs(0, "SYS_STATUS", 0.0, 1.0)[-1][1].onboard_control_sensors_health & PREARM
    assert not rig.msgs(0, "SYS_STATUS", 1.0, 1.5)[-1][1].onboard_control_sensors_health & PREARM
    mark = len(rig.wire.frames)
    assert rig.command(0, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    replies = [
        (m.get_type(), getattr(m, "text", None))
        for _, m in rig.msgs(0, frames=rig.wire.frames[mark:])
        if m.get_type() in ("STATUSTEXT", "COMMAND_ACK")
    ]
    assert replies == [("STATUSTEXT", text), ("COMMAND_ACK", None)]  # the text, then FAILED
    assert not rig.vs.armed[0]
    rig.run_until(3.5)
    assert rig.msgs(0, "SYS_STATUS", 3.0, 3.5)[-1][1].onboard_control_sensors_health & PREARM
    assert rig.command(0, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert rig.vs.armed[0]


# ---- the command line ------------------------------------------------------------------------


def _free_udp_ports(count: int) -> int:
    """A base port with ``count`` consecutive free UDP ports on 127.0.0.1."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + count > 65535:
            continue
        socks = []
        try:
            for p in range(base, base + count):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(t)
                t.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError("no free UDP ports")


class Sitl:
    """``python -m sitl ARGS`` with its stdout lines read as they come; always ended."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl", *args],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def wait_line(self, cond, timeout: float = 30.0) -> str | None:
        """The first stdout line with ``cond`` (None: the output ended or timed out)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is None:
                return None
            self.seen.append(line)
            if cond(line):
                return line
        return None

    def stop(self) -> int:
        """SIGINT, then its exit code (killed after 15 s); the rest of stdout into seen."""
        try:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGINT)
            return self.proc.wait(timeout=15)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(timeout=10)
            self.wait_line(lambda line: False, timeout=5.0)


@pytest.mark.slow
def test_the_cli_prints_each_fault_as_it_starts_and_ends_and_refuses_a_bad_file(tmp_path):
    schedule = tmp_path / "faults.toml"
    schedule.write_text(
        '[[fault]]\nkind = "link_down"\nvehicles = [2]\nat = 0.5\nduration = 1.0\n'
        'direction = "up"\n\n'
        '[[fault]]\nkind = "refuse_arm"\nvehicles = [1, 2]\nat = 1.0\n'
    )
    for _attempt in range(3):
        base = _free_udp_ports(2)
        sim = Sitl(
            "--count", "2", "--base-port", str(base), "--speedup", "4", "--faults", str(schedule)
        )  # fmt: skip
        ready = sim.wait_line(lambda line: "ready" in line)
        # the end line arrives while the simulator still runs: flushed as it happens
        ended = ready and sim.wait_line(lambda line: "ended at" in line, timeout=15.0)
        running = sim.proc.poll() is None
        code = sim.stop()
        if ready is None and "cannot listen" in sim.proc.stderr.read():
            continue  # a port was taken in the meantime: try others
        break
    else:
        raise AssertionError("no free ports for the simulator")
    assert ended and running and code == 0
    seen = sim.seen
    assert f"sitl: faults: 2 scheduled from {schedule}" in seen
    faults = [x for x in seen if x.startswith("sitl: fault ")]
    assert faults == [
        "sitl: fault 1 link_down vehicles 2 at 0.50 s (for 1 s, direction up)",
        'sitl: fault 2 refuse_arm vehicles 1-2 at 1.00 s (for good, "PreArm: Compass not '
        'calibrated")',
        "sitl: fault 1 link_down vehicles 2 ended at 1.50 s",
    ]
    assert seen.index(faults[0]) > seen.index(ready)
    assert "sitl: faults: 2 of 2 started, 1 ended" in seen  # the exit summary

    bad = tmp_path / "bad.toml"
    bad.write_text('[[fault]]\nkind = "motor"\nvehicles = [1]\nat = 1.0\nmotr = 2\n')
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('[[fault]]\nkind = "motor"\nvehicles = [1, 3]\nat = 1.0\n')
    missing = tmp_path / "none.toml"
    for path, message in (
        (bad, f"sitl: error: --faults {bad}: fault 1: motr: unknown key"),
        (wrong, f"sitl: error: --faults {wrong}: fault 1: vehicles: no vehicle has system id 3"),
        (missing, f"sitl: error: --faults {missing}: No such file or directory"),
    ):
        sim = Sitl("--count", "2", "--base-port", str(_free_udp_ports(2)), "--faults", str(path))
        try:
            code = sim.proc.wait(timeout=30)
            err = sim.proc.stderr.read()
        finally:
            sim.stop()
        assert code == 2
        assert len(err.splitlines()) == 1 and err.startswith(message)
        assert not [line for line in sim.seen if line]  # nothing on stdout
