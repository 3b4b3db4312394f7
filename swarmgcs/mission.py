"""Mission files: the schema (frozen dataclasses), loading, and the checks before flight.

A mission is a TOML file (docs/missions.md; missions/square_triangle.toml is the
commented example):

    [swarm]     which vehicles (connection strings; none: the embedded SITL), GCS id, origin
    [sitl]      the embedded simulator used when no vehicles are named
    [control]   the formation law's period, gains, limits, assignment cost, topology
    [[stage]]   in order: takeoff, formation (any number), land or rtl
    [safety]    abort separation, geofence, what to do when a vehicle is lost or a stage times out
    [log]       what the flight log keeps (compression, telemetry and record rates) and the
                disk it may take

Unknown keys and wrong types are refused with the file, the line and the key.
:func:`check_feasible` refuses, before anything arms, a mission that cannot work.
"""

from __future__ import annotations

import enum
import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swarmgcs import formations
from swarmgcs import safety as rules
from swarmgcs.config import ConfigError, Document, build
from swarmgcs.control import LawError, LawParams
from swarmgcs.link.signatures import SIGNATURE_BYTES


class MissionError(ConfigError):
    """The mission file is malformed, or the mission cannot be flown as written."""


@dataclass(frozen=True)
class Swarm:
    vehicles: tuple[str, ...] = ()
    """Connection strings (``udpout:127.0.0.1:14541-14560``, ``tcp:HOST:PORT``, ...);
    empty: start the embedded SITL of [sitl]."""
    gcs_system_id: int = field(default=255, metadata={"min": 1, "max": 255})
    """The ground station's MAVLink system id (ArduPilot's MAV_GCS_SYSID, SYSID_MYGCS before
    4.7, defaults to 255)."""
    origin: tuple[float, float, float] | None = None
    """(lat deg, lon deg, alt m AMSL) of the local ENU origin; default: the SITL home,
    or the first vehicle's home position."""
    count: int | None = field(default=None, metadata={"min": 1})
    """Vehicles to expect when a shared link (a radio, a udpin port) carries several;
    default: one per udpout/tcp connection, or whoever answers on a shared link."""
    min_vehicles: int | None = field(default=None, metadata={"min": 1})
    """The fewest vehicles the mission flies on with when some do not answer a command
    (mode, arming, take-off; default: all of them) or, when set, are lost in flight."""
    signing_key: str | None = None
    """MAVLink 2 signing key file (32 bytes, ``swarmgcs keygen``; relative to the mission
    file): every message sent is signed, and frames from the vehicles that are unsigned,
    signed with another key or replayed are dropped. The embedded SITL gets the same key."""

    def signing_key_path(self, base_dir: Path) -> Path | None:
        """The key file, relative paths taken from ``base_dir`` (the mission's folder)."""
        if self.signing_key is None:
            return None
        p = Path(self.signing_key).expanduser()
        return p if p.is_absolute() else base_dir / p


@dataclass(frozen=True)
class LinkSettings:
    """[link]: how commands are resent over a lossy radio (mission seconds)."""

    timeout: float = field(default=1.0, metadata={"positive": True})
    """s: the first wait for a command's answer, until a round trip has been measured."""
    retries: int = field(default=10, metadata={"min": 0})
    """Resends of a command (or parameter exchange) before its vehicle is reported."""
    budget: float = field(default=20.0, metadata={"positive": True})
    """s: the most time one command may take in all (resends back off 1.5x up to 3 s)."""
    heartbeat_rate: float = field(default=4.0, metadata={"positive": True})
    """Hz of the ground station's HEARTBEAT: the vehicles' GCS failsafe (5 s) trips only if
    every one in that time is lost (1 Hz over a 30 % bursty radio trips it every few
    minutes on some vehicle of twenty)."""
    baud: int | None = field(default=None, metadata={"min": 1})
    """bit/s of the radio when it sits behind UDP or TCP (serial links use their own baud
    rate): with it the link budget is checked and streams are trimmed to fit."""


@dataclass(frozen=True)
class SitlLink:
    """[sitl.link]: the embedded SITL's radio, each direction (rehearse a field link)."""

    loss: float = field(default=0.0, metadata={"min": 0.0, "max": 1.0})
    """Mean fraction of datagrams lost."""
    loss_burst: float = field(default=1.0, metadata={"min": 1.0})
    """Mean run of lost datagrams (1: independent losses; more: Gilbert-Elliott bursts)."""
    latency_ms: float = field(default=0.0, metadata={"min": 0.0})
    """ms: mean one-way delay."""
    jitter_ms: float = field(default=0.0, metadata={"min": 0.0})
    """ms: uniform +/- around the latency (it reorders datagrams)."""
    duplicate: float = field(default=0.0, metadata={"min": 0.0, "max": 1.0})
    """Fraction of datagrams sent twice."""
    baud: int = field(default=0, metadata={"min": 0})
    """bit/s of the radio (0: no limit); a datagram that overflows its queue is dropped."""

    def argv(self) -> list[str]:
        """The `python -m sitl` options for this link (none when it is perfect)."""
        out: list[str] = []
        for flag, value, default in (
            ("--loss", self.loss, 0.0),
            ("--loss-burst", self.loss_burst, 1.0),
            ("--latency-ms", self.latency_ms, 0.0),
            ("--jitter-ms", self.jitter_ms, 0.0),
            ("--duplicate", self.duplicate, 0.0),
            ("--baud", self.baud, 0),
        ):
            if value != default:
                out += [flag, f"{value:g}"]
        return out


@dataclass(frozen=True)
class GpsGlitch:
    """[[sitl.glitch]]: one vehicle reports a position offset for a while (its truth
    does not move)."""

    vehicle: int = field(default=1, metadata={"min": 1})
    """Vehicle number (its system id)."""
    start: float = field(default=0.0, metadata={"min": 0.0})
    """s of simulated time the glitch starts."""
    end: float = field(default=0.0, metadata={"min": 0.0})
    """s it ends."""
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """m north, east, up added to what the vehicle reports."""

    def spec(self) -> str:
        n, e, u = self.offset
        return f"{self.vehicle}:{self.start:g}:{self.end:g}:{n:g},{e:g},{u:g}"


FAULT_KINDS = ("link_down", "motor", "battery", "gps_loss", "reboot", "refuse_arm")
_FAULT_KEYS = {
    "link_down": ("direction",),
    "motor": ("motor",),
    "battery": ("drop_v", "drain"),
    "gps_loss": (),
    "reboot": (),
    "refuse_arm": ("text",),
}
"""The keys of [[sitl.fault]] that belong to one kind only."""


@dataclass(frozen=True)
class SitlFault:
    """[[sitl.fault]]: a fault the embedded SITL injects at a simulated time (it is given
    them as `python -m sitl --faults FILE`, whose schema these keys are)."""

    kind: str = field(default="link_down", metadata={"choices": FAULT_KINDS})
    """link_down, motor (the vehicle falls), battery, gps_loss, reboot or refuse_arm."""
    vehicles: tuple[int, ...] = ()
    """Vehicle ids it strikes."""
    at: float = field(default=0.0, metadata={"min": 0.0})
    """s of simulated time it starts."""
    duration: float | None = field(default=None, metadata={"positive": True})
    """s it lasts; none: for good (reboot: the silence before it is back, 5 s)."""
    direction: str | None = field(default=None, metadata={"choices": ("up", "down", "both")})
    """link_down: ground station -> vehicle (up), vehicle -> ground station (down), both."""
    motor: int | None = field(default=None, metadata={"min": 1, "max": 4})
    """motor: which motor stops."""
    drop_v: float | None = field(default=None, metadata={"positive": True})
    """battery: a sudden drop of the pack's voltage (V)..."""
    drain: float | None = field(default=None, metadata={"positive": True})
    """battery: ...or the charge drains this many times faster."""
    text: str | None = None
    """refuse_arm: the failing pre-arm check's STATUSTEXT."""

    def toml(self) -> str:
        """This fault as a [[fault]] table of the simulator's --faults file."""
        lines = [
            "[[fault]]",
            f'kind = "{self.kind}"',
            f"vehicles = [{', '.join(str(v) for v in self.vehicles)}]",
            f"at = {self.at!r}",
        ]
        for key in ("duration", "direction", "motor", "drop_v", "drain", "text"):
            value = getattr(self, key)
            if value is not None:
                lines.append(f"{key} = {json.dumps(value)}")
        return "\n".join(lines) + "\n"


def _check_faults(doc: Document, faults: tuple[SitlFault, ...]) -> None:
    for i, f in enumerate(faults):
        where = f"sitl.fault[{i}]"
        if not f.vehicles:
            raise doc.error(f"{where}.vehicles", "must name at least one vehicle")
        if any(v < 1 for v in f.vehicles):
            raise doc.error(f"{where}.vehicles", "vehicle ids are 1 or more")
        for kind, keys in _FAULT_KEYS.items():
            for key in keys:
                if kind != f.kind and getattr(f, key) is not None:
                    raise doc.error(f"{where}.{key}", f"belongs to kind '{kind}', not '{f.kind}'")
        if f.kind == "battery" and (f.drop_v is None) == (f.drain is None):
            raise doc.error(f"{where}.kind", "a battery fault takes one of drop_v or drain")


AUTOPILOTS = ("ardupilot", "px4")
"""The simulator's personalities ([sitl] autopilot, and a list key of each name)."""


def _ranges(ids: list[int]) -> str:
    """Sorted vehicle numbers as the simulator's VEHICLES: 1-4,7,9-10."""
    parts: list[str] = []
    start = prev = ids[0]
    for v in [*ids[1:], None]:
        if v is not None and v == prev + 1:
            prev = v
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if v is not None:
            start = prev = v
    return ",".join(parts)


def _check_autopilots(doc: Document, s: Sitl) -> None:
    named: dict[int, str] = {}
    for name in AUTOPILOTS:
        ids = getattr(s, name)
        for k, v in enumerate(ids):
            where = f"sitl.{name}[{k}]"
            if not 1 <= v <= s.count:
                raise doc.error(where, f"vehicle {v} is not one of 1..{s.count} ([sitl] count)")
            if v in named:
                other = named[v]
                why = "twice" if other == name else f"in both sitl.{other} and sitl.{name}"
                raise doc.error(where, f"vehicle {v} is named {why}")
            named[v] = name
        if ids and name == s.autopilot:
            raise doc.error(
                f"sitl.{name}",
                f"every vehicle is already {name} (sitl.autopilot = '{s.autopilot}'); "
                "list the vehicles of the other personality",
            )


@dataclass(frozen=True)
class Sitl:
    count: int = field(default=20, metadata={"min": 1, "max": 5000})
    """Number of simulated vehicles (system ids 1..count; past 250 a network of 250 each:
    vehicle id network * 256 + system id)."""
    home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)
    """(lat deg, lon deg, alt m AMSL) of the simulated home."""
    layout: str = field(default="random", metadata={"choices": ("random", "grid")})
    """How the vehicles stand on the ground before take-off."""
    spread: float = field(default=40.0, metadata={"positive": True})
    """m: the side of the square they stand in."""
    min_separation: float = field(default=3.0, metadata={"min": 0.0})
    """m: no two vehicles start closer than this."""
    seed: int = 1
    """Random seed of the layout, the GPS noise and everything else random in the SITL."""
    speedup: float = field(default=1.0, metadata={"positive": True})
    """Simulated time runs this many times faster than the wall clock."""
    link: SitlLink = field(default_factory=SitlLink)
    """[sitl.link]: loss, latency, jitter, duplication and bandwidth of every vehicle's link."""
    glitch: tuple[GpsGlitch, ...] = ()
    """[[sitl.glitch]]: scheduled GPS glitches."""
    fault: tuple[SitlFault, ...] = ()
    """[[sitl.fault]]: scheduled faults (link down, motor, battery, GPS loss, reboot, a
    pre-arm check that fails), in simulated time."""
    gps_wander: float = field(default=0.0, metadata={"min": 0.0})
    """m: std of the slow wander of the reported position (an EKF's error; 0: none)."""
    airframe: str = "f450"
    """Airframe name (sitl/airframes) or path to an airframe TOML file."""
    params: dict[str, float] = field(
        default_factory=dict,
        metadata={
            "key_pattern": r"[A-Z][A-Z0-9_]{0,15}",
            "key_problem": "is not a parameter name (capitals, digits and _, at most 16)",
        },
    )
    """Parameter defaults of every simulated vehicle that has the parameter, e.g.
    ``params = { LAND_SPEED = 150 }`` (`python -m sitl --param NAME=VALUE`): set at boot,
    before the values a --state-dir saved; the simulator refuses a name no vehicle has or a
    value out of its range."""
    base_port: int = field(default=14541, metadata={"min": 1024, "max": 65000})
    """UDP port of vehicle 1; vehicle i listens on base_port + i - 1."""
    autopilot: str = field(default="ardupilot", metadata={"choices": AUTOPILOTS})
    """The simulator's personality of every vehicle not named below: ArduPilot Copter or
    PX4 (`python -m sitl --autopilot`)."""
    px4: tuple[int, ...] = ()
    """Vehicle numbers (1..count) simulated as PX4 whatever `autopilot` says (a mixed
    fleet; `python -m sitl --autopilot-of VEHICLES=px4`)."""
    ardupilot: tuple[int, ...] = ()
    """Vehicle numbers simulated as ArduPilot whatever `autopilot` says."""

    def autopilots(self) -> list[str]:
        """Each vehicle's personality, vehicle 1 first."""
        out = [self.autopilot] * self.count
        for name in AUTOPILOTS:
            for v in getattr(self, name):
                out[v - 1] = name
        return out

    def param_argv(self) -> list[str]:
        """The `python -m sitl --param` options for ``params``, each value exact (a whole
        number without its ``.0``)."""
        out = []
        for name, value in self.params.items():
            text = str(int(value)) if value.is_integer() else repr(value)
            out += ["--param", f"{name}={text}"]
        return out

    def autopilot_argv(self) -> list[str]:
        """The `python -m sitl` options for the personalities (none: all ArduPilot)."""
        out = [] if self.autopilot == "ardupilot" else ["--autopilot", self.autopilot]
        for name in AUTOPILOTS:
            ids = sorted(getattr(self, name))
            if ids:
                out += ["--autopilot-of", f"{_ranges(ids)}={name}"]
        return out


@dataclass(frozen=True)
class Control:
    """The formation law. Unset keys take the law's defaults (swarmgcs.control.LawParams)."""

    T: float = field(default=0.1, metadata={"positive": True, "max": 1.0})
    """s: sampling period of the law and the setpoint stream."""
    law: str = field(default="normalised", metadata={"choices": ("normalised", "paper")})
    """``normalised`` (the well-posed default) or ``paper`` (eq. 15 with raw sums)."""
    cost: str = field(default="squared", metadata={"choices": ("squared", "distance")})
    """Assignment cost: sum of squared distances (default) or of distances (eq. 1)."""
    topology: str = field(default="complete", metadata={"choices": ("complete", "knn", "radius")})
    """Consensus graph."""
    k_f: float | None = None
    """1/s: consensus gain (normalised law)."""
    k_g: float | None = None
    """1/s: anchor gain toward the assigned goal."""
    k_v: float | None = None
    """Velocity-consensus gain (normalised law)."""
    k_p: float | None = None
    """1/s: consensus gain of the paper's law."""
    k_d: float | None = None
    """Velocity gain of the paper's law."""
    v_max: float | None = None
    """m/s: common speed limit."""
    alpha: float | None = None
    """m/s: repulsion gain."""
    beta: float | None = None
    """1/m: repulsion exponent scale."""
    r_s: float | None = None
    """m: repulsion radius (each vehicle's safety radius is r_s / 2)."""
    k_neighbours: int | None = None
    """knn topology: neighbours per vehicle."""
    neighbour_radius: float | None = None
    """m, radius topology: consensus range."""

    def law_params(self) -> LawParams:
        given = {
            name: getattr(self, name)
            for name in ("k_f", "k_g", "k_v", "k_p", "k_d", "v_max", "alpha", "beta", "r_s")
            if getattr(self, name) is not None
        }
        if self.k_neighbours is not None:
            given["k_neighbours"] = self.k_neighbours
        if self.neighbour_radius is not None:
            given["neighbour_radius_m"] = self.neighbour_radius
        return LawParams(law=self.law, T=self.T, topology=self.topology, **given)


@dataclass(frozen=True)
class Safety:
    abort_separation: float = field(default=1.0, metadata={"min": 0.0})
    """m: two vehicles closer than this abort the mission (hold, then land)."""
    geofence_radius: float = field(default=300.0, metadata={"positive": True})
    """m: horizontal distance from the origin no goal may exceed (less the fence's margin,
    ``safety.FENCE_MARGIN_M``); in flight every setpoint is held inside it too."""
    geofence_max_altitude: float = field(default=120.0, metadata={"positive": True})
    """m above the origin no goal or take-off may exceed (less the fence's margin); in flight
    every setpoint is held under it too."""
    on_lost: str = field(default="continue", metadata={"choices": rules.choices(rules.OnLost)})
    """A vehicle lost in flight: ``continue`` re-assigns the others and flies on (the lost
    vehicle's own failsafe acts), ``land`` or ``rtl`` ends the mission for all."""
    on_regained: str = field(default="land", metadata={"choices": rules.choices(rules.OnRegained)})
    """A lost vehicle heard again while still in the air: ``land`` it where it is (its own
    failsafe has usually switched it to LAND already; it stays out of the formation) or
    ``rejoin`` (put back in the guided mode and re-assigned, in a formation stage; in any
    other stage it is landed). Heard again on the ground, it is marked landed."""
    on_timeout: str = field(default="land", metadata={"choices": rules.choices(rules.OnTimeout)})
    """A stage that does not complete in its timeout: land all, RTL all, or go on."""
    end: str = field(default="land", metadata={"choices": rules.choices(rules.End)})
    """How an aborted or interrupted mission brings the vehicles down."""
    gps_max_speed: float = field(default=20.0, metadata={"positive": True})
    """m/s: a reported position further than this speed (plus ``gps_error_m``) from the last
    believed one is not believed: the vehicle is held (BRAKE) and the others keep clear."""
    gps_error_m: float = field(default=5.0, metadata={"min": 0.0})
    """m: GPS error allowed on top of the motion."""
    gps_rejoin_s: float = field(default=3.0, metadata={"positive": True})
    """s: plausible reports (and a 3D fix) for this long, and a held vehicle rejoins."""
    lost_keepout_cap_m: float = field(default=10.0, metadata={"min": 0.0})
    """m: a lost vehicle's keep-out grows by its last speed times the time since it was
    heard (for at most ``lost_keepout_coast_s``), up to this much (the column below it is
    kept clear too: it may be landing)."""
    lost_keepout_coast_s: float = field(default=5.0, metadata={"min": 0.0})
    """s: how long a lost vehicle may fly on at its last speed, so how long its keep-out
    grows: an autopilot stops a guided target not renewed (ArduPilot GUID_TIMEOUT 3 s,
    PX4 COM_OF_LOSS_T 1 s) and brakes, then holds or lands where it stopped."""
    lost_keepout_margin_m: float = field(default=2.0, metadata={"min": 0.0})
    """m: added to every lost vehicle's keep-out radius (its size, the GPS error)."""
    lost_keepout_s: float = field(default=120.0, metadata={"min": 0.0})
    """s: how long after it was last heard a lost vehicle is kept clear of (0: never); by
    then a failsafe has landed it."""
    battery_takeoff_pct: float = field(default=30.0, metadata={"min": 0.0, "max": 100.0})
    """%: a vehicle whose reported battery (SYS_STATUS) is under this before arming is not
    taken off: named with its charge and left out while ``[swarm] min_vehicles`` remain
    (0: never; unknown charge: flown, its autopilot's own arming check decides)."""
    battery_land_pct: float = field(default=15.0, metadata={"min": 0.0, "max": 100.0})
    """%: a vehicle in the mission whose reported battery (SYS_STATUS) falls below this is
    taken out and landed (or RTL, ``battery_action``) while the others fly on (0: never)."""
    battery_action: str = field(
        default="land", metadata={"choices": rules.choices(rules.BatteryAction)}
    )
    """What a vehicle under ``battery_land_pct`` does: land where it is, or RTL."""
    gcs_failsafe: str = field(
        default="land", metadata={"choices": rules.choices(rules.GcsFailsafe)}
    )
    """What a vehicle does if the ground station falls silent in flight: before arming,
    each family's GCS failsafe is set (ArduPilot FS_GCS_ENABLE 5 or 1, PX4 NAV_DLL_ACT 3
    or 2); ``keep`` leaves the vehicle's own setting."""

    def __post_init__(self) -> None:
        """The policies, read as strings (the loader checks them against ``choices``),
        become their enums here, the one place: ``swarmgcs.safety``'s ``OnLost``,
        ``OnRegained``, ``OnTimeout``, ``End``, ``BatteryAction``, ``GcsFailsafe``
        (string enums: ``policy == "land"`` still holds). A value that is none of them
        raises ValueError."""
        for name, policy in _POLICIES.items():
            object.__setattr__(self, name, policy(getattr(self, name)))

    @property
    def fence(self) -> rules.Fence:
        """The geofence of ``geofence_radius`` and ``geofence_max_altitude``."""
        return rules.Fence(self.geofence_radius, self.geofence_max_altitude)


_POLICIES: dict[str, type[enum.StrEnum]] = {
    "on_lost": rules.OnLost,
    "on_regained": rules.OnRegained,
    "on_timeout": rules.OnTimeout,
    "end": rules.End,
    "battery_action": rules.BatteryAction,
    "gcs_failsafe": rules.GcsFailsafe,
}
"""``Safety``'s policy fields and their enums."""


@dataclass(frozen=True)
class TakeoffStage:
    kind: str
    altitude: float = field(default=10.0, metadata={"positive": True})
    """m above home."""
    timeout: float = field(default=60.0, metadata={"positive": True})
    """s: the stage fails if not every vehicle reaches its altitude in this time."""
    name: str = "takeoff"


@dataclass(frozen=True)
class FormationStage:
    kind: str
    shape: str = field(default="square", metadata={"choices": formations.SHAPES})
    spacing: float = field(default=5.0, metadata={"positive": True})
    """m between neighbouring goals."""
    heading: float = 0.0
    """deg, compass: the direction the formation's front faces."""
    centre: tuple[float, float] = (0.0, 0.0)
    """(east, north) m from the origin."""
    altitude: float = field(default=30.0, metadata={"min": 0.0})
    """m above the origin."""
    rows: int | None = None
    """grid: rows."""
    cols: int | None = None
    """grid: vehicles per row."""
    offsets: tuple[tuple[float, ...], ...] | None = None
    """custom: (x, y[, z]) m in the formation frame."""
    offsets_csv: str | None = None
    """custom: a CSV file of offsets, relative to the mission file."""
    tolerance: float = field(default=0.5, metadata={"positive": True})
    """m: RMS formation error under which the formation counts as achieved."""
    hold: float = field(default=3.0, metadata={"min": 0.0})
    """s: how long the error must stay under the tolerance."""
    timeout: float = field(default=90.0, metadata={"positive": True})
    """s: the stage fails if the formation is not held by then."""
    name: str = ""

    def spec(self, base_dir: Path) -> formations.FormationSpec:
        offsets = self.offsets
        if self.offsets_csv is not None:
            offsets = formations.read_offsets_csv(base_dir / self.offsets_csv)
        return formations.FormationSpec(
            shape=self.shape,
            spacing_m=self.spacing,
            heading_deg=self.heading,
            centre=self.centre,
            altitude_m=self.altitude,
            rows=self.rows,
            cols=self.cols,
            offsets=offsets,
        )


@dataclass(frozen=True)
class LandStage:
    kind: str
    timeout: float = field(default=120.0, metadata={"positive": True})
    """s: the stage fails if not every vehicle has landed and disarmed by then."""
    name: str = "land"


@dataclass(frozen=True)
class LogSettings:
    """[log]: what the flight log keeps and how much disk it may take (swarmgcs/flightlog.py).

    Every command, ACK, STATUSTEXT, vehicle HEARTBEAT (mode and arming), parameter, mission
    item and landed state is always in the tlog, and the record keeps every tick unless
    ``record_rate`` says otherwise; what is thinned is the rest of the telemetry."""

    compress: bool = True
    """gzip the tlog and the record as they are written (flight.tlog.gz, record.i32.gz, the
    record in mm); false: the plain flight.tlog and record.f32 (about 3x the disk)."""
    telemetry_rate: float | None = field(default=None, metadata={"min": 0.0})
    """Hz: keep the telemetry in the tlog (positions, attitude, status, the setpoints sent,
    our HEARTBEATs) at most this often per vehicle and message type; 0: every frame.
    Unset: every frame while the log's estimate fits ``max_gb_per_hour``, else the highest of
    10, 5, 2, 1, 0.5 Hz that fits."""
    record_rate: float | None = field(default=None, metadata={"positive": True})
    """Hz: rows of the flight record at most this often; unset: every tick (what
    ``swarmgcs tune`` needs)."""
    max_gb_per_hour: float = field(default=2.0, metadata={"positive": True})
    """GB (10^9 bytes) per hour of flight the log may take when ``telemetry_rate`` is unset."""
    warn_free_gb: float = field(default=1.0, metadata={"min": 0.0})
    """GB: during the flight, say so (once) when the free space for the log falls under
    this, or would last less than 10 minutes at the log's rate."""


LOG_RATES_HZ = (10.0, 5.0, 2.0, 1.0, 0.5)
"""Telemetry rates tried, highest first, when [log] telemetry_rate is unset and every frame
would not fit [log] max_gb_per_hour."""


def planned_duration_s(mission: Mission) -> float:
    """s of mission time the mission may take at most: every stage's timeout (a formation
    stage ends at its timeout even if it never holds)."""
    return float(sum(s.timeout for s in mission.stages))


STAGE_KINDS: dict[str, type] = {
    "takeoff": TakeoffStage,
    "formation": FormationStage,
    "land": LandStage,
    "rtl": LandStage,
}
Stage = TakeoffStage | FormationStage | LandStage


@dataclass(frozen=True)
class Mission:
    path: Path
    name: str
    swarm: Swarm
    sitl: Sitl
    control: Control
    link: LinkSettings
    stages: tuple[Stage, ...]
    safety: Safety
    log: LogSettings = field(default_factory=LogSettings)

    @property
    def law(self) -> LawParams:
        return self.control.law_params()

    @property
    def uses_sitl(self) -> bool:
        return not self.swarm.vehicles


def load(path: str | Path) -> Mission:
    """Read and validate a mission file; raises MissionError with file, line and key."""
    path = Path(path)
    doc = Document(path, error=MissionError)
    data: dict[str, Any] = doc.data
    known = {"name", "swarm", "sitl", "control", "link", "stage", "safety", "log"}
    for key in data:
        if key not in known:
            raise doc.error(key, f"unknown key (known: {', '.join(sorted(known))})")
    name = data.get("name", path.stem)
    if not isinstance(name, str):
        raise doc.error("name", "must be a string")
    sections = {}
    sections_of = (
        ("swarm", Swarm),
        ("sitl", Sitl),
        ("control", Control),
        ("link", LinkSettings),
        ("safety", Safety),
        ("log", LogSettings),
    )
    for key, cls in sections_of:
        table = data.get(key, {})
        if not isinstance(table, dict):
            raise doc.error(key, "must be a table")
        sections[key] = build(doc, cls, table, key)
    stages = _stages(doc, data.get("stage"))
    _check_faults(doc, sections["sitl"].fault)
    _check_autopilots(doc, sections["sitl"])
    try:
        sections["control"].law_params()
    except LawError as exc:
        raise doc.error("control", str(exc)) from None
    return Mission(path=path, name=name, stages=stages, **sections)


def _stages(doc: Document, raw: Any) -> tuple[Stage, ...]:
    if raw is None:
        raise doc.error("stage", "a mission needs [[stage]] tables (takeoff, formation, land)")
    if not isinstance(raw, list):
        raise doc.error("stage", "must be written as [[stage]] tables")
    out: list[Stage] = []
    for i, table in enumerate(raw):
        where = f"stage[{i}]"
        kind = table.get("kind")
        if kind not in STAGE_KINDS:
            listed = ", ".join(f"'{k}'" for k in STAGE_KINDS)
            raise doc.error(f"{where}.kind", f"must be one of {listed}, not {kind!r}")
        stage = build(doc, STAGE_KINDS[kind], table, where)
        if isinstance(stage, FormationStage) and not stage.name:
            stage = _renamed(stage, f"{stage.shape}")
        if isinstance(stage, LandStage) and kind == "rtl" and stage.name == "land":
            stage = _renamed(stage, "rtl")
        out.append(stage)
    kinds = [s.kind for s in out]
    if kinds[0] != "takeoff":
        raise doc.error("stage[0].kind", "the first stage must be 'takeoff'")
    if kinds[-1] not in ("land", "rtl"):
        raise doc.error(f"stage[{len(out) - 1}].kind", "the last stage must be 'land' or 'rtl'")
    for i, kind in enumerate(kinds[1:-1], start=1):
        if kind != "formation":
            raise doc.error(
                f"stage[{i}].kind", "stages between takeoff and land must be 'formation'"
            )
    return tuple(out)


def _renamed(stage: Any, name: str) -> Any:
    from dataclasses import replace

    return replace(stage, name=name)


def check_feasible(mission: Mission, n_vehicles: int) -> list[str]:
    """Refuse a mission that cannot work, before anything arms; return warnings.

    Raises MissionError naming the stage and key for: goals outside the geofence (less
    its margin, ``safety.FENCE_MARGIN_M``: in flight setpoints are held inside that),
    goals closer than r_s (twice each vehicle's safety radius), a take-off above
    the fence, more goals than vehicles in a custom formation, and law settings that
    the stability check rejects.
    """
    from swarmgcs import stability

    law = mission.law
    warnings: list[str] = []
    fence = mission.safety.fence
    doc = Document(mission.path, error=MissionError)
    for i, stage in enumerate(mission.stages):
        where = f"stage[{i}]"
        if isinstance(stage, TakeoffStage) and stage.altitude > fence.inner_altitude_m:
            raise doc.error(
                f"{where}.altitude",
                f"take-off altitude {stage.altitude:g} m is above the geofence's "
                f"{fence.max_altitude_m:g} m less its {fence.margin_m:g} m margin",
            )
        if not isinstance(stage, FormationStage):
            continue
        try:
            spec = stage.spec(mission.path.parent)
            goals = formations.goals(spec, n_vehicles, safety_radius_m=law.r_s)
        except (formations.FormationError, OSError) as exc:
            key = "spacing" if "spacing" in str(exc) else "shape"
            raise doc.error(f"{where}.{key}", str(exc)) from None
        if goals.shape[0] < n_vehicles and stage.shape == "custom":
            warnings.append(
                f"{where} ({stage.name}): {goals.shape[0]} goals for {n_vehicles} vehicles: "
                f"{n_vehicles - goals.shape[0]} vehicles will hold where they are"
            )
        radius = np.hypot(goals[:, 0], goals[:, 1]).max()
        top = goals[:, 2].max()
        if radius > fence.inner_radius_m or top > fence.inner_altitude_m:
            raise doc.error(
                f"{where}.centre",
                f"formation '{stage.name}' puts a goal {radius:.0f} m from the origin and "
                f"{top:.0f} m up, outside the geofence ({fence.describe()}: setpoints are "
                "held inside it)",
            )
    verdict = stability.check(law, n_vehicles)
    if not verdict.ok:
        raise doc.error("control", verdict.message)
    if verdict.warning:
        warnings.append(verdict.message)
    return warnings


def link_budget_bytes_per_s(n: int, period_s: float, signed: bool = False) -> tuple[float, float]:
    """(up, down) bytes/s the mission needs on the radio: one setpoint per vehicle per
    tick plus the GCS heartbeat up; GLOBAL_POSITION_INT at 1/T plus heartbeat and
    SYS_STATUS at 1 Hz per vehicle down. Frame sizes are measured with pymavlink; signed,
    every frame carries 13 bytes more."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.WIRE_PROTOCOL_VERSION = "2.0"
    # representative values: MAVLink 2 trims trailing zero bytes, so zeros would undercount
    lat, lon = 473977420, 85455940
    setpoint = len(
        mavlink.MAVLink_set_position_target_global_int_message(
            12345, 1, 1, 6, 0x0DC0, lat, lon, 30.0, 1.5, -2.0, 0.1, 0, 0, 0, 0, 0
        ).pack(mav)
    )
    heartbeat = len(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav))
    position = len(
        mavlink.MAVLink_global_position_int_message(
            12345, lat, lon, 518000, 30000, 150, -200, 10, 9000
        ).pack(mav)
    )
    status = len(
        mavlink.MAVLink_sys_status_message(
            0x3F, 0x3F, 0x3F, 250, 11800, 1200, 87, 0, 0, 0, 0, 0, 0
        ).pack(mav)
    )
    if signed:
        setpoint, heartbeat, position, status = (
            x + SIGNATURE_BYTES for x in (setpoint, heartbeat, position, status)
        )
    up = n * setpoint / period_s + heartbeat
    down = n * (position / period_s + heartbeat + status)
    return up, down


UNNEEDED_STREAMS = (
    "ATTITUDE",
    "VFR_HUD",
    "RAW_IMU",
    "SCALED_IMU2",
    "SCALED_IMU3",
    "SCALED_PRESSURE",
    "SCALED_PRESSURE2",
    "SYSTEM_TIME",
    "POWER_STATUS",
    "MEMINFO",
    "NAV_CONTROLLER_OUTPUT",
    "MISSION_CURRENT",
    "SERVO_OUTPUT_RAW",
    "RC_CHANNELS",
    "RC_CHANNELS_RAW",
    "AHRS",
    "AHRS2",
    "EKF_STATUS_REPORT",
    "VIBRATION",
    "BATTERY_STATUS",
    "LOCAL_POSITION_NED",
    "POSITION_TARGET_GLOBAL_INT",
    "TERRAIN_REPORT",
    "ESC_TELEMETRY_1_TO_4",
)
"""What an ArduPilot vehicle streams by default that the mission never reads."""


@dataclass(frozen=True)
class StreamPlan:
    """The telemetry the ground station asks each vehicle for, and why."""

    rates: dict[str, float]
    """Message -> Hz (0: turned off)."""
    tight: bool
    """The link's capacity is short of what the default plan needs."""
    note: str
    """One line for the operator: capacity, need, what was set."""


@functools.cache
def _frame_bytes() -> dict[str, int]:
    """Bytes on the wire of each message the ground station asks for (MAVLink 2, unsigned,
    representative values: MAVLink 2 trims trailing zeros, so zeros would undercount)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.WIRE_PROTOCOL_VERSION = "2.0"
    msgs = {
        "HEARTBEAT": mavlink.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3),
        "GLOBAL_POSITION_INT": mavlink.MAVLink_global_position_int_message(
            12345, 473977420, 85455940, 518000, 30000, 150, -200, 10, 9000
        ),
        "SYS_STATUS": mavlink.MAVLink_sys_status_message(
            0x3F, 0x3F, 0x3F, 250, 11800, 1200, 87, 0, 0, 0, 0, 0, 0
        ),
        "GPS_RAW_INT": mavlink.MAVLink_gps_raw_int_message(
            12345678, 3, 473977420, 85455940, 518000, 90, 120, 30, 9000, 14
        ),
        "EXTENDED_SYS_STATE": mavlink.MAVLink_extended_sys_state_message(0, 2),
    }
    return {name: len(m.pack(mav)) for name, m in msgs.items()}


def stream_bytes_per_s(n: int, rates: dict[str, float], signed: bool = False) -> float:
    """Bytes/s ``n`` vehicles send down when each streams ``rates`` (plus its 1 Hz
    HEARTBEAT); a message the ground station does not know the size of counts 40 bytes.
    Signed, every frame carries 13 bytes more."""
    size = _frame_bytes()
    extra = SIGNATURE_BYTES if signed else 0
    per = size["HEARTBEAT"] + extra
    per += sum((size.get(k, 40) + extra) * r for k, r in rates.items() if r > 0)
    return n * per


def plan_streams(
    n: int, period_s: float, capacity_bytes_s: float | None, signed: bool = False
) -> StreamPlan:
    """The streams for ``n`` vehicles at T = ``period_s`` over a link that carries
    ``capacity_bytes_s`` (None: unknown, a LAN or loopback). The default asks for position
    at 2/T and status at 1-2 Hz. When that does not fit in 80 % of the capacity, position
    drops to 1/T, the status messages to 0.5 Hz, and every default stream the mission does
    not read is turned off; if even that does not fit, the note says which T would."""
    rich = {
        "GLOBAL_POSITION_INT": 2.0 / period_s,
        "SYS_STATUS": 1.0,
        "GPS_RAW_INT": 1.0,
        "EXTENDED_SYS_STATE": 2.0,
    }
    if capacity_bytes_s is None:
        return StreamPlan(rich, False, "")
    usable = 0.8 * capacity_bytes_s
    down = stream_bytes_per_s(n, rich, signed)
    if down <= usable:
        return StreamPlan(
            rich, False, f"link budget: {down / 1000:.1f} of {usable / 1000:.1f} kB/s"
        )
    lean = {
        "GLOBAL_POSITION_INT": 1.0 / period_s,
        "SYS_STATUS": 0.5,
        "GPS_RAW_INT": 0.5,
        "EXTENDED_SYS_STATE": 0.5,
        **{name: 0.0 for name in UNNEEDED_STREAMS},
    }
    up, _ = link_budget_bytes_per_s(n, period_s, signed)
    need = max(up, stream_bytes_per_s(n, lean, signed))
    note = (
        f"link budget tight: {n} vehicles at T = {period_s:g} s need {need / 1000:.1f} kB/s "
        f"of {usable / 1000:.1f} usable: position asked at {1.0 / period_s:g} Hz, status "
        f"at 0.5 Hz, {len(UNNEEDED_STREAMS)} unneeded streams turned off"
    )
    if need > usable:

        def fits(t: float) -> bool:
            return (
                max(
                    link_budget_bytes_per_s(n, t, signed)[0],
                    stream_bytes_per_s(n, {**lean, "GLOBAL_POSITION_INT": 1.0 / t}, signed),
                )
                <= usable
            )

        lo, hi = period_s, period_s
        while hi < 60.0 and not fits(hi):
            lo, hi = hi, hi * 1.25
        for _ in range(30):  # the smallest T that fits, to 1 ms
            if hi - lo < 1e-3:
                break
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if fits(mid) else (mid, hi)
        t = math.ceil(hi * 100.0 - 1e-9) / 100.0  # said to 10 ms, rounded up: it still fits
        note += f"; still too much: T = {t:g} s would fit"
    return StreamPlan(lean, True, note)


def describe_budget(n: int, period_s: float, signed: bool = False) -> str:
    up, down = link_budget_bytes_per_s(n, period_s, signed)
    radio = 5760.0  # bytes/s a 57.6 kbaud telemetry radio carries
    share = max(up, down) / radio
    note = "" if share < 1 else f" (more than one 57.6 kbaud radio carries: x{share:.1f})"
    return (
        f"link budget: {n} vehicles at T = {period_s:g} s need {up / 1000:.1f} kB/s up, "
        f"{down / 1000:.1f} kB/s down{' (signed)' if signed else ''}{note}"
    )
