"""The assignment never stalls the tick loop (issue 15 item 5): while it is solved off the
loop the runner keeps ticking and hearing telemetry; at a stage's start the swarm holds
(no formation setpoint) until the goals arrive; on a re-assignment the others keep flying
to their goals, nothing goes to the lost one, until the new goals arrive.

The bundled simulator in process, in virtual time (the fast lane), its four vehicles on
the ground: the formation stage is called directly, without take-off (a grounded vehicle
ignores setpoints, so what is checked is what the runner sends and records). The solve is
the real one behind a gate the test opens after counting ticks, run by a thread pool
given as ``Runner.assign_executor``; one test uses the runner's own worker process, the
last a worker that died.
"""

from __future__ import annotations

import asyncio
import io
import threading
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np
from inprocess import InProcessSitl, flying
from virtualtime import run_virtual

from swarmgcs import assignment, formations
from swarmgcs import mission as mission_mod
from swarmgcs import runner as runner_mod
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Runner

MISSION = """
name = "off-loop"
[sitl]
params.LAND_SPEED = 150  # land at 1.5 m/s (default 0.5): not what this tests
count = 4
home = [47.397742, 8.545594, 488.0]
layout = "grid"
spread = 12.0
seed = 2
[control]
T = 0.1
[[stage]]
kind = "takeoff"
altitude = 5.0
[[stage]]
kind = "formation"
name = "square"
shape = "square"
spacing = 6.0
altitude = 8.0
tolerance = 0.5
hold = 1.0
timeout = {timeout}
[[stage]]
kind = "land"
"""
WAIT_TICKS = 20
"""Ticks the test lets pass while the gate holds a solve."""


class Gate:
    """assignment.assign behind a gate: call ``i`` (from 0) waits for ``open(i)``."""

    def __init__(self, held: set[int]) -> None:
        self.held = held
        self.calls = 0
        self.events: dict[int, threading.Event] = {}
        self.real = assignment.assign

    def __call__(self, *args, **kw):
        i = self.calls
        self.calls += 1
        if i in self.held:
            assert self.event(i).wait(60.0), "the test never opened the gate"
        return self.real(*args, **kw)

    def event(self, i: int) -> threading.Event:
        return self.events.setdefault(i, threading.Event())


def load(tmp_path: Path, timeout: float) -> mission_mod.Mission:
    path = tmp_path / "offloop.toml"
    path.write_text(MISSION.format(timeout=timeout))
    return mission_mod.load(path)


async def fly_stage(m, watch, executor=None):
    """The formation stage with ``watch(runner, sim, sent)`` running beside it; ``sent``
    collects (tick, vehicle ids) of every formation setpoint batch."""
    sim = InProcessSitl.for_mission(m)
    async with GroundStation(origin=m.sitl.home) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=4, timeout=30.0, min_fix=3)
        events: list[tuple[str, dict]] = []
        runner = Runner(
            m, gcs, ids, out=io.StringIO(), on_event=lambda k, f: events.append((k, f)),
            assign_executor=executor,
        )  # fmt: skip
        sent: list[tuple[int, list[int]]] = []
        send = gcs.send_setpoints_enu

        def counted(sysids, pos, vel=None):
            sent.append((runner.status.ticks, [int(s) for s in sysids]))
            return send(sysids, pos, vel)

        gcs.send_setpoints_enu = counted  # type: ignore[method-assign]
        watcher = asyncio.ensure_future(watch(runner, sim, sent))
        try:
            res = await runner._formation(1, m.stages[1])
        finally:
            watcher.cancel()
        return res, events, runner, sent


def test_the_swarm_holds_and_the_loop_ticks_while_the_first_assignment_is_solved(
    tmp_path, monkeypatch
):
    gate = Gate(held={0})
    monkeypatch.setattr(assignment, "assign", gate)
    seen: dict[str, object] = {}

    async def watch(runner, sim, sent):
        while runner.status.ticks < 1:
            await asyncio.sleep(0.01)
        t = runner.gcs.table
        heard0 = float(t.last_position[runner.rows].min())
        while runner.status.ticks < WAIT_TICKS:
            await asyncio.sleep(0.01)
        seen["heard_s"] = float(t.last_position[runner.rows].min()) - heard0
        seen["goals"] = runner.status.goals
        seen["sent"] = len(sent)
        gate.event(0).set()

    with ThreadPoolExecutor(1) as pool:
        res, events, _runner, sent = run_virtual(
            fly_stage(load(tmp_path, 4.0), watch, pool), timeout=120
        )
    assert seen["goals"] is None and seen["sent"] == 0  # held: no goal, no setpoint
    assert seen["heard_s"] >= 1.5  # telemetry kept coming in (20 ticks of 0.1 s)
    (assign,) = [f for k, f in events if k == "assign"]
    assert assign["ticks_waited"] >= WAIT_TICKS
    assert assign["method"] == "dense" and "4 vehicles" in assign["text"]
    assert sorted({s for _tick, batch in sent for s in batch}) == [1, 2, 3, 4]
    assert min(tick for tick, _batch in sent) >= WAIT_TICKS  # flown once the goals came
    assert "timed out after 4 s at RMS error" in res.note  # the law ran (grounded: no way)


def test_on_reassignment_the_others_fly_on_to_their_goals_until_the_new_ones_arrive(
    tmp_path, monkeypatch
):
    gate = Gate(held={1})  # the stage's first assignment at once, the re-assignment held
    monkeypatch.setattr(assignment, "assign", gate)
    lost_row = 3
    seen: dict[str, object] = {}

    async def watch(runner, sim, sent):
        # the first solve is in a real thread while the loop's clock is virtual: on a
        # loaded machine its goals came after tick 5, and this watch died on None (one
        # suite run and 1 of 2 runs of this file: vehicle 4 never silenced)
        while runner.status.ticks < 5 or runner.status.goals is None:
            await asyncio.sleep(0.01)
        goals = runner.status.goals.copy()
        sim.link.silenced.add(lost_row)  # vehicle 4's radio goes quiet
        while gate.calls < 2:
            await asyncio.sleep(0.01)
        asked = runner.status.ticks
        while runner.status.ticks < asked + WAIT_TICKS:
            await asyncio.sleep(0.01)
        seen["goals_kept"] = np.array_equal(runner.status.goals, goals, equal_nan=True)
        seen["during"] = [batch for tick, batch in sent if asked < tick < asked + WAIT_TICKS]
        gate.event(1).set()

    with ThreadPoolExecutor(1) as pool:
        _res, events, _runner, _sent = run_virtual(
            fly_stage(load(tmp_path, 12.0), watch, pool), timeout=120
        )
    kinds = [k for k, _f in events]
    assert kinds.count("assign") == 2 and "reassign" in kinds
    assert seen["goals_kept"]  # the others' goals stand while the new ones are solved
    during = seen["during"]
    assert len(during) >= WAIT_TICKS - 2  # a setpoint batch every tick meanwhile ...
    assert all(batch == [1, 2, 3] for batch in during)  # ... to the others, not to 4
    second = [f for k, f in events if k == "assign"][1]
    assert second["ticks_waited"] >= WAIT_TICKS
    assert "assigned 3 vehicles" in second["text"]
    assert second["goal_of_vehicle"] and len(second["goal_of_vehicle"]) == 3


def test_the_runners_worker_process_solves_what_the_tick_would(tmp_path, monkeypatch):
    """Below OFF_LOOP_MIN_VEHICLES the solve is in the tick; from it, in the one spawned
    worker process (here from 1 vehicle): the same goals, the loop ticking meanwhile."""
    monkeypatch.setattr(runner_mod, "OFF_LOOP_MIN_VEHICLES", 1)
    pool = runner_mod.assignment_pool()
    assert pool is runner_mod.assignment_pool()  # created once
    warm = pool.submit(assignment.assign, np.zeros((1, 3)), np.zeros((1, 3)))
    assert warm.result(timeout=120).goal_of_vehicle.tolist() == [0]  # spawned, imported

    async def watch(runner, sim, sent):
        await asyncio.sleep(3600)

    res, events, runner, _sent = run_virtual(fly_stage(load(tmp_path, 2.0), watch), timeout=120)
    (assign,) = [f for k, f in events if k == "assign"]
    starts = runner.status.starts
    goals = runner.status.goals
    spec = runner.mission.stages[1].spec(tmp_path)
    inline = assignment.assign(starts, formations.goals(spec, 4, safety_radius_m=runner.law.r_s))
    assert assign["goal_of_vehicle"] == inline.goal_of_vehicle.tolist()
    assert np.isfinite(goals).all()
    assert "timed out after 2 s at RMS error" in res.note


class DeadWorker(Executor):
    """A worker process that died: every solve handed to it fails as a dead pool's does."""

    def submit(self, fn, /, *args, **kwargs):
        future: Future = Future()
        future.set_exception(BrokenProcessPool("the worker was killed"))
        return future


def test_a_dead_worker_is_said_and_the_assignment_solved_in_the_tick(tmp_path):
    async def watch(runner, sim, sent):
        await asyncio.sleep(3600)

    res, events, runner, _sent = run_virtual(
        fly_stage(load(tmp_path, 2.0), watch, DeadWorker()), timeout=120
    )
    warnings = [f["text"] for k, f in events if k == "warning"]
    assert any("assignment worker failed (BrokenProcessPool: the worker was killed)" in w
               for w in warnings)  # fmt: skip
    (assign,) = [f for k, f in events if k == "assign"]
    assert "assigned 4 vehicles" in assign["text"]
    assert np.isfinite(runner.status.goals).all()
    assert "timed out after 2 s at RMS error" in res.note
