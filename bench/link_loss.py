"""How lossy and late a radio the paper's mission survives (issue 12).

    python3 bench/link_loss.py [--loss 0,10,20,30,40] [--latency 0,100,250]
                               [--burst 3] [--speedup 4] [--mission FILE.toml]

Flies `swarmgcs fly MISSION` on the embedded SITL once per (loss %, latency ms) with the
SITL's radio impaired in both directions ([sitl.link]: loss with mean burst --burst,
latency with jitter of half the latency) and prints a table: exit code, the square's and
the triangle's settle time and final RMS, the true minimum separation (the simulator's
truth log) and the vehicles landed; then the largest loss that still completed at each
latency. Run by hand (each flight is about a minute at x4); never part of the test suite.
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


def fly(mission: Path, loss: float, latency: float, burst: float, speedup: float, tmp: Path):
    link = (
        f"[sitl.link]\nloss = {loss:g}\nloss_burst = {burst if loss else 1:g}\n"
        f"latency_ms = {latency:g}\njitter_ms = {latency / 2:g}\n"
    )
    path = tmp / f"loss{loss:g}-lat{latency:g}.toml"
    path.write_text(mission.read_text().replace("[control]", link + "\n[control]", 1))
    log_dir = tmp / path.stem
    start = time.monotonic()
    out = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "fly", str(path), "--speedup", f"{speedup:g}",
         "--no-report", "--log-dir", str(log_dir)],
        capture_output=True, text=True, cwd=ROOT, timeout=1200,
    )
    wall = time.monotonic() - start
    flights = sorted(p for p in log_dir.iterdir() if p.is_dir()) if log_dir.exists() else []
    done = flights[-1] / "summary.json" if flights else None
    summary = json.loads(done.read_text()) if done is not None and done.exists() else {}
    if not summary:  # refused before flying (no summary): say why in the table's notes
        summary = {"why": (out.stdout + out.stderr).strip().splitlines()[-1:]}
    return out.returncode, summary, wall


def figure(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loss", default="0,10,20,30,40", help="percent, comma-separated")
    ap.add_argument("--latency", default="0,100,250", help="ms one way, comma-separated")
    ap.add_argument("--burst", type=float, default=3.0, help="mean lost run (datagrams)")
    ap.add_argument("--speedup", type=float, default=4.0)
    ap.add_argument("--mission", type=Path, default=ROOT / "missions" / "square_triangle.toml")
    args = ap.parse_args()
    losses = [float(x) / 100 for x in args.loss.split(",")]
    latencies = [float(x) for x in args.latency.split(",")]
    print(f"# python3 bench/link_loss.py --loss {args.loss} --latency {args.latency} "
          f"--burst {args.burst:g} --speedup {args.speedup:g}")
    print("loss %  latency ms  exit  square s  RMS m  triangle s  RMS m  true min sep m  "
          "landed  wall s")
    best: dict[float, float] = {}
    with tempfile.TemporaryDirectory() as d:
        for latency in latencies:
            for loss in losses:
                rc, s, wall = fly(args.mission, loss, latency, args.burst, args.speedup, Path(d))
                st = {x["name"]: x for x in s.get("stages", [])}
                sq, tr = st.get("square", {}), st.get("triangle", {})
                print(
                    f"{loss * 100:6.0f}  {latency:10.0f}  {rc:4d}  {figure(sq.get('settle_s')):>8}"
                    f"  {figure(sq.get('final_rms_m')):>5}  {figure(tr.get('settle_s')):>10}"
                    f"  {figure(tr.get('final_rms_m')):>5}  "
                    f"{figure(s.get('true_min_separation_m')):>14}  "
                    f"{s.get('landed', '-')!s:>6}  {wall:6.0f}"
                    + (f"  # {s['why'][0]}" if s.get("why") else ""),
                    flush=True,
                )
                if rc == 0:
                    best[latency] = max(best.get(latency, -1.0), loss)
    for latency in latencies:
        got = best.get(latency)
        text = "none" if got is None else f"{got * 100:g} %"
        print(f"# largest loss that completed at {latency:g} ms: {text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
