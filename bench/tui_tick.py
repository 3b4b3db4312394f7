"""Does the TUI slow the control loop? The runner's tick with and without the TUI open.

    python bench/tui_tick.py                      # 200 vehicles, 60 s of formation per run
    python bench/tui_tick.py --vehicles 200 --seconds 60 --rounds 2
    python bench/tui_tick.py --view 1000          # the view alone: cost of one frame

One embedded SITL (real time, T = 0.1 s) hosts the vehicles; each run is a child process
that connects to it and flies the same mission (take off to 5 m, a square at 10 m held
for ``--seconds`` -- its tolerance is never met -- then land): "plain" is the runner
alone, as ``swarmgcs fly`` runs it; "tui" is the runner under the TUI (``FlySession``)
with a real Textual driver on a pseudo-terminal of ``--size`` (the ANSI output is read
and thrown away, as a terminal would draw it); "unpaced" is the same TUI with its frames
on a plain 5 Hz timer instead of paced on the ticks (what the pacing buys); "poll" is
plain with the pacer's 2 ms polling and nothing drawn (a control: the polling keeps the
process awake before every other tick, which by itself shortens the wake-up). Runs
alternate in the order of ``--modes``.

Per formation tick it records (by wrapping ``Runner._wait_tick``, bench only):
  tick   = when the tick's setpoints were out - when the tick was due (its deadline):
           the control loop's latency, which a blocked event loop would lengthen
  wake   = how late the tick's sleep returned after the deadline
and prints p50 / p99 / max of both per mode, the overruns, the ratio of the tick's p99
(tui / plain), and the TUI's achieved refresh rate.
"""

from __future__ import annotations

import argparse
import asyncio
import fcntl
import io
import json
import os
import struct
import subprocess
import sys
import tempfile
import termios
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MISSION = """
name = "bench-tui"
[sitl]
count = {n}
home = [47.397742, 8.545594, 488.0]
layout = "grid"
spread = {spread}
min_separation = 4.0
seed = 1
speedup = 1.0
[control]
T = 0.1
k_f = 0.6
k_g = 0.4
k_v = 0.3
v_max = 4.0
[[stage]]
kind = "takeoff"
altitude = 5.0
timeout = 90.0
[[stage]]
kind = "formation"
name = "square"
shape = "square"
spacing = 5.0
altitude = 10.0
tolerance = 0.001
hold = 1000.0
timeout = {seconds}
[[stage]]
kind = "land"
timeout = 120.0
[safety]
on_timeout = "continue"
"""


# ============================================================================ a child run
async def child(args) -> dict:
    from swarmgcs import mission as mission_mod
    from swarmgcs.link.gcs import GroundStation
    from swarmgcs.runner import Runner

    m = mission_mod.load(args.mission)
    gcs = GroundStation(
        args.urls, origin=m.sitl.home, system_id=255,
        stream_rates={"GLOBAL_POSITION_INT": 20.0, "SYS_STATUS": 1.0, "GPS_RAW_INT": 1.0,
                      "EXTENDED_SYS_STATE": 2.0},
    )
    ticks: list[tuple[float, float]] = []
    wakes: list[float] = []
    async with gcs:
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=60.0, min_fix=3)
        runner = Runner(m, gcs, ids, out=io.StringIO())
        inner = runner._wait_tick

        async def timed_wait_tick(deadline: float, period: float) -> float:
            ticks.append((time.monotonic() - deadline, deadline))
            nxt = await inner(deadline, period)
            wakes.append(time.monotonic() - nxt)
            return nxt

        runner._wait_tick = timed_wait_tick  # bench only: time every formation tick
        frames = 0
        t_view = 0.0
        if args.mode in ("tui", "unpaced"):
            from swarmgcs.tui.app import FlySession

            async with FlySession(runner) as session:
                session.app.linger = False
                session.app.paced = args.mode == "tui"
                t0 = time.monotonic()
                await session.app.run_async(headless=False)
                t_view = time.monotonic() - t0
                frames = session.app.frames
            summary = session.summary
        elif args.mode == "poll":  # the pacer's polling without any drawing (a control)
            poller = asyncio.create_task(poll_like_the_pacer(runner))
            summary = await runner.run()
            poller.cancel()
        else:
            summary = await runner.run()
    tick = np.array([t for t, _ in ticks[1:]]) * 1e3  # the first is the stage's start
    wake = np.array(wakes) * 1e3
    return {
        "mode": args.mode,
        "result": summary["result"],
        "ticks": int(tick.size),
        "overruns": int(summary["overruns"]),
        "tick_ms": tick.tolist(),
        "wake_ms": wake.tolist(),
        "frames": frames,
        "view_s": t_view,
    }


async def poll_like_the_pacer(runner, hz: float = 5.0) -> None:
    """SwarmApp._paced_frames' timing (sleep, then poll the tick count every 2 ms) with
    nothing drawn: separates what the polling does to the loop from what drawing does."""
    gap, pw = 1.0 / hz, min(runner.mission.law.T, 0.1)
    regular = False
    while True:
        t_frame = time.monotonic()
        await asyncio.sleep(gap - pw / 2.0)
        seen = runner.status.ticks
        limit = t_frame + (gap + pw / 2.0 if regular else gap)
        while runner.status.ticks == seen and time.monotonic() < limit:
            await asyncio.sleep(0.002)
        regular = runner.status.ticks != seen


def run_child(mode: str, mission: Path, urls: str, size: tuple[int, int]) -> dict:
    out = Path(tempfile.mkstemp(suffix=".json")[1])
    argv = [sys.executable, __file__, "--child", mode, "--mission", str(mission), "--urls", urls,
            "--out", str(out)]
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", size[1], size[0], 0, 0))
    env = {**os.environ, "TERM": "xterm-256color", "COLORTERM": "truecolor"}
    env.pop("TEXTUAL_DRIVER", None)
    proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, env=env,
                            start_new_session=True)
    os.close(slave)
    drawn = [0]

    def drain() -> None:  # the terminal: read what the TUI draws, and forget it
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:
                return
            if not data:
                return
            drawn[0] += len(data)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    proc.wait()
    reader.join(2.0)
    os.close(master)
    if proc.returncode != 0 or out.stat().st_size == 0:
        raise SystemExit(f"{mode} run failed (exit {proc.returncode})")
    res = json.loads(out.read_text())
    out.unlink()
    res["terminal_bytes"] = drawn[0]
    return res


def stats(x: np.ndarray) -> str:
    return (f"p50 {np.percentile(x, 50):6.2f}  p99 {np.percentile(x, 99):6.2f}  "
            f"max {x.max():7.2f} ms")


def bench_ticks(args) -> None:
    from swarmgcs import fly
    from swarmgcs import mission as mission_mod

    n = args.vehicles
    tmp = Path(tempfile.mkdtemp(prefix="bench-tui-"))
    mission = tmp / "mission.toml"
    mission.write_text(MISSION.format(n=n, spread=5.0 * np.ceil(np.sqrt(n)),
                                      seconds=args.seconds))
    m = mission_mod.load(mission)
    sitl = fly.EmbeddedSitl(m, 1.0)
    sitl.start(tmp / "sitl.log")
    size = tuple(int(v) for v in args.size.split("x"))
    modes = args.modes.split(",")
    runs: dict[str, list[dict]] = {m: [] for m in modes}
    try:
        for r in range(args.rounds):
            for mode in modes:
                t0 = time.monotonic()
                res = run_child(mode, mission, sitl.urls, size)
                runs[mode].append(res)
                tick = np.array(res["tick_ms"])
                print(f"round {r + 1} {mode:7}: {res['ticks']} ticks, {res['overruns']} overruns,"
                      f" tick p50 {np.percentile(tick, 50):5.2f} p99 {np.percentile(tick, 99):5.2f}"
                      f" ms, {time.monotonic() - t0:.0f} s wall", flush=True)
    finally:
        sitl.stop()
    print(f"\n{n} vehicles, T = 0.1 s, real time, {args.rounds} round(s) of {args.seconds:g} s "
          f"formation; terminal {size[0]}x{size[1]}; {os.cpu_count()} CPUs")
    p99 = {}
    for mode, rs in runs.items():
        tick = np.concatenate([r["tick_ms"] for r in rs])
        wake = np.concatenate([r["wake_ms"] for r in rs])
        p99[mode] = float(np.percentile(tick, 99))
        print(f"{mode:7} tick {stats(tick)}   wake {stats(wake)}   "
              f"overruns {sum(r['overruns'] for r in rs)} of {tick.size} ticks")
    for mode in (m for m in modes if m != "plain"):
        rs = runs[mode]
        rate = sum(r["frames"] for r in rs) / max(1e-9, sum(r["view_s"] for r in rs))
        drawn = sum(r["terminal_bytes"] for r in rs) / max(1e-9, sum(r["view_s"] for r in rs))
        print(f"{mode:7} refresh {rate:.1f} frames/s, terminal output {drawn / 1e3:.0f} kB/s")
        if "plain" in p99:
            ratio = p99[mode] / p99["plain"]
            verdict = "within" if ratio <= 1.10 else "OVER"
            print(f"tick p99 {mode} / plain = {ratio:.3f}  ({verdict} 10 %)")


# ============================================================================ the view alone
def bench_view(n: int, size: tuple[int, int], seconds: float) -> None:
    """The cost of one frame at ``n`` vehicles: snapshot (LiveSource over a filled vehicle
    table), widgets' update, the compositor, and the ANSI for the terminal."""
    from types import SimpleNamespace

    from rich.console import Console

    from swarmgcs.geo import MissionFrame
    from swarmgcs.link.state import VehicleTable
    from swarmgcs.mission import FormationStage, LandStage
    from swarmgcs.runner import Status
    from swarmgcs.tui.app import SwarmApp
    from swarmgcs.tui.model import LiveSource, demo_snapshot

    demo = demo_snapshot(n)
    frame = MissionFrame(47.0, 8.0, 0.0)
    table = VehicleTable(frame)
    for s in range(1, n + 1):
        table.add(s)
    lat, lon, alt = frame.from_local(demo.position)
    table.store["lat"][:n], table.store["lon"][:n], table.store["alt_rel"][:n] = lat, lon, alt
    table.store["armed"][:n] = True
    table.store["gps_fix"][:n] = 3
    table.store["battery_remaining"][:n] = demo.battery_pct
    rng = np.random.default_rng(0)
    clock = time.monotonic
    gcs = SimpleNamespace(table=table, now=clock, events=[], statustext=[],
                          config=SimpleNamespace(lost_timeout=5.0))
    mission = SimpleNamespace(
        name="bench", stages=(FormationStage("formation"), LandStage("land")),
        law=SimpleNamespace(T=0.1), safety=SimpleNamespace(abort_separation=1.0))
    status = Status(stage="formation", stage_index=0, vehicles=n, goals=demo.goal,
                    starts=demo.start)
    t0 = clock()
    runner = SimpleNamespace(mission=mission, status=status, rows=np.arange(n), on_event=None,
                             now=lambda: clock() - t0, speedup=1.0)
    source = LiveSource(gcs, runner)
    snap_ms: list[float] = []
    orig = source.snapshot

    def timed_snapshot():
        # the vehicles move a little every frame, as telemetry would move them
        table.store["lat"][:n] += rng.normal(0, 1e-7, n)
        table.position_version += 1
        t = time.perf_counter()
        s = orig()
        snap_ms.append((time.perf_counter() - t) * 1e3)
        return s

    source.snapshot = timed_snapshot

    class Null:
        def request(self, req) -> None:
            pass

    show_ms: list[float] = []

    class TimedApp(SwarmApp):
        def refresh_view(self) -> None:
            t = time.perf_counter()
            super().refresh_view()
            show_ms.append((time.perf_counter() - t) * 1e3)

    app = TimedApp(source, Null())
    ansi_ms: list[float] = []
    console = Console(width=size[0], height=size[1], force_terminal=True, color_system="truecolor",
                      file=io.StringIO())

    async def body() -> tuple[float, float]:
        async with app.run_test(size=size) as pilot:
            await pilot.pause(1.0)
            f0, c0, tw = app.frames, time.process_time(), clock()
            await pilot.pause(seconds)
            frames = app.frames - f0
            cpu_ms = (time.process_time() - c0) / max(1, frames) * 1e3
            rate = frames / (clock() - tw)
            for _ in range(20):  # the terminal output of a whole screen, worst case
                t = time.perf_counter()
                app.screen._compositor.render_full_update().render_segments(console)
                ansi_ms.append((time.perf_counter() - t) * 1e3)
            return rate, cpu_ms

    rate, cpu_ms = asyncio.run(body())

    def p(x):
        a = np.array(x)
        return f"median {np.median(a):6.2f}  p99 {np.percentile(a, 99):6.2f} ms"

    print(f"view at {n} vehicles, {size[0]}x{size[1]}: {rate:.1f} frames/s achieved (5 Hz asked)")
    print(f"  snapshot (model)                {p(snap_ms)}")
    print(f"  snapshot + widgets' update      {p(show_ms)}")
    print(f"  process CPU per frame (headless: snapshot, widgets, compositor) {cpu_ms:6.2f} ms")
    print(f"  ANSI for a whole screen (a terminal's worst frame) {p(ansi_ms)}")
    total = cpu_ms + float(np.median(ansi_ms))
    print(f"  one frame about {total:.1f} ms: up to {1e3 / total:.0f} frames/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=60.0, help="formation time per run")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--modes", default="plain,tui",
                    help="runs per round, in order: plain, tui, unpaced (the TUI on a plain "
                         "5 Hz timer, not paced on the ticks), poll (plain with the pacer's "
                         "polling, nothing drawn)")
    ap.add_argument("--size", default="160x50", help="terminal columns x rows")
    ap.add_argument("--view", type=int, default=None, metavar="N",
                    help="only time the view's frames at N vehicles (no SITL)")
    ap.add_argument("--child", choices=("plain", "poll", "tui", "unpaced"),
                    help=argparse.SUPPRESS)
    ap.add_argument("--mission", help=argparse.SUPPRESS)
    ap.add_argument("--urls", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        args.mode = args.child
        res = asyncio.run(child(args))
        Path(args.out).write_text(json.dumps(res))
        return
    if args.view:
        bench_view(args.view, tuple(int(v) for v in args.size.split("x")), 10.0)
        return
    bench_ticks(args)


if __name__ == "__main__":
    main()
