"""Mission time (swarmgcs/clock.py) on a fake wall clock and on the virtual-time loop."""

from __future__ import annotations

import asyncio

import pytest
from virtualtime import run_virtual

from swarmgcs.clock import MissionClock, Pacer, SimulatorClock


class FakeWall:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_mission_clock_runs_speedup_times_the_wall():
    wall = FakeWall()
    clock = MissionClock(10.0, wall=wall)
    t0 = clock.now()
    wall.t += 0.5
    assert clock.now() - t0 == pytest.approx(5.0)
    assert clock.wall_delay(5.0) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="greater than 0"):
        MissionClock(0.0)


def test_simulator_clock_follows_the_simulator_and_never_runs_ahead_or_back():
    wall = FakeWall()
    clock = SimulatorClock(10.0, wall=wall, lead_s=0.25)
    assert clock.now() == 0.0  # nothing heard yet: x10 from zero at its first reading
    wall.t += 0.1
    assert clock.now() == pytest.approx(1.0)
    clock.observe(3.0)  # the simulator says 3 s
    assert clock.now() == pytest.approx(3.0)
    wall.t += 0.01  # 0.1 s of mission time at x10
    assert clock.now() == pytest.approx(3.1)
    wall.t += 1.0  # the simulator stalls: the clock stops 0.25 s past what it said
    assert clock.now() == pytest.approx(3.25)
    assert clock.behind() == pytest.approx(10.1 - 0.25)
    clock.observe(2.0)  # an older report changes nothing
    assert clock.now() == pytest.approx(3.25)
    clock.observe(3.1)  # newer but below what was shown: the clock does not go back
    assert clock.now() == pytest.approx(3.25)
    wall.t += 0.05
    assert clock.now() == pytest.approx(3.35)


def test_pacer_keeps_absolute_deadlines_and_counts_missed_ones():
    async def body() -> tuple[list[float], int]:
        loop = asyncio.get_running_loop()
        clock = MissionClock(4.0)  # 0.1 s of mission is 25 ms of the loop's clock
        pacer = Pacer(clock, 0.1)
        times = []
        for k in range(5):
            if k == 2:
                await asyncio.sleep(0.06)  # 0.24 s of mission: two deadlines missed
            await pacer.wait()
            times.append(round(clock.now(), 6))
        return times, pacer.missed, loop.time()

    times, missed, _ = run_virtual(body())
    t0 = times[0] - 0.1
    assert missed == 2
    # on the grid of 0.1 s from the start, no drift, no burst after the stall
    offsets = [round((t - t0) / 0.1, 6) for t in times]
    assert offsets == [1.0, 2.0, 5.0, 6.0, 7.0]


def test_sleep_and_wait_are_in_mission_seconds():
    async def body() -> tuple[float, float, bool]:
        loop = asyncio.get_running_loop()
        clock = MissionClock(20.0)
        w0 = loop.time()
        await clock.sleep(10.0)
        slept = loop.time() - w0
        fut = loop.create_future()
        loop.call_later(0.1, fut.set_result, 1)  # 2 s of mission
        w1 = loop.time()
        done = await clock.wait({fut}, 1.0)  # gives up after 1 s of mission (0.05 s)
        waited = loop.time() - w1
        return slept, waited, bool(done)

    slept, waited, done = run_virtual(body())
    assert slept == pytest.approx(0.5)
    assert waited == pytest.approx(0.05, abs=1e-3) and not done


def test_the_runner_relays_each_vehicle_warning_once_grouped_by_text():
    """STATUSTEXT (WARNING or worse) of the mission's vehicles goes to the terminal and the
    event log once, grouped; INFO and other vehicles' texts are not relayed."""
    import io
    from pathlib import Path

    from swarmgcs import mission as mission_mod
    from swarmgcs.link.gcs import GroundStation
    from swarmgcs.runner import Runner

    m = mission_mod.load(Path(__file__).resolve().parents[1] / "missions/square_triangle.toml")

    async def body() -> tuple[list[tuple[str, dict]], str]:
        gcs = GroundStation(origin=m.sitl.home)
        for s in (1, 2, 3):
            gcs.table.add(s)

        def said(t: float, sysid: int, severity: int, text: str) -> None:
            gcs.statustext.append((t, sysid, severity, text))
            gcs.statustext_total += 1

        said(0.0, 1, 4, "GCS Failsafe Cleared")  # before the runner: relayed too
        out = io.StringIO()
        events: list[tuple[str, dict]] = []
        runner = Runner(m, gcs, [1, 2], out=out, on_event=lambda k, f: events.append((k, f)))
        said(0.1, 2, 4, "GCS Failsafe Cleared")
        said(0.2, 1, 6, "Arming motors")  # INFO: not relayed
        said(0.3, 3, 2, "Crash: Disarming")  # not one of the mission's vehicles
        runner.relay_statustext()
        runner.relay_statustext()  # nothing new: nothing said
        said(0.4, 2, 2, "EKF variance")
        runner.relay_statustext()
        return events, out.getvalue()

    events, said_text = run_virtual(body())
    texts = [f["text"] for k, f in events if k == "statustext"]
    assert texts == ["vehicles 1-2: GCS Failsafe Cleared", "vehicle 2: EKF variance"]
    assert said_text.count("GCS Failsafe Cleared") == 1
    assert "Arming motors" not in said_text and "Crash" not in said_text


def test_the_real_time_factor_is_simulated_over_wall_seconds_in_a_sliding_window():
    from swarmgcs.clock import RealTimeMeter, SimulatorClock

    wall = [0.0]
    clock = SimulatorClock(4.0, wall=lambda: wall[0])
    meter = RealTimeMeter(clock, window_s=10.0)
    assert meter.sample() is None  # nothing heard yet
    factors = []
    for k in range(31):  # 30 s of wall time: x4 for 15 s, then the simulator slows to x3
        wall[0] = float(k)
        clock.observe(4.0 * k if k <= 15 else 60.0 + 3.0 * (k - 15))
        factors.append(meter.sample())
    assert factors[:9] == [None] * 9  # the first window fills
    assert factors[9] == pytest.approx(4.0) and factors[15] == pytest.approx(4.0)
    assert factors[-1] == pytest.approx(3.0)
    s = meter.summary()
    assert s["min"] == pytest.approx(3.0) and s["median"] == pytest.approx(4.0, abs=0.5)
    assert s["asked"] == 4.0
