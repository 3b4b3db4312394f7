"""The fast lane: the paper's whole mission (take-off, square, triangle, land) with the
bundled simulator in this process, joined to the ground station in memory, in virtual
time (tests/inprocess.py, tests/virtualtime.py). Same pass criteria as tests/test_fly.py,
which flies it over real UDP against the simulator process."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from inprocess import InProcessSitl, flying
from papers_mission import assert_papers_mission_passed
from virtualtime import run_virtual

from swarmgcs import mission as mission_mod
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Runner

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "square_triangle.toml"


async def fly_in_memory(m: mission_mod.Mission) -> tuple[dict, str, InProcessSitl]:
    sim = InProcessSitl.for_mission(m)
    rates = {"GLOBAL_POSITION_INT": 2.0 / m.law.T, "SYS_STATUS": 1.0, "GPS_RAW_INT": 1.0,
             "EXTENDED_SYS_STATE": 2.0}
    async with GroundStation(origin=m.sitl.home, stream_rates=rates) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        out = io.StringIO()
        runner = Runner(m, gcs, ids, out=out)
        summary = await runner.run()
        return summary, out.getvalue(), sim


@pytest.fixture(scope="module")
def paper_mission():
    m = mission_mod.load(MISSION)
    return run_virtual(fly_in_memory(m), timeout=600.0)


def test_the_papers_mission_flies_in_virtual_time(paper_mission):
    summary, said, _sim = paper_mission
    assert summary["result"] == "ok", said[-3000:]
    assert_papers_mission_passed(summary)
    assert summary["overruns"] == 0  # virtual time: every tick on its deadline
    assert summary["tick"]["missed"] == 0 and summary["tick"]["p99_ms"] > 0
    assert summary["sitl_realtime_factor"] is None  # the wall clock's mission time


def test_the_simulators_truth_agrees(paper_mission):
    """Safety by the simulator's truth, not the ground station's belief: every vehicle is
    on the ground, disarmed, and none was ever hit hard enough to be on its back."""
    _summary, _said, sim = paper_mission
    assert not sim.fleet.armed.any()
    assert (sim.world.position_enu[:, 2] < 0.05).all()
    assert sim.world.time_s > 60.0  # the whole mission was simulated
    up = sim.world.euler[:, :2]
    assert np.abs(up).max() < np.radians(5.0)  # resting flat
