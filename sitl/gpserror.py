"""The error of the position the vehicles REPORT: an EKF-like wander and scheduled glitches.

A real autopilot reports its estimator's position, not the truth: it wanders slowly
about the truth, and a GPS glitch (multipath, a jammer, a bad constellation) can move
it by hundreds of metres for seconds. Here that error is added to what the telemetry
reports (GLOBAL_POSITION_INT, GPS_RAW_INT and LOCAL_POSITION_NED, which the EKF gives
alike); the world's truth, and so the physics and the truth log, never move.

* :class:`Wander` (``--gps-wander``): per vehicle, east and north each a first-order
  Gauss-Markov process (a random walk pulled back to zero, correlation time
  ``time_constant_s``) of stationary standard deviation ``sigma_m``, plus white noise
  of ``white_m`` drawn afresh each tick a position is reported. The height, which the
  EKF takes from the barometer, does not wander. Every vehicle starts in the
  stationary distribution, so the spread is ``sigma_m`` from the first fix.
* :class:`Glitch` (``--gps-glitch``): vehicles, a simulated time window ``[start_s,
  end_s)`` and an offset (north, east, up; m) added while it lasts; glitches that
  overlap add up.

:class:`PositionError` is their state for N vehicles. :meth:`PositionError.offset_enu`
gives every vehicle's error at a time, the wander advancing once per distinct time by
its exact discretisation (any reporting rate gives the same statistics). It draws from
its own generator, so switching it on does not change the world's random numbers. This
module must not import swarmgcs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from sitl.impair import parse_vehicles

DEFAULT_TIME_CONSTANT_S = 60.0
_EPS_S = 1e-6
_SEED_TAG = 0x475053  # "GPS": these streams apart from any other use of --seed


@dataclass(frozen=True)
class Wander:
    """The slow error of the reported horizontal position."""

    sigma_m: float
    """m: stationary standard deviation of the wander, east and north each."""
    time_constant_s: float = DEFAULT_TIME_CONSTANT_S
    """s: its correlation time."""
    white_m: float = 0.0
    """m: standard deviation of the white noise on each report, east and north each."""

    def __post_init__(self) -> None:
        for name in ("sigma_m", "white_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be zero or more, not {v!r}")
        if not (math.isfinite(self.time_constant_s) and self.time_constant_s > 0):
            raise ValueError(f"time_constant_s must be positive, not {self.time_constant_s!r}")

    @property
    def active(self) -> bool:
        return self.sigma_m > 0 or self.white_m > 0


@dataclass(frozen=True)
class Glitch:
    """An offset of the reported position of some vehicles for a while."""

    vehicles: frozenset[int] | None
    """1-based vehicle numbers (as the start-up lines); None: every vehicle."""
    start_s: float
    """s of simulated time: the first report offset."""
    end_s: float
    """s of simulated time: reports from here on are not."""
    north_m: float
    east_m: float
    up_m: float
    text: str = field(default="", compare=False)
    """The option it was read from, for messages."""

    @classmethod
    def parse(cls, text: str) -> Glitch:
        """``VEHICLES:START_S:END_S:NORTH_M,EAST_M,UP_M`` (ValueError if not), VEHICLES
        ``all``, ``3``, ``1-4`` or ``2,5-7``: e.g. ``3:20:23:200,0,0``."""
        parts = text.split(":")
        if len(parts) != 4:
            raise ValueError(f"'{text}' is not VEHICLES:START_S:END_S:NORTH_M,EAST_M,UP_M")
        vehicles = parse_vehicles(parts[0])
        try:
            start, end = float(parts[1]), float(parts[2])
            offset = [float(x) for x in parts[3].split(",")]
        except ValueError:
            raise ValueError(f"'{text}': START_S, END_S and the offset must be numbers") from None
        if len(offset) != 3:
            raise ValueError(f"'{text}': the offset is NORTH_M,EAST_M,UP_M (three numbers)")
        if not all(math.isfinite(x) for x in (start, end, *offset)):
            raise ValueError(f"'{text}': numbers must be finite")
        if not 0 <= start < end:
            raise ValueError(f"'{text}': the window must have 0 <= START_S < END_S")
        return cls(vehicles, start, end, *offset, text=text)

    def rows(self, count: int) -> np.ndarray:
        """The vehicle rows (0-based) it applies to; ValueError past ``count`` vehicles."""
        if self.vehicles is None:
            return np.arange(count)
        extra = sorted(v for v in self.vehicles if v > count)
        if extra:
            raise ValueError(f"'{self.text}': no vehicle {extra[0]} (there are {count})")
        return np.array(sorted(v - 1 for v in self.vehicles), dtype=np.int64)

    def on(self, now: float) -> bool:
        """The glitch is on at simulated time ``now`` (start included, end not)."""
        return self.start_s - _EPS_S <= now < self.end_s - _EPS_S


def wander_step(state: np.ndarray, dt: float, wander: Wander, normal: np.ndarray) -> np.ndarray:
    """The wander ``dt`` seconds on: x' = a x + sigma sqrt(1 - a^2) n, a = exp(-dt / tau),
    with ``normal`` standard normal draws of ``state``'s shape (exact for any dt)."""
    a = math.exp(-max(dt, 0.0) / wander.time_constant_s)
    return a * state + wander.sigma_m * math.sqrt(1.0 - a * a) * normal


def glitch_offsets(
    glitches: Sequence[Glitch], rows: Sequence[np.ndarray], count: int, now: float
) -> np.ndarray:
    """(count, 3) m, ENU: the sum of the glitches on at ``now`` (``rows``: each one's)."""
    out = np.zeros((count, 3))
    for g, r in zip(glitches, rows, strict=True):
        if g.on(now):
            out[r] += (g.east_m, g.north_m, g.up_m)
    return out


class PositionError:
    """The reported-position error of ``count`` vehicles: wander plus glitches."""

    def __init__(
        self,
        count: int,
        *,
        wander: Wander | None = None,
        glitches: Sequence[Glitch] = (),
        seed: int = 0,
    ) -> None:
        self.count = count
        self.wander = wander if wander is not None and wander.active else None
        self.glitches = list(glitches)
        self._rows = [g.rows(count) for g in self.glitches]  # ValueError past count
        self.rng = np.random.default_rng([_SEED_TAG, seed])
        self.wander_en_m = np.zeros((count, 2))
        """(N, 2) m: the slow part, east and north."""
        if self.wander is not None:
            self.wander_en_m = self.wander.sigma_m * self.rng.standard_normal((count, 2))
        self._time = 0.0
        self._cached: tuple[float, np.ndarray] | None = None

    @property
    def active(self) -> bool:
        return self.wander is not None or bool(self.glitches)

    def offset_enu(self, now: float) -> np.ndarray:
        """(N, 3) m, ENU: what to add to the true position at simulated time ``now``.

        The same ``now`` gives the same array (every message of a tick agrees); a new
        one advances the wander by the time since the last and draws the white noise.
        """
        if self._cached is not None and self._cached[0] == now:
            return self._cached[1]
        out = glitch_offsets(self.glitches, self._rows, self.count, now)
        w = self.wander
        if w is not None:
            if w.sigma_m > 0:
                normal = self.rng.standard_normal(self.wander_en_m.shape)
                self.wander_en_m = wander_step(self.wander_en_m, now - self._time, w, normal)
            out[:, :2] += self.wander_en_m
            if w.white_m > 0:
                out[:, :2] += w.white_m * self.rng.standard_normal((self.count, 2))
        self._time = now
        self._cached = (now, out)
        return out
