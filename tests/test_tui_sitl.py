"""The operator TUI against missions flown on the bundled SITL over real UDP (issue 7).

Each test flies a short mission (4-5 vehicles, take off to 5 m, a formation at 10 m,
land; x4 speed-up) under the TUI, as `swarmgcs fly --tui` in a child process (headless or
in a real terminal) or as `swarmgcs tui` watching a simulator, presses operator keys and
asserts what the vehicles then do, read from the ground station's vehicle table (the
vehicles' own reports), not from the TUI.

The flights that drive the TUI's commands one by one through Textual's pilot (pause,
resume and skip; land, RTL and force-disarm of the selected; RTL all; quit; ctrl-c) are in
tests/test_tui_fast.py: the same missions, keys and assertions, with the simulator in the
test's process in virtual time, so they fly the same flight every run. Their real-UDP
twins that were here flew the same flights again at x4 (77 s of the default suite) and
were retired for it; the helpers below (write_mission, Flight, landed) serve both files.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from swarmgcs import fly
from swarmgcs import mission as mission_mod
from swarmgcs.clock import SimulatorClock
from swarmgcs.flightlog import read_events
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Command, Runner
from swarmgcs.tui.app import FlySession, SwarmApp
from swarmgcs.tui.model import LiveSource
from swarmgcs.tui.monitor import LinkCommands

pytestmark = pytest.mark.slow  # real-time flights over real sockets

ROOT = Path(__file__).resolve().parents[1]
SPEEDUP = 4.0
SIZE = (140, 44)

HEADER = """
name = "tui-{name}"
[sitl]
params.LAND_SPEED = 150  # land at 1.5 m/s (default 0.5): not what this tests
count = {count}
home = [47.397742, 8.545594, 488.0]
layout = "random"
spread = 18.0
min_separation = 4.0
seed = 3
speedup = 4.0
base_port = {port}
[control]
T = 0.1
law = "normalised"
cost = "squared"
k_f = 0.6
k_g = 0.4
k_v = 0.3
v_max = 4.0
alpha = 10.0
beta = 1.0
r_s = 3.0
[[stage]]
kind = "takeoff"
altitude = 5.0
timeout = 60.0
"""
SQUARE = """
[[stage]]
kind = "formation"
name = "{name}"
shape = "{shape}"
spacing = 6.0
altitude = 10.0
tolerance = {tolerance}
hold = {hold}
timeout = {timeout}
"""
FOOTER = """
[[stage]]
kind = "land"
timeout = 60.0
[safety]
abort_separation = 1.0
on_timeout = "{on_timeout}"
"""
NEVER = {"tolerance": 0.01, "hold": 60.0, "timeout": 600.0}
"""A formation stage that only the operator ends (its RMS never stays under 1 cm, and it
does not time out while a test presses keys: Textual's pilot waits for the app to go idle
after each key, 1-2 s of wall time (8 s of mission) on a loaded machine)."""


def write_mission(tmp_path: Path, name: str, count: int, formations: list[dict],
                  on_timeout: str = "land") -> Path:
    port = fly._free_udp_block(15600 + (os.getpid() % 200) * 20, count)
    text = HEADER.format(name=name, count=count, port=port)
    for f in formations:
        text += SQUARE.format(
            **{"shape": "square", "tolerance": 0.5, "hold": 1.0, "timeout": 60.0, **f}
        )
    text += FOOTER.format(on_timeout=on_timeout)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def run(coro, timeout: float):
    return asyncio.run(asyncio.wait_for(coro, timeout))


async def until(pred: Callable[[], bool], timeout: float, what: str, poll: float = 0.05) -> float:
    """Wait (wall seconds) until ``pred()``; returns how long it took; fails naming ``what``."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"not within {timeout:g} s: {what}")
        await asyncio.sleep(poll)
    return time.monotonic() - t0


@dataclass
class Flight:
    session: FlySession
    runner: Runner
    gcs: GroundStation
    ids: list[int]

    @property
    def app(self) -> SwarmApp:
        return self.session.app

    def modes(self, ids=None) -> list[str]:
        return [self.gcs.state(s).mode_label for s in (ids or self.ids)]

    def armed(self, ids=None) -> list[bool]:
        return [self.gcs.state(s).armed for s in (ids or self.ids)]

    def enu(self, ids=None) -> np.ndarray:
        return np.array([self.gcs.state(s).position_enu for s in (ids or self.ids)])

    def stage(self) -> str:
        return self.runner.status.stage


def ground_station(m: mission_mod.Mission, urls: str) -> GroundStation:
    """As ``swarmgcs fly`` builds it for the embedded SITL."""
    return GroundStation(
        urls, origin=m.sitl.home, system_id=255, clock=SimulatorClock(SPEEDUP),
        stream_rates={"GLOBAL_POSITION_INT": 20.0, "SYS_STATUS": 1.0, "GPS_RAW_INT": 1.0,
                      "EXTENDED_SYS_STATE": 2.0},
    )


async def press(pilot, *keys: str) -> None:
    for k in keys:
        await pilot.press(k)
        await pilot.pause(0.05)


def landed(f: Flight, ids=None) -> bool:
    ids = ids or f.ids
    return not any(f.armed(ids)) and bool((f.enu(ids)[:, 2] < 0.3).all())


# ------------------------------------------------------------------------ the CLI, headless
@pytest.mark.timeout(120)
def test_fly_tui_headless_whole_mission_lands_everyone(tmp_path):
    path = write_mission(tmp_path, "cli", 4, [{"name": "square"}])
    env = {**os.environ, "TEXTUAL_DRIVER": "textual.drivers.headless_driver:HeadlessDriver"}
    out = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "fly", str(path), "--tui", "--speedup", "4",
         "--log-dir", str(tmp_path / "logs"), "--no-report"],
        capture_output=True, text=True, timeout=100, cwd=ROOT, env=env,
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "vehicles 4/4" not in out.stdout  # the TUI replaced the progress lines
    (flight,) = [p for p in (tmp_path / "logs").iterdir() if p.is_dir()]
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["result"] == "ok" and summary["landed"] == 4
    assert all(s["completed"] for s in summary["stages"])


@pytest.mark.timeout(120)
def test_fly_tui_sigterm_lands_everyone_and_exits_130(tmp_path):
    path = write_mission(tmp_path, "sigterm", 4, [{"name": "square", **NEVER}])
    env = {**os.environ, "TEXTUAL_DRIVER": "textual.drivers.headless_driver:HeadlessDriver"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmgcs", "fly", str(path), "--tui", "--speedup", "4",
         "--log-dir", str(tmp_path / "logs"), "--no-report"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env,
    )
    assert proc.stdout is not None
    for line in proc.stdout:
        if "vehicles ready" in line:
            break
    time.sleep(4.0)  # 16 s simulated: in the square
    proc.send_signal(signal.SIGTERM)
    rest, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, rest[-2000:]
    (flight,) = [p for p in (tmp_path / "logs").iterdir() if p.is_dir()]
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["result"] == "interrupted by the operator" and summary["landed"] == 4
    stages = [e.get("name") for e in read_events(flight) if e["kind"] == "stage"]
    assert stages == ["takeoff", "square"]  # interrupted in the square


def test_fly_tui_without_a_terminal_refuses_before_anything_flies(tmp_path):
    path = write_mission(tmp_path, "notty", 2, [{"name": "square"}])
    env = {k: v for k, v in os.environ.items() if k != "TEXTUAL_DRIVER"}
    out = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "fly", str(path), "--tui", "--speedup", "4",
         "--log-dir", str(tmp_path / "logs"), "--no-report"],
        capture_output=True, text=True, timeout=60, cwd=ROOT, env=env, stdin=subprocess.DEVNULL,
    )
    assert out.returncode == 2 and "needs a terminal" in out.stderr
    assert "armed" not in out.stdout


# ------------------------------------------------------------------------ monitor mode
@pytest.mark.timeout(90)
def test_monitor_disarms_on_the_ground_and_has_no_mission_commands(tmp_path):
    path = write_mission(tmp_path, "monitor", 3, [{"name": "square"}])
    m = mission_mod.load(path)

    async def body():
        sitl = fly.EmbeddedSitl(m, 1.0)  # real time: the autopilot's 10 s auto-disarm is far
        sitl.start(tmp_path / "sitl.log")
        try:
            async with GroundStation(sitl.urls, origin=m.sitl.home) as gcs:
                await gcs.wait_ready(count=3, timeout=30.0, min_fix=3)
                source = LiveSource(gcs)
                commands = LinkCommands(gcs, on_event=source.feed.push_runner,
                                        clock=source.now)
                app = SwarmApp(source, commands, allowed=commands.allowed)
                worker = asyncio.create_task(commands.run())
                async with app.run_test(size=SIZE) as pilot:
                    await pilot.pause(0.5)
                    assert app.snap.n == 3 and app.snap.mode == "monitor"
                    titles = {c.title for c in app.get_system_commands(app.screen)}
                    assert {"Land all", "RTL all", "Disarm selected"} <= titles
                    assert not titles & {"Pause", "Resume", "Skip stage"}
                    await press(pilot, "p", "n")
                    assert commands.done == [] and len(app.screen_stack) == 1
                    await gcs.set_mode(1, "GUIDED")
                    await gcs.arm(1)
                    armed_at = time.monotonic()
                    await until(lambda: gcs.state(1).armed, 2, "vehicle 1 armed")
                    await pilot.pause(0.3)  # the next snapshot knows it is on the ground
                    await press(pilot, "space", "D", "y")
                    took = await until(lambda: not gcs.state(1).armed, 3, "vehicle 1 disarmed")
                    assert time.monotonic() - armed_at < 6.0  # not the 10 s auto-disarm
                    assert took < 2.0
                    (req, res), = commands.done
                    assert req.command is Command.DISARM and req.sysids == (1,)
                    assert not req.force and res.succeeded == [1]
                    await press(pilot, "q")  # nothing armed: quits without asking
                    await until(lambda: not app.is_running, 3, "closed")
                commands.close()
                await worker
        finally:
            sitl.stop()

    run(body(), 80)


@pytest.mark.timeout(60)
def test_tui_command_watches_vehicles_and_refuses_a_bad_url(tmp_path):
    path = write_mission(tmp_path, "watch", 3, [{"name": "square"}])
    m = mission_mod.load(path)
    sitl = fly.EmbeddedSitl(m, 1.0)
    sitl.start(tmp_path / "sitl.log")
    env = {**os.environ, "TEXTUAL_DRIVER": "textual.drivers.headless_driver:HeadlessDriver",
           "TEXTUAL_PRESS": "wait:2500,q"}
    try:
        out = subprocess.run(
            [sys.executable, "-m", "swarmgcs.tui.monitor", "--connect", sitl.urls],
            capture_output=True, text=True, timeout=40, cwd=ROOT, env=env,
        )
    finally:
        sitl.stop()
    assert out.returncode == 0, out.stderr[-2000:]
    assert "watched 3 vehicles; 0 armed at the end" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "swarmgcs.tui.monitor", "--connect", "nonsense"],
                         capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert bad.returncode == 2 and "nonsense" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.timeout(120)
def test_fly_tui_in_a_real_terminal_takes_keys(tmp_path):
    """``swarmgcs fly --tui`` on a pseudo-terminal (Textual's own driver, keys as bytes):
    l y lands everyone; the TUI stays until q; exit code 1 (the mission ended early)."""
    import fcntl
    import struct
    import termios

    path = write_mission(tmp_path, "pty", 4, [{"name": "square", **NEVER}])
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 44, 140, 0, 0))
    env = {**os.environ, "TERM": "xterm-256color"}
    env.pop("TEXTUAL_DRIVER", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarmgcs", "fly", str(path), "--tui", "--speedup", "4",
         "--log-dir", str(tmp_path / "logs"), "--no-report"],
        stdin=slave, stdout=slave, stderr=slave, cwd=ROOT, env=env, start_new_session=True,
    )
    os.close(slave)
    seen = bytearray()
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            try:
                data = os.read(master, 65536)
            except OSError:
                return
            if not data:
                return
            seen.extend(data)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        t0 = time.monotonic()
        while b"square" not in seen and time.monotonic() - t0 < 40:
            time.sleep(0.1)
        assert b"square" in seen, bytes(seen[-500:])
        time.sleep(1.0)
        os.write(master, b"l")
        time.sleep(0.5)
        os.write(master, b"y")
        t0 = time.monotonic()
        while b"mission ended" not in seen and time.monotonic() - t0 < 60:
            time.sleep(0.2)
        assert b"mission ended" in seen  # the header says so once every vehicle is down
        time.sleep(0.5)
        assert proc.poll() is None  # the TUI stays open after the mission
        os.write(master, b"q")
        rc = proc.wait(20)
    finally:
        done.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    assert rc == 1
    (flight,) = [p for p in (tmp_path / "logs").iterdir() if p.is_dir()]
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["result"] == "operator: land all" and summary["landed"] == 4
