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
test suites on it (load average 2-7: wall times are up to 2-4x the CPU times and vary
run to run; the CPU seconds are the steadier figure). ``python3 bench/assignment_scale.py``
(median of 3; "auto" is what ``method="auto"`` picks):

        N layout           dense wall/cpu s  sparse wall/cpu s   loss  closest m d/s   k rep
      250 ground->grid       0.005 /  0.005     0.006 /  0.006      0   2.83 /  2.83  16  0
      250 ground->circle     0.009 /  0.009     0.011 /  0.011 1.3e-4   2.73 /  2.73  16  0
      250 grid->circle       0.008 /  0.008     0.011 /  0.011 1.5e-5   3.54 /  3.54  16  0
      500 ground->grid       0.021 /  0.025     0.027 /  0.012      0   2.66 /  2.66  16  0
      500 ground->circle     0.105 /  0.053     0.108 /  0.071      0   2.68 /  2.68  64  0
      500 grid->circle       0.113 /  0.103     0.088 /  0.084 2.8e-5   3.55 /  3.55  16  2
     1000 ground->grid       0.149 /  0.152     0.047 /  0.032      0   2.79 /  2.79  16  0
     1000 ground->circle     0.223 /  0.172     0.302 /  0.207 5.2e-6   2.66 /  2.66  64  1
     1000 grid->circle       0.235 /  0.187     0.189 /  0.127 2.0e-6   3.54 /  3.54  64  0
     2000 ground->grid       1.466 /  1.043     0.129 /  0.120      0   2.59 /  2.59  16  0
     2000 ground->circle     1.189 /  0.697     0.659 /  0.488 2.0e-5   2.59 /  2.59  64  0
     2000 grid->circle       1.152 /  0.724     0.589 /  0.413 8.2e-6   3.54 /  3.54  64  0
     5000 ground->grid      16.314 / 14.343     0.628 /  0.627 4.6e-7   2.63 /  2.60  16  0
     5000 ground->circle     9.453 /  9.292    13.953 / 13.504   (fell back: 1547 close pairs)
     5000 grid->circle       8.906 /  8.184    23.966 / 10.363   (fell back: 2447 close pairs)

auto is dense up to 1,000 (DENSE_MAX), sparse above. ``--sizes 2000 --repeat 5``, the
target (2,000 in at most 1 s, the whole call): sparse 0.169 / 0.127 (grid), 0.585 / 0.448
(ground->circle), 0.633 / 0.474 (grid->circle) wall / CPU s; dense 2.007 / 0.993, 1.286 /
0.746, 1.202 / 0.822. With the paper's cost (``--cost distance --sizes 1000 2000
--repeat 1``) at 2,000: grid loss 0 (0.147 / 0.089 s), ground->circle 1.1e-5 (closest
2.52 m, dense 2.59 m), grid->circle fell back to dense (25 close pairs worth swapping;
1.72 / 1.15 s against dense's 0.95 / 0.70 s).

``--stall 2000``, the loop's longest gap between 5 ms sleeps while one assignment runs
(two runs, loaded; the solve's wall time beside it):

    ground->grid    dense   in the loop 1740-2031 ms (1.7-2.0 s)  thread 14-104 ms
                            process 20-180 ms
                    sparse  in the loop 179-258 ms (0.18-0.25 s)  thread 93-155 ms
                            process 11-12 ms
    ground->circle  dense   in the loop 1418-1463 ms              thread 16-184 ms
                            process 19-195 ms
                    sparse  in the loop 629-782 ms (0.63-0.78 s)  thread 170-185 ms
                            process 13-18 ms

linear_sum_assignment releases the GIL (a thread frees the loop but for the cost matrix
and the closest approach); scipy's LAPJVsp does not (a thread stalls the loop for the
whole solve: a 30 s solve once stalled a 1 ms sleeper for 30 s). The worker process
frees the loop for both; its worst gaps (180-195 ms, dense, in the first run only) came
while the machine's two cores were taken by the worker and others' tests. Around the solve
the runner's loop itself lays out the goals (formations.goals at 2,000: 2-4 ms) and takes
the result (a few ms); swarmgcs.runner.OFF_LOOP_MIN_VEHICLES sends 200 and more there.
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
