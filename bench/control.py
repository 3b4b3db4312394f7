"""Benchmark: one tick of the formation law, and the assignment, for N = 20 ... 5000.

Run by hand:  python3 bench/control.py [--full]

Prints the median of repeated runs (time.perf_counter). A tick is what the runner
does every T for all vehicles at once: the law with repulsion and the common
limit (control.formation_velocity) and the setpoints. The assignment is
scipy's linear_sum_assignment on the squared-distance cost plus the exact closest
approach; at N = 5000 it takes minutes and is skipped unless --full is given.
Targets (issue 5): a 1000-vehicle tick under 5 ms, assignment of 1000 under 0.2 s.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
from scipy.spatial import cKDTree

from swarmgcs.agent import Agent
from swarmgcs.assignment import assign, closest_approach, cost_matrix
from swarmgcs.control import LawParams, formation_velocity, repulsion, setpoints
from swarmgcs.formations import FormationSpec, goals

SIZES = (20, 100, 1000, 5000)


def median_s(fn, repeat: int) -> float:
    """Median wall time (s) of ``repeat`` calls of fn, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def swarm(n: int, seed: int = 0):
    """A swarm in flight near its 5 m square (m ENU, m/s): jitter puts pairs inside r_s."""
    rng = np.random.default_rng(seed)
    g = goals(FormationSpec(spacing_m=5.0, altitude_m=30.0), n)
    p = g + rng.normal(0.0, 1.5, g.shape)
    v = rng.normal(0.0, 1.0, g.shape)
    return p, v, g


def ground_starts(n: int, seed: int = 1) -> np.ndarray:
    """Random ground positions (m ENU, z = 0), at least 3 m apart: one per 6 m cell of a
    jittered grid (+-1.5 m), the cells drawn at random from a field 1.3x the formation."""
    rng = np.random.default_rng(seed)
    cells = math.ceil(math.sqrt(n) * 1.3)
    pick = rng.choice(cells * cells, size=n, replace=False)
    xy = np.column_stack([pick % cells, pick // cells]) * 6.0 + rng.uniform(-1.5, 1.5, (n, 2))
    xy -= xy.mean(axis=0)
    return np.column_stack([xy, np.zeros(n)])


def bench_tick() -> None:
    print("one tick of the law, all agents (formation_velocity + setpoints), median of 21")
    print(f"{'N':>6} {'complete':>10} {'knn(6)':>10} {'radius':>10} {'repulsion':>10} "
          f"{'pairs<r_s':>10}")
    for n in SIZES:
        p, v, g = swarm(n)
        row = []
        for topology in ("complete", "knn", "radius"):
            params = LawParams(topology=topology, neighbour_radius_m=12.0)

            def tick(params=params, p=p, v=v, g=g):
                u = formation_velocity(p, v, g, params)
                return setpoints(p, u, params.T)

            row.append(median_s(tick, 21))
        rep = median_s(lambda p=p: repulsion(p, 10.0, 1.0, 3.0), 21)
        pairs = len(cKDTree(p).query_pairs(3.0))
        print(f"{n:>6} " + " ".join(f"{t * 1e3:>8.3f}ms" for t in [*row, rep]) + f" {pairs:>10}")


def bench_agent() -> None:
    print("\none decentralised Agent.command (full table, complete graph), median of 21")
    for n in (20, 100, 1000):
        p, v, g = swarm(n)
        ag = Agent(0, LawParams())
        ag.set_goals({k: g[k] for k in range(n)})
        for k in range(n):
            ag.receive(k, p[k], v[k], 0.0)
        print(f"{n:>6} {median_s(lambda ag=ag: ag.command(0.0), 21) * 1e3:>8.3f}ms per agent")


def bench_assignment(full: bool) -> None:
    for label, start in (("ground (>= 3 m apart) -> square at 30 m", "ground"),
                         ("square -> triangle at 30 m", "square")):
        print(f"\nassignment {label} (squared cost), median")
        print(f"{'N':>6} {'cost matrix':>12} {'lsa+approach':>13} {'approach':>10} "
              f"{'closest m':>10} {'repeats':>8}")
        for n in SIZES:
            if n > 2000 and not full:
                print(f"{n:>6}   skipped: scipy linear_sum_assignment grows about as N^3 "
                      f"here (seconds at N=2000); run with --full to time it")
                continue
            if start == "ground":
                a = ground_starts(n)
                g = goals(FormationSpec(spacing_m=5.0, altitude_m=30.0), n)
            else:
                a = goals(FormationSpec(spacing_m=5.0, altitude_m=30.0), n)
                g = goals(FormationSpec(shape="triangle", spacing_m=5.0, altitude_m=30.0), n)
            one_assignment(n, a, g)


def one_assignment(n: int, a: np.ndarray, g: np.ndarray) -> None:
    """Print one row: cost matrix, whole assign() and closest approach alone, medians."""
    repeat = 21 if n <= 100 else (5 if n <= 1000 else 1)
    t_cost = median_s(lambda: cost_matrix(a, g), repeat)
    t_all = median_s(lambda: assign(a, g), repeat)
    res = assign(a, g)
    ends = res.targets(a, g)
    t_app = median_s(lambda: closest_approach(a, ends), repeat)
    print(f"{n:>6} {t_cost * 1e3:>10.2f}ms {t_all * 1e3:>11.1f}ms {t_app * 1e3:>8.2f}ms "
          f"{res.closest_approach_m:>10.2f} {repeat:>8}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="also time assignment at N=5000")
    args = parser.parse_args()
    bench_tick()
    bench_agent()
    bench_assignment(args.full)


if __name__ == "__main__":
    main()
