"""Assignment: optimal against brute force, M != N, and CAPT's collision-free paths."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from swarmgcs.assignment import (
    AssignmentError,
    _segment_pair_min,
    assign,
    closest_approach,
    cost_matrix,
)


def _brute_min_cost(c: np.ndarray) -> float:
    """Minimum over every injective map of the smaller side into the larger (eq. 3)."""
    n, m = c.shape
    if n <= m:
        return min(c[np.arange(n), list(p)].sum() for p in itertools.permutations(range(m), n))
    return min(c[list(p), np.arange(m)].sum() for p in itertools.permutations(range(n), m))


def _brute_closest(a: np.ndarray, b: np.ndarray) -> float:
    i, j = np.triu_indices(len(a), 1)
    return float(_segment_pair_min(a, b - a, i, j)[0].min())


def _separated(rng: np.random.Generator, n: int, lo, hi, sep: float) -> np.ndarray:
    """n points uniform in the box [lo, hi] (3 vectors, m), pairwise at least sep apart."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts = np.empty((0, 3))
    while len(pts) < n:
        cand = rng.uniform(lo, hi, size=(4 * n, 3))
        for c in cand:
            if len(pts) == n:
                break
            if len(pts) == 0 or np.min(np.linalg.norm(pts - c, axis=1)) >= sep:
                pts = np.vstack([pts, c])
    return pts


points = st.integers(1, 7)


@settings(max_examples=80, deadline=None)
@given(n=points, m=points, seed=st.integers(0, 2**32 - 1),
       cost=st.sampled_from(("squared", "distance")))
def test_assignment_is_optimal_against_brute_force(n, m, seed, cost):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-20, 20, size=(n, 3))
    g = rng.uniform(-20, 20, size=(m, 3))
    res = assign(a, g, cost)
    c = cost_matrix(a, g, cost)
    # a valid assignment: min(N, M) vehicles, each to a distinct goal (eq. 3)
    assigned = res.goal_of_vehicle[res.goal_of_vehicle >= 0]
    assert len(assigned) == min(n, m)
    assert len(set(assigned.tolist())) == len(assigned)
    assert (res.goal_of_vehicle == -1).sum() == max(n - m, 0)
    chosen = c[np.flatnonzero(res.goal_of_vehicle >= 0), assigned].sum()
    assert res.cost == pytest.approx(chosen, rel=1e-12)
    assert res.cost == pytest.approx(_brute_min_cost(c), rel=1e-9, abs=1e-9)
    # goals empty where no vehicle went; vehicle_of_goal inverts goal_of_vehicle
    vog = res.vehicle_of_goal
    assert (vog == -1).sum() == max(m - n, 0)
    for v, gi in enumerate(res.goal_of_vehicle):
        if gi >= 0:
            assert vog[gi] == v


@settings(max_examples=25, deadline=None)
@given(n=st.integers(2, 200), seed=st.integers(0, 2**32 - 1), planar=st.booleans())
@example(n=200, seed=1, planar=True)
@example(n=200, seed=2, planar=False)
@example(n=120, seed=3, planar=True)
def test_squared_cost_paths_keep_2m_when_starts_and_goals_are_3m_apart(n, seed, planar):
    """CAPT: starts and goals each >= 3 m apart -> synchronised paths never within 2 m."""
    rng = np.random.default_rng(seed)
    side = 3.0 * math.sqrt(n) * 1.6  # dense enough that many paths cross
    height = 0.0 if planar else side / 3
    a = _separated(rng, n, (0, 0, 0), (side, side, height), 3.0)
    g = _separated(rng, n, (0, 0, 0), (side, side, height), 3.0)
    res = assign(a, g, "squared")
    ends = res.targets(a, g)
    exact = _brute_closest(a, ends)
    assert res.closest_approach_m == pytest.approx(exact, rel=1e-12, abs=1e-12)
    assert res.closest_approach_m >= 2.0
    # the CAPT bound itself: |da||db|/sqrt(|da|^2+|db|^2) >= 3/sqrt(2)
    assert res.closest_approach_m >= 3.0 / math.sqrt(2) - 1e-9


def test_the_papers_distance_cost_can_bring_paths_close():
    """Why squared is the default: the same instance, 6.3 m apart with squared, 0.9 m
    with the paper's sum of distances (eq. 1)."""
    a = np.array([[1.0, 1, 0], [8, 6, 0], [6, 12, 0]])
    g = np.array([[1.0, 2, 0], [12, 0, 0], [8, 6, 0]])
    sq = assign(a, g, "squared")
    d = assign(a, g, "distance")
    assert sq.closest_approach_m == pytest.approx(math.sqrt(40), rel=1e-12)
    assert d.closest_approach_m == pytest.approx(0.894427191, rel=1e-9)
    assert d.cost < cost_matrix(a, g, "distance")[np.arange(3), sq.goal_of_vehicle].sum()


def test_closest_approach_is_exact_against_all_pairs():
    rng = np.random.default_rng(7)
    for trial in range(60):
        n = int(rng.integers(2, 80))
        a = rng.uniform(-30, 30, size=(n, 3))
        b = rng.uniform(-30, 30, size=(n, 3)) * rng.uniform(0.1, 3.0)
        if trial % 3 == 0:  # some vehicles hold
            hold = rng.random(n) < 0.5
            b[hold] = a[hold]
        res = closest_approach(a, b)
        assert res.distance_m == pytest.approx(_brute_closest(a, b), rel=1e-12, abs=1e-12)
        i, j = res.pair
        pi = a[i] + res.s * (b[i] - a[i])
        pj = a[j] + res.s * (b[j] - a[j])
        assert np.linalg.norm(pi - pj) == pytest.approx(res.distance_m, rel=1e-9, abs=1e-12)


def test_two_paths_crossing_in_the_middle():
    a = np.array([[0.0, 0, 0], [10, 0, 0]])
    b = np.array([[10.0, 10, 0], [0, 10, 0]])
    res = closest_approach(a, b)
    assert res.s == pytest.approx(0.5)
    assert res.distance_m == pytest.approx(0.0, abs=1e-12)
    assert closest_approach(a[:1], b[:1]).distance_m == math.inf


def test_more_vehicles_than_goals_leaves_some_holding():
    a = np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0]])
    g = np.array([[0.0, 0, 30], [30, 0, 30]])
    res = assign(a, g)
    assert res.goal_of_vehicle.tolist() == [0, -1, -1, 1]
    t = res.targets(a, g)
    assert np.allclose(t[[1, 2]], a[[1, 2]])
    assert np.allclose(t[[0, 3]], g)
    # the holding vehicles are 10 m from their neighbours' paths at the start
    assert res.closest_approach_m == pytest.approx(10.0)


def test_bad_input_is_rejected():
    a = np.zeros((2, 3))
    with pytest.raises(AssignmentError, match="unknown assignment cost"):
        assign(a, a + 5, "manhattan")
    with pytest.raises(AssignmentError, match=r"\(N, 3\)"):
        assign(np.zeros((2, 2)), a)
    with pytest.raises(AssignmentError, match="non-finite"):
        assign(np.array([[0, 0, np.nan]]), a)
    with pytest.raises(AssignmentError, match="at least one"):
        assign(np.zeros((0, 3)), a)
