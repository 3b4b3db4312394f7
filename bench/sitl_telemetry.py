"""Benchmark: the simulator's telemetry encoding, batched (sitl/wire.py) against pymavlink
one message at a time, in one run.

Run by hand (not part of the test suite):

    python3 bench/sitl_telemetry.py                    # N = 20, 100, 250, 1000
    python3 bench/sitl_telemetry.py --counts 500 2000 --repeats 31

For each N: N vehicles (half flying), every default stream due at once (what a tick sends
when all streams fall due together), ``Telemetry.tick`` timed ``--repeats`` times with
``BATCH_MIN`` at 1 (batched) and at infinity (pymavlink), interleaved; prints the median
time per message of each and the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl import battery, paramtable, telemetry
from sitl.geodesy import LocalTangentPlane
from sitl.modes import LandedState
from sitl.params import load_airframe
from sitl.state import VehicleStates
from sitl.telemetry import Telemetry
from sitl.world import World


class _Null:
    def write(self, frame: bytes) -> None:
        pass


def build(n: int) -> Telemetry:
    rng = np.random.default_rng(1)
    pos = np.column_stack([rng.uniform(-200, 200, n), rng.uniform(-200, 200, n), np.zeros(n)])
    world = World(load_airframe("f450"), pos, rng.uniform(-3, 3, n))
    world.position_enu[::2, 2] = 20.0
    world.velocity_enu[:] = rng.normal(size=(n, 3))
    sysids = [i % 250 + 1 for i in range(n)]
    states = VehicleStates.boot(
        world.position_enu, world.on_ground, paramtable.defaults(world.frame, sysids),
        current_a=battery.AVIONICS_CURRENT_A,
    )  # fmt: skip
    states.landed_state[::2] = LandedState.IN_AIR
    mavs = [mavlink.MAVLink(_Null(), srcSystem=s, srcComponent=1) for s in sysids]
    return Telemetry(states, world, LocalTangentPlane(-35.36, 149.16, 584.0), mavs, tick_s=0.01)


def one_tick(tel: Telemetry, batch_min: float) -> tuple[float, int]:
    telemetry.BATCH_MIN = batch_min
    tel.next_due[:] = 0.0
    tel._next_any = 0.0  # every stream due now
    before = int(tel.sent.sum())
    t0 = time.perf_counter()
    tel.tick(tel.world.time_s)
    return time.perf_counter() - t0, int(tel.sent.sum()) - before


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[20, 100, 250, 1000])
    ap.add_argument("--repeats", type=int, default=21)
    args = ap.parse_args()
    print(f"command: python3 bench/sitl_telemetry.py --counts {' '.join(map(str, args.counts))}"
          f" --repeats {args.repeats}")  # fmt: skip
    print(f"{'N':>6} {'messages':>9} {'pymavlink us/msg':>17} {'batched us/msg':>15} {'ratio':>7}")
    for n in args.counts:
        tel = build(n)
        one, batch = [], []
        msgs = 0
        for _ in range(args.repeats):
            dt, msgs = one_tick(tel, float("inf"))
            one.append(dt / msgs)
            dt, msgs = one_tick(tel, 1)
            batch.append(dt / msgs)
        a, b = statistics.median(one) * 1e6, statistics.median(batch) * 1e6
        print(f"{n:>6} {msgs:>9} {a:>17.2f} {b:>15.2f} {a / b:>6.2f}x")


if __name__ == "__main__":
    main()
