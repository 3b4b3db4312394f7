"""The mission's safety rules in one place (issue 13): pure checks the runner makes once
per tick, each returning what to do; the runner acts on the answer (raises
``MissionAbort``, lands or sends home vehicles, emits the operator's events).

- :class:`OnLost`, :class:`OnRegained`, :class:`OnTimeout`, :class:`End`,
  :class:`BatteryAction`, :class:`GcsFailsafe`: the ``[safety]`` policies as string
  enums (``StrEnum``: ``policy == "land"`` holds, and they print and serialise as their
  value). :func:`choices` gives the mission loader their spellings, so they are written
  once, here.
- :class:`Rules`: one object built from the mission's ``[safety]`` table with a method
  per rule (separation, lost vehicles, a vehicle heard again, battery, a stage's timeout,
  vehicles left out) returning a small frozen decision or ``None`` (nothing to do).
- :class:`Fence` and :func:`fence_setpoints`: the geofence on every setpoint, vectorised.
  A position setpoint outside the fence's cylinder (horizontal radius ``geofence_radius``
  about the origin, up to ``geofence_max_altitude``) *less its margin* is replaced by the
  nearest point of that smaller cylinder, and its velocity feed-forward loses the outward
  component; so the vehicle's own tracking error stays inside the fence. The margin is
  :data:`FENCE_MARGIN_M` (1 m), and mission validation asks the same of the goals.

The autopilots' own failsafe parameters live with their families
(``swarmgcs/link/autopilots``). Nothing here does I/O.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmgcs import control

__all__ = [
    "AIRBORNE_Z_M",
    "FENCE_MARGIN_M",
    "Abort",
    "BatteryAction",
    "Clamped",
    "End",
    "Fence",
    "GcsFailsafe",
    "LandSome",
    "OnLost",
    "OnRegained",
    "OnTimeout",
    "Regained",
    "Rules",
    "airborne_separation",
    "choices",
    "fence_setpoints",
]

AIRBORNE_Z_M = 1.0
"""m above the origin: a vehicle higher is in the air (separation, keep-outs, regained)."""
FENCE_MARGIN_M = 1.0
"""m: setpoints are held this far inside the geofence (radius and ceiling), so a vehicle
tracking its setpoint with a little error or overshoot stays inside the fence itself."""


# ---- policies ---------------------------------------------------------------------------
class OnLost(enum.StrEnum):
    """``[safety] on_lost``: a vehicle lost in flight (or one that never does what it is
    asked, before take-off)."""

    CONTINUE = "continue"
    """Re-assign the others and fly on (the lost vehicle's own failsafe acts)."""
    LAND = "land"
    """End the mission: land all."""
    RTL = "rtl"
    """End the mission: RTL all."""


class OnRegained(enum.StrEnum):
    """``[safety] on_regained``: a lost vehicle heard again while still in the air."""

    LAND = "land"
    REJOIN = "rejoin"


class OnTimeout(enum.StrEnum):
    """``[safety] on_timeout``: a stage that does not complete in its timeout."""

    LAND = "land"
    RTL = "rtl"
    CONTINUE = "continue"


class End(enum.StrEnum):
    """``[safety] end``, and how any aborted mission brings its vehicles down."""

    LAND = "land"
    RTL = "rtl"


class BatteryAction(enum.StrEnum):
    """``[safety] battery_action``: what a vehicle under ``battery_land_pct`` does."""

    LAND = "land"
    RTL = "rtl"


class GcsFailsafe(enum.StrEnum):
    """``[safety] gcs_failsafe``: what a vehicle does if the ground station falls silent
    (the parameters per family: ``AutopilotFamily.gcs_failsafe_actions``)."""

    LAND = "land"
    RTL = "rtl"
    KEEP = "keep"
    """Leave the vehicle's own setting."""


def choices(policy: type[enum.StrEnum]) -> tuple[str, ...]:
    """The spellings of a policy enum, for the mission loader's ``choices``."""
    return tuple(member.value for member in policy)


# ---- decisions --------------------------------------------------------------------------
@dataclass(frozen=True)
class Abort:
    """End the mission: bring every vehicle down by ``how``."""

    reason: str
    how: End


@dataclass(frozen=True)
class LandSome:
    """Take these vehicles out of the mission and land (or RTL) them; the others fly on."""

    rows: tuple[int, ...]
    """The runner's vehicle rows."""
    how: BatteryAction
    why: tuple[str, ...]
    """One reason per row, for the operator and the summary's ``dropped``."""


class Regained(enum.Enum):
    """What to do with a lost vehicle heard again."""

    MARK_LANDED = "marked landed"
    """On the ground (or disarmed): it is out of the mission, nothing to send."""
    REJOIN = "rejoin"
    """Back in the guided mode and re-assigned."""
    LAND = "land"
    """Landed where it is, out of the formation."""


@dataclass(frozen=True)
class Clamped:
    """Setpoints after the fence."""

    position: np.ndarray
    """(N, 3) m ENU: inside the fence less its margin (NaN rows as given)."""
    velocity: np.ndarray
    """(N, 3) m/s ENU: without the outward component where the position was clamped."""
    clamped: np.ndarray
    """(N,) bool: the row's position was outside and has been moved."""


# ---- the fence --------------------------------------------------------------------------
@dataclass(frozen=True)
class Fence:
    """The geofence: a vertical cylinder about the origin, from the ground up."""

    radius_m: float
    """m: horizontal distance from the origin (``[safety] geofence_radius``)."""
    max_altitude_m: float
    """m above the origin (``[safety] geofence_max_altitude``)."""
    margin_m: float = FENCE_MARGIN_M

    @property
    def inner_radius_m(self) -> float:
        """m: the radius setpoints are held within (the fence less its margin, >= 0)."""
        return max(self.radius_m - self.margin_m, 0.0)

    @property
    def inner_altitude_m(self) -> float:
        """m: the altitude setpoints are held under (the ceiling less its margin, >= 0)."""
        return max(self.max_altitude_m - self.margin_m, 0.0)

    def describe(self) -> str:
        return (
            f"{self.radius_m:g} m from the origin, {self.max_altitude_m:g} m up, "
            f"less a {self.margin_m:g} m margin"
        )


def fence_setpoints(position: np.ndarray, velocity: np.ndarray, fence: Fence) -> Clamped:
    """Every setpoint inside ``fence`` less its margin: a position (N, 3) m ENU further
    than ``inner_radius_m`` from the origin horizontally is moved radially onto that
    radius, one higher than ``inner_altitude_m`` down to it (the nearest point of the
    smaller cylinder), and where a row is moved its velocity feed-forward (N, 3) m/s loses
    its outward part (radial outward, upward), keeping the tangential and inward parts.
    Rows inside are returned exactly as given; rows with a NaN position or velocity are
    returned as given and never counted as clamped (the caller does not send them)."""
    p = np.array(position, dtype=float).reshape(-1, 3)
    v = np.array(velocity, dtype=float).reshape(-1, 3)
    finite = np.isfinite(p).all(axis=1) & np.isfinite(v).all(axis=1)
    r = np.hypot(p[:, 0], p[:, 1])
    r_in, z_in = fence.inner_radius_m, fence.inner_altitude_m
    with np.errstate(invalid="ignore"):
        wide = finite & (r > r_in)
        high = finite & (p[:, 2] > z_in)
    if wide.any():
        rw = r[wide]
        unit = p[wide, :2] / rw[:, None]  # rw > r_in >= 0: never a division by zero
        p[wide, :2] = unit * r_in
        out = (v[wide, :2] * unit).sum(axis=1)
        v[wide, :2] -= np.maximum(out, 0.0)[:, None] * unit
    if high.any():
        p[high, 2] = z_in
        v[high, 2] = np.minimum(v[high, 2], 0.0)
    return Clamped(p, v, wide | high)


# ---- separation -------------------------------------------------------------------------
def airborne_separation(p: np.ndarray, live: np.ndarray) -> float:
    """m: the smallest distance between two of the ``live`` (N,) vehicles at p (N, 3) m
    ENU that are in the air (above ``AIRBORNE_Z_M``, finite); inf for fewer than two."""
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    use = np.asarray(live, dtype=bool) & np.isfinite(p).all(axis=1)
    with np.errstate(invalid="ignore"):
        use &= p[:, 2] > AIRBORNE_Z_M
    return control.min_separation(p[use]) if use.sum() >= 2 else math.inf


# ---- the rules --------------------------------------------------------------------------
@dataclass(frozen=True)
class Rules:
    """The mission's ``[safety]`` rules, checked by the runner once per tick (or once a
    second); each method is pure and returns what to do, or None."""

    abort_separation: float
    on_lost: OnLost
    on_regained: OnRegained
    on_timeout: OnTimeout
    end: End
    battery_land_pct: float
    battery_action: BatteryAction
    fence: Fence
    battery_takeoff_pct: float = 0.0

    @classmethod
    def of(cls, safety: Any) -> Rules:
        """From the mission's ``[safety]`` table (``mission.Safety``); its policies may be
        enum members or their spellings."""
        return cls(
            abort_separation=float(safety.abort_separation),
            on_lost=OnLost(safety.on_lost),
            on_regained=OnRegained(safety.on_regained),
            on_timeout=OnTimeout(safety.on_timeout),
            end=End(safety.end),
            battery_land_pct=float(safety.battery_land_pct),
            battery_action=BatteryAction(safety.battery_action),
            fence=Fence(float(safety.geofence_radius), float(safety.geofence_max_altitude)),
            battery_takeoff_pct=float(safety.battery_takeoff_pct),
        )

    def separation(self, sep_m: float, *, descending: bool = False) -> Abort | None:
        """Two airborne vehicles ``sep_m`` apart, under the abort separation, end the
        mission (``end``), except while it is already coming down."""
        if math.isfinite(sep_m) and sep_m < self.abort_separation and not descending:
            return Abort(f"two vehicles {sep_m:.2f} m apart", self.end)
        return None

    def lost(self, gone: list[int], left: int = 0, need: int | None = None) -> Abort | None:
        """Vehicles lost in flight (not taken out on purpose), ``left`` still flown: with
        ``on_lost`` other than continue the mission ends; so it does when fewer than
        ``need`` are left (``[swarm] min_vehicles``, when the mission sets it)."""
        if not gone:
            return None
        if self.on_lost is not OnLost.CONTINUE:
            return Abort(f"vehicles {gone} lost", End(self.on_lost.value))
        if need is not None and left < need:
            return Abort(
                f"vehicles {gone} lost: {left} left, [swarm] min_vehicles is {need}", self.end
            )
        return None

    def fly_on_without(self, left: int, need: int) -> str | None:
        """Vehicles that never did what they were asked are left out: None to fly on with
        the ``left`` others, or why the mission ends (fewer than ``need``, or ``on_lost``
        is not continue)."""
        if self.on_lost is not OnLost.CONTINUE:
            return f"[safety] on_lost = {self.on_lost.value!r}"
        if left < need:
            return f"{left} would be left, [swarm] min_vehicles is {need}"
        return None

    def regained(self, *, airborne: bool, formation_stage: bool) -> Regained:
        """A lost vehicle heard again: on the ground marked landed; in the air rejoined
        (``on_regained = "rejoin"``, in a formation stage) or landed."""
        if not airborne:
            return Regained.MARK_LANDED
        if self.on_regained is OnRegained.REJOIN and formation_stage:
            return Regained.REJOIN
        return Regained.LAND

    @staticmethod
    def left_on_their_own(
        armed: np.ndarray,
        in_mission: np.ndarray,
        *,
        away_s: np.ndarray,
        after_s: float,
        was_armed: np.ndarray | None = None,
    ) -> tuple[int, ...]:
        """Rows of vehicles in a formation stage's mission that left it though nobody here
        asked: seen disarmed after they had been armed (``was_armed``; None: all were; a
        crash, a reboot, another ground station), or out of their guided mode for
        ``after_s`` or more (``away_s``: how long, NaN when in it; their own failsafe).
        Neither comes back by itself: they leave the mission (the others are re-assigned)
        and count as a loss."""
        member = np.asarray(in_mission, dtype=bool)
        with np.errstate(invalid="ignore"):
            away = np.asarray(away_s, dtype=float) >= after_s
        disarmed = ~np.asarray(armed, dtype=bool)
        if was_armed is not None:
            disarmed &= np.asarray(was_armed, dtype=bool)
        gone = member & (disarmed | away)
        return tuple(np.flatnonzero(gone).tolist())

    def takeoff_battery(self, percent: np.ndarray) -> dict[int, str]:
        """Row -> why, for each vehicle whose reported battery ``percent`` (N,) is under
        ``battery_takeoff_pct`` before arming (0: never; NaN, not reported: flown)."""
        if self.battery_takeoff_pct <= 0:
            return {}
        pct = np.asarray(percent, dtype=float)
        with np.errstate(invalid="ignore"):
            low = np.flatnonzero(pct < self.battery_takeoff_pct).tolist()
        return {
            k: f"battery {pct[k]:.0f} % (under {self.battery_takeoff_pct:g} % to take off)"
            for k in low
        }

    def battery(self, percent: np.ndarray, in_mission: np.ndarray) -> LandSome | None:
        """Vehicles in the mission whose reported battery ``percent`` (N,) is under
        ``battery_land_pct`` (0: never) leave it by ``battery_action``."""
        if self.battery_land_pct <= 0:
            return None
        pct = np.asarray(percent, dtype=float)
        with np.errstate(invalid="ignore"):
            low = np.asarray(in_mission, dtype=bool) & (pct < self.battery_land_pct)
        rows = np.flatnonzero(low).tolist()
        if not rows:
            return None
        why = tuple(
            f"battery {pct[k]:.0f} % (under {self.battery_land_pct:g} %): {self.battery_action}"
            for k in rows
        )
        return LandSome(tuple(rows), self.battery_action, why)

    def timeout(
        self, stage: str, note: str, *, completed: bool, skipped: bool, landing: bool
    ) -> Abort | None:
        """A stage that ended without completing (not skipped by the operator, not the
        landing itself) ends the mission unless ``on_timeout`` is continue."""
        if completed or skipped or landing or self.on_timeout is OnTimeout.CONTINUE:
            return None
        return Abort(f"stage '{stage}' {note}", End(self.on_timeout.value))

    def clamp(self, position: np.ndarray, velocity: np.ndarray) -> Clamped:
        """The setpoints inside the fence (:func:`fence_setpoints`)."""
        return fence_setpoints(position, velocity, self.fence)
