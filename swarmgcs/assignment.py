"""Optimal assignment of vehicles to formation goals (paper eqs. 1-3).

:func:`assign` solves the linear assignment problem with
``scipy.optimize.linear_sum_assignment`` for one of two costs:

``squared``  (default) sum of squared distances, sum_i |p_i - g_phi(i)|^2. This is
             CAPT (Turpin et al. 2014): for every pair of the optimal assignment
             (a_i - a_j) . (b_i - b_j) >= 0, so along synchronised straight-line
             paths the pair's distance never drops below
             |da| |db| / sqrt(|da|^2 + |db|^2); starts and goals each at least
             2 sqrt(2) R apart therefore keep vehicles of radius R from touching.
``distance`` the paper's eq. 1, sum of distances. Its paths do not cross in the
             plane but, flown synchronously, they can still come close.

M != N (eq. 3): with more goals than vehicles some goals stay empty; with more
vehicles than goals some vehicles are unassigned (goal -1; the mission decides
whether they hold or land).

Every result carries the closest approach between any two vehicles flying
synchronised straight lines p_i(s) = a_i + s (b_i - a_i), s in [0, 1] (unassigned
vehicles hold, b_i = a_i), computed exactly per pair (:func:`closest_approach`), so
a caller can see a risky transition before flying it.

All positions are local ENU metres, arrays (N, 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

COSTS = ("squared", "distance")
"""Assignment cost names: sum of squared distances (CAPT, default) or of distances (eq. 1)."""


class AssignmentError(ValueError):
    """Bad input to the assignment: shapes, non-finite positions or an unknown cost."""


@dataclass(frozen=True)
class Approach:
    """The closest approach of two vehicles along synchronised straight-line paths."""

    distance_m: float
    """m: the smallest distance between any two vehicles (inf with fewer than two)."""
    pair: tuple[int, int] | None
    """(i, j), i < j: the vehicles (row indices) that come closest; None with fewer than two."""
    s: float
    """Path parameter in [0, 1] at which they are closest (0 = start, 1 = goal)."""


@dataclass(frozen=True)
class Assignment:
    """Which goal each vehicle flies to, what that costs, and how close vehicles come."""

    goal_of_vehicle: np.ndarray
    """(N,) int: index of the goal of vehicle i (a row of ``goals``), -1 if unassigned."""
    cost: float
    """The minimised total: m^2 for ``squared``, m for ``distance``."""
    cost_kind: str
    """``squared`` or ``distance``."""
    closest_approach_m: float
    """m: min distance between any two vehicles on synchronised straight lines, start -> goal."""
    closest_pair: tuple[int, int] | None
    """(i, j) vehicles that come closest, or None with fewer than two vehicles."""
    closest_s: float
    """Path parameter in [0, 1] of that closest approach."""
    n_goals: int
    """M, the number of goals."""

    @property
    def vehicle_of_goal(self) -> np.ndarray:
        """(M,) int: the vehicle assigned to each goal, -1 where the goal stays empty."""
        out = np.full(self.n_goals, -1, dtype=int)
        assigned = self.goal_of_vehicle >= 0
        out[self.goal_of_vehicle[assigned]] = np.flatnonzero(assigned)
        return out

    @property
    def assigned(self) -> np.ndarray:
        """(N,) bool: vehicles that have a goal."""
        return self.goal_of_vehicle >= 0

    def targets(self, starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """(N, 3) m ENU: each vehicle's goal, or its start where it is unassigned."""
        starts = np.asarray(starts, dtype=float)
        out = starts.copy()
        a = self.assigned
        out[a] = np.asarray(goals, dtype=float)[self.goal_of_vehicle[a]]
        return out


def _as_points(name: str, x: np.ndarray) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise AssignmentError(f"{name} must be an (N, 3) array of ENU metres, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise AssignmentError(f"{name} contains non-finite values")
    return arr


def cost_matrix(starts: np.ndarray, goals: np.ndarray, cost: str = "squared") -> np.ndarray:
    """(N, M) cost of sending vehicle i (start, m ENU) to goal j: m^2 or m."""
    if cost not in COSTS:
        raise AssignmentError(f"unknown assignment cost {cost!r}; expected one of {COSTS}")
    a = _as_points("starts", starts)
    g = _as_points("goals", goals)
    # |a - g|^2 = |a|^2 + |g|^2 - 2 a.g, clipped at 0 against round-off
    d2 = (a * a).sum(1)[:, None] + (g * g).sum(1)[None, :] - 2.0 * (a @ g.T)
    np.maximum(d2, 0.0, out=d2)
    return d2 if cost == "squared" else np.sqrt(d2, out=d2)


def _segment_pair_min(
    a: np.ndarray, d: np.ndarray, i: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact min over s in [0, 1] of |(a_i + s d_i) - (a_j + s d_j)| for pair arrays i, j.

    a: (N, 3) m start positions; d: (N, 3) m displacements. Returns (distance m, s).
    """
    r0 = a[i] - a[j]
    w = d[i] - d[j]
    ww = (w * w).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(ww > 0.0, -(r0 * w).sum(1) / ww, 0.0)
    s = np.clip(s, 0.0, 1.0)
    r = r0 + s[:, None] * w
    return np.sqrt((r * r).sum(1)), s


def closest_approach(starts: np.ndarray, ends: np.ndarray) -> Approach:
    """Closest approach of vehicles moving on synchronised straight lines starts -> ends.

    starts, ends: (N, 3) m ENU; vehicle i is at a_i + s (b_i - a_i) for s in [0, 1].
    Exact: the candidate pairs are all pairs within D + L/K of each other at one of
    K + 1 evenly spaced s samples, where D is the smallest separation at s = 0 or
    s = 1 (an upper bound on the answer) and L the longest path. Two vehicles are
    never more than L/K further apart at the nearest sample than at their closest
    approach, so the closest pair is always a candidate; each candidate's minimum
    is then the exact minimum of a quadratic in s.
    """
    a = _as_points("starts", starts)
    b = _as_points("ends", ends)
    if a.shape != b.shape:
        raise AssignmentError(f"starts {a.shape} and ends {b.shape} differ in shape")
    n = a.shape[0]
    if n < 2:
        return Approach(math.inf, None, 0.0)
    d = b - a
    lengths = np.sqrt((d * d).sum(1))
    longest = float(lengths.max())
    # an upper bound D from the nearest-neighbour distance at the endpoints, and the
    # typical (median nearest-neighbour) spacing h; sampling every h/L in s keeps the
    # search radius near D + h, so each vehicle has only a few candidates per sample
    upper, typical = math.inf, math.inf
    for pts in (a, b):
        dist, _ = cKDTree(pts).query(pts, k=2)
        upper = min(upper, float(dist[:, 1].min()))
        typical = min(typical, float(np.median(dist[:, 1])))
    h = max(upper, typical, 1e-3)
    k = 0 if longest == 0.0 else min(max(math.ceil(longest / h), 1), 400)
    samples = np.linspace(0.0, 1.0, k + 1)
    trees = []
    for s in samples:
        pts = a + s * d
        trees.append(cKDTree(pts))
    radius = upper + (longest / k if k else 0.0)
    keys = []
    for tree in trees:
        pairs = tree.query_pairs(radius * (1.0 + 1e-12) + 1e-12, output_type="ndarray")
        if pairs.size:
            keys.append(pairs[:, 0].astype(np.int64) * n + pairs[:, 1])
    if not keys:  # pragma: no cover - the pair that set `upper` is always found
        return Approach(math.inf, None, 0.0)
    key = np.unique(np.concatenate(keys))
    i, j = key // n, key % n
    dist, s = _segment_pair_min(a, d, i, j)
    m = int(np.argmin(dist))
    return Approach(float(dist[m]), (int(i[m]), int(j[m])), float(s[m]))


def assign(starts: np.ndarray, goals: np.ndarray, cost: str = "squared") -> Assignment:
    """Optimal assignment of N vehicles (starts, (N, 3) m ENU) to M goals ((M, 3) m ENU).

    min(N, M) pairs are made (eq. 3); the rest of the larger side stays unassigned.
    """
    a = _as_points("starts", starts)
    g = _as_points("goals", goals)
    n, m = a.shape[0], g.shape[0]
    if n == 0 or m == 0:
        raise AssignmentError(f"need at least one vehicle and one goal, got N={n}, M={m}")
    c = cost_matrix(a, g, cost)
    rows, cols = linear_sum_assignment(c)
    goal_of_vehicle = np.full(n, -1, dtype=int)
    goal_of_vehicle[rows] = cols
    ends = a.copy()
    ends[rows] = g[cols]
    approach = closest_approach(a, ends)
    return Assignment(
        goal_of_vehicle=goal_of_vehicle,
        cost=float(c[rows, cols].sum()),
        cost_kind=cost,
        closest_approach_m=approach.distance_m,
        closest_pair=approach.pair,
        closest_s=approach.s,
        n_goals=m,
    )
