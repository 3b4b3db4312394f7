"""A vehicle that never does what it is asked does not end the swarm's mission: it is
named with its own reason and left out while ``[swarm] min_vehicles`` remain (issue 12).
The bundled simulator in process, in virtual time (the fast lane)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from inprocess import InProcessSitl, flying
from virtualtime import run_virtual

from swarmgcs import mission as mission_mod
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Runner

MISSION = """
name = "fly-on"
[swarm]
{swarm}
[sitl]
params.LAND_SPEED = 150  # land at 1.5 m/s (default 0.5): not what this tests
count = 4
home = [47.397742, 8.545594, 488.0]
layout = "grid"
spread = 12.0
seed = 2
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
spacing = 6.0
altitude = 8.0
tolerance = 0.5
hold = 1.0
timeout = 60.0
[[stage]]
kind = "land"
timeout = 60.0
"""
REFUSER = 2
"""Vehicle index (system id 3) whose battery is below its arming voltage, for good."""


def refuses_to_arm(sim: InProcessSitl) -> None:
    assert sim.fleet.set_param(REFUSER, "BATT_ARM_VOLT", 14.0)  # its battery gives 12.6 V


def nearly_empty(sim: InProcessSitl) -> None:
    """Vehicle 3's battery at 20 %: its autopilot would arm it (no arming voltage set)."""
    vs = sim.fleet.states
    vs.battery_used_mah[REFUSER] = 0.8 * vs.params["BATT_CAPACITY"][REFUSER]


async def fly(path: Path, prepare=refuses_to_arm) -> tuple[dict, str, InProcessSitl]:
    m = mission_mod.load(path)
    sim = InProcessSitl.for_mission(m)
    prepare(sim)
    async with GroundStation(origin=m.sitl.home) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=4, timeout=30.0, min_fix=3)
        out = io.StringIO()
        summary = await Runner(m, gcs, ids, out=out).run()
        return summary, out.getvalue(), sim


def write(tmp_path: Path, swarm: str) -> Path:
    path = tmp_path / "fly_on.toml"
    path.write_text(MISSION.format(swarm=swarm))
    return path


@pytest.mark.slow  # a whole mission in virtual time (15-35 s of CPU)
def test_a_vehicle_that_never_arms_is_left_out_and_the_others_fly_the_mission(tmp_path):
    summary, said, sim = run_virtual(fly(write(tmp_path, "min_vehicles = 3")), timeout=300)
    assert summary["result"] == "ok", said[-3000:]
    assert [s["completed"] for s in summary["stages"]] == [True, True, True]
    assert summary["stages"][1]["final_rms_m"] < 0.5
    assert list(summary["dropped"]) == ["3"]
    assert "Arm: Battery 1 below minimum arming voltage" in summary["dropped"]["3"]
    assert "vehicle 3: COMPONENT_ARM_DISARM refused with MAV_RESULT FAILED" in said
    assert "flying on with the other 3 (at least 3 needed)" in said
    # progress lines print "-" where a figure does not apply (no goal during take-off)
    assert "takeoff    RMS      - m" in said and "nan" not in said and " inf " not in said
    # the simulator's truth: three flew the square and landed, vehicle 3 never left the ground
    assert summary["landed"] == 4 and not sim.fleet.armed.any()
    assert sim.world.time_s > 20.0
    assert (sim.world.position_enu[:, 2] < 0.05).all()


@pytest.mark.slow  # a whole mission in virtual time (15-35 s of CPU)
def test_by_default_every_vehicle_is_needed_and_nobody_is_left_in_the_air(tmp_path):
    summary, said, sim = run_virtual(fly(write(tmp_path, "")), timeout=300)
    assert "arming" in summary["result"] and "1 of 4 vehicles failed" in summary["result"]
    assert "[swarm] min_vehicles is 4: the mission ends" in said
    assert summary["stages"] == [] or not summary["stages"][0]["completed"]
    assert not sim.fleet.armed.any()
    assert np.all(sim.world.position_enu[:, 2] < 0.05)


def test_fewer_vehicles_than_expected_fly_only_if_min_vehicles_allow(capsys):
    """Five expected on a shared link, four answer: with min_vehicles = 4 the mission
    starts with them and names the missing one; with 5 it refuses, naming it too."""
    import pytest

    from swarmgcs import fly as fly_mod

    async def ready(min_vehicles):
        sim = InProcessSitl.build(4, home=(47.397742, 8.545594, 488.0), layout="grid")
        async with GroundStation(origin=(47.397742, 8.545594, 488.0)) as gcs, flying(sim, gcs):
            return await fly_mod._wait_ready(gcs, 5, min_vehicles)

    assert run_virtual(ready(4), timeout=120) == [1, 2, 3, 4]
    err = capsys.readouterr().err
    assert "4 of 5 vehicles ready; missing 5; flying with them" in err
    with pytest.raises(fly_mod.FlyError, match=r"missing 5 \(\[swarm\] min_vehicles is 5\)"):
        run_virtual(ready(5), timeout=120)


TAKEOFF_ONLY = """
name = "takeoff-lost"
[sitl]
params.LAND_SPEED = 150  # land at 1.5 m/s (default 0.5): not what this tests
count = 3
home = [47.397742, 8.545594, 488.0]
layout = "grid"
spread = 10.0
seed = 3
[[stage]]
kind = "takeoff"
altitude = 5.0
timeout = 40.0
[[stage]]
kind = "land"
timeout = 60.0
"""


def test_a_vehicle_that_disarms_itself_before_any_take_off_copy_arrives_is_armed_again(
    tmp_path,
):
    """Over a lossy radio every NAV_TAKEOFF copy to one vehicle may be lost for longer
    than ArduCopter's DISARM_DELAY (10 s): it disarms itself on the ground and never
    answers (CI saw this at 30 % bursty loss: "no COMMAND_ACK for NAV_TAKEOFF after 10
    attempt(s) in 20 s", the mission ended). Now the runner sees it disarmed, arms it
    again and asks once more; the mission flies with all three."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    path = tmp_path / "takeoff_lost.toml"
    path.write_text(TAKEOFF_ONLY)
    m = mission_mod.load(path)
    sim = InProcessSitl.for_mission(m)
    victim, window = 1, 25.0  # vehicle index (system id 2); s of sim time (> the budget)
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    dropped: list[float] = []
    disarmed_meanwhile: list[float] = []  # a copy dropped while it was disarmed
    receive = sim.link.receive

    def lossy(data: bytes, i: int) -> None:
        if i == victim:
            msgs = parser.parse_buffer(data) or []
            takeoff = any(
                x.get_type() == "COMMAND_LONG" and x.command == mav.MAV_CMD_NAV_TAKEOFF
                for x in msgs
            )
            now = sim.fleet.now
            if takeoff and (not dropped or now - dropped[0] < window):
                dropped.append(now)
                if not sim.fleet.armed[victim]:
                    disarmed_meanwhile.append(now)
                return
        receive(data, i)

    sim.link.receive = lossy

    async def go():
        async with GroundStation(origin=m.sitl.home) as gcs, flying(sim, gcs):
            ids = await gcs.wait_ready(count=3, timeout=30.0, min_fix=3)
            out = io.StringIO()
            summary = await Runner(m, gcs, ids, out=out).run()
            return summary, out.getvalue()

    summary, said = run_virtual(go(), timeout=300)
    assert len(dropped) >= 5 and dropped[-1] - dropped[0] > 15.0  # the first command's copies
    assert disarmed_meanwhile, "the victim never disarmed itself while its copies were lost"
    assert "take-off refused by 2 (or never answered and now disarmed): arming again" in said, said
    assert summary["result"] == "ok", said[-3000:]
    assert [s["completed"] for s in summary["stages"]] == [True, True]
    assert summary["landed"] == 3
    assert not summary.get("dropped"), summary.get("dropped")


@pytest.mark.slow  # a whole mission in virtual time (15-35 s of CPU)
def test_a_vehicle_with_too_little_battery_is_not_taken_off(tmp_path):
    """Vehicle 3 at 20 %, under [safety] battery_takeoff_pct (30 %): named with its charge
    and left on the ground, disarmed; the other three fly the mission."""
    summary, said, sim = run_virtual(
        fly(write(tmp_path, "min_vehicles = 3"), nearly_empty), timeout=300
    )
    assert summary["result"] == "ok", said[-3000:]
    assert [s["completed"] for s in summary["stages"]] == [True, True, True]
    assert list(summary["dropped"]) == ["3"]
    assert summary["dropped"]["3"] == "battery 20 % (under 30 % to take off)"
    assert "the battery check failed: vehicle 3: battery 20 %" in said
    assert "flying on with the other 3 (at least 3 needed)" in said
    z = sim.world.position_enu[:, 2]
    assert summary["landed"] == 4 and not sim.fleet.armed.any() and (z < 0.05).all()
    assert "] 3 vehicles armed" in said  # vehicle 3 was never asked to arm


@pytest.mark.slow  # nothing flies: a few seconds of CPU
def test_by_default_too_little_battery_on_one_ends_the_mission_before_arming(tmp_path):
    summary, said, sim = run_virtual(fly(write(tmp_path, ""), nearly_empty), timeout=300)
    assert "battery check" in summary["result"], summary["result"]
    assert "[swarm] min_vehicles is 4: the mission ends" in said
    assert "vehicles armed" not in said and "vehicles in GUIDED" not in said  # nothing asked
    assert not sim.fleet.armed.any() and (sim.world.position_enu[:, 2] < 0.05).all()
