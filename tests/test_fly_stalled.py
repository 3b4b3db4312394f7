"""A ground station that cannot keep its tick (a loaded field laptop, a long pause): the
paper's mission in memory and virtual time, 30 % of the formation ticks followed by a stall
of 0.5-2 s. Meanwhile each ArduPilot vehicle flies its last position+velocity target on at
its velocity until GUID_TIMEOUT stops it; the runner sets that to three periods T before
arming (``ArduPilot.stall_params``). Measured (``python3 bench/stalled_gcs.py --seeds 0-1``
and ``--no-stall-stop``): at the default 3 s two vehicles came truly 1.62 m apart (seed 1)
and the triangle overshot 0.37 m (seed 0); stopped after 0.3 s, no closer than 3.10 m and
no overshoot, the square slower (44-48 s against 21-22 s). Safety by the simulator's truth.
"""

from __future__ import annotations

import asyncio
import io
import math
from pathlib import Path

import numpy as np
import pytest
from inprocess import InProcessSitl, airborne_min_distance, flying
from virtualtime import run_virtual

from swarmgcs import mission as mission_mod
from swarmgcs.link.autopilots.ardupilot import ArduPilot
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Runner

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "square_triangle.toml"


async def fly_stalled(seed: int, p: float, lo: float, hi: float):
    """The paper's mission with stalls after a fraction ``p`` of the formation ticks, each
    uniform in [lo, hi] s; returns (summary, truth)."""
    m = mission_mod.load(MISSION)
    sim = InProcessSitl.for_mission(m)
    rates = {"GLOBAL_POSITION_INT": 2.0 / m.law.T, "SYS_STATUS": 1.0, "GPS_RAW_INT": 1.0,
             "EXTENDED_SYS_STATE": 2.0}  # fmt: skip
    truth = {"min_m": math.inf}
    rng = np.random.default_rng(seed)
    async with GroundStation(origin=m.sitl.home, stream_rates=rates) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        runner = Runner(m, gcs, ids, out=io.StringIO())
        on_time = runner._next_tick

        async def late(pacer, started) -> None:
            if runner.status.stage in ("square", "triangle") and rng.random() < p:
                await asyncio.sleep(float(rng.uniform(lo, hi)))  # the ground station stalls
            await on_time(pacer, started)

        runner._next_tick = late  # type: ignore[method-assign]

        async def watch() -> None:
            while True:
                await asyncio.sleep(0.05)
                q = sim.world.position_enu
                truth["min_m"] = min(truth["min_m"], airborne_min_distance(q))

        watcher = asyncio.ensure_future(watch())
        try:
            summary = await runner.run()
        finally:
            watcher.cancel()
    return summary, truth


@pytest.mark.slow  # the paper's mission in virtual time, stalled: about 30 s of CPU
@pytest.mark.timeout(400)
def test_a_stalling_ground_station_stops_the_vehicles_instead_of_letting_them_coast():
    summary, truth = run_virtual(fly_stalled(1, 0.3, 0.5, 2.0), timeout=3600.0)
    assert summary["overruns"] > 200  # it really stalled: deadlines missed
    assert summary["result"] == "ok", summary["result"]
    # every ArduPilot vehicle was set to stop its target 3 periods after the last setpoint
    held = summary["failsafe_params"]
    assert len(held) == 20 and all(p["GUID_TIMEOUT"] == pytest.approx(0.3) for p in held.values())
    assert truth["min_m"] >= 3.0, truth  # 1.62 m with GUID_TIMEOUT left at 3 s
    triangle = next(s for s in summary["stages"] if s["name"] == "triangle")
    assert triangle["max_overshoot_m"] < 0.1, triangle


def test_the_stall_stop_is_three_periods_within_arducopters_range():
    ap = ArduPilot()
    assert ap.stall_params(0.1) == {"GUID_TIMEOUT": 0.3}
    assert ap.stall_params(0.31) == {"GUID_TIMEOUT": 0.93}  # the 57600 baud radio's T
    assert ap.stall_params(0.01) == {"GUID_TIMEOUT": 0.1}
    assert ap.stall_params(4.0) == {"GUID_TIMEOUT": 5.0}
    assert ap.failsafe_params("land", 0.1) == {"FS_GCS_ENABLE": 5, "GUID_TIMEOUT": 0.3}
    assert ap.failsafe_params("land") == {"FS_GCS_ENABLE": 5}
