"""What the test suite's flights cost, by hand (issue 11): simulated seconds and CPU.

    python3 bench/suite_costs.py landing   # a behaviour test's mission, LAND_SPEED 50 and 150
    python3 bench/suite_costs.py tune      # `swarmgcs tune` of the paper's flight, BLAS threads

``landing`` flies tests/test_fly_disarmed.py's mission (5 vehicles, a square at 10 m, land)
in memory in virtual time, at ArduPilot's LAND_SPEED (50 cm/s) and at the 150 the
behaviour tests now set: the simulated seconds of each stage and the CPU of the flight.
``tune`` flies the paper's mission in memory once, then runs `swarmgcs tune` on its log in
a child process with OpenBLAS's own threads and with one (OPENBLAS_NUM_THREADS, read when
numpy is first imported): CPU and wall seconds of each. Each case runs in its own process.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"

LANDING = """
import io, sys, tempfile, time
from pathlib import Path
sys.path.insert(0, {tests!r})
from inprocess import InProcessSitl, flying
from test_fly_disarmed import MISSION
from virtualtime import run_virtual
from swarmgcs import mission as mission_mod
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Runner

path = Path(tempfile.mkdtemp()) / "m.toml"
path.write_text(MISSION.format(hold=3.0).replace("params.LAND_SPEED = 150", {line!r}))
m = mission_mod.load(path)

async def fly():
    sim = InProcessSitl.for_mission(m)
    async with GroundStation(origin=m.sitl.home) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        summary = await Runner(m, gcs, ids, out=io.StringIO()).run()
        return summary, sim.world.time_s

t0 = time.process_time()
summary, sim_s = run_virtual(fly(), timeout=600)
stages = ", ".join(f"{{s['name']}} {{s['duration_s']:.1f}} s" for s in summary["stages"])
print(f"{{m.sitl.params or 'default'}}: {{summary['result']}}, {{summary['landed']}} landed, "
      f"{{sim_s:.1f}} s simulated ({{stages}}), {{time.process_time() - t0:.1f}} s CPU")
"""

FLY = """
import sys
from pathlib import Path
sys.path.insert(0, {tests!r})
import test_tune
print(test_tune._fly(test_tune.MISSION, Path({log!r}))["result"])
"""

TUNE = """
import sys, time
from pathlib import Path
sys.path.insert(0, {tests!r})
import test_tune
t0, w0 = time.process_time(), time.perf_counter()
code, _, err, _ = test_tune.tune_quietly(Path({log!r}), test_tune.MISSION)
print(f"OPENBLAS_NUM_THREADS={threads}: exit {{code}}, "
      f"{{time.process_time() - t0:.1f}} s CPU, {{time.perf_counter() - w0:.1f}} s wall")
"""


def run(code: str, env: dict[str, str] | None = None) -> str:
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env
    )
    if out.returncode != 0:
        raise SystemExit(out.stderr[-2000:])
    return out.stdout.strip()


def landing() -> None:
    for line in ("", "params.LAND_SPEED = 150"):
        print(run(LANDING.format(tests=str(TESTS), line=line)))


def tune() -> None:
    log = str(Path(tempfile.mkdtemp()) / "flight")
    print("paper's flight:", run(FLY.format(tests=str(TESTS), log=log)))
    for threads in (None, "1"):
        env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
        if threads is not None:
            env["OPENBLAS_NUM_THREADS"] = threads
        print(run(TUNE.format(tests=str(TESTS), log=log, threads=threads or "default"), env))


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else ""
    if what not in ("landing", "tune"):
        raise SystemExit("usage: python3 bench/suite_costs.py landing|tune")
    if what == "landing":
        landing()
    else:
        tune()
