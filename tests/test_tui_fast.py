"""The operator TUI's in-process tests of tests/test_tui_sitl.py in the fast lane (issue 11).

The same missions (test_tui_sitl.write_mission), the same keys through Textual's pilot and
the same assertions on what the vehicles then do, read from the ground station's vehicle
table, with the bundled simulator in this process (tests/inprocess.py), joined to the
ground station in memory, on the virtual-time loop (tests/virtualtime.py): no simulator
process, no network, no wall clock (write_mission only probes for a free port block, not
used here). Textual reads the loop's clock too (virtualtime.textual_on), so every run
flies the same flight to the bit. They replace the real-UDP originals of
tests/test_tui_sitl.py (the same flights at x4), which the default suite no longer flies
twice; that file keeps the TUI's flights over real UDP through the CLI.

Times: the originals wait in wall seconds with the simulator at x4. Here the loop's clock
is the simulator's own (x1), so every wall time of an original is written ``n * X4``
mission (= simulated) seconds: the same numbers, in the seconds the vehicles live in.

Cost: the flights are 17-52 simulated seconds (about 21 s of each is LAND's descent from
10 m), and the simulator's physics (sitl/world.py World.step, four 400 Hz steps a tick)
takes about 0.3 s of CPU per simulated second at 4-5 vehicles, over 80 % of each test.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import numpy as np
import pytest
from inprocess import InProcessSitl
from inprocess import flying as sim_flying
from test_tui_sitl import NEVER, SIZE, Flight, landed, write_mission
from virtualtime import run_virtual, textual_on

from swarmgcs import mission as mission_mod
from swarmgcs.clock import SimulatorClock
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Command, Request, Runner
from swarmgcs.tui.app import FlySession

X4 = 4.0
"""Mission seconds per wall second of the originals (their simulator ran at x4)."""
REFRESH_HZ = 5.0 / X4
"""The TUI's frames per mission second in the originals (5 Hz of wall time at x4)."""


def run(coro, timeout: float):
    """Run ``coro`` on a virtual-time loop with Textual on its clock (``timeout``: mission s).
    The TUI's own frame pacing reads the loop's clock, so the frames fall at the same
    mission times every run."""

    async def main():
        loop = asyncio.get_running_loop()
        with textual_on(loop):
            return await asyncio.wait_for(coro, timeout)

    return run_virtual(main())


async def until(pred: Callable[[], bool], timeout: float, what: str, poll: float = 0.05 * X4
                ) -> float:
    """Wait (mission seconds) until ``pred()``; returns how long it took; fails naming
    ``what``."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    while not pred():
        if loop.time() - t0 > timeout:
            raise AssertionError(f"not within {timeout:g} s: {what}")
        await asyncio.sleep(poll)
    return loop.time() - t0


def ground_station(m: mission_mod.Mission) -> GroundStation:
    """As test_tui_sitl.ground_station (and ``swarmgcs fly``) builds it, joined in memory;
    the simulator runs at x1 of the loop's clock."""
    return GroundStation(
        origin=m.sitl.home, system_id=255, clock=SimulatorClock(1.0),
        stream_rates={"GLOBAL_POSITION_INT": 20.0, "SYS_STATUS": 1.0, "GPS_RAW_INT": 1.0,
                      "EXTENDED_SYS_STATE": 2.0},
    )


@contextlib.asynccontextmanager
async def flying(path: Path, **session_kw) -> AsyncIterator[Flight]:
    """The in-process simulator, a ground station and a FlySession; all stopped on exit."""
    m = mission_mod.load(path)
    sim = InProcessSitl.for_mission(m)
    async with ground_station(m) as gcs, sim_flying(sim, gcs):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        runner = Runner(m, gcs, ids, out=io.StringIO())
        async with FlySession(runner, refresh_hz=REFRESH_HZ, **session_kw) as session:
            yield Flight(session, runner, gcs, ids)


async def press(pilot, *keys: str) -> None:
    for k in keys:
        await pilot.press(k)
        await pilot.pause(0.05 * X4)


# ------------------------------------------------------------------------ pause, resume, skip
@pytest.mark.timeout(150)
@pytest.mark.slow  # a long simulation (10-25 s of CPU); ctrl-c stays in the fast lane
def test_pause_holds_resume_flies_on_skip_ends_the_stage(tmp_path):
    path = write_mission(tmp_path, "pause", 4, [{"name": "square"},
                                                {"name": "line", "shape": "line", **NEVER}],
                         on_timeout="continue")

    async def body():
        async with flying(path) as f, f.app.run_test(size=SIZE) as pilot:
            st = f.runner.status
            await until(lambda: f.stage() == "square" and st.rms_error_m > 2.0, 30 * X4,
                        "square")
            await until(lambda: np.linalg.norm(f.gcs.table.velocities_enu, axis=1).max() > 1.0,
                        5 * X4, "vehicles moving to the square")
            await press(pilot, "p")
            await until(lambda: st.paused, 2 * X4, "runner paused")
            await asyncio.sleep(1.5 * X4)  # 6 s simulated: the vehicles brake to a hold
            p0, rms0 = f.enu(), st.rms_error_m
            await asyncio.sleep(0.75 * X4)  # 3 s simulated of holding
            drift = np.linalg.norm(f.enu() - p0, axis=1).max()
            assert drift < 0.3, drift
            assert np.linalg.norm(f.gcs.table.velocities_enu, axis=1).max() < 0.3
            assert f.stage() == "square" and st.rms_error_m > 1.0  # held short of the square
            assert abs(st.rms_error_m - rms0) < 0.3
            await pilot.pause(0.3 * X4)
            assert "PAUSED" in str(f.app.query_one("StatusBar").render())
            await press(pilot, "r")
            await until(lambda: not st.paused, 2 * X4, "runner resumed")
            await until(lambda: f.stage() == "line", 30 * X4, "square reached after resuming")
            assert f.runner.results[1].completed and f.runner.results[1].final_rms_m < 0.5
            await asyncio.sleep(0.5 * X4)
            await press(pilot, "n")
            assert f.stage() == "line"  # the dialog asks first
            await press(pilot, "y")
            await until(lambda: f.stage() == "land", 2 * X4, "skip to the land stage")
            await until(lambda: f.session.task.done(), 40 * X4, "mission over")
        s = f.session.summary
        assert s["result"] == "ok" or s["stages"][2]["note"] == "skipped by the operator", s
        assert [x["name"] for x in s["stages"]] == ["takeoff", "square", "line", "land"]
        assert s["stages"][2]["note"] == "skipped by the operator"
        assert s["stages"][3]["completed"] and s["landed"] == 4

    run(body(), 110 * X4)


# ------------------------------------------------------------------------ selected vehicles
@pytest.mark.timeout(150)
@pytest.mark.slow  # a long simulation (10-25 s of CPU); ctrl-c stays in the fast lane
def test_land_rtl_and_force_disarm_selected_then_land_all(tmp_path):
    path = write_mission(tmp_path, "selected", 5, [{"name": "square", **NEVER}])

    async def body():
        async with flying(path) as f, f.app.run_test(size=SIZE) as pilot:
            await until(lambda: f.stage() == "square", 30 * X4, "square")
            await asyncio.sleep(1.0 * X4)
            start = {s: f.runner.status.starts[i].copy() for i, s in enumerate(f.ids)}
            rest = [4, 5]
            # land vehicle 1 (cursor on the first row, sorted by id)
            await press(pilot, "space", "L", "y")
            await until(lambda: f.modes([1]) == ["LAND"], 3 * X4, "vehicle 1 in LAND")
            # RTL vehicle 2
            await press(pilot, "escape", "down", "space", "H", "y")
            await until(lambda: f.modes([2]) == ["RTL"], 3 * X4, "vehicle 2 in RTL")
            # vehicle 3 is in the air: plain disarm is not offered as such, forcing is
            await press(pilot, "escape", "down", "space", "D")
            await pilot.pause(0.2 * X4)
            assert f.armed([3]) == [True] and f.enu([3])[0, 2] > 7.0
            await press(pilot, "f")
            await until(lambda: f.armed([3]) == [False], 3 * X4, "vehicle 3 disarmed (forced)")
            await until(lambda: f.enu([3])[0, 2] < 0.5, 3 * X4, "vehicle 3 fell to the ground")
            await until(lambda: landed(f, [1]), 30 * X4, "vehicle 1 landed and disarmed")
            # the others fly on in the formation, in GUIDED
            assert f.modes(rest) == ["GUIDED", "GUIDED"] and all(f.armed(rest))
            assert (f.enu(rest)[:, 2] > 7.0).all()
            assert f.stage() == "square"
            # land all
            await press(pilot, "l", "y")
            await until(lambda: f.modes(rest) == ["LAND", "LAND"], 5 * X4, "the others in LAND")
            await until(lambda: f.session.task.done(), 60 * X4, "mission over")
            assert landed(f, [1, *rest])
            assert landed(f, [2])
            home2 = np.hypot(*(f.enu([2])[0, :2] - start[2][:2]))
            assert home2 < 2.0, f"vehicle 2 landed {home2:.1f} m from its launch point"
        s = f.session.summary
        assert s["result"] == "operator: land all" and s["landed"] == 5

    run(body(), 140 * X4)


# ------------------------------------------------------------------------ RTL all, land all
@pytest.mark.timeout(150)
@pytest.mark.slow  # a long simulation (10-25 s of CPU); ctrl-c stays in the fast lane
def test_rtl_all_brings_every_vehicle_home(tmp_path):
    path = write_mission(tmp_path, "rtl", 4, [{"name": "square", **NEVER}])

    async def body():
        async with flying(path) as f, f.app.run_test(size=SIZE) as pilot:
            await until(lambda: f.stage() == "square", 30 * X4, "square")
            start = f.runner.status.starts.copy()
            await until(lambda: np.linalg.norm(f.enu()[:, :2] - start[:, :2], axis=1).min() > 2,
                        10 * X4, "every vehicle 2 m away from its launch point")
            await press(pilot, "h")
            await pilot.pause(0.3 * X4)
            assert f.modes() == ["GUIDED"] * 4  # nothing before the confirmation
            await press(pilot, "y")
            await until(lambda: f.modes() == ["RTL"] * 4, 5 * X4, "every vehicle in RTL")
            await until(lambda: f.session.task.done(), 80 * X4, "mission over")
            assert landed(f)
            away = np.linalg.norm(f.enu()[:, :2] - start[:, :2], axis=1)
            assert away.max() < 2.0, away
        assert f.session.summary["result"] == "operator: RTL all"

    run(body(), 110 * X4)


@pytest.mark.timeout(150)
@pytest.mark.slow  # a long simulation (10-25 s of CPU); ctrl-c stays in the fast lane
def test_quit_asks_then_lands_everyone_and_closes(tmp_path):
    path = write_mission(tmp_path, "quit", 4, [{"name": "square", **NEVER}])

    async def body():
        async with flying(path) as f, f.app.run_test(size=SIZE) as pilot:
            await until(lambda: f.stage() == "square", 30 * X4, "square")
            await asyncio.sleep(0.5 * X4)
            await press(pilot, "q")
            await pilot.pause(0.3 * X4)
            assert f.app.is_running and f.modes() == ["GUIDED"] * 4  # a question, not a quit
            await press(pilot, "l")
            await until(lambda: f.modes() == ["LAND"] * 4, 5 * X4, "every vehicle in LAND")
            assert f.app.is_running  # stays until they are down
            await until(lambda: f.session.task.done(), 40 * X4, "mission over")
            await until(lambda: not f.app.is_running, 5 * X4, "the TUI closes by itself")
            assert landed(f)
        assert f.app.quit_early and f.session.summary["result"] == "operator: land all"

    run(body(), 110 * X4)


@pytest.mark.timeout(150)
def test_ctrl_c_interrupts_as_the_cli_does(tmp_path):
    path = write_mission(tmp_path, "interrupt", 4, [{"name": "square", **NEVER}])
    calls = []

    async def body():
        holder: dict = {}

        def on_interrupt():  # what fly.py passes: its SIGINT handler
            calls.append(time.monotonic())
            holder["runner"].request(Request(Command.INTERRUPT))

        async with flying(path, on_interrupt=on_interrupt) as f:
            holder["runner"] = f.runner
            async with f.app.run_test(size=SIZE) as pilot:
                await until(lambda: f.stage() == "square", 30 * X4, "square")
                await press(pilot, "ctrl+c")
                await until(lambda: f.modes() == ["LAND"] * 4, 5 * X4, "every vehicle in LAND")
                await until(lambda: f.session.task.done(), 40 * X4, "mission over")
                assert landed(f)
        assert len(calls) == 1
        assert f.session.summary["result"] == "interrupted by the operator"
        assert f.app.quit_early

    run(body(), 110 * X4)
