"""Physics-only demo of the bundled SITL: ``python -m sitl.demo``.

Twenty F450s from random ground positions climb to 30 m over their start
points, then each steps 5 m east, all in one batched World; the demo prints
how each manoeuvre settled. It exercises the physics and the on-board cascade
only (no MAVLink); ``swarmgcs fly`` is the ground station's main job.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from sitl.params import AirframeError, load_airframe
from sitl.world import Motors, World


def _settle(errors: np.ndarray, band: float, rate: float) -> float:
    """(steps, N) errors -> s until every vehicle stays within band."""
    outside = np.flatnonzero((np.abs(errors) > band).any(axis=1))
    return 0.0 if outside.size == 0 else (outside[-1] + 1) / rate


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sitl.demo", description=__doc__)
    parser.add_argument("--count", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--airframe", default="f450")
    args = parser.parse_args(argv)
    try:
        frame = load_airframe(args.airframe)
    except AirframeError as exc:
        print(f"sitl.demo: {exc}", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    start = np.c_[rng.uniform(-20, 20, (args.count, 2)), np.zeros(args.count)]
    world = World(frame, start, rng=rng)
    rate = 1.0 / world.dt
    world.motors[:] = Motors.ACTIVE
    t0 = time.perf_counter()
    for name, offset, seconds in (
        ("climb to 30 m", [0, 0, 30.0], 25.0),
        ("5 m step east", [5.0, 0, 30.0], 10.0),
    ):
        goal = start + offset
        world.setpoints.position_enu[:] = goal
        errors = np.empty((round(seconds * rate), world.n))
        peak = 0.0
        for k in range(errors.shape[0]):
            world.step()
            d = world.position_enu - goal
            errors[k] = np.linalg.norm(d, axis=1)
            axis = 2 if offset[0] == 0 else 0
            peak = max(peak, float(d[:, axis].max()))
        print(
            f"{name:>14}: {world.n} vehicles settled within 0.1 m after "
            f"{_settle(errors, 0.1, rate):5.2f} s, overshoot {peak:.3f} m, "
            f"final error {errors[-1].max():.4f} m"
        )
    wall = time.perf_counter() - t0
    print(f"{world.time_s:.1f} s simulated in {wall:.1f} s wall at {rate:.0f} Hz physics")
    return 0


if __name__ == "__main__":
    sys.exit(main())
