"""Decentralised agents: each from its own table gives the vectorised law's u_i."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmgcs.agent import Agent, AgentError
from swarmgcs.control import LawParams, formation_velocity


def _swarm(seed: int, n: int = 24):
    """Positions (m ENU, some pairs inside r_s), velocities (m/s), goals (m), members."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-15, 15, (n, 3))
    p[1] = p[0] + [1.2, 0.4, -0.3]  # inside r_s = 3 m
    p[7] = p[6] + [0.0, 2.5, 0.0]
    v = rng.normal(0, 1.5, (n, 3))
    g = rng.uniform(-20, 20, (n, 3)) + [0, 0, 30]
    members = np.ones(n, dtype=bool)
    members[[4, 11]] = False  # unassigned (M < N): they only repel
    return p, v, g, members


def _agents(ids, p, v, g, members, params, t=10.0):
    """One agent per vehicle, each fed every vehicle's state (a full table)."""
    goals = {int(ids[k]): g[k] for k in range(len(ids)) if members[k]}
    agents = []
    for vid in ids:
        ag = Agent(int(vid), params, max_age_s=1.0)
        ag.set_goals(goals)
        for k, other in enumerate(ids):
            ag.receive(int(other), p[k], v[k], t - 0.05)
        agents.append(ag)
    return agents


@pytest.mark.parametrize("topology", ["complete", "knn", "radius"])
@pytest.mark.parametrize(
    "params_kw",
    [
        dict(),  # the default: common limit binding (|u| up to ~25 m/s before it)
        dict(v_max=math.inf, k_v=0.4),
        dict(law="paper", k_p=0.05, k_d=0.02, k_g=0.3, v_max=6.0),
    ],
)
def test_agents_with_full_tables_give_the_vectorised_u(topology, params_kw):
    p, v, g, members = _swarm(1)
    params = LawParams(topology=topology, k_neighbours=5, neighbour_radius_m=18.0, **params_kw)
    ids = np.arange(1, len(p) + 1) * 3  # vehicle ids, ascending like the runner's rows
    u_vec = formation_velocity(p, v, g, params, members=members)
    agents = _agents(ids, p, v, g, members, params)
    u_agents = np.array([ag.command(10.0) for ag in agents])
    scale = max(1.0, float(np.abs(u_vec).max()))
    assert np.abs(u_agents - u_vec).max() <= 1e-12 * scale
    assert np.abs(u_vec).max() > 0.5  # a real command, not all zeros
    if math.isfinite(params.v_max):
        assert np.linalg.norm(u_agents, axis=1).max() <= params.v_max + 1e-12


def test_raw_commands_differ_between_topologies():
    """The topologies really select different neighbours (so the test above can fail)."""
    p, v, g, members = _swarm(2)
    ids = np.arange(len(p))
    raw = {}
    for topology in ("complete", "knn", "radius"):
        params = LawParams(topology=topology, k_neighbours=3, neighbour_radius_m=12.0)
        ag = _agents(ids, p, v, g, members, params)[5]
        raw[topology] = ag.raw_command(10.0)
    assert np.linalg.norm(raw["complete"] - raw["knn"]) > 0.1
    assert np.linalg.norm(raw["complete"] - raw["radius"]) > 0.1


def test_coincident_vehicles_are_split_by_id_like_the_vectorised_tie_break():
    p = np.array([[0.0, 0, 30], [0.0, 0, 30], [20.0, 0, 30]])
    v = np.zeros((3, 3))
    g = p.copy()
    params = LawParams(k_f=0.0, k_g=0.0)
    agents = _agents([7, 9, 12], p, v, g, np.ones(3, bool), params)
    u = np.array([ag.command(10.0) for ag in agents])
    assert np.allclose(u, formation_velocity(p, v, g, params), atol=1e-12)
    assert u[0, 0] > 0 > u[1, 0]  # the lower id goes toward +x


def test_stale_entries_are_dropped_and_ages_are_kept():
    params = LawParams()
    ag = Agent(1, params, max_age_s=0.5)
    ag.set_goals({1: [0, 0, 30], 2: [5, 0, 30]})
    ag.receive(1, [0, 0, 0], [0, 0, 0], t=10.0)
    ag.receive(2, [5, 0, 0], [0, 0, 0], t=9.0)
    assert ag.ages(10.2) == pytest.approx({1: 0.2, 2: 1.2})
    ag.prune(10.2)
    assert ag.known() == [1]  # vehicle 2 is 1.2 s old > 0.5 s
    u = ag.command(10.2)
    assert u is not None and u[2] > 0  # alone, it still climbs toward its goal
    assert ag.command(11.0) is None  # its own state is stale: it cannot place itself
    # an older message never replaces a newer one
    ag.receive(1, [1, 1, 1], [0, 0, 0], t=12.0)
    ag.receive(1, [9, 9, 9], [0, 0, 0], t=11.5)
    assert ag.table_arrays()[1][0].tolist() == [1.0, 1.0, 1.0]


def test_partial_table_keeps_the_speed_limit_and_setpoint_is_p_plus_t_u():
    p, v, g, _ = _swarm(3)
    params = LawParams()
    ag = Agent(0, params)
    ag.set_goals({k: g[k] for k in range(len(p))})
    for k in range(0, len(p), 3):  # hears only a third of the swarm
        ag.receive(k, p[k], v[k], 1.0)
    u = ag.command(1.0)
    assert u is not None and np.linalg.norm(u) <= params.v_max + 1e-12
    p_d, v_d = ag.setpoint(1.0)
    assert np.allclose(p_d, p[0] + params.T * u) and np.allclose(v_d, u)


def test_bad_input():
    with pytest.raises(AgentError, match="max_age_s"):
        Agent(1, max_age_s=0.0)
    ag = Agent(1)
    with pytest.raises(AgentError, match="3 finite numbers"):
        ag.receive(2, [0, 0], [0, 0, 0], 0.0)
    with pytest.raises(AgentError, match="goal of vehicle 3"):
        ag.set_goals({3: [0, np.nan, 0]})
