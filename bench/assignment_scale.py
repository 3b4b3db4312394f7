"""Assignment at scale: dense (linear_sum_assignment) against sparse (LAPJVsp, k nearest).

Run by hand:

    python3 bench/assignment_scale.py                    # N = 250 ... 5000, 3 runs each
    python3 bench/assignment_scale.py --sizes 2000 --repeat 5
    python3 bench/assignment_scale.py --stall 2000       # the event loop while it solves

The mission layouts: random ground positions as the simulator lays them out
(sitl.cli.layout_positions, 3 m apart in its default square, seed 1) at the take-off
altitude of 10 m -> a square grid (5 m) at 30 m; the same ground -> a circle (5 m) at
30 m; that grid -> the circle (a second formation stage). Goals come from
swarmgcs.formations.goals as the runner makes them. For each N and layout it prints
the median wall and CPU seconds of the whole ``assignment.assign`` call (cost matrix or
graph, solve, closest approach) by each method, the sparse path's optimality loss
(its cost / the dense cost - 1), the closest straight-line approach of each, and the
sparse graph's k and CAPT repair rounds.

``--stall N`` runs one ground -> grid assignment of N vehicles (and one ground ->
circle) while an asyncio loop sleeps 5 ms at a time, and prints the loop's longest gap
between wake-ups: the solve called in the loop, in a thread (asyncio.to_thread), and in
the runner's worker process (runner.assignment_pool), for each method.

Measured 2026-12-20 on the project's 2-core machine while other sessions ran their
test suites on it (load average 5-7 on 2 cores: wall times are 2-4x the CPU times and
vary run to run; CPU seconds, the median of 3, are the steadier figure). Columns: wall
s / CPU s dense, wall s / CPU s sparse, loss, closest m dense / sparse, k, repairs.

(the table is filled in below from the run it names)

Stall (``--stall 2000``), the loop's longest gap while one assignment is solved:

(filled in below)
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sitl.cli import default_spread, layout_positions  # noqa: E402
from swarmgcs import assignment, formations  # noqa: E402
from swarmgcs.runner import assignment_pool  # noqa: E402

SIZES = (250, 500, 1000, 2000, 5000)
TAKEOFF_ALT_M = 10.0
FORMATION_ALT_M = 30.0
SPACING_M = 5.0
MIN_SEPARATION_M = 3.0


def ground(n: int, seed: int = 1) -> np.ndarray:
    """(n, 3) m ENU: the simulator's random ground layout, lifted to the take-off altitude."""
    rng = np.random.default_rng(seed)
    spread = default_spread(n, MIN_SEPARATION_M)
    xy = layout_positions(n, "random", spread, MIN_SEPARATION_M, rng)
    return np.column_stack([xy, np.full(n, TAKEOFF_ALT_M)])


def shape(name: str, n: int) -> np.ndarray:
    spec = formations.FormationSpec(shape=name, spacing_m=SPACING_M, altitude_m=FORMATION_ALT_M)
    return formations.goals(spec, n)


def layouts(n: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    start = ground(n)
    grid, circle = shape("square", n), shape("circle", n)
    return {
        "ground->grid": (start, grid),
        "ground->circle": (start, circle),
        "grid->circle": (grid, circle),
    }


def timed(fn, repeat: int):
    """(result of the last run, median wall s, median CPU s)."""
    walls, cpus = [], []
    out = None
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return out, statistics.median(walls), statistics.median(cpus)


def scale(sizes: list[int], repeat: int, cost: str) -> None:
    print(
        f"{'N':>5} {'layout':<15} {'dense wall/cpu s':>17} {'sparse wall/cpu s':>18} "
        f"{'loss':>9} {'closest m d/s':>14} {'k':>4} {'rep':>3}  auto"
    )
    for n in sizes:
        t = time.process_time()
        cases = layouts(n)
        print(f"      (layouts of {n}: {time.process_time() - t:.1f} s CPU)", flush=True)
        for name, (a, g) in cases.items():
            dense = functools.partial(assignment.assign, a, g, cost, "dense")
            sparse = functools.partial(assignment.assign, a, g, cost, "sparse")
            d, dw, dc = timed(dense, repeat)
            s, sw, sc = timed(sparse, repeat)
            loss = s.cost / d.cost - 1.0
            auto = "dense" if min(n, len(g)) <= assignment.DENSE_MAX else "sparse"
            print(
                f"{n:>5} {name:<15} {dw:>8.3f} /{dc:>7.3f} {sw:>9.3f} /{sc:>7.3f} "
                f"{loss:>9.1e} {d.closest_approach_m:>6.2f} /{s.closest_approach_m:>6.2f} "
                f"{s.k:>4} {s.repairs:>3}  {auto}" + (f"  ({s.note})" if s.note else ""),
                flush=True,
            )


async def _longest_gap(work) -> tuple[float, float]:
    """(longest gap s between 5 ms sleeps while ``work()`` runs, its wall s)."""
    done = asyncio.Event()
    gap = 0.0

    async def sleeper() -> None:
        nonlocal gap
        last = time.perf_counter()
        while not done.is_set():
            await asyncio.sleep(0.005)
            now = time.perf_counter()
            gap = max(gap, now - last)
            last = now

    task = asyncio.ensure_future(sleeper())
    await asyncio.sleep(0.02)
    t = time.perf_counter()
    await work()
    took = time.perf_counter() - t
    done.set()
    await task
    return gap, took


def stall(n: int) -> None:
    cases = layouts(n)
    pool = assignment_pool()
    pool.submit(assignment.assign, np.zeros((1, 3)), np.zeros((1, 3))).result()  # spawned

    async def body() -> None:
        loop = asyncio.get_running_loop()
        for name in ("ground->grid", "ground->circle"):
            a, g = cases[name]
            for method in ("dense", "sparse"):
                solve = functools.partial(assignment.assign, a, g, "squared", method)

                async def inline(solve=solve) -> None:
                    solve()

                async def thread(solve=solve) -> None:
                    await asyncio.to_thread(solve)

                async def process(solve=solve) -> None:
                    await loop.run_in_executor(pool, solve)

                for how, work in (("in the loop", inline), ("thread", thread),
                                  ("process", process)):  # fmt: skip
                    gap, took = await _longest_gap(work)
                    print(
                        f"N={n} {name:<15} {method:<6} {how:<12} longest gap "
                        f"{gap * 1e3:7.1f} ms (solve {took:.3f} s wall)",
                        flush=True,
                    )

    asyncio.run(body())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=list(SIZES))
    ap.add_argument("--repeat", type=int, default=3, help="runs per method (median)")
    ap.add_argument("--cost", default="squared", choices=assignment.COSTS)
    ap.add_argument("--stall", type=int, default=None, metavar="N",
                    help="the event loop's longest stall at N vehicles instead")  # fmt: skip
    args = ap.parse_args()
    if args.stall:
        stall(args.stall)
    else:
        scale(args.sizes, args.repeat, args.cost)


if __name__ == "__main__":
    main()
