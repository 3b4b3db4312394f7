"""`swarmgcs fly --out URL` (issue 16): another ground station (a pymavlink client standing in
for QGroundControl) watches the swarm during a flight and lands one vehicle; that vehicle
leaves the mission, the others fly on, and the outside command is in the log."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import pytest
from pymavlink import mavutil

from swarmgcs.link.ports import free_udp_block

ROOT = Path(__file__).resolve().parents[1]

MISSION = """name = "forward"
[sitl]
params.LAND_SPEED = 150  # land at 1.5 m/s (default 0.5): not what this tests
count = 4
layout = "grid"
spread = 12.0
seed = 2
base_port = {port}
speedup = 3.0  # mission time follows the simulator's; what the outside station sees is x3
[control]
T = 0.1
k_v = 0.3
[[stage]]
kind = "takeoff"
altitude = 5.0
timeout = 40.0
[[stage]]
kind = "formation"
name = "square"
shape = "square"
spacing = 8.0
altitude = 10.0
tolerance = 0.5
hold = 12.0
timeout = 60.0
[[stage]]
kind = "land"
timeout = 90.0
[safety]
abort_separation = 1.0
geofence_radius = 200.0
"""


class Watcher(threading.Thread):
    """The outside ground station: counts each vehicle's HEARTBEAT and GLOBAL_POSITION_INT,
    and once all four are above 4 m sends NAV_LAND to vehicle 4 (as system id 254)."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=254, dialect="ardupilotmega"
        )
        self.times: dict[tuple[str, int], list[float]] = defaultdict(list)
        self.alt: dict[int, float] = {}
        self.land_sent_at: float | None = None
        self.alt_when_4_down: dict[int, float] | None = None
        self.ack: int | None = None
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            sysid, kind, now = m.get_srcSystem(), m.get_type(), time.monotonic()
            if kind in ("HEARTBEAT", "GLOBAL_POSITION_INT"):
                self.times[(kind, sysid)].append(now)
            if kind == "GLOBAL_POSITION_INT":
                self.alt[sysid] = m.relative_alt / 1000.0
                airborne = len(self.alt) == 4 and min(self.alt.values()) > 4.0
                if self.land_sent_at is None and airborne:
                    self.conn.mav.command_long_send(
                        4, 1, mavutil.mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0
                    )
                    self.land_sent_at = now
                if (
                    self.land_sent_at is not None
                    and self.alt_when_4_down is None
                    and self.alt.get(4, 99.0) < 0.3
                ):
                    self.alt_when_4_down = dict(self.alt)
            land = mavutil.mavlink.MAV_CMD_NAV_LAND
            if kind == "COMMAND_ACK" and sysid == 4 and m.command == land:
                self.ack = m.result

    def rate(self, kind: str, sysid: int, t0: float, t1: float) -> float:
        n = sum(1 for t in self.times[(kind, sysid)] if t0 <= t <= t1)
        return n / (t1 - t0)


def test_a_bad_out_is_one_line_before_anything_starts(tmp_path):
    path = tmp_path / "forward.toml"
    path.write_text(MISSION.format(port=free_udp_block(4, 28000)))
    proc = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "fly", str(path), "--log-dir", str(tmp_path),
         "--out", "udpout:127.0.0.1"],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "udpout:127.0.0.1" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and not any(tmp_path.glob("*/sitl.log"))


@pytest.mark.slow  # a real-time flight over real sockets
def test_an_outside_ground_station_watches_and_lands_vehicle_4_only(tmp_path):
    port = free_udp_block(4, 28000)
    out_port = free_udp_block(1, port + 10)
    path = tmp_path / "forward.toml"
    path.write_text(MISSION.format(port=port))
    watcher = Watcher(out_port)
    watcher.start()
    started = time.monotonic()
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "swarmgcs", "fly", str(path), "--log-dir", str(tmp_path),
             "--no-report", "--out", f"udpout:127.0.0.1:{out_port}"],
            capture_output=True, text=True, timeout=240, cwd=ROOT,
        )  # fmt: skip
    finally:
        watcher.stop.set()
        watcher.join(2.0)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]

    # every vehicle's telemetry reached the outside station at its rate (10 Hz, 1 Hz of
    # simulated time: at x3 at least that per wall second even if the simulator fell behind)
    assert watcher.land_sent_at is not None, "the vehicles never all climbed above 4 m"
    t0, t1 = watcher.land_sent_at - 2.0, watcher.land_sent_at  # 6 s of the flight at x3
    assert t0 > started
    for sysid in (1, 2, 3, 4):
        assert watcher.rate("GLOBAL_POSITION_INT", sysid, t0, t1) >= 8.0, sysid
        assert watcher.rate("HEARTBEAT", sysid, t0, t1) >= 0.7, sysid

    # its land command landed vehicle 4 only: the others were still up when 4 touched down
    assert watcher.ack == mavutil.mavlink.MAV_RESULT_ACCEPTED
    assert watcher.alt_when_4_down is not None, "vehicle 4 never came down"
    assert all(watcher.alt_when_4_down[s] > 4.0 for s in (1, 2, 3)), watcher.alt_when_4_down

    flight = next(p for p in tmp_path.iterdir() if p.is_dir())
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["landed"] == 4
    assert list(summary["dropped"]) == ["4"]
    assert "outside" in summary["dropped"]["4"] and "NAV_LAND" in summary["dropped"]["4"]
    assert summary["stages"][1]["completed"]
    (fwd,) = summary["forward"]
    assert fwd["commands"] >= 1 and fwd["datagrams_out"] > 0
    events = [json.loads(line) for line in (flight / "events.jsonl").read_text().splitlines()]
    outside = [e for e in events if e["kind"] == "outside_command"]
    assert outside and all(e["sysids"] == [4] for e in outside)
    assert "outside" in out and "vehicle 4" in out


def test_tui_refuses_a_bad_out_in_one_line():
    proc = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "tui", "--connect", "udpout:127.0.0.1:14550",
         "--out", "nonsense:1"],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "nonsense:1" in proc.stderr, proc.stderr
