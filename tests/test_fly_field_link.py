"""The paper's mission over a field link (issue 12): the bundled SITL's radio loses,
delays and reorders datagrams, and a GPS glitches. Safety by the simulator's truth
(``--truth-log``), not by what the ground station believed. `swarmgcs fly` over real UDP
on 127.0.0.1, the simulator at a speed-up (all its times are simulated time): slow."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from papers_mission import papers_mission_text

from swarmgcs.flightlog import read_events
from swarmgcs.truth import true_min_separation

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def fly_with(
    tmp_path: Path, extra: str, speedup: str = "3"
) -> tuple[subprocess.CompletedProcess, Path]:
    """At x3 (x6 until this stop: in a clean-clone CI run beside the other worker's
    CPU-bound tests the ground station fell seconds behind the simulator, its heartbeats
    stopped reaching the vehicles (GCS Failsafe) and the 30 % flight ended before take-off;
    the glitch flight's rejoin came 1.2 s after its late 'held' event)."""
    text = papers_mission_text().replace("[control]", extra + "\n[control]", 1)
    path = tmp_path / "field.toml"
    path.write_text(text)
    log_dir = tmp_path / "flights"
    out = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "fly", str(path), "--speedup", speedup,
         "--log-dir", str(log_dir), "--no-report"],
        capture_output=True, text=True, timeout=400, cwd=ROOT,
    )
    flights = [p for p in log_dir.iterdir() if p.is_dir()]
    assert len(flights) == 1, out.stdout[-2000:] + out.stderr[-2000:]
    return out, flights[0]


def assert_flown_safely(out: subprocess.CompletedProcess, flight: Path) -> dict:
    text = out.stdout[-4000:] + out.stderr[-3000:]
    assert out.returncode == 0, text
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["result"] == "ok" and summary["landed"] == 20, summary
    stages = {s["name"]: s for s in summary["stages"]}
    assert stages["square"]["completed"] and stages["triangle"]["completed"], summary
    # No bound on missed deadlines here: how fast the machine is belongs in bench/ (at x6
    # beside another worker's 260-vehicle flight 14 % of the ticks missed, the flight itself
    # safe); the safety below is the simulator's truth.
    assert summary["ticks"] > 250, summary
    truth = true_min_separation(flight / "truth.csv")
    assert truth.samples > 300  # the whole flight at 10 Hz
    assert truth.min_m >= 2.0, truth
    assert summary["true_min_separation_m"] == pytest.approx(truth.min_m, abs=1e-3)
    return summary


@pytest.mark.timeout(420)
def test_a_200_m_glitch_for_3_s_is_not_believed_and_nobody_is_hit(tmp_path):
    glitch = "[[sitl.glitch]]\nvehicle = 3\nstart = 16.0\nend = 19.0\noffset = [200.0, 0.0, 0.0]\n"
    out, flight = fly_with(tmp_path, glitch)
    assert_flown_safely(out, flight)
    events = read_events(flight)
    held = [e for e in events if e["kind"] == "degraded"]
    back = [e for e in events if e["kind"] == "rejoin"]
    assert len(held) == 1 and "vehicle 3: position jumped 20" in held[0]["text"], held
    assert len(back) == 1 and back[0]["mission_t"] > held[0]["mission_t"] + 3.0
    assert back[0]["mission_t"] - held[0]["mission_t"] < 10.0


@pytest.mark.timeout(420)
def test_the_papers_mission_at_10_percent_loss_and_50_ms(tmp_path):
    link = "[sitl.link]\nloss = 0.1\nlatency_ms = 50.0\njitter_ms = 25.0\n"
    assert_flown_safely(*fly_with(tmp_path, link))


@pytest.mark.timeout(420)
def test_the_papers_mission_at_30_percent_bursty_loss_and_100_ms(tmp_path):
    link = "[sitl.link]\nloss = 0.3\nloss_burst = 3.0\nlatency_ms = 100.0\njitter_ms = 50.0\n"
    assert_flown_safely(*fly_with(tmp_path, link))
