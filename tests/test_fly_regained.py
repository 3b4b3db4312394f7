"""A lost vehicle heard again (issue 13): landed, or back in the formation, by
``[safety] on_regained``; heard again on the ground, marked landed. Safety by the
simulator's truth. The bundled simulator in process, in virtual time.

Vehicle 3's radio goes silent both ways 8 s into a square held 10 m up. The ground
station finds it lost after 5 s (the others re-form without it, keeping clear of it), and
its own GCS failsafe (FS_GCS_ENABLE = 5, FS_GCS_TIMEOUT = 5 s) switches it to LAND. Its
radio comes back 12 s after it went silent, while it is still descending (at 0.5 m/s
from 10 m), or 30 s after, when it has landed and disarmed.
"""

from __future__ import annotations

import asyncio
import io
import math
from pathlib import Path

import pytest
from inprocess import InProcessSitl, airborne_min_distance, flying
from virtualtime import run_virtual

from swarmgcs import fly
from swarmgcs import mission as mission_mod
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Runner

MISSION = """
name = "regained"
[sitl]
params.LAND_SPEED = 150  # land at 1.5 m/s (default 0.5): not what this tests
count = 5
home = [47.397742, 8.545594, 488.0]
layout = "grid"
spread = 12.0
seed = 4
[control]
T = 0.1
[safety]
{safety}
[[stage]]
kind = "takeoff"
altitude = 5.0
timeout = 40.0
[[stage]]
kind = "formation"
name = "square"
shape = "square"
spacing = 6.0
altitude = 10.0
tolerance = 0.5
hold = {hold}
timeout = 200.0
[[stage]]
kind = "land"
timeout = 90.0
"""
ROW = 2  # vehicle 3
SILENT_AFTER_S = 8.0  # s into the square
SILENT_FOR_S = 12.0


async def fly_regaining(path: Path, back_after_s: float = SILENT_FOR_S):
    """Returns (summary, what the runner said, truth)."""
    m = mission_mod.load(path)
    sim = InProcessSitl.for_mission(m)
    truth: dict = {"min_m": math.inf, "silent_at": None, "back_at": None, "z_back": None}
    async with GroundStation(origin=m.sitl.home) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        runner = Runner(m, gcs, ids, out=io.StringIO())

        async def watch() -> None:
            square_at = None
            while True:
                await asyncio.sleep(0.05)
                now = sim.world.time_s
                p = sim.world.position_enu
                if runner.status.stage == "square" and square_at is None:
                    square_at = now
                silent, back = truth["silent_at"], truth["back_at"]
                if square_at is not None and silent is None and now - square_at >= SILENT_AFTER_S:
                    sim.link.silenced.add(ROW)
                    truth["silent_at"] = now
                if silent is not None and back is None and now - silent >= back_after_s:
                    sim.link.silenced.discard(ROW)
                    truth["back_at"], truth["z_back"] = now, float(p[ROW, 2])
                truth["min_m"] = min(truth["min_m"], airborne_min_distance(p))

        watcher = asyncio.ensure_future(watch())
        try:
            summary = await runner.run()
        finally:
            watcher.cancel()
        truth["final_z"] = sim.world.position_enu[:, 2].copy()
        return summary, runner.out.getvalue(), truth


def write(tmp_path: Path, safety: str, hold: float = 25.0) -> Path:
    path = tmp_path / "regained.toml"
    path.write_text(MISSION.format(safety=safety, hold=hold))
    return path


@pytest.mark.slow  # a mission in virtual time, a few seconds of CPU each
@pytest.mark.parametrize("policy", ["land", "rejoin"])
def test_a_vehicle_heard_again_in_the_air_lands_or_rejoins_by_policy(tmp_path, policy):
    path = write(tmp_path, f'on_regained = "{policy}"')
    summary, said, truth = run_virtual(fly_regaining(path), timeout=900.0)
    assert truth["back_at"] is not None and truth["z_back"] > 2.0, truth  # back in the air
    assert truth["min_m"] >= 2.0, (truth, said[-3000:])
    assert summary["result"] == "ok" and fly.exit_code(summary) == 0, said[-3000:]
    assert summary["landed"] == 5 and (truth["final_z"] < 0.1).all()
    lost = summary["lost"]["3"]
    assert lost["heard_again"]
    square = {s["name"]: s for s in summary["stages"]}["square"]
    assert square["completed"] and square["final_rms_m"] < 0.5
    if policy == "land":
        assert lost["outcome"] == "landed where heard again"
        assert "vehicle 3 heard again at" in said and "landing it where it is" in said
        assert "back: 3" not in said  # never re-assigned
    else:
        assert lost["outcome"] == "rejoined", said[-3000:]
        assert "vehicle 3 back in the guided mode: rejoining the formation" in said
        assert "back: 3: re-assigning 5" in said


@pytest.mark.slow
def test_a_vehicle_heard_again_on_the_ground_is_marked_landed(tmp_path):
    """Silent for 30 s: its failsafe has landed and disarmed it by the time it is heard."""
    path = write(tmp_path, 'on_regained = "rejoin"', hold=40.0)
    summary, said, truth = run_virtual(fly_regaining(path, back_after_s=30.0), timeout=900.0)
    assert truth["z_back"] < 0.1, truth
    lost = summary["lost"]["3"]
    assert lost["heard_again"] and lost["outcome"] == "landed", said[-3000:]
    assert "vehicle 3 heard again, on the ground: marked landed" in said
    assert summary["result"] == "ok" and summary["landed"] == 5
