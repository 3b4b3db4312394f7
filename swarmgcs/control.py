"""The decentralised formation law (paper eqs. 6, 15-20), as pure functions on arrays.

Everything is local ENU metres (x east, y north, z up), one row per vehicle:
positions p (N, 3) m, velocities v (N, 3) m/s, assigned absolute goals g (N, 3) m.
Nothing here holds state or does I/O; the runner evaluates all agents at once with
:func:`formation_velocity`, and :class:`swarmgcs.agent.Agent` evaluates one agent
from its own neighbour table with the same law (a test checks they agree).

With e_i = p_i - g_i and delta_ji = g_j - g_i (eq. 5: p_j - p_i -> delta_ji), the
consensus sum of eq. 6 is sum_j (p_j - p_i - delta_ji) = sum_j (e_j - e_i). The law:

    u_i = s * (u_f,i + u_v,i + u_g,i + u_r,i)

``law = "normalised"`` (default, design.md section 3)
    u_f,i = k_f (mean_{j in N[i]} e_j - e_i),  u_v,i = k_v (mean_{j in N[i]} v_j - v_i)
    the mean over the closed neighbourhood N[i] (the neighbours and i itself, so
    the complete graph divides by N, as design.md writes (k_f/N) sum_j): eq. 15 with
    k_p = k_f/N, k_d = k_v/N, whose loop gain no longer grows with N.
``law = "paper"`` (eq. 15 as printed)
    u_f,i = k_p sum_{j in N(i)} (e_j - e_i),  u_v,i = k_d sum_{j in N(i)} (v_j - v_i)
    with k_p = 35, k_d = 0.7: loop gain k_p N = 700 1/s at N = 20.

u_g,i = k_g (g_i - p_i) anchors the swarm to its absolute goals (consensus alone
conserves the centroid, so it never climbs to 30 m); u_r,i is the vector Morse
repulsion (eq. 16-17, :func:`repulsion`); s = min(1, v_max / max_j |u_j|) is one
common speed factor for the whole swarm (:func:`saturate_common`), so every
vehicle slows by the same factor and the paths stay those of the unsaturated law.
The runner then streams p_d = p + T u (eq. 20) with the velocity feed-forward
v_d = u (:func:`setpoints`).

Topologies (the consensus neighbours N(i)): ``complete`` (default; O(N) through the
sum identity sum_j (e_j - e_i) = N (mean e - e_i)), ``knn`` (the k nearest),
``radius`` (all within a radius), both found with ``scipy.spatial.cKDTree``.
Repulsion always acts between every two vehicles within r_s, whatever the
topology: a vehicle that close is a hazard, not a choice of neighbour.

Vehicles without a goal (``members`` False: unassigned, eq. 3) take no part in the
consensus and get no anchor, but they still repel and are repelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

LAWS = ("normalised", "paper")
"""``normalised``: sums divided by the neighbourhood size (default); ``paper``: raw sums."""
TOPOLOGIES = ("complete", "knn", "radius")
"""Consensus neighbour graphs."""
TIE_BREAK_DIRECTION = np.array([1.0, 0.0, 0.0])
"""Unit vector (ENU) along which two coincident vehicles are pushed apart: the lower
row index toward +x, the higher toward -x, so the pair still cancels."""
_COINCIDENT_M = 1e-9
"""m: pairs closer than this use the tie-break direction."""


class LawError(ValueError):
    """Bad formation-law parameters or array shapes."""


def _nonneg(name: str, x: float) -> float:
    x = float(x)
    if not (math.isfinite(x) and x >= 0.0):
        raise LawError(f"law parameter {name} must be finite and >= 0, got {x!r}")
    return x


def _positive(name: str, x: float, allow_inf: bool = False) -> float:
    x = float(x)
    if not (x > 0.0 and (allow_inf or math.isfinite(x))):
        raise LawError(f"law parameter {name} must be {'' if allow_inf else 'finite and '}> 0, "
                       f"got {x!r}")
    return x


@dataclass(frozen=True)
class LawParams:
    """Gains and settings of the formation law (defaults: design.md section 3)."""

    law: str = "normalised"
    """``normalised`` (sums divided by the neighbourhood size) or ``paper`` (eq. 15 raw sums)."""
    k_f: float = 0.6
    """1/s, ``normalised``: consensus gain on mean_j e_j - e_i."""
    k_g: float | None = None
    """1/s: anchor gain toward the assigned absolute goal. None: the law's default,
    0.4 for ``normalised``, 0 for ``paper`` (the paper has no anchor)."""
    k_v: float = 0.0
    """dimensionless, ``normalised``: velocity-consensus gain on mean_j v_j - v_i."""
    k_p: float = 35.0
    """1/s, ``paper``: consensus gain on the raw sum (eq. 6, 15)."""
    k_d: float = 0.7
    """dimensionless, ``paper``: velocity gain on the raw sum (eq. 15)."""
    v_max: float | None = None
    """m/s: common speed limit, s = min(1, v_max / max_j |u_j|); inf for none. None:
    the law's default, 4 m/s for ``normalised``, inf for ``paper`` (printed unsaturated)."""
    alpha: float = 10.0
    """m/s: repulsion gain (eq. 16); 0 switches repulsion off."""
    beta: float = 1.0
    """1/m: repulsion exponent scale (eq. 16)."""
    r_s: float = 3.0
    """m: safety radius; repulsion acts between vehicles closer than this (eq. 16)."""
    T: float = 0.1
    """s: sampling period of the law and of the setpoint stream (eq. 20)."""
    topology: str = "complete"
    """Consensus graph: ``complete``, ``knn`` or ``radius``."""
    k_neighbours: int = 6
    """``knn``: number of nearest neighbours (excluding the vehicle itself)."""
    neighbour_radius_m: float = 20.0
    """m, ``radius``: consensus neighbours are the vehicles within this distance."""

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise LawError(f"unknown law {self.law!r}; expected one of {LAWS}")
        if self.topology not in TOPOLOGIES:
            raise LawError(f"unknown topology {self.topology!r}; expected one of {TOPOLOGIES}")
        paper = self.law == "paper"
        set_ = object.__setattr__
        k_g = (0.0 if paper else 0.4) if self.k_g is None else self.k_g
        v_max = (math.inf if paper else 4.0) if self.v_max is None else self.v_max
        for name in ("k_f", "k_v", "k_p", "k_d", "alpha"):
            set_(self, name, _nonneg(name, getattr(self, name)))
        set_(self, "k_g", _nonneg("k_g", k_g))
        set_(self, "v_max", _positive("v_max", v_max, allow_inf=True))
        for name in ("beta", "r_s", "T", "neighbour_radius_m"):
            set_(self, name, _positive(name, getattr(self, name)))
        k = self.k_neighbours
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
            raise LawError(f"law parameter k_neighbours must be a positive integer, got {k!r}")
        set_(self, "k_neighbours", int(k))

    @classmethod
    def paper(cls, **overrides: object) -> LawParams:
        """The paper's literal law: raw sums, k_p = 35, k_d = 0.7, no anchor, no limit."""
        return cls(law="paper", **overrides)  # type: ignore[arg-type]

    def with_(self, **changes: object) -> LawParams:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)  # type: ignore[arg-type]

    @property
    def position_gain(self) -> float:
        """The consensus gain in use: k_f (normalised, 1/s) or k_p (paper, 1/s)."""
        return self.k_p if self.law == "paper" else self.k_f

    @property
    def velocity_gain(self) -> float:
        """The velocity-consensus gain in use: k_v (normalised) or k_d (paper)."""
        return self.k_d if self.law == "paper" else self.k_v


# --------------------------------------------------------------------------- graph


@dataclass(frozen=True)
class Graph:
    """The consensus neighbour graph of one tick (rows are vehicles)."""

    topology: str
    """``complete``, ``knn`` or ``radius``."""
    members: np.ndarray
    """(N,) bool: vehicles that take part in the consensus (have a goal)."""
    counts: np.ndarray
    """(N,) int: number of consensus neighbours of each vehicle, itself excluded (0 if not
    a member)."""
    neighbours: np.ndarray | None = None
    """``knn``: (N, k) int row indices of each member's neighbours (non-member rows unused)."""
    pairs: np.ndarray | None = None
    """``radius``: (P, 2) int undirected member pairs (i < j) within the radius."""


def _members(n: int, members: np.ndarray | None) -> np.ndarray:
    if members is None:
        return np.ones(n, dtype=bool)
    m = np.asarray(members, dtype=bool)
    if m.shape != (n,):
        raise LawError(f"members must be an (N,) bool array with N={n}, got {m.shape}")
    return m


def neighbour_graph(
    p: np.ndarray, params: LawParams, members: np.ndarray | None = None
) -> Graph:
    """The consensus graph of positions p (N, 3) m ENU under ``params.topology``."""
    n = p.shape[0]
    mem = _members(n, members)
    rows = np.flatnonzero(mem)
    m = rows.size
    counts = np.zeros(n, dtype=int)
    if params.topology == "complete" or m <= 1:
        counts[rows] = max(m - 1, 0)
        return Graph("complete", mem, counts)
    if params.topology == "knn":
        k = min(params.k_neighbours, m - 1)
        tree = cKDTree(p[rows])
        _, idx = tree.query(p[rows], k=k + 1)
        idx = np.asarray(idx).reshape(m, k + 1)
        # drop each member itself (normally column 0; robust to coincident points)
        local = np.arange(m)[:, None]
        is_self = idx == local
        has_self = is_self.any(axis=1)
        keep = ~is_self
        keep[~has_self, -1] = False  # self not among the k+1: drop the farthest
        nb_local = idx[keep].reshape(m, k)
        neighbours = np.zeros((n, k), dtype=int)
        neighbours[rows] = rows[nb_local]
        counts[rows] = k
        return Graph("knn", mem, counts, neighbours=neighbours)
    tree = cKDTree(p[rows])
    pl = tree.query_pairs(params.neighbour_radius_m, output_type="ndarray")
    pairs = rows[pl] if pl.size else np.zeros((0, 2), dtype=int)
    counts += np.bincount(pairs[:, 0], minlength=n) + np.bincount(pairs[:, 1], minlength=n)
    return Graph("radius", mem, counts, pairs=pairs)


def _bincount3(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(N, 3) sums of the (P, 3) ``values`` rows into rows ``index``."""
    out = np.empty((n, 3))
    for c in range(3):
        out[:, c] = np.bincount(index, weights=values[:, c], minlength=n)
    return out


def neighbour_sum(x: np.ndarray, graph: Graph) -> np.ndarray:
    """(N, 3) sum_{j in N(i)} (x_j - x_i) over the graph (zero rows for non-members)."""
    n = x.shape[0]
    mem = graph.members
    if graph.topology == "complete":
        xm = np.where(mem[:, None], x, 0.0)
        total = xm.sum(axis=0)
        m = int(mem.sum())
        return np.where(mem[:, None], total - m * xm, 0.0)
    if graph.topology == "knn":
        assert graph.neighbours is not None
        k = graph.neighbours.shape[1]
        s = x[graph.neighbours].sum(axis=1) - k * x
        return np.where(mem[:, None], s, 0.0)
    assert graph.pairs is not None
    i, j = graph.pairs[:, 0], graph.pairs[:, 1]
    d = x[j] - x[i]
    return _bincount3(i, d, n) - _bincount3(j, d, n)


def laplacian(graph: Graph) -> np.ndarray:
    """(N, N) dense graph Laplacian L (D - A) with sum_j (x_j - x_i) = -(L x)_i; analysis only."""
    n = graph.members.size
    lap = np.zeros((n, n))
    mem = np.flatnonzero(graph.members)
    if graph.topology == "complete":
        lap[np.ix_(mem, mem)] = -1.0
    elif graph.topology == "knn":
        assert graph.neighbours is not None
        for i in mem:
            lap[i, graph.neighbours[i]] -= 1.0
    else:
        assert graph.pairs is not None
        lap[graph.pairs[:, 0], graph.pairs[:, 1]] = -1.0
        lap[graph.pairs[:, 1], graph.pairs[:, 0]] = -1.0
    np.fill_diagonal(lap, 0.0)
    lap[np.diag_indices(n)] = -lap.sum(axis=1)
    return lap


def consensus_matrix(graph: Graph, params: LawParams) -> np.ndarray:
    """(N, N) C with consensus term u_f = -k C e: L/(counts+1) normalised, L for ``paper``."""
    lap = laplacian(graph)
    if params.law == "paper":
        return lap
    return lap / (graph.counts + 1)[:, None]


# --------------------------------------------------------------------------- terms


def _check(name: str, x: np.ndarray, n: int | None = None) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3 or (n is not None and arr.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(N, 3)"
        raise LawError(f"{name} must be a {want} array, got {arr.shape}")
    return arr


def _scale(graph: Graph, gain: float, params: LawParams) -> np.ndarray | float:
    """Gain per vehicle: gain / (counts + 1) for ``normalised``, gain for ``paper``."""
    if params.law == "paper":
        return gain
    return gain / (graph.counts + 1.0)[:, None]


def consensus_term(
    p: np.ndarray, goals: np.ndarray, params: LawParams, graph: Graph
) -> np.ndarray:
    """(N, 3) m/s u_f from positions p and assigned goals (both (N, 3) m ENU), eq. 6."""
    e = np.where(graph.members[:, None], p - np.where(graph.members[:, None], goals, 0.0), 0.0)
    return _scale(graph, params.position_gain, params) * neighbour_sum(e, graph)


def velocity_term(v: np.ndarray, params: LawParams, graph: Graph) -> np.ndarray:
    """(N, 3) m/s u_v from velocities v ((N, 3) m/s ENU), the derivative part of eq. 15."""
    gain = params.velocity_gain
    if gain == 0.0:
        return np.zeros_like(v)
    return _scale(graph, gain, params) * neighbour_sum(v, graph)


def anchor_term(
    p: np.ndarray, goals: np.ndarray, k_g: float, members: np.ndarray | None = None
) -> np.ndarray:
    """(N, 3) m/s u_g = k_g (g_i - p_i) toward the assigned absolute goal (p, goals m ENU)."""
    mem = _members(p.shape[0], members)
    return np.where(mem[:, None], k_g * (np.where(mem[:, None], goals, 0.0) - p), 0.0)


def repulsion_magnitude(r: np.ndarray, alpha: float, beta: float, r_s: float) -> np.ndarray:
    """m/s, eq. 16: alpha (exp(-beta r) - exp(-beta r_s)) for r <= r_s, else 0 (r in m)."""
    r = np.asarray(r, dtype=float)
    mag = alpha * (np.exp(-beta * r) - math.exp(-beta * r_s))
    return np.where(r <= r_s, np.maximum(mag, 0.0), 0.0)


def repulsion_pair(
    p_i: np.ndarray, p_j: np.ndarray, alpha: float, beta: float, r_s: float, i_first: bool
) -> np.ndarray:
    """(3,) m/s: the push on vehicle i from vehicle j (positions (3,) m ENU).

    ``i_first``: i has the lower row index (vehicle id), which fixes the tie-break
    direction when the two coincide. The one-pair reference of :func:`repulsion`.
    """
    diff = np.asarray(p_i, dtype=float) - np.asarray(p_j, dtype=float)
    r = float(np.sqrt(diff @ diff))
    if r > r_s:
        return np.zeros(3)
    mag = float(repulsion_magnitude(np.array(r), alpha, beta, r_s))
    if r < _COINCIDENT_M:
        direction = TIE_BREAK_DIRECTION if i_first else -TIE_BREAK_DIRECTION
    else:
        direction = diff / r
    return mag * direction


def repulsion(p: np.ndarray, alpha: float, beta: float, r_s: float) -> np.ndarray:
    """(N, 3) m/s u_r (eq. 16-17, vector form) from positions p (N, 3) m ENU.

    u_ij = alpha (exp(-beta r) - exp(-beta r_s)) (p_i - p_j) / r for r = |p_i - p_j| <= r_s:
    zero at r_s, at most alpha (1 - exp(-beta r_s)) per pair, and u_ji = -u_ij. Pairs
    come from a KD-tree, so the cost grows with the number of close pairs, not N^2.
    """
    n = p.shape[0]
    if alpha == 0.0 or n < 2:
        return np.zeros((n, 3))
    pairs = cKDTree(p).query_pairs(r_s, output_type="ndarray")
    if pairs.size == 0:
        return np.zeros((n, 3))
    i, j = pairs[:, 0], pairs[:, 1]
    diff = p[i] - p[j]
    r = np.sqrt((diff * diff).sum(axis=1))
    mag = repulsion_magnitude(r, alpha, beta, r_s)
    close = r < _COINCIDENT_M
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = diff / r[:, None]
    # query_pairs gives i < j: the lower index goes toward +TIE_BREAK_DIRECTION
    direction[close] = TIE_BREAK_DIRECTION
    f = mag[:, None] * direction
    return _bincount3(i, f, n) - _bincount3(j, f, n)


def common_factor(u: np.ndarray, v_max: float) -> float:
    """s = min(1, v_max / max_j |u_j|) for the (N, 3) m/s commands u (1 when all are zero)."""
    if not math.isfinite(v_max) or u.size == 0:
        return 1.0
    top = float(np.sqrt((u * u).sum(axis=1)).max())
    return 1.0 if top <= v_max else v_max / top


def saturate_common(u: np.ndarray, v_max: float) -> np.ndarray:
    """(N, 3) m/s: u scaled by one common factor so that max_j |u_j| <= v_max."""
    return u * common_factor(u, v_max)


def raw_velocity(
    p: np.ndarray,
    v: np.ndarray,
    goals: np.ndarray,
    params: LawParams,
    *,
    members: np.ndarray | None = None,
    graph: Graph | None = None,
) -> np.ndarray:
    """(N, 3) m/s: the law before the common saturation, u_f + u_v + u_g + u_r."""
    p = _check("positions", p)
    n = p.shape[0]
    v = _check("velocities", v, n)
    goals = _check("goals", goals, n)
    if graph is None:
        graph = neighbour_graph(p, params, members)
    u = consensus_term(p, goals, params, graph)
    u += velocity_term(v, params, graph)
    if params.k_g:
        u += anchor_term(p, goals, params.k_g, graph.members)
    u += repulsion(p, params.alpha, params.beta, params.r_s)
    return u


def formation_velocity(
    p: np.ndarray,
    v: np.ndarray,
    goals: np.ndarray,
    params: LawParams,
    *,
    members: np.ndarray | None = None,
    graph: Graph | None = None,
    push: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 3) m/s ENU velocity command u of every agent (eq. 18, with the common limit).

    p: (N, 3) m ENU positions; v: (N, 3) m/s ENU velocities; goals: (N, 3) m ENU
    assigned absolute goals (rows of non-members are ignored and may be NaN);
    members: (N,) bool, vehicles with a goal (default all); push: (N, 3) m/s more
    repulsion added before the common limit (lost vehicles' keep-outs, swarmgcs.obstacles).
    """
    u = raw_velocity(p, v, goals, params, members=members, graph=graph)
    if push is not None:
        u = u + push
    return saturate_common(u, params.v_max)


def predict_positions(
    p: np.ndarray, v: np.ndarray, age: np.ndarray, max_age: float
) -> np.ndarray:
    """(N, 3) m: each position advanced by its velocity (N, 3) m/s for the age (N,) s of
    its report, at most ``max_age`` s (NaN or negative ages: not advanced). The paper
    assumes perfect, synchronous state; a radio delivers it late and lossy."""
    a = np.nan_to_num(np.asarray(age, dtype=float), nan=0.0)
    a = np.clip(a, 0.0, max_age)
    step = np.nan_to_num(np.asarray(v, dtype=float), nan=0.0) * a[:, None]
    return np.asarray(p, dtype=float) + step


def setpoints(p: np.ndarray, u: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """(p_d (N, 3) m ENU, v_d (N, 3) m/s ENU): p_d = p + T u (eq. 20), v_d = u (feed-forward)."""
    p = np.asarray(p, dtype=float)
    u = np.asarray(u, dtype=float)
    return p + T * u, u.copy()


# --------------------------------------------------------------------------- metrics


def rms_formation_error(
    p: np.ndarray, goals: np.ndarray, members: np.ndarray | None = None
) -> float:
    """m: sqrt(mean_i |p_i - g_i|^2) over members, against the assigned absolute goals."""
    mem = _members(p.shape[0], members)
    if not mem.any():
        return 0.0
    e = p[mem] - goals[mem]
    return float(np.sqrt((e * e).sum(axis=1).mean()))


def shape_error(p: np.ndarray, goals: np.ndarray, members: np.ndarray | None = None) -> float:
    """m: the RMS formation error after removing the mean offset (shape only)."""
    mem = _members(p.shape[0], members)
    if not mem.any():
        return 0.0
    e = p[mem] - goals[mem]
    e = e - e.mean(axis=0)
    return float(np.sqrt((e * e).sum(axis=1).mean()))


def min_separation(p: np.ndarray) -> float:
    """m: the smallest distance between two of the (N, 3) m positions (inf for N < 2)."""
    p = np.asarray(p, dtype=float)
    if p.shape[0] < 2:
        return math.inf
    d, _ = cKDTree(p).query(p, k=2)
    return float(d[:, 1].min())


def lyapunov_eq11(p: np.ndarray, goals: np.ndarray) -> float:
    """m^2, eq. 11 summed over axes: V = 1/2 |p - b/(k_p N)|^2 with b/(k_p N) = g - mean(g).

    b_i = -k_p sum_j delta_ji = k_p N (g_i - mean g), so the paper's V is half the
    squared distance of p from the formation centred at the origin; with raw sums
    (eq. 6) it never increases (eq. 12).
    """
    q = goals - goals.mean(axis=0)
    d = p - q
    return 0.5 * float((d * d).sum())


# --------------------------------------------------------------------------- simulation


@dataclass(frozen=True)
class IdealRun:
    """A run of the law under ideal tracking (single integrator, eq. 4)."""

    t: np.ndarray
    """(K + 1,) s: sample times."""
    p: np.ndarray
    """(K + 1, N, 3) m ENU: positions at the samples."""
    u: np.ndarray
    """(K, N, 3) m/s ENU: the command flown during each step."""


def simulate_ideal(
    p0: np.ndarray,
    goals: np.ndarray,
    params: LawParams,
    duration_s: float,
    *,
    members: np.ndarray | None = None,
    v0: np.ndarray | None = None,
) -> IdealRun:
    """Ideal tracking: p_{k+1} = p_k + T u_k, u_k the law at (p_k, v_k), v_k = u_{k-1}.

    Each vehicle flies exactly the commanded velocity for one period T (the paper's
    single integrator, eq. 4, sampled); the velocity the law reads is the one flown
    in the last period (v0 at the start, default zero). p0, goals: (N, 3) m ENU.
    """
    p = _check("p0", p0).copy()
    n = p.shape[0]
    goals = _check("goals", goals, n)
    v = np.zeros((n, 3)) if v0 is None else _check("v0", v0, n).copy()
    steps = round(duration_s / params.T)
    ps = np.empty((steps + 1, n, 3))
    us = np.empty((steps, n, 3))
    ps[0] = p
    for k in range(steps):
        u = formation_velocity(p, v, goals, params, members=members)
        p = p + params.T * u
        v = u
        ps[k + 1] = p
        us[k] = u
    return IdealRun(t=params.T * np.arange(steps + 1), p=ps, u=us)
