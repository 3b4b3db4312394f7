"""What an operator of real ArduPilot vehicles meets on the second flight, over TCP, and
with a refusal that does not clear: `swarmgcs fly` against an external bundled SITL
(`python -m sitl`, which behaves as ArduCopter does here) over real sockets on 127.0.0.1.

Real time (the vehicles are external, so the ground station flies at x1): marked slow.
"""

from __future__ import annotations

import contextlib
import json
import random
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.flightlog import open_tlog, read_events, tlog_bytes
from swarmgcs.link.ports import free_tcp_block, free_udp_block

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
HOME = (47.397742, 8.545594, 488.0)


def small_mission(path: Path, urls: list[str], square: bool = True) -> Path:
    """A short mission on named vehicles: take off to 3 m, a square at 3 m (unless not
    ``square``), land."""
    vehicles = ", ".join(f'"{u}"' for u in urls)
    text = f"""name = "field-small"
[swarm]
vehicles = [{vehicles}]
gcs_system_id = 255
[control]
T = 0.1
k_v = 0.3
[[stage]]
kind = "takeoff"
altitude = 3.0
timeout = 40.0
{{SQUARE}}[[stage]]
kind = "land"
timeout = 90.0
[safety]
abort_separation = 1.0
geofence_radius = 200.0
geofence_max_altitude = 60.0
on_lost = "land"
on_timeout = "land"
end = "land"
"""
    path.write_text(text.replace("{SQUARE}", _SQUARE if square else ""))
    return path


_SQUARE = """[[stage]]
kind = "formation"
name = "square"
shape = "square"
spacing = 5.0
altitude = 3.0
tolerance = 0.5
hold = 1.0
timeout = 60.0
"""


class Sitl:
    """`python -m sitl` in a child process, stopped on exit."""

    def __init__(self, count: int, base_port: int, *extra: str) -> None:
        self.argv = [
            sys.executable, "-m", "sitl", "--count", str(count), "--base-port", str(base_port),
            "--home", ",".join(str(x) for x in HOME), "--layout", "grid", "--spread", "12",
            # land at 1.5 m/s (ArduPilot's default 0.5, PX4's 0.7): not what these test
            "--param", "MPC_LAND_SPEED=1.5" if "px4" in extra else "LAND_SPEED=150",
            *extra,
        ]
        self.proc: subprocess.Popen[str] | None = None

    def __enter__(self) -> Sitl:
        self.proc = subprocess.Popen(
            self.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT
        )
        assert self.proc.stdout is not None
        deadline = time.monotonic() + 30
        for line in self.proc.stdout:
            if "ready" in line:
                break
            assert time.monotonic() < deadline, "the SITL did not start"
        threading.Thread(target=self.proc.stdout.read, daemon=True).start()  # drain
        return self

    def __exit__(self, *exc: object) -> None:
        assert self.proc is not None
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def fly(mission: Path, log_dir: Path, timeout: float = 200.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "swarmgcs", "fly", str(mission), "--log-dir", str(log_dir),
         "--no-report"],
        capture_output=True, text=True, timeout=timeout, cwd=ROOT,
    )


def only_flight(log_dir: Path) -> Path:
    flights = [p for p in log_dir.iterdir() if p.is_dir()]
    assert len(flights) == 1, flights
    return flights[0]


def arm_refusal(port: int, sysid: int) -> tuple[int, list[str]]:
    """Ask the vehicle on ``port`` to arm, as system 255 but without a heartbeat (so its GCS
    failsafe does not hear a ground station): (MAV_RESULT, STATUSTEXTs before the ACK)."""
    conn = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=255, source_component=190
    )
    try:
        texts: list[str] = []
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            conn.mav.command_long_send(sysid, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0,
                                       0, 0, 0)
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                m = conn.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True,
                                    timeout=0.1)
                if m is None:
                    continue
                if m.get_type() == "STATUSTEXT":
                    texts.append(m.text)
                elif m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                    return m.result, texts
        raise AssertionError(f"no COMMAND_ACK from port {port}")
    finally:
        conn.close()


@pytest.mark.timeout(420)
def test_second_flight_after_status_and_a_pause_completes(tmp_path):
    """fly; restart the vehicles (parameters kept in --state-dir); status; 10 s of silence
    (the disarmed vehicles enter their GCS failsafe and refuse to arm); fly again: exit 0."""
    n = 4
    base = free_udp_block(n, 25100)
    urls = [f"udpout:127.0.0.1:{base + i}" for i in range(n)]
    mission = small_mission(tmp_path / "small.toml", urls, square=False)  # up and down
    state = tmp_path / "state"
    with Sitl(n, base, "--state-dir", str(state)):
        first = fly(mission, tmp_path / "first")
        assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-2000:]
    with Sitl(n, base, "--state-dir", str(state)):  # rebooted: FS_GCS_ENABLE was kept
        status = subprocess.run(
            [sys.executable, "-m", "swarmgcs", "status", "--connect", ",".join(urls),
             "--wait", "2"],
            capture_output=True, text=True, timeout=60, cwd=ROOT,
        )
        assert status.returncode == 0 and f"{n} vehicles found" in status.stdout, status
        time.sleep(7.0)  # > FS_GCS_TIMEOUT (5 s) + a 3 Hz check: all in their GCS failsafe
        refusals = [arm_refusal(base + i, i + 1) for i in range(n)]
        assert all(r == mav.MAV_RESULT_FAILED for r, _ in refusals), refusals
        assert all("Arm: GCS failsafe on" in texts for _, texts in refusals), refusals
        second = fly(mission, tmp_path / "second")
    text = second.stdout + second.stderr
    assert second.returncode == 0, text[-4000:]
    flight = only_flight(tmp_path / "second")
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["result"] == "ok" and summary["landed"] == n
    kinds = [e["kind"] for e in read_events(flight)]
    assert kinds.index("armed") < kinds.index("takeoff") < kinds.index("landed")


@pytest.mark.timeout(240)
def test_arming_refused_for_good_shows_the_vehicles_own_reason(tmp_path):
    n = 2
    base = free_udp_block(n, 25200)
    urls = [f"udpout:127.0.0.1:{base + i}" for i in range(n)]
    mission = small_mission(tmp_path / "small.toml", urls)
    with Sitl(n, base):
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{base + 1}", source_system=250)
        conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        for _ in range(20):  # vehicle 2 will not arm below 14 V: its battery gives 12.6 V
            conn.mav.param_set_send(2, 1, b"BATT_ARM_VOLT", 14.0, mav.MAV_PARAM_TYPE_REAL32)
            m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if m is not None and m.param_id == "BATT_ARM_VOLT" and m.param_value == 14.0:
                break
        else:
            raise AssertionError("BATT_ARM_VOLT was not set")
        conn.close()
        out = fly(mission, tmp_path / "flights")
    text = out.stdout + out.stderr
    assert out.returncode == 1, text[-3000:]
    reason = "Arm: Battery 1 below minimum arming voltage"
    assert f"vehicle 2: COMPONENT_ARM_DISARM refused with MAV_RESULT FAILED ({reason})" in text
    assert "Traceback" not in text
    flight = only_flight(tmp_path / "flights")
    events = read_events(flight)
    failed = [e for e in events if e["kind"] == "arm_failed"]
    assert len(failed) == 1 and reason in failed[0]["text"]
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["landed"] == n  # vehicle 1 had armed: it was disarmed or landed again


class SplittingProxy:
    """TCP proxies (one per vehicle) that forward each direction in random pieces of 1-40
    bytes, each its own write, so a frame arrives split at arbitrary byte boundaries."""

    def __init__(self, targets: list[int], seed: int = 7) -> None:
        self.rng = random.Random(seed)
        self.servers = []
        self.ports = []
        self.pieces = 0
        for port in targets:
            srv = socket.create_server(("127.0.0.1", 0))
            self.servers.append((srv, port))
            self.ports.append(srv.getsockname()[1])
        for srv, port in self.servers:
            threading.Thread(target=self._accept, args=(srv, port), daemon=True).start()

    def _accept(self, srv: socket.socket, port: int) -> None:
        while True:
            try:
                client, _ = srv.accept()
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", port))
            for a, b in ((client, upstream), (upstream, client)):
                b.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(4096):
                at = 0
                while at < len(data):
                    k = self.rng.randint(1, 40)
                    dst.sendall(data[at : at + k])
                    self.pieces += 1
                    at += k
                    time.sleep(0.0005)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        for srv, _ in self.servers:
            srv.close()


def tlog_records(path: Path) -> list[tuple[int, bytes]]:
    """Split a tlog by the MAVLink frame lengths: (stamp us, frame) per record."""
    data = tlog_bytes(path)  # flight.tlog.gz or flight.tlog
    out, at = [], 0
    while at < len(data):
        stamp = struct.unpack(">Q", data[at : at + 8])[0]
        start = at + 8
        magic = data[start]
        assert magic in (0xFD, 0xFE), f"record at byte {at} does not start a frame"
        length = data[start + 1]
        size = length + 12 + (13 if data[start + 2] & 1 else 0) if magic == 253 else length + 8
        out.append((stamp, data[start : start + size]))
        at = start + size
    return out


@pytest.mark.timeout(300)
def test_a_flight_over_tcp_split_at_random_bytes_logs_whole_frames(tmp_path):
    n = 2
    base = free_tcp_block(n, 25300)  # the SITL listens on TCP base + i
    with Sitl(n, base, "--tcp"):
        proxy = SplittingProxy([base + i for i in range(n)])
        try:
            mission = small_mission(
                tmp_path / "tcp.toml", [f"tcp:127.0.0.1:{p}" for p in proxy.ports]
            )
            out = fly(mission, tmp_path / "flights")
        finally:
            proxy.close()
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    assert proxy.pieces > 2_000  # the frames really were cut up
    flight = only_flight(tmp_path / "flights")
    records = tlog_records(flight)
    decoder = mav.MAVLink(None)
    for _stamp, frame in records:  # every record is one whole frame with a good CRC
        assert decoder.decode(bytearray(frame)) is not None
    stamps = [s for s, _ in records]
    assert stamps == sorted(stamps)
    # pymavlink's own tlog reader goes from the first frame to the last without losing sync
    log = open_tlog(flight)
    kinds: dict[str, int] = {}
    last = None
    while (m := log.recv_match()) is not None:
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
        last = m
    assert kinds.get("BAD_DATA", 0) == 0
    assert sum(kinds.values()) == len(records)
    assert kinds["GLOBAL_POSITION_INT"] > 100 and kinds["SET_POSITION_TARGET_GLOBAL_INT"] > 100
    assert last is not None and stamps[-1] / 1e6 - stamps[0] / 1e6 > 10.0
    # the landing is in it: the last heartbeats from the vehicles say disarmed
    log = open_tlog(flight)
    armed_at_end = {}
    while (m := log.recv_match(type="HEARTBEAT")) is not None:
        if m.get_srcSystem() in (1, 2):
            armed_at_end[m.get_srcSystem()] = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    assert armed_at_end == {1: False, 2: False}
