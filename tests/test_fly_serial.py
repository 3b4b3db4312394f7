"""The paper's mission over one serial line (issue 12 item 5): twenty vehicles behind one
57600 baud radio, rehearsed on the simulator's pseudo-terminal (``python -m sitl
--serial-pty``, the line's byte rate enforced each way) and flown with ``swarmgcs fly
--connect /dev/pts/N,57600`` through the ground station's real pyserial transport, at the
sampling period T the link budget recommends for that radio. Safety by the simulator's
truth (``--truth-log``). Real time (the vehicles are external, so the ground station flies
at x1): slow, about two minutes."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from swarmgcs import mission as mission_mod
from swarmgcs.truth import true_min_separation

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "square_triangle.toml"
BAUD = 57600
READY = re.compile(r"ready on serial (/\S+),(\d+),")
STOP = re.compile(r"serial (\d+) frames dropped down, (\d+) up \(queue full\), (\d+) unread")


def recommended_period(n: int, baud: int) -> float:
    """s: the T the link budget recommends for ``n`` vehicles on a ``baud`` radio, as fly
    prints it (the paper's T = 0.1 s does not fit)."""
    note = mission_mod.plan_streams(n, 0.1, baud / 10.0).note
    m = re.search(r"T = ([\d.]+) s would fit", note)
    assert m, note
    return float(m.group(1))


class PtySitl:
    """The paper's vehicles (its [sitl] layout) on one pseudo-terminal, in a child process."""

    def __init__(self, truth: Path) -> None:
        self.argv = [
            sys.executable, "-m", "sitl", "--count", "20", "--serial-pty", "--baud", str(BAUD),
            "--home", "47.397742,8.545594,488.0", "--layout", "random", "--spread", "40",
            "--min-separation", "3", "--seed", "1", "--truth-log", str(truth),
            "--param", "LAND_SPEED=150",  # land at 1.5 m/s (default 0.5): 13 s less of x1
        ]  # fmt: skip
        self.lines: list[str] = []
        self.device = ""

    def __enter__(self) -> PtySitl:
        self.proc = subprocess.Popen(
            self.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT
        )
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            m = READY.search(line)
            if m:
                self.device = m.group(1)
                assert int(m.group(2)) == BAUD
                break
        assert self.device, "".join(self.lines)
        self.drain = threading.Thread(target=self._drain, daemon=True)
        self.drain.start()
        return self

    def _drain(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    def stop(self) -> str:
        """SIGINT, wait, and the stop line."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        self.proc.wait(15)
        self.drain.join(5)
        stops = [line for line in self.lines if "stopped at" in line]
        return stops[-1] if stops else ""

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.mark.timeout(420)
def test_the_papers_mission_over_one_57600_baud_serial_line_at_the_recommended_period(tmp_path):
    period = recommended_period(20, BAUD)
    assert 0.2 < period < 0.5  # 0.31 s today: 20 vehicles' setpoints at 10 Hz need 13 kB/s
    text = MISSION.read_text()
    expect = "count = 20  # a shared radio: how many to expect"
    text = re.sub(r"(?m)^# vehicles = .*$", expect, text)
    text = re.sub(r"(?m)^T = 0\.1 ", f"T = {period:g} ", text)
    assert expect in text and f"T = {period:g} " in text
    mission = tmp_path / "serial.toml"
    mission.write_text(text)
    log_dir = tmp_path / "flights"
    with PtySitl(tmp_path / "truth.csv") as sitl:
        started = time.monotonic()
        out = subprocess.run(
            [sys.executable, "-m", "swarmgcs", "fly", str(mission), "--connect",
             f"{sitl.device},{BAUD}", "--log-dir", str(log_dir), "--no-report"],
            capture_output=True, text=True, timeout=360, cwd=ROOT,
        )  # fmt: skip
        wall = time.monotonic() - started
        stop = sitl.stop()
    said = out.stdout[-4000:] + out.stderr[-3000:]
    assert out.returncode == 0, said + "".join(sitl.lines[-5:])
    # the ground station knew the radio's capacity from the device's baud rate
    assert "link budget" in out.stdout and "4.6 usable" in out.stdout, out.stdout[:2000]
    flights = [p for p in log_dir.iterdir() if p.is_dir()]
    assert len(flights) == 1
    summary = json.loads((flights[0] / "summary.json").read_text())
    assert summary["result"] == "ok" and summary["vehicles"] == 20, summary
    assert summary["landed"] == 20, summary
    assert summary["period_s"] == pytest.approx(period)
    assert all(s["completed"] for s in summary["stages"]), summary["stages"]
    truth = true_min_separation(tmp_path / "truth.csv")
    assert truth.min_m >= 2.0, truth
    # the line was the radio's: its queue overflowed while the default streams ran
    m = STOP.search(stop)
    assert m and int(m.group(1)) > 0, stop
    print(f"flown in {wall:.0f} s wall; {stop.strip()}; true min separation {truth.min_m:.2f} m")
