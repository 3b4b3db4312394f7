"""Chaos runs by hand (issue 13): the chaos mission of tests/test_fly_chaos.py once per
seed, each with its own random schedule of faults (``sitl.faults.random_schedule``).

    python3 bench/chaos.py [--seeds 0-9]

Prints one line per seed: the faults drawn, the exit code and result, the true minimum
separation of flying vehicles (the simulator's truth log), whether every vehicle ended on
the ground, and whether the test's checks (tests/test_fly_chaos.py ``assert_survived``)
hold; then how many seeds passed. Each flight is about a minute at x4; never part of the
test suite (which flies one seed).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from test_fly_chaos import assert_survived, fly_chaos  # noqa: E402

from swarmgcs.truth import true_min_separation  # noqa: E402


def seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def describe(t: dict) -> str:
    extra = "".join(f" {k} {v}" for k, v in t.items() if k not in ("kind", "vehicles", "at"))
    return f"{t['kind']} v{t['vehicles'][0]} @{t['at']:g}s{extra}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 1,4,7 (default 0-9)")
    args = ap.parse_args()
    passed = 0
    todo = seeds(args.seeds)
    for seed in todo:
        with tempfile.TemporaryDirectory() as tmp:
            out, flight, tables = fly_chaos(Path(tmp), seed)
            summary = json.loads((flight / "summary.json").read_text())
            sep = true_min_separation(flight / "truth.csv").min_m
            rows = np.loadtxt(flight / "truth.csv", delimiter=",", skiprows=1)
            down = bool((rows[rows[:, 0] == rows[:, 0].max()][:, 7] < 0.3).all())
            try:
                assert_survived(out, flight, tables)
                verdict = "pass"
                passed += 1
            except AssertionError as exc:
                verdict = f"FAIL {str(exc)[:120]}"
        print(f"seed {seed}: [{'; '.join(describe(t) for t in tables)}] exit {out.returncode} "
              f"'{summary['result']}' true min sep {sep:.2f} m, all down {down}: {verdict}",
              flush=True)  # fmt: skip
    print(f"{passed} of {len(todo)} seeds passed")
    return 0 if passed == len(todo) else 1


if __name__ == "__main__":
    sys.exit(main())
