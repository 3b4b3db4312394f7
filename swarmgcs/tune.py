"""``swarmgcs tune LOGDIR``: identify the vehicles actually flown, then fit the law to them.

From a flight log (swarmgcs/flightlog.py) this finds, per vehicle, the formation stages
where its setpoint steps or ramps, and fits the vehicle's closed-loop position response
(setpoint -> position) on each axis to the second-order model

    p'' = wn^2 (p_d(t - tau) - p) + 2 zeta wn (v_d(t - tau) - v),

a position PD with kp = wn^2 and kd = 2 zeta wn behind a pure delay tau, which is how
swarmgcs/stability.py models a vehicle. The input is what the ground station sent:
each tick's (p_d, v_d), with the position target moving at v_d until the next one, as
ArduPilot does with a position + velocity target (design.md section 3). The fit starts
every segment from the logged position and velocity and simulates it with
``scipy.signal.lsim``; ``scipy.optimize.least_squares`` minimises the position residual.

Then the recommendation: the identified loops of every vehicle go to
:func:`swarmgcs.stability.check_stability` (the worst loop decides), and the fleet's
median loop flies the law's point-mass model (:func:`swarmgcs.stability.simulate_pd`)
through each formation change of the log, from the logged start positions to the logged
goals; the overshoot it predicts must stay under ``margin`` x the stage's tolerance. The
mission's own gains are kept when they pass; otherwise the consensus and anchor gains
(k_f, k_g) are scaled down together, then T is halved, until a setting passes.

Pure functions do the mathematics; :func:`run` does the I/O (reads LOGDIR and the mission
file, prints one screen, writes LOGDIR/tune.json). Bad input is one line on stderr naming
the file, exit 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import optimize, signal

from swarmgcs import stability
from swarmgcs.control import LawParams
from swarmgcs.flightlog import Record, read_record, record_path

PROG = "swarmgcs tune"
AXES = ("x", "y", "z")
"""East, north, up (ENU)."""
MIN_MOVE_M = 0.5
"""m: a segment's setpoint must move at least this far on an axis to excite it."""
MIN_SAMPLES = 20
"""Rows a segment needs (2 s at T = 0.1 s)."""
SUBSTEPS = 5
"""Simulation steps per log row (the target ramps between ticks)."""
BOUNDS = ((0.05, 0.05), (30.0, 5.0))
"""(wn 1/s, zeta) lower and upper bounds of the fit."""
MAX_DELAY_S = 0.4
"""s: the largest delay searched."""
WINDOW_ROWS = 15
"""Rows of a fitting window (1.5 s at T = 0.1 s)."""
VELOCITY_WEIGHT_S = 0.5
"""s: weight of the velocity residual against the position residual in the fit."""
STARTS = ((1.5, 1.0), (3.0, 0.8), (0.7, 0.6))
"""Initial guesses; the best fit of them is kept."""
DELAY_GAIN = 0.05
"""The delay is kept only when it lowers the residual by more than this fraction."""
MARGIN = 0.5
"""Predicted overshoot must stay under this fraction of the stage's tolerance (the point-
mass model ignores the delay and the inner loops)."""
GAIN_SCALES = (1.0, 0.85, 0.7, 0.6, 0.5, 0.4, 0.3, 0.25, 0.2)
"""Factors tried on (k_f, k_g) together, largest first."""


class TuneError(ValueError):
    """Bad input: one line for the operator, naming the file."""


@dataclass(frozen=True)
class Segment:
    """One vehicle's samples during one formation stage, all axes."""

    vehicle: int
    """Row of the vehicle in the log (0-based)."""
    stage: str
    t: np.ndarray
    """(K,) s."""
    p: np.ndarray
    """(K, 3) m ENU: position."""
    v: np.ndarray
    """(K, 3) m/s ENU: velocity."""
    p_d: np.ndarray
    """(K, 3) m ENU: position setpoint sent."""
    v_d: np.ndarray
    """(K, 3) m/s ENU: velocity setpoint sent."""
    moved: tuple[bool, bool, bool]
    """Per axis: whether the setpoint moved by MIN_MOVE_M or more (the axis is excited)."""


@dataclass(frozen=True)
class AxisFit:
    """A vehicle's identified response on one axis."""

    wn: float
    """1/s: natural frequency."""
    zeta: float
    """Damping ratio."""
    tau: float
    """s: input delay (0 when it did not help)."""
    residual_m: float
    """m: RMS of logged minus modelled position."""
    samples: int

    @property
    def kp(self) -> float:
        return self.wn * self.wn

    @property
    def kd(self) -> float:
        return 2.0 * self.zeta * self.wn


@dataclass(frozen=True)
class StageChange:
    """A formation change of the log, for the predicted overshoot."""

    name: str
    tolerance_m: float
    p0: np.ndarray
    """(N, 3) m ENU at the stage's first row."""
    v0: np.ndarray
    goals: np.ndarray
    """(N, 3) m ENU."""
    members: np.ndarray
    """(N,) bool: vehicles with a goal and a known start."""
    duration_s: float


@dataclass
class Candidate:
    k_f: float
    k_g: float
    k_v: float
    T: float
    verdict: str
    damping: float
    overshoot_m: dict[str, float] = field(default_factory=dict)
    passes: bool = False
    message: str = ""


# ---- segments ---------------------------------------------------------------------------
def find_segments(rec: Record, min_move_m: float = MIN_MOVE_M) -> list[Segment]:
    """Per vehicle and formation stage, the rows with a setpoint; an axis counts when the
    setpoint moved by ``min_move_m`` or more on it (a step or a ramp)."""
    kinds = rec.header.get("stage_kinds") or []
    names = rec.header.get("stages") or []
    stage = rec.scalars["stage"]
    t = rec.scalars["t"]
    b = rec.blocks
    out = []
    for index, kind in enumerate(kinds):
        if kind != "formation":
            continue
        rows = np.flatnonzero(stage == index)
        if rows.size < MIN_SAMPLES:
            continue
        for i in range(len(rec.vehicle_ids)):
            cols = [
                b[name][rows, i]
                for name in ("position", "velocity", "setpoint_position", "setpoint_velocity")
            ]
            ok = np.all([np.isfinite(c).all(axis=1) for c in cols], axis=0)
            keep = rows[ok]
            if keep.size < MIN_SAMPLES:
                continue
            # the longest run of consecutive good rows
            breaks = np.flatnonzero(np.diff(keep) != 1)
            runs = np.split(keep, breaks + 1)
            keep = max(runs, key=len)
            if keep.size < MIN_SAMPLES:
                continue
            p_d = b["setpoint_position"][keep, i]
            moved = np.abs(p_d - p_d[0]).max(axis=0) >= min_move_m
            out.append(
                Segment(
                    vehicle=i,
                    stage=names[index] if index < len(names) else str(index),
                    t=t[keep],
                    p=b["position"][keep, i],
                    v=b["velocity"][keep, i],
                    p_d=p_d,
                    v_d=b["setpoint_velocity"][keep, i],
                    moved=tuple(bool(m) for m in moved),
                )
            )
    return out


# ---- the model --------------------------------------------------------------------------
def held_input(t: np.ndarray, p_d: np.ndarray, v_d: np.ndarray, ts: np.ndarray, tau: float):
    """(p_d, v_d) the vehicle flies at times ``ts``: each tick's target, arriving ``tau`` s
    late, its position moving at its velocity until the next one (before the first: the
    first). t, p_d, v_d: (K,); ts: any shape."""
    late = ts - tau
    k = np.clip(np.searchsorted(t, late, side="right") - 1, 0, t.size - 1)
    return p_d[k] + v_d[k] * np.maximum(late - t[k], 0.0), v_d[k]


@dataclass(frozen=True)
class Windows:
    """Short windows of one axis, each flown by the model from its own logged start state
    (multiple shooting: a wrong early guess cannot carry its error through the segment)."""

    t: np.ndarray
    """(J, W) s: the log's times in each window."""
    p: np.ndarray
    """(J, W) m: logged position."""
    v: np.ndarray
    """(J, W) m/s: logged velocity."""
    inputs: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    """Per window, the segment's (t, p_d, v_d) (K,) the held input is read from."""
    step: float
    """s: the log's (median) row interval."""
    _held: dict[float, np.ndarray] = field(default_factory=dict, compare=False, repr=False)

    def held(self, tau: float, h: float) -> np.ndarray:
        """(J, M, 2): the held input (p_d, v_d) at the midpoints of the steps of ``h`` s
        (SUBSTEPS a row), the targets ``tau`` s late; kept per delay (the fit asks for the
        same delay many times)."""
        got = self._held.get(tau)
        if got is None:
            n_steps = (self.t.shape[1] - 1) * SUBSTEPS
            mid = self.t[:, :1] + h * (np.arange(n_steps) + 0.5)  # (J, M)
            got = np.empty(mid.shape + (2,))
            for j, (t, p_d, v_d) in enumerate(self.inputs):
                got[j, :, 0], got[j, :, 1] = held_input(t, p_d, v_d, mid[j], tau)
            self._held[tau] = got
        return got


def windows(pieces: list[tuple[np.ndarray, ...]], length: int = WINDOW_ROWS) -> Windows | None:
    """Windows of ``length`` rows every ``length // 2`` rows over pieces (t, p, v, p_d, v_d),
    without those where the vehicle is at a limit (:func:`limited`)."""
    ts, ps, vs, ins = [], [], [], []
    steps = []
    for t, p, v, p_d, v_d in pieces:
        lim = limited(t, v, v_d)
        steps.append(np.median(np.diff(t)))
        for r in range(0, t.size - length + 1, max(1, length // 2)):
            if lim[r : r + length].any():
                continue
            ts.append(t[r : r + length])
            ps.append(p[r : r + length])
            vs.append(v[r : r + length])
            ins.append((t, p_d, v_d))
    if not ts:
        return None
    return Windows(np.array(ts), np.array(ps), np.array(vs), ins, float(np.median(steps)))


def limited(t: np.ndarray, v: np.ndarray, v_d: np.ndarray) -> np.ndarray:
    """(K,) bool: rows where the vehicle is at a speed or acceleration limit (a plateau at
    its largest speed, or acceleration, of the segment while the setpoint asks for more),
    where the linear model does not hold."""
    speed = np.abs(v)
    at_speed = (speed >= 0.95 * speed.max()) & (np.abs(v_d) > 1.1 * speed) & (speed > 0.2)
    acc = np.abs(np.gradient(v, t))
    at_acc = (acc >= 0.9 * acc.max()) & (acc > 2.0)
    out = at_speed | at_acc
    # a row next to a limited row is limited too (the limit's onset and release)
    return out | np.roll(out, 1) | np.roll(out, -1)


def simulate(wn: float, zeta: float, tau: float, w: Windows) -> tuple[np.ndarray, np.ndarray]:
    """Modelled (position, velocity), (J, W) each, of every window from its logged start.

    The model is discretised exactly (``scipy.signal.cont2discrete``, zero-order hold) on
    SUBSTEPS steps a row; the held input is sampled at each step's midpoint, so the
    target's ramp between ticks is followed to second order."""
    kp, kd = wn * wn, 2.0 * zeta * wn
    h = w.step / SUBSTEPS
    a = np.array([[0.0, 1.0], [-kp, -kd]])
    b = np.array([[0.0, 0.0], [kp, kd]])
    ad, bd, *_ = signal.cont2discrete((a, b, np.eye(2), np.zeros((2, 2))), h, method="zoh")
    u = w.held(tau, h)  # (J, M, 2): (p_d, v_d) at each step's midpoint
    x0 = np.stack([w.p[:, 0], w.v[:, 0]], axis=1)
    x = linear_recurrence(ad, x0, u @ bd.T)[:, ::SUBSTEPS]  # (J, W, 2): one a row
    return x[..., 0], x[..., 1]


def linear_recurrence(ad: np.ndarray, x0: np.ndarray, drive: np.ndarray) -> np.ndarray:
    """(J, M + 1, n): x_0 = x0 and x_{m+1} = ad x_m + drive_m for J sequences at once.

    By doubling (a Hillis-Steele scan): after the pass of stride s every row holds the sum
    over its last 2s terms, so log2(M) whole-array passes replace M steps. Written here
    because the library way, ``scipy.signal.dlsim``, steps a Python loop per sequence:
    15.8 ms against 0.18 ms for 12 windows of 70 steps, and the fit calls it tens of
    thousands of times (``swarmgcs tune`` of the paper's 20 vehicles: 101 s before, most of
    it this loop). Exact to rounding (2.9e-15 against the step-by-step loop)."""
    y = np.concatenate([x0[:, None, :], drive], axis=1)
    power = ad
    s = 1
    while s < y.shape[1]:
        y[:, s:] = y[:, s:] + y[:, :-s] @ power.T
        power = power @ power
        s *= 2
    return y


def fit_axis(w: Windows) -> tuple[AxisFit, AxisFit]:
    """Fit (wn, zeta) with no delay, and (wn, zeta, tau) with the best delay, to the
    windows: (without, with the delay; the same fit if no delay lowers the cost). Least
    squares (``optimize.least_squares``) on position (m) and velocity (m/s times
    VELOCITY_WEIGHT_S) residuals, for a delay found by a bounded scalar search
    (``optimize.minimize_scalar``) around it (the residual is not smooth in tau at the
    resolution of the input, so least squares alone would not move it). The residual
    reported is the position's RMS. The no-delay fit is the search's first step, so both
    come from one search (it was fitted twice until session 9: a sixteenth of the calls)."""

    def residuals(x: np.ndarray, tau: float) -> np.ndarray:
        p, v = simulate(x[0], x[1], tau, w)
        return np.concatenate(
            [(p - w.p)[:, 1:].ravel(), VELOCITY_WEIGHT_S * (v - w.v)[:, 1:].ravel()]
        )

    starts = list(STARTS)

    def inner(tau: float):
        best = None
        for x0 in starts:
            res = optimize.least_squares(residuals, x0, bounds=BOUNDS, x_scale="jac", args=(tau,))
            if best is None or res.cost < best.cost:
                best = res
        starts[:] = [best.x]  # warm start the next delay from this one
        return best

    def axis_fit(res, tau: float) -> AxisFit:
        wn, zeta = res.x
        p, _ = simulate(wn, zeta, tau, w)
        r = (p - w.p)[:, 1:]
        return AxisFit(float(wn), float(zeta), tau, float(np.sqrt(np.mean(r * r))), r.size)

    no_delay = inner(0.0)
    without = axis_fit(no_delay, 0.0)
    starts[:] = list(STARTS)
    found = optimize.minimize_scalar(
        lambda d: inner(d).cost,
        bounds=(0.0, MAX_DELAY_S),
        method="bounded",
        options={"xatol": 0.005},
    )
    with_delay = inner(float(found.x))
    if with_delay.cost < no_delay.cost:
        return without, axis_fit(with_delay, float(found.x))
    return without, without


def fit_vehicle_axis(segments: list[Segment], axis: int) -> AxisFit | None:
    """The vehicle's response on ``axis`` from its segments that excite it (None if none).
    The delay is kept only when it lowers the residual by more than DELAY_GAIN."""
    pieces = [
        (s.t, s.p[:, axis], s.v[:, axis], s.p_d[:, axis], s.v_d[:, axis])
        for s in segments
        if s.moved[axis]
    ]
    w = windows(pieces) if pieces else None
    if w is None:
        return None
    without, with_delay = fit_axis(w)
    if with_delay.tau > 1e-3 and with_delay.residual_m < (1.0 - DELAY_GAIN) * without.residual_m:
        return with_delay
    return without


def identify(rec: Record) -> dict[int, dict[str, AxisFit | None]]:
    """Vehicle id -> axis name -> its fit (None: that axis was never excited)."""
    segments = find_segments(rec)
    out: dict[int, dict[str, AxisFit | None]] = {}
    for i, sysid in enumerate(rec.vehicle_ids):
        mine = [s for s in segments if s.vehicle == i]
        if mine:
            out[sysid] = {name: fit_vehicle_axis(mine, a) for a, name in enumerate(AXES)}
    return out


def fleet_median(fits: dict[int, dict[str, AxisFit | None]]) -> dict[str, dict[str, float]]:
    """Axis (x, y, z, and h = x and y together) -> median wn, zeta, tau, residual_m."""
    out = {}
    for name, axes in (("x", "x"), ("y", "y"), ("z", "z"), ("h", "xy")):
        got = [f[a] for f in fits.values() for a in axes if f.get(a) is not None]
        if got:
            out[name] = {
                k: float(np.median([getattr(g, k) for g in got]))
                for k in ("wn", "zeta", "tau", "residual_m")
            }
    return out


# ---- the recommendation -----------------------------------------------------------------
def stage_changes(rec: Record, tolerances: dict[str, float]) -> list[StageChange]:
    """The log's formation stages as (start positions, goals) for the law's model."""
    kinds = rec.header.get("stage_kinds") or []
    names = rec.header.get("stages") or []
    out = []
    for index, kind in enumerate(kinds):
        rows = np.flatnonzero(rec.scalars["stage"] == index)
        if kind != "formation" or rows.size < MIN_SAMPLES:
            continue
        name = names[index] if index < len(names) else str(index)
        p0 = rec.blocks["position"][rows[0]]
        v0 = np.nan_to_num(rec.blocks["velocity"][rows[0]])
        goals = rec.blocks["goal"][rows[-1]]
        members = np.isfinite(p0).all(axis=1) & np.isfinite(goals).all(axis=1)
        if members.sum() == 0:
            continue
        far = float(np.linalg.norm(goals[members] - p0[members], axis=1).max())
        out.append(
            StageChange(
                name=name,
                tolerance_m=float(tolerances.get(name, 0.5)),
                p0=np.where(members[:, None], p0, 0.0),
                v0=v0,
                goals=np.where(members[:, None], goals, 0.0),
                members=members,
                duration_s=max(10.0, 3.0 * far / 1.0 + 10.0),
            )
        )
    return out


def overshoot_m(p: np.ndarray, starts: np.ndarray, goals: np.ndarray, members) -> float:
    """m: how far any vehicle went past its goal along its start -> goal direction, over
    a run's samples p (K, N, 3) (the runner's definition, at every sample)."""
    d = goals[members] - starts[members]
    length = np.linalg.norm(d, axis=1)
    moving = length > 1e-6
    if not moving.any():
        return 0.0
    unit = d[moving] / length[moving, None]
    past = ((p[:, members][:, moving] - goals[members][moving]) * unit).sum(axis=2)
    return float(max(0.0, past.max()))


def loops(fits: dict[int, dict[str, AxisFit | None]], nominal=stability.F450_PD):
    """Every identified loop as (kp, kd) for the stability check; an axis never excited
    takes the nominal loop (horizontal or vertical)."""
    out = []
    for f in fits.values():
        for a in AXES:
            g = f.get(a)
            if g is not None:
                out.append((g.kp, g.kd))
    return tuple(out) or tuple(nominal)


def median_pd(median: dict[str, dict[str, float]], nominal=stability.F450_PD):
    """(kp, kd) for x, y, z from the fleet median (nominal where an axis was not excited)."""
    out = []
    for a, nom in zip(AXES, (nominal[0], nominal[0], nominal[1]), strict=True):
        m = median.get(a)
        out.append(stability.pd_gains_from_response(m["wn"], m["zeta"]) if m else nom)
    return tuple(out)


def evaluate(
    params: LawParams, n: int, pd_loops, pd_xyz, changes: list[StageChange], margin: float = MARGIN
) -> Candidate:
    """The stability check on every loop and the predicted overshoot of each change."""
    res = stability.check_stability(params, n, pd_gains=pd_loops)
    c = Candidate(
        params.position_gain,
        params.k_g,
        params.velocity_gain,
        params.T,
        res.verdict,
        res.damping,
        message=res.message,
    )
    if res.verdict != "ok":
        return c
    for ch in changes:
        run = stability.simulate_pd(
            ch.p0, ch.goals, params, ch.duration_s, pd_gains=pd_xyz, members=ch.members, v0=ch.v0
        )
        c.overshoot_m[ch.name] = round(overshoot_m(run.p, ch.p0, ch.goals, ch.members), 3)
    c.passes = all(c.overshoot_m[ch.name] <= margin * ch.tolerance_m for ch in changes)
    return c


def recommend(
    params: LawParams, n: int, pd_loops, pd_xyz, changes: list[StageChange], margin: float = MARGIN
) -> tuple[Candidate, Candidate, list[Candidate]]:
    """(the mission's setting, the recommended one, every setting tried). The mission's
    setting is kept when it passes; otherwise (k_f, k_g) are scaled down together at the
    mission's T, then at T / 2; the first that passes is recommended (the mission's own
    when none does)."""
    pos = "k_p" if params.law == "paper" else "k_f"
    tried = []
    for T in (params.T, params.T / 2.0):
        for s in GAIN_SCALES:
            p = params.with_(**{pos: params.position_gain * s, "k_g": params.k_g * s, "T": T})
            c = evaluate(p, n, pd_loops, pd_xyz, changes, margin)
            tried.append(c)
            if c.passes:
                return tried[0], c, tried
    return tried[0], tried[0], tried


# ---- I/O --------------------------------------------------------------------------------
def load_log(directory: Path) -> Record:
    directory = Path(directory)
    if not directory.is_dir():
        raise TuneError(f"{directory}: no such log directory")
    where = record_path(directory)  # record.i32.gz, or an older log's record.f32
    for path in (directory / "record.json", where):
        if not path.is_file():
            raise TuneError(f"{path}: missing (not a flight log)")
    try:
        rec = read_record(directory)
    except (ValueError, KeyError, TypeError, OSError) as exc:
        raise TuneError(f"{where}: unreadable flight record ({exc})") from None
    kinds = rec.header.get("stage_kinds") or []
    if "formation" not in kinds:
        raise TuneError(f"{where}: the log has no formation stage to identify from")
    if rec.scalars["t"].size < MIN_SAMPLES:
        raise TuneError(f"{where}: too short ({rec.scalars['t'].size} rows, need {MIN_SAMPLES})")
    if not find_segments(rec):
        raise TuneError(f"{where}: no formation stage with {MIN_SAMPLES} or more rows of setpoints")
    if not any(any(s.moved) for s in find_segments(rec)):
        raise TuneError(f"{where}: no setpoint moved by {MIN_MOVE_M} m in a formation stage")
    return rec


def load_mission_for(directory: Path, rec: Record | None, path: str | None):
    """The mission the log flew: ``--mission`` or a file of ./missions with its name."""
    from swarmgcs import mission as mission_mod

    if path is not None:
        try:
            return mission_mod.load(path)
        except (mission_mod.MissionError, OSError) as exc:
            raise TuneError(f"{path}: {str(exc).splitlines()[0]}") from None
    name = rec.header.get("mission")
    for candidate in sorted(Path("missions").glob("*.toml")):
        try:
            m = mission_mod.load(candidate)
        except Exception:
            continue
        if m.name == name:
            return m
    raise TuneError(
        f"{directory / 'record.json'}: mission {name!r} not found in ./missions; "
        "name its file with --mission"
    )


def tune(
    rec: Record, params: LawParams, tolerances: dict[str, float], margin: float = MARGIN
) -> dict[str, Any]:
    """Identify, then recommend: everything tune.json holds."""
    fits = identify(rec)
    if not any(g is not None for f in fits.values() for g in f.values()):
        raise TuneError("no vehicle's setpoint moved enough to identify it")
    median = fleet_median(fits)
    pd_loops, pd_xyz = loops(fits), median_pd(median)
    changes = stage_changes(rec, tolerances)
    mission_c, rec_c, tried = recommend(
        params, len(rec.vehicle_ids), pd_loops, pd_xyz, changes, margin
    )
    return {
        "model": "p'' = wn^2 (p_d(t - tau) - p) + 2 zeta wn (v_d(t - tau) - v)",
        "vehicles": {
            str(s): {a: None if g is None else asdict(g) for a, g in f.items()}
            for s, f in fits.items()
        },
        "fleet_median": median,
        "median_pd_gains": [list(g) for g in pd_xyz],
        "margin": margin,
        "tolerance_m": {c.name: c.tolerance_m for c in changes},
        "mission": asdict(mission_c),
        "recommended": asdict(rec_c),
        "keep_mission_gains": rec_c is mission_c and mission_c.passes,
        "found": rec_c.passes,
        "tried": [asdict(c) for c in tried],
    }


def _f(x: float | None, fmt: str = "5.2f") -> str:
    return "    -" if x is None or not math.isfinite(x) else format(x, fmt)


def render(result: dict[str, Any], log_dir: Path) -> str:
    """One screen: a line per vehicle, the fleet median, the verdict and the setting."""
    lines = [
        f"tune {log_dir}: {result['model']}",
        f"{'vehicle':>7} "
        + "  ".join(f"{a + ' wn':>5} {'zeta':>5} {'tau':>5} {'res m':>5}" for a in AXES),
    ]
    for sysid, f in result["vehicles"].items():
        cells = []
        for a in AXES:
            g = f.get(a)
            cells.append(
                "    -     -     -     -"
                if g is None
                else f"{_f(g['wn'])} {_f(g['zeta'])} {_f(g['tau'])} {_f(g['residual_m'], '5.3f')}"
            )
        lines.append(f"{sysid:>7} " + "  ".join(cells))
    med = result["fleet_median"]
    cells = []
    for a in AXES:
        m = med.get(a)
        cells.append(
            "    -     -     -     -"
            if m is None
            else f"{_f(m['wn'])} {_f(m['zeta'])} {_f(m['tau'])} {_f(m['residual_m'], '5.3f')}"
        )
    lines.append(f"{'median':>7} " + "  ".join(cells))

    def setting(c: dict[str, Any]) -> str:
        over = ", ".join(f"{k} {v:.2f} m" for k, v in c["overshoot_m"].items()) or "not run"
        return (
            f"k_f {c['k_f']:.3g}, k_g {c['k_g']:.3g}, k_v {c['k_v']:.3g}, T {c['T']:g} s: "
            f"{c['verdict']} (damping {c['damping']:.2f}), predicted overshoot {over}"
        )

    tol = ", ".join(f"{k} {v:g} m" for k, v in result["tolerance_m"].items())
    lines.append(
        f"tolerance: {tol}; predicted overshoot must stay under {result['margin']:g} x tolerance"
    )
    lines.append(f"mission:     {setting(result['mission'])}")
    if result["keep_mission_gains"]:
        lines.append("recommended: keep the mission's gains")
    elif result["found"]:
        lines.append(f"recommended: {setting(result['recommended'])}")
    else:
        lines.append(
            "recommended: nothing tried keeps the overshoot under tolerance; "
            "lower the gains or T by hand"
        )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log_dir", type=Path, metavar="LOGDIR", help="a flight log directory")
    parser.add_argument(
        "--mission",
        default=None,
        help="the mission file flown (default: the one in ./missions whose name the log records)",
    )
    parser.add_argument(
        "--margin",
        type=float,
        default=MARGIN,
        help=f"predicted overshoot allowed, a fraction of the tolerance (default {MARGIN})",
    )


def run(args: argparse.Namespace) -> int:
    try:
        if not 0.0 < args.margin <= 1.0:
            raise TuneError(f"--margin must be in (0, 1], got {args.margin}")
        m = None if args.mission is None else load_mission_for(args.log_dir, None, args.mission)
        rec = load_log(args.log_dir)
        m = m or load_mission_for(args.log_dir, rec, None)
        tolerances = {s.name: s.tolerance for s in m.stages if s.kind == "formation"}
        try:
            result = tune(rec, m.law, tolerances, args.margin)
        except TuneError as exc:
            raise TuneError(f"{record_path(args.log_dir)}: {exc}") from None
        result["log"] = str(args.log_dir)
        result["mission_file"] = str(m.path)
        out = args.log_dir / "tune.json"
        out.write_text(json.dumps(result, indent=1))
    except TuneError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{PROG}: {exc.filename or args.log_dir}: {exc.strerror}", file=sys.stderr)
        return 2
    print(render(result, args.log_dir))
    print(f"{PROG}: wrote {out}")
    return 0
