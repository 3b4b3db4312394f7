"""Mission stages as a state machine, and the tick loop at T.

The runner reads the ground station's vehicle table, runs the formation law for
every vehicle once per sampling period, and streams the setpoints back through
the ground station. It never blocks on I/O in the tick: the setpoints are
datagrams, the log is a queue, progress is one short line a second.

Stages (mission.stages): take-off (GUIDED, arm, NAV_TAKEOFF, all together, then
hold), formation stages (assign from the current positions, run the law until the
RMS error stays under the tolerance for the hold time), then land (or RTL) and
wait until every vehicle has disarmed.

Operator commands (Ctrl-C, SIGTERM, the TUI) all arrive through
:meth:`Runner.request` as a :class:`Request`; the tick loop acts on them at its
next tick. Whatever ends a mission early, every airborne vehicle is first held
(a setpoint at its present position) and then landed or sent home, and the
operator is told.
"""

from __future__ import annotations

import asyncio
import math
import multiprocessing
import sys
import time
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np

from swarmgcs import assignment, control, formations, obstacles, safety
from swarmgcs.clock import Pacer, RealTimeMeter, SimulatorClock
from swarmgcs.flightlog import FlightLog
from swarmgcs.ids import compact_ids, grouped_lines
from swarmgcs.link.autopilots import AutopilotFamily
from swarmgcs.link.commands import REASON_SEVERITY, CommandError, CommandTimeout, MavResult
from swarmgcs.link.fleet import FleetError, FleetResult, error_reason
from swarmgcs.link.gcs import EventKind, GroundStation, LinkEvent
from swarmgcs.link.modes import ModeIntent
from swarmgcs.link.state import PositionGate
from swarmgcs.mission import FormationStage, LandStage, Mission, TakeoffStage
from swarmgcs.operator import Command, Request, VehicleActions

_REFUSED_FOR_NOW = frozenset({MavResult.FAILED, MavResult.TEMPORARILY_REJECTED})
"""A refusal that may clear (ArduPilot says FAILED where PX4 says TEMPORARILY_REJECTED)."""
PREDICT_MAX_S = 1.0
"""s: the longest a neighbour's last report is advanced by its velocity for the law."""
COMPLETED_WITH_LOSSES = "completed with losses"
"""The result of a mission whose every stage completed and whose every vehicle still heard
landed, but some were lost on the way (``summary["lost"]`` says when and where) or were
left a formation on their own (``summary["left_on_their_own"]``: disarmed in flight, or
switched out of the guided mode by their own failsafe)."""
AIRBORNE_Z_M = safety.AIRBORNE_Z_M
"""m above the origin: a vehicle higher is in the air (separation, keep-outs)."""
HOLD_BEFORE_LAND_S = 1.0
"""s (simulated): how long an interrupted swarm is held before it is landed."""
TAKEOFF_BAND_M = 0.5
"""m: a vehicle has taken off when it is this close to the take-off altitude."""
LEFT_GUIDED_S = 2.0
"""s (mission): a vehicle in a formation stage out of its guided mode this long, though
nobody here asked, has left the mission (its own failsafe; a short dip is not taken)."""
FALL_SPEED_M_S = 5.0
"""m/s down: faster than any descent an autopilot commands (ArduCopter's LAND_SPEED 0.5 m/s,
WPNAV_SPEED_DN at most 5 m/s; PX4's MPC_Z_VEL_MAX_DN 1.5 m/s by default): seen so, and then
disarmed, a vehicle fell."""
CRASH_TEXT = "Crash"
"""How ArduCopter's crash check begins its STATUSTEXT ("Crash: Disarming")."""
DESCENT_POLL_S = 0.5
"""s (mission): how often a descending swarm is checked for touchdown and disarm."""
REPORT_PERIOD_S = 1.0
"""s (wall): vehicles' messages and arming refusals are printed grouped at most this often."""
OFF_LOOP_MIN_VEHICLES = 200
"""Assignments of this many vehicles or more are solved in a worker process (the one
:func:`assignment_pool`) while the tick loop keeps ticking; smaller ones (dense: about
10 ms at 200) are solved in the tick, as before, so small missions stay deterministic
in virtual time. scipy's LAPJVsp (the sparse path) holds the GIL for its whole solve
(a 30 s solve stalled a 1 ms sleeper in another thread for 30 s), so a thread would not
free the loop; the process does (bench/assignment_scale.py --stall)."""

_POOL: ProcessPoolExecutor | None = None


def assignment_pool() -> ProcessPoolExecutor:
    """The one worker process that solves large assignments off the event loop: spawned
    (not forked: the ground station has threads) on first use and kept for the life of
    the process, so its imports (numpy, scipy: about a second) are paid once."""
    global _POOL
    if _POOL is None:
        _POOL = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
    return _POOL


def _drop_pool() -> None:
    """Forget a worker that died (killed, out of memory): the next large assignment spawns
    a new one."""
    global _POOL
    if _POOL is not None:
        _POOL.shutdown(wait=False, cancel_futures=True)
    _POOL = None


@dataclass
class _Solving:
    """An assignment on its way: what it was asked, and its result when it comes."""

    future: asyncio.Future[assignment.Assignment]
    rows: np.ndarray
    """(k,) int: the runner's vehicle rows that were assigned (the active ones)."""
    goals: np.ndarray
    """(M, 3) m ENU: the goals they were assigned among."""
    starts: np.ndarray
    """(N, 3) m ENU: every vehicle's position when it was asked."""
    shape: str
    asked_at: float
    """perf_counter() s when it was asked."""
    ticks_at: int
    """status.ticks when it was asked."""


class LowBatteryError(Exception):
    """A vehicle with too little battery to take off (its charge and the threshold)."""


class MissionAbort(Exception):  # noqa: N818 - an outcome, not an error
    """The mission stops early; ``how`` is "land" or "rtl"."""

    def __init__(self, reason: str, how: str) -> None:
        super().__init__(reason)
        self.reason = reason
        self.how = how


@dataclass
class StageResult:
    name: str
    kind: str
    completed: bool = False
    settle_s: float | None = None
    final_rms_m: float | None = None
    max_overshoot_m: float | None = None
    duration_s: float = 0.0
    note: str = ""
    skipped: bool = False
    """The operator skipped it: not completed, but no timeout policy applies."""

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "kind": self.kind,
            "completed": self.completed,
            "settle_s": self.settle_s,
            "final_rms_m": self.final_rms_m,
            "max_overshoot_m": self.max_overshoot_m,
            "duration_s": round(self.duration_s, 3),
            "note": self.note,
        }


@dataclass
class Status:
    """What the operator sees: a snapshot the TUI and the progress line read."""

    stage: str = "connect"
    stage_index: int = -1
    elapsed_s: float = 0.0
    rms_error_m: float = math.nan
    max_error_m: float = math.nan
    min_separation_m: float = math.nan
    vehicles: int = 0
    lost: int = 0
    paused: bool = False
    ticks: int = 0
    overruns: int = 0
    goals: np.ndarray | None = None
    """(N, 3) m ENU: each vehicle's assigned goal in the current stage (NaN: none)."""
    starts: np.ndarray | None = None


@dataclass
class Runner:
    """Flies one mission through a connected GroundStation."""

    mission: Mission
    gcs: GroundStation
    sysids: list[int]
    log: FlightLog | None = None
    out: TextIO = field(default=sys.stdout)
    on_event: Callable[[str, dict[str, Any]], None] | None = None
    status: Status = field(default_factory=Status)
    results: list[StageResult] = field(default_factory=list)
    min_separation_m: float = math.inf
    assign_executor: Executor | None = None
    """Where assignments are solved: None = in the tick below OFF_LOOP_MIN_VEHICLES, the
    worker process (:func:`assignment_pool`) from it; an executor given here (a test's
    thread pool) solves every assignment, of any size, off the loop."""

    def __post_init__(self) -> None:
        self.law = self.mission.law
        self.clock = self.gcs.clock
        """Mission time, shared with the link (and the TUI): the simulator's own when the
        ground station follows one, so a slow simulator slows the mission, not distorts it."""
        self._requests: asyncio.Queue[Request] = asyncio.Queue()
        self._t0 = self.clock.now()
        self._last_progress = 0.0
        self.status.vehicles = len(self.sysids)
        self.rows = self.gcs.table.rows_of(self.sysids)
        self.landed_ids: set[int] = set()
        """Vehicles out of the mission: taken out by the operator (landed, RTL, disarmed)
        or dropped because they did not answer a command (``dropped``)."""
        self._awaiting: set[int] = set()
        """Vehicles found lost and not yet settled: out of the mission until, heard again,
        ``[safety] on_regained`` has decided (landed, or back in the guided mode)."""
        self.dropped: dict[int, str] = {}
        """Vehicle id -> why it was left out of the mission (a command it never did)."""
        self._ids_set = set(self.sysids)
        self._degraded = np.zeros(len(self.sysids), dtype=bool)
        """Vehicles known degraded at the last tick."""
        self._tasks: set[asyncio.Task[Any]] = set()
        """Background commands (BRAKE or GUIDED for degraded vehicles)."""
        s = self.mission.safety
        self.actions = VehicleActions(self.gcs, self.emit)
        """The operator's land / RTL / disarm of selected vehicles (swarmgcs/operator.py)."""
        self.rules = safety.Rules.of(s)
        """The ``[safety]`` rules (swarmgcs/safety.py): asked once per tick what to do; the
        runner acts on the answer."""
        self.left_on_their_own: dict[int, dict[str, Any]] = {}
        """Vehicle id -> when (mission s), where (ENU m) and why a vehicle left a formation
        stage without being asked: seen disarmed (a crash, a reboot), or out of the guided
        mode for LEFT_GUIDED_S (its own failsafe: LAND, RTL)."""
        self._guided_mode: np.ndarray | None = None
        """(N,) each vehicle's guided mode as HEARTBEAT.custom_mode (its family's), once a
        formation stage has asked."""
        self._away_since = np.full(len(self.sysids), np.nan)
        self._was_armed = np.zeros(len(self.sysids), dtype=bool)
        """(N,) seen armed in a formation stage: only such a vehicle can disarm in flight."""
        """Mission s since each vehicle in a formation stage shows a mode other than its
        family's guided one (NaN: in it)."""
        self.fence_clamps: dict[int, int] = {}
        """Vehicle id -> setpoints sent to it that the geofence moved (summary)."""
        self._fence_told: set[int] = set()
        """Vehicles whose clamped setpoints the operator was told of in this stage."""
        self.gcs.table.gate = PositionGate(
            max_speed=s.gps_max_speed, error_m=s.gps_error_m, rejoin_s=s.gps_rejoin_s
        )
        self._texts_seen = 0
        self._falling: dict[int, tuple[float, list[float], float]] = {}
        """Vehicle id -> when (mission s), where (ENU m) and how fast (m/s down) it was first
        seen falling while armed (FALL_SPEED_M_S)."""
        self._crash_said: set[int] = set()
        """Vehicles that said their crash check's STATUSTEXT (CRASH_TEXT)."""
        """STATUSTEXTs relayed so far: from the first, so what the vehicles said while the
        ground station connected ("GCS Failsafe Cleared") is shown and logged too."""
        self.tick_ms: list[float] = []
        """Wall ms each tick of the law took (its compute: read, law, setpoints, log)."""
        sim = isinstance(self.clock, SimulatorClock)
        self.realtime = RealTimeMeter(self.clock) if sim else None  # type: ignore[arg-type]
        """The simulator's real-time factor, when mission time follows a simulator."""
        self._slow_sim = False
        self.failsafe_params: dict[int, dict[str, float | int]] = {}
        """Vehicle id -> the failsafe parameters set before arming, as the vehicle echoed them."""
        self.lost_log: dict[int, dict[str, Any]] = {}
        """Vehicle id -> when (mission s) and where (lat, lon, alt m AMSL, ENU) it was last
        heard before it was first found lost, and whether it was heard again."""
        self._rejected: dict[int, str] = {}
        """Vehicle id -> why its frames began to be dropped by the signing check, not yet
        told (from the link's SIGNING_REJECTED events, including those before the mission)."""
        for ev in self.gcs.events:
            self._on_link_event(ev)
        self.gcs.subscribe(self._on_link_event)
        if self.assign_executor is None and len(self.sysids) >= OFF_LOOP_MIN_VEHICLES:
            # start the worker (and its imports) now, while the swarm takes off
            try:
                assignment_pool().submit(assignment.assign, np.zeros((1, 3)), np.zeros((1, 3)))
            except (BrokenProcessPool, RuntimeError):
                _drop_pool()

    # ---- time and events -------------------------------------------------------------
    @property
    def speedup(self) -> float:
        """Mission seconds per wall second asked of the clock (the SITL's --speedup)."""
        return self.clock.speedup

    def now(self) -> float:
        """s of mission time since the runner was made."""
        return self.clock.now() - self._t0

    async def sleep(self, seconds: float) -> None:
        """Sleep ``seconds`` of mission time."""
        await self.clock.sleep(seconds)

    def emit(self, kind: str, text: str = "", **fields: Any) -> None:
        """A runner event: to the log, to the TUI (on_event) and, for people, the terminal."""
        fields = {"mission_t": round(self.now(), 2), **fields}
        if self.log is not None:
            self.log.event(kind, text=text, **fields)
        if self.on_event is not None:
            self.on_event(kind, {"text": text, **fields})
        if text:
            print(f"[{self.now():7.1f} s] {text}", file=self.out, flush=True)

    def request(self, req: Request) -> None:
        """Queue an operator command (safe from signal handlers and other tasks)."""
        self._requests.put_nowait(req)

    # ---- the vehicle table -------------------------------------------------------------
    def positions(self) -> np.ndarray:
        return self.gcs.table.positions_enu()[self.rows]

    def velocities(self) -> np.ndarray:
        return self.gcs.table.velocities_enu[self.rows]

    def lost_mask(self) -> np.ndarray:
        """(N,) bool: lost (silent), or its position older than the lost timeout."""
        t = self.gcs.table
        age = self.gcs.now() - t.last_position[self.rows]
        with np.errstate(invalid="ignore"):
            stale = age > self.gcs.config.lost_timeout
        return np.asarray(t.lost[self.rows], dtype=bool) | stale

    def degraded_mask(self) -> np.ndarray:
        """(N,) bool: its position is not believed (the vehicle table's PositionGate)."""
        return np.asarray(self.gcs.table.degraded[self.rows], dtype=bool)

    def law_positions(self) -> np.ndarray:
        """(N, 3) m ENU: each vehicle where it is now by its last report, advanced by its
        last velocity for the age of that report (at most ``PREDICT_MAX_S``): on a lossy,
        late radio the law sees where the neighbours are, not where they were."""
        t = self.gcs.table
        age = self.gcs.now() - t.last_position[self.rows]
        return control.predict_positions(self.positions(), self.velocities(), age, PREDICT_MAX_S)

    def in_mission(self) -> np.ndarray:
        """(N,) bool: vehicles still flown by the law (not lost, not degraded, not out, and
        not lost earlier with its comeback still unsettled)."""
        out = ~self.lost_mask() & ~self.degraded_mask()
        if self.landed_ids or self._awaiting:
            out &= ~np.isin(np.asarray(self.sysids), list(self.landed_ids | self._awaiting))
        return out

    def keep_outs(self) -> obstacles.KeepOut:
        """The keep-outs of the lost vehicles that were in the air, and of those whose
        position is not believed (held: a GPS glitch or no fix, where BRAKE may be refused
        and the vehicle's own failsafe lands it): each last known (believed) position and
        the column below it, grown by its last speed for the time since that report (at
        most ``lost_keepout_coast_s``: then its autopilot has stopped it; ``[safety]
        lost_keepout_*``), until ``lost_keepout_s`` has passed."""
        s = self.mission.safety
        lost = self.lost_mask() | self.degraded_mask()
        t = self.gcs.table
        age = self.gcs.now() - t.last_position[self.rows]
        p = self.positions()
        with np.errstate(invalid="ignore"):
            keep = lost & np.isfinite(p).all(axis=1) & (p[:, 2] > AIRBORNE_Z_M)
            if s.lost_keepout_s > 0:
                keep &= age <= s.lost_keepout_s
        return obstacles.keep_out(
            p[keep],
            self.velocities()[keep],
            age[keep],
            cap_m=s.lost_keepout_cap_m,
            margin_m=s.lost_keepout_margin_m,
            coast_s=s.lost_keepout_coast_s,
        )

    def _note_lost(self, act: bool = True) -> None:
        """Once a second: remember when and where each vehicle was last heard the first time
        it is lost (it stays out of the mission until its comeback is settled), and when a
        lost one is heard again, settle it by ``[safety] on_regained`` (``act``; at the
        mission's end it is only noted)."""
        lost = self.lost_mask()
        t = self.gcs.table
        for k in np.flatnonzero(lost).tolist():
            sysid = self.sysids[k]
            if sysid in self.lost_log and not self.lost_log[sysid]["heard_again"]:
                continue
            r = self.rows[k]
            enu = self.positions()[k]
            self.lost_log[sysid] = {
                "last_heard_s": round(float(t.last_heard[r]) - self._t0, 2),
                "lat": float(t.lat[r]),
                "lon": float(t.lon[r]),
                "alt_m": round(float(t.alt_msl[r]), 2),
                "enu_m": [round(float(x), 2) for x in enu],
                "heard_again": False,
                "outcome": None,
            }
            self._awaiting.add(sysid)
            blind = ""
            how = self.mission.safety.gcs_failsafe
            if act and how != "keep" and float(t.alt_rel[r]) > AIRBORNE_Z_M:
                # A radio that only lost its downlink still hears us, and then the vehicle's
                # GCS failsafe never trips: told blind, it comes down as if it had.
                self.gcs.stop_setpoints([sysid])
                fleet = self.gcs.fleet.land if how == "land" else self.gcs.fleet.rtl
                self._background(fleet([sysid], check=False), blind=True)
                blind = f"; {how.upper()} sent blind (it may still hear us)"
            self.emit(
                "lost",
                f"vehicle {sysid} lost: last heard at {self.lost_log[sysid]['last_heard_s']:.1f} s"
                f" at E {enu[0]:.1f} N {enu[1]:.1f} U {enu[2]:.1f} m; the others keep clear of"
                f" it and the column below it{blind}",
                sysid=sysid,
                **{
                    k2: v
                    for k2, v in self.lost_log[sysid].items()
                    if k2 not in ("heard_again", "outcome")
                },
            )
        for k, sysid in enumerate(self.sysids):
            entry = self.lost_log.get(sysid)
            if entry is not None and not entry["heard_again"] and not lost[k]:
                entry["heard_again"] = True
                if act:
                    self._regained(k, sysid)
                else:
                    self.emit("regained", f"vehicle {sysid} heard again", sysid=sysid)

    def _regained(self, k: int, sysid: int) -> None:
        """A lost vehicle heard again: on the ground it is marked landed; in the air it is
        landed, or with ``[safety] on_regained = "rejoin"`` in a formation stage put back in
        the guided mode and re-assigned (landed if that fails)."""
        entry = self.lost_log[sysid]
        t = self.gcs.table
        r = self.rows[k]
        alt = float(t.alt_rel[r])
        stage = (
            self.mission.stages[self.status.stage_index] if self.status.stage_index >= 0 else None
        )
        what = self.rules.regained(
            airborne=bool(t.armed[r]) and alt > AIRBORNE_Z_M,
            formation_stage=isinstance(stage, FormationStage),
        )
        if what is safety.Regained.MARK_LANDED:
            entry["outcome"] = "landed"
            self._settle(sysid, out=True)
            self.emit(
                "regained",
                f"vehicle {sysid} heard again, on the ground: marked landed",
                sysid=sysid,
                outcome=entry["outcome"],
            )
            return
        if what is safety.Regained.REJOIN:
            entry["outcome"] = "rejoining"
            self.emit(
                "regained",
                f"vehicle {sysid} heard again at {alt:.1f} m: rejoining ([safety] on_regained)",
                sysid=sysid,
                outcome=entry["outcome"],
            )
            self._background(self._rejoin(sysid))
            return
        entry["outcome"] = "landed where heard again"
        self._settle(sysid, out=True)
        self.gcs.stop_setpoints([sysid])
        self.emit(
            "regained",
            f"vehicle {sysid} heard again at {alt:.1f} m: landing it where it is, out of the "
            "formation ([safety] on_regained)",
            sysid=sysid,
            outcome=entry["outcome"],
        )
        self._background(self.gcs.fleet.land([sysid], check=False))

    def _settle(self, sysid: int, *, out: bool) -> None:
        """A lost vehicle's comeback is settled: out of the mission for good, or back in."""
        if out:
            self.landed_ids.add(sysid)
        self._awaiting.discard(sysid)

    async def _rejoin(self, sysid: int) -> FleetResult:
        """Back in the guided mode (its failsafe may have switched it to LAND), then in the
        mission: the formation re-assigns it at its next tick. Landed if that fails."""
        res = await self.gcs.fleet.set_mode(ModeIntent.GUIDED, [sysid], check=False)
        entry = self.lost_log[sysid]
        if res.failed:
            entry["outcome"] = f"landed: could not rejoin: {grouped_lines(res.reasons())}"
            self._settle(sysid, out=True)
            self.emit("regained", f"vehicle {sysid}: {entry['outcome']}", sysid=sysid)
            return await self.gcs.fleet.land([sysid], check=False)
        entry["outcome"] = "rejoined"
        self._settle(sysid, out=False)
        self.emit("rejoin", f"vehicle {sysid} back in the guided mode: rejoining the formation")
        return res

    def hold_all(self, mask: np.ndarray | None = None) -> None:
        """Hold the vehicles in the mission (or ``mask``) where they are; one outside the
        geofence is held at the nearest point inside it instead (``_fenced``)."""
        ids = np.asarray(self.sysids)
        keep = self.in_mission() if mask is None else mask
        if not keep.any():
            return
        p = self.positions()
        fenced = self.rules.clamp(p[keep], np.zeros((int(keep.sum()), 3)))
        inside = keep.copy()
        if fenced.clamped.any():
            rows = np.flatnonzero(keep)[fenced.clamped]
            inside[rows] = False
            self._fence_events(ids[rows])
            self.gcs.send_setpoints_enu(
                ids[rows], fenced.position[fenced.clamped], fenced.velocity[fenced.clamped]
            )
        if inside.any():
            self.gcs.hold_position(ids[inside].tolist())

    def _fenced(
        self, ids: np.ndarray, send: np.ndarray, p_d: np.ndarray, v_d: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The rows ``send`` of the setpoints (p_d, v_d) held inside the geofence
        (``[safety] geofence_*``, swarmgcs/safety.py's ``fence_setpoints``): returns new
        arrays (the other rows as given); the vehicles moved are counted and told."""
        if not send.any():
            return p_d, v_d
        fenced = self.rules.clamp(p_d[send], v_d[send])
        if not fenced.clamped.any():
            return p_d, v_d
        p_d, v_d = p_d.copy(), v_d.copy()
        p_d[send], v_d[send] = fenced.position, fenced.velocity
        self._fence_events(ids[np.flatnonzero(send)[fenced.clamped]])
        return p_d, v_d

    def _fence_events(self, moved: np.ndarray) -> None:
        """Count the vehicles whose setpoint the fence moved; tell the operator of each
        once a stage (a ``fence`` event naming them)."""
        for sysid in moved.tolist():
            self.fence_clamps[sysid] = self.fence_clamps.get(sysid, 0) + 1
        new = sorted(set(moved.tolist()) - self._fence_told)
        if not new:
            return
        self._fence_told.update(new)
        noun = "vehicle" if len(new) == 1 else "vehicles"
        self.emit(
            "fence",
            f"{noun} {compact_ids(new)}: setpoints held inside the geofence "
            f"({self.rules.fence.describe()})",
            sysids=new,
        )

    # ---- the mission -----------------------------------------------------------------
    async def run(self) -> dict[str, Any]:
        """Fly every stage; on any early end, hold then land. Returns the summary."""
        result = "ok"
        try:
            for index, stage in enumerate(self.mission.stages):
                self.status.stage_index = index
                self.status.stage = stage.name
                self._fence_told.clear()
                self.emit(
                    "stage",
                    f"stage {index + 1}/{len(self.mission.stages)}: {stage.name}",
                    index=index,
                    name=stage.name,
                    stage_kind=stage.kind,
                )
                if isinstance(stage, TakeoffStage):
                    res = await self._takeoff(stage)
                elif isinstance(stage, FormationStage):
                    res = await self._formation(index, stage)
                else:
                    res = await self._land(stage)
                self.results.append(res)
                self.emit(
                    "stage_end",
                    f"{stage.name}: {'done' if res.completed else res.note}",
                    result=res.as_dict(),
                )
                abort = self.rules.timeout(
                    stage.name,
                    res.note,
                    completed=res.completed,
                    skipped=res.skipped,
                    landing=isinstance(stage, LandStage),
                )
                if abort is not None:
                    raise MissionAbort(abort.reason, abort.how)
        except MissionAbort as abort:
            result = abort.reason
            self._record_aborted_stage(abort.reason)
            self.emit(
                "abort",
                f"mission ends early: {abort.reason}; {abort.how} all",
                reason=abort.reason,
                how=abort.how,
            )
            await self._bring_down(abort.how)
        except (FleetError, TimeoutError) as exc:
            result = str(exc)
            self._record_aborted_stage(result)
            self.emit("abort", f"mission ends early: {exc}; land all", reason=str(exc))
            await self._bring_down(self.rules.end)
        except Exception as exc:  # a bug must still bring the swarm down, and say so
            result = f"internal error: {type(exc).__name__}: {exc}"
            self._record_aborted_stage(result)
            self.emit(
                "abort",
                f"mission ends early on an internal error ({result}); {self.rules.end} all",
                reason=result,
            )
            await self._bring_down(self.rules.end)
        for task in list(self._tasks):  # nothing of the mission outlives it
            task.cancel()
        self._note_lost(act=False)  # lost since the last progress line
        landed = self._landed_count()
        all_done = len(self.results) == len(self.mission.stages) and all(
            r.completed for r in self.results
        )
        if result == "ok" and not all_done:
            result = "stages incomplete"
        if result == "ok" and landed < len(self.sysids):
            lost = int(self.lost_mask().sum())
            if lost and landed + lost >= len(self.sysids):
                result = COMPLETED_WITH_LOSSES  # every vehicle still heard is down
            else:
                result = f"{len(self.sysids) - landed} vehicles not landed"
        if result == "ok" and self.left_on_their_own:
            result = COMPLETED_WITH_LOSSES  # every vehicle down, some left by themselves
        return {
            "result": result,
            "mission": self.mission.name,
            "vehicles": len(self.sysids),
            "landed": landed,
            "min_separation_m": None
            if math.isinf(self.min_separation_m)
            else round(self.min_separation_m, 3),
            "ticks": self.status.ticks,
            "overruns": self.status.overruns,
            "tick": self.tick_summary(),
            "sitl_realtime_factor": None if self.realtime is None else self.realtime.summary(),
            "period_s": self.law.T,
            "stages": [r.as_dict() for r in self.results],
            "dropped": {str(s): why for s, why in sorted(self.dropped.items())},
            "lost": {str(s): entry for s, entry in sorted(self.lost_log.items())},
            "autopilots": self._autopilot_counts(),
            "failsafe_params": {str(s): p for s, p in sorted(self.failsafe_params.items())},
            "fence_clamps": {str(s): n for s, n in sorted(self.fence_clamps.items())},
            "left_on_their_own": {str(s): e for s, e in sorted(self.left_on_their_own.items())},
        }

    def _autopilot_counts(self) -> dict[str, int]:
        """Family label -> how many of the mission's vehicles are of it."""
        out: dict[str, int] = {}
        for s in self.sysids:
            label = self.gcs.autopilot(s).label
            out[label] = out.get(label, 0) + 1
        return out

    def _record_aborted_stage(self, why: str) -> None:
        """The stage the mission ended in stays in the summary: not completed, and why."""
        index = self.status.stage_index
        if 0 <= index < len(self.mission.stages) and len(self.results) == index:
            stage = self.mission.stages[index]
            res = StageResult(stage.name, stage.kind, note=f"aborted: {why}")
            self.results.append(res)

    def _landed_count(self) -> int:
        t = self.gcs.table
        armed = np.asarray(t.armed[self.rows], dtype=bool)
        return int((~armed & ~self.lost_mask()).sum())

    # ---- operator requests handled between ticks -----------------------------------
    async def _handle_requests(self) -> str | None:
        """Act on queued requests; returns "skip" when the stage should end."""
        outcome = None
        while not self._requests.empty():
            req = self._requests.get_nowait()
            c = req.command
            if c is Command.INTERRUPT:
                raise MissionAbort("interrupted by the operator", self.rules.end)
            if c is Command.LAND_ALL:
                raise MissionAbort("operator: land all", "land")
            if c is Command.RTL_ALL:
                raise MissionAbort("operator: RTL all", "rtl")
            if c is Command.PAUSE and not self.status.paused:
                self.status.paused = True
                self._pause_hold = self.positions().copy()
                self.emit("pause", "paused: holding every vehicle")
            elif c is Command.RESUME and self.status.paused:
                self.status.paused = False
                self.emit("resume", "resumed")
            elif c is Command.SKIP:
                outcome = "skip"
            else:
                await self._take_out(req)
        return outcome

    async def _take_out(self, req: Request) -> None:
        """LAND, RTL or DISARM selected vehicles: they leave the mission, the rest fly on
        (carried out by swarmgcs/operator.py's VehicleActions, as without a mission)."""
        c = req.command
        if c in (Command.LAND, Command.RTL):
            ids = [s for s in req.sysids if s in self.sysids]
            self.landed_ids.update(ids)  # out of the law before the command goes
            await self.actions.take_out(c, ids)
        elif c is Command.DISARM:
            res = await self.actions.disarm(req.sysids, force=req.force)
            self.landed_ids.update(res.succeeded)  # a disarmed vehicle is out of the mission

    async def _handle_requests_descending(self) -> None:
        """While the swarm comes down: land/RTL (all or selected) and disarm still act;
        the rest is answered, never silently dropped."""
        while not self._requests.empty():
            req = self._requests.get_nowait()
            c = req.command
            if c in (Command.LAND_ALL, Command.RTL_ALL):
                ids = [s for s in self.sysids if s not in self.landed_ids]
                fleet = self.gcs.fleet.land if c is Command.LAND_ALL else self.gcs.fleet.rtl
                res = await fleet(ids, check=False)
                self.emit(
                    "descend",
                    f"operator: {c.value}: sent to {len(res.succeeded)} "
                    f"vehicles, failed {res.failed}",
                )
            elif c in (Command.LAND, Command.RTL, Command.DISARM):
                await self._take_out(req)
            else:
                self.emit(
                    "ignored", f"operator: {c.value} ignored: the swarm is already coming down"
                )

    # ---- stages --------------------------------------------------------------------------
    async def _takeoff(self, stage: TakeoffStage) -> StageResult:
        res = StageResult(stage.name, stage.kind)
        start = self.now()
        fleet = self.gcs.fleet
        ids = await self._fly_on_without(self._battery_for_takeoff(), "the battery check")
        await self._set_gcs_failsafe(ids)
        modes = await fleet.set_takeoff_mode(ids, check=False)
        by_mode = self._by_mode(modes)
        label = "/".join(by_mode) or "GUIDED"
        ids = await self._fly_on_without(modes, label)
        if len(by_mode) > 1:
            self.emit(
                "guided",
                f"{len(ids)} vehicles in their take-off modes: "
                + ", ".join(f"{m} {compact_ids(v)}" for m, v in by_mode.items()),
            )
        else:
            self.emit("guided", f"{len(ids)} vehicles in {label}")
        ids = await self._fly_on_without(await self._arm(ids), "arming")
        self.emit("armed", f"{len(ids)} vehicles armed")
        ids = await self._fly_on_without(await self._take_off(ids, stage.altitude), "take-off")
        self.emit("takeoff", f"taking off to {stage.altitude:g} m")
        climb_start = self.now()  # settle counts the climb, not the command exchange
        pacer = self.clock.pacer(self.law.T)
        climbing = self.in_mission()
        while True:
            started = time.perf_counter()
            await self._handle_requests()
            climbing = self._lost_in_climb(climbing)
            z = self.positions()[:, 2]
            up = (np.abs(z - stage.altitude) < TAKEOFF_BAND_M) | ~self.in_mission()
            self._record_tick(self.positions(), None)
            if up.all():
                res.completed = True
                break
            if self.now() - climb_start > stage.timeout:  # the climb's, not the commands'
                res.note = f"timed out: {int((~up).sum())} vehicles not at {stage.altitude:g} m"
                break
            self._progress()
            await self._next_tick(pacer, started)
        res.settle_s = round(self.now() - climb_start, 2)
        self.hold_all()
        await self._guided_after_climb()
        res.duration_s = self.now() - start
        return res

    def _battery_for_takeoff(self) -> FleetResult:
        """Every vehicle, those with too little battery to take off (``[safety]
        battery_takeoff_pct``, by their SYS_STATUS) as failed with their charge."""
        t = self.gcs.table
        low = self.rules.takeoff_battery(np.asarray(t.battery_remaining[self.rows]))
        errors = {self.sysids[k]: LowBatteryError(why) for k, why in low.items()}
        ok = {s: None for s in self.sysids if s not in errors}
        return FleetResult("battery check", ok, errors)

    def _lost_in_climb(self, climbing: np.ndarray) -> np.ndarray:
        """Vehicles lost while they climb (not taken out, not held) end the mission by
        ``[safety] on_lost`` or ``[swarm] min_vehicles``; else the others climb on without
        them (each lost one is told, sent LAND blind and kept clear of by _note_lost).
        Returns who still climbs."""
        now = self.in_mission()
        gone_rows = climbing & ~now & ~self.degraded_mask()
        gone_rows &= ~np.isin(np.asarray(self.sysids), list(self.landed_ids))
        if not gone_rows.any():
            return climbing
        gone = [self.sysids[k] for k in np.flatnonzero(gone_rows).tolist()]
        left = int(now.sum())
        abort = self.rules.lost(gone, left, self.mission.swarm.min_vehicles)
        if abort is not None:
            raise MissionAbort(abort.reason, abort.how)
        noun = "vehicle" if len(gone) == 1 else "vehicles"
        self.emit(
            "vehicles_dropped",
            f"{noun} {compact_ids(gone)} lost in the climb; the other {left} climb on",
            sysids=gone,
        )
        return climbing & ~gone_rows

    @staticmethod
    def _by_mode(res: FleetResult) -> dict[str, list[int]]:
        """Mode label -> the vehicles a fleet's set_mode put in it."""
        out: dict[str, list[int]] = {}
        for s, mode in sorted(res.returned.items()):
            out.setdefault(getattr(mode, "label", str(mode)), []).append(s)
        return out

    async def _guided_after_climb(self) -> None:
        """Vehicles whose family takes off outside its guided mode (PX4: NAV_TAKEOFF into
        AUTO.TAKEOFF, then Hold) are put in it now, with its pre-roll (a hold streamed
        faster than 2 Hz first: PX4 refuses OFFBOARD without it)."""
        later = [
            s
            for s, keep in zip(self.sysids, self.in_mission().tolist(), strict=True)
            if keep and self.gcs.family(s).guided_after_takeoff
        ]
        if not later:
            return
        res = await self.gcs.fleet.set_mode(ModeIntent.GUIDED, later, check=False)
        label = "/".join(self._by_mode(res)) or "the guided mode"
        ok = await self._fly_on_without(res, label)
        if ok:
            self.emit("guided", f"{len(ok)} vehicles in {label} after the climb", sysids=ok)

    async def _arm(self, ids: list[int]) -> FleetResult:
        """Arm every vehicle once it is ready (it has heard us, its pre-arm checks pass);
        refusals are retried while they may clear and shown as they come, grouped by the
        vehicles' own reasons. Returns every vehicle's outcome (those that never armed are
        named with their reasons in an ``arm_failed`` event)."""
        refused: dict[int, str] = {}

        def on_refused(sysid: int, exc: CommandError) -> None:
            refused[sysid] = error_reason(exc)

        arming = asyncio.ensure_future(
            self.gcs.fleet.arm_when_ready(ids, on_refused=on_refused, check=False)
        )
        try:
            while not arming.done():
                await asyncio.wait({arming}, timeout=REPORT_PERIOD_S)
                self.relay_statustext()
                if refused:
                    self.emit(
                        "arm_refused",
                        f"arming refused (retrying for up to {self.gcs.config.arm_timeout:g} s): "
                        + grouped_lines(refused),
                        reasons=dict(refused),
                    )
                    refused.clear()
        finally:
            arming.cancel()
        res = arming.result()
        if res.failed:
            self.emit(
                "arm_failed",
                "arming failed: " + grouped_lines(res.reasons()),
                reasons=res.reasons(),
            )
        return res

    async def _take_off(self, ids: list[int], altitude: float) -> FleetResult:
        """NAV_TAKEOFF to every vehicle. One refused with FAILED (ArduPilot) or
        TEMPORARILY_REJECTED (PX4's word for the same) may have disarmed while others were
        still arming (ArduCopter disarms after DISARM_DELAY, 10 s, on the ground): it is
        armed again and asked once more. So is one that never answered and now shows
        disarmed: over a lossy radio every copy may have been lost until it disarmed
        itself, and the FAILED answers to the later copies too."""
        fleet = self.gcs.fleet
        res = await fleet.takeoff(altitude, ids, check=False)
        t = self.gcs.table
        again = [
            s
            for s, e in res.errors.items()
            if (isinstance(e, CommandError) and e.result in _REFUSED_FOR_NOW)
            or (isinstance(e, CommandTimeout) and not t.armed[t.row_of(s)])
        ]
        # PX4 accepts NAV_TAKEOFF disarmed and waits for the arm: one that disarmed itself
        # (COM_DISARM_PRFLT) before the command is armed again; armed, it is a no-op
        waiting = [s for s in res.returned if self.gcs.family(s).takeoff_accepted_disarmed]
        if waiting:
            rearmed = await fleet.arm(waiting, check=False)
            if rearmed.failed:
                res = FleetResult(
                    res.operation,
                    {s: v for s, v in res.returned.items() if s not in rearmed.errors},
                    {**res.errors, **rearmed.errors},
                )
        if not again:
            return res
        self.emit(
            "rearm",
            f"take-off refused by {compact_ids(again)} (or never answered and now disarmed): "
            "arming again",
            sysids=again,
        )
        armed = await fleet.arm(again, check=False)
        retry = await fleet.takeoff(altitude, armed.succeeded, check=False)
        errors = {s: e for s, e in res.errors.items() if s not in retry.returned}
        errors.update(armed.errors)
        errors.update(retry.errors)
        return FleetResult(res.operation, {**res.returned, **retry.returned}, errors)

    async def _fly_on_without(self, res: FleetResult, what: str) -> list[int]:
        """The vehicles that did ``what``; those that did not are named with their reasons
        and left out of the mission (landed if they are up, disarmed if not), and the
        mission flies on without them while at least ``[swarm] min_vehicles`` remain and
        ``[safety] on_lost`` is ``continue``. Otherwise raises FleetError: one silent
        vehicle never ends the swarm's mission unless the mission says so."""
        if not res.failed:
            return res.succeeded
        reasons = res.reasons()
        left = len(self.sysids) - len(self.landed_ids) - len(res.failed)
        need = self.mission.swarm.min_vehicles or len(self.sysids)
        why = self.rules.fly_on_without(left, need)
        if why is not None:
            self.emit(
                "vehicles_failed",
                f"{what} failed: {grouped_lines(reasons)}; {why}: the mission ends",
                reasons=reasons,
            )
            raise FleetError(res)
        self.dropped.update(reasons)
        self.landed_ids.update(res.failed)
        self.emit(
            "vehicles_dropped",
            f"{what} failed: {grouped_lines(reasons)}; flying on with the other {left} "
            f"(at least {need} needed)",
            reasons=reasons,
        )
        await self._make_safe(res.failed)
        return res.succeeded

    async def _make_safe(self, ids: list[int]) -> None:
        """Vehicles left out of the mission: land those in the air, disarm those on the
        ground (best effort: they may not answer; the outcome is logged)."""
        t = self.gcs.table
        rows = t.rows_of(ids)
        up = np.asarray(t.alt_rel[rows] > TAKEOFF_BAND_M) & np.asarray(t.armed[rows])
        air = [s for s, u in zip(ids, up.tolist(), strict=True) if u]
        ground = [s for s, u in zip(ids, up.tolist(), strict=True) if not u]
        self.gcs.stop_setpoints(ids)
        for verb, group, op in (
            ("land", air, self.gcs.fleet.land),
            ("disarm", ground, self.gcs.fleet.disarm),
        ):
            if group:
                r = await op(group, check=False)
                self.emit(
                    "make_safe",
                    f"{verb} {compact_ids(group)} (left out): ok {compact_ids(r.succeeded)}"
                    + (f", failed {grouped_lines(r.reasons())}" if r.failed else ""),
                    sysids=group,
                )

    async def _check_gcs_sysid(self, ids: list[int], names: tuple[str, ...]) -> None:
        """A GCS failsafe that counts only heartbeats from one system id (ArduPilot's
        MAV_GCS_SYSID, SYSID_MYGCS before 4.7): say so when a vehicle's is not ours."""
        ours = self.gcs.config.system_id
        res = await self.gcs.fleet.run(
            "read the GCS system id",
            lambda s: self.gcs.get_param_any(s, names),
            ids,
            check=False,
        )
        other = {
            s: f"{name} is {value:g}" for s, (name, value) in res.returned.items() if value != ours
        }
        if other:
            self.emit(
                "warning",
                f"{grouped_lines(other)}, not this ground station's system id {ours}: their "
                f"GCS failsafe will not hear it (set the parameter to {ours} or "
                "[swarm] gcs_system_id to theirs)",
                sysids=sorted(other),
            )
        if res.failed:
            self.emit(
                "warning",
                f"could not read {' / '.join(names)}: " + grouped_lines(res.reasons()),
                sysids=res.failed,
            )

    async def _set_gcs_failsafe(self, ids: list[int]) -> None:
        """Each family's failsafe parameters on the vehicles of that family: the GCS
        failsafe (ArduPilot FS_GCS_ENABLE; PX4 NAV_DLL_ACT after COM_DL_LOSS_T, without
        COM_FAIL_ACT_T's Hold first), so a killed ground station lands them (or brings them
        home), and a hold when the setpoints stop (PX4 COM_OBL_RC_ACT). A vehicle that only
        shares a family's conventions (a generic autopilot) is left as it is. What each
        vehicle echoed back is kept (``failsafe_params``) for the summary."""
        what = self.mission.safety.gcs_failsafe
        by_family: dict[AutopilotFamily, list[int]] = {}
        for s in ids:
            family = self.gcs.family(s)
            if self.gcs.autopilot(s) is family.autopilot and family.failsafe_params(what):
                by_family.setdefault(family, []).append(s)
        if not by_family:
            return
        done: list[int] = []
        parts: list[str] = []
        for family, members in by_family.items():
            if family.gcs_sysid_params and family.gcs_failsafe_params(what):
                await self._check_gcs_sysid(members, family.gcs_sysid_params)
            ok = set(members)
            params = family.failsafe_params(what)
            for name, value in params.items():
                res = await self.gcs.fleet.set_param(name, value, members, check=False)
                if res.failed:
                    self.emit(
                        "warning",
                        f"could not set the GCS failsafe ({what}) on {compact_ids(res.failed)}: "
                        + grouped_lines({v: error_reason(res.errors[v]) for v in res.failed}),
                        failed=res.failed,
                    )
                for s, held in res.returned.items():
                    self.failsafe_params.setdefault(s, {})[name] = held
                ok -= set(res.failed)
            if family.gcs_failsafe_params(what):
                done.extend(sorted(ok))
            if ok:
                said = ", ".join(f"{n}={v:g}" for n, v in params.items())
                parts.append(f"{family.label} {compact_ids(sorted(ok))}: {said}")
        if what == "keep":
            self.emit("failsafe", "setpoint loss holds: " + "; ".join(parts))
            return
        self.emit(
            "failsafe",
            f"GCS failsafe: {len(done)} vehicles {what} if this ground station falls silent"
            + (f" ({'; '.join(parts)})" if parts else ""),
        )

    async def _formation(self, index: int, stage: FormationStage) -> StageResult:
        """Assign, then run the law until the formation holds (or the stage times out).

        The assignment is solved off the loop for large swarms (``_assign``): until the
        first one arrives the swarm holds as the previous stage left it (every tick is
        still recorded and operator commands still act); a re-assignment (vehicles lost,
        out or back) lets the others fly on to their present goals meanwhile, the lost
        one's place simply empty, until the new goals arrive."""
        res = StageResult(stage.name, stage.kind)
        spec = stage.spec(self.mission.path.parent)
        law = self.law
        n = len(self.sysids)
        members = np.zeros(n, dtype=bool)
        goals_of = np.full((n, 3), np.nan)
        starts = self.positions()
        solving: _Solving | None = self._assign(spec, self.in_mission())
        assigned = False
        if solving.future.done():  # solved in the tick (a small swarm)
            members, goals_of, starts = self._assigned(solving)
            solving, assigned = None, True
        else:  # no goal of this stage yet (the TUI, the log): the swarm holds
            self.status.goals = None
        if self.status.paused:  # paused before this stage began: hold where they are now
            self._pause_hold = self.positions().copy()
        start = self.now()
        paused_s = 0.0
        below_since: float | None = None
        overshoot = 0.0
        rms = math.nan
        ids = np.asarray(self.sysids)
        pacer = self.clock.pacer(law.T)
        try:
            while True:
                started = time.perf_counter()
                if await self._handle_requests() == "skip":
                    res.note = "skipped by the operator"
                    res.skipped = True
                    break
                self._watch_degraded()
                self._watch_disarmed()
                if solving is not None and solving.future.done():
                    members, goals_of, starts = self._assigned(solving)
                    solving, assigned = None, True
                if not assigned:  # the first assignment is being solved: hold, keep ticking
                    self._record_tick(self.positions(), None, v=self.velocities())
                    if self.now() - start > stage.timeout:
                        res.note = f"timed out after {stage.timeout:g} s waiting for the assignment"
                        break
                    self._progress()
                    await self._next_tick(pacer, started)
                    continue
                active = self.in_mission()
                if solving is not None:  # the others fly on; nothing to one that left
                    members = members & active
                elif not np.array_equal(active, members):
                    left = members & ~active & ~self.degraded_mask()
                    taken = np.isin(ids, list(self.landed_ids))
                    gone = ids[left & ~taken].tolist()  # lost, not taken out on purpose
                    abort = self.rules.lost(
                        gone, int(active.sum()), self.mission.swarm.min_vehicles
                    )
                    if abort is not None:
                        raise MissionAbort(abort.reason, abort.how)
                    out = ids[left & taken].tolist()
                    joined = ids[active & ~members].tolist()
                    what = "; ".join(
                        f"{label} {compact_ids(group)}"
                        for label, group in (("lost or out:", gone + out), ("back:", joined))
                        if group
                    )
                    self.emit(
                        "reassign",
                        f"vehicles {what}: re-assigning {int(active.sum())}",
                        lost=gone,
                        out=out,
                        joined=joined,
                    )
                    solving = self._assign(spec, active)
                    if solving.future.done():
                        members, goals_of, starts = self._assigned(solving)
                        solving = None
                    else:
                        members = members & active
                p = self.positions()
                v = self.velocities()
                t = self.now()
                if self.status.paused:
                    paused_s += law.T
                    p_d, v_d = self._pause_hold, np.zeros_like(p)
                else:
                    q = self.law_positions()
                    ko = self.keep_outs()
                    push = obstacles.keep_out_repulsion(q, ko, law.alpha, law.beta, law.r_s)
                    u = control.formation_velocity(q, v, goals_of, law, members=members, push=push)
                    p_d, v_d = control.setpoints(q, u, law.T)
                send = members & np.isfinite(p_d).all(axis=1)
                p_d, v_d = self._fenced(ids, send, p_d, v_d)
                if send.any():
                    self.gcs.send_setpoints_enu(ids[send], p_d[send], v_d[send])
                rms = control.rms_formation_error(p, goals_of, members)
                err = np.linalg.norm(p - goals_of, axis=1)
                max_err = float(np.nanmax(np.where(members, err, np.nan))) if members.any() else 0.0
                overshoot = max(overshoot, _overshoot(p, starts, goals_of, members))
                self._record_tick(p, goals_of, rms=rms, max_err=max_err, sp=(p_d, v_d), v=v)
                elapsed = t - start - paused_s
                if rms < stage.tolerance and solving is None:
                    below_since = t if below_since is None else below_since
                    if t - below_since >= stage.hold:
                        res.completed = True
                        res.settle_s = round(below_since - start - paused_s, 2)
                        break
                else:
                    below_since = None
                if elapsed > stage.timeout:
                    res.note = f"timed out after {stage.timeout:g} s at RMS error {rms:.2f} m"
                    break
                self._progress()
                await self._next_tick(pacer, started)
        finally:
            if solving is not None:  # the stage ends before its assignment: drop it
                solving.future.cancel()
        res.final_rms_m = round(rms, 3)
        res.max_overshoot_m = round(overshoot, 3)
        res.duration_s = self.now() - start
        self.hold_all()
        return res

    def _watch_degraded(self) -> None:
        """A vehicle whose position is not believed stops where it is (BRAKE: it holds
        where it believes it is, so a wrong position does not fly it anywhere) and leaves
        the law; the others keep clear of its last believed position. When its reports
        are consistent again it is put back in GUIDED and re-assigned."""
        now = self.degraded_mask()
        ids = np.asarray(self.sysids)
        if self.landed_ids:
            out = np.isin(ids, list(self.landed_ids))
        else:
            out = np.zeros(len(ids), dtype=bool)
        new = ids[now & ~self._degraded & ~out].tolist()
        back = ids[~now & self._degraded & ~out].tolist()
        self._degraded = now.copy()
        t = self.gcs.table
        if new:
            why = {s: str(t.degraded_reason[t.row_of(s)]) for s in new}
            self.emit(
                "degraded",
                f"not believed, held (BRAKE): {grouped_lines(why)}",
                reasons=why,
            )
            self.gcs.stop_setpoints(new)
            self._background(self.gcs.fleet.set_mode(ModeIntent.BRAKE, new, check=False))
        if back:
            self.emit("rejoin", f"{compact_ids(back)}: position believed again, rejoining")
            self._background(self.gcs.fleet.set_mode(ModeIntent.GUIDED, back, check=False))

    def _watch_disarmed(self) -> None:
        """A vehicle in the mission that shows disarmed though nobody here asked (a crash,
        a reboot, another ground station), or that has shown a mode other than its
        family's guided one for LEFT_GUIDED_S (its own failsafe switched it to LAND or RTL),
        leaves the mission at once, so the others are re-assigned instead of waiting on a
        goal it will never reach. It is told, named in the summary's ``dropped`` and
        ``left_on_their_own`` (when, where, why), and the mission counts it a loss."""
        t = self.gcs.table
        if self._guided_mode is None:
            self._guided_mode = np.array([
                self.gcs.family(s).intents[ModeIntent.GUIDED].custom_mode for s in self.sysids
            ])  # fmt: skip
        member = self.in_mission()
        armed = np.asarray(t.armed[self.rows], dtype=bool)
        mode = np.asarray(t.custom_mode[self.rows])
        now = self.now()
        away = member & armed & (mode >= 0) & (mode != self._guided_mode)
        self._away_since[~away] = np.nan
        self._away_since[away & np.isnan(self._away_since)] = now
        self._was_armed |= armed
        rows = self.rules.left_on_their_own(
            armed,
            member,
            away_s=now - self._away_since,
            after_s=LEFT_GUIDED_S,
            was_armed=self._was_armed,
        )
        if not rows:
            return
        p, when = self.positions(), round(now, 2)
        ids = [self.sysids[k] for k in rows]
        for sysid, k in zip(ids, rows, strict=True):
            where = [round(float(x), 1) for x in p[k]]
            if armed[k]:
                label = getattr(t.mode[self.rows[k]], "label", f"custom mode {mode[k]}")
                why = f"switched to {label} by itself (its own failsafe)"
            else:
                why = "disarmed in flight (a crash, a reboot, another ground station)"
            self.left_on_their_own[sysid] = {"t_s": when, "where_enu_m": where, "why": why}
            self.dropped[sysid] = f"{why} at {when:g} s, last at {where} m (ENU)"
        self.landed_ids.update(ids)
        self.gcs.stop_setpoints(ids)
        self.emit(
            "vehicles_dropped",
            f"left the mission on their own: "
            f"{grouped_lines({s: self.left_on_their_own[s]['why'] for s in ids})}; "
            "the others fly on",
            sysids=ids,
        )

    def _watch_falls(self) -> None:
        """Coming down (land, RTL, an abort), disarmed is landed, unless the vehicle fell: it
        was seen descending faster than FALL_SPEED_M_S, or said its crash check's
        STATUSTEXT, and then disarmed. Such a vehicle is on the ground but crashed: named
        in the summary's ``left_on_their_own`` (when and where it was first seen falling,
        why), and the mission counts it a loss. (In a formation stage _watch_disarmed takes
        any vehicle disarmed in flight out at once.)"""
        self.relay_statustext()  # a crash text that came with the disarm counts now
        t = self.gcs.table
        armed = np.asarray(t.armed[self.rows], dtype=bool)
        v, p, now = self.velocities(), self.positions(), round(self.now(), 2)
        with np.errstate(invalid="ignore"):
            falling = armed & (v[:, 2] < -FALL_SPEED_M_S)
        for k in np.flatnonzero(falling).tolist():
            where = [round(float(x), 1) for x in p[k]]
            self._falling.setdefault(self.sysids[k], (now, where, round(float(-v[k, 2]), 1)))
        fell: dict[int, str] = {}
        for k, sysid in enumerate(self.sysids):
            if armed[k] or sysid in self.left_on_their_own:
                continue
            seen = self._falling.get(sysid)
            said = sysid in self._crash_said
            if seen is None and not said:
                continue
            how = [f"seen at {seen[2]:g} m/s down"] if seen else []
            how += ["its crash check said so"] if said else []
            why = f"fell while coming down ({', '.join(how)}), then disarmed: a crash"
            when, where = (seen[0], seen[1]) if seen else (now, [round(float(x), 1) for x in p[k]])
            self.left_on_their_own[sysid] = {"t_s": when, "where_enu_m": where, "why": why}
            fell[sysid] = why
        if fell:
            self.emit(
                "vehicles_dropped",
                f"crashed, not landed: {grouped_lines(fell)}; counted a loss",
                sysids=sorted(fell),
            )

    def _background(self, coro, *, blind: bool = False) -> None:
        """Commands that must not stall the tick (their outcome is logged when done;
        ``blind``: sent to a vehicle we cannot hear, so no answer is no news)."""
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)

        def done(tk: asyncio.Task) -> None:
            self._tasks.discard(tk)
            if tk.cancelled() or blind:
                return
            exc = tk.exception()
            res = tk.result() if exc is None else None
            if exc is not None or (res is not None and res.failed):
                why = str(exc) if exc is not None else grouped_lines(res.reasons())
                self.emit("warning", f"{getattr(res, 'operation', 'command')} failed: {why}")

        task.add_done_callback(done)

    def _assign(self, spec: formations.FormationSpec, active: np.ndarray) -> _Solving:
        """Ask for the active vehicles' assignment to the formation's goals from where they
        are now: solved here below OFF_LOOP_MIN_VEHICLES (the result is then ready),
        otherwise in the worker process (or ``assign_executor``) while the loop ticks;
        :meth:`_assigned` takes the result."""
        p = self.positions()
        rows = np.flatnonzero(active)
        if rows.size == 0:
            raise MissionAbort("no vehicle left to fly", self.rules.end)
        goals = self._goals_clear_of_lost(spec, int(rows.size))
        args = (p[rows], goals, self.mission.control.cost)
        loop = asyncio.get_running_loop()
        executor = self.assign_executor
        if executor is None and rows.size >= OFF_LOOP_MIN_VEHICLES:
            executor = assignment_pool()
        future: asyncio.Future[assignment.Assignment] | None = None
        if executor is not None:
            try:
                future = loop.run_in_executor(executor, assignment.assign, *args)
            except (BrokenProcessPool, RuntimeError) as exc:  # a dead or shut-down worker
                self._worker_failed(exc)
        if future is None:
            future = loop.create_future()
            future.set_result(assignment.assign(*args))
        return _Solving(future, rows, goals, p, spec.shape, time.perf_counter(), self.status.ticks)

    def _assigned(self, solving: _Solving):
        """The members, each one's goal and the starts of a solved assignment (its
        events said): (N,) bool, (N, 3) m ENU (NaN: no goal), (N, 3) m ENU."""
        try:
            a = solving.future.result()
        except BrokenProcessPool as exc:  # the worker died while solving: solve it here
            self._worker_failed(exc)
            starts = solving.starts[solving.rows]
            a = assignment.assign(starts, solving.goals, cost=self.mission.control.cost)
        n = len(self.sysids)
        goals_of = np.full((n, 3), np.nan)
        members = np.zeros(n, dtype=bool)
        rows, goals = solving.rows, solving.goals
        have = a.assigned
        goals_of[rows[have]] = goals[a.goal_of_vehicle[have]]
        members[rows[have]] = True
        starts = solving.starts
        self.status.goals = goals_of
        self.status.starts = starts
        closest = a.closest_approach_m
        solve_s = time.perf_counter() - solving.asked_at
        waited = self.status.ticks - solving.ticks_at
        how = f"{a.method}, {solve_s:.2f} s" + (f", {waited} ticks meanwhile" if waited else "")
        self.emit(
            "assign",
            f"assigned {int(have.sum())} vehicles to '{solving.shape}' "
            f"(closest straight-line approach {closest:.2f} m; {how})",
            closest_approach_m=closest,
            goal_of_vehicle=a.goal_of_vehicle.tolist(),
            method=a.method,
            k=a.k,
            solve_s=round(solve_s, 3),
            ticks_waited=waited,
            note=a.note,
        )
        if closest < self.mission.safety.abort_separation:
            self.emit(
                "warning",
                f"the planned paths pass {closest:.2f} m apart, under the "
                f"abort separation {self.mission.safety.abort_separation:g} m; "
                "repulsion must open them",
            )
        return members, goals_of, starts

    def _worker_failed(self, exc: BaseException) -> None:
        """The assignment worker is gone: say so, forget it (the next one is spawned anew)
        and solve this assignment in the tick."""
        if self.assign_executor is None:
            _drop_pool()
        self.emit(
            "warning",
            f"the assignment worker failed ({type(exc).__name__}: {exc}); "
            "solving this assignment in the tick",
        )

    def _goals_clear_of_lost(self, spec: formations.FormationSpec, m: int) -> np.ndarray:
        """``m`` goals of the formation, none inside a lost vehicle's keep-out: the
        formation is laid out for a few more places and those too close are left empty
        (the shape keeps its spacing; a hole stays where the lost vehicle may be). Goals
        ``r_s`` clear of the keep-out if a layout allows, else just outside it (a filled
        shape round the lost vehicle has no place r_s clear)."""
        ko = self.keep_outs()
        goals = formations.goals(spec, m, safety_radius_m=self.law.r_s)
        if ko.k == 0:
            return goals
        for clearance in (self.law.r_s, 0.0):
            for extra in range(0, 4 * ko.k + 1):
                try:
                    more = formations.goals(spec, m + extra, safety_radius_m=self.law.r_s)
                except formations.FormationError:
                    continue
                clear = obstacles.outside(more, ko, clearance)
                if clear.sum() >= m:
                    return more[clear]
        self.emit(
            "warning",
            f"every layout of '{spec.shape}' has a goal inside a lost vehicle's keep-out; "
            "the keep-out push still acts in flight",
        )
        return goals

    async def _land(self, stage: LandStage) -> StageResult:
        res = StageResult(stage.name, stage.kind)
        start = self.now()
        how = "rtl" if stage.kind == "rtl" else "land"
        ok = await self._bring_down(how, timeout=stage.timeout)
        res.completed = ok
        res.duration_s = self.now() - start
        res.settle_s = round(res.duration_s, 2)
        if not ok:
            res.note = f"timed out: {len(self.sysids) - self._landed_count()} still armed"
        return res

    async def _bring_down(self, how: str, timeout: float = 180.0) -> bool:
        """Hold every airborne vehicle briefly, then land or RTL all; wait until disarmed.
        Lost vehicles are told too, blind (their answer is not waited for: it would hold up
        the descent's checks for the command's whole timeout)."""
        lost = {s for s, gone in zip(self.sysids, self.lost_mask().tolist(), strict=True) if gone}
        ids = [s for s in self.sysids if s not in self.landed_ids and s not in lost]
        self.hold_all()
        await self.sleep(HOLD_BEFORE_LAND_S)
        self.gcs.stop_setpoints(ids)
        fleet = self.gcs.fleet.land if how == "land" else self.gcs.fleet.rtl
        if lost:
            self._background(fleet(sorted(lost), check=False), blind=True)
        res = await fleet(ids, check=False)
        if res.failed:
            self.emit(
                "warning",
                f"{how} refused or unanswered by {compact_ids(res.failed)}: "
                + grouped_lines({s: error_reason(res.errors[s]) for s in res.failed}),
                failed=res.failed,
            )
        self.emit("descend", f"{how} sent to {len(res.succeeded)} vehicles")
        start = self.now()
        pacer = self.clock.pacer(DESCENT_POLL_S)
        while self.now() - start < timeout:
            await self._handle_requests_descending()
            self._record_tick(self.positions(), None, descending=True)
            self._watch_falls()
            if self._landed_count() == len(self.sysids) - int(self.lost_mask().sum()):
                self.emit("landed", f"all {self._landed_count()} vehicles landed and disarmed")
                return True
            self._progress()
            await pacer.wait()
        return False

    # ---- metrics, log, progress ----------------------------------------------------------
    def _record_tick(
        self, p, goals, *, rms=math.nan, max_err=math.nan, sp=None, v=None, descending=False
    ) -> None:
        """Metrics and one log row; two airborne vehicles closer than the abort separation
        end the mission (except while it is already coming down)."""
        # degraded vehicles are held where they were last believed: still obstacles
        sep = safety.airborne_separation(p, self.in_mission() | self.degraded_mask())
        if math.isfinite(sep):
            self.min_separation_m = min(self.min_separation_m, sep)
        abort = self.rules.separation(sep, descending=descending)
        if abort is not None:
            raise MissionAbort(abort.reason, abort.how)
        s = self.status
        s.ticks += 1
        s.elapsed_s = self.now()
        s.rms_error_m, s.max_error_m = rms, max_err
        s.min_separation_m = sep
        s.lost = int(self.lost_mask().sum())
        if self.log is not None:
            blocks = {"position": p}
            if v is not None:
                blocks["velocity"] = v
            if goals is not None:
                blocks["goal"] = goals
            if sp is not None:
                blocks["setpoint_position"], blocks["setpoint_velocity"] = sp
            self.log.tick(
                self.now(),
                s.stage_index,
                rms,
                max_err,
                sep if math.isfinite(sep) else math.nan,
                **blocks,
            )

    def _on_link_event(self, ev: LinkEvent) -> None:
        if ev.kind is EventKind.SIGNING_REJECTED:
            self._rejected[ev.sysid] = ev.detail
        elif ev.kind is EventKind.OUTSIDE_COMMAND:  # another ground station (fly --out)
            self._outside_command(ev.sysid, ev.detail)

    def _outside_command(self, sysid: int, detail: str) -> None:
        """Another ground station changed a vehicle's mode or disarmed it (``fly --out``):
        the vehicle leaves the mission (its setpoints stop, the others are re-assigned), so
        the two ground stations never fight over it; named in the summary's ``dropped``."""
        if sysid not in self._ids_set or sysid in self.landed_ids:
            self.emit("outside_command", f"vehicle {sysid}: {detail}", sysids=[sysid])
            return
        self.dropped[sysid] = f"commanded from outside: {detail}"
        self.landed_ids.add(sysid)
        self.gcs.stop_setpoints([sysid])
        self.emit(
            "outside_command",
            f"vehicle {sysid}: {detail}: taken out of the mission, the others fly on",
            sysids=[sysid],
        )

    def relay_statustext(self) -> None:
        """The vehicles' warnings and errors (STATUSTEXT, WARNING or worse) since the last
        call, grouped by text, and the system ids whose frames began to be dropped by the
        signing check: to the terminal and the event log (the TUI reads them itself)."""
        if self._rejected:
            rejected, self._rejected = self._rejected, {}
            self.emit(
                "signing_rejected",
                "frames dropped by the signing check: " + grouped_lines(rejected),
                sysids=sorted(rejected),
            )
        fresh = self.gcs.statustext_after(self._texts_seen)
        self._texts_seen = self.gcs.statustext_total
        by_text: dict[str, list[int]] = {}
        for _t, sysid, severity, text in fresh:
            if str(text).startswith(CRASH_TEXT):
                self._crash_said.add(int(sysid))
            if severity <= REASON_SEVERITY and sysid in self._ids_set:
                by_text.setdefault(str(text), []).append(int(sysid))
        for text, ids in by_text.items():
            noun = "vehicle" if len(set(ids)) == 1 else "vehicles"
            self.emit("statustext", f"{noun} {compact_ids(ids)}: {text}", sysids=ids)

    async def _next_tick(self, pacer: Pacer, started: float) -> None:
        """Record this tick's compute time (wall ms since ``started``), then wait for the
        next deadline (missed ones counted as overruns)."""
        self.tick_ms.append((time.perf_counter() - started) * 1e3)
        self.status.overruns += await pacer.wait()

    def tick_summary(self) -> dict[str, float | int]:
        """{"p50_ms", "p99_ms", "max_ms", "missed"}: the law's compute time per tick and the
        deadlines missed."""
        t = np.asarray(self.tick_ms) if self.tick_ms else np.zeros(1)
        return {
            "p50_ms": round(float(np.percentile(t, 50)), 2),
            "p99_ms": round(float(np.percentile(t, 99)), 2),
            "max_ms": round(float(t.max()), 2),
            "missed": int(self.status.overruns),
        }

    def _watch_battery(self) -> None:
        """Once a second: vehicles in the mission whose reported battery is under
        ``[safety] battery_land_pct`` leave it and land (or RTL) while the others fly on,
        re-assigned; each is told once and named in the summary's ``dropped``."""
        if self.rules.battery_land_pct <= 0:
            return
        pct = np.asarray(self.gcs.table.battery_remaining[self.rows], dtype=float)
        low = self.rules.battery(pct, self.in_mission())
        if low is None:
            return
        ids = [self.sysids[k] for k in low.rows]
        how = Command.LAND if low.how is safety.BatteryAction.LAND else Command.RTL
        why = dict(zip(ids, low.why, strict=True))
        self.dropped.update(why)
        self.landed_ids.update(ids)  # out of the law at once; the command follows
        self.emit(
            "battery",
            f"low battery, taken out of the mission: {grouped_lines(why)}; the others fly on",
            sysids=ids,
        )
        self.request(Request(how, tuple(ids)))

    def _watch_realtime(self) -> None:
        """Once a second: the simulator's real-time factor; a warning when it falls under
        98 % of the speed-up asked (mission time follows it, so the flight is the same, only
        longer), and again each time it falls after it has recovered."""
        if self.realtime is None:
            return
        factor = self.realtime.sample()
        if factor is None:
            return
        asked = self.clock.speedup
        if factor < 0.98 * asked and not self._slow_sim:
            self._slow_sim = True
            self.emit(
                "warning",
                f"the simulator runs at x{factor:.2f} of the x{asked:g} asked (real-time factor "
                "over 10 s): mission time follows it, so the flight takes longer, not differently",
                realtime_factor=round(factor, 3),
            )
        elif factor >= 0.99 * asked:
            self._slow_sim = False

    def _progress(self) -> None:
        wall = self.clock.wall()
        if wall - self._last_progress < 1.0:
            return
        self._last_progress = wall
        self._note_lost()
        self.relay_statustext()
        self._watch_realtime()
        self._watch_battery()
        s = self.status
        held = int(self.degraded_mask().sum())
        recent = self.tick_ms[-100:]
        p99 = float(np.percentile(recent, 99)) if recent else math.nan
        print(
            f"[{s.elapsed_s:7.1f} s] {s.stage:<10} RMS {_figure(s.rms_error_m)} m  max "
            f"{_figure(s.max_error_m)} m  min sep {_figure(s.min_separation_m)} m  vehicles "
            f"{s.vehicles - s.lost}/{s.vehicles}"
            + (f"  held {held}" if held else "")
            + ("  PAUSED" if s.paused else "")
            + (f"  tick p99 {p99:.1f} ms" if math.isfinite(p99) else ""),
            file=self.out,
            flush=True,
        )


def _figure(x: float) -> str:
    """A progress figure, or "-" where it does not apply (no goal yet, one vehicle up)."""
    return f"{x:6.2f}" if math.isfinite(x) else "     -"


def _overshoot(p: np.ndarray, starts: np.ndarray, goals: np.ndarray, members: np.ndarray) -> float:
    """m: how far any vehicle has gone past its goal along its start -> goal direction."""
    if not members.any():
        return 0.0
    d = goals[members] - starts[members]
    length = np.linalg.norm(d, axis=1)
    moving = length > 1e-6
    if not moving.any():
        return 0.0
    unit = d[moving] / length[moving, None]
    past = ((p[members][moving] - goals[members][moving]) * unit).sum(axis=1)
    return float(max(0.0, past.max()))
