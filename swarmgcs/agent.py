"""One decentralised agent: its own neighbour table -> its own command u_i.

This is the paper's decentralised controller (Fig. 1): each vehicle's agent knows
only what it has received, the positions and velocities of the others (local ENU
m, m/s) with the time each was measured, and the formation's assigned goals.
From that table alone it computes its own u_i of the formation law
(:mod:`swarmgcs.control`), so the same code can later run on a companion computer
per vehicle. The runner evaluates all agents at once with
:func:`swarmgcs.control.formation_velocity`; a test checks both give the same u_i.

The agent's own u_i is written the decentralised way, one neighbour at a time:
sum_j (p_j - p_i - delta_ji) with delta_ji = g_j - g_i, the velocity sum, the
anchor, and one Morse push per vehicle within r_s (tie-break at r = 0 by vehicle
id: the lower id goes toward +x, as the vectorised law does by row).

The common speed limit s = min(1, v_max / max_j |u_j|) is swarm-wide. An agent
cannot ask the others for their u_j, but it can compute them: it holds the same
table they use (on a complete graph with full reception, exactly), so it
evaluates the law for every vehicle in its table (vectorised, from its table
only) and takes the factor from the largest. With a complete table this is the
swarm's own factor; with a partial one it is the largest the agent knows of,
which still keeps |u_i| <= v_max because the agent counts itself.

Staleness: entries older than ``max_age_s`` (by their measurement time) are
dropped before every command; without a fresh entry of its own the agent
returns None (it cannot place itself, so the caller must hold).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from swarmgcs import control
from swarmgcs.control import LawParams


class AgentError(ValueError):
    """Bad input to an agent (shapes, non-finite values, ages)."""


def _vec3(name: str, x: object) -> np.ndarray:
    arr = np.asarray(x, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise AgentError(f"{name} must be 3 finite numbers (ENU), got {x!r}")
    return arr


@dataclass(frozen=True)
class Entry:
    """What an agent last received from one vehicle."""

    position: np.ndarray
    """(3,) m, local ENU."""
    velocity: np.ndarray
    """(3,) m/s, local ENU."""
    t: float
    """s: when the position was measured (the caller's clock)."""


class Agent:
    """The formation controller of one vehicle, fed only by what it receives."""

    def __init__(
        self, vehicle_id: int, params: LawParams | None = None, *, max_age_s: float = 1.0
    ) -> None:
        if not max_age_s > 0.0:
            raise AgentError(f"max_age_s must be > 0, got {max_age_s!r}")
        self.vehicle_id = int(vehicle_id)
        self.params = LawParams() if params is None else params
        self.max_age_s = float(max_age_s)
        self._table: dict[int, Entry] = {}
        self._goals: dict[int, np.ndarray] = {}

    # ---------------------------------------------------------------- inputs

    def set_goals(self, goals: Mapping[int, object]) -> None:
        """The formation: assigned absolute goal ((3,) m ENU) of each vehicle id.

        Vehicles without a goal (unassigned) still repel but take no part in the
        consensus; an agent without a goal of its own only avoids the others.
        """
        self._goals = {int(k): _vec3(f"goal of vehicle {k}", g) for k, g in goals.items()}

    def receive(self, vehicle_id: int, position: object, velocity: object, t: float) -> None:
        """Store a vehicle's position (m ENU) and velocity (m/s ENU) measured at time t (s).

        An older measurement than the one held is ignored (out-of-order delivery).
        """
        vid = int(vehicle_id)
        old = self._table.get(vid)
        if old is not None and t < old.t:
            return
        self._table[vid] = Entry(_vec3("position", position), _vec3("velocity", velocity), float(t))

    def forget(self, vehicle_id: int) -> None:
        """Drop a vehicle from the table (e.g. it landed or was lost)."""
        self._table.pop(int(vehicle_id), None)

    # ---------------------------------------------------------------- table

    def prune(self, t: float) -> None:
        """Drop entries measured more than max_age_s before t (s)."""
        cutoff = t - self.max_age_s
        self._table = {k: e for k, e in self._table.items() if e.t >= cutoff}

    def ages(self, t: float) -> dict[int, float]:
        """s: age of every entry at time t, by vehicle id."""
        return {k: t - e.t for k, e in self._table.items()}

    def known(self) -> list[int]:
        """Vehicle ids in the table, ascending."""
        return sorted(self._table)

    def table_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(ids (K,), positions (K, 3) m ENU, velocities (K, 3) m/s, goals (K, 3) m ENU
        (NaN rows where a vehicle has no goal), members (K,) bool), ids ascending."""
        ids = np.array(self.known(), dtype=int)
        pos = np.array([self._table[i].position for i in ids]).reshape(-1, 3)
        vel = np.array([self._table[i].velocity for i in ids]).reshape(-1, 3)
        mem = np.array([i in self._goals for i in ids], dtype=bool)
        gl = np.full((ids.size, 3), np.nan)
        for k, i in enumerate(ids):
            if mem[k]:
                gl[k] = self._goals[int(i)]
        return ids, pos, vel, gl, mem

    # ---------------------------------------------------------------- law

    def _neighbours(self, me: int, ids: np.ndarray, pos: np.ndarray, mem: np.ndarray) -> list[int]:
        """Row indices of this agent's consensus neighbours (members other than itself)."""
        prm = self.params
        others = [k for k in range(ids.size) if k != me and mem[k]]
        if prm.topology == "complete" or not others:
            return others
        d = np.sqrt(((pos[others] - pos[me]) ** 2).sum(axis=1))
        if prm.topology == "knn":
            order = np.argsort(d, kind="stable")[: prm.k_neighbours]
            return [others[k] for k in order]
        return [others[k] for k in np.flatnonzero(d <= prm.neighbour_radius_m)]

    def raw_command(self, t: float) -> np.ndarray | None:
        """(3,) m/s ENU: this agent's u_i before the common speed factor, or None."""
        self.prune(t)
        if self.vehicle_id not in self._table:
            return None
        ids, pos, vel, gl, mem = self.table_arrays()
        me = int(np.searchsorted(ids, self.vehicle_id))
        return self._own_raw(me, ids, pos, vel, gl, mem)

    def _own_raw(self, me, ids, pos, vel, gl, mem) -> np.ndarray:
        prm = self.params
        p_i, v_i = pos[me], vel[me]
        u = np.zeros(3)
        if mem[me]:
            g_i = gl[me]
            nbrs = self._neighbours(me, ids, pos, mem)
            s_e = np.zeros(3)
            s_v = np.zeros(3)
            for j in nbrs:
                delta_ji = gl[j] - g_i  # desired p_j - p_i (eq. 5)
                s_e += pos[j] - p_i - delta_ji
                s_v += vel[j] - v_i
            if prm.law == "paper":
                u += prm.k_p * s_e + prm.k_d * s_v
            else:
                u += (prm.k_f * s_e + prm.k_v * s_v) / (len(nbrs) + 1)
            u += prm.k_g * (g_i - p_i)
        if prm.alpha > 0.0:
            for j in range(ids.size):
                if j != me:
                    u += control.repulsion_pair(
                        p_i, pos[j], prm.alpha, prm.beta, prm.r_s, i_first=me < j
                    )
        return u

    def command(self, t: float) -> np.ndarray | None:
        """(3,) m/s ENU: this agent's velocity command u_i at time t (s), or None if its
        own state is unknown or stale."""
        self.prune(t)
        if self.vehicle_id not in self._table:
            return None
        ids, pos, vel, gl, mem = self.table_arrays()
        me = int(np.searchsorted(ids, self.vehicle_id))
        u_i = self._own_raw(me, ids, pos, vel, gl, mem)
        prm = self.params
        if not np.isfinite(prm.v_max):
            return u_i
        # the swarm-wide factor, from everyone's u_j as this agent can compute them
        u_all = control.raw_velocity(pos, vel, gl, prm, members=mem)
        u_all[me] = u_i
        return u_i * control.common_factor(u_all, prm.v_max)

    def setpoint(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(p_d (3,) m ENU, v_d (3,) m/s ENU) to stream at time t (eq. 20), or None."""
        u = self.command(t)
        if u is None:
            return None
        p_i = self._table[self.vehicle_id].position
        return p_i + self.params.T * u, u
