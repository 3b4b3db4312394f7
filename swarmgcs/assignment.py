"""Optimal assignment of vehicles to formation goals (paper eqs. 1-3).

:func:`assign` solves the linear assignment problem for one of two costs:

``squared``  (default) sum of squared distances, sum_i |p_i - g_phi(i)|^2. This is
             CAPT (Turpin et al. 2014): for every pair of the optimal assignment
             (a_i - a_j) . (b_i - b_j) >= 0, so along synchronised straight-line
             paths the pair's distance never drops below
             |da| |db| / sqrt(|da|^2 + |db|^2); starts and goals each at least
             2 sqrt(2) R apart therefore keep vehicles of radius R from touching.
``distance`` the paper's eq. 1, sum of distances. Its paths do not cross in the
             plane but, flown synchronously, they can still come close.

by one of two methods (``method``; ``auto`` picks dense up to :data:`DENSE_MAX`
pairs, sparse above):

``dense``    ``scipy.optimize.linear_sum_assignment`` on the full (N, M) cost matrix:
             exact, but O(N^3) in time and N*M doubles in memory (0.64 s at 2,000 and
             4.8 s at 5,000 on the project's machine unloaded, issue 15; 0.7-1.0 s and
             8-14 s of CPU with the whole call, loaded: bench/assignment_scale.py).
``sparse``   a cost graph over each vehicle's k nearest goals, solved exactly on that
             graph by ``scipy.sparse.csgraph.min_weight_full_bipartite_matching``
             (LAPJVsp); see :func:`_sparse` for how the graph is built and grown. It
             is the dense optimum whenever that optimum uses only edges of the graph
             (a vehicle to one of its k nearest goals, in the frame below) and may
             otherwise cost more. Measured on the mission layouts (random ground ->
             grid or circle, grid -> circle), squared cost: onto a grid the dense
             assignment itself from 250 to 2,000 vehicles (loss 4.6e-7 at 5,000),
             onto a circle a loss of at most 2.8e-5 from 500 (1.3e-4 at 250, where
             ``auto`` is dense); at 2,000 the whole call took 0.13-0.47 s of CPU
             against dense's 0.7-1.0 s. A circle of 5,000 defeats it (the optimum
             shifts vehicles some sqrt(N) places along the ring from their nearest
             goals): it falls back to dense, after 2-4 s of CPU spent trying.
             Because CAPT's separation holds pair by pair only at a pair's own
             optimum, the sparse result is repaired until no two vehicles that come
             closer than D / sqrt(2) (D: the smallest separation of the starts and of
             the ends) could swap goals for less: with the squared cost it then keeps
             CAPT's guarantee (starts and goals 2 sqrt(2) R apart -> no contact) even
             where it is not optimal. Anything it cannot settle falls back to dense.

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
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

COSTS = ("squared", "distance")
"""Assignment cost names: sum of squared distances (CAPT, default) or of distances (eq. 1)."""
METHODS = ("auto", "dense", "sparse")
"""Assignment methods: ``auto`` (dense up to DENSE_MAX pairs, else sparse), or either."""
DENSE_MAX = 1000
"""``auto`` solves dense while min(N, M) is at most this, sparse above. Measured
(bench/assignment_scale.py): sparse is faster from about 300 vehicles onto a grid but only
from 1,000-2,000 onto a circle, and dense, exact, takes at most 0.3 s CPU up to 1,000."""
SPARSE_K = 16
"""Goals per vehicle in the sparse graph at first (the nearest, in the candidate frame)."""
SPARSE_K_MAX = 64
"""The most goals per vehicle the sparse graph grows to (see SPARSE_OUTSIDE_FALLBACK)."""
REPAIR_ROUNDS = 8
"""Rounds of the sparse path's CAPT repair (swap edges added) before falling back to dense."""
REPAIR_MAX_FRACTION = 0.01
"""More close pairs worth swapping than this fraction of the vehicles: the sparse result is
far from the optimum (each round only about halves them), so dense at once."""
COST_QUANTUM = 1e-3
"""m^2 (squared) or m (distance): the sparse solver sees each edge's cost, less its row's
least, rounded to max(COST_QUANTUM, COST_QUANTUM_REL * the seed's mean edge cost)
(LAPJVsp's reduction phase crawls on unrounded ties: over a minute at 2,000 vehicles on
a grid, and finer steps cost time); the total is then within N steps of the graph's
optimum (about 1e-8 of it, or N * 1e-3 m^2 when that is more)."""
COST_QUANTUM_REL = 1e-8
"""See COST_QUANTUM."""
SPARSE_K_GROWTH = 4
"""Factor k grows by when the sparse graph is too thin (see SPARSE_OUTSIDE_MAX)."""
SPARSE_OUTSIDE_MAX = 0.01
"""The graph is too thin when more than this fraction of the vehicles need a goal beyond
their k nearest (a seed edge) in its optimum: k grows."""
SPARSE_OUTSIDE_FALLBACK = 0.05
"""At SPARSE_K_MAX, more than this fraction needing a seed edge falls back to dense (the
graph does not fit the layout); fewer are accepted."""
NORMALISE_MIN_RATIO = 0.9
"""The candidate frame is normalised (see _candidate_frame) when the smaller side has at
least this fraction of the larger's points."""
SEED_DENSE_MAX = 4_000_000
"""The most entries of the dense block that seeds the sparse graph's leftovers."""
MAX_SAMPLES = 400
"""The most path-parameter samples closest_approach takes (its search radius grows instead)."""
SPACING_PROBES = 256
"""Vehicles whose nearest-neighbour distance sets the spacing at each sample."""
SAMPLE_SPACINGS = 2.0
"""closest_approach moves the longest path this many median spacings between samples
(fewer samples, a wider search at each: 2 was the fastest of 1-6 at 2,000 on a circle)."""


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
    method: str = "dense"
    """How it was solved: ``dense`` (every pair) or ``sparse`` (the k-nearest graph)."""
    k: int = 0
    """sparse: goals per vehicle in the graph it ended with; 0 when dense."""
    repairs: int = 0
    """sparse: rounds of the CAPT repair that added swap edges (0: none needed)."""
    note: str = ""
    """Why a sparse attempt fell back to dense (empty otherwise)."""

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


def _near_pairs(
    a: np.ndarray, b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Every pair that may come within D of each other on synchronised straight lines.

    a, b: (N, 3) m starts and ends, N >= 2. D is the smallest separation at s = 0 or
    s = 1 (an upper bound on the closest approach). Returns (i, j, distance m, s, D):
    candidate pairs i < j with each one's exact minimum over s in [0, 1]; every pair
    whose minimum is at most D is among them.

    The path parameter is sampled at s_0 = 0 < s_1 < ... < s_K = 1, each gap set by the
    vehicles' median nearest-neighbour spacing h at the sample (gap = SAMPLE_SPACINGS
    h / L, at least 1 / MAX_SAMPLES; L the longest path): long paths through open sky take few
    samples, crowded starts and goals many. A pair's closest point lies in some gap
    [s_k, s_k+1]; the nearer sample is at most half the gap away, and two vehicles move
    apart by at most 2 L per unit of s, so at that sample they are within
    D + L (s_k+1 - s_k). Each sample therefore takes the pairs within D + L times the
    longer of its two gaps, and each candidate's minimum is that of a quadratic in s.
    """
    n = a.shape[0]
    d = b - a
    longest = float(np.sqrt((d * d).sum(1)).max())
    upper = math.inf
    for pts in (a, b):
        dist, _ = cKDTree(pts).query(pts, k=2)
        upper = min(upper, float(dist[:, 1].min()))
    floor = max(upper, 1e-3)
    probes = np.unique(np.linspace(0, n - 1, min(n, SPACING_PROBES)).astype(np.intp))
    keys = []
    s, before = 0.0, 0.0
    while True:
        pts = a + s * d if s else a
        tree = cKDTree(pts)
        if longest > 0.0 and s < 1.0:
            near, _ = tree.query(pts[probes], k=2)
            h = max(float(np.median(near[:, 1])), floor)
            gap = min(max(SAMPLE_SPACINGS * h / longest, 1.0 / MAX_SAMPLES), 1.0 - s)
        else:
            gap = 0.0
        radius = upper + longest * max(before, gap)
        pairs = tree.query_pairs(radius * (1.0 + 1e-12) + 1e-12, output_type="ndarray")
        if pairs.size:
            keys.append(pairs[:, 0].astype(np.int64) * n + pairs[:, 1])
        if gap == 0.0:
            break
        s = 1.0 if gap >= 1.0 - s else s + gap
        before = gap
    if not keys:  # pragma: no cover - the pair that set `upper` is always found
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty, np.zeros(0), np.zeros(0), upper
    key = _unique(np.concatenate(keys))
    i, j = key // n, key % n
    dist, s_min = _segment_pair_min(a, d, i, j)
    return i, j, dist, s_min, upper


def _unique(keys: np.ndarray) -> np.ndarray:
    """Sorted distinct values (np.unique by sorting: numpy 2's hash path took 0.2 s on
    250,000 keys here)."""
    keys = np.sort(keys)
    keep = np.ones(keys.size, dtype=bool)
    keep[1:] = keys[1:] != keys[:-1]
    return keys[keep]


def _closest(i: np.ndarray, j: np.ndarray, dist: np.ndarray, s: np.ndarray) -> Approach:
    if dist.size == 0:  # pragma: no cover - see _near_pairs
        return Approach(math.inf, None, 0.0)
    m = int(np.argmin(dist))
    return Approach(float(dist[m]), (int(i[m]), int(j[m])), float(s[m]))


def closest_approach(starts: np.ndarray, ends: np.ndarray) -> Approach:
    """Closest approach of vehicles moving on synchronised straight lines starts -> ends.

    starts, ends: (N, 3) m ENU; vehicle i is at a_i + s (b_i - a_i) for s in [0, 1].
    Exact: the candidate pairs are all pairs that can come within D of each other,
    D the smallest separation at s = 0 or s = 1 (an upper bound on the answer), found
    at a few samples of s with a search radius that covers the motion between them
    (:func:`_near_pairs`); each candidate's minimum is then the exact minimum of a
    quadratic in s.
    """
    a = _as_points("starts", starts)
    b = _as_points("ends", ends)
    if a.shape != b.shape:
        raise AssignmentError(f"starts {a.shape} and ends {b.shape} differ in shape")
    if a.shape[0] < 2:
        return Approach(math.inf, None, 0.0)
    i, j, dist, s, _upper = _near_pairs(a, b)
    return _closest(i, j, dist, s)


class _FallbackError(Exception):
    """The sparse path gives up; the reason is said in the result's ``note``."""


def _pair_cost(p: np.ndarray, q: np.ndarray, cost: str) -> np.ndarray:
    """Cost of each p -> q (arrays broadcasting to (..., 3), m): m^2 or m."""
    d2 = ((p - q) ** 2).sum(-1)
    return d2 if cost == "squared" else np.sqrt(d2)


def _candidate_frame(rows: np.ndarray, cols: np.ndarray, cost: str) -> np.ndarray:
    """The column points moved into the row points' frame for the k-nearest query.

    With the squared cost and as many rows as columns, moving every goal by one vector
    or scaling all goals about their centroid by one positive factor changes every
    perfect matching's total by the same amount (sum_i a_i . g_phi(i) is all that
    depends on phi), so the optimum is the same. The columns are therefore shifted to
    the rows' centroid and scaled to their RMS radius: a formation laid out 300 m away,
    or larger than the swarm on the ground, then has each vehicle's nearest goals where
    its optimal goal is likely to be. For the paper's distance cost the optimum does
    change, but the same frame is still the better guess (at 2,000 onto a grid: loss
    1.4e-3 in the raw frame). With sides far from equal the columns are used as they
    are. Either way this only chooses the graph's edges, whose costs stay the true ones.
    """
    nr, nc = rows.shape[0], cols.shape[0]
    if min(nr, nc) < NORMALISE_MIN_RATIO * max(nr, nc):
        return cols
    cr, cc = rows.mean(axis=0), cols.mean(axis=0)
    rr = math.sqrt(float(((rows - cr) ** 2).sum(1).mean()))
    rc = math.sqrt(float(((cols - cc) ** 2).sum(1).mean()))
    scale = rr / rc if rr > 0.0 and rc > 0.0 else 1.0
    return cr + (cols - cc) * scale


def _seed(rows: np.ndarray, cols: np.ndarray, cand: np.ndarray, w: np.ndarray, cost: str):
    """(nr,) a column for every row, no two the same: a full matching to put in the graph.

    Greedy over the candidates by rank (each free row proposes its next nearest free
    column; the cheapest proposer takes it), then ``linear_sum_assignment`` on the few
    rows left and the columns still free. It makes the graph always hold a full
    matching, and numbered first it lets scipy's Hopcroft-Karp check find that
    matching in one pass (its depth-first search does not prune dead ends: seconds,
    from 0.02 s, on some 2,000-vehicle graphs without it).
    """
    nr, kk = cand.shape
    nc = cols.shape[0]
    col_of = np.full(nr, -1, dtype=np.intp)
    row_of = np.full(nc, -1, dtype=np.intp)
    for c in range(kk):
        r = np.flatnonzero(col_of < 0)
        if r.size == 0:
            break
        j = cand[r, c]
        free = row_of[j] < 0
        r, j = r[free], j[free]
        if r.size == 0:
            continue
        order = np.lexsort((w[r, c], j))
        r, j = r[order], j[order]
        first = np.ones(r.size, dtype=bool)
        first[1:] = j[1:] != j[:-1]
        col_of[r[first]] = j[first]
        row_of[j[first]] = r[first]
    left = np.flatnonzero(col_of < 0)
    if left.size:
        free_cols = np.flatnonzero(row_of < 0)
        if left.size * free_cols.size > SEED_DENSE_MAX:
            raise _FallbackError(
                f"{left.size} vehicles have none of their {kk} nearest goals to themselves"
            )
        block = _pair_cost(rows[left][:, None, :], cols[free_cols][None, :, :], cost)
        lr, lc = linear_sum_assignment(block)
        col_of[left[lr]] = free_cols[lc]
    return col_of


def _solve_graph(
    rows: np.ndarray,
    cols: np.ndarray,
    edges_r: np.ndarray,
    edges_c: np.ndarray,
    seed: np.ndarray,
    cost: str,
) -> np.ndarray:
    """(nr,) column of each row in the least-cost full matching of the graph (nr <= nc).

    The graph is the edges (edges_r, edges_c) plus the seed's (a full matching), with
    their true costs less each row's least, rounded (COST_QUANTUM; +1: LAPJVsp takes
    no zero weights). Columns are renumbered so that row i's seed is column i.
    """
    nr, nc = rows.shape[0], cols.shape[0]
    r = np.concatenate([edges_r, np.arange(nr)]).astype(np.int64)
    c = np.concatenate([edges_c, seed]).astype(np.int64)
    key = _unique(r * nc + c)
    r, c = key // nc, key % nc
    w = _pair_cost(rows[r], cols[c], cost)
    least = np.full(nr, np.inf)
    np.minimum.at(least, r, w)
    on_seed = c == seed[r]
    step = max(COST_QUANTUM, COST_QUANTUM_REL * float(w[on_seed].mean()))
    weight = np.rint((w - least[r]) / step) + 1.0
    new = np.empty(nc, dtype=np.intp)
    new[seed] = np.arange(nr)
    rest = np.ones(nc, dtype=bool)
    rest[seed] = False
    new[rest] = np.arange(nr, nc)
    graph = csr_matrix((weight, (r, new[c])), shape=(nr, nc))
    graph.sort_indices()
    _, matched = min_weight_full_bipartite_matching(graph)
    old = np.empty(nc, dtype=np.intp)
    old[new] = np.arange(nc)
    return old[np.asarray(matched, dtype=np.intp)]


def _sparse(a: np.ndarray, g: np.ndarray, cost: str) -> tuple[np.ndarray, int, int, tuple]:
    """The sparse path: (goal_of_vehicle, k, repair rounds, _near_pairs of the result).

    The graph joins each row to its k nearest columns (rows: the smaller side, vehicles
    unless goals are fewer; nearest in :func:`_candidate_frame`), plus a full matching
    (:func:`_seed`), so it always has one. LAPJVsp solves it exactly (to COST_QUANTUM).
    If its solution gives more than SPARSE_OUTSIDE_MAX of the vehicles a seed edge
    outside their k nearest, the graph was too thin: k grows SPARSE_K_GROWTH-fold, up
    to SPARSE_K_MAX; there more than SPARSE_OUTSIDE_FALLBACK falls back to dense. (The
    few that keep a seed edge get the best goal left to them: the seed's leftovers are
    solved exactly.)

    CAPT repair: with the squared cost, for a pair of assigned vehicles whose goals are
    not worth swapping, (a_i - a_j) . (b_i - b_j) >= 0, the paths stay at least
    |da| |db| / sqrt(|da|^2 + |db|^2) >= D / sqrt(2) apart. So any pair that comes
    closer than D / sqrt(2) would be cheaper swapped; both swap edges are added to
    the graph and it is solved again (the current solution is in the graph, so the
    total never grows), until no such pair is left; after REPAIR_ROUNDS, or at once
    with more than REPAIR_MAX_FRACTION of N such pairs, dense. The paper's distance
    cost gets the same repair of the close pairs worth swapping by its own cost, but
    without a bound: pairs not worth swapping may still pass close, as its dense
    optimum's may.
    """
    n, m = a.shape[0], g.shape[0]
    flip = n > m  # LAPJVsp wants no more rows than columns: then goals are the rows
    rows, cols = (g, a) if flip else (a, g)
    nr, nc = rows.shape[0], cols.shape[0]
    tree = cKDTree(_candidate_frame(rows, cols, cost))
    k = min(SPARSE_K, nc)
    while True:
        _, cand = tree.query(rows, k=k)
        cand = np.asarray(cand, dtype=np.intp).reshape(nr, k)
        w = _pair_cost(rows[:, None, :], cols[cand], cost)
        seed = _seed(rows, cols, cand, w, cost)
        edges_r, edges_c = np.repeat(np.arange(nr), k), cand.ravel()
        col = _solve_graph(rows, cols, edges_r, edges_c, seed, cost)
        outside = int((~(cand == col[:, None]).any(axis=1)).sum())
        if outside <= SPARSE_OUTSIDE_MAX * nr:
            break
        if k >= min(SPARSE_K_MAX, nc):
            if outside <= SPARSE_OUTSIDE_FALLBACK * nr:
                break
            raise _FallbackError(f"{outside} vehicles need a goal beyond their {k} nearest")
        k = min(SPARSE_K_GROWTH * k, SPARSE_K_MAX, nc)

    def goal_of_vehicle(col: np.ndarray) -> np.ndarray:
        if not flip:
            return col
        out = np.full(n, -1, dtype=np.intp)
        out[col] = np.arange(m)
        return out

    repairs = 0
    while True:
        gov = goal_of_vehicle(col)
        have = gov >= 0
        ends = a.copy()
        ends[have] = g[gov[have]]
        near = _near_pairs(a, ends) if n >= 2 else None
        if near is None:
            return gov, k, repairs, near
        i, j, dist, _s, upper = near
        close = (dist < upper / math.sqrt(2.0) * (1.0 - 1e-9)) & have[i] & have[j]
        i, j = i[close], j[close]
        kept = _pair_cost(a[i], ends[i], cost) + _pair_cost(a[j], ends[j], cost)
        swapped = _pair_cost(a[i], ends[j], cost) + _pair_cost(a[j], ends[i], cost)
        worth = swapped < kept - 1e-9 * np.maximum(kept, 1.0)  # squared: (da . db) < 0
        i, j = i[worth], j[worth]
        if i.size == 0:
            return gov, k, repairs, near
        if repairs == REPAIR_ROUNDS:
            raise _FallbackError(
                f"{i.size} close pairs still worth swapping after {repairs} repairs"
            )
        if i.size > REPAIR_MAX_FRACTION * n:
            raise _FallbackError(f"{i.size} close pairs worth swapping: far from the optimum")
        repairs += 1
        if flip:  # rows are goals: goal of j -> vehicle i, goal of i -> vehicle j
            new_r, new_c = np.concatenate([gov[j], gov[i]]), np.concatenate([i, j])
        else:
            new_r, new_c = np.concatenate([i, j]), np.concatenate([gov[j], gov[i]])
        edges_r = np.concatenate([edges_r, new_r])
        edges_c = np.concatenate([edges_c, new_c])
        col = _solve_graph(rows, cols, edges_r, edges_c, col, cost)


def assign(
    starts: np.ndarray, goals: np.ndarray, cost: str = "squared", method: str = "auto"
) -> Assignment:
    """Assignment of N vehicles (starts, (N, 3) m ENU) to M goals ((M, 3) m ENU).

    min(N, M) pairs are made (eq. 3); the rest of the larger side stays unassigned.
    ``method``: ``dense`` (exact), ``sparse`` (the k-nearest graph, see the module
    docstring for what it guarantees) or ``auto`` (dense up to DENSE_MAX pairs).
    """
    a = _as_points("starts", starts)
    g = _as_points("goals", goals)
    if cost not in COSTS:
        raise AssignmentError(f"unknown assignment cost {cost!r}; expected one of {COSTS}")
    if method not in METHODS:
        raise AssignmentError(f"unknown assignment method {method!r}; expected one of {METHODS}")
    n, m = a.shape[0], g.shape[0]
    if n == 0 or m == 0:
        raise AssignmentError(f"need at least one vehicle and one goal, got N={n}, M={m}")
    if method == "auto":
        method = "dense" if min(n, m) <= DENSE_MAX else "sparse"
    k = repairs = 0
    note = ""
    near = None
    goal_of_vehicle = None
    if method == "sparse":
        try:
            goal_of_vehicle, k, repairs, near = _sparse(a, g, cost)
        except _FallbackError as why:
            method, note = "dense", f"sparse fell back to dense: {why}"
    if goal_of_vehicle is None:
        c = cost_matrix(a, g, cost)
        rows, cols = linear_sum_assignment(c)
        del c
        goal_of_vehicle = np.full(n, -1, dtype=np.intp)
        goal_of_vehicle[rows] = cols
    have = goal_of_vehicle >= 0
    ends = a.copy()
    ends[have] = g[goal_of_vehicle[have]]
    if n < 2:
        approach = Approach(math.inf, None, 0.0)
    elif near is not None:
        approach = _closest(*near[:4])
    else:
        approach = closest_approach(a, ends)
    total = float(_pair_cost(a[have], ends[have], cost).sum())
    return Assignment(
        goal_of_vehicle=goal_of_vehicle.astype(int),
        cost=total,
        cost_kind=cost,
        closest_approach_m=approach.distance_m,
        closest_pair=approach.pair,
        closest_s=approach.s,
        n_goals=m,
        method=method,
        k=k,
        repairs=repairs,
        note=note,
    )
