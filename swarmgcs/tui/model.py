"""What the operator sees, as one immutable snapshot built from the runner and the link.

The TUI never reads the runner or the vehicle table while it draws: a timer calls
:meth:`LiveSource.snapshot` (5 Hz), which copies what the view needs out of
``runner.status`` and ``gcs.table`` into a :class:`Snapshot` (numpy copies, no views),
classifies every vehicle (:func:`classify`) and collects the new events. The widgets draw
only snapshots, so a snapshot built by hand (:func:`demo_snapshot`) draws exactly like a
live one; that is what the snapshot tests and the widget benchmark use.

Nothing here runs in the control loop except :meth:`EventFeed.push_runner`, the runner's
``on_event`` callback, which only appends to a deque.

Units: metres, metres per second, seconds; positions ENU about the mission origin;
"mission time" is the runner's clock (simulated time when the SITL runs faster).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav
from scipy.spatial import cKDTree

from swarmgcs.ids import compact_ids
from swarmgcs.mission import FormationStage, Safety

__all__ = [
    "EventFeed",
    "EventLine",
    "History",
    "LiveSource",
    "Series",
    "Snapshot",
    "SnapshotSource",
    "StaticSource",
    "Thresholds",
    "VState",
    "classify",
    "compact_ids",
    "demo_snapshot",
]


class VState(IntEnum):
    """A vehicle's condition as the operator sees it; a larger value is worse."""

    OK = 0
    LAGGING = 1
    """Telemetry is stale, or it is much further from its goal than the swarm is."""
    LOW_BATTERY = 2
    HELD = 3
    """Its reported position is not believed (a GPS glitch, no 3D fix): held in BRAKE,
    out of the formation law, an obstacle to the others, until its reports agree again."""
    TOO_CLOSE = 4
    """Its nearest airborne neighbour is nearer than ``Snapshot.close_m``."""
    LOST = 5

    @property
    def label(self) -> str:
        return _STATE_LABELS[self]


_STATE_LABELS = {
    VState.OK: "ok",
    VState.LAGGING: "lag",
    VState.LOW_BATTERY: "batt",
    VState.HELD: "held",
    VState.TOO_CLOSE: "close",
    VState.LOST: "LOST",
}


@dataclass(frozen=True)
class Thresholds:
    """When a vehicle counts as in trouble."""

    low_battery_pct: float = 25.0
    """% remaining under which a vehicle is LOW_BATTERY."""
    stale_s: float = 1.0
    """s (wall) without any message after which a not-yet-lost vehicle is LAGGING."""
    lag_factor: float = 3.0
    """LAGGING when its goal error exceeds this times max(stage tolerance, median error)."""
    close_factor: float = 2.0
    """TOO_CLOSE when nearer than this times the mission's abort separation."""
    airborne_m: float = 1.0
    """m above home from which a vehicle counts for separation (as the runner counts)."""


@dataclass(frozen=True, slots=True)
class EventLine:
    seq: int
    """Increases by one per line: a view appends the lines newer than the last it drew."""
    t: float
    """s of mission time."""
    level: int
    """0 info, 1 notice, 2 warning, 3 error."""
    source: str
    """"runner", "link", "vehicle" (STATUSTEXT) or "tui"."""
    text: str


@dataclass(frozen=True, eq=False)
class Series:
    """Formation error and separation against mission time (one sample per snapshot)."""

    t: np.ndarray
    rms_m: np.ndarray
    max_m: np.ndarray
    min_sep_m: np.ndarray
    """NaN where fewer than two vehicles were airborne."""


@dataclass(frozen=True, eq=False)
class Snapshot:
    """Everything one frame of the TUI shows; arrays are (N,) or (N, 3), one row per vehicle."""

    mode: str
    """"fly" (a mission runs) or "monitor" (vehicles watched, no mission)."""
    mission: str
    stage: str
    stage_index: int
    stage_count: int
    elapsed_s: float
    period_s: float
    """s: the law's sampling period T (NaN in monitor mode)."""
    ticks: int
    overruns: int
    paused: bool
    result: str | None
    """None while the mission runs; its summary's result once it has ended."""
    rms_m: float
    max_m: float
    min_sep_m: float
    tolerance_m: float
    """m: the current formation stage's RMS tolerance (NaN outside formation stages)."""
    abort_sep_m: float
    close_m: float
    sysid: np.ndarray
    position: np.ndarray
    """(N, 3) m ENU (NaN until heard)."""
    goal: np.ndarray
    """(N, 3) m ENU: assigned goal in this stage (NaN: none)."""
    start: np.ndarray
    """(N, 3) m ENU: where the vehicle was when it was assigned (its path's start)."""
    speed: np.ndarray
    alt: np.ndarray
    """m above home."""
    armed: np.ndarray
    on_ground: np.ndarray
    mode_label: tuple[str, ...]
    gps_fix: np.ndarray
    satellites: np.ndarray
    battery_pct: np.ndarray
    to_goal_m: np.ndarray
    packet_loss: np.ndarray
    """fraction 0..1."""
    signing_rejected: np.ndarray
    """Frames with the vehicle's system id dropped by the signing check (0 unsigned links)."""
    heard_s: np.ndarray
    """s since the vehicle's last message (NaN: never heard)."""
    lost: np.ndarray
    state: np.ndarray
    """VState values."""
    nearest_m: np.ndarray
    """m to the nearest airborne neighbour (inf when none or on the ground)."""
    history: Series
    events: tuple[EventLine, ...]

    @property
    def n(self) -> int:
        return int(self.sysid.size)

    @property
    def ready(self) -> int:
        """Vehicles heard, not lost, with a 3D fix."""
        return int((~self.lost & (self.gps_fix >= 3) & np.isfinite(self.heard_s)).sum())

    @property
    def lost_count(self) -> int:
        return int(self.lost.sum())

    def count(self, state: VState) -> int:
        return int((self.state == state).sum())

    def armed_or_flying_ids(self) -> list[int]:
        """Vehicles armed or off the ground (and not lost): what a quit must take care of."""
        up = (self.armed | ~self.on_ground) & ~self.lost
        return self.sysid[up].tolist()


class SnapshotSource(Protocol):
    mode: str

    def snapshot(self) -> Snapshot: ...


# --------------------------------------------------------------------------- classify
def classify(
    position: np.ndarray,
    goal: np.ndarray,
    lost: np.ndarray,
    battery_pct: np.ndarray,
    heard_s: np.ndarray,
    *,
    tolerance_m: float,
    close_m: float,
    thresholds: Thresholds,
    held: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Each vehicle's VState (the worst that applies) and its nearest airborne neighbour (m).
    ``held``: (N,) bool, positions the ground station does not believe (the table's
    ``degraded``).

    Vectorised: one KD-tree query over the airborne vehicles (1000 vehicles: about 1 ms).
    """
    th = thresholds
    n = len(position)
    lost = np.asarray(lost, dtype=bool)
    state = np.zeros(n, dtype=np.int8)
    nearest = np.full(n, np.inf)
    finite = np.isfinite(position).all(axis=1)
    airborne = finite & ~lost
    airborne[finite] &= position[finite, 2] > th.airborne_m
    idx = np.flatnonzero(airborne)
    if idx.size >= 2:
        d, _ = cKDTree(position[idx]).query(position[idx], k=2)
        nearest[idx] = d[:, 1]
    err = np.linalg.norm(position - goal, axis=1)
    has_goal = np.isfinite(err)
    lag = np.zeros(n, dtype=bool)
    if has_goal.any():
        typical = float(np.median(err[has_goal]))
        if math.isfinite(tolerance_m):
            typical = max(typical, tolerance_m)
        lag[has_goal] = err[has_goal] > th.lag_factor * max(typical, 1e-3)
    with np.errstate(invalid="ignore"):
        stale = heard_s > th.stale_s
        low = battery_pct < th.low_battery_pct
    state[lag | stale] = VState.LAGGING
    state[low] = VState.LOW_BATTERY
    if held is not None:
        state[np.asarray(held, dtype=bool)] = VState.HELD
    state[nearest < close_m] = VState.TOO_CLOSE
    state[lost] = VState.LOST
    return state, nearest


# --------------------------------------------------------------------------- history
class History:
    """The last samples of (t, RMS, max, min separation); appended once per snapshot."""

    def __init__(self, capacity: int = 4096) -> None:
        self.capacity = int(capacity)
        self._a = np.full((2 * self.capacity, 4), np.nan)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, t: float, rms: float, max_err: float, min_sep: float) -> None:
        if self._n and not t > self._a[self._n - 1, 0]:
            self._a[self._n - 1, 1:] = (rms, max_err, min_sep)  # same instant: keep the newest
            return
        if self._n == len(self._a):
            self._a[: self.capacity] = self._a[self.capacity :]
            self._n = self.capacity
        self._a[self._n] = (t, rms, max_err, min_sep)
        self._n += 1

    def window(self, span_s: float) -> Series:
        """Copies of the samples of the last ``span_s`` seconds of mission time."""
        a = self._a[: self._n]
        if self._n:
            a = a[a[:, 0] >= a[-1, 0] - span_s]
        a = a.copy()
        return Series(a[:, 0], a[:, 1], a[:, 2], a[:, 3])


# --------------------------------------------------------------------------- events
_RUNNER_LEVEL = {
    "warning": 2,
    "abort": 2,
    "stage": 1,
    "stage_end": 1,
    "pause": 1,
    "resume": 1,
    "vehicles_out": 1,
    "disarm": 1,
    "descend": 1,
    "landed": 1,
    "reassign": 2,
    "refused": 2,
    # what an operator must see: the safety rules acting, vehicles left out
    "fence": 2,
    "battery": 2,
    "degraded": 2,
    "arm_failed": 2,
    "arm_refused": 2,
    "vehicles_failed": 2,
    "vehicles_dropped": 2,
    "signing_rejected": 2,
    "outside_command": 2,
    "regained": 1,
    "failsafe": 1,
}
_LINK_TEXT = {
    "found": (0, "found vehicles {ids}"),
    "lost": (2, "lost vehicles {ids} (silent)"),
    "regained": (1, "regained vehicles {ids}"),
    "streams": (0, "telemetry streams set up for vehicles {ids}"),
    "streams_failed": (2, "no telemetry streams from vehicles {ids}"),
    "origin": (1, "mission origin from vehicle {ids}"),
    "rerouted": (1, "vehicles {ids} heard on another link"),
    "signing_rejected": (3, "frames as {ids} dropped by the signing check (no or wrong key)"),
    "outside_command": (2, "vehicles {ids} commanded from outside"),
}


def _severity_level(severity: int) -> int:
    """MAV_SEVERITY (0 emergency .. 7 debug) -> event level."""
    if severity <= mav.MAV_SEVERITY_ERROR:
        return 3
    if severity == mav.MAV_SEVERITY_WARNING:
        return 2
    return 1 if severity == mav.MAV_SEVERITY_NOTICE else 0


def _new_items(d: deque, last: object) -> list:
    """The items appended to ``d`` after ``last`` (by identity); all of them if it is gone."""
    out = []
    for item in reversed(d):
        if item is last:
            break
        out.append(item)
    out.reverse()
    return out


class EventFeed:
    """Runner events, link events and STATUSTEXT, as numbered lines for the event pane."""

    def __init__(self, maxlen: int = 500) -> None:
        self.lines: deque[EventLine] = deque(maxlen=maxlen)
        self._raw: deque[tuple[str, dict[str, Any]]] = deque(maxlen=10_000)
        self._seq = 0
        self._last_status: object = None
        self._last_link: object = None

    def push_runner(self, kind: str, fields: dict[str, Any]) -> None:
        """The runner's ``on_event``: called inside its tick, so it only appends."""
        self._raw.append((kind, fields))

    def add(self, t: float, level: int, source: str, text: str) -> None:
        self._seq += 1
        self.lines.append(EventLine(self._seq, float(t), int(level), source, text))

    def drain(self, gcs: Any | None, now_t: float, to_mission: Callable[[float], float]) -> None:
        """Turn what arrived since the last call into lines, in time order. Identical
        STATUSTEXT from several vehicles (and link events of one kind) become one line
        naming them all."""
        batch: list[tuple[float, int, str, str]] = []
        while self._raw:
            kind, fields = self._raw.popleft()
            text = str(fields.get("text") or kind)
            batch.append((float(fields.get("mission_t", now_t)), _RUNNER_LEVEL.get(kind, 0),
                          "runner", text))
        if gcs is not None:
            batch += self._link_lines(gcs, to_mission)
        batch.sort(key=lambda line: line[0])
        for line in batch:
            self.add(*line)

    def _link_lines(self, gcs: Any, to_mission: Callable[[float], float]) -> list:
        out: list[tuple[float, int, str, str]] = []
        events = _new_items(gcs.events, self._last_link)
        if events:
            self._last_link = events[-1]
            by_kind: dict[str, list[Any]] = {}
            for ev in events:
                by_kind.setdefault(ev.kind.value, []).append(ev)
            for kind, evs in by_kind.items():
                level, fmt = _LINK_TEXT.get(kind, (0, kind + " {ids}"))
                text = fmt.format(ids=compact_ids(e.sysid for e in evs))
                if kind in ("origin", "outside_command") and evs[-1].detail:
                    text += f": {evs[-1].detail}"
                out.append((to_mission(evs[0].time), level, "link", text))
        texts = _new_items(gcs.statustext, self._last_status)
        if texts:
            self._last_status = texts[-1]
            groups: dict[tuple[int, str], list[tuple[float, int]]] = {}
            for t, sysid, severity, text in texts:
                groups.setdefault((int(severity), str(text)), []).append((t, int(sysid)))
            for (severity, text), who in groups.items():
                ids = compact_ids(s for _, s in who)
                out.append((to_mission(who[0][0]), _severity_level(severity), "vehicle",
                            f"[{ids}] {text}"))
        return out


# --------------------------------------------------------------------------- sources
class LiveSource:
    """Snapshots of a running mission (``runner`` given) or of a ground station alone."""

    def __init__(
        self,
        gcs: Any,
        runner: Any | None = None,
        *,
        mission: Any | None = None,
        thresholds: Thresholds | None = None,
        window_s: float = 120.0,
    ) -> None:
        self.gcs = gcs
        self.runner = runner
        self.mission = runner.mission if runner is not None else mission
        self.mode = "fly" if runner is not None else "monitor"
        if thresholds is None:
            lost_timeout = float(getattr(getattr(gcs, "config", None), "lost_timeout", 5.0))
            thresholds = Thresholds(stale_s=min(1.0, 0.5 * lost_timeout))
        self.thresholds = thresholds
        self.window_s = window_s
        self.feed = EventFeed()
        self.history = History()
        self.result: str | None = None
        self._t0 = gcs.now()
        self._labels: dict[object, str] = {}
        if runner is not None:
            previous = runner.on_event

            def on_event(kind: str, fields: dict[str, Any]) -> None:
                self.feed.push_runner(kind, fields)
                if previous is not None:
                    previous(kind, fields)

            runner.on_event = on_event

    # ---- time
    def now(self) -> float:
        """s of mission time (monitor: since the TUI opened)."""
        if self.runner is not None:
            return float(self.runner.now())
        return float(self.gcs.now() - self._t0)

    def _to_mission(self, gcs_time: float) -> float:
        """A ground-station time -> this view's mission time (one clock: only the origin
        differs)."""
        return self.now() - (self.gcs.now() - gcs_time)

    def ticks(self) -> int:
        """The runner's tick count (the app paces its frames on it)."""
        return int(self.runner.status.ticks) if self.runner is not None else 0

    @property
    def tick_period_wall(self) -> float | None:
        """s (wall) between the runner's ticks; None without a runner."""
        if self.runner is None:
            return None
        return float(self.runner.mission.law.T) / float(getattr(self.runner, "speedup", 1.0))

    def note(self, text: str, level: int = 1) -> None:
        """A line from the TUI itself (a command sent, the mission's end)."""
        self.feed.add(self.now(), level, "tui", text)

    def finish(self, summary: dict[str, Any] | None, error: str | None = None) -> None:
        self.result = error or (summary or {}).get("result", "?")
        self.note(f"mission ended: {self.result}", 1 if self.result == "ok" else 2)

    # ---- the snapshot
    def _mode_labels(self, modes: np.ndarray) -> tuple[str, ...]:
        labels = self._labels
        out = []
        for m in modes:
            lab = labels.get(m)
            if lab is None:
                lab = labels[m] = "?" if m is None else str(getattr(m, "label", m))
            out.append(lab)
        return tuple(out)

    def snapshot(self) -> Snapshot:
        gcs, runner, m = self.gcs, self.runner, self.mission
        table = gcs.table
        if runner is not None:
            rows = np.asarray(runner.rows, dtype=np.intp)
            st = runner.status
        else:
            rows = np.arange(len(table), dtype=np.intp)
            st = None
        n = rows.size
        sysid = np.asarray(table.sysids)[rows].astype(np.int64)
        try:
            position = np.array(table.positions_enu()[rows], dtype=float)
        except RuntimeError:
            position = np.full((n, 3), np.nan)
        velocity = np.array(table.velocities_enu[rows], dtype=float)
        goal = np.full((n, 3), np.nan)
        start = np.full((n, 3), np.nan)
        if st is not None and st.goals is not None and len(st.goals) == n:
            goal = np.array(st.goals, dtype=float)
            if st.starts is not None and len(st.starts) == n:
                start = np.array(st.starts, dtype=float)
        now_gcs = gcs.now()
        lost = np.array(table.lost[rows], dtype=bool)
        battery = np.array(table.battery_remaining[rows], dtype=float)
        heard = now_gcs - np.array(table.last_heard[rows], dtype=float)
        alt = np.array(table.alt_rel[rows], dtype=float)
        landed_state = np.asarray(table.landed_state[rows])
        with np.errstate(invalid="ignore"):
            on_ground = (landed_state == mav.MAV_LANDED_STATE_ON_GROUND) | (
                (landed_state == mav.MAV_LANDED_STATE_UNDEFINED) & (alt < 0.5)
            )
        stage_count = len(m.stages) if m is not None else 0
        stage_index = st.stage_index if st is not None else -1
        tolerance = math.nan
        in_formation = False
        if m is not None and 0 <= stage_index < stage_count:
            stage = m.stages[stage_index]
            if isinstance(stage, FormationStage):
                tolerance = float(stage.tolerance)
                in_formation = True
        if not in_formation:  # goals and paths belong to a formation stage only
            goal[:] = np.nan
            start[:] = np.nan
        abort_sep = float(m.safety.abort_separation if m is not None else Safety().abort_separation)
        close_m = self.thresholds.close_factor * abort_sep
        state, nearest = classify(
            position, goal, lost, battery, heard,
            tolerance_m=tolerance, close_m=close_m, thresholds=self.thresholds,
            held=np.asarray(table.degraded[rows], dtype=bool),
        )
        t = self.now()
        if st is not None:
            rms, mx = float(st.rms_error_m), float(st.max_error_m)
            sep = float(st.min_separation_m)
        else:
            rms = mx = math.nan
            sep = float(nearest.min()) if n else math.inf
        sep = sep if math.isfinite(sep) else math.nan
        self.history.append(t, rms, mx, sep)
        self.feed.drain(gcs, t, self._to_mission)
        return Snapshot(
            mode=self.mode,
            mission=m.name if m is not None else "monitor",
            stage=st.stage if st is not None else "monitor",
            stage_index=stage_index,
            stage_count=stage_count,
            elapsed_s=float(st.elapsed_s) if st is not None else t,
            period_s=float(m.law.T) if m is not None and runner is not None else math.nan,
            ticks=int(st.ticks) if st is not None else 0,
            overruns=int(st.overruns) if st is not None else 0,
            paused=bool(st.paused) if st is not None else False,
            result=self.result,
            rms_m=rms,
            max_m=mx,
            min_sep_m=sep,
            tolerance_m=tolerance,
            abort_sep_m=abort_sep,
            close_m=close_m,
            sysid=sysid,
            position=position,
            goal=goal,
            start=start,
            speed=np.linalg.norm(velocity, axis=1),
            alt=alt,
            armed=np.array(table.armed[rows], dtype=bool),
            on_ground=on_ground,
            mode_label=self._mode_labels(table.mode[rows]),
            gps_fix=np.array(table.gps_fix[rows], dtype=np.int64),
            satellites=np.array(table.satellites[rows], dtype=np.int64),
            battery_pct=battery,
            to_goal_m=np.linalg.norm(position - goal, axis=1),
            packet_loss=np.array(table.packet_loss[rows], dtype=float),
            signing_rejected=np.array(table.signing_rejected[rows], dtype=np.int64),
            heard_s=heard,
            lost=lost,
            state=state,
            nearest_m=nearest,
            history=self.history.window(self.window_s),
            events=tuple(self.feed.lines),
        )


@dataclass
class StaticSource:
    """Always the same snapshot (snapshot tests, widget benchmarks)."""

    fixed: Snapshot
    mode: str = field(init=False)

    def __post_init__(self) -> None:
        self.mode = self.fixed.mode

    def snapshot(self) -> Snapshot:
        return self.fixed


# --------------------------------------------------------------------------- demo data
def demo_snapshot(
    n: int = 20,
    *,
    seed: int = 0,
    spacing_m: float = 5.0,
    troubled: bool = True,
    events: Sequence[tuple[float, int, str, str]] | None = None,
) -> Snapshot:
    """A fixed, made-up moment of a mission: ``n`` vehicles converging on a square grid at
    30 m, 12 s into stage 2 of 4. With ``troubled``: vehicle 3 lost, 5 low on battery,
    7 lagging far behind, 9 and 10 too close. Deterministic for a given ``seed``."""
    rng = np.random.default_rng(seed)
    cols = math.ceil(math.sqrt(n))
    k = np.arange(n)
    goal = np.column_stack(
        [(k % cols - (cols - 1) / 2) * spacing_m, (k // cols - (cols - 1) / 2) * spacing_m,
         np.full(n, 30.0)]
    )
    start = goal * np.array([1.6, 1.6, 0.0]) + np.column_stack(
        [rng.uniform(-4, 4, n), rng.uniform(-4, 4, n), np.full(n, 10.0)]
    )
    frac = 0.85
    position = start + frac * (goal - start) + rng.normal(0, 0.15, (n, 3))
    velocity = (goal - position) * 0.4
    sysid = np.arange(1, n + 1, dtype=np.int64)
    lost = np.zeros(n, dtype=bool)
    battery = np.round(rng.uniform(60, 95, n))
    heard = np.round(rng.uniform(0.01, 0.09, n), 3)
    loss = np.round(rng.uniform(0.0, 0.02, n), 3)
    modes = ["GUIDED"] * n
    if troubled and n >= 10:
        lost[2] = True
        heard[2] = 7.4
        modes[2] = "GUIDED"
        battery[4] = 18.0
        position[6] = start[6] + 0.2 * (goal[6] - start[6])
        position[9] = position[8] + np.array([0.9, 0.6, 0.0])
    speed = np.linalg.norm(velocity, axis=1)
    abort = 1.0
    th = Thresholds()
    state, nearest = classify(position, goal, lost, battery, heard, tolerance_m=0.5,
                              close_m=th.close_factor * abort, thresholds=th)
    t = np.arange(0.0, 16.01, 0.25)
    rms = np.where(t < 4.0, np.nan, 12.0 * np.exp(-(t - 4.0) / 4.0) + 0.2)
    mx = np.where(t < 4.0, np.nan, rms * 1.4 + 0.5)
    sep = np.where(t < 1.0, np.nan, 3.2 + 1.5 * (1 - np.exp(-t / 5.0)))
    if troubled:
        sep[-8:] = np.linspace(3.0, float(np.min(nearest)), 8)
    if events is None:
        events = [
            (0.0, 1, "runner", "stage 1/4: takeoff"),
            (0.1, 0, "runner", f"{n} vehicles armed"),
            (0.1, 0, "vehicle", f"[{compact_ids(sysid)}] Arming motors"),
            (4.2, 1, "runner", "stage 2/4: square"),
            (4.3, 0, "runner", f"assigned {n} vehicles to 'square' (closest 3.21 m)"),
            (9.8, 2, "link", "lost vehicles 3 (silent)"),
            (11.5, 2, "vehicle", "[5] Battery low"),
        ]
    lines = tuple(EventLine(i + 1, *e) for i, e in enumerate(events))
    return Snapshot(
        mode="fly",
        mission="demo-square",
        stage="square",
        stage_index=1,
        stage_count=4,
        elapsed_s=16.0,
        period_s=0.1,
        ticks=160,
        overruns=0,
        paused=False,
        result=None,
        rms_m=float(rms[-1]),
        max_m=float(mx[-1]),
        min_sep_m=float(sep[-1]),
        tolerance_m=0.5,
        abort_sep_m=abort,
        close_m=th.close_factor * abort,
        sysid=sysid,
        position=position,
        goal=goal,
        start=start,
        speed=speed,
        alt=position[:, 2].copy(),
        armed=np.ones(n, dtype=bool),
        on_ground=np.zeros(n, dtype=bool),
        mode_label=tuple(modes),
        gps_fix=np.full(n, 3, dtype=np.int64),
        satellites=rng.integers(9, 15, n),
        battery_pct=battery,
        to_goal_m=np.linalg.norm(position - goal, axis=1),
        packet_loss=loss,
        signing_rejected=np.zeros(n, dtype=np.int64),
        heard_s=heard,
        lost=lost,
        state=state,
        nearest_m=nearest,
        history=Series(t, rms, mx, sep),
        events=lines,
    )
