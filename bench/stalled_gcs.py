"""A ground station that cannot keep its tick (issue 15 item 2; noticed in issue 13): the
paper's mission in memory and virtual time (tests/inprocess.py), the runner's ticks made
late on purpose in the formation stages, as a loaded field laptop's are. Safety by the
simulator's truth.

    python3 bench/stalled_gcs.py [--stall-p 0.3] [--stall-s 0.5,2.0] [--seeds 0-3]
                                 [--no-stall-stop]

Each formation tick is followed, with probability ``--stall-p``, by a stall drawn uniformly
from ``--stall-s`` (s of mission time) before the next. Meanwhile every vehicle flies its
last setpoint: ArduPilot moves a position+velocity target on with its velocity until
GUID_TIMEOUT (3 s by default) stops it; the runner sets it to a few periods T before
arming (``ArduPilot.stall_params``), ``--no-stall-stop`` leaves the default (the control).
Prints per seed the
square's and triangle's settle time and overshoot, the ticks missed, and the true minimum
separation of the flying vehicles; then the medians.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from test_fly_stalled import fly_stalled  # noqa: E402
from virtualtime import run_virtual  # noqa: E402

from swarmgcs.link.autopilots.ardupilot import ArduPilot  # noqa: E402


def seeds(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stall-p", type=float, default=0.3)
    ap.add_argument("--stall-s", default="0.5,2.0")
    ap.add_argument("--seeds", default="0-3")
    ap.add_argument("--no-stall-stop", action="store_true", help="GUID_TIMEOUT left at 3 s")
    a = ap.parse_args()
    if a.no_stall_stop:
        ArduPilot.stall_params = lambda self, period_s: {}  # type: ignore[method-assign]
    lo, hi = (float(x) for x in a.stall_s.split(","))
    rows = []
    for seed in seeds(a.seeds):
        summary, truth = run_virtual(
            fly_stalled(seed, a.stall_p, lo, hi), timeout=3600.0
        )
        st = {s["name"]: s for s in summary["stages"]}
        row = {
            "result": summary["result"],
            "square_s": st.get("square", {}).get("settle_s"),
            "triangle_s": st.get("triangle", {}).get("settle_s"),
            "overshoot_m": st.get("triangle", {}).get("max_overshoot_m"),
            "missed": summary["overruns"],
            "true_min_m": round(truth["min_m"], 2),
        }
        rows.append(row)
        print(f"seed {seed}: {row}", flush=True)
    for key in ("square_s", "triangle_s", "overshoot_m", "true_min_m", "missed"):
        vals = [r[key] for r in rows if isinstance(r[key], (int, float))]
        if vals:
            print(f"median {key}: {statistics.median(vals):g}")
    print(f"{sum(r['result'] == 'ok' for r in rows)} of {len(rows)} ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
