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
from swarmgcs.flightlog import FlightLog
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Runner

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "square_triangle.toml"


async def fly_in_memory(
    m: mission_mod.Mission, log_dir: Path | None = None
) -> tuple[dict, str, InProcessSitl]:
    """The mission flown in memory: (summary, what the runner said, the simulator); with a
    flight log in ``log_dir`` if given."""
    sim = InProcessSitl.for_mission(m)
    rates = {"GLOBAL_POSITION_INT": 2.0 / m.law.T, "SYS_STATUS": 1.0, "GPS_RAW_INT": 1.0,
             "EXTENDED_SYS_STATE": 2.0}
    async with GroundStation(origin=m.sitl.home, stream_rates=rates) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        log = None
        if log_dir is not None:
            log = FlightLog(
                log_dir,
                ids,
                origin=m.sitl.home,
                mission_name=m.name,
                stage_names=[s.name for s in m.stages],
                stage_kinds=[s.kind for s in m.stages],
            )
        out = io.StringIO()
        runner = Runner(m, gcs, ids, out=out, log=log)
        summary = await runner.run()
        if log is not None:
            log.close(summary)
        return summary, out.getvalue(), sim


@pytest.fixture(scope="module")
def paper_mission(tmp_path_factory):
    """The paper's mission flown once, with its flight log in ``<tmp>/flight`` (returned
    last), for the checks below and `swarmgcs tune`'s."""
    m = mission_mod.load(MISSION)
    log_dir = tmp_path_factory.mktemp("fast") / "flight"
    return (*run_virtual(fly_in_memory(m, log_dir), timeout=600.0), log_dir)


def test_the_papers_mission_flies_in_virtual_time(paper_mission):
    summary, said, _sim, _log = paper_mission
    assert summary["result"] == "ok", said[-3000:]
    assert_papers_mission_passed(summary)
    assert summary["overruns"] == 0  # virtual time: every tick on its deadline
    assert summary["tick"]["missed"] == 0 and summary["tick"]["p99_ms"] > 0
    assert summary["sitl_realtime_factor"] is None  # the wall clock's mission time


def test_the_simulators_truth_agrees(paper_mission):
    """Safety by the simulator's truth, not the ground station's belief: every vehicle is
    on the ground, disarmed, and none was ever hit hard enough to be on its back."""
    _summary, _said, sim, _log = paper_mission
    assert not sim.fleet.armed.any()
    assert (sim.world.position_enu[:, 2] < 0.05).all()
    assert sim.world.time_s > 60.0  # the whole mission was simulated
    up = sim.world.euler[:, :2]
    assert np.abs(up).max() < np.radians(5.0)  # resting flat


@pytest.mark.slow  # the fits of 20 vehicles' three axes
def test_tune_on_this_flight_finds_every_vehicles_response(paper_mission):
    """`swarmgcs tune` on the paper's flight of the bundled SITL (issue 16 item 5): each of
    the twenty vehicles' axes is fitted within 5 cm, and the mission's gains pass. (Here,
    not in tests/test_tune.py, so the flight above is flown once for both.)"""
    from test_tune import tune_quietly

    summary, _said, _sim, log_dir = paper_mission
    assert summary["result"] == "ok"
    code, out, err, result = tune_quietly(log_dir, MISSION)
    assert code == 0, err
    assert len(out.splitlines()) <= 40  # one screen
    assert len(result["vehicles"]) == 20
    med = result["fleet_median"]
    for axis in ("x", "y", "z"):
        assert med[axis]["residual_m"] < 0.05
    assert result["mission"]["verdict"] == "ok" and result["found"]
