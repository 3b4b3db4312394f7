"""A vehicle disarmed in flight without being asked (issue 13: a crash, a reboot, its own
failsafe, another ground station) leaves the mission at once: the others are re-assigned
and complete the formation, the summary names it (when, where) and counts it a loss.
Before, it stayed a member of the formation and the stage timed out waiting on its goal
(the chaos runs of bench/chaos.py, seeds 3-5). The bundled simulator in process, in
virtual time; safety by the simulator's truth."""

from __future__ import annotations

import asyncio
import io
import math
from pathlib import Path

import pytest
from inprocess import InProcessSitl, airborne_min_distance, flying
from virtualtime import run_virtual

from sitl import faults
from sitl.modes import Mode
from swarmgcs import mission as mission_mod
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import COMPLETED_WITH_LOSSES, FALL_SPEED_M_S, LEFT_GUIDED_S, Runner

MISSION = """
name = "disarmed"
[sitl]
params.LAND_SPEED = 150  # land at 1.5 m/s (default 0.5): not what this tests
count = 5
home = [47.397742, 8.545594, 488.0]
layout = "grid"
spread = 12.0
seed = 4
[control]
T = 0.1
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
timeout = 90.0
[[stage]]
kind = "land"
timeout = 90.0
"""
ROW = 2  # vehicle 3
AFTER_S = 6.0  # s into the square, while the square is still forming


async def fly_disarming(
    path: Path, strike=None, stage: str = "square", after_s: float = AFTER_S, above_m: float = 0.0
):
    """Returns (summary, what the runner said, truth); ``strike(sim)`` ``after_s`` into
    ``stage``, once vehicle 3 is above ``above_m`` (default: vehicle 3 disarmed at once, as a
    crash or a reboot does)."""
    m = mission_mod.load(path)
    sim = InProcessSitl.for_mission(m)
    truth: dict = {"min_m": math.inf, "at": None}
    async with GroundStation(origin=m.sitl.home) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        runner = Runner(m, gcs, ids, out=io.StringIO())

        async def watch() -> None:
            square_at = None
            while True:
                await asyncio.sleep(0.05)
                now, p = sim.world.time_s, sim.world.position_enu
                if runner.status.stage == stage and square_at is None:
                    square_at = now
                due = square_at is not None and now - square_at >= after_s
                if due and truth["at"] is None and p[ROW, 2] > above_m:
                    truth["at"], truth["z"] = now, float(p[ROW, 2])
                    truth["at_mission_s"] = runner.now()
                    if strike is None:
                        sim.fleet.disarm_now(ROW, "Crash: Disarming")  # it falls
                    else:
                        strike(sim)
                if truth["at"] is not None and "down_at" not in truth and p[ROW, 2] < 0.3:
                    truth["down_at"] = now
                truth["min_m"] = min(truth["min_m"], airborne_min_distance(p))

        watcher = asyncio.ensure_future(watch())
        try:
            summary = await runner.run()
        finally:
            watcher.cancel()
        truth["final_z"] = sim.world.position_enu[:, 2].copy()
        return summary, runner.out.getvalue(), truth


@pytest.mark.slow  # a mission in virtual time, a few seconds of CPU
def test_a_vehicle_disarmed_in_flight_leaves_and_the_others_complete_the_square(tmp_path):
    path = tmp_path / "disarmed.toml"
    path.write_text(MISSION.format(hold=5.0))
    summary, said, truth = run_virtual(fly_disarming(path), timeout=400.0)
    assert truth["at"] is not None and truth["z"] > 5.0  # it was flying when it stopped
    square = next(s for s in summary["stages"] if s["name"] == "square")
    assert square["completed"] and square["final_rms_m"] < 0.5, summary["stages"]
    assert summary["result"] == COMPLETED_WITH_LOSSES, summary["result"]
    assert list(summary["left_on_their_own"]) == ["3"]
    entry = summary["left_on_their_own"]["3"]
    assert entry["where_enu_m"][2] > 0.0 and entry["t_s"] > 0.0
    assert entry["why"].startswith("disarmed in flight")
    assert "disarmed in flight" in summary["dropped"]["3"]
    assert "left the mission on their own: vehicle 3: disarmed in flight" in said
    assert summary["landed"] == 5 and (truth["final_z"] < 0.3).all()
    assert truth["min_m"] >= 2.0, truth


@pytest.mark.slow  # a mission in virtual time, a few seconds of CPU
def test_a_vehicle_that_still_hears_us_when_lost_is_landed_blind(tmp_path):
    """Only vehicle 3's downlink dies: the ground station loses it, but it still hears our
    heartbeats, so its GCS failsafe never trips and it would hover where it was. The
    ground station sends it LAND blind; by the truth it is down while the others still
    fly the square, and they complete it."""
    path = tmp_path / "downlink.toml"
    path.write_text(MISSION.format(hold=40.0))

    def downlink_dies(sim) -> None:
        sim.fleet.set_link(ROW, up=True, down=False)

    summary, said, truth = run_virtual(fly_disarming(path, downlink_dies), timeout=400.0)
    assert "vehicle 3 lost" in said and "LAND sent blind" in said, said[-2000:]
    square = next(s for s in summary["stages"] if s["name"] == "square")
    assert list(summary["lost"]) == ["3"] and summary["result"] == COMPLETED_WITH_LOSSES
    # the others complete the square: the keep-out stopped growing once vehicle 3's own
    # autopilot had stopped it (lost_keepout_coast_s); grown for ever it reached 12 m and
    # covered the square's goals, and the stage timed out
    assert square["completed"] and square["final_rms_m"] < 0.5, (square, said[-2000:])
    # down within half a minute of the cut (5 s to be found lost, then about 10 m at LAND's
    # descent rate), long before the mission's own land stage
    assert truth["down_at"] - truth["at"] < 30.0, truth
    assert truth["down_at"] < truth["at"] + square["duration_s"]
    assert (truth["final_z"] < 0.3).all() and truth["min_m"] >= 2.0, truth


@pytest.mark.slow  # a mission in virtual time, a few seconds of CPU
def test_a_vehicle_its_own_failsafe_switches_to_land_leaves_after_2_s(tmp_path):
    """Vehicle 3's own autopilot switches it to LAND (a failsafe the ground station did not
    ask for): after LEFT_GUIDED_S out of GUIDED it leaves the mission, and the other four
    complete the square without waiting on its goal."""
    path = tmp_path / "land.toml"
    path.write_text(MISSION.format(hold=5.0))
    summary, _said, truth = run_virtual(
        fly_disarming(path, lambda sim: sim.fleet.set_mode(ROW, Mode.LAND)), timeout=400.0
    )
    square = next(s for s in summary["stages"] if s["name"] == "square")
    assert square["completed"] and square["final_rms_m"] < 0.5, summary["stages"]
    entry = summary["left_on_their_own"]["3"]
    assert entry["why"] == "switched to LAND by itself (its own failsafe)", entry
    # taken out LEFT_GUIDED_S after the switch was seen: its HEARTBEAT (1 Hz) tells the mode
    assert LEFT_GUIDED_S <= entry["t_s"] - truth["at_mission_s"] <= LEFT_GUIDED_S + 1.3, entry
    assert summary["result"] == COMPLETED_WITH_LOSSES and list(summary["left_on_their_own"]) == [
        "3"
    ]
    assert truth["down_at"] - truth["at"] < 20.0  # LAND brought it down where it was
    assert summary["landed"] == 5 and (truth["final_z"] < 0.3).all()
    assert truth["min_m"] >= 2.0, truth


@pytest.mark.slow  # a mission in virtual time, a few seconds of CPU
def test_a_mode_flicked_for_1_s_keeps_the_vehicle_in_the_mission(tmp_path):
    """Out of GUIDED for 1 s (less than LEFT_GUIDED_S: another ground station's mistake put
    right at once) and back: the vehicle stays in, the mission is clean."""
    path = tmp_path / "flick.toml"
    path.write_text(MISSION.format(hold=5.0))

    later: list[asyncio.Future] = []

    def flick(sim) -> None:
        sim.fleet.set_mode(ROW, Mode.LAND)

        async def back() -> None:
            await asyncio.sleep(1.0)
            sim.fleet.set_mode(ROW, Mode.GUIDED)

        later.append(asyncio.ensure_future(back()))

    summary, said, truth = run_virtual(fly_disarming(path, flick), timeout=400.0)
    assert truth["at"] is not None
    square = next(s for s in summary["stages"] if s["name"] == "square")
    assert square["completed"] and square["final_rms_m"] < 0.5, summary["stages"]
    assert summary["left_on_their_own"] == {} and summary["result"] == "ok", said[-2000:]
    assert summary["landed"] == 5 and (truth["final_z"] < 0.3).all()


@pytest.mark.slow  # a mission in virtual time, a few seconds of CPU
def test_a_motor_failure_while_landing_is_a_crash_not_a_landing(tmp_path):
    """Vehicle 3's motor 1 stops 2 s into the land stage (about 8 m up): it falls and its
    crash check disarms it on the ground. Disarmed on the ground is what landed looks like;
    the ground station tells them apart by the fall (faster than FALL_SPEED_M_S) and the
    crash text, names it in left_on_their_own, and counts the mission a loss. Before,
    the summary said "ok", 5 of 5 landed (chaos seed 4)."""
    path = tmp_path / "landing.toml"
    path.write_text(MISSION.format(hold=3.0))

    def motor_fails(sim) -> None:
        fault = faults.Fault(1, "motor", (ROW + 1,), sim.world.time_s, None, motor=1)
        faults.Faults([fault], sim.fleet)

    summary, said, truth = run_virtual(
        fly_disarming(path, motor_fails, stage="land", after_s=2.0), timeout=400.0
    )
    assert truth["z"] > 5.0, truth  # falling from well above any landing's last metre
    assert all(s["completed"] for s in summary["stages"]), summary["stages"]
    assert summary["result"] == COMPLETED_WITH_LOSSES, summary["result"]
    assert list(summary["left_on_their_own"]) == ["3"], summary["left_on_their_own"]
    entry = summary["left_on_their_own"]["3"]
    assert entry["why"].startswith("fell while coming down (seen at "), entry
    assert "its crash check said so" in entry["why"]
    speed = float(entry["why"].split("seen at ")[1].split(" m/s")[0])
    assert speed > FALL_SPEED_M_S
    assert 0.0 < entry["where_enu_m"][2] < truth["z"]
    assert "crashed, not landed: vehicle 3" in said
    assert summary["landed"] == 5 and (truth["final_z"] < 0.3).all()
    assert truth["min_m"] >= 2.0, truth


@pytest.mark.slow  # a mission in virtual time, a few seconds of CPU
def test_a_clean_landing_is_not_taken_for_a_fall(tmp_path):
    """The same mission with no fault: every descent is slower than FALL_SPEED_M_S, and the
    result is ok."""
    path = tmp_path / "clean.toml"
    path.write_text(MISSION.format(hold=3.0))
    summary, said, truth = run_virtual(
        fly_disarming(path, lambda sim: None, stage="land", after_s=2.0), timeout=400.0
    )
    assert summary["result"] == "ok" and summary["left_on_their_own"] == {}, said[-2000:]
    assert summary["landed"] == 5 and (truth["final_z"] < 0.3).all()
