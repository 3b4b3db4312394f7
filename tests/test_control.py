"""The formation law: its terms, the common limit, and ideal-tracking flights with numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmgcs.assignment import assign, closest_approach
from swarmgcs.control import (
    LawError,
    LawParams,
    anchor_term,
    consensus_matrix,
    consensus_term,
    formation_velocity,
    lyapunov_eq11,
    min_separation,
    neighbour_graph,
    predict_positions,
    repulsion,
    repulsion_magnitude,
    repulsion_pair,
    rms_formation_error,
    saturate_common,
    setpoints,
    shape_error,
    simulate_ideal,
    velocity_term,
)
from swarmgcs.formations import FormationSpec, goals

# ----------------------------------------------------------------- helpers


def ground_starts(seed: int, n: int = 20, side: float = 40.0, sep: float = 3.0) -> np.ndarray:
    """(n, 3) m ENU: random ground positions (z = 0) in a side x side square, >= sep apart."""
    rng = np.random.default_rng(seed)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        c = rng.uniform(-side / 2, side / 2, 2)
        if all(np.hypot(*(c - q)) >= sep for q in pts):
            pts.append(c)
    return np.column_stack([np.array(pts), np.zeros(n)])


def rms_series(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """(K,) m: RMS formation error at each sample of a (K, N, 3) run."""
    return np.sqrt(((p - g) ** 2).sum(axis=2).mean(axis=1))


def settle_time(t: np.ndarray, err: np.ndarray, threshold: float = 0.5) -> float:
    """s: first time after which err stays below threshold (inf if it never does)."""
    above = np.flatnonzero(err >= threshold)
    if above.size == 0:
        return float(t[0])
    if above[-1] + 1 >= len(t):
        return math.inf
    return float(t[above[-1] + 1])


def overshoot(p: np.ndarray, g: np.ndarray) -> float:
    """m: max over vehicles and time of how far each passes beyond its goal, measured
    along its start -> goal direction (0 if none ever passes its goal)."""
    d = g - p[0]
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return max(0.0, float(((p - g) * d).sum(axis=2).max()))


def path_min_separation(p: np.ndarray) -> float:
    """m: exact min distance between two vehicles over a run whose vehicles move on
    straight lines within each step (ideal tracking is exactly that)."""
    return min(closest_approach(p[k], p[k + 1]).distance_m for k in range(len(p) - 1))


def fly_square_then_triangle(seed: int, params: LawParams):
    """Ground -> 5 m square at 30 m (25 s), then square -> triangle (8 s), ideal tracking."""
    a = ground_starts(seed)
    sq = goals(FormationSpec(shape="square", spacing_m=5.0, altitude_m=30.0), 20)
    first = assign(a, sq)
    g1 = first.targets(a, sq)
    run1 = simulate_ideal(a, g1, params, 25.0)
    tri = goals(FormationSpec(shape="triangle", spacing_m=5.0, altitude_m=30.0), 20)
    second = assign(run1.p[-1], tri)
    g2 = second.targets(run1.p[-1], tri)
    run2 = simulate_ideal(run1.p[-1], g2, params, 8.0, v0=run1.u[-1])
    return first, g1, run1, second, g2, run2


# ----------------------------------------------------------------- repulsion


def test_repulsion_pairs_cancel_and_match_the_one_pair_reference():
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 6, size=(40, 3))  # crowded: many pairs inside r_s
    p[5] = p[4]  # one coincident pair
    u = repulsion(p, 10.0, 1.0, 3.0)
    assert np.abs(u.sum(axis=0)).max() < 1e-12
    ref = np.array([
        sum(repulsion_pair(p[i], p[j], 10.0, 1.0, 3.0, i_first=i < j)
            for j in range(40) if j != i)
        for i in range(40)
    ])
    assert np.allclose(u, ref, rtol=1e-12, atol=1e-12)
    assert np.abs(u).max() > 1.0  # the crowd really is pushed


def test_repulsion_is_zero_at_the_safety_radius_and_bounded_at_zero_distance():
    assert repulsion_magnitude(np.array(3.0), 10.0, 1.0, 3.0) == 0.0
    assert repulsion_magnitude(np.array(3.0 + 1e-9), 10.0, 1.0, 3.0) == 0.0
    pair = np.array([[0.0, 0, 0], [3.0, 0, 0]])
    assert np.all(repulsion(pair, 10.0, 1.0, 3.0) == 0.0)
    just_inside = repulsion(np.array([[0.0, 0, 0], [2.999, 0, 0]]), 10.0, 1.0, 3.0)
    assert 0 < np.linalg.norm(just_inside[0]) < 1e-3
    bound = 10.0 * (1 - math.exp(-3.0))
    r = np.linspace(0, 3, 301)
    assert repulsion_magnitude(r, 10.0, 1.0, 3.0).max() == pytest.approx(bound)
    coincident = repulsion(np.array([[1.0, 2, 3], [1.0, 2, 3]]), 10.0, 1.0, 3.0)
    assert np.allclose(coincident, [[bound, 0, 0], [-bound, 0, 0]])
    # pushes apart along the line of centres
    u = repulsion(np.array([[0.0, 0, 0], [0, 1.0, 0]]), 10.0, 1.0, 3.0)
    assert u[0, 1] < 0 < u[1, 1] and np.allclose(u[:, [0, 2]], 0.0)


# ----------------------------------------------------------------- consensus


@pytest.mark.parametrize("law", ["normalised", "paper"])
def test_complete_graph_consensus_equals_the_double_sum_of_eq6(law):
    rng = np.random.default_rng(1)
    n = 30
    p, g = rng.normal(0, 20, (n, 3)), rng.normal(0, 20, (n, 3))
    params = LawParams(law=law)
    graph = neighbour_graph(p, params)
    u = consensus_term(p, g, params, graph)
    ref = np.zeros((n, 3))
    for i in range(n):
        for j in range(n):
            ref[i] += p[j] - p[i] - (g[j] - g[i])  # delta_ji = g_j - g_i (eq. 5)
    ref *= 35.0 if law == "paper" else 0.6 / n
    assert np.allclose(u, ref, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("topology", ["complete", "knn", "radius"])
def test_consensus_is_zero_at_any_translate_of_the_formation(topology):
    rng = np.random.default_rng(2)
    g = rng.uniform(-30, 30, (25, 3))
    params = LawParams(topology=topology, k_neighbours=4, neighbour_radius_m=25.0)
    p = g + [7.0, -3.0, 2.0]
    assert np.abs(consensus_term(p, g, params, neighbour_graph(p, params))).max() < 1e-12
    # and pulls a displaced vehicle back toward its place
    p[0] += [5.0, 0, 0]
    graph = neighbour_graph(p, params)
    assert consensus_term(p, g, params, graph)[0, 0] < 0
    # matches the dense matrix form u = -k C e
    c = consensus_matrix(graph, params)
    assert np.allclose(consensus_term(p, g, params, graph), -0.6 * c @ (p - g), atol=1e-12)


def test_velocity_anchor_and_members():
    rng = np.random.default_rng(4)
    p, v, g = rng.normal(0, 9, (10, 3)), rng.normal(0, 2, (10, 3)), rng.normal(0, 9, (10, 3))
    params = LawParams(k_v=0.5)
    graph = neighbour_graph(p, params)
    assert np.allclose(velocity_term(v, params, graph), 0.5 * (v.mean(axis=0) - v))
    assert np.allclose(anchor_term(p, g, 0.4), 0.4 * (g - p))
    # a vehicle without a goal (unassigned): no consensus, no anchor, NaN goal ignored
    members = np.ones(10, dtype=bool)
    members[3] = False
    g_nan = g.copy()
    g_nan[3] = np.nan
    far = p + np.arange(10)[:, None] * 100.0  # no repulsion anywhere
    u = formation_velocity(far, v, g_nan, LawParams(v_max=math.inf), members=members)
    assert np.all(u[3] == 0.0)
    e = far - g
    keep = members
    expect = 0.6 * (e[keep].mean(axis=0) - e[keep]) + 0.4 * (g[keep] - far[keep])
    assert np.allclose(u[keep], expect, rtol=1e-12, atol=1e-12)


def test_common_saturation_scales_every_vehicle_by_one_factor():
    u = np.array([[8.0, 0, 0], [0, 2.0, 0], [0, 0, 1.0]])
    s = saturate_common(u, 4.0)
    assert np.allclose(s, u / 2.0)
    assert np.linalg.norm(s, axis=1).max() == pytest.approx(4.0)
    assert np.array_equal(saturate_common(u, 10.0), u)
    assert np.array_equal(saturate_common(u, math.inf), u)


def test_setpoints_are_position_plus_t_u_with_velocity_feed_forward():
    p = np.array([[1.0, 2, 3], [4, 5, 6]])
    u = np.array([[1.0, 0, -1], [0, 2, 0]])
    p_d, v_d = setpoints(p, u, 0.1)
    assert np.allclose(p_d, p + 0.1 * u)
    assert np.allclose(v_d, u)


def test_law_params_defaults_and_the_papers_literal_law():
    d = LawParams()
    assert (d.law, d.k_f, d.k_g, d.k_v, d.v_max) == ("normalised", 0.6, 0.4, 0.0, 4.0)
    assert (d.alpha, d.beta, d.r_s, d.T) == (10.0, 1.0, 3.0, 0.1)
    lit = LawParams.paper()
    assert (lit.law, lit.k_p, lit.k_d, lit.k_g, lit.v_max) == ("paper", 35.0, 0.7, 0.0, math.inf)
    assert LawParams.paper(k_g=0.4).k_g == 0.4
    for bad, match in [
        (dict(law="raw"), "unknown law"),
        (dict(k_f=-1.0), "k_f must be finite and >= 0"),
        (dict(T=0.0), "T must be"),
        (dict(topology="ring"), "unknown topology"),
        (dict(k_neighbours=0), "k_neighbours"),
    ]:
        with pytest.raises(LawError, match=match):
            LawParams(**bad)
    assert issubclass(LawError, ValueError)


# ----------------------------------------------------------------- metrics


def test_formation_error_metrics_and_min_separation():
    rng = np.random.default_rng(5)
    g = rng.uniform(-10, 10, (12, 3))
    p = g + [1.0, 2.0, 2.0]  # a pure translation: 3 m off, shape perfect
    assert rms_formation_error(p, g) == pytest.approx(3.0)
    assert shape_error(p, g) == pytest.approx(0.0, abs=1e-12)
    d = np.linalg.norm(g[:, None] - g[None], axis=2)
    assert min_separation(g) == pytest.approx(d[np.triu_indices(12, 1)].min())
    assert min_separation(g[:1]) == math.inf


# ----------------------------------------------------------------- flights


def test_centroid_is_conserved_without_the_anchor():
    a = ground_starts(11)
    a[1] = a[0] + [1.0, 0, 0]  # a close pair: repulsion is active
    sq = goals(FormationSpec(), 20)
    g = assign(a, sq).targets(a, sq)
    params = LawParams(k_g=0.0, k_v=0.3)  # common limit active (|u| up to ~15 m/s)
    run = simulate_ideal(a, g, params, 20.0)
    drift = np.abs(run.p.mean(axis=1) - a.mean(axis=0)).max()
    assert drift < 1e-9
    assert np.linalg.norm(run.u[0], axis=1).max() == pytest.approx(4.0)  # limit binding
    assert shape_error(run.p[-1], g) < 0.02  # and the shape still formed
    assert rms_formation_error(run.p[-1], g) > 25.0  # ... at ground level: nothing climbs


def test_lyapunov_function_of_eq11_never_increases_under_the_papers_law():
    """Eq. 6 with raw sums (k_p = 35, no derivative term, no repulsion, as eqs. 11-12
    analyse), small steps T = 1 ms: V(p) is non-increasing and reaches its floor."""
    a = ground_starts(12)
    sq = goals(FormationSpec(), 20)
    g = assign(a, sq).targets(a, sq)
    params = LawParams.paper(k_d=0.0, alpha=0.0, T=0.001)
    run = simulate_ideal(a, g, params, 0.2)
    v = np.array([lyapunov_eq11(p, g) for p in run.p])
    assert np.all(np.diff(v) <= 1e-9 * v[0])
    floor = 0.5 * 20 * float((a.mean(axis=0) ** 2).sum())  # |centroid|^2 N / 2, conserved
    assert v[0] - floor > 100.0
    assert v[-1] == pytest.approx(floor, rel=1e-9, abs=1e-9)


def test_ideal_tracking_ground_to_square_then_triangle():
    """N = 20 from random ground positions (>= 3 m apart in a 40 m square) to a 5 m
    square at 30 m, then to a triangle, at the design's gains and T = 0.1 s."""
    params = LawParams()
    first, g1, run1, second, g2, run2 = fly_square_then_triangle(0, params)
    err1 = rms_series(run1.p, g1)
    t1 = settle_time(run1.t, err1)
    assert t1 <= 20.0
    speed = np.linalg.norm(run1.u, axis=2).max(axis=1)  # (K,) m/s, fastest vehicle
    assert speed.max() == pytest.approx(4.0)  # the common limit is reached ...
    assert (speed >= 4.0 - 1e-9).sum() * params.T >= 5.0  # ... and binds for seconds
    assert overshoot(run1.p, g1) < 0.2
    t2 = settle_time(run2.t, rms_series(run2.p, g2))
    assert t2 <= 5.0
    assert overshoot(run2.p, g2) < 0.2
    sep = min(path_min_separation(run1.p), path_min_separation(run2.p))
    assert sep >= 3.0
    # the plan said so beforehand: the flight is no closer than the straight lines
    assert sep >= min(first.closest_approach_m, second.closest_approach_m) - 1e-6


@pytest.mark.slow
def test_separation_over_many_random_starts_is_at_least_the_plans():
    """Honest numbers over 20 random starts at the design's gains. Repulsion only
    starts at r_s = 3 m, so it cannot keep every pair at 3 m: where the straight-line
    plan passes closer than 3 m the flight does too, though never closer than the
    plan (measured worst: plan 2.69 m, flight 2.74 m)."""
    params = LawParams()
    seps, plans, settles = [], [], []
    for seed in range(20):
        first, g1, run1, second, g2, run2 = fly_square_then_triangle(seed, params)
        sep = min(path_min_separation(run1.p), path_min_separation(run2.p))
        plan = min(first.closest_approach_m, second.closest_approach_m)
        seps.append(sep)
        plans.append(plan)
        settles.append(settle_time(run1.t, rms_series(run1.p, g1)))
        assert sep >= min(3.0, plan) - 1e-6
        assert settle_time(run2.t, rms_series(run2.p, g2)) <= 5.0
    assert max(settles) <= 20.0
    assert min(seps) >= 2.7
    assert sum(s >= 3.0 for s in seps) >= 15


@pytest.mark.slow
def test_a_wider_stronger_repulsion_keeps_3m_over_the_same_starts():
    """r_s = 4 m, alpha = 30 m/s (spacing 5 m still clears r_s): every one of the 20
    flights keeps 3 m, with the same settling (measured worst 3.005 m)."""
    params = LawParams(r_s=4.0, alpha=30.0)
    for seed in range(20):
        _, g1, run1, _, g2, run2 = fly_square_then_triangle(seed, params)
        assert min(path_min_separation(run1.p), path_min_separation(run2.p)) >= 3.0
        assert settle_time(run1.t, rms_series(run1.p, g1)) <= 20.0
        assert settle_time(run2.t, rms_series(run2.p, g2)) <= 5.0


def test_prediction_advances_each_report_by_its_age_within_a_bound():
    p = np.array([[0.0, 0.0, 10.0], [5.0, 0.0, 10.0], [9.0, 9.0, 9.0]])
    v = np.array([[1.0, 0.0, 0.0], [0.0, -2.0, 0.5], [np.nan, 0.0, 0.0]])
    age = np.array([0.3, 5.0, np.nan])
    q = predict_positions(p, v, age, 1.0)
    np.testing.assert_allclose(q[0], [0.3, 0.0, 10.0])
    np.testing.assert_allclose(q[1], [5.0, -2.0, 10.5])  # capped at 1 s
    np.testing.assert_allclose(q[2], p[2])  # unknown velocity or age: as reported
    assert (predict_positions(p, v, -age, 1.0)[:2] == p[:2]).all()  # no going back
