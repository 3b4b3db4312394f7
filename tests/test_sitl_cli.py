"""The SITL as a process: start-up lines, bad options, clean exit; and the test helpers.

:class:`SitlProcess` starts ``python -m sitl`` on free loopback ports (UDP, or TCP
with ``tcp=True``) and always kills it in teardown; :class:`Gcs` is a pymavlink
``mavutil`` ground station with command/parameter helpers that keeps sending its
HEARTBEAT while it waits. The other ``test_sitl_*`` modules import both from here.
"""

from __future__ import annotations

import collections
import math
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: speak MAVLink 2

import pymap3d  # an independent geodesy for the assertions
import pytest
from pymavlink import mavutil

from swarmgcs.link import ports
from swarmgcs.link.ports import free_udp_block

pytestmark = pytest.mark.slow  # the simulator process over real sockets, in real time

REPO = Path(__file__).resolve().parents[1]
M = mavutil.mavlink
VEHICLE_LINE = re.compile(
    r"vehicle (\d+) sysid (\d+) (?:(udp|tcp) \S+:(\d+)|gcs \S+) lat (\S+) lon (\S+) "
    r"alt (\S+) east (\S+) north (\S+)"
)
TCP_PORTS = (20000, 60000)
"""The range free TCP port blocks are picked from."""


def free_base_port(count: int) -> int:
    """A random base port with ``count`` consecutive free UDP ports on 127.0.0.1."""
    return free_udp_block(count)


def free_tcp_block(count: int) -> int:
    """A random base port with ``count`` consecutive free TCP ports on 127.0.0.1."""
    low, high = TCP_PORTS
    return ports.free_tcp_block(count, low=low, high=high)


class SitlProcess:
    """``python -m sitl`` in a child process, on free ports; ``stop()`` always ends it."""

    def __init__(
        self, count: int, *args: str, speedup: float = 1.0, ports: bool = True, tcp: bool = False
    ):
        self.count = count
        self.speedup = speedup
        self.lines: list[str] = []
        self.vehicles: dict[int, dict] = {}
        for _attempt in range(5):
            self.lines = []
            free = free_tcp_block if tcp else free_base_port
            self.base = free(count) if ports else 0
            cmd = [sys.executable, "-m", "sitl", "--count", str(count), "--speedup", str(speedup)]
            if ports:
                cmd += ["--base-port", str(self.base)]
            if tcp:
                cmd += ["--tcp"]
            cmd += list(args)
            self.proc = subprocess.Popen(
                cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
            self._q: queue.Queue[str | None] = queue.Queue()
            self._eof = False
            threading.Thread(target=self._reader, daemon=True).start()
            if self._wait_ready(30.0):
                break
            err = self._finish()
            if "cannot listen" not in err:
                raise RuntimeError(f"sitl did not start: {err}")
        else:
            raise RuntimeError("sitl could not find free ports")
        for line in self.lines:
            m = VEHICLE_LINE.match(line)
            if m:
                i = int(m.group(1))
                self.vehicles[i] = {
                    "sysid": int(m.group(2)),
                    "transport": m.group(3) or "gcs",
                    "port": int(m.group(4)) if m.group(4) else None,
                    "lat": float(m.group(5)),
                    "lon": float(m.group(6)),
                    "alt": float(m.group(7)),
                    "east": float(m.group(8)),
                    "north": float(m.group(9)),
                }

    def _reader(self) -> None:
        for line in self.proc.stdout:
            self._q.put(line.rstrip("\n"))
        self._q.put(None)

    def _wait_ready(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self._q.get(timeout=0.1)
            except queue.Empty:
                continue
            if line is None:
                return False
            self.lines.append(line)
            if "ready" in line:
                return True
        return False

    def _finish(self) -> str:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        return self.proc.stderr.read()

    def port(self, i: int) -> int:
        """UDP (or TCP) port of vehicle i (1-based)."""
        return self.base + i - 1

    def stop(self, sig: int = signal.SIGINT, timeout: float = 15.0) -> tuple[int, list[str], str]:
        """Signal the process and wait: (exit code, stdout lines after start-up, stderr)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait(timeout=10)
        rest = []
        while not self._eof:
            try:
                line = self._q.get(timeout=2.0)
            except queue.Empty:
                break
            if line is None:
                self._eof = True
                break
            rest.append(line)
        err = self.proc.stderr.read() if not self.proc.stderr.closed else ""
        return code, rest, err

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def sitl_processes():
    """Generator for a fixture: yields ``start(count, *args, speedup=, ports=, tcp=)``; every
    process it started is stopped (and killed if need be) at teardown."""
    started: list[SitlProcess] = []

    def start(
        count: int, *args: str, speedup: float = 1.0, ports: bool = True, tcp: bool = False
    ) -> SitlProcess:
        s = SitlProcess(count, *args, speedup=speedup, ports=ports, tcp=tcp)
        started.append(s)
        return s

    yield start
    for s in started:
        try:
            s.stop(timeout=10)
        finally:
            s.kill()


@pytest.fixture
def sitl_factory():
    yield from sitl_processes()


class Gcs:
    """A pymavlink ground station (system 255) that keeps its HEARTBEAT going while it waits."""

    def __init__(self, url: str, *, sysid: int = 255, target: int = 1, speedup: float = 1.0):
        self.m = mavutil.mavlink_connection(url, source_system=sysid, source_component=190)
        self.target = target
        self.speedup = speedup
        self.heartbeats = True
        self._next_hb = 0.0
        self.last: dict[str, object] = {}
        """Latest message of each type from the target."""
        self.texts: list[str] = []
        self.recent: collections.deque = collections.deque(maxlen=400)
        """The target's latest messages, for waits on a reply that came with an ACK."""
        self.sim_time_s = 0.0
        """Latest simulated time seen in the target's telemetry (time_boot_ms)."""

    def close(self) -> None:
        self.m.close()

    def beat(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.heartbeats and (force or now >= self._next_hb):
            self.m.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            # Every 0.5 s of simulated time: well inside any FS_GCS_TIMEOUT.
            self._next_hb = now + 0.5 / max(self.speedup, 1.0)

    def recv(self, timeout: float = 0.05):
        """One message from anyone (or None), heartbeating meanwhile."""
        self.beat()
        msg = self.m.recv_match(blocking=True, timeout=timeout)
        if msg is None or msg.get_type() == "BAD_DATA":
            return None
        if msg.get_srcSystem() == self.target:
            self.last[msg.get_type()] = msg
            self.recent.append(msg)
            t = getattr(msg, "time_boot_ms", None)
            if t is not None:
                self.sim_time_s = max(self.sim_time_s, t / 1000.0)
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
        return msg

    def wait(
        self,
        mtype: str,
        cond: Callable[[object], bool] = lambda m: True,
        *,
        sim_timeout: float = 10.0,
        source: int | None = None,
        recent: bool = False,
    ):
        """The first ``mtype`` from the target (or ``source``) with ``cond``; fails on timeout.

        The deadline is in simulated time (the target's time_boot_ms), with a wall
        clock backstop for a SITL that stopped talking.
        """
        src = self.target if source is None else source
        if recent:
            for msg in self.recent:
                if msg.get_type() == mtype and cond(msg):
                    return msg
        wall_end = time.monotonic() + sim_timeout / self.speedup * 3.0 + 10.0
        sim_end = None
        while time.monotonic() < wall_end:
            msg = self.recv()
            if sim_end is None and self.sim_time_s > 0:
                sim_end = self.sim_time_s + sim_timeout
            if (
                msg is not None
                and msg.get_srcSystem() == src
                and msg.get_type() == mtype
                and cond(msg)
            ):
                return msg
            if sim_end is not None and self.sim_time_s > sim_end:
                break
        raise AssertionError(f"no {mtype} matching the condition within {sim_timeout} s")

    def text(self, cond: Callable[[str], bool], *, sim_timeout: float = 3.0) -> str:
        """A STATUSTEXT (already received or still to come) whose text satisfies ``cond``."""
        for t in self.texts:
            if cond(t):
                return t
        return self.wait("STATUSTEXT", lambda m: cond(m.text), sim_timeout=sim_timeout).text

    def command(self, cmd: int, *params: float, timeout: float = 3.0) -> int:
        """COMMAND_LONG to the target -> the MAV_RESULT of its COMMAND_ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        return self._ack(
            lambda: self.m.mav.command_long_send(self.target, 1, cmd, 0, *p), cmd, timeout
        )

    def command_int(
        self,
        cmd: int,
        frame: int,
        *params: float,
        x: int = 0,
        y: int = 0,
        z: float = 0.0,
        timeout: float = 3.0,
    ) -> int:
        p = list(params) + [0.0] * (4 - len(params))
        return self._ack(
            lambda: self.m.mav.command_int_send(self.target, 1, frame, cmd, 0, 0, *p, x, y, z),
            cmd,
            timeout,
        )

    def set_mode(self, mode: int, timeout: float = 3.0) -> int:
        """The SET_MODE message (as mavutil's set_mode does for ArduPilot) -> the ACK result."""
        return self._ack(
            lambda: self.m.mav.set_mode_send(
                self.target, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode
            ),
            M.MAVLINK_MSG_ID_SET_MODE,
            timeout,
        )

    def _ack(self, send: Callable[[], None], cmd: int, timeout: float) -> int:
        def answer(msg) -> bool:
            return (
                msg is not None
                and msg.get_type() == "COMMAND_ACK"
                and msg.get_srcSystem() == self.target
                and msg.command == cmd
            )

        end = time.monotonic() + timeout
        while time.monotonic() < end:
            send()
            resend = time.monotonic() + 1.0
            while True:  # at least one read after every send, however late the clock says
                msg = self.recv()
                if answer(msg):
                    return msg.result
                if time.monotonic() >= min(resend, end):
                    break
        # What already arrived is read before giving up (a process starved past the
        # deadline must not miss an answer waiting in its socket).
        while (msg := self.m.recv_match(blocking=False)) is not None:
            if answer(msg):
                return msg.result
        raise AssertionError(f"no COMMAND_ACK for {cmd} within {timeout} s")

    def get_param(self, name: str) -> float:
        """PARAM_REQUEST_READ by name -> the value of the PARAM_VALUE answering it (that name)."""
        for _ in range(3):
            self.m.mav.param_request_read_send(self.target, 1, name.encode(), -1)
            try:
                msg = self.wait("PARAM_VALUE", lambda m: m.param_id == name, sim_timeout=2.0)
            except AssertionError:
                continue
            return msg.param_value
        raise AssertionError(f"no PARAM_VALUE for {name}")

    def set_param(self, name: str, value: float, ptype: int = M.MAV_PARAM_TYPE_REAL32) -> float:
        """PARAM_SET -> the value the vehicle answers with in PARAM_VALUE."""
        for _ in range(3):
            self.m.mav.param_set_send(self.target, 1, name.encode(), value, ptype)
            try:
                msg = self.wait("PARAM_VALUE", lambda m: m.param_id == name, sim_timeout=2.0)
            except AssertionError:
                continue
            return msg.param_value
        raise AssertionError(f"no PARAM_VALUE for {name}")

    def set_rate(self, msg_id: int, hz: float) -> int:
        return self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def position(self) -> tuple[float, float, float]:
        """Latest GLOBAL_POSITION_INT of the target: lat, lon (deg), relative alt (m)."""
        g = self.last["GLOBAL_POSITION_INT"]
        return g.lat * 1e-7, g.lon * 1e-7, g.relative_alt * 1e-3


def enu_of(msg, origin: tuple[float, float, float]) -> tuple[float, float, float]:
    """GLOBAL_POSITION_INT -> east, north, up (m) about ``origin`` (lat, lon, alt AMSL)."""
    e, n, u = pymap3d.geodetic2enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, *origin)
    return float(e), float(n), float(u)


# ---- the tests of this module ------------------------------------------------------------


@pytest.mark.timeout(60)
def test_start_up_lines_place_vehicles_apart_and_exit_cleanly_on_sigterm(sitl_factory):
    sitl = sitl_factory(
        12, "--seed", "7", "--min-separation", "4", "--home", "47.397742,8.545594,488"
    )
    assert sorted(sitl.vehicles) == list(range(1, 13))
    for i, v in sitl.vehicles.items():
        assert v["sysid"] == i
        assert v["transport"] == "udp" and v["port"] == sitl.base + i - 1
        assert v["alt"] == pytest.approx(488.0, abs=0.01)
        # The printed lat/lon is the printed east/north offset from home.
        e, n, _ = pymap3d.geodetic2enu(v["lat"], v["lon"], v["alt"], 47.397742, 8.545594, 488)
        assert math.hypot(e - v["east"], n - v["north"]) < 0.02
    pts = [(v["east"], v["north"]) for v in sitl.vehicles.values()]
    closest = min(math.dist(a, b) for k, a in enumerate(pts) for b in pts[k + 1 :])
    assert closest >= 4.0 - 0.01
    code, rest, err = sitl.stop(signal.SIGTERM)
    assert code == 0, err
    assert "Traceback" not in err
    assert any(line.startswith("sitl: stopped at") for line in rest)


@pytest.mark.timeout(60)
def test_grid_layout_spacing(sitl_factory):
    sitl = sitl_factory(9, "--layout", "grid", "--spread", "20")
    pts = sorted((v["east"], v["north"]) for v in sitl.vehicles.values())
    assert len(pts) == 9
    xs = sorted({round(p[0], 1) for p in pts})
    ys = sorted({round(p[1], 1) for p in pts})
    assert xs == [-10.0, 0.0, 10.0] and ys == [-10.0, 0.0, 10.0]
    code, _, _ = sitl.stop()
    assert code == 0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        ([], "--count"),
        (["--count", "0"], "at least 1"),
        (["--count", "x"], "invalid int"),
        (["--count", "2", "--home", "1,2"], "LAT,LON,ALT"),
        (["--count", "2", "--home", "95,2,0"], "out of range"),
        (["--count", "2", "--speedup", "0"], "positive"),
        (["--count", "2", "--layout", "hex"], "invalid choice"),
        (["--count", "2", "--airframe", "no-such-frame"], "not found"),
        (["--count", "2", "--gcs", "tcp:1.2.3.4:5"], "udpin"),
        (["--count", "251", "--gcs", "udpout:127.0.0.1:14550"], "at most 250"),
        (["--count", "30", "--spread", "3"], "larger --spread"),
        (["--count", "3", "--base-port", "65534"], "valid UDP ports"),
        (["--count", "2", "--bogus"], "unrecognized"),
        (["--count", "2", "--seed", "-1"], "--seed"),
        (["--count", "2", "--tcp", "--gcs", "udpout:127.0.0.1:14550"], "--tcp and --gcs"),
        (["--count", "3", "--tcp", "--base-port", "65534"], "valid TCP ports"),
        (["--count", "1", "--state-dir", "/dev/null"], "state directory /dev/null"),
        (["--count", "2", "--param", "LAND_SPEED"], "NAME=VALUE"),
        (["--count", "2", "--param", "LAND_SPEED=fast"], "NAME=VALUE"),
        (["--count", "2", "--param", "NO_SUCH=1"], "no vehicle has a parameter NO_SUCH"),
        (["--count", "2", "--param", "LAND_SPEED=5000"], "vehicle 1 refuses 5000"),
    ],
)
@pytest.mark.timeout(30)
def test_bad_options_give_one_line_and_exit_2(args, needle):
    r = subprocess.run(
        [sys.executable, "-m", "sitl", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("sitl: error:") and needle in lines[0]
    assert r.stdout == ""


@pytest.mark.timeout(30)
def test_port_in_use_is_one_line_exit_1():
    base = free_base_port(2)
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", base + 1))
    try:
        r = subprocess.run(
            [sys.executable, "-m", "sitl", "--count", "2", "--base-port", str(base)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=20,
        )
    finally:
        taken.close()
    assert r.returncode == 1
    assert r.stderr.strip().count("\n") == 0 and "cannot listen" in r.stderr


@pytest.mark.timeout(30)
def test_swarmgcs_sitl_forwards_to_python_m_sitl():
    r = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "sitl", "--count", "0"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert r.returncode == 2 and "sitl: error: --count must be at least 1" in r.stderr


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_swarmgcs_sitl_stopped_by_its_pid_stops_its_simulator(sig):
    """A supervisor signals the wrapper's process id only (not its process group): the
    simulator gets the signal, prints its exit line, and both are gone within seconds."""
    base = free_base_port(2)
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmgcs", "sitl", "--count", "2", "--base-port", str(base)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if "ready" in line:
                break
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode in (0, 130, -sig, 128 + sig), proc.returncode
    assert "stopped at" in out, out
    # nothing listens on its ports any more: both can be bound again
    for i in range(2):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", base + i))
        finally:
            s.close()


def test_param_defaults_reach_every_vehicle_as_param_set_would():
    """--param NAME=VALUE: every vehicle takes it at boot, an integer parameter rounded;
    a name only PX4 has is refused when no vehicle is PX4."""
    from inprocess import InProcessSitl

    from sitl.cli import UsageError, apply_param_defaults

    sim = InProcessSitl.build(3, home=(47.0, 8.0, 400.0), params={"LAND_SPEED": 150})
    assert list(sim.fleet.states.params["LAND_SPEED"]) == [150.0, 150.0, 150.0]
    apply_param_defaults(sim.fleet, {"LAND_SPEED": 120.4})  # an integer: rounded
    assert list(sim.fleet.states.params["LAND_SPEED"]) == [120.0, 120.0, 120.0]
    with pytest.raises(UsageError, match="MPC_LAND_SPEED"):
        apply_param_defaults(sim.fleet, {"MPC_LAND_SPEED": 1.2})  # no PX4 vehicle here
