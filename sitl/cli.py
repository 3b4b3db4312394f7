"""``python -m sitl`` (and ``swarmgcs sitl``): N simulated ArduPilot copters on UDP or TCP.

Parses the options, places the vehicles, loads their saved parameters
(``--state-dir``), builds the world, the fleet and the link, prints one line per
vehicle, then serves until SIGINT or SIGTERM and exits 0. Bad options (and a
corrupt state file) give one line on stderr and exit 2; a runtime failure (a
port already taken) one line and exit 1; never a traceback.
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl.environment import GpsNoise
from sitl.geodesy import LocalTangentPlane
from sitl.params import AirframeError, load_airframe
from sitl.paramstore import ParamStore, StateError
from sitl.paramtable import PARAM_INDEX, PARAMS
from sitl.server import (
    Link,
    LinkError,
    Server,
    SharedPort,
    TcpVehiclePorts,
    VehiclePorts,
    parse_udp_url,
)
from sitl.vehicle import Fleet
from sitl.world import World

DEFAULT_HOME = (-35.363262, 149.165237, 584.0)
"""ArduPilot SITL's default home (CMAC, Canberra): lat, lon (deg), alt AMSL (m)."""
DEFAULT_BASE_PORT = 14541
MAX_SHARED_VEHICLES = 250
"""System ids 1-250 are vehicles; 255 is the ground station."""
MAX_PORT = 65535
SYSID_PARAM = "SYSID_THISMAV"
"""Read at boot: a saved value is the vehicle's system id after a restart, as ArduPilot."""
PROG = "sitl"


class UsageError(Exception):
    """A bad option: one line, exit 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise UsageError(message)


def _home(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not LAT,LON,ALT") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise argparse.ArgumentTypeError(f"'{text}': latitude or longitude out of range")
    return lat, lon, alt


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"'{text}' must be a positive number")
    return v


def _non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"'{text}' must be zero or more")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog=PROG,
        description="Simulated ArduPilot Copter vehicles (GUIDED, RTL, LAND, ...) on MAVLink/UDP.",
    )
    p.add_argument("--count", type=int, required=True, help="number of vehicles")
    p.add_argument(
        "--base-port",
        type=int,
        default=DEFAULT_BASE_PORT,
        help="vehicle i (1-based) listens on BASE_PORT + i - 1 (default %(default)s)",
    )
    p.add_argument(
        "--tcp",
        action="store_true",
        help="listen on TCP instead of UDP (as ArduPilot SITL): one client per vehicle at "
        "a time, a new one replaces the old",
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address the vehicle ports listen on (default %(default)s)",
    )
    p.add_argument(
        "--home",
        type=_home,
        default=DEFAULT_HOME,
        metavar="LAT,LON,ALT",
        help="origin and ground altitude AMSL (default {},{},{})".format(*DEFAULT_HOME),
    )
    p.add_argument(
        "--layout",
        choices=("random", "grid"),
        default="random",
        help="random: uniform, never closer than --min-separation; grid: rows of "
        "ceil(sqrt(COUNT)) (default %(default)s)",
    )
    p.add_argument(
        "--spread",
        type=_positive,
        default=None,
        metavar="METRES",
        help="side of the square the vehicles start in (default: fits the count)",
    )
    p.add_argument(
        "--min-separation",
        type=_non_negative,
        default=3.0,
        metavar="METRES",
        help="closest two vehicles may start (default %(default)s)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    p.add_argument(
        "--speedup",
        type=_positive,
        default=1.0,
        metavar="X",
        help="simulated time runs X times faster than the wall clock",
    )
    p.add_argument(
        "--gcs",
        default=None,
        metavar="URL",
        help="udpout:HOST:PORT or udpin:HOST:PORT: all vehicles on one link",
    )
    p.add_argument(
        "--state-dir",
        default=None,
        metavar="DIR",
        help="keep the parameters each vehicle is sent (PARAM_SET) in DIR/vehicle-<i>.json "
        "(i from 0) and load them at start, as ArduPilot SITL's eeprom.bin",
    )
    p.add_argument(
        "--airframe",
        default="f450",
        metavar="NAME|PATH",
        help="airframe TOML by name or path (default %(default)s)",
    )
    p.add_argument(
        "--gps-noise",
        action="store_true",
        help="GPS_RAW_INT carries a noisy, biased fix (positions stay the EKF truth)",
    )
    p.add_argument(
        "--stats-interval",
        type=_non_negative,
        default=0.0,
        metavar="S",
        help="print the achieved speed every S wall seconds (0: never)",
    )
    p.add_argument("--profile", default=None, help=argparse.SUPPRESS)
    return p


def default_spread(count: int, min_separation: float) -> float:
    """m: a square side that holds ``count`` vehicles at ``min_separation`` comfortably."""
    return max(20.0, 2.0 * max(min_separation, 1.0) * math.ceil(math.sqrt(count)))


def layout_positions(
    count: int, layout: str, spread: float, min_separation: float, rng: np.random.Generator
) -> np.ndarray:
    """(count, 2) m east, north offsets from home, within a square of side ``spread``.

    ``grid`` fills rows of ceil(sqrt(count)) evenly across the square; ``random``
    throws darts uniformly and rejects any closer than ``min_separation``.
    Raises ValueError when the square cannot hold them.
    """
    half = spread / 2.0
    if layout == "grid":
        cols = math.ceil(math.sqrt(count))
        rows = math.ceil(count / cols)
        step = spread / max(cols - 1, rows - 1, 1)
        if count > 1 and step < min_separation:
            raise ValueError(
                f"a {cols}x{rows} grid in {spread:g} m puts vehicles {step:.2f} m apart, "
                f"closer than --min-separation {min_separation:g}"
            )
        k = np.arange(count)
        xy = np.column_stack([k % cols, k // cols]) * step
        return xy - xy.mean(axis=0) if count > 1 else np.zeros((1, 2))
    placed = np.empty((0, 2))
    for _ in range(count):
        for _attempt in range(200):
            cand = rng.uniform(-half, half, size=(64, 2))
            if placed.size:
                d2 = ((cand[:, None, :] - placed[None, :, :]) ** 2).sum(axis=2)
                ok = np.flatnonzero(d2.min(axis=1) >= min_separation**2)
            else:
                ok = np.array([0])
            if ok.size:
                placed = np.vstack([placed, cand[ok[0]]])
                break
        else:
            raise ValueError(
                f"cannot place {count} vehicles {min_separation:g} m apart in a "
                f"{spread:g} m square; give a larger --spread"
            )
    return placed


@dataclass
class Sim:
    """Everything one SITL process runs."""

    world: World
    fleet: Fleet
    server: Server
    ltp: LocalTangentPlane
    store: ParamStore | None = None
    """The --state-dir parameters, if any."""


def system_ids(count: int) -> list[int]:
    """Vehicle i (1-based) is system id i; past 250 the ids wrap (own ports tell them apart)."""
    return [(i % MAX_SHARED_VEHICLES) + 1 for i in range(count)]


def build(args: argparse.Namespace) -> Sim:
    """Build the world, fleet, link and server from parsed options (sockets are bound here)."""
    if args.count < 1:
        raise UsageError("--count must be at least 1")
    if args.seed < 0:
        raise UsageError("--seed must be zero or more")
    if args.tcp and args.gcs is not None:
        raise UsageError("--tcp and --gcs cannot be used together (--gcs is one UDP link)")
    if args.gcs is None:
        last = args.base_port + args.count - 1
        if args.base_port < 1 or last > MAX_PORT:
            kind = "TCP" if args.tcp else "UDP"
            raise UsageError(f"ports {args.base_port}..{last} are not all valid {kind} ports")
    else:
        try:
            parse_udp_url(args.gcs)
        except ValueError as exc:
            raise UsageError(f"--gcs: {exc}") from None
        if args.count > MAX_SHARED_VEHICLES:
            raise UsageError(
                f"--gcs shares one link by system id: at most {MAX_SHARED_VEHICLES} vehicles"
            )
    try:
        frame = load_airframe(args.airframe)
    except AirframeError as exc:
        raise UsageError(str(exc)) from None
    rng = np.random.default_rng(args.seed)
    spread = args.spread or default_spread(args.count, args.min_separation)
    try:
        xy = layout_positions(args.count, args.layout, spread, args.min_separation, rng)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    store, saved = _load_state(args.state_dir, args.count)
    sysids = boot_sysids(system_ids(args.count), saved)
    if args.gcs is not None and len(set(sysids)) != len(sysids):
        raise UsageError(
            f"--gcs tells vehicles apart by system id, but {SYSID_PARAM} saved in "
            f"{args.state_dir} gives two vehicles the same"
        )
    positions = np.column_stack([xy, np.zeros(args.count)])
    north = np.full(args.count, np.pi / 2.0)  # heading north, as a SITL copter boots
    world = World(frame, positions, north, rng=rng, gps=GpsNoise() if args.gps_noise else None)
    ltp = LocalTangentPlane(*args.home)
    fleet = Fleet(world, ltp, sysids, unix_epoch_s=time.time())
    if store is not None:
        _restore(fleet, store, saved)
    server = Server(fleet, _link(fleet, args), speedup=args.speedup)
    return Sim(world, fleet, server, ltp, store)


def _link(fleet: Fleet, args: argparse.Namespace) -> Link:
    """The transport the options ask for (its sockets are bound here)."""
    if args.gcs is not None:
        return SharedPort(fleet, args.gcs)
    if args.tcp:
        return TcpVehiclePorts(fleet, args.host, args.base_port)
    return VehiclePorts(fleet, args.host, args.base_port)


def _load_state(directory: str | None, count: int) -> tuple[ParamStore | None, list[dict]]:
    """The --state-dir store and each vehicle's saved parameters (none without it)."""
    if directory is None:
        return None, [{} for _ in range(count)]
    try:
        store = ParamStore(directory)
        return store, [store.load(i) for i in range(count)]
    except StateError as exc:
        raise UsageError(str(exc)) from None


def boot_sysids(default: list[int], saved: list[dict[str, float]]) -> list[int]:
    """System ids at boot: a valid saved SYSID_THISMAV replaces vehicle i's default."""
    valid = PARAMS[PARAM_INDEX[SYSID_PARAM]].valid
    out = []
    for d, values in zip(default, saved, strict=True):
        v = values.get(SYSID_PARAM)
        out.append(round(v) if v is not None and valid(round(v)) else d)
    return out


def _restore(fleet: Fleet, store: ParamStore, saved: list[dict[str, float]]) -> None:
    """Apply the saved parameters as PARAM_SET would, then save every later PARAM_SET.

    An entry this SITL does not have, or a value it refuses, is skipped with a
    one-line warning (the file keeps it).
    """
    for i, values in enumerate(saved):
        for name, value in values.items():
            if not fleet.set_param(i, name, value):
                print(
                    f"{PROG}: warning: {store.path(i)}: {name} = {value:g} ignored "
                    "(no such parameter, or out of range)",
                    file=sys.stderr,
                )
    fleet.on_param_set = store.record


def _raise_fd_limit(need: int) -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = need + 64
    if soft != resource.RLIM_INFINITY and soft < want:
        target = want if hard == resource.RLIM_INFINITY else min(want, hard)
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))


def _print_vehicles(sim: Sim, args: argparse.Namespace) -> None:
    lat, lon, alt = sim.ltp.enu_to_geodetic(sim.world.position_enu)
    kept = f", parameters kept in {sim.store.directory}" if sim.store is not None else ""
    print(
        f"{PROG}: {sim.fleet.n} vehicles, airframe {sim.world.frame.name}, home "
        f"{args.home[0]:.7f},{args.home[1]:.7f},{args.home[2]:.2f}, layout {args.layout}, "
        f"seed {args.seed}, speedup {args.speedup:g}{kept}",
        flush=False,
    )
    link = sim.server.link
    lines = []
    for i in range(sim.fleet.n):
        e, n = sim.world.position_enu[i, :2]
        lines.append(
            f"vehicle {i + 1} sysid {sim.fleet.sysids[i]} {link.describe(i)} "
            f"lat {lat[i]:.7f} lon {lon[i]:.7f} alt {alt[i]:.2f} east {e:.2f} north {n:.2f}"
        )
    print("\n".join(lines))
    if link.kind == "tcp":
        last = args.base_port + sim.fleet.n - 1
        where = f"tcp {args.host}:{args.base_port}-{last}, one client per vehicle"
        print(f"{PROG}: ready on {where}, Ctrl-C to stop", flush=True)
    else:
        print(f"{PROG}: ready, Ctrl-C to stop", flush=True)


def _summary(sim: Sim) -> str:
    st = sim.server.stats
    t = sim.fleet.totals()
    link = sim.server.link
    ls = link.stats
    tcp = link.kind == "tcp"
    rx_unit, tx_unit = ("reads", "writes") if tcp else ("datagrams", "datagrams")
    clients = f"; {ls.connections} tcp clients, {ls.dropped_frames} frames dropped" if tcp else ""
    return (
        f"{PROG}: stopped at {sim.world.time_s:.2f} s simulated in {st.wall_s:.2f} s wall "
        f"(x{st.ratio:.2f}, cpu {st.cpu_s:.2f} s); rx {ls.datagrams_in} {rx_unit}, "
        f"{t['rx_messages']} handled, {t['rx_bad']} bad, "
        f"{t['rx_misaddressed'] + ls.misaddressed} misaddressed, {t['rx_unhandled']} unhandled, "
        f"{t['rx_ignored']} ignored; tx {ls.datagrams_out} {tx_unit}, "
        f"{ls.send_errors} send errors{clients}"
    )


class _Sampler:
    """A statistical CPU profiler (``--profile PATH``): a SIGPROF every millisecond of CPU.

    Each sample charges the innermost Python function ("self") and every function
    on the stack once ("inclusive"); numpy and socket time lands on the Python
    function that called it. Unlike cProfile it adds almost nothing per call, so
    the split between per-message Python and batched numpy stays true.
    """

    def __init__(self, path: str, interval_s: float = 0.001) -> None:
        self.path = path
        self.interval_s = interval_s
        self.own: dict[str, int] = {}
        self.incl: dict[str, int] = {}
        self.samples = 0

    @staticmethod
    def _name(code) -> str:
        return f"{Path(code.co_filename).name}:{code.co_firstlineno}({code.co_name})"

    def _on_sample(self, signum, frame) -> None:
        if frame is None:
            return
        self.samples += 1
        name = self._name(frame.f_code)
        self.own[name] = self.own.get(name, 0) + 1
        seen = set()
        while frame is not None:
            n = self._name(frame.f_code)
            if n not in seen:
                seen.add(n)
                self.incl[n] = self.incl.get(n, 0) + 1
            frame = frame.f_back

    def __enter__(self) -> _Sampler:
        signal.signal(signal.SIGPROF, self._on_sample)
        signal.setitimer(signal.ITIMER_PROF, self.interval_s, self.interval_s)
        return self

    def __exit__(self, *exc) -> None:
        signal.setitimer(signal.ITIMER_PROF, 0.0, 0.0)
        signal.signal(signal.SIGPROF, signal.SIG_IGN)
        total = max(self.samples, 1)
        lines = [f"{self.samples} samples of {self.interval_s * 1e3:g} ms CPU", "", "self:"]
        for name, k in sorted(self.own.items(), key=lambda kv: -kv[1])[:30]:
            lines.append(f"  {100.0 * k / total:5.1f}%  {name}")
        lines += ["", "inclusive:"]
        for name, k in sorted(self.incl.items(), key=lambda kv: -kv[1])[:40]:
            lines.append(f"  {100.0 * k / total:5.1f}%  {name}")
        Path(self.path).write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    stop = {"flag": False}

    def _on_signal(signum, frame) -> None:
        stop["flag"] = True

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    wake_r, wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
    signal.set_wakeup_fd(wake_w, warn_on_full_buffer=False)
    try:
        args = build_parser().parse_args(argv)
        _raise_fd_limit(args.count * (2 if args.tcp else 1))  # TCP: a listener and a client
        sim = build(args)
    except UsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except (LinkError, OSError) as exc:
        print(f"{PROG}: error: {exc.strerror or exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # never a traceback on the terminal
        print(f"{PROG}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    try:
        if stop["flag"]:
            return 0
        _print_vehicles(sim, args)

        def on_stats(st) -> None:
            w, s, c = st.history[-1]
            pw, ps, pc = st.history[-2] if len(st.history) > 1 else (0.0, 0.0, 0.0)
            dw = max(w - pw, 1e-9)
            print(
                f"{PROG}: stats wall {w:.1f} s sim {s:.2f} s ratio {(s - ps) / dw:.3f} "
                f"cpu {100.0 * (c - pc) / dw:.0f}%",
                flush=True,
            )

        def serve() -> None:
            sim.server.run(
                lambda: stop["flag"],
                stats_every_s=args.stats_interval,
                on_stats=on_stats if args.stats_interval > 0 else None,
                wakeup_fds=[wake_r],
            )

        if args.profile:
            with _Sampler(args.profile):
                serve()
        else:
            serve()
        print(_summary(sim), flush=True)
        return 0
    except Exception as exc:  # never a traceback on the terminal
        print(f"{PROG}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        sim.server.link.close()
        signal.set_wakeup_fd(-1)
        os.close(wake_r)
        os.close(wake_w)
