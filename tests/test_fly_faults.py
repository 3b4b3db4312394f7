"""[[sitl.fault]] in a mission (issue 13): the embedded SITL strikes on schedule, and the
mission goes on as an operator would expect. A vehicle whose radio dies in the square is
found lost, kept clear of, lands by its own failsafe, and the flight ends "completed with
losses" (exit 3) with where and when it was last heard; by the simulator's truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from swarmgcs import mission as mission_mod
from swarmgcs.link.ports import free_udp_block
from swarmgcs.truth import true_min_separation

ROOT = Path(__file__).resolve().parents[1]

MISSION = """name = "fault-{name}"
[sitl]
params.LAND_SPEED = 150  # land at 1.5 m/s (default 0.5): not what this tests
count = 4
layout = "grid"
spread = 12.0
seed = 2
speedup = 4.0
base_port = {port}
{faults}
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
hold = 6.0
timeout = 60.0
[[stage]]
kind = "land"
timeout = 90.0
[safety]
abort_separation = 1.0
geofence_radius = 200.0
"""


def write(tmp_path: Path, name: str, faults: str) -> Path:
    path = tmp_path / f"{name}.toml"
    port = free_udp_block(4, 26000)
    path.write_text(MISSION.format(name=name, port=port, faults=faults))
    return path


def fly(path: Path, log_dir: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarmgcs", "fly", str(path), "--log-dir", str(log_dir),
         "--no-report"],
        capture_output=True, text=True, timeout=220, cwd=ROOT,
    )  # fmt: skip


def test_a_fault_key_of_another_kind_is_one_line_naming_it(tmp_path):
    path = write(tmp_path, "bad", '[[sitl.fault]]\nkind = "motor"\nvehicles = [2]\ndrain = 5.0\n')
    with pytest.raises(mission_mod.MissionError, match=r"sitl\.fault\[0\]\.drain.*'battery'"):
        mission_mod.load(path)
    empty = write(tmp_path, "empty", '[[sitl.fault]]\nkind = "reboot"\n')
    with pytest.raises(mission_mod.MissionError, match=r"sitl\.fault\[0\]\.vehicles"):
        mission_mod.load(empty)


def test_the_faults_file_is_the_simulators_schema():
    f = mission_mod.SitlFault(kind="battery", vehicles=(2, 3), at=12.5, drain=5.0)
    assert f.toml() == '[[fault]]\nkind = "battery"\nvehicles = [2, 3]\nat = 12.5\ndrain = 5.0\n'


@pytest.mark.slow  # a flight on the embedded SITL at x4
@pytest.mark.timeout(240)
def test_a_radio_that_dies_in_the_square_ends_completed_with_losses(tmp_path):
    faults = '[[sitl.fault]]\nkind = "link_down"\nvehicles = [2]\nat = 20.0\n'
    path = write(tmp_path, "radio", faults)
    out = fly(path, tmp_path / "f")
    said = out.stdout + out.stderr
    assert out.returncode == 3, said[-4000:]
    (flight,) = [p for p in (tmp_path / "f").iterdir() if p.is_dir()]
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["result"] == "completed with losses" and summary["landed"] == 3
    assert all(s["completed"] for s in summary["stages"])
    assert list(summary["lost"]) == ["2"]
    # mission time starts when the runner does, a little after the simulator: before 20 s
    assert 10.0 < summary["lost"]["2"]["last_heard_s"] < 20.0
    assert "fault 1 link_down vehicles 2 at 20.00 s" in (flight / "sitl.log").read_text()
    # the simulator's truth: nobody came near, and vehicle 2 landed by its own failsafe
    assert true_min_separation(flight / "truth.csv").min_m >= 3.0
    rows = np.loadtxt(flight / "truth.csv", delimiter=",", skiprows=1)
    last = rows[rows[:, 0] == rows[:, 0].max()]
    assert (last[:, 7] < 0.2).all(), last  # every vehicle, 2 included, on the ground


@pytest.mark.slow  # a flight on the embedded SITL at x4
@pytest.mark.timeout(240)
def test_a_draining_battery_is_landed_and_the_others_fly_on(tmp_path):
    """Vehicle 3's battery drains 300 times too fast from 4 s (the square forms from 3 s):
    under [safety] battery_land_pct (15 %) the ground station lands it in the square and
    re-assigns the other three, which complete the square; every vehicle is down at the
    end (exit 0). (Until this stop the drain began at 14 s, after the square had ended, and
    the vehicle was taken out only during the landing's 20 s descent.)"""
    faults = '[[sitl.fault]]\nkind = "battery"\nvehicles = [3]\nat = 4.0\ndrain = 300.0\n'
    path = write(tmp_path, "battery", faults)
    out = fly(path, tmp_path / "f")
    said = out.stdout + out.stderr
    assert out.returncode == 0, said[-4000:]
    (flight,) = [p for p in (tmp_path / "f").iterdir() if p.is_dir()]
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["result"] == "ok" and summary["landed"] == 4
    assert list(summary["dropped"]) == ["3"] and "battery" in summary["dropped"]["3"]
    pct = float(summary["dropped"]["3"].split()[1])
    assert 0.0 <= pct < 15.0
    square = next(s for s in summary["stages"] if s["name"] == "square")
    assert square["completed"] and square["final_rms_m"] < 0.5
    taken_out = said.index("low battery, taken out of the mission: vehicle 3")
    assert said.index("stage 2/3: square") < taken_out < said.index("stage 3/3: land")
    assert true_min_separation(flight / "truth.csv").min_m >= 3.0


@pytest.mark.slow  # a flight on the embedded SITL at x4
@pytest.mark.timeout(240)
def test_a_gps_that_loses_its_fix_is_not_believed_and_the_vehicle_lands_by_itself(tmp_path):
    """Vehicle 2's GPS loses its fix in the square: its reports drift (0.5 m/s), BRAKE is
    refused ("requires position", as ArduCopter) and its EKF failsafe lands it. The ground
    station stops believing it at once (fix < 3D) and keeps clear of its last believed
    position and the column below (a keep-out, as for a lost vehicle), the other three are
    re-assigned, and nobody comes within 3 m (truth; 1.99 m with a point obstacle only)."""
    faults = '[[sitl.fault]]\nkind = "gps_loss"\nvehicles = [2]\nat = 9.0\n'
    path = write(tmp_path, "gps", faults)
    out = fly(path, tmp_path / "f")
    said = out.stdout + out.stderr
    (flight,) = [p for p in (tmp_path / "f").iterdir() if p.is_dir()]
    summary = json.loads((flight / "summary.json").read_text())
    assert "not believed, held (BRAKE): vehicle 2" in said, said[-4000:]
    assert "EKF Failsafe" in said  # the vehicle's own words, relayed
    assert summary["landed"] == 4, said[-3000:]
    assert true_min_separation(flight / "truth.csv").min_m >= 3.0
    rows = np.loadtxt(flight / "truth.csv", delimiter=",", skiprows=1)
    last = rows[rows[:, 0] == rows[:, 0].max()]
    assert (last[:, 7] < 0.2).all(), last
    assert out.returncode == 0 and summary["result"] == "ok", said[-3000:]  # all down, safe


@pytest.mark.slow  # a flight on the embedded SITL at x4
@pytest.mark.timeout(240)
def test_a_gps_fix_lost_for_4_s_in_the_square_is_held_then_rejoins(tmp_path):
    """Issue 12's "one vehicle loses its GPS fix in formation: it is held, the others hold
    the formation, it rejoins when the fix returns". Vehicle 2's fix goes for 4 s: the
    ground station stops believing it at once and keeps clear of it, its EKF failsafe
    switches it to LAND a second later (as ArduCopter), and once its reports have been
    consistent for gps_rejoin_s (3 s) after the fix came back it is put back in GUIDED
    and re-assigned: the square completes with all four, nobody truly within 3 m."""
    faults = '[[sitl.fault]]\nkind = "gps_loss"\nvehicles = [2]\nat = 9.0\nduration = 4.0\n'
    path = write(tmp_path, "gps-back", faults)
    path.write_text(path.read_text().replace("hold = 6.0", "hold = 20.0"))
    out = fly(path, tmp_path / "f")
    said = out.stdout + out.stderr
    (flight,) = [p for p in (tmp_path / "f").iterdir() if p.is_dir()]
    summary = json.loads((flight / "summary.json").read_text())
    assert out.returncode == 0 and summary["result"] == "ok", said[-3000:]
    assert "not believed, held (BRAKE): vehicle 2" in said, said[-4000:]
    assert "EKF Failsafe" in said  # its own failsafe acted meanwhile
    assert "2: position believed again, rejoining" in said, said[-4000:]
    events = [json.loads(line) for line in (flight / "events.jsonl").read_text().splitlines()]
    held = next(e for e in events if e["kind"] == "degraded")
    back = next(e for e in events if e["kind"] == "rejoin")
    assert 4.0 + 3.0 - 1.0 <= back["mission_t"] - held["mission_t"] <= 4.0 + 3.0 + 3.0
    square = {s["name"]: s for s in summary["stages"]}["square"]
    assert square["completed"] and square["final_rms_m"] < 0.5
    assert summary["landed"] == 4 and not summary["dropped"]
    assert true_min_separation(flight / "truth.csv").min_m >= 3.0
    # the truth: vehicle 2 was back up at the square's 10 m a second before the land stage
    # (mission time is the simulator's less its start; the fault struck at 9.0 s simulated
    # and was seen within a report, so the offset is 9.0 - held["mission_t"] to 0.2 s)
    land = next(e for e in events if e["kind"] == "stage" and e["name"] == "land")
    rows = np.loadtxt(flight / "truth.csv", delimiter=",", skiprows=1)
    two = rows[rows[:, 1] == 2]
    at = land["mission_t"] - 1.0 + (9.0 - held["mission_t"])
    up = two[np.argmin(np.abs(two[:, 0] - at)), 7]
    assert abs(up - 10.0) < 1.0, up


@pytest.mark.slow  # a flight on the embedded SITL at x4
@pytest.mark.timeout(240)
def test_a_motor_failure_in_the_square_the_others_keep_clear_and_complete(tmp_path):
    """Issue 13's "a motor failure on one vehicle in formation: the others keep clear and
    complete". Vehicle 2's motor 1 stops in the square: it tumbles, falls and crashes
    ("Crash: Disarming"); seen disarmed in flight it leaves the mission at once, the other
    three are re-assigned and complete the square; the flight ends completed with losses
    (exit 3) naming it; nobody flying came within 3 m of another (truth)."""
    faults = '[[sitl.fault]]\nkind = "motor"\nvehicles = [2]\nat = 10.0\nmotor = 1\n'
    path = write(tmp_path, "motor", faults)
    out = fly(path, tmp_path / "f")
    said = out.stdout + out.stderr
    assert out.returncode == 3, said[-4000:]
    (flight,) = [p for p in (tmp_path / "f").iterdir() if p.is_dir()]
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["result"] == "completed with losses" and summary["landed"] == 4
    assert all(s["completed"] for s in summary["stages"]), summary["stages"]
    assert list(summary["left_on_their_own"]) == ["2"], summary
    assert summary["left_on_their_own"]["2"]["why"].startswith("disarmed in flight")
    assert "Crash: Disarming" in said  # the vehicle's own words, relayed
    assert true_min_separation(flight / "truth.csv").min_m >= 3.0
    rows = np.loadtxt(flight / "truth.csv", delimiter=",", skiprows=1)
    last = rows[rows[:, 0] == rows[:, 0].max()]
    assert (last[:, 7] < 0.2).all(), last
