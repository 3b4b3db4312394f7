"""Benchmark: simulated vehicle-steps per second of the batched SITL physics.

Run by hand (not part of the test suite):

    python3 bench/sitl_physics.py            # N = 1, 20, 100, 1000, 5000
    python3 bench/sitl_physics.py --n 2000 --repeats 9

Each figure is the median over repeats of a block of physics steps (cascade +
motors + rigid body + land detector) of World.step, one core (the process pins
itself to one CPU where the OS allows). "real-time factor" is simulated seconds
per wall second at 400 Hz; the largest N that runs in real time is found by
bisection on that factor.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from sitl.params import load_airframe
from sitl.world import Motors, World

RATE_HZ = 400.0


def make_world(n: int) -> World:
    rng = np.random.default_rng(0)
    start = np.c_[rng.uniform(-500, 500, (n, 2)), np.full(n, 20.0)]
    world = World(load_airframe("f450"), start, rng=rng, physics_rate_hz=RATE_HZ)
    world.motors[:] = Motors.ACTIVE
    world.setpoints.position_enu[:] = start + rng.uniform(-5, 5, (n, 3))
    return world


def seconds_per_step(n: int, repeats: int, steps: int) -> float:
    world = make_world(n)
    world.step(10)  # warm up
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        world.step(steps)
        samples.append((time.perf_counter() - t0) / steps)
    return statistics.median(samples)


def largest_real_time_n(repeats: int) -> int:
    lo, hi = 100, 20000
    while hi - lo > max(50, lo // 20):
        mid = (lo + hi) // 2
        factor = 1.0 / (RATE_HZ * seconds_per_step(mid, repeats, 40))
        lo, hi = (mid, hi) if factor >= 1.0 else (lo, mid)
    return lo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="*", default=[1, 20, 100, 1000, 5000])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--no-search", action="store_true", help="skip the real-time bisection")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    print(f"physics rate {RATE_HZ:.0f} Hz, median of {args.repeats} blocks of {args.steps} steps")
    print(f"{'N':>6} {'ms/step':>9} {'vehicle-steps/s':>16} {'real-time factor':>17}")
    for n in args.n:
        s = seconds_per_step(n, args.repeats, args.steps)
        print(f"{n:>6} {s * 1e3:>9.3f} {n / s:>16,.0f} {1.0 / (RATE_HZ * s):>17.2f}")
    if not args.no_search:
        print(f"largest N in real time at {RATE_HZ:.0f} Hz: {largest_real_time_n(5)}")


if __name__ == "__main__":
    main()
