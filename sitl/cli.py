"""``python -m sitl`` (and ``swarmgcs sitl``): N simulated ArduPilot copters on UDP, TCP or
one serial line (a pseudo-terminal the simulator creates, or a terminal device it is given).

Parses the options, places the vehicles, loads their saved parameters and signing
keys (``--state-dir``) and the ``--signing-key``, builds the world, the fleet and the
link, prints one line per vehicle, then serves until SIGINT or SIGTERM and exits 0;
with ``--faults FILE`` the schedule's faults start and end on the way, one line each.
Bad options (and a corrupt state file, a bad key file or a bad fault schedule) give one
line on stderr and exit 2; a runtime failure (a port already taken) one line and exit 1;
never a traceback.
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

from sitl import faults as faults_mod
from sitl import impair, radio
from sitl.environment import GpsNoise
from sitl.geodesy import LocalTangentPlane
from sitl.gpserror import DEFAULT_TIME_CONSTANT_S, Glitch, PositionError, Wander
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
from sitl.signing import REJECT_COUNTERS, KeyFileError, KeyStore, load_key
from sitl.state import ARDUPILOT, PX4
from sitl.truthlog import TruthLog
from sitl.vehicle import Fleet
from sitl.world import World

DEFAULT_HOME = (-35.363262, 149.165237, 584.0)
"""ArduPilot SITL's default home (CMAC, Canberra): lat, lon (deg), alt AMSL (m)."""
DEFAULT_BASE_PORT = 14541
MAX_SHARED_VEHICLES = 250
"""System ids 1-250 are vehicles; 255 is the ground station."""
MAX_PORT = 65535
SYSID_PARAM = "SYSID_THISMAV"
PX4_SYSID_PARAM = "MAV_SYS_ID"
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


def _param_spec(text: str) -> tuple[str, float]:
    """--param NAME=VALUE: (NAME, VALUE), VALUE a finite number."""
    name, eq, value = text.partition("=")
    try:
        v = float(value) if eq and name else math.nan
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"'{text}': expected NAME=VALUE with a finite number")
    return name, v


def _non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"'{text}' must be zero or more")
    return v


def _fraction(text: str) -> float:
    v = _non_negative(text)
    if v > 1:
        raise argparse.ArgumentTypeError(f"'{text}' must be from 0 to 1")
    return v


def _at_least_one(text: str) -> float:
    v = _positive(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"'{text}' must be 1 or more")
    return v


def _whole_positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"'{text}' must be 1 or more")
    return v


def _link_rule(text: str) -> impair.LinkRule:
    try:
        return impair.parse_link_spec(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


AUTOPILOTS = {"ardupilot": ARDUPILOT, "px4": PX4}
"""--autopilot names -> MAV_AUTOPILOT."""


def _autopilot_of(text: str) -> tuple[frozenset[int] | None, str]:
    """--autopilot-of VEHICLES=NAME -> (1-based vehicle numbers or None for all, name)."""
    who, eq, name = text.partition("=")
    name = name.strip().lower()
    if not eq or name not in AUTOPILOTS:
        raise argparse.ArgumentTypeError(
            f"'{text}' is not VEHICLES=NAME with NAME one of {', '.join(AUTOPILOTS)}"
        )
    try:
        return impair.parse_vehicles(who), name
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def autopilots_of(args: argparse.Namespace) -> list[int]:
    """Every vehicle's MAV_AUTOPILOT: --autopilot, then each --autopilot-of in order (a
    later one wins). UsageError for a vehicle number past --count."""
    out = [AUTOPILOTS[args.autopilot]] * args.count
    for vehicles, name in args.autopilot_of or ():
        numbers = range(1, args.count + 1) if vehicles is None else sorted(vehicles)
        for v in numbers:
            if v > args.count:
                raise UsageError(f"--autopilot-of: vehicle {v} is past --count {args.count}")
            out[v - 1] = AUTOPILOTS[name]
    return out


def _glitch(text: str) -> Glitch:
    try:
        return Glitch.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


LINK_HELP = """\
Each vehicle's link, both directions unless a --link-spec says otherwise: "down" is
vehicle -> ground station (telemetry, ACKs), "up" ground station -> vehicle (commands,
setpoints). Applied per datagram (TCP: per write out, per read in, never reordered):
duplicated, queued for the --baud radio, lost, then delayed; a delayed datagram goes out
(or is handled) at the first 10 ms tick at or after its due time. All times are simulated
time; every draw comes from --seed. The counters are printed at exit.

--link-spec [VEHICLES:][DIRECTION:]KEY=VALUE[,KEY=VALUE...] (repeatable, applied in order
over the options above, a later one wins): VEHICLES all (default), 3, 1-4 or 2,5-7
(vehicle numbers as the start-up lines print them); DIRECTION down, up or both (default);
KEY one of loss, loss-burst, latency-ms, jitter-ms, jitter-dist, duplicate, baud,
queue-bytes (as the options; "_" for "-" also accepted). E.g. --link-spec
down:latency-ms=150,jitter-ms=40  --link-spec 3:loss=0.3,loss-burst=8"""

SIGNING_HELP = """\
MAVLink 2 signing (off by default). A vehicle with a 32-byte secret key signs every frame
it sends and handles only frames signed with its key whose timestamp is new: unsigned,
wrongly signed and replayed frames are dropped without an answer (RADIO_STATUS excepted,
as ArduPilot) and counted at exit. SETUP_SIGNING sets a vehicle's key while it is
disarmed (signed with the current key once it has one; an all-zero key turns signing
off). A vehicle's own timestamp is its simulated clock (the wall clock at start plus
simulated time, so ahead of the wall clock with --speedup above 1), raised by every
newer accepted timestamp; a new stream may be at most 60 s behind it."""

SERIAL_HELP = f"""\
As a telemetry radio in the field (a SiK on /dev/ttyUSB0 at 57600 baud): every vehicle on
one serial line, told apart by system id, raw 8N1. The simulator sends no faster than
--baud allows, each way (B/10 bytes/s, default {radio.DEFAULT_BAUD}; 0: no limit; per wall
second times --speedup), and queues at most --queue-bytes each way; a frame that does not
fit is dropped whole and counted in the stop line. The ground station opens the
printed device: swarmgcs fly MISSION --connect /dev/pts/N,57600. Per-vehicle --loss,
--latency-ms, ... apply on top, to each frame once it is through the line."""

FAULTS_HELP = """\
--faults FILE: a TOML list of [[fault]] tables, each started at the first tick at or after
"at" (simulated s) and ended "duration" s later (absent: for good), a line printed at each:
  kind = "link_down" | "motor" | "battery" | "gps_loss" | "reboot" | "refuse_arm"
  vehicles = [3, 4]   (system ids)    at = 20.0    duration = 10.0
  link_down: direction = "up" | "down" | "both" (default); motor: motor = 1 (1-4);
  battery: drop_v = 1.0 (volts lost at once) or drain = 5.0 (times faster);
  reboot: silent for duration (default 5 s), then back disarmed on the ground;
  refuse_arm: text = "PreArm: Compass not calibrated" (the failing pre-arm check)."""

GPS_HELP = """\
The error of the position the vehicles report (GLOBAL_POSITION_INT, GPS_RAW_INT,
LOCAL_POSITION_NED); the simulated truth, and the --truth-log, do not move."""


def _add_field_arguments(p: argparse.ArgumentParser) -> None:
    """The field conditions: link impairments, the reported position's error, the truth log."""
    g = p.add_argument_group("link impairments (off by default)", LINK_HELP)
    g.add_argument(
        "--loss",
        type=_fraction,
        default=0.0,
        metavar="P",
        help="mean fraction of datagrams lost, 0..1 (default 0)",
    )
    g.add_argument(
        "--loss-burst",
        type=_at_least_one,
        default=1.0,
        metavar="N",
        help="mean length, in datagrams, of a run of lost datagrams (Gilbert-Elliott: a "
        "good state that loses nothing, a bad one that loses all); up to 1/(1-P), and so "
        "the default 1, means independent losses",
    )
    g.add_argument(
        "--latency-ms",
        type=_non_negative,
        default=0.0,
        metavar="MS",
        help="mean one-way delay, ms (default 0)",
    )
    g.add_argument(
        "--jitter-ms",
        type=_non_negative,
        default=0.0,
        metavar="MS",
        help="spread of the delay, ms: uniform within +-MS of the latency, or the standard "
        "deviation of a normal; never below 0; reorders datagrams (default 0)",
    )
    g.add_argument(
        "--jitter-dist",
        choices=impair.JITTER_DISTRIBUTIONS,
        default="uniform",
        help="the jitter's distribution (default %(default)s)",
    )
    g.add_argument(
        "--duplicate",
        type=_fraction,
        default=0.0,
        metavar="P",
        help="fraction of datagrams delivered twice, 0..1; the copy has its own queue "
        "slot, loss and delay (default 0)",
    )
    g.add_argument(
        "--baud",
        type=_non_negative,
        default=None,
        metavar="B",
        help="a serial radio of B bit/s, so B/10 bytes/s (8N1; 57600 -> 5760 B/s), sending "
        "one datagram after another; 0: no limit (default 0). With --serial-pty or "
        f"--serial-device: the shared line's rate, each way (default {radio.DEFAULT_BAUD})",
    )
    g.add_argument(
        "--queue-bytes",
        type=_whole_positive,
        default=impair.DEFAULT_QUEUE_BYTES,
        metavar="N",
        help="bytes that may wait for the --baud radio (the one on the air included); a "
        "datagram (on a serial line: a frame) that does not fit is dropped (default "
        "%(default)s)",
    )
    g.add_argument(
        "--link-spec",
        type=_link_rule,
        action="append",
        default=[],
        metavar="SPEC",
        help="per-direction or per-vehicle settings, see above (repeatable)",
    )
    g = p.add_argument_group("reported position (off by default)", GPS_HELP)
    g.add_argument(
        "--gps-wander",
        type=_non_negative,
        default=0.0,
        metavar="M",
        help="EKF-like wander of the reported horizontal position: east and north each a "
        "Gauss-Markov random walk of standard deviation M metres (default 0: none)",
    )
    g.add_argument(
        "--gps-wander-tau",
        type=_positive,
        default=DEFAULT_TIME_CONSTANT_S,
        metavar="S",
        help="correlation time of the wander, simulated s (default %(default)g)",
    )
    g.add_argument(
        "--gps-white",
        type=_non_negative,
        default=0.0,
        metavar="M",
        help="white noise on each report, standard deviation M metres east and north "
        "each (default 0)",
    )
    g.add_argument(
        "--gps-glitch",
        type=_glitch,
        action="append",
        default=[],
        metavar="V:T0:T1:N,E,U",
        help="vehicles V (3, 1-4, 2,5-7 or all) report a position offset N m north, E m "
        "east, U m up from simulated time T0 s (included) to T1 s (not); e.g. "
        "3:20:23:200,0,0; glitches that overlap add up (repeatable)",
    )
    g = p.add_argument_group("faults (none by default)", FAULTS_HELP)
    g.add_argument(
        "--faults",
        default=None,
        metavar="FILE",
        help="faults on a schedule of simulated time (see above)",
    )
    g = p.add_argument_group("truth")
    g.add_argument(
        "--truth-log",
        default=None,
        metavar="FILE",
        help="write every vehicle's true position at 10 Hz of simulated time as CSV "
        "(t_s,sysid,lat,lon,alt_m,east_m,north_m,up_m; ENU in m from --home, lat/lon in "
        "deg, alt in m AMSL), flushed at least once a wall second",
    )


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog=PROG,
        description="Simulated ArduPilot Copter (GUIDED, RTL, LAND, ...) or PX4 (--autopilot "
        "px4: OFFBOARD, AUTO.TAKEOFF, AUTO.LAND, AUTO.RTL, ...) vehicles on MAVLink over UDP, "
        "TCP or one serial line.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--count", type=int, required=True, help="number of vehicles")
    p.add_argument(
        "--autopilot",
        choices=tuple(AUTOPILOTS),
        default="ardupilot",
        help="every vehicle's personality: ardupilot (ArduCopter 4.5: GUIDED, RTL, LAND, "
        "FS_GCS_*, C-cast parameters) or px4 (PX4 1.15: main/sub custom modes, AUTO.TAKEOFF "
        "with MIS_TAKEOFF_ALT, OFFBOARD while setpoints stream (COM_OF_LOSS_T, COM_OBL_RC_ACT), "
        "NAV_DLL_ACT, bytewise PX4 parameters) (default %(default)s)",
    )
    p.add_argument(
        "--autopilot-of",
        type=_autopilot_of,
        action="append",
        default=None,
        metavar="VEHICLES=NAME",
        help="these vehicles' personality instead (repeatable, a later one wins; VEHICLES "
        "as --link-spec's: 3, 1-4, 2,5-7, 1-based), e.g. --autopilot-of 3-4=px4 for a "
        "mixed fleet",
    )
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
    g = p.add_argument_group("serial link (a telemetry radio)", SERIAL_HELP)
    g.add_argument(
        "--serial-pty",
        action="store_true",
        help="all vehicles on one serial line, a pseudo-terminal pair created here; the "
        "device to open (/dev/pts/N) is printed in the ready line",
    )
    g.add_argument(
        "--serial-device",
        default=None,
        metavar="PATH",
        help="all vehicles on this terminal device instead (one end of a socat pty pair, "
        "or a serial port wired to the ground station's), opened raw and locked",
    )
    p.add_argument(
        "--state-dir",
        default=None,
        metavar="DIR",
        help="keep the parameters each vehicle is sent (PARAM_SET) in DIR/vehicle-<i>.json "
        "(i from 0) and load them at start, as ArduPilot SITL's eeprom.bin",
    )
    p.add_argument(
        "--param",
        action="append",
        type=_param_spec,
        default=[],
        metavar="NAME=VALUE",
        help="a parameter default of every vehicle that has it, set at boot before the "
        "--state-dir values (repeatable; as ArduPilot SITL's --defaults file)",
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
    g = p.add_argument_group("signing", SIGNING_HELP)
    g.add_argument(
        "--signing-key",
        default=None,
        metavar="FILE",
        help="every vehicle signs with the key in FILE (exactly 32 raw bytes) from the "
        "start; without it, a key a vehicle was sent by SETUP_SIGNING is kept with "
        "--state-dir (DIR/signing-<i>.key, mode 0600) and loaded at start; this option "
        "overrides those",
    )
    p.add_argument("--profile", default=None, help=argparse.SUPPRESS)
    _add_field_arguments(p)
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
    truth: TruthLog | None = None
    """The --truth-log, if any."""
    keys: KeyStore | None = None
    """The --state-dir signing keys, if any."""
    signing_source: str | None = None
    """Where the start's signing keys came from (None: no vehicle signs at start)."""
    faults: faults_mod.Faults | None = None
    """The --faults schedule, if any."""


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
    serial = serial_link(args)
    if serial:
        if args.serial_pty and args.serial_device is not None:
            raise UsageError(
                "--serial-pty creates a pseudo-terminal, --serial-device takes one: "
                "give one of them"
            )
        other = "--gcs" if args.gcs is not None else "--tcp" if args.tcp else None
        if other is not None:
            raise UsageError(f"{other} and a serial link cannot be used together")
        if args.count > MAX_SHARED_VEHICLES:
            raise UsageError(
                f"a serial link shares one line by system id: at most {MAX_SHARED_VEHICLES} "
                "vehicles"
            )
    elif args.gcs is None:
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
    autopilots = autopilots_of(args)
    schedule = _load_faults(args.faults)
    store, saved = _load_state(args.state_dir, args.count)
    keystore, keys, signing_source = _load_keys(args)
    sysids = boot_sysids(system_ids(args.count), saved, autopilots)
    if (args.gcs is not None or serial) and len(set(sysids)) != len(sysids):
        shared = "--gcs" if args.gcs is not None else "a serial link"
        raise UsageError(
            f"{shared} tells vehicles apart by system id, but {SYSID_PARAM} saved in "
            f"{args.state_dir} gives two vehicles the same"
        )
    positions = np.column_stack([xy, np.zeros(args.count)])
    north = np.full(args.count, np.pi / 2.0)  # heading north, as a SITL copter boots
    world = World(frame, positions, north, rng=rng, gps=GpsNoise() if args.gps_noise else None)
    ltp = LocalTangentPlane(*args.home)
    fleet = Fleet(world, ltp, sysids, unix_epoch_s=time.time(), autopilots=autopilots)
    apply_param_defaults(fleet, dict(args.param))
    if store is not None:
        _restore(fleet, store, saved)
    for i, key in enumerate(keys):
        if key is not None:
            fleet.set_signing_key(i, key)
    if keystore is not None:
        fleet.on_signing_key = keystore.save
    faults = None
    if schedule is not None:
        try:
            faults = faults_mod.Faults(
                schedule, fleet, seed=args.seed, announce=_announce, source=args.faults
            )
        except faults_mod.FaultError as exc:
            raise UsageError(f"--faults {exc}") from None
    impairment, position_error = field_conditions(args, args.count)
    fleet.telemetry.position_error = position_error
    link = _link(fleet, args)
    link.impair = impairment
    server = Server(fleet, link, speedup=args.speedup)
    truth = None
    if args.truth_log is not None:
        try:
            truth = TruthLog(args.truth_log, world, ltp, sysids)
        except OSError as exc:
            link.close()
            raise UsageError(f"--truth-log {args.truth_log}: {exc.strerror or exc}") from None
        server.after_tick.append(truth.tick)
    return Sim(world, fleet, server, ltp, store, truth, keystore, signing_source, faults)


def _load_faults(path: str | None) -> tuple[faults_mod.Fault, ...] | None:
    """The --faults schedule (None without it); UsageError naming the file, fault and key."""
    if path is None:
        return None
    try:
        return faults_mod.load(path)
    except faults_mod.FaultError as exc:
        raise UsageError(f"--faults {exc}") from None


def _announce(line: str) -> None:
    """A fault's start or end line, on stdout at once."""
    print(f"{PROG}: {line}", flush=True)


def serial_link(args: argparse.Namespace) -> bool:
    """Every vehicle on one serial line (--serial-pty or --serial-device)."""
    return bool(getattr(args, "serial_pty", False) or getattr(args, "serial_device", None))


def serial_baud(args: argparse.Namespace) -> float:
    """bit/s of the shared serial line: --baud, else the radio's usual 57600."""
    return radio.DEFAULT_BAUD if args.baud is None else args.baud


def link_base(args: argparse.Namespace) -> impair.ChannelSpec:
    """The link settings of the flat options (--loss ... --queue-bytes) for each vehicle's
    channel; on a serial line --baud is the line's, not each vehicle's."""
    baud = 0.0 if args.baud is None or serial_link(args) else args.baud
    try:
        return impair.ChannelSpec(
            loss=args.loss,
            loss_burst=args.loss_burst,
            latency_ms=args.latency_ms,
            jitter_ms=args.jitter_ms,
            jitter_dist=args.jitter_dist,
            duplicate=args.duplicate,
            baud=baud,
            queue_bytes=args.queue_bytes,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def field_conditions(
    args: argparse.Namespace, count: int
) -> tuple[impair.Impairment | None, PositionError | None]:
    """The link impairments and the reported position's error the options ask for
    (None, None by default: the links and the telemetry are then exactly as without).
    Raises UsageError naming the option at fault."""
    serial = serial_link(args)
    if serial:
        for rule in args.link_spec:
            if "baud" in rule.values or "queue_bytes" in rule.values:
                raise UsageError(
                    f"--link-spec '{rule.text}': on a serial line every vehicle shares its rate "
                    "and queue: set them with --baud and --queue-bytes"
                )
    try:
        down, up = impair.channel_specs(count, link_base(args), args.link_spec)
    except ValueError as exc:
        raise UsageError(f"--link-spec {exc}") from None
    # a stream (TCP, a serial line) keeps its order: jitter delays but never reorders
    impairment = impair.Impairment.build(down, up, seed=args.seed, fifo=args.tcp or serial)
    wander = Wander(args.gps_wander, args.gps_wander_tau, args.gps_white)
    try:
        error = PositionError(count, wander=wander, glitches=args.gps_glitch, seed=args.seed)
    except ValueError as exc:
        raise UsageError(f"--gps-glitch: {exc}") from None
    return impairment, error if error.active else None


def _link(fleet: Fleet, args: argparse.Namespace) -> Link:
    """The transport the options ask for (its sockets are bound here)."""
    if args.gcs is not None:
        return SharedPort(fleet, args.gcs)
    if serial_link(args):
        baud, queue, speedup = serial_baud(args), args.queue_bytes, args.speedup

        def line_clock() -> float:  # the wall's, at the simulator's pace
            return time.monotonic() * speedup

        common = {"baud": baud, "queue_bytes": queue, "clock": line_clock}
        if args.serial_pty:
            master, slave, path = radio.open_pty(baud)
            return radio.SerialLink(fleet, master, path, hold=slave, created=True, **common)
        fd = radio.open_device(args.serial_device, baud)
        return radio.SerialLink(fleet, fd, args.serial_device, **common)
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


def _load_keys(
    args: argparse.Namespace,
) -> tuple[KeyStore | None, list[bytes | None], str | None]:
    """The --state-dir key store, each vehicle's key at start (--signing-key for all, else
    the saved ones) and where they came from; UsageError naming a bad key file."""
    keystore = KeyStore(args.state_dir) if args.state_dir is not None else None
    try:
        if args.signing_key is not None:
            return keystore, [load_key(args.signing_key)] * args.count, args.signing_key
        if keystore is None:
            return None, [None] * args.count, None
        keys = [keystore.load(i) for i in range(args.count)]
    except KeyFileError as exc:
        raise UsageError(str(exc)) from None
    source = str(keystore.directory) if any(k is not None for k in keys) else None
    return keystore, keys, source


def boot_sysids(
    default: list[int], saved: list[dict[str, float]], autopilots: list[int] | None = None
) -> list[int]:
    """System ids at boot: a valid saved SYSID_THISMAV (PX4: MAV_SYS_ID) replaces vehicle
    i's default."""
    valid = PARAMS[PARAM_INDEX[SYSID_PARAM]].valid
    out = []
    kinds = autopilots or [ARDUPILOT] * len(default)
    for d, values, kind in zip(default, saved, kinds, strict=True):
        v = values.get(PX4_SYSID_PARAM if kind == PX4 else SYSID_PARAM)
        out.append(round(v) if v is not None and valid(round(v)) else d)
    return out


def apply_param_defaults(fleet: Fleet, params: dict[str, float]) -> None:
    """Parameter defaults (--param NAME=VALUE) on every vehicle that has NAME, by
    PARAM_SET's rules (integers rounded, the range checked); UsageError for a name no
    vehicle has, or a value a vehicle refuses."""
    for name, value in params.items():
        known = [i for i in range(fleet.n) if fleet.has_param(i, name)]
        if not known:
            raise UsageError(f"--param {name}={value:g}: no vehicle has a parameter {name}")
        for i in known:
            if not fleet.set_param(i, name, value):
                raise UsageError(
                    f"--param {name}={value:g}: vehicle {i + 1} refuses {value:g} (out of range)"
                )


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
    kinds = sim.fleet.states.autopilot.tolist()
    if PX4 in kinds:
        names = {v: k for k, v in AUTOPILOTS.items()}
        parts = []
        for kind in (ARDUPILOT, PX4):
            rows = [i + 1 for i, k in enumerate(kinds) if k == kind]
            if rows:
                parts.append(f"{names[kind]} {_ranges(rows)}")
        print(f"{PROG}: autopilots: {', '.join(parts)}")
    if sim.signing_source is not None:
        rows = [i + 1 for i, k in enumerate(sim.fleet.signing.keys) if k is not None]
        print(f"{PROG}: signing: vehicles {_ranges(rows)}, key from {sim.signing_source}")
    for line in field_lines(sim, args):
        print(f"{PROG}: {line}")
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
    elif link.kind == "serial":
        what = "pseudo-terminal" if link.created else "device"
        rate = f"{link.baud:g} baud" if link.baud > 0 else "no rate limit"
        print(
            f"{PROG}: serial {what} {link.device}: {sim.fleet.n} vehicles by system id, "
            f"{rate} ({link.baud / impair.BITS_PER_BYTE:g} B/s each way), queue "
            f"{args.queue_bytes} B each way"
        )
        print(f"{PROG}: ready on serial {link.url}, Ctrl-C to stop", flush=True)
    else:
        print(f"{PROG}: ready, Ctrl-C to stop", flush=True)


def field_lines(sim: Sim, args: argparse.Namespace) -> list[str]:
    """The start-up lines of the field conditions in force (none by default)."""
    out = []
    imp = sim.server.link.impair
    if imp is not None:
        for d, label in ((imp.down, "vehicle->gcs (down)"), (imp.up, "gcs->vehicle (up)")):
            kinds: dict[str, list[int]] = {}
            for i, spec in enumerate(d.specs):
                kinds.setdefault(spec.describe(), []).append(i + 1)
            if len(kinds) == 1:
                out.append(f"link {label}: {next(iter(kinds))}")
            else:
                for text, vehicles in kinds.items():
                    out.append(f"link {label} vehicles {_ranges(vehicles)}: {text}")
    pe = sim.fleet.telemetry.position_error
    if pe is not None:
        if pe.wander is not None:
            w = pe.wander
            out.append(
                f"reported position wanders: {w.sigma_m:g} m per axis east and north, "
                f"tau {w.time_constant_s:g} s, white {w.white_m:g} m"
            )
        for g in pe.glitches:
            who = "all" if g.vehicles is None else _ranges(sorted(g.vehicles))
            out.append(
                f"gps glitch: vehicles {who} from {g.start_s:g} s to {g.end_s:g} s: "
                f"{g.north_m:g} m north, {g.east_m:g} m east, {g.up_m:g} m up"
            )
    if sim.faults is not None:
        n = len(sim.faults.faults)
        out.append(f"faults: {n} scheduled from {args.faults}")
    if sim.truth is not None:
        out.append(f"truth log {sim.truth.path} at {1.0 / sim.truth.period_s:g} Hz")
    return out


def _ranges(numbers: list[int]) -> str:
    """[1, 2, 3, 5] -> '1-3,5'."""
    out, start, prev = [], None, None
    for v in [*numbers, None]:
        if start is not None and (v is None or v != prev + 1):
            out.append(f"{start}" if start == prev else f"{start}-{prev}")
            start = None
        if start is None:
            start = v
        prev = v
    return ",".join(out)


def field_summary(sim: Sim) -> list[str]:
    """The exit lines of the field conditions (the impairments' counters, the truth log)."""
    out = []
    if sim.server.link.kind == "serial":
        out.append(sim.server.link.summary())
    if sim.server.link.impair is not None:
        out += sim.server.link.impair.summary_lines()
    if sim.faults is not None:
        f = sim.faults
        out.append(f"faults: {f.started} of {len(f.faults)} started, {f.ended} ended")
    if sim.truth is not None:
        out.append(f"truth log {sim.truth.path}: {sim.truth.rows} rows")
    return out


def _summary(sim: Sim) -> str:
    st = sim.server.stats
    t = sim.fleet.totals()
    link = sim.server.link
    ls = link.stats
    tcp = link.kind == "tcp"
    stream = tcp or link.kind == "serial"
    rx_unit, tx_unit = ("reads", "writes") if stream else ("datagrams", "datagrams")
    clients = f"; {ls.connections} tcp clients, {ls.dropped_frames} frames dropped" if tcp else ""
    if link.kind == "serial":
        clients = f"; {link.dropped()}"
    refused = [t[name] for name in REJECT_COUNTERS]
    signing = ""
    if any(refused) or sim.fleet.signing.active or sim.signing_source is not None:
        unsigned, bad_signature, replay = refused
        signing = (
            f"; signing refused {unsigned} unsigned, {bad_signature} bad signature, {replay} replay"
        )
    return (
        f"{PROG}: stopped at {sim.world.time_s:.2f} s simulated in {st.wall_s:.2f} s wall "
        f"(x{st.ratio:.2f}, cpu {st.cpu_s:.2f} s); rx {ls.datagrams_in} {rx_unit}, "
        f"{t['rx_messages']} handled, {t['rx_bad']} bad, "
        f"{t['rx_misaddressed'] + ls.misaddressed} misaddressed, {t['rx_unhandled']} unhandled, "
        f"{t['rx_ignored']} ignored; tx {ls.datagrams_out} {tx_unit}, "
        f"{ls.send_errors} send errors{clients}{signing}"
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
        if sim.truth is not None:
            sim.truth.close()
        print(_summary(sim), flush=not field_summary(sim))
        for line in field_summary(sim):
            print(f"{PROG}: {line}", flush=True)
        return 0
    except Exception as exc:  # never a traceback on the terminal
        print(f"{PROG}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        sim.server.link.close()
        if sim.truth is not None:
            sim.truth.close()
        signal.set_wakeup_fd(-1)
        os.close(wake_r)
        os.close(wake_w)
