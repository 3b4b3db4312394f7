"""A chaos run (issue 13): the square and the triangle on the embedded SITL with a seeded
random schedule of faults (``sitl.faults.random_schedule``: links cut, a motor, a battery
draining, a GPS fix lost, a reboot, a vehicle refusing to arm). Whatever was drawn, by
the simulator's truth every vehicle ends on the ground and no two flying vehicles came
within 2 m; the exit code and the summary say what happened. More seeds by hand:
``python3 bench/chaos.py``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sitl.faults import random_schedule
from swarmgcs.link.ports import free_udp_block
from swarmgcs.truth import true_min_separation

ROOT = Path(__file__).resolve().parents[1]
VEHICLES = 6
FAULTS = 3
WINDOW_S = (8.0, 40.0)
"""s of simulated time the faults strike in: the climb, the square and the triangle."""

MISSION = """name = "chaos-{seed}"
[sitl]
count = {count}
layout = "grid"
spread = 16.0
seed = 3
speedup = 4.0
base_port = {port}
{faults}
[swarm]
min_vehicles = 1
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
hold = 4.0
timeout = 45.0
[[stage]]
kind = "formation"
name = "triangle"
shape = "triangle"
spacing = 8.0
altitude = 10.0
tolerance = 0.5
hold = 4.0
timeout = 45.0
[[stage]]
kind = "land"
timeout = 90.0
[safety]
abort_separation = 1.0
geofence_radius = 200.0
"""


def mission_faults(tables: list[dict]) -> str:
    """The drawn ``[[fault]]`` tables as the mission's ``[[sitl.fault]]`` (JSON's numbers,
    strings and lists are TOML's)."""
    return "".join(
        "[[sitl.fault]]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in t.items())
        for t in tables
    )


def fly_chaos(tmp_path: Path, seed: int) -> tuple[subprocess.CompletedProcess, Path, list]:
    tables = random_schedule(seed, VEHICLES, count=FAULTS, start_s=WINDOW_S[0], end_s=WINDOW_S[1])
    path = tmp_path / f"chaos-{seed}.toml"
    port = free_udp_block(VEHICLES, 28000)
    path.write_text(
        MISSION.format(seed=seed, count=VEHICLES, port=port, faults=mission_faults(tables))
    )
    out = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "fly", str(path), "--log-dir", str(tmp_path / "f"),
         "--no-report"],
        capture_output=True, text=True, timeout=400, cwd=ROOT,
    )  # fmt: skip
    (flight,) = [p for p in (tmp_path / "f").iterdir() if p.is_dir()]
    return out, flight, tables


def assert_survived(out: subprocess.CompletedProcess, flight: Path, tables: list) -> dict:
    said = out.stdout[-4000:] + out.stderr[-3000:]
    assert "Traceback" not in said, said
    summary = json.loads((flight / "summary.json").read_text())
    expected = {"ok": 0, "completed with losses": 3}.get(summary["result"], 1)
    assert out.returncode == expected, (summary["result"], said)
    # the simulator's truth: nobody flying came within 2 m of another ...
    truth = true_min_separation(flight / "truth.csv")
    assert truth.min_m >= 2.0, (truth, tables)
    # ... and every vehicle is down at the end, whatever struck it
    rows = np.loadtxt(flight / "truth.csv", delimiter=",", skiprows=1)
    last = rows[rows[:, 0] == rows[:, 0].max()]
    assert len(last) == VEHICLES and (last[:, 7] < 0.3).all(), (last[:, [1, 7]], tables)
    # what happened is said: a vehicle cut off for good in the air is lost (not "ok"), one
    # that refused to arm is left out with its reason
    for t in tables:
        (v,) = t["vehicles"]
        if t["kind"] == "link_down" and "duration" not in t and t["direction"] != "up":
            assert str(v) in summary["lost"] and summary["result"] != "ok", (t, summary)
        if t["kind"] == "motor":
            # struck in the air (by the truth), it fell: named (lost, or left on its own:
            # disarmed in a formation, or crashed while coming down) and the result a loss;
            # struck on the ground it never flew again, and nothing need be said
            mine = rows[(rows[:, 1] == v) & (rows[:, 0] >= t["at"])]
            fell = str(v) in summary["lost"] or str(v) in summary["left_on_their_own"]
            if mine.size and mine[0, 7] > 1.0:
                assert fell, (t, summary)
            assert not fell or summary["result"] != "ok", (t, summary)
        if t["kind"] == "refuse_arm":
            assert "Compass not calibrated" in summary["dropped"].get(str(v), ""), summary
    return summary


@pytest.mark.slow  # a flight on the embedded SITL at x4
@pytest.mark.timeout(420)
@pytest.mark.parametrize("seed", [3])
def test_a_seeded_chaos_run_lands_everyone_and_nobody_is_hit(tmp_path, seed):
    out, flight, tables = fly_chaos(tmp_path, seed)
    assert_survived(out, flight, tables)
