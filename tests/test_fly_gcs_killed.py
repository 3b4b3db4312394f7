"""The ground station killed in flight (issue 13): `swarmgcs fly` over an external bundled
SITL gets SIGKILL once the vehicles are in the air. Nothing of it is left to land them:
the GCS failsafe that fly set before arming (FS_GCS_ENABLE, `[safety] gcs_failsafe`) must
land every vehicle by itself, by the simulator's truth. Real time: marked slow."""

from __future__ import annotations

import csv
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest
from test_fly_field import Sitl, small_mission

from swarmgcs.link.ports import free_udp_block

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def heights(truth: Path) -> dict[int, list[tuple[float, float]]]:
    out: dict[int, list[tuple[float, float]]] = defaultdict(list)
    with truth.open() as f:
        for row in csv.DictReader(f):
            out[int(row["sysid"])].append((float(row["t_s"]), float(row["up_m"])))
    return out


@pytest.mark.timeout(180)
def test_every_vehicle_lands_by_its_failsafe_when_the_ground_station_is_killed(tmp_path):
    n = 4
    base = free_udp_block(n, 25700)
    urls = [f"udpout:127.0.0.1:{base + i}" for i in range(n)]
    mission = small_mission(tmp_path / "small.toml", urls)
    truth = tmp_path / "truth.csv"
    with Sitl(n, base, "--truth-log", str(truth)):
        fly = subprocess.Popen(
            [sys.executable, "-m", "swarmgcs", "fly", str(mission), "--log-dir",
             str(tmp_path / "f"), "--no-report"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
        )  # fmt: skip
        assert fly.stdout is not None
        said = []
        try:
            for line in fly.stdout:
                said.append(line)
                if "stage 2/" in line:  # take-off done: every vehicle at 3 m
                    break
            else:
                raise AssertionError("".join(said[-30:]))
            fly.send_signal(signal.SIGKILL)
            killed = time.monotonic()
            fly.wait(10)
        finally:
            if fly.poll() is None:
                fly.kill()
        assert "GCS failsafe: 4 vehicles land if this ground station falls silent" in "".join(said)
        # FS_GCS_TIMEOUT 5 s, then LAND from 3 m at 0.5-1.5 m/s: about 10 s; 40 s allowed
        while time.monotonic() - killed < 40.0:
            time.sleep(1.0)
            last = {s: tr[-1][1] for s, tr in heights(truth).items()}
            if len(last) == n and max(last.values()) < 0.1:
                break
        waited = time.monotonic() - killed
    tracks = heights(truth)
    assert sorted(tracks) == [1, 2, 3, 4]
    for sysid, track in tracks.items():
        top = max(z for _, z in track)
        t_end, z_end = track[-1]
        assert top > 2.5, (sysid, top)  # it was in the air when the ground station died
        assert z_end < 0.1, (sysid, z_end, waited)  # and is on the ground now, by itself
        assert waited < 30.0
        up_at_kill = [z for t, z in track if t >= t_end - waited][:1]
        assert up_at_kill and up_at_kill[0] > 2.0, (sysid, up_at_kill)
