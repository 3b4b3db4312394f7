"""The sparse assignment (LAPJVsp over each vehicle's k nearest goals) against the dense
optimum: exact where the optimum lies in its graph, within the measured loss on the
mission layouts, M != N both ways, k grown or dense when the graph is too thin, and
CAPT's separation kept by the repair even where it is not optimal."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl.cli import default_spread, layout_positions
from swarmgcs import assignment, formations
from swarmgcs.assignment import _segment_pair_min, assign, closest_approach

LOSS_BOUND = 1e-4
"""Sparse cost / dense cost - 1 on the mission layouts: measured at most 2.8e-5 (500 to
5,000 vehicles, grid and circle; bench/assignment_scale.py), bounded here with room."""


def ground(n: int, seed: int) -> np.ndarray:
    """(n, 3) m: the simulator's random ground layout (3 m apart) at 10 m."""
    return _ground(n, seed).copy()


@functools.cache
def _ground(n: int, seed: int) -> np.ndarray:
    xy = layout_positions(n, "random", default_spread(n, 3.0), 3.0, np.random.default_rng(seed))
    return np.column_stack([xy, np.full(n, 10.0)])


def shape(name: str, n: int) -> np.ndarray:
    return formations.goals(formations.FormationSpec(shape=name, spacing_m=5.0), n)


def valid(res: assignment.Assignment, n: int, m: int) -> None:
    """min(N, M) vehicles, each to its own goal (eq. 3)."""
    got = res.goal_of_vehicle[res.goal_of_vehicle >= 0]
    assert got.size == min(n, m)
    assert np.unique(got).size == got.size
    assert got.min() >= 0 and got.max() < m


def capt_floor(a: np.ndarray, b: np.ndarray) -> float:
    """D / sqrt(2): D the smallest separation of the starts and of the ends."""
    d = min(
        min(np.linalg.norm(p[:, None] - p[None], axis=2)[np.triu_indices(len(p), 1)])
        for p in (a, b)
    )
    return d / math.sqrt(2.0)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 14), m=st.integers(1, 14), seed=st.integers(0, 2**32 - 1),
       cost=st.sampled_from(assignment.COSTS))  # fmt: skip
def test_sparse_is_the_dense_optimum_when_its_graph_holds_every_goal(n, m, seed, cost):
    """k (16) >= M: every edge is in the graph, so LAPJVsp must find the optimum, both
    ways round (goals the rows when they are fewer), to the cost rounding (N * 1e-3)."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-40, 40, size=(n, 3))
    g = rng.uniform(-40, 40, size=(m, 3))
    sparse = assign(a, g, cost, method="sparse")
    dense = assign(a, g, cost, method="dense")
    assert sparse.method == "sparse" and dense.method == "dense"
    valid(sparse, n, m)
    assert sparse.cost == pytest.approx(dense.cost, rel=1e-9, abs=n * assignment.COST_QUANTUM)


def test_sparse_is_exact_when_the_optimum_is_each_vehicles_nearest_goal():
    """Goals a shifted, 1.7x scaled copy of the starts: for the squared cost the identity
    is the optimum, and in the candidate frame (shifted and scaled back) each vehicle's
    nearest goal is its own, so the sparse path must give exactly the dense result."""
    rng = np.random.default_rng(3)
    a = ground(600, seed=3)
    g = a.mean(axis=0) + 1.7 * (a - a.mean(axis=0)) + np.array([250.0, -80.0, 20.0])
    g = g[rng.permutation(len(g))]
    sparse = assign(a, g, method="sparse")
    dense = assign(a, g, method="dense")
    assert sparse.method == "sparse" and sparse.k == assignment.SPARSE_K
    assert np.array_equal(sparse.goal_of_vehicle, dense.goal_of_vehicle)
    assert sparse.cost == pytest.approx(dense.cost, rel=1e-12)
    assert sparse.closest_approach_m == pytest.approx(dense.closest_approach_m, rel=1e-12)


@pytest.mark.parametrize(("n", "formation", "seed"), [(600, "square", 1), (600, "circle", 1),
                                                    (700, "circle", 2)])  # fmt: skip
def test_sparse_loss_on_the_mission_layouts_is_under_the_measured_bound(n, formation, seed):
    """Random ground positions -> a grid or a circle at 30 m (as the runner lays them out):
    the loss stays under LOSS_BOUND and the straight-line paths keep CAPT's floor
    D / sqrt(2) (here the dense optimum's closest approach too, within 1 cm)."""
    a, g = ground(n, seed), shape(formation, n)
    sparse = assign(a, g, method="sparse")
    dense = assign(a, g, method="dense")
    assert sparse.method == "sparse"
    valid(sparse, n, n)
    loss = sparse.cost / dense.cost - 1.0
    assert -1e-12 <= loss < LOSS_BOUND
    assert sparse.closest_approach_m >= capt_floor(a, sparse.targets(a, g)) - 1e-9
    assert sparse.closest_approach_m == pytest.approx(dense.closest_approach_m, abs=0.01)


@pytest.mark.parametrize("extra", [25, -25])
def test_sparse_with_more_goals_or_more_vehicles(extra):
    """M != N (eq. 3): 500 vehicles to 525 goals (25 stay empty) and to 475 (25 vehicles
    unassigned, goals the graph's rows): a valid assignment within the loss bound."""
    n = 500
    a = ground(n, seed=4)
    g = shape("square", n + extra)
    sparse = assign(a, g, method="sparse")
    dense = assign(a, g, method="dense")
    assert sparse.method == "sparse"
    valid(sparse, n, len(g))
    assert (sparse.goal_of_vehicle < 0).sum() == max(-extra, 0)
    assert (sparse.vehicle_of_goal < 0).sum() == max(extra, 0)
    assert 0.0 <= sparse.cost / dense.cost - 1.0 < LOSS_BOUND


def test_a_graph_too_thin_grows_k(monkeypatch):
    """One goal per vehicle at first: 86 of 300 then need a seed edge, so k grows
    (1 -> 4 -> 16) until at most 1 % do; here to the dense optimum."""
    monkeypatch.setattr(assignment, "SPARSE_K", 1)
    a, g = ground(300, seed=5), shape("square", 300)
    res = assign(a, g, method="sparse")
    assert res.method == "sparse" and res.k == 16
    assert res.cost == pytest.approx(assign(a, g, method="dense").cost, rel=1e-12)


def test_a_graph_too_thin_at_the_largest_k_falls_back_to_dense(monkeypatch):
    monkeypatch.setattr(assignment, "SPARSE_K", 2)
    monkeypatch.setattr(assignment, "SPARSE_K_MAX", 2)
    a, g = ground(300, seed=5), shape("square", 300)
    res = assign(a, g, method="sparse")
    assert res.method == "dense" and res.k == 0
    assert "52 vehicles need a goal beyond their 2 nearest" in res.note
    dense = assign(a, g, method="dense")
    assert np.array_equal(res.goal_of_vehicle, dense.goal_of_vehicle)
    assert res.cost == dense.cost


def thin_circle(monkeypatch) -> tuple[np.ndarray, np.ndarray]:
    """A grid of 500 -> a circle with the first graph (16 nearest goals) kept however thin:
    its optimum is not the dense one, and two pairs of its paths come closer than CAPT's
    floor (the bench's 500 grid -> circle, where k grows instead)."""
    monkeypatch.setattr(assignment, "SPARSE_OUTSIDE_MAX", 1.0)
    return shape("square", 500), shape("circle", 500)


def test_the_capt_repair_keeps_the_separation_where_the_sparse_result_is_not_optimal(
    monkeypatch,
):
    a, g = thin_circle(monkeypatch)
    res = assign(a, g, method="sparse")
    dense = assign(a, g, method="dense")
    assert res.method == "sparse" and res.repairs >= 1
    assert res.cost > dense.cost * (1.0 + 1e-6)  # not the optimum ...
    floor = capt_floor(a, res.targets(a, g))
    assert res.closest_approach_m >= floor  # ... but CAPT's floor holds
    i, j = np.triu_indices(len(a), 1)
    ends = res.targets(a, g)
    exact = float(_segment_pair_min(a, ends - a, i, j)[0].min())
    assert res.closest_approach_m == pytest.approx(exact, rel=1e-12)


def test_without_the_repair_the_thin_graphs_paths_cross(monkeypatch):
    """The same instance with no repair round allowed: the sparse result has a close pair
    worth swapping, so it is refused and the dense optimum is flown instead."""
    a, g = thin_circle(monkeypatch)
    monkeypatch.setattr(assignment, "REPAIR_ROUNDS", 0)
    res = assign(a, g, method="sparse")
    assert res.method == "dense"
    assert "close pairs still worth swapping after 0 repairs" in res.note


def test_auto_is_dense_up_to_dense_max_and_sparse_above():
    rng = np.random.default_rng(7)
    for n, method in ((assignment.DENSE_MAX, "dense"), (assignment.DENSE_MAX + 1, "sparse")):
        a = rng.uniform(-80, 80, size=(n, 3)) * [1, 1, 0] + [0, 0, 10]
        assert assign(a, shape("square", n)).method == method
    small = a[:10]
    with pytest.raises(assignment.AssignmentError, match="unknown assignment method"):
        assign(small, small, method="fast")


def test_closest_approach_is_exact_on_long_paths_through_open_sky():
    """Starts packed on the ground, ends on a ring 20x wider: the samples of s spread out
    where the swarm is sparse; the answer is still the exact all-pairs minimum."""
    rng = np.random.default_rng(8)
    for trial in range(8):
        n = int(rng.integers(40, 160))
        a = ground(n, seed=trial)
        b = shape("circle", n)[rng.permutation(n)] * rng.uniform(0.5, 3.0)
        if trial % 2:
            b[: n // 4] = a[: n // 4]  # some hold
        i, j = np.triu_indices(n, 1)
        exact = float(_segment_pair_min(a, b - a, i, j)[0].min())
        assert closest_approach(a, b).distance_m == pytest.approx(exact, rel=1e-12, abs=1e-12)
