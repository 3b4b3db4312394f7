"""MAVLink 2 signing in flight (issue 14): the paper's mission signed end to end, a spoofer
on the shared radio that cannot move the formation, and `swarmgcs signing setup` on twenty
vehicles. The simulator runs as its own process over real UDP on 127.0.0.1; the attacker
is written directly on pymavlink. Real-time flights: marked slow."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from papers_mission import assert_papers_mission_passed, papers_mission_text
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav
from test_fly_field import HOME, Sitl, only_flight

from swarmgcs.flightlog import open_tlog, tlog_bytes
from swarmgcs.link.ports import free_udp_block
from swarmgcs.link.signatures import timestamp_of, write_key
from swarmgcs.truth import true_min_separation

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def swarmgcs(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarmgcs", *args],
        capture_output=True, text=True, timeout=timeout, cwd=ROOT,
    )  # fmt: skip


def key_file(tmp_path: Path) -> tuple[Path, bytes]:
    key = os.urandom(32)
    return write_key(tmp_path / "swarm.key", key), key


def frames_of(tlog: Path) -> list:
    conn = open_tlog(tlog)
    out = []
    while (m := conn.recv_msg()) is not None:
        out.append(m)
    return out


@pytest.mark.timeout(300)
def test_the_papers_mission_flies_signed_and_its_tlog_is_signed_frame_by_frame(tmp_path):
    path, key = key_file(tmp_path)
    mission = tmp_path / "signed.toml"
    mission.write_text(
        papers_mission_text().replace("[swarm]\n", f'[swarm]\nsigning_key = "{path.name}"\n', 1)
    )
    out = swarmgcs("fly", str(mission), "--speedup", "4", "--log-dir", str(tmp_path / "f"),
                   "--no-report")  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    flight = only_flight(tmp_path / "f")
    summary = json.loads((flight / "summary.json").read_text())
    assert_papers_mission_passed(summary)
    assert summary["signing"] == {"signed": True, "rejected_frames": 0, "rejected_by_id": {}}
    frames = frames_of(flight)
    assert len(frames) > 20_000  # both ways: setpoints up, telemetry down
    bad = [m for m in frames if m.get_type() == "BAD_DATA"]
    assert not bad
    unsigned = [m for m in frames if not m.get_msgbuf()[2] & mav.MAVLINK_IFLAG_SIGNED]
    assert not unsigned, unsigned[:3]
    # the frames are as they were on the wire: pymavlink with the key verifies them all
    check = mav.MAVLink(None)
    check.signing.secret_key = key
    sample = frames[:: max(1, len(frames) // 500)]
    for m in sample:
        check.signing.stream_timestamps.clear()
        check.signing.timestamp = 0
        assert check.decode(bytearray(m.get_msgbuf())).get_signed()
    assert key.hex() not in out.stdout + out.stderr
    assert key not in tlog_bytes(flight)  # SETUP_SIGNING never went out


class Spoofer(threading.Thread):
    """Sends GLOBAL_POSITION_INT as vehicle ``sysid`` to the ground station's port at
    ``rate_hz``, 20 m north of where it is: unsigned and signed with another key in turn."""

    def __init__(self, port: int, sysid: int, rate_hz: float) -> None:
        super().__init__(daemon=True)
        self.addr = ("127.0.0.1", port)
        self.period = 1.0 / rate_hz
        self.sent = 0
        self.stop = threading.Event()
        self.plain = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.forged = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.forged.signing.secret_key = os.urandom(32)
        self.forged.signing.sign_outgoing = True
        self.forged.signing.timestamp = timestamp_of(time.time() + 3600)  # from the future

    def run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        lat, lon = int((HOME[0] + 20 / 111_320) * 1e7), int(HOME[1] * 1e7)
        boot_ms = 10**7
        next_t = time.monotonic()
        while not self.stop.is_set():
            boot_ms += 20
            m = mav.MAVLink_global_position_int_message(
                boot_ms, lat, lon, int((HOME[2] + 3) * 1000), 3000, 0, 0, 0, 0
            )
            sock.sendto(m.pack(self.plain if self.sent % 2 else self.forged), self.addr)
            self.sent += 1
            next_t += self.period
            time.sleep(max(0.0, next_t - time.monotonic()))
        sock.close()


@pytest.mark.timeout(300)
def test_a_spoofer_on_the_shared_radio_does_not_move_the_formation(tmp_path):
    """Four vehicles behind one shared ground-station port (a radio); an attacker sends
    vehicle 3's position 20 m off at 50 Hz for the whole flight. The vehicles' own signed
    telemetry is believed, the attacker's frames are dropped and counted, and the square
    is flown to the same tolerance with the true separation kept (the simulator's truth)."""
    path, _ = key_file(tmp_path)
    port = free_udp_block(1, 25600)
    base = free_udp_block(4, 25610)
    mission = tmp_path / "shared.toml"
    mission.write_text(
        f"""name = "signed-shared"
[swarm]
vehicles = ["udpin:127.0.0.1:{port}"]
count = 4
signing_key = "{path.name}"
[control]
T = 0.1
k_v = 0.3
[[stage]]
kind = "takeoff"
altitude = 3.0
timeout = 40.0
[[stage]]
kind = "formation"
name = "square"
shape = "square"
spacing = 5.0
altitude = 3.0
tolerance = 0.5
hold = 1.0
timeout = 60.0
[[stage]]
kind = "land"
timeout = 90.0
[safety]
abort_separation = 1.0
geofence_radius = 200.0
on_timeout = "land"
"""
    )
    truth = tmp_path / "truth.csv"
    spoofer = Spoofer(port, 3, 50.0)
    with Sitl(4, base, "--gcs", f"udpout:127.0.0.1:{port}", "--signing-key", str(path),
              "--truth-log", str(truth)):  # fmt: skip
        spoofer.start()
        started = time.monotonic()
        try:
            out = swarmgcs("fly", str(mission), "--log-dir", str(tmp_path / "f"), "--no-report")
        finally:
            spoofer.stop.set()
            spoofer.join(5)
        took = time.monotonic() - started
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    summary = json.loads((only_flight(tmp_path / "f") / "summary.json").read_text())
    assert summary["result"] == "ok" and summary["landed"] == 4
    square = next(s for s in summary["stages"] if s["name"] == "square")
    assert square["completed"] and square["final_rms_m"] < 0.5
    assert square["max_overshoot_m"] < 0.5
    sep = true_min_separation(truth)
    assert sep.min_m >= 3.0, sep  # the plan keeps 5 m; no vehicle was pushed at another
    rejected = summary["signing"]["rejected_by_id"]
    assert set(rejected) == {"3"}
    assert rejected["3"] >= 0.8 * 50.0 * (took - 10.0)  # nearly all the attacker sent
    assert "dropped by the signing check" in out.stdout


@pytest.mark.timeout(300)
def test_signing_setup_keys_twenty_vehicles_then_only_signed_commands_work(tmp_path):
    path, key = key_file(tmp_path)
    n = 20
    base = free_udp_block(n, 25640)
    urls = f"udpout:127.0.0.1:{base}-{base + n - 1}"
    with Sitl(n, base):
        setup = swarmgcs("signing", "setup", "--key", str(path), "-c", urls, "--count", str(n))
        assert setup.returncode == 0, setup.stdout + setup.stderr
        assert "vehicles 1-20 sign with the key (confirmed)" in setup.stdout
        assert key.hex() not in setup.stdout + setup.stderr

        def guided(conn) -> int | None:
            """DO_SET_MODE GUIDED to vehicle 5: its MAV_RESULT, None without an answer."""
            for _ in range(3):
                flag = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                conn.mav.command_long_send(5, 1, mav.MAV_CMD_DO_SET_MODE, 0, flag, 4, 0, 0, 0, 0, 0)
                m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
                if m is not None and m.command == mav.MAV_CMD_DO_SET_MODE:
                    return m.result
            return None

        plain = mavutil.mavlink_connection(f"udpout:127.0.0.1:{base + 4}", source_system=250)
        try:
            assert guided(plain) is None  # unsigned: dropped, never answered
        finally:
            plain.close()
        signed = mavutil.mavlink_connection(f"udpout:127.0.0.1:{base + 4}", source_system=250)
        try:
            signed.setup_signing(key, sign_outgoing=True, link_id=1)
            assert guided(signed) == mav.MAV_RESULT_ACCEPTED
        finally:
            signed.close()
        status = swarmgcs("status", "-c", urls, "--count", str(n), "--wait", "10",
                          "--signing-key", str(path), timeout=60)  # fmt: skip
        assert status.returncode == 0 and f"{n} vehicles found" in status.stdout, status
        assert "REJECTED" in status.stdout
