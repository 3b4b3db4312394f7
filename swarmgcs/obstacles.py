"""Lost vehicles as obstacles: where a silent vehicle may be, and the push that keeps the
others clear of it (issue 13). Pure functions over arrays; ENU metres, seconds.

A vehicle whose link went silent is still somewhere: hovering at its last setpoint, drifting,
or descending by its own failsafe (ArduPilot's GCS failsafe lands it where it is). The
ground station keeps clear of a *keep-out*: a vertical capsule around the segment from its
last known position, raised by how far it may have climbed, straight down to the ground, of
radius

    R = min(horizontal speed * min(age, coast), cap) + margin,  raised by
        min(climb rate * min(age, coast), cap)

(the speeds its last reported ones, ``age`` the time since its last report, ``coast`` how
long an autopilot flies on at a target no longer renewed: ArduPilot's GUID_TIMEOUT, 3 s,
then it brakes and holds or lands where it stopped), so the region grows as it may have
moved and covers the column it may be descending through. Grown for ever instead
(speed * age), a vehicle lost while still moving at 0.2 m/s covered 12 m after a minute,
and the goals of the next formation with it (chaos seed 3's triangle timed out); grown by
its whole speed in every direction, a vehicle lost in the climb covered the formation's
places above it (a square of four timed out at RMS 1.06 m: tests/test_fly_lost.py).
The paper's repulsive potential (eq. 16) then acts on the distance to
the capsule's surface instead of to a point: zero beyond ``r_s``, at its largest on or
inside the surface, pointing away from the nearest point of the column.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarmgcs.control import TIE_BREAK_DIRECTION, repulsion_magnitude

__all__ = ["KeepOut", "keep_out", "keep_out_distance", "keep_out_repulsion", "outside"]


@dataclass(frozen=True)
class KeepOut:
    """The keep-outs of K lost vehicles."""

    top: np.ndarray
    """(K, 3) m ENU: each last known position, raised by how far it may have climbed (the
    column runs from it down to z = 0)."""
    radius: np.ndarray
    """(K,) m: the capsule's radius about that column."""

    @property
    def k(self) -> int:
        return int(self.radius.size)


def keep_out(
    last_position: np.ndarray,
    last_velocity: np.ndarray,
    age: np.ndarray,
    *,
    cap_m: float,
    margin_m: float,
    coast_s: float = np.inf,
) -> KeepOut:
    """The keep-outs of vehicles last seen at ``last_position`` (K, 3) moving at
    ``last_velocity`` (K, 3) m/s ENU, ``age`` (K,) s ago, for t = min(age, coast_s): radius
    min(|v_horizontal| t, cap) + margin about the column from the last position, raised by
    min(max(v_up, 0) t, cap), down to the ground (a descent stays inside the column).
    Unknown velocities count as the cap (the vehicle may be anywhere within it)."""
    p = np.asarray(last_position, dtype=float).reshape(-1, 3)
    v = np.asarray(last_velocity, dtype=float).reshape(-1, 3)
    a = np.clip(np.nan_to_num(np.asarray(age, dtype=float), nan=0.0), 0.0, coast_s)
    known = np.isfinite(v).all(axis=1)
    horizontal = np.hypot(v[:, 0], v[:, 1])
    grown = np.where(known, np.minimum(horizontal * a, cap_m), cap_m)
    rise = np.where(known, np.minimum(np.maximum(v[:, 2], 0.0) * a, cap_m), cap_m)
    top = p.copy()
    top[:, 2] += rise
    return KeepOut(top, grown + margin_m)


def _nearest_on_column(p: np.ndarray, top: np.ndarray) -> np.ndarray:
    """(N, K, 3): for each position and keep-out, the nearest point of its column."""
    z = np.clip(p[:, None, 2], 0.0, np.maximum(top[None, :, 2], 0.0))
    q = np.broadcast_to(top[None, :, :], (p.shape[0], top.shape[0], 3)).copy()
    q[..., 2] = z
    return q


def keep_out_distance(p: np.ndarray, ko: KeepOut) -> np.ndarray:
    """(N, K) m: from each position (N, 3) to each keep-out's surface (negative inside)."""
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    if ko.k == 0:
        return np.zeros((p.shape[0], 0))
    d = p[:, None, :] - _nearest_on_column(p, ko.top)
    return np.sqrt((d * d).sum(axis=2)) - ko.radius[None, :]


def keep_out_repulsion(
    p: np.ndarray, ko: KeepOut, alpha: float, beta: float, r_s: float
) -> np.ndarray:
    """(N, 3) m/s: eq. 16's push on each vehicle at p (N, 3) from every keep-out, on the
    distance to the keep-out's surface (clipped at 0: inside, the largest push), directed
    away from the nearest point of its column (on the column itself: TIE_BREAK_DIRECTION
    horizontally). NaN positions get no push."""
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    n = p.shape[0]
    if ko.k == 0 or alpha == 0.0 or n == 0:
        return np.zeros((n, 3))
    d = p[:, None, :] - _nearest_on_column(p, ko.top)
    r = np.sqrt((d * d).sum(axis=2))
    surface = np.maximum(r - ko.radius[None, :], 0.0)
    mag = repulsion_magnitude(surface, alpha, beta, r_s)
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = d / r[..., None]
    on_axis = ~(r > 1e-6)
    direction[on_axis] = TIE_BREAK_DIRECTION
    push = (mag[..., None] * direction).sum(axis=1)
    return np.where(np.isfinite(push), push, 0.0)


def outside(points: np.ndarray, ko: KeepOut, clearance_m: float) -> np.ndarray:
    """(M,) bool: points (M, 3) at least ``clearance_m`` from every keep-out's surface."""
    if ko.k == 0:
        return np.ones(np.asarray(points).reshape(-1, 3).shape[0], dtype=bool)
    return (keep_out_distance(points, ko) >= clearance_m).all(axis=1)
