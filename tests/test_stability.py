"""The sampled closed loop: verdicts, the paper's gains, and agreement with simulation."""

from __future__ import annotations

import numpy as np
import pytest

from swarmgcs.assignment import assign
from swarmgcs.control import (
    LawParams,
    consensus_matrix,
    neighbour_graph,
    shape_error,
    simulate_ideal,
)
from swarmgcs.formations import FormationSpec, goals
from swarmgcs.stability import (
    F450_PD,
    StabilityError,
    StabilityWarning,
    check,
    check_stability,
    discretise_pd,
    require_stable,
    simulate_pd,
)


def _airborne_swarm(seed: int = 0, n: int = 20):
    """n vehicles at 30 m, >= 3 m apart, and their assigned 5 m square goals (m ENU)."""
    rng = np.random.default_rng(seed)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        c = rng.uniform(-20, 20, 2)
        if all(np.hypot(*(c - q)) >= 3.0 for q in pts):
            pts.append(c)
    a = np.column_stack([np.array(pts), np.full(n, 30.0)])
    sq = goals(FormationSpec(), n)
    return a, assign(a, sq).targets(a, sq)


def _full_system_radius(params: LawParams, n: int, T: float, positions=None) -> float:
    """Spectral radius of the whole (2N, 2N) sampled loop of one axis, built directly."""
    if positions is None:
        positions = np.random.default_rng(0).uniform(-30, 30, (n, 3))
    c = consensus_matrix(neighbour_graph(positions, params), params)
    eye = np.eye(n)
    a_u = params.position_gain * c + params.k_g * eye  # u = -a_u p - b_u v
    b_u = params.velocity_gain * c
    phi, gamma = discretise_pd(2.0, 3.0, T)
    big_phi = np.kron(phi, eye)
    big_gamma = np.kron(gamma, eye)
    k = np.block([[eye - T * a_u, -T * b_u], [-a_u, -b_u]])
    return float(np.abs(np.linalg.eigvals(big_phi + big_gamma @ k)).max())


def test_discretisation_matches_a_fine_integration():
    phi, gamma = discretise_pd(2.0, 3.0, 0.1)
    x, w, dt = np.array([1.0, -0.5]), np.array([3.0, 0.7]), 1e-5
    for _ in range(10000):  # RK-free: tiny explicit steps of p'' = kp (pd - p) + kd (vd - v)
        a = 2.0 * (w[0] - x[0]) + 3.0 * (w[1] - x[1])
        x = x + dt * np.array([x[1] + 0.5 * dt * a, a])
    assert np.allclose(phi @ np.array([1.0, -0.5]) + gamma @ w, x, atol=1e-4)


@pytest.mark.parametrize("n", [2, 5, 9])
@pytest.mark.parametrize(
    "params",
    [
        LawParams(k_v=0.5),
        LawParams.paper(k_p=0.2, k_d=0.05, k_g=0.3),
        LawParams(topology="knn", k_neighbours=2, k_v=0.2),
        LawParams(topology="radius", neighbour_radius_m=40.0),
    ],
)
def test_modal_radius_equals_the_full_systems(n, params):
    pos = np.random.default_rng(n).uniform(-30, 30, (n, 3))
    res = check_stability(params, n, T=0.1, positions=pos, pd_gains=((2.0, 3.0),))
    assert res.radius == pytest.approx(_full_system_radius(params, n, 0.1, pos), rel=1e-9)


def test_the_papers_literal_gains_are_refused_at_t_0_1_s():
    res = check_stability(LawParams.paper(), 20, T=0.1)
    assert res.verdict == "diverges"
    assert res.radius > 10.0
    assert "k_p*mu = 700" in res.message
    assert res.max_T_s is not None and 0.005 < res.max_T_s < 0.03
    assert check_stability(LawParams.paper(), 20, T=0.9 * res.max_T_s).verdict == "ok"
    assert check_stability(LawParams.paper(), 20, T=1.5 * res.max_T_s).verdict != "ok"
    assert f"lower T to at most {res.max_T_s:.3g} s" in res.message
    assert "law = 'normalised'" in res.message
    assert not res.ok and not res.warning
    with pytest.raises(StabilityError, match="diverges"):
        require_stable(LawParams.paper(), 20)
    # and the nonlinear law through the same PD agrees: it blows up within seconds
    a, g = _airborne_swarm()
    run = simulate_pd(a, g, LawParams.paper(T=0.1), 10.0)
    assert shape_error(run.p[-1], g) > 1e3


def test_the_papers_literal_law_converges_at_t_1_ms():
    res = check_stability(LawParams.paper(), 20, T=0.001)
    assert res.verdict == "ok", res.message
    assert "centroid neutral" in res.message  # no anchor: the centroid is conserved
    a, g = _airborne_swarm()
    run = simulate_pd(a, g, LawParams.paper(T=0.001), 1.0)
    assert shape_error(run.p[0], g) > 5.0
    assert shape_error(run.p[-1], g) < 1e-6
    # the single integrator p_{k+1} = p_k + T u_k with eq. 6 (k_d = 0) converges too
    ideal = simulate_ideal(a, g, LawParams.paper(T=0.001, k_d=0.0), 0.2)
    assert shape_error(ideal.p[-1], g) < 1e-9
    assert check_stability(LawParams.paper(k_d=0.0), 20, T=0.001, model="ideal").verdict == "ok"


def test_the_papers_derivative_term_needs_a_physical_velocity():
    """In the sampled single integrator the velocity read back is the last command, so
    k_d N = 14 feeds u back with gain 14 per sample: it diverges at any T. Through the
    vehicle's PD the velocity is a state and the same gains are fine (previous test);
    without k_d the PD loop rings (damping 0.03): eq. 15's k_d is needed there."""
    res = check_stability(LawParams.paper(), 20, T=0.001, model="ideal")
    assert res.verdict == "diverges" and "lower k_d" in res.message
    a, g = _airborne_swarm()
    run = simulate_ideal(a, g, LawParams.paper(T=0.001), 0.02)
    assert shape_error(run.p[-1], g) > 1e6
    ring = check_stability(LawParams.paper(k_d=0.0), 20, T=0.001)
    assert ring.verdict == "oscillates" and ring.damping < 0.05


@pytest.mark.parametrize("T", [0.1, 0.2])
def test_the_default_law_is_ok_and_its_gain_does_not_grow_with_n(T):
    radii = []
    for n in (5, 20, 100, 5000):
        res = check(LawParams(T=T), n)
        assert res.verdict == "ok" and res.ok and not res.warning, res.message
        radii.append(res.radius)
    assert np.ptp(radii) < 1e-12
    assert require_stable(LawParams(), 20, T=T).verdict == "ok"


@pytest.mark.slow
def test_the_verdicts_agree_with_flight_through_the_pd():
    """k_f = 20 at T = 0.1 s diverges; the suggested k_f settles cleanly; the check's
    divergence boundary separates decaying from growing flight."""
    params = LawParams(k_f=20.0, k_g=0.4, alpha=0.0, v_max=float("inf"))
    res = check_stability(params, 20, T=0.1)
    assert res.verdict == "diverges" and res.gain_name == "k_f"
    assert f"lower k_f from 20 to at most {res.max_gain:.3g}" in res.message
    lo, hi = res.max_gain, 20.0  # bisect the check's own divergence boundary
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if check_stability(params.with_(k_f=mid), 20).verdict != "diverges" \
            else (lo, mid)
    a, g = _airborne_swarm(1)
    e0 = shape_error(a, g)
    ok = simulate_pd(a, g, params.with_(k_f=0.9 * res.max_gain), 20.0)
    inside = simulate_pd(a, g, params.with_(k_f=0.95 * lo), 60.0)
    outside = simulate_pd(a, g, params.with_(k_f=1.05 * lo), 60.0)
    assert shape_error(ok.p[-1], g) < 1e-3 * e0
    assert shape_error(inside.p[-1], g) < e0
    assert shape_error(outside.p[-1], g) > 10.0 * e0
    # an 'ok' gain (damping >= 0.4) overshoots by at most about 25 % of each
    # vehicle's initial shape error; the default gains (damping 0.82) by about 1 %
    for prm, limit in ((params.with_(k_f=0.9 * res.max_gain), 0.3), (LawParams(alpha=0.0), 0.02)):
        run = simulate_pd(a, g, prm, 30.0)
        e = run.p - g
        e -= e.mean(axis=1, keepdims=True)
        size = np.linalg.norm(e[0], axis=1)
        past = ((e * -(e[0] / size[:, None])).sum(axis=2)).max(axis=0) / size
        assert past.max() <= limit + 1e-6
        assert check_stability(prm, 20).overshoot_fraction <= limit


def test_poor_damping_is_a_warning_when_allowed():
    params = LawParams(k_v=0.9)
    res = check_stability(params, 20, model="ideal")
    assert res.verdict == "oscillates" and res.radius < 1.0
    assert res.ok and res.warning  # it flies, with a warning
    assert "lower k_v" in res.message
    with pytest.raises(StabilityError, match="oscillates"):
        require_stable(params, 20, model="ideal")
    with pytest.warns(StabilityWarning, match="oscillates"):
        require_stable(params, 20, model="ideal", allow_oscillation=True)


def test_other_topologies_need_positions():
    with pytest.raises(StabilityError, match="needs the vehicles' positions"):
        check_stability(LawParams(topology="knn"), 20)
    with pytest.raises(StabilityError, match="unknown model"):
        check_stability(LawParams(), 20, model="rigid")


def test_both_position_loops_are_checked_and_the_worst_decides():
    for params, T in ((LawParams(), 0.2), (LawParams(k_f=20.0), 0.1), (LawParams.paper(), 0.001)):
        both = check_stability(params, 20, T=T)
        alone = [check_stability(params, 20, T=T, pd_gains=(g,)) for g in F450_PD]
        assert both.radius == pytest.approx(max(r.radius for r in alone), rel=1e-12)
        assert both.damping == pytest.approx(min(r.damping for r in alone), rel=1e-12)
    # k_f = 20: the horizontal loop (2/3) diverges, the stiffer vertical one (10/6) rings
    h, v = (check_stability(LawParams(k_f=20.0), 20, pd_gains=(g,)).verdict for g in F450_PD)
    assert (h, v) == ("diverges", "oscillates")


@pytest.mark.parametrize("T", [0.1, 0.2])
def test_velocity_feed_forward_avoids_the_crawl(T):
    """A steady command u streamed as p_d = p + T u alone makes the PD crawl at about
    (kp T / kd) u (0.07 u at T = 0.1 s); with v_d = u the vehicle flies at u, a little
    faster in fact: the held p_d leads by T u / 2 on average, so v = u (1 + kp T / 2 kd)
    (1.033 u at T = 0.1 s)."""
    phi, gamma = discretise_pd(2.0, 3.0, T)
    u = 2.0  # m/s, one axis
    speeds = {}
    for feed_forward in (False, True):
        x = np.zeros(2)  # (p m, v m/s)
        start = None
        for k in range(int(60.0 / T)):
            if k == int(30.0 / T):
                start = x[0]
            x = phi @ x + gamma @ np.array([x[0] + T * u, u if feed_forward else 0.0])
        speeds[feed_forward] = (x[0] - start) / 30.0
    assert speeds[False] == pytest.approx(2.0 * T / 3.0 * u, rel=0.1)
    assert speeds[True] == pytest.approx(u * (1.0 + 2.0 * T / 6.0), rel=0.01)
