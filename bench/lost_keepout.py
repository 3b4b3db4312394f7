"""How close the others come to a vehicle lost in flight, with and without its keep-out.

The paper's mission in memory and virtual time (tests/inprocess.py, tests/virtualtime.py);
``--after`` s into the square vehicle ``--vehicle``'s radio goes silent both ways, and its
own GCS failsafe lands it. Prints the others' closest true approach to it (the simulator's
truth) with the keep-out (swarmgcs/obstacles.py) and with it turned off (the law's point
repulsion at its last position only), and each flight's result.

    python3 bench/lost_keepout.py                 # vehicle 5, 12 s into the square
    python3 bench/lost_keepout.py --vehicle 12 --after 8

Run by hand; tests/test_fly_lost.py asserts the keep-out's side (>= 3 m).
"""

from __future__ import annotations

import argparse
import asyncio
import io
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from inprocess import InProcessSitl, flying  # noqa: E402
from virtualtime import run_virtual  # noqa: E402

from swarmgcs import mission as mission_mod  # noqa: E402
from swarmgcs import obstacles  # noqa: E402
from swarmgcs.link.gcs import GroundStation  # noqa: E402
from swarmgcs.runner import Runner  # noqa: E402


async def fly(row: int, after_s: float, keep_out: bool) -> tuple[float, str]:
    m = mission_mod.load(ROOT / "missions" / "square_triangle.toml")
    sim = InProcessSitl.for_mission(m)
    rates = {"GLOBAL_POSITION_INT": 2.0 / m.law.T, "SYS_STATUS": 1.0, "GPS_RAW_INT": 1.0,
             "EXTENDED_SYS_STATE": 2.0}  # fmt: skip
    closest = [math.inf]
    async with GroundStation(origin=m.sitl.home, stream_rates=rates) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        runner = Runner(m, gcs, ids, out=io.StringIO())
        if not keep_out:
            none = obstacles.keep_out(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0),
                                      cap_m=0.0, margin_m=0.0)  # fmt: skip
            runner.keep_outs = lambda: none  # type: ignore[method-assign]

        async def watch() -> None:
            square_at = None
            while True:
                await asyncio.sleep(0.05)
                p = sim.world.position_enu
                if runner.status.stage == "square" and square_at is None:
                    square_at = sim.world.time_s
                if square_at is not None and sim.world.time_s - square_at >= after_s:
                    sim.link.silenced.add(row)
                if row in sim.link.silenced and p[row, 2] > 0.3:
                    others = np.flatnonzero(p[:, 2] > 1.0)
                    others = others[others != row]
                    if others.size:
                        d = float(np.linalg.norm(p[others] - p[row], axis=1).min())
                        closest[0] = min(closest[0], d)

        watcher = asyncio.ensure_future(watch())
        try:
            summary = await runner.run()
        finally:
            watcher.cancel()
    return closest[0], summary["result"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicle", type=int, default=5, help="the vehicle lost (1-20)")
    ap.add_argument("--after", type=float, default=12.0, help="s into the square")
    args = ap.parse_args()
    for on in (False, True):
        d, result = run_virtual(fly(args.vehicle - 1, args.after, on), timeout=900.0)
        print(f"keep-out {'on ' if on else 'off'}: closest true approach {d:.2f} m ({result})")


if __name__ == "__main__":
    main()
