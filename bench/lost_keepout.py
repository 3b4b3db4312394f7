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
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_fly_lost import fly_losing_one  # noqa: E402
from virtualtime import run_virtual  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicle", type=int, default=5, help="the vehicle lost (1-20)")
    ap.add_argument("--after", type=float, default=12.0, help="s into the square")
    args = ap.parse_args()
    for on in (False, True):
        flight = fly_losing_one(args.vehicle - 1, args.after, keep_out=on)
        summary, _said, truth, _sim = run_virtual(flight, timeout=900.0)
        print(
            f"keep-out {'on ' if on else 'off'}: closest true approach {truth['min_m']:.2f} m "
            f"({summary['result']})"
        )


if __name__ == "__main__":
    main()
