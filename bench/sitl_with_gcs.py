"""Benchmark: the simulator's CPU and datagrams with a ground station connected, A/B trees.

Run by hand (not part of the test suite):

    python3 bench/sitl_with_gcs.py                          # this tree, N = 100
    python3 bench/sitl_with_gcs.py --count 250 --trees /tmp/wt_base .

For each tree (a checkout, e.g. ``git worktree add /tmp/wt_base COMMIT``), in turn:
``python -m sitl --count N`` from that tree, then this tree's GroundStation on every
vehicle's port (its stream requests, as ``swarmgcs fly`` makes them) for ``--seconds``
after all are ready, then SIGTERM; prints the simulator's own exit line: CPU seconds and
datagrams sent. Vehicles stay on the ground (telemetry and heartbeats only).
"""

from __future__ import annotations

import argparse
import asyncio
import re
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarmgcs.link.gcs import GroundStation


async def watch(n: int, base: int, seconds: float) -> None:
    nets = [f"udpout:127.0.0.1:{base + a}-{base + min(a + 250, n) - 1}" for a in range(0, n, 250)]
    async with GroundStation(networks=nets) as gcs:
        await gcs.wait_ready(count=n, timeout=60, min_fix=3)
        await asyncio.sleep(seconds)


def one(tree: str, n: int, base: int, seconds: float) -> str:
    sim = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--count", str(n), "--base-port", str(base),
         "--layout", "grid", "--spread", str(4 * n**0.5 + 10)],
        cwd=tree, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    assert sim.stdout is not None
    for line in sim.stdout:
        if "ready" in line:
            break
    asyncio.run(watch(n, base, seconds))
    sim.terminate()
    out, _ = sim.communicate(timeout=30)
    m = re.search(r"in ([\d.]+) s wall.*cpu ([\d.]+) s.*tx (\d+) datagrams", out)
    return f"wall {m[1]} s  cpu {m[2]} s  tx {m[3]} datagrams" if m else out[-300:]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--base-port", type=int, default=19000)
    ap.add_argument("--trees", nargs="+", default=["."])
    a = ap.parse_args()
    print(f"command: python3 bench/sitl_with_gcs.py --count {a.count} --seconds {a.seconds:g} "
          f"--trees {' '.join(a.trees)}")  # fmt: skip
    for tree in a.trees:
        t0 = time.monotonic()
        print(f"{tree:>24}: {one(tree, a.count, a.base_port, a.seconds)}"
              f"  ({time.monotonic() - t0:.0f} s)", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
