"""A vehicle lost in flight is kept clear of (issue 13), by the simulator's truth.

The paper's mission in memory and virtual time (tests/inprocess.py): 12 s into the square
(every vehicle at its place) vehicle 5's radio goes silent both ways. It hovers at its last
setpoint until its GCS failsafe lands it where it is. The ground station finds it lost
after 5 s, re-assigns the other 19 to the triangle, and keeps clear of its keep-out (its
last known position and the column below it, swarmgcs/obstacles.py).

Measured with the keep-out off (the law's point repulsion at its last position only): the
others passed 1.75 m from where vehicle 5 really was, against the plan's 3 m; with it,
4.10 m (`python3 bench/lost_keepout.py`, this test's scenario).
"""

from __future__ import annotations

import asyncio
import dataclasses
import io
import math
from pathlib import Path

import numpy as np
import pytest
from inprocess import InProcessSitl, flying
from test_fly_disarmed import MISSION as DISARMED_MISSION
from test_fly_disarmed import ROW as DISARMED_ROW
from test_fly_disarmed import fly_disarming
from virtualtime import run_virtual

from swarmgcs import fly, obstacles
from swarmgcs import mission as mission_mod
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Runner

ROOT = Path(__file__).resolve().parents[1]
LOST_ROW = 4  # vehicle 5
SILENT_AFTER_S = 12.0  # s into the square


async def fly_losing_one(row: int = LOST_ROW, after_s: float = SILENT_AFTER_S,
                         keep_out: bool = True):  # fmt: skip
    """The paper's mission in memory, vehicle ``row + 1`` silent ``after_s`` into the
    square; ``keep_out=False`` turns the keep-outs off (bench/lost_keepout.py's control).
    Returns (summary, what the runner said, truth, the simulator)."""
    m = mission_mod.load(ROOT / "missions" / "square_triangle.toml")
    # landing at 1.5 m/s (LAND_SPEED 150, default 50): 13 s less of the descent to simulate
    m = dataclasses.replace(m, sitl=dataclasses.replace(m.sitl, params={"LAND_SPEED": 150.0}))
    sim = InProcessSitl.for_mission(m)
    rates = {"GLOBAL_POSITION_INT": 2.0 / m.law.T, "SYS_STATUS": 1.0, "GPS_RAW_INT": 1.0,
             "EXTENDED_SYS_STATE": 2.0}  # fmt: skip
    truth: dict[str, object] = {"min_m": math.inf, "silent_at": None, "where": None}
    async with GroundStation(origin=m.sitl.home, stream_rates=rates) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        runner = Runner(m, gcs, ids, out=io.StringIO())
        if not keep_out:
            none = obstacles.keep_out(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0),
                                      cap_m=0.0, margin_m=0.0)  # fmt: skip
            runner.keep_outs = lambda: none  # type: ignore[method-assign]

        async def watch() -> None:
            square_at = None
            while True:
                await asyncio.sleep(0.05)
                p = sim.world.position_enu
                if runner.status.stage == "square" and square_at is None:
                    square_at = sim.world.time_s
                due = square_at is not None and sim.world.time_s - square_at >= after_s
                if due and truth["silent_at"] is None:
                    sim.link.silenced.add(row)
                    truth["silent_at"] = sim.world.time_s
                    truth["where"] = p[row].copy()
                if truth["silent_at"] is not None and p[row, 2] > 0.3:
                    others = np.flatnonzero(p[:, 2] > 1.0)
                    others = others[others != row]
                    if others.size:
                        d = float(np.linalg.norm(p[others] - p[row], axis=1).min())
                        truth["min_m"] = min(truth["min_m"], d)

        watcher = asyncio.ensure_future(watch())
        try:
            summary = await runner.run()
        finally:
            watcher.cancel()
        return summary, runner.out.getvalue(), truth, sim


@pytest.mark.slow  # the paper's whole mission in virtual time: about 15 s of CPU
@pytest.mark.timeout(300)
def test_the_others_keep_clear_of_a_vehicle_lost_in_the_square():
    summary, said, truth, sim = run_virtual(fly_losing_one(), timeout=600.0)
    assert truth["silent_at"] is not None
    assert truth["min_m"] >= 3.0, (truth, said[-3000:])  # 1.75 m without the keep-out
    stages = {s["name"]: s for s in summary["stages"]}
    assert stages["triangle"]["completed"], said[-3000:]
    assert stages["triangle"]["final_rms_m"] < 0.5
    assert summary["landed"] == 19 and summary["result"] == "completed with losses"
    assert fly.exit_code(summary) == 3 and fly.exit_code({**summary, "result": "ok"}) == 0
    lost = summary["lost"]
    assert list(lost) == ["5"]
    where = np.array(lost["5"]["enu_m"])
    assert np.linalg.norm(where - truth["where"]) < 1.0  # where it really was when it fell silent
    assert 17.0 - 1.0 < lost["5"]["last_heard_s"] < truth["silent_at"] + 0.5
    assert "vehicle 5 lost: last heard at" in said
    # its own failsafe landed it (the simulator's truth), under the place it was lost
    assert sim.world.position_enu[LOST_ROW, 2] < 0.1
    assert np.linalg.norm(sim.world.position_enu[LOST_ROW, :2] - truth["where"][:2]) < 1.0


@pytest.mark.slow  # two missions of five in virtual time, a few seconds of CPU each
@pytest.mark.parametrize("min_vehicles", [None, 5])
def test_a_vehicle_lost_in_the_climb(tmp_path, min_vehicles):
    """Vehicle 3's radio goes silent in the climb, 1.5 m up. Found lost, it is told, sent LAND
    blind and kept clear of, and the other four climb on and fly the square; with
    ``[swarm] min_vehicles = 5`` four are too few and the mission ends, every vehicle
    brought down (the truth)."""
    path = tmp_path / "climb.toml"
    text = DISARMED_MISSION.format(hold=3.0)
    if min_vehicles:
        text = text.replace("[sitl]", f"[swarm]\nmin_vehicles = {min_vehicles}\n[sitl]", 1)
    path.write_text(text)

    def silence(sim) -> None:
        sim.link.silenced.add(DISARMED_ROW)

    summary, said, truth = run_virtual(
        fly_disarming(path, silence, stage="takeoff", after_s=0.0, above_m=1.5), timeout=400.0
    )
    assert 1.5 < truth["z"] < 4.5, truth  # climbing to 5 m when it fell silent
    assert "vehicle 3 lost: last heard at" in said and "LAND sent blind" in said, said[-2000:]
    assert list(summary["lost"]) == ["3"]
    if min_vehicles is None:
        assert "vehicle 3 lost in the climb; the other 4 climb on" in said, said[-2000:]
        assert all(s["completed"] for s in summary["stages"]), summary["stages"]
        assert summary["result"] == "completed with losses"
    else:
        assert summary["result"] == "vehicles [3] lost: 4 left, [swarm] min_vehicles is 5"
        assert fly.exit_code(summary) == 1
    assert summary["landed"] == 4 and truth["min_m"] >= 2.0, truth
    others = np.arange(5) != DISARMED_ROW
    assert (truth["final_z"][others] < 0.3).all(), truth
    if min_vehicles is None:  # the mission outlasts its descent: LAND, blind
        assert truth["down_at"] - truth["at"] < 30.0 and truth["final_z"][DISARMED_ROW] < 0.3
