"""Does the paper's mission mean the same at every speed-up? (issue 11, one clock)

    python3 bench/speedup_agreement.py [--speedups 1,10,20] [--mission FILE.toml]

Flies `swarmgcs fly MISSION --speedup X --no-report` once per speed-up on the embedded SITL
and prints, per flight, the exit code, the vehicles landed, and the take-off, square and
triangle settle times in mission time, with each one's ratio to the first speed-up's. With
mission time following the simulator's own clock the ratios should be within 10 % of 1.
Run by hand (real time: x1 takes about 70 s); never part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("takeoff", "square", "triangle")


def fly(mission: Path, speedup: float, log_dir: Path) -> tuple[int, dict, float]:
    start = time.monotonic()
    out = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "fly", str(mission), "--speedup", f"{speedup:g}",
         "--no-report", "--log-dir", str(log_dir)],
        capture_output=True, text=True, cwd=ROOT, timeout=900,
    )
    wall = time.monotonic() - start
    flights = sorted(p for p in log_dir.iterdir() if p.is_dir())
    summary = json.loads((flights[-1] / "summary.json").read_text()) if flights else {}
    return out.returncode, summary, wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speedups", default="1,10,20")
    ap.add_argument("--mission", type=Path, default=ROOT / "missions" / "square_triangle.toml")
    args = ap.parse_args()
    speedups = [float(x) for x in args.speedups.split(",")]
    print(f"command: python3 bench/speedup_agreement.py --speedups {args.speedups}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for x in speedups:
            code, summary, wall = fly(args.mission, x, Path(tmp) / f"x{x:g}")
            settle = {s["name"]: s["settle_s"] for s in summary.get("stages", [])}
            rows.append((x, code, summary.get("landed"), settle, wall))
    base = rows[0][3]
    print(f"{'speedup':>7} {'exit':>4} {'landed':>6} {'wall s':>7}  "
          + "  ".join(f"{n + ' s':>10} {'ratio':>5}" for n in STAGES))
    for x, code, landed, settle, wall in rows:
        cells = []
        for n in STAGES:
            v, b = settle.get(n), base.get(n)
            ratio = f"{v / b:5.2f}" if v and b else "    -"
            cells.append(f"{v if v is not None else float('nan'):10.2f} {ratio}")
        print(f"{x:7g} {code:4d} {landed!s:>6} {wall:7.1f}  " + "  ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
