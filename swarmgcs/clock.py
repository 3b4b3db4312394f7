"""Mission time: the one clock of the runner, the link and the TUI.

Every period and every timeout of the ground station is in mission seconds, the seconds the
vehicles live in: the GCS heartbeat is 1 s, a vehicle is lost after 5 s, a GUIDED setpoint is
renewed within 1 s, at any speed-up. Flying real vehicles, mission time is the monotonic
wall clock. Flying the bundled SITL faster than real time, mission time is the simulator's
own time as its telemetry reports it (:class:`SimulatorClock`), so a simulator that cannot
hold the speed-up slows the mission down instead of distorting it. ``speedup`` belongs to
the clock, not to the link's settings.

The wall clock underneath is the running event loop's (``loop.time()``), so a test loop with
virtual time runs the whole ground station in virtual time.

:class:`Pacer` is the one periodic loop: absolute deadlines, no drift, missed deadlines
counted instead of caught up in a burst.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from collections.abc import Awaitable, Callable, Iterable
from typing import Any

__all__ = ["MissionClock", "Pacer", "SimulatorClock"]

MIN_WALL_SLEEP_S = 0.0005
"""s (wall): the shortest sleep a wait on the mission clock takes (no busy loop)."""


class MissionClock:
    """Mission seconds: the event loop's monotonic clock, ``speedup`` times faster.

    ``wall`` replaces the loop's clock (seconds); by default the running loop's is used, read
    on every call, so the clock works in whichever loop runs it."""

    def __init__(self, speedup: float = 1.0, wall: Callable[[], float] | None = None) -> None:
        if not speedup > 0:
            raise ValueError(f"speedup must be greater than 0, not {speedup!r}")
        self.speedup = float(speedup)
        self._wall = wall

    def wall(self) -> float:
        """s: the wall (or the test loop's virtual) monotonic clock."""
        if self._wall is not None:
            return self._wall()
        return asyncio.get_running_loop().time()

    def now(self) -> float:
        """s of mission time (monotonic, never decreasing)."""
        return self.wall() * self.speedup

    def wall_delay(self, seconds: float) -> float:
        """s (wall) that ``seconds`` of mission time take at the nominal speed-up."""
        return max(0.0, seconds) / self.speedup

    async def sleep(self, seconds: float) -> None:
        """Sleep ``seconds`` of mission time."""
        await self.sleep_until(self.now() + seconds)

    async def sleep_until(self, t: float) -> None:
        """Sleep until mission time ``t`` (re-checked: a slow simulator makes it longer)."""
        while (left := t - self.now()) > 0:
            await asyncio.sleep(max(MIN_WALL_SLEEP_S, self.wall_delay(left)))

    async def wait(
        self, aws: Iterable[asyncio.Future[Any]], timeout: float
    ) -> set[asyncio.Future[Any]]:
        """Wait up to ``timeout`` mission seconds for the first of ``aws``; the done ones."""
        futs = set(aws)
        deadline = self.now() + timeout
        while True:
            done = {f for f in futs if f.done()}
            left = deadline - self.now()
            if done or left <= 0:
                return done
            done, _ = await asyncio.wait(
                futs, timeout=max(MIN_WALL_SLEEP_S, self.wall_delay(left)),
                return_when=asyncio.FIRST_COMPLETED,
            )
            if done:
                return done

    async def wait_until(
        self, predicate: Callable[[], bool], timeout: float, poll: float = 0.05
    ) -> bool:
        """Poll ``predicate`` every ``poll`` mission seconds until it holds (True) or
        ``timeout`` passes (False)."""
        deadline = self.now() + timeout
        while True:
            if predicate():
                return True
            if self.now() >= deadline:
                return False
            await self.sleep(min(poll, max(0.0, deadline - self.now())))

    def pacer(self, period: float) -> Pacer:
        return Pacer(self, period)


class SimulatorClock(MissionClock):
    """Mission time that follows a simulator's: the latest simulated time heard from it
    (``observe``, e.g. GLOBAL_POSITION_INT.time_boot_ms), run on at ``speedup`` from when it
    was heard, but never more than ``lead_s`` ahead of it. Before anything is heard it runs
    at ``speedup`` from zero at its first reading. Never decreases."""

    def __init__(
        self,
        speedup: float = 1.0,
        wall: Callable[[], float] | None = None,
        *,
        lead_s: float = 0.25,
    ) -> None:
        super().__init__(speedup, wall)
        self.lead_s = lead_s
        """s (mission): how far the clock may run ahead of the last simulated time heard."""
        self._sim: float | None = None
        self._sim_wall = 0.0
        self._wall0: float | None = None
        self._last = -math.inf

    def observe(self, sim_s: float) -> None:
        """A simulated time (s) the simulator reported; older ones are ignored."""
        if self._sim is None or sim_s > self._sim:
            self._sim = sim_s
            self._sim_wall = self.wall()

    def now(self) -> float:
        wall = self.wall()
        if self._sim is None:
            if self._wall0 is None:
                self._wall0 = wall
            t = (wall - self._wall0) * self.speedup
        else:
            t = self._sim + min((wall - self._sim_wall) * self.speedup, self.lead_s)
        if t > self._last:
            self._last = t
        return self._last

    @property
    def simulated(self) -> float | None:
        """s: the newest simulated time heard (None before the first)."""
        return self._sim

    def behind(self) -> float:
        """s (mission) the simulator's time has lagged the speed-up since it was last heard:
        0 while it keeps up."""
        if self._sim is None:
            return 0.0
        return max(0.0, (self.wall() - self._sim_wall) * self.speedup - self.lead_s)


class RealTimeMeter:
    """The simulator's real-time factor (simulated seconds per wall second) over a sliding
    window, from the simulated times a :class:`SimulatorClock` has heard (the vehicles'
    time_boot_ms): telemetry comes every 50 ms or so, so a window of 10 s measures the
    factor to about 0.5 %. Call :meth:`sample` about once a second."""

    def __init__(self, clock: SimulatorClock, window_s: float = 10.0) -> None:
        self.clock = clock
        self.window_s = window_s
        self._samples: deque[tuple[float, float]] = deque()
        self.factors: list[float] = []
        """Every factor measured, one per sample once a window is full."""

    def sample(self) -> float | None:
        """Record (wall, simulated) now; the factor over the last window, once there is one."""
        sim = self.clock.simulated
        if sim is None:
            return None
        wall = self.clock.wall()
        q = self._samples
        q.append((wall, sim))
        while len(q) > 2 and wall - q[1][0] >= self.window_s:
            q.popleft()
        w0, s0 = q[0]
        if wall - w0 < 0.9 * self.window_s:
            return None
        factor = (sim - s0) / (wall - w0)
        self.factors.append(factor)
        return factor

    def summary(self) -> dict[str, float] | None:
        """{"min", "median", "asked"} of the factors measured (None: none yet)."""
        if not self.factors:
            return None
        f = sorted(self.factors)
        return {
            "min": round(f[0], 3),
            "median": round(f[len(f) // 2], 3),
            "asked": self.clock.speedup,
        }


class Pacer:
    """An absolute-deadline period on a mission clock (Crazyswarm2's rate helper): ``await
    pacer.wait()`` returns at the next deadline; deadlines already missed are counted in
    ``missed`` and skipped, never run in a burst."""

    def __init__(self, clock: MissionClock, period: float) -> None:
        if not period > 0:
            raise ValueError(f"period must be greater than 0, not {period!r}")
        self.clock = clock
        self.period = period
        self.deadline = clock.now()
        self.missed = 0

    async def wait(self) -> int:
        """Sleep to the next deadline; returns how many were missed on the way (0 on time)."""
        self.deadline += self.period
        now = self.clock.now()
        missed = 0
        if now > self.deadline:
            missed = int((now - self.deadline) // self.period) + 1
            self.deadline += missed * self.period
            self.missed += missed
        await self.clock.sleep_until(self.deadline)
        return missed


async def every(clock: MissionClock, period: float, body: Callable[[float], Any]) -> None:
    """Run ``body(now)`` every ``period`` mission seconds, forever (cancel to stop); an
    awaitable result is awaited before the next period starts."""
    pacer = clock.pacer(period)
    while True:
        result = body(clock.now())
        if isinstance(result, Awaitable):
            await result
        await pacer.wait()
