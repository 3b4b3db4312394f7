"""``swarmgcs fly MISSION``: fly a mission, on the embedded SITL when no vehicles are named.

Exit codes: 0 every stage completed and every vehicle landed; 1 the mission
ended early or incomplete (the vehicles were brought down); 2 the mission or the
command line is wrong (nothing armed); 3 every stage completed and every vehicle still
heard landed, but some were lost on the way (the summary's ``lost`` says when and where
each was last heard); 130 interrupted by the operator (the vehicles were held, then
landed).
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import functools
import math
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from swarmgcs import flightlog
from swarmgcs import mission as mission_mod
from swarmgcs.clock import MissionClock, SimulatorClock
from swarmgcs.flightlog import FlightLog
from swarmgcs.ids import compact_ids
from swarmgcs.link.forward import add_out_argument, parse_outs, start_forwarding
from swarmgcs.link.gcs import GroundStation
from swarmgcs.link.ports import free_udp_block
from swarmgcs.link.signatures import load_key
from swarmgcs.link.urls import Scheme, parse_urls
from swarmgcs.operator import Command, Request
from swarmgcs.runner import COMPLETED_WITH_LOSSES, Runner

PROG = "swarmgcs fly"
SITL_START_TIMEOUT_S = 60.0
READY_LINE = re.compile(r"^sitl: ready\b")
"""The simulator's ready line (``sitl: ready on ..., Ctrl-C to stop``); matched whole, as
"ready" alone is in its "Address already in use"."""
PORT_TAKEN = "cannot listen on"
"""In the simulator's error when a port it was given is taken."""
START_ATTEMPTS = 5
SYSIDS_PER_NETWORK = 250
"""Vehicles of the embedded SITL on one network (the simulator wraps system ids past 250)."""
READY_TIMEOUT_S = 30.0
"""s: how long the vehicles have to be heard, with a position and a GPS fix."""
DUPLICATE_SETTLE_S = 2.0
"""s: after a shared system id is first heard, listen this long so the refusal names every
connection that shares it (each vehicle heartbeats at 1 Hz)."""


class FlyError(Exception):
    """A one-line, operator-facing reason the flight cannot start."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission file (TOML)")
    parser.add_argument(
        "--connect",
        default=None,
        metavar="URLS",
        help="fly these vehicles instead of the mission's (comma-separated connection strings)",
    )
    parser.add_argument(
        "--speedup",
        type=float,
        default=None,
        help="run the embedded SITL and the runner's clock this many times faster (SITL only)",
    )
    parser.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing key file (swarmgcs keygen); overrides [swarm] signing_key",
    )
    add_out_argument(parser)
    parser.add_argument("--log-dir", type=Path, default=Path("flights"), help="where logs go")
    parser.add_argument("--no-report", action="store_true", help="skip the figures at the end")
    parser.add_argument(
        "--tui", action="store_true", help="fly under the operator TUI instead of progress lines"
    )


def run(args: argparse.Namespace) -> int:
    try:
        return asyncio.run(_fly(args))
    except (mission_mod.MissionError, FlyError, ValueError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2


def _free_udp_block(start: int, count: int) -> int:
    """The first base port >= start whose block of ``count`` UDP ports is free on 127.0.0.1."""
    try:
        return free_udp_block(count, start)
    except OSError as exc:
        raise FlyError(str(exc)) from None


def _die_with_parent() -> None:
    """In the child: SIGTERM when this ground station dies, even by SIGKILL (Linux), so an
    embedded simulator never outlives the flight that started it."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)


class EmbeddedSitl:
    """The bundled simulator in a child process (``python -m sitl``)."""

    def __init__(
        self,
        m: mission_mod.Mission,
        speedup: float,
        truth_log: Path | None = None,
        signing_key: Path | None = None,
        faults: Path | None = None,
        state_dir: Path | None = None,
    ) -> None:
        s = m.sitl
        self.mission_faults = s.fault
        self.count = s.count
        self.base_port = _free_udp_block(s.base_port, s.count)
        home = ",".join(f"{x:.7f}" if i < 2 else f"{x:.2f}" for i, x in enumerate(s.home))
        self.argv = [
            sys.executable,
            "-m",
            "sitl",
            "--count",
            str(s.count),
            "--base-port",
            str(self.base_port),
            "--home",
            home,
            "--layout",
            s.layout,
            "--spread",
            str(s.spread),
            "--min-separation",
            str(s.min_separation),
            "--seed",
            str(s.seed),
            "--speedup",
            str(speedup),
            "--airframe",
            s.airframe,
            *s.link.argv(),
            *s.autopilot_argv(),
            *s.param_argv(),
        ]
        for g in s.glitch:
            self.argv += ["--gps-glitch", g.spec()]
        if s.gps_wander > 0:
            self.argv += ["--gps-wander", f"{s.gps_wander:g}"]
        self.truth_log = truth_log
        """The simulator's own truth (every vehicle's true position at 10 Hz), CSV."""
        if truth_log is not None:
            self.argv += ["--truth-log", str(truth_log)]
        if signing_key is not None:  # every vehicle starts with the ground station's key
            self.argv += ["--signing-key", str(signing_key)]
        self.state_dir = state_dir
        """The simulator's --state-dir: every parameter a vehicle accepted (PARAM_SET), as it
        holds it, in DIR/vehicle-<i>.json (what the failsafe set-up really left on board);
        None: not kept."""
        if state_dir is not None:
            self.argv += ["--state-dir", str(state_dir)]
        self.faults = faults if s.fault else None
        """Where the mission's [[sitl.fault]] go as the simulator's --faults file (written at
        start); None without faults."""
        if self.faults is not None:
            self.argv += ["--faults", str(self.faults)]
        self.proc: subprocess.Popen[str] | None = None
        self.lines: list[str] = []

    @property
    def urls(self) -> str:
        """Every vehicle's port, one connection string (for messages)."""
        last = self.base_port + self.count - 1
        return f"udpout:127.0.0.1:{self.base_port}-{last}"

    @property
    def networks(self) -> list[str]:
        """One connection string per network of at most ``SYSIDS_PER_NETWORK`` vehicles:
        past that the simulator's system ids wrap (vehicle ``i`` is system id
        ``(i - 1) % 250 + 1``) and its own ports tell them apart, so the ground station's
        vehicle id is ``network * 256 + system id``."""
        first, n = self.base_port, SYSIDS_PER_NETWORK
        return [
            f"udpout:127.0.0.1:{first + a}-{first + min(a + n, self.count) - 1}"
            for a in range(0, self.count, n)
        ]

    @property
    def vehicle_ids(self) -> list[int]:
        """The ground station's id of each simulated vehicle, in the simulator's order."""
        n = SYSIDS_PER_NETWORK
        return [(i // n) * 256 + i % n + 1 for i in range(self.count)]

    def start(self, log_path: Path) -> None:
        """Start it with its output going straight to ``log_path`` (no pipe that could
        break if this process dies), and wait for its ready line.

        The ports were found free when this object was made, but another program may take
        them before the simulator binds them (two flights started together do): then the
        next free block is tried, up to START_ATTEMPTS times, and ``base_port`` is where it
        finally listens."""
        if self.faults is not None:
            self.faults.write_text("".join(f.toml() for f in self.mission_faults))
        for attempt in range(1, START_ATTEMPTS + 1):
            if self._start_once(log_path):
                return
            taken = any(PORT_TAKEN in line for line in self.lines)
            if not taken or attempt == START_ATTEMPTS:
                break
            self.base_port = _free_udp_block(self.base_port + 1, self.count)
            self.argv[self.argv.index("--base-port") + 1] = str(self.base_port)
            print(f"{PROG}: ports taken meanwhile; the embedded SITL tries "
                  f"127.0.0.1:{self.base_port}-{self.base_port + self.count - 1}")  # fmt: skip
        tail = "; ".join(self.lines[-3:]) or "no output"
        raise FlyError(f"the embedded SITL did not start: {tail}")

    def _start_once(self, log_path: Path) -> bool:
        """One start: True once its ready line is out; False (and stopped) if it ended or
        did not get ready in SITL_START_TIMEOUT_S."""
        with open(log_path, "w") as out:
            self.proc = subprocess.Popen(
                self.argv,
                stdout=out,
                stderr=subprocess.STDOUT,
                text=True,
                start_new_session=True,  # the operator's Ctrl-C goes to us, not to the simulator
                preexec_fn=_die_with_parent,
            )
        deadline = time.monotonic() + SITL_START_TIMEOUT_S
        while time.monotonic() < deadline and self.proc.poll() is None:
            self.lines = log_path.read_text().splitlines()
            if any(READY_LINE.match(line) for line in self.lines):
                return True
            time.sleep(0.05)
        self.lines = log_path.read_text().splitlines()
        self.stop()
        return False

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


async def _fly(args: argparse.Namespace) -> int:
    m = mission_mod.load(args.mission)
    urls = args.connect or ",".join(m.swarm.vehicles)
    speedup = args.speedup if args.speedup is not None else (1.0 if urls else m.sitl.speedup)
    if urls and args.speedup not in (None, 1.0):
        raise FlyError("--speedup runs the embedded SITL faster; real vehicles fly in real time")
    if speedup <= 0:
        raise FlyError(f"--speedup must be greater than 0, not {speedup:g}")
    key_path = args.signing_key or m.swarm.signing_key_path(Path(args.mission).parent)
    key = load_key(key_path) if key_path is not None else None
    if args.out:
        parse_outs(args.out)  # a malformed --out is refused before anything starts
    if urls:
        parse_urls(urls)  # refuse a malformed connection string before anything starts
    else:
        for warning in mission_mod.check_feasible(m, m.sitl.count):
            print(f"{PROG}: warning: {warning}", file=sys.stderr)
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    log_dir = args.log_dir / f"{stamp}-{m.name}"
    log_dir.mkdir(parents=True, exist_ok=True)
    sitl = None
    if not urls:
        sitl = EmbeddedSitl(
            m,
            speedup,
            truth_log=log_dir / "truth.csv",
            signing_key=key_path,
            faults=log_dir / "faults.toml",
            state_dir=None if (log_dir / "sitl-state").exists() else log_dir / "sitl-state",
        )
        print(
            f"{PROG}: starting the embedded SITL: {sitl.count} vehicles on UDP "
            f"127.0.0.1:{sitl.base_port}-{sitl.base_port + sitl.count - 1}, x{speedup:g}"
        )
        sitl.start(log_dir / "sitl.log")
        urls = sitl.urls
    networks = sitl.networks if sitl is not None else [urls]
    try:
        return await _fly_connected(args, m, urls, networks, speedup, log_dir, sitl, key)
    finally:
        if sitl is not None:
            sitl.stop()


def _one_vehicle_each(urls: str) -> int | None:
    """Vehicles to wait for: one per udpout/tcp connection; None (wait and see) when a
    shared port or a radio may carry any number."""
    parsed = parse_urls(urls)
    if all(u.scheme in (Scheme.UDPOUT, Scheme.TCP) for u in parsed):
        return len(parsed)
    return None


def _add_truth(summary: dict, path: Path, vehicle_ids: list[int]) -> None:
    """The simulator's true closest approach of two airborne vehicles, into the summary."""
    from swarmgcs.truth import true_min_separation

    try:
        sep = true_min_separation(path, vehicle_ids=vehicle_ids)
    except (OSError, ValueError) as exc:  # the flight is over; say why the figure is missing
        print(f"{PROG}: warning: no true separation from {path}: {exc}", file=sys.stderr)
        return
    summary["true_min_separation_m"] = None if math.isinf(sep.min_m) else round(sep.min_m, 3)
    if math.isfinite(sep.min_m):
        a, b = sep.pair
        print(
            f"{PROG}: true minimum separation {sep.min_m:.2f} m (vehicles {a} and {b} at "
            f"t = {sep.t_s:.1f} s, the simulator's truth)"
        )


def _capacity_bytes_s(urls: str, baud: int | None) -> float | None:
    """Bytes/s the link carries: the serial links' baud rates (10 bits a byte), or the
    mission's [link] baud for a radio behind UDP/TCP; None when unknown (a network)."""
    if baud is not None:
        return baud / 10.0
    serial = [u.baud for u in parse_urls(urls) if u.scheme is Scheme.SERIAL]
    return sum(serial) / 10.0 if serial else None


def _ready_now(gcs: GroundStation) -> list[int]:
    """Vehicles heard, not lost, with a position and a 3D fix."""
    t = gcs.table
    return [
        s
        for s, r in sorted(t.rows.items())
        if not t.lost[r] and t.lat[r] == t.lat[r] and t.gps_fix[r] >= 3
    ]


async def _wait_ready(
    gcs: GroundStation, expected: int | None, min_vehicles: int | None = None
) -> list[int]:
    """The vehicles, once heard with a position and a fix. Refuses (FlyError) when separate
    vehicles share a system id: their commands and telemetry would be mixed up. When fewer
    than ``expected`` are ready in time, flies on with them if at least ``min_vehicles``
    are (naming the missing ones), else refuses naming them."""
    waiting = asyncio.ensure_future(
        gcs.wait_ready(
            count=expected,
            timeout=READY_TIMEOUT_S,
            min_fix=3,
            setup_timeout=READY_TIMEOUT_S + 2.0 * gcs.config.command_budget,
        )
    )
    try:
        while not waiting.done():
            await asyncio.wait({waiting}, timeout=0.2)
            first = gcs.first_duplicate
            if first is not None and (waiting.done() or gcs.now() - first >= DUPLICATE_SETTLE_S):
                raise FlyError(gcs.describe_duplicates())
    finally:
        waiting.cancel()
    try:
        return waiting.result()
    except TimeoutError as exc:
        ids = _ready_now(gcs)
        if expected is None or min_vehicles is None or len(ids) < min_vehicles:
            need = f" ([swarm] min_vehicles is {min_vehicles})" if min_vehicles else ""
            raise FlyError(
                f"vehicles not ready: {exc}{_missing(ids, expected)}{need}{_unsigned_hint(gcs)}"
            ) from None
        print(
            f"{PROG}: warning: {len(ids)} of {expected} vehicles ready{_missing(ids, expected)}; "
            f"flying with them ([swarm] min_vehicles is {min_vehicles})",
            file=sys.stderr,
        )
        return ids


def _signing_summary(gcs: GroundStation, signed: bool) -> dict:
    """Whether the flight was signed, and the frames the signing check dropped, in all and
    by system id (an attacker's, or a vehicle's without the key)."""
    by_id = gcs.signing_rejected()
    return {
        "signed": signed,
        "rejected_frames": sum(by_id.values()),
        "rejected_by_id": {str(k): v for k, v in by_id.items()},
    }


def _unsigned_hint(gcs: GroundStation) -> str:
    """ "; frames from 3, 5 dropped by the signing check ..." when signing kept some out."""
    ids = sorted(gcs.signing_rejected())
    if not ids:
        return ""
    return (
        f"; frames from system ids {compact_ids(ids)} were dropped by the signing check "
        "(unsigned or another key: `swarmgcs signing setup` gives vehicles the key)"
    )


def _missing(ids: list[int], expected: int | None) -> str:
    """ "; missing 13, 17-20" when the ids heard are a subset of 1..expected."""
    if expected is None or not ids or max(ids) > expected:
        return ""
    gone = sorted(set(range(1, expected + 1)) - set(ids))
    return f"; missing {compact_ids(gone)}" if gone else ""


async def _fly_connected(args, m, urls, networks, speedup, log_dir, sitl, key) -> int:
    origin = m.swarm.origin or (m.sitl.home if sitl is not None else None)
    # On the embedded SITL mission time is the simulator's own (it may not hold the
    # speed-up asked); real vehicles fly on the wall clock.
    clock = SimulatorClock(speedup) if sitl is not None else MissionClock(1.0)
    shared = m.swarm.count or _one_vehicle_each(urls)
    expected = m.sitl.count if sitl is not None else shared
    capacity = _capacity_bytes_s(urls, m.link.baud)
    plan = mission_mod.plan_streams(expected or 1, m.law.T, capacity, signed=key is not None)
    gcs = GroundStation(
        networks=networks,
        origin=origin,
        clock=clock,
        system_id=m.swarm.gcs_system_id,
        command_timeout=m.link.timeout,
        command_retries=m.link.retries,
        command_budget=m.link.budget,
        heartbeat_period=1.0 / m.link.heartbeat_rate,
        stream_rates=plan.rates,
        signing_key=key,
    )
    if plan.note:
        print(f"{PROG}: {plan.note}")
    interrupted = False
    async with gcs:
        forward = await start_forwarding(gcs, args.out)  # None without --out
        ids = await _wait_ready(gcs, expected, m.swarm.min_vehicles)
        if not ids:
            raise FlyError(f"no vehicle answered on {urls}")
        need = m.swarm.min_vehicles
        if need is not None and len(ids) < need:
            raise FlyError(f"{len(ids)} vehicles ready, [swarm] min_vehicles is {need}")
        if sitl is None:
            for warning in mission_mod.check_feasible(m, len(ids)):
                print(f"{PROG}: warning: {warning}", file=sys.stderr)
        print(f"{PROG}: {len(ids)} vehicles ready: {compact_ids(ids)}")
        print(f"{PROG}: {mission_mod.describe_budget(len(ids), m.law.T, key is not None)}")
        frame = gcs.origin
        loop = asyncio.get_running_loop()
        est = log_plan(m, len(ids), plan.rates, signed=key is not None)
        for line in describe_log(m, est, log_dir, _free_bytes(log_dir)):
            print(f"{PROG}: {line}", file=sys.stderr if line.startswith("warning") else sys.stdout)
        log_origin = (frame.lat, frame.lon, frame.alt) if frame else (0.0, 0.0, 0.0)
        log = make_flight_log(m, log_dir, ids, log_origin, est, flight_clock=gcs.now)
        gcs.add_tap(log.tlog)
        runner = Runner(m, gcs, ids, log=log)
        log.on_warning = warn_through(runner, loop)

        def on_signal() -> None:
            nonlocal interrupted
            if interrupted:
                print(f"{PROG}: already bringing the vehicles down; please wait", flush=True)
                return
            interrupted = True
            print(f"{PROG}: interrupted: holding, then landing every vehicle", flush=True)
            runner.request(Request(Command.INTERRUPT))

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal)
        try:
            if getattr(args, "tui", False):  # the TUI: progress shown, commands to runner.request
                from swarmgcs.tui.app import fly_with_tui

                summary, quit_early = await fly_with_tui(runner, on_interrupt=on_signal)
                interrupted = interrupted or quit_early
            else:
                summary = await runner.run()
            if sitl is not None and sitl.truth_log is not None and sitl.truth_log.exists():
                _add_truth(summary, sitl.truth_log, sitl.vehicle_ids)
            summary["signing"] = _signing_summary(gcs, key is not None)
            if forward is not None:
                summary["forward"] = forward.stats()
                print(f"{PROG}: {forward.describe()}")
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
            log.close(locals().get("summary"))
            print(f"{PROG}: {describe_log_written(log, runner.now(), est)}")
    from swarmgcs import report

    print(report.summary_table(summary))
    if not args.no_report:
        try:
            figures = report.write_figures(log_dir)
            print(f"{PROG}: {len(figures)} figures")
        except Exception as exc:  # the flight is over and logged; say why there are no figures
            print(f"{PROG}: warning: no figures: {type(exc).__name__}: {exc}", file=sys.stderr)
    print(f"{PROG}: log in {log_dir}")
    if interrupted:
        return 130
    return exit_code(summary)


def _free_bytes(directory: Path) -> int:
    """Bytes free on the disk that holds ``directory``."""
    return shutil.disk_usage(directory).free


def log_plan(
    m: mission_mod.Mission, n: int, stream_rates: dict[str, float], signed: bool = False
) -> flightlog.LogEstimate:
    """The flight log's estimate for ``n`` vehicles of mission ``m`` with the telemetry
    asked (``stream_rates``): the telemetry rate its [log] asks, or the highest that fits
    [log] max_gb_per_hour."""
    return flightlog.plan(
        n,
        m.law.T,
        stream_rates,
        telemetry_rate=m.log.telemetry_rate,
        max_bytes_per_hour=m.log.max_gb_per_hour * 1e9,
        rates_hz=mission_mod.LOG_RATES_HZ,
        heartbeat_rate=m.link.heartbeat_rate,
        record_rate=m.log.record_rate,
        compress=m.log.compress,
        signed=signed,
    )


def make_flight_log(
    m: mission_mod.Mission,
    log_dir: Path,
    ids: list[int],
    origin: tuple[float, float, float],
    est: flightlog.LogEstimate,
    *,
    free_bytes: Callable[[Path], int] = _free_bytes,
    clock: Callable[[], float] = time.time,
    flight_clock: Callable[[], float] | None = None,
) -> FlightLog:
    """The flight's log as the mission's [log] and the estimate (its telemetry rate) say.
    The tlog's stamps are ``clock``'s (wall time); its telemetry is thinned by
    ``flight_clock`` (the mission's seconds, so a speed-up, or a simulator slower than asked,
    keeps the same frames per second of flight)."""
    return FlightLog(
        log_dir,
        ids,
        origin=origin,
        mission_name=m.name,
        stage_names=[s.name for s in m.stages],
        stage_kinds=[s.kind for s in m.stages],
        clock=clock,
        flight_clock=flight_clock,
        telemetry_rate=est.telemetry_rate,
        record_rate=m.log.record_rate,
        compress=m.log.compress,
        gcs_system_id=m.swarm.gcs_system_id,
        free_bytes=free_bytes,
        warn_free_bytes=int(m.log.warn_free_gb * 1e9),
    )


def warn_through(
    runner: Runner, loop: asyncio.AbstractEventLoop
) -> Callable[[str, dict[str, Any]], None]:
    """The log's ``on_warning`` (called from its writer thread): the warning goes, on the
    loop, through ``runner.emit``, so it is an event in the log, a line in the TUI and on the
    terminal, like the runner's own."""

    def on_warning(text: str, fields: dict[str, Any]) -> None:
        try:
            loop.call_soon_threadsafe(functools.partial(runner.emit, "warning", text, **fields))
        except RuntimeError:  # the loop is closed: the flight is over, say it here
            print(f"{PROG}: warning: {text}", file=sys.stderr, flush=True)

    return on_warning


def _mb(x: float) -> str:
    return f"{x / 1e9:.1f} GB" if x >= 1e10 else f"{x / 1e6:.0f} MB"


def describe_log(
    m: mission_mod.Mission, est: flightlog.LogEstimate, log_dir: Path, free: int
) -> list[str]:
    """Before take-off: the log's size per hour and where it goes, then a warning when the
    free space would not hold the mission's longest duration (every stage's timeout), or
    an hour of it."""
    kept = (
        "every frame"
        if est.telemetry_rate is None
        else f"telemetry at {est.telemetry_rate:g} Hz a vehicle"
        + ("" if m.log.telemetry_rate is not None else " to fit [log] max_gb_per_hour")
    )
    record = "every tick" if m.log.record_rate is None else f"{m.log.record_rate:g} Hz"
    how = "compressed" if m.log.compress else "uncompressed"
    lines = [
        f"log: about {_mb(est.bytes_per_hour)} per hour in {log_dir} ({free / 1e9:.1f} GB "
        f"free; {how}, tlog {kept}, record {record})"
    ]
    lasts = free / est.bytes_s if est.bytes_s > 0 else math.inf
    planned = mission_mod.planned_duration_s(m)
    if lasts < planned:
        lines.append(
            f"warning: the free space holds about {_minutes(lasts)} of this log and the mission "
            f"may take {_minutes(planned)}: free some, or thin it ([log] telemetry_rate, "
            "record_rate)"
        )
    elif lasts < 3600.0:
        lines.append(f"warning: the free space holds about {_minutes(lasts)} of this log")
    if est.bytes_per_hour > m.log.max_gb_per_hour * 1e9 and m.log.telemetry_rate is None:
        lines.append(
            f"warning: even thinned the log takes more than [log] max_gb_per_hour = "
            f"{m.log.max_gb_per_hour:g}: set [log] record_rate"
        )
    return lines


def describe_log_written(log: FlightLog, flown_s: float, est: flightlog.LogEstimate) -> str:
    """After the flight: what the log took, per hour of the flight flown."""
    size = log.bytes_written()
    per_hour = size / flown_s * 3600.0 if flown_s > 0 else math.nan
    return (
        f"log: {_mb(size)} in {flown_s:.0f} s of flight, about {_mb(per_hour)} per hour "
        f"(estimated {_mb(est.bytes_per_hour)})"
    )


def _minutes(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "forever"
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


EXIT_LOSSES = 3


def exit_code(summary: dict) -> int:
    """0 a clean mission, 3 completed with losses, 1 anything else (see the module doc)."""
    if summary["result"] == "ok":
        return 0
    return EXIT_LOSSES if summary["result"] == COMPLETED_WITH_LOSSES else 1
