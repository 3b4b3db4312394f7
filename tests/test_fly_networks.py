"""More than 250 vehicles in one `swarmgcs fly` (issue 15): the embedded SITL's system ids
wrap past 250 (vehicle i is system id (i - 1) % 250 + 1, on its own port), so the ground
station opens one network per 250 ports and names vehicles network * 256 + system id.
The vehicle ids must be the same everywhere: the mission's faults, the link, the summary,
the flight log and the simulator's truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from swarmgcs import mission as mission_mod
from swarmgcs.fly import EmbeddedSitl
from swarmgcs.link.ports import free_udp_block
from swarmgcs.truth import true_min_separation

ROOT = Path(__file__).resolve().parents[1]

MISSION = """name = "networks"
[sitl]
params.LAND_SPEED = 150  # land at 1.5 m/s (default 0.5): not what this tests
count = {count}
layout = "random"
spread = 100.0
min_separation = 4.0
seed = 3
base_port = {port}
{faults}
[swarm]
min_vehicles = {min_vehicles}
[control]
T = 0.1
k_v = 0.3
r_s = 3.0
[[stage]]
kind = "takeoff"
altitude = 8.0
[[stage]]
kind = "formation"
name = "grid"
shape = "grid"
spacing = 5.0
altitude = 12.0
tolerance = 0.5
hold = 2.0
timeout = 150.0
[[stage]]
kind = "land"
timeout = 120.0
[safety]
geofence_radius = 400.0
abort_separation = 1.0
"""


def write(tmp_path: Path, count: int, faults: str = "", min_vehicles: int | None = None) -> Path:
    path = tmp_path / "networks.toml"
    port = free_udp_block(count, 27000)
    text = MISSION.format(count=count, port=port, faults=faults, min_vehicles=min_vehicles or count)
    path.write_text(text)
    return path


def test_the_embedded_sitl_gives_one_network_per_250_vehicles(tmp_path):
    m = mission_mod.load(write(tmp_path, 600))
    sitl = EmbeddedSitl(m, 1.0)
    base = sitl.base_port
    assert sitl.networks == [
        f"udpout:127.0.0.1:{base}-{base + 249}",
        f"udpout:127.0.0.1:{base + 250}-{base + 499}",
        f"udpout:127.0.0.1:{base + 500}-{base + 599}",
    ]
    ids = sitl.vehicle_ids
    assert len(ids) == len(set(ids)) == 600
    assert ids[:2] == [1, 2] and ids[249] == 250
    assert ids[250] == 257 and ids[499] == 506 and ids[500] == 513 and ids[-1] == 612


def test_a_truth_log_past_250_names_the_pair_by_vehicle_id(tmp_path):
    # two samples of 252 vehicles; system ids wrap, the closest pair is vehicles 2 and 252
    # (system ids 2 and 2 on the wire), 0.5 m apart at 5 m up
    path = tmp_path / "truth.csv"
    rows = ["t_s,sysid,lat,lon,alt_m,east_m,north_m,up_m"]
    for t in (0.0, 0.1):
        for i in range(252):
            east = 10.0 * i if i != 251 else 10.0 * 1 + 0.5
            rows.append(f"{t:.3f},{i % 250 + 1},0,0,0,{east},0,5.0")
    path.write_text("\n".join(rows) + "\n")
    ids = [(i // 250) * 256 + i % 250 + 1 for i in range(252)]
    sep = true_min_separation(path, vehicle_ids=ids)
    assert sep.min_m == pytest.approx(0.5)
    assert sep.pair == (2, 258)
    assert true_min_separation(path).pair == (2, 2)  # what the wire's ids alone would say


@pytest.mark.slow
def test_260_vehicles_on_two_networks_fly_a_grid_and_land(tmp_path):
    # vehicle 258 (network 1, system id 2) refuses to arm: the fault, the refusal and the
    # summary all name it 258, and the other 259 fly on
    fault = (
        '[[sitl.fault]]\nkind = "refuse_arm"\nvehicles = [258]\nat = 0.0\n'
        'text = "PreArm: Compass not calibrated"\n'
    )
    path = write(tmp_path, 260, fault, min_vehicles=250)
    proc = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "fly", str(path), "--log-dir", str(tmp_path),
         "--no-report"],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )  # fmt: skip
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    assert "260 vehicles ready: 1-250, 257-266" in out
    flight = next(p for p in tmp_path.iterdir() if p.is_dir())
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["vehicles"] == 260
    assert summary["landed"] == 260
    assert list(summary["dropped"]) == ["258"]
    assert "Compass not calibrated" in summary["dropped"]["258"]
    grid = summary["stages"][1]
    assert grid["completed"] and grid["final_rms_m"] <= 0.5
    truth = true_min_separation(
        flight / "truth.csv", vehicle_ids=list(range(1, 251)) + list(range(257, 267))
    )
    assert truth.min_m >= 2.5, truth
    assert summary["true_min_separation_m"] == pytest.approx(truth.min_m, abs=1e-3)
    # the flight record names the same vehicles (258 too: it was ready, then left out)
    record = json.loads((flight / "record.json").read_text())
    assert record["vehicle_ids"] == list(range(1, 251)) + list(range(257, 267))
