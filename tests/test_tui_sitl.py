"""The operator TUI against missions flown on the bundled SITL (issue 7).

Each test flies a short mission (4-5 vehicles, take off to 5 m, a formation at 10 m,
land; x4 speed-up) under the TUI in headless mode, presses an operator key through
Textual's pilot and asserts what the vehicles then do, read from the ground station's
vehicle table (the vehicles' own reports), not from the TUI.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from swarmgcs import fly
from swarmgcs import mission as mission_mod
from swarmgcs.clock import SimulatorClock
from swarmgcs.flightlog import read_events
from swarmgcs.link.gcs import GroundStation
from swarmgcs.runner import Command, Request, Runner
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


@contextlib.asynccontextmanager
async def flying(path: Path, tmp_path: Path, **session_kw) -> AsyncIterator[Flight]:
    """The embedded SITL, a ground station and a FlySession; everything stopped on exit."""
    m = mission_mod.load(path)
    sitl = fly.EmbeddedSitl(m, SPEEDUP)
    sitl.start(tmp_path / "sitl.log")
    try:
        async with ground_station(m, sitl.urls) as gcs:
            ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
            runner = Runner(m, gcs, ids, out=io.StringIO())
            async with FlySession(runner, **session_kw) as session:
                yield Flight(session, runner, gcs, ids)
    finally:
        sitl.stop()


async def press(pilot, *keys: str) -> None:
    for k in keys:
        await pilot.press(k)
        await pilot.pause(0.05)


def landed(f: Flight, ids=None) -> bool:
    ids = ids or f.ids
    return not any(f.armed(ids)) and bool((f.enu(ids)[:, 2] < 0.3).all())


# ------------------------------------------------------------------------ pause, resume, skip
@pytest.mark.timeout(120)
def test_pause_holds_resume_flies_on_skip_ends_the_stage(tmp_path):
    path = write_mission(tmp_path, "pause", 4, [{"name": "square"},
                                                {"name": "line", "shape": "line", **NEVER}],
                         on_timeout="continue")

    async def body():
        async with flying(path, tmp_path) as f, f.app.run_test(size=SIZE) as pilot:
            st = f.runner.status
            await until(lambda: f.stage() == "square" and st.rms_error_m > 2.0, 30, "square")
            await until(lambda: np.linalg.norm(f.gcs.table.velocities_enu, axis=1).max() > 1.0,
                        5, "vehicles moving to the square")
            await press(pilot, "p")
            await until(lambda: st.paused, 2, "runner paused")
            await asyncio.sleep(1.5)  # 6 s simulated: the vehicles brake to a hold
            p0, rms0 = f.enu(), st.rms_error_m
            await asyncio.sleep(0.75)  # 3 s simulated of holding
            drift = np.linalg.norm(f.enu() - p0, axis=1).max()
            assert drift < 0.3, drift
            assert np.linalg.norm(f.gcs.table.velocities_enu, axis=1).max() < 0.3
            assert f.stage() == "square" and st.rms_error_m > 1.0  # held short of the square
            assert abs(st.rms_error_m - rms0) < 0.3
            await pilot.pause(0.3)
            assert "PAUSED" in str(f.app.query_one("StatusBar").render())
            await press(pilot, "r")
            await until(lambda: not st.paused, 2, "runner resumed")
            await until(lambda: f.stage() == "line", 30, "square reached after resuming")
            assert f.runner.results[1].completed and f.runner.results[1].final_rms_m < 0.5
            await asyncio.sleep(0.5)
            await press(pilot, "n")
            assert f.stage() == "line"  # the dialog asks first
            await press(pilot, "y")
            await until(lambda: f.stage() == "land", 2, "skip to the land stage")
            await until(lambda: f.session.task.done(), 40, "mission over")
        s = f.session.summary
        assert s["result"] == "ok" or s["stages"][2]["note"] == "skipped by the operator", s
        assert [x["name"] for x in s["stages"]] == ["takeoff", "square", "line", "land"]
        assert s["stages"][2]["note"] == "skipped by the operator"
        assert s["stages"][3]["completed"] and s["landed"] == 4

    run(body(), 110)


# ------------------------------------------------------------------------ selected vehicles
@pytest.mark.timeout(150)
def test_land_rtl_and_force_disarm_selected_then_land_all(tmp_path):
    path = write_mission(tmp_path, "selected", 5, [{"name": "square", **NEVER}])

    async def body():
        async with flying(path, tmp_path) as f, f.app.run_test(size=SIZE) as pilot:
            await until(lambda: f.stage() == "square", 30, "square")
            await asyncio.sleep(1.0)
            start = {s: f.runner.status.starts[i].copy() for i, s in enumerate(f.ids)}
            rest = [4, 5]
            # land vehicle 1 (cursor on the first row, sorted by id)
            await press(pilot, "space", "L", "y")
            await until(lambda: f.modes([1]) == ["LAND"], 3, "vehicle 1 in LAND")
            # RTL vehicle 2
            await press(pilot, "escape", "down", "space", "H", "y")
            await until(lambda: f.modes([2]) == ["RTL"], 3, "vehicle 2 in RTL")
            # vehicle 3 is in the air: plain disarm is not offered as such, forcing is
            await press(pilot, "escape", "down", "space", "D")
            await pilot.pause(0.2)
            assert f.armed([3]) == [True] and f.enu([3])[0, 2] > 7.0
            await press(pilot, "f")
            await until(lambda: f.armed([3]) == [False], 3, "vehicle 3 disarmed (forced)")
            await until(lambda: f.enu([3])[0, 2] < 0.5, 3, "vehicle 3 fell to the ground")
            await until(lambda: landed(f, [1]), 30, "vehicle 1 landed and disarmed")
            # the others fly on in the formation, in GUIDED
            assert f.modes(rest) == ["GUIDED", "GUIDED"] and all(f.armed(rest))
            assert (f.enu(rest)[:, 2] > 7.0).all()
            assert f.stage() == "square"
            # land all
            await press(pilot, "l", "y")
            await until(lambda: f.modes(rest) == ["LAND", "LAND"], 5, "the others in LAND")
            await until(lambda: f.session.task.done(), 60, "mission over")
            assert landed(f, [1, *rest])
            assert landed(f, [2])
            home2 = np.hypot(*(f.enu([2])[0, :2] - start[2][:2]))
            assert home2 < 2.0, f"vehicle 2 landed {home2:.1f} m from its launch point"
        s = f.session.summary
        assert s["result"] == "operator: land all" and s["landed"] == 5

    run(body(), 140)


# ------------------------------------------------------------------------ RTL all, land all
@pytest.mark.timeout(120)
def test_rtl_all_brings_every_vehicle_home(tmp_path):
    path = write_mission(tmp_path, "rtl", 4, [{"name": "square", **NEVER}])

    async def body():
        async with flying(path, tmp_path) as f, f.app.run_test(size=SIZE) as pilot:
            await until(lambda: f.stage() == "square", 30, "square")
            start = f.runner.status.starts.copy()
            await until(lambda: np.linalg.norm(f.enu()[:, :2] - start[:, :2], axis=1).min() > 2,
                        10, "every vehicle 2 m away from its launch point")
            await press(pilot, "h")
            await pilot.pause(0.3)
            assert f.modes() == ["GUIDED"] * 4  # nothing before the confirmation
            await press(pilot, "y")
            await until(lambda: f.modes() == ["RTL"] * 4, 5, "every vehicle in RTL")
            await until(lambda: f.session.task.done(), 80, "mission over")
            assert landed(f)
            away = np.linalg.norm(f.enu()[:, :2] - start[:, :2], axis=1)
            assert away.max() < 2.0, away
        assert f.session.summary["result"] == "operator: RTL all"

    run(body(), 110)


@pytest.mark.timeout(120)
def test_quit_asks_then_lands_everyone_and_closes(tmp_path):
    path = write_mission(tmp_path, "quit", 4, [{"name": "square", **NEVER}])

    async def body():
        async with flying(path, tmp_path) as f, f.app.run_test(size=SIZE) as pilot:
            await until(lambda: f.stage() == "square", 30, "square")
            await asyncio.sleep(0.5)
            await press(pilot, "q")
            await pilot.pause(0.3)
            assert f.app.is_running and f.modes() == ["GUIDED"] * 4  # a question, not a quit
            await press(pilot, "l")
            await until(lambda: f.modes() == ["LAND"] * 4, 5, "every vehicle in LAND")
            assert f.app.is_running  # stays until they are down
            await until(lambda: f.session.task.done(), 40, "mission over")
            await until(lambda: not f.app.is_running, 5, "the TUI closes by itself")
            assert landed(f)
        assert f.app.quit_early and f.session.summary["result"] == "operator: land all"

    run(body(), 110)


@pytest.mark.timeout(120)
def test_ctrl_c_interrupts_as_the_cli_does(tmp_path):
    path = write_mission(tmp_path, "interrupt", 4, [{"name": "square", **NEVER}])
    calls = []

    async def body():
        holder: dict = {}

        def on_interrupt():  # what fly.py passes: its SIGINT handler
            calls.append(time.monotonic())
            holder["runner"].request(Request(Command.INTERRUPT))

        async with flying(path, tmp_path, on_interrupt=on_interrupt) as f:
            holder["runner"] = f.runner
            async with f.app.run_test(size=SIZE) as pilot:
                await until(lambda: f.stage() == "square", 30, "square")
                await press(pilot, "ctrl+c")
                await until(lambda: f.modes() == ["LAND"] * 4, 5, "every vehicle in LAND")
                await until(lambda: f.session.task.done(), 40, "mission over")
                assert landed(f)
        assert len(calls) == 1
        assert f.session.summary["result"] == "interrupted by the operator"
        assert f.app.quit_early

    run(body(), 110)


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
