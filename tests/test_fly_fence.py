"""The geofence holds on the wire (issue 13): a setpoint outside ``[safety] geofence_*``
is never sent, by the simulator's truth. The bundled simulator in process, in virtual time.

Four vehicles fly a custom formation 10 m up: one goal at the origin, three on a ring of
6 m about it, inside a fence of 7.5 m and 12 m up (setpoints held within 6.5 m and under
11 m: the fence less its 1 m margin). 12 s into the formation the vehicle at the centre
goes silent for good; the ground station finds it lost and its keep-out
(``lost_keepout_margin_m = 8``: every ring goal inside it) pushes the three others outward
and up, away from it, toward the fence. Measured by the simulator's truth: with the clamp
disabled (``Rules.clamp`` returning the setpoints as given) they are driven 11.1 m from the
origin, 3.6 m beyond the fence, and the ring times out; with it they go no further than
7.15 m and 11.04 m up, and the ring completes (held at the fence, 1.1 m RMS from goals).
"""

from __future__ import annotations

import asyncio
import io
import math
from pathlib import Path

import numpy as np
import pytest
from inprocess import InProcessSitl, flying
from virtualtime import run_virtual

from swarmgcs import mission as mission_mod
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Runner

FENCE_M = 7.5
CEILING_M = 12.0
TOLERANCE_M = 0.0
"""m: how far beyond the fence a vehicle's true position may go (the 1 m margin of the
setpoints is what absorbs its tracking error)."""
MISSION = f"""
name = "fence"
[sitl]
params.LAND_SPEED = 150  # land at 1.5 m/s (default 0.5): not what this tests
count = 4
home = [47.397742, 8.545594, 488.0]
layout = "grid"
spread = 8.0
seed = 3
[control]
T = 0.1
[safety]
geofence_radius = {FENCE_M}
geofence_max_altitude = {CEILING_M}
lost_keepout_cap_m = 0.0
lost_keepout_margin_m = 8.0
on_timeout = "continue"
[[stage]]
kind = "takeoff"
altitude = 5.0
timeout = 40.0
[[stage]]
kind = "formation"
name = "ring"
shape = "custom"
offsets = [[0.0, 0.0], [6.0, 0.0], [-3.0, 5.196], [-3.0, -5.196]]
altitude = 10.0
tolerance = 1.5
hold = 25.0
timeout = 60.0
[[stage]]
kind = "land"
timeout = 90.0
"""
SILENT_AFTER_S = 12.0
"""s into the ring: the centre vehicle falls silent (for good)."""


async def fly_fenced(path: Path):
    """Returns (summary, the runner's events, what it said, truth)."""
    m = mission_mod.load(path)
    sim = InProcessSitl.for_mission(m)
    events: list[tuple[str, dict]] = []
    truth: dict = {"max_r_m": 0.0, "max_z_m": 0.0, "max_r_ring_m": 0.0}
    truth.update(centre=None, silent_at=None)
    async with GroundStation(origin=m.sitl.home) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        runner = Runner(m, gcs, ids, out=io.StringIO(), on_event=lambda k, f: events.append((k, f)))

        async def watch() -> None:
            ring_at = None
            while True:
                await asyncio.sleep(0.05)
                now = sim.world.time_s
                p = sim.world.position_enu
                r = np.hypot(p[:, 0], p[:, 1])
                truth["max_r_m"] = max(truth["max_r_m"], float(r.max()))
                truth["max_z_m"] = max(truth["max_z_m"], float(p[:, 2].max()))
                if runner.status.stage == "ring" and runner.status.goals is not None:
                    ring_at = now if ring_at is None else ring_at
                    if truth["centre"] is None:
                        g = runner.status.goals
                        k = int(np.argmin(np.hypot(g[:, 0], g[:, 1])))
                        truth["centre"] = runner.sysids[k]
                    if truth["silent_at"] is None and now - ring_at >= SILENT_AFTER_S:
                        sim.link.silenced.add(truth["centre"] - 1)  # row = system id - 1
                        truth["silent_at"] = now
                    if truth["silent_at"] is not None:
                        truth["max_r_ring_m"] = max(truth["max_r_ring_m"], float(r.max()))

        watcher = asyncio.ensure_future(watch())
        try:
            summary = await runner.run()
        finally:
            watcher.cancel()
        return summary, events, runner.out.getvalue(), truth


@pytest.mark.slow  # a whole mission in virtual time
def test_no_setpoint_outside_the_geofence_is_sent_so_no_vehicle_leaves_it(tmp_path):
    path = tmp_path / "fence.toml"
    path.write_text(MISSION)
    summary, events, said, truth = run_virtual(fly_fenced(path), timeout=900.0)
    centre = truth["centre"]
    assert truth["silent_at"] is not None, said[-3000:]
    ring = sorted({1, 2, 3, 4} - {centre})
    # pushed outward for the rest of the stage, yet truly inside the fence all flight long
    assert truth["max_r_m"] <= FENCE_M + TOLERANCE_M, (truth, said[-3000:])
    assert truth["max_z_m"] <= CEILING_M + TOLERANCE_M, (truth, said[-3000:])
    assert truth["max_r_ring_m"] > 6.2, truth  # the push did act: past the goals' 6 m
    # the operator was told once per vehicle in the ring stage, naming the vehicles
    stage_of: list[str] = []
    told: list[int] = []
    for kind, f in events:
        if kind == "stage":
            stage_of.append(f["name"])
        elif kind == "fence" and stage_of[-1] == "ring":
            told.extend(f["sysids"])
            assert "held inside the geofence" in f["text"]
    assert sorted(told) == ring, (told, said[-3000:])
    assert "setpoints held inside the geofence (7.5 m from the origin" in said
    clamps = summary["fence_clamps"]
    assert sorted(int(s) for s in clamps) == ring and min(clamps.values()) >= 10, clamps
    assert str(centre) not in clamps
    ring_stage = {s["name"]: s for s in summary["stages"]}["ring"]
    assert ring_stage["completed"], summary["stages"]  # held at the fence, not dragged off
    assert summary["landed"] == 3 and summary["lost"][str(centre)]["heard_again"] is False
    assert math.isfinite(summary["min_separation_m"]) and summary["min_separation_m"] > 3.0
