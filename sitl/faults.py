"""Faults on a schedule (``python -m sitl --faults FILE``), in simulated time.

FILE is TOML, a list of ``[[fault]]`` tables (the ground station writes its missions'
``[[sitl.fault]]`` tables into such a file; the keys and their meanings are these)::

    [[fault]]
    kind = "link_down"     # link_down, motor, battery, gps_loss, reboot or refuse_arm
    vehicles = [3, 4]      # MAVLink system ids (past 250 vehicles: see vehicle_id)
    at = 20.0              # s of simulated time since the simulator started
    duration = 10.0        # s; absent: for good (reboot: the silence, default 5 s)
    direction = "both"     # link_down only: "up" (gcs -> vehicle), "down" or "both"
    motor = 1              # motor only: the motor (1-4) that stops producing thrust
    drop_v = 1.0           # battery only: the pack loses this many volts (and the charge)
    drain = 5.0            # battery only, instead: the charge drains this many times faster
    text = "PreArm: Compass not calibrated"   # refuse_arm only: the failing check's text

What each kind does, through small hooks in the modules that own the behaviour:

* ``link_down``: :meth:`sitl.vehicle.Fleet.set_link`; nothing reaches the vehicle (up)
  and/or nothing it sends leaves (down), on every transport. Its own GCS failsafe then
  trips on the missing heartbeats, as configured.
* ``motor``: :attr:`sitl.world.World.failed_rotors`; the motor's command is 0, so the
  vehicle tumbles and falls. An armed vehicle with a failed motor within
  :data:`CRASH_HEIGHT_M` of the ground has crashed: "Crash: Disarming", disarmed
  (:meth:`~sitl.vehicle.Fleet.crash`).
* ``battery``: ``drop_v`` takes the charge worth that many volts on the discharge curve at
  the start (given back at the end, if the fault has one); ``drain`` multiplies the rate
  the charge is drawn at (``VehicleStates.battery_drain``). The battery failsafe
  (:mod:`sitl.battery`) acts as BATT_* say.
* ``gps_loss``: ``VehicleStates.gps_lost``: no fix (GPS_RAW_INT fix 0, satellites 0);
  GLOBAL_POSITION_INT and LOCAL_POSITION_NED keep coming but dead-reckon away from the
  truth at :data:`DRIFT_M_S` in a fixed horizontal direction drawn from ``--seed`` and the
  vehicle; armed, :data:`EKF_FAILSAFE_S` without a fix starts ArduCopter's EKF failsafe
  (:meth:`~sitl.vehicle.Fleet.ekf_failsafe`: LAND in a mode that needs a position). When the
  fix is back the error is 0 again and the failsafe clears.
* ``reboot``: silent both ways and unpowered (disarmed, so it falls if it flew) for the
  duration, then booted (:meth:`~sitl.vehicle.Fleet.reboot`): on the ground under where it
  is, disarmed in STABILIZE, time_boot_ms from 0, parameters kept, streams and targets as
  a fresh vehicle has them.
* ``refuse_arm``: a failing pre-arm check (:mod:`sitl.prearm`) with the text: SYS_STATUS's
  pre-arm bit unhealthy, ARM refused FAILED after the STATUSTEXT (a forced arm skips it, as
  every pre-arm check).

A fault starts at the first tick at or after ``at`` and ends at the first tick at or after
``at + duration``, so at the same simulated moment at any ``--speedup``; every start and
end is announced as one line. :func:`parse`, :func:`load` and :func:`active` are pure (the
schedule, which faults are active at a time); :class:`Faults` applies the schedule to a
:class:`~sitl.vehicle.Fleet` from its tick (``Fleet.on_tick``), doing nothing between the
events of the schedule unless a GPS loss or a failed motor needs watching. This module
must not import swarmgcs.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sitl import battery

if TYPE_CHECKING:
    from sitl.vehicle import Fleet

KINDS = ("link_down", "motor", "battery", "gps_loss", "reboot", "refuse_arm")
DIRECTIONS = ("up", "down", "both")
COMMON_KEYS = ("kind", "vehicles", "at", "duration")
KIND_KEYS: dict[str, tuple[str, ...]] = {
    "link_down": ("direction",),
    "motor": ("motor",),
    "battery": ("drop_v", "drain"),
    "gps_loss": (),
    "reboot": (),
    "refuse_arm": ("text",),
}
"""The keys each kind takes besides :data:`COMMON_KEYS`."""
ALL_KEYS = COMMON_KEYS + tuple(k for keys in KIND_KEYS.values() for k in keys)
REBOOT_DEFAULT_S = 5.0
"""s: a reboot's silence when the fault gives no duration."""
DEFAULT_REFUSE_TEXT = "PreArm: Compass not calibrated"
MAX_TEXT_BYTES = 50
"""STATUSTEXT.text is char[50]."""
DRIFT_M_S = 0.5
"""m/s: how fast a vehicle without a fix dead-reckons away from the truth."""
EKF_FAILSAFE_S = 1.0
"""s without a fix before an armed vehicle's EKF failsafe (ekf_check: 10 checks at 10 Hz)."""
CRASH_HEIGHT_M = 0.25
"""m: an armed vehicle with a failed motor this close to the ground has crashed."""
NETWORK_SIZE = 250
"""Vehicles per network: vehicle i (0-based) is system id i % 250 + 1 (sitl.cli)."""
NETWORK_STRIDE = 256
_EPS_S = 1e-6
"""s: a tick within this of a fault's time is at it (ticks are 10 ms apart)."""
_SEED_TAG = 0x46414C54  # "FALT": the drift directions apart from any other use of --seed


class FaultError(ValueError):
    """A bad fault schedule: the message names the fault (1-based) and the key."""


@dataclass(frozen=True)
class Fault:
    """One ``[[fault]]`` table, checked."""

    index: int
    """1-based: the fault's place among the file's ``[[fault]]`` tables."""
    kind: str
    vehicles: tuple[int, ...]
    """Vehicle ids (:func:`vehicle_id`: the system ids up to 250 vehicles), as written
    (without repeats)."""
    at_s: float
    """s of simulated time: when it starts."""
    duration_s: float | None
    """s: how long it lasts; None: for good (a reboot always has one)."""
    direction: str = "both"
    """link_down: "up" (ground station -> vehicle), "down" (vehicle -> ground station), "both"."""
    motor: int = 1
    """motor: which motor (1-based, the airframe's order) produces no thrust."""
    drop_v: float | None = None
    """battery: V the pack's voltage drops by at the start (the matching charge is gone)."""
    drain: float | None = None
    """battery: the charge drains this many times faster while active."""
    text: str = DEFAULT_REFUSE_TEXT
    """refuse_arm: the STATUSTEXT of the failing pre-arm check."""

    @property
    def end_s(self) -> float:
        """s: when it ends (inf: never)."""
        return math.inf if self.duration_s is None else self.at_s + self.duration_s

    def active(self, t: float) -> bool:
        """Active at the tick at simulated time ``t`` (s): started and not yet ended."""
        return self.at_s <= t + _EPS_S and t + _EPS_S < self.end_s

    @property
    def cuts_up(self) -> bool:
        """Nothing reaches the vehicle while it is active."""
        return self.kind == "reboot" or (self.kind == "link_down" and self.direction != "down")

    @property
    def cuts_down(self) -> bool:
        """Nothing the vehicle sends leaves while it is active."""
        return self.kind == "reboot" or (self.kind == "link_down" and self.direction != "up")

    def detail(self) -> str:
        """What it does, for its start line: '(for 10 s, direction both)'."""
        if self.kind == "reboot":
            return f"(silent for {self.duration_s:g} s, then booted)"
        parts = ["for good" if self.duration_s is None else f"for {self.duration_s:g} s"]
        if self.kind == "link_down":
            parts.append(f"direction {self.direction}")
        elif self.kind == "motor":
            parts.append(f"motor {self.motor}")
        elif self.kind == "battery":
            parts.append(f"drop {self.drop_v:g} V" if self.drop_v is not None else "")
            parts.append(f"drain x{self.drain:g}" if self.drain is not None else "")
        elif self.kind == "refuse_arm":
            parts.append(f'"{self.text}"')
        return "(" + ", ".join(p for p in parts if p) + ")"


def _problem(index: int, key: str, message: str) -> FaultError:
    return FaultError(f"fault {index}: {key}: {message}")


def _number(index: int, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _problem(index, key, f"{value!r} is not a number")
    if not math.isfinite(value):
        raise _problem(index, key, f"{value!r} is not a finite number")
    return float(value)


def _fault(index: int, table: Any) -> Fault:
    """One ``[[fault]]`` table -> a :class:`Fault`; FaultError naming the key at fault."""
    if not isinstance(table, Mapping):
        raise FaultError(f"fault {index}: not a table")
    for key in table:
        if key not in ALL_KEYS:
            raise _problem(index, key, f"unknown key (known: {', '.join(ALL_KEYS)})")
    for key in ("kind", "vehicles", "at"):
        if key not in table:
            raise _problem(index, key, "missing")
    kind = table["kind"]
    if kind not in KINDS:
        raise _problem(index, "kind", f"{kind!r} is not one of {', '.join(KINDS)}")
    for key in table:
        if key not in COMMON_KEYS and key not in KIND_KEYS[kind]:
            owner = next(k for k, keys in KIND_KEYS.items() if key in keys)
            raise _problem(index, key, f'only for kind "{owner}", not "{kind}"')
    vehicles = table["vehicles"]
    if not isinstance(vehicles, list) or not vehicles:
        raise _problem(index, "vehicles", "must be a list of system ids, e.g. [3, 4]")
    ids: list[int] = []
    for v in vehicles:
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise _problem(index, "vehicles", f"{v!r} is not a system id (1, 2, ...)")
        if v not in ids:
            ids.append(v)
    at = _number(index, "at", table["at"])
    if at < 0:
        raise _problem(index, "at", f"{at:g} is before the start (0 s)")
    duration = None
    if "duration" in table:
        duration = _number(index, "duration", table["duration"])
        if duration <= 0:
            raise _problem(index, "duration", f"{duration:g} must be more than 0 s")
    elif kind == "reboot":
        duration = REBOOT_DEFAULT_S
    extra: dict[str, Any] = {}
    if kind == "link_down":
        direction = table.get("direction", "both")
        if direction not in DIRECTIONS:
            raise _problem(index, "direction", f"{direction!r} is not up, down or both")
        extra["direction"] = direction
    elif kind == "motor":
        motor = table.get("motor", 1)
        if isinstance(motor, bool) or not isinstance(motor, int) or motor < 1:
            raise _problem(index, "motor", f"{motor!r} is not a motor number (1-4)")
        extra["motor"] = motor
    elif kind == "battery":
        given = [k for k in ("drop_v", "drain") if k in table]
        if len(given) != 1:
            key = "drain" if given else "drop_v"
            raise _problem(index, key, "give one of drop_v (V) or drain (times faster)")
        key = given[0]
        value = _number(index, key, table[key])
        if value <= 0:
            raise _problem(index, key, f"{value:g} must be more than 0")
        extra[key] = value
    elif kind == "refuse_arm":
        text = table.get("text", DEFAULT_REFUSE_TEXT)
        if not isinstance(text, str) or not text.strip():
            raise _problem(index, "text", 'must be the STATUSTEXT, e.g. "PreArm: ..."')
        if not text.isascii() or len(text) > MAX_TEXT_BYTES:
            raise _problem(index, "text", f"at most {MAX_TEXT_BYTES} ASCII characters")
        extra["text"] = text
    return Fault(index, kind, tuple(ids), at, duration, **extra)


def random_schedule(
    seed: int, vehicles: int, *, count: int, start_s: float, end_s: float
) -> list[dict[str, Any]]:
    """A chaos schedule: ``count`` faults drawn from ``seed``, each on a different vehicle
    (system ids 1..``vehicles``), at a time in [``start_s``, ``end_s``) of simulated time,
    as ``[[fault]]`` tables (:func:`parse` takes them). Every kind may come up: a link cut
    one way or both, for good or for 5-25 s; a motor; a battery draining 50-150 times too
    fast; a GPS fix lost for good or for 2-8 s; a reboot of 3-8 s; a vehicle that refuses
    to arm (from the start). The same seed gives the same schedule."""
    rng = np.random.default_rng([seed, _SEED_TAG])
    struck = rng.choice(np.arange(1, vehicles + 1), size=min(count, vehicles), replace=False)
    tables: list[dict[str, Any]] = []
    for v in sorted(int(x) for x in struck):
        kind = str(rng.choice(KINDS))
        t: dict[str, Any] = {"kind": kind, "vehicles": [v]}
        t["at"] = 0.0 if kind == "refuse_arm" else round(float(rng.uniform(start_s, end_s)), 1)
        if kind == "link_down":
            t["direction"] = str(rng.choice(DIRECTIONS))
            if rng.random() < 0.5:
                t["duration"] = round(float(rng.uniform(5.0, 25.0)), 1)
        elif kind == "motor":
            t["motor"] = int(rng.integers(1, 5))
        elif kind == "battery":
            t["drain"] = round(float(rng.uniform(50.0, 150.0)), 1)
        elif kind == "gps_loss":
            if rng.random() < 0.5:
                t["duration"] = round(float(rng.uniform(2.0, 8.0)), 1)
        elif kind == "reboot":
            t["duration"] = round(float(rng.uniform(3.0, 8.0)), 1)
        tables.append(t)
    parse({"fault": tables})  # what is drawn is always a valid schedule
    return tables


def parse(data: Mapping[str, Any]) -> tuple[Fault, ...]:
    """A decoded TOML document -> its faults in file order; FaultError if anything is off."""
    for key in data:
        if key != "fault":
            raise FaultError(f"{key}: unknown key (the file is a list of [[fault]] tables)")
    tables = data.get("fault", [])
    if not isinstance(tables, list):
        raise FaultError("fault: must be a list of [[fault]] tables")
    return tuple(_fault(k + 1, t) for k, t in enumerate(tables))


def load(path: str | Path) -> tuple[Fault, ...]:
    """The faults of TOML file ``path``; FaultError naming the file (and fault and key)."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as exc:
        raise FaultError(f"{path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise FaultError(f"{path}: not TOML: {exc}") from None
    try:
        return parse(data)
    except FaultError as exc:
        raise FaultError(f"{path}: {exc}") from None


def active(faults: Iterable[Fault], t: float) -> tuple[Fault, ...]:
    """The faults active at the tick at simulated time ``t`` (s), in file order."""
    return tuple(f for f in faults if f.active(t))


def vehicle_id(row: int, sysid: int) -> int:
    """The id a fault names vehicle ``row`` (0-based) by: its MAVLink system id, plus 256
    for every 250 vehicles before it (network * 256 + system id, as the ground station
    names vehicles past 250, whose system ids wrap); up to 250 vehicles, the system id."""
    return (row // NETWORK_SIZE) * NETWORK_STRIDE + sysid


def ranges(numbers: Iterable[int]) -> str:
    """[1, 2, 3, 5] -> '1-3,5' (sorted)."""
    runs: list[list[int]] = []
    for v in sorted(set(numbers)):
        if runs and v == runs[-1][1] + 1:
            runs[-1][1] = v
        else:
            runs.append([v, v])
    return ",".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)


_START, _END = 1, 0
"""Event order within one tick: ends first, so a fault that follows another one on the
same vehicle at the same time takes over."""


class Faults:
    """A schedule applied to ``fleet`` (installed as ``fleet.on_tick``).

    A fault applies to every vehicle whose id (:func:`vehicle_id`) it names. ``announce``
    gets one line per start and end (the CLI prints them, flushed). Raises FaultError
    (naming the fault and key) for an id no vehicle has or a motor the airframe does not
    have; ``source`` (the file) then prefixes the message.
    """

    def __init__(
        self,
        faults: Sequence[Fault],
        fleet: Fleet,
        *,
        seed: int = 0,
        announce: Callable[[str], object] | None = None,
        source: str | None = None,
    ) -> None:
        self.faults = tuple(faults)
        self.fleet = fleet
        self.announce = announce
        n = fleet.n
        rows_of: dict[int, list[int]] = {}
        for i, s in enumerate(fleet.sysids):
            rows_of.setdefault(vehicle_id(i, s), []).append(i)
        n_rotors = fleet.world.rotor_speed.shape[1]
        self.rows: list[np.ndarray] = []
        """Per fault: the vehicle rows it applies to."""
        try:
            for f in self.faults:
                missing = [v for v in f.vehicles if v not in rows_of]
                if missing:
                    raise _problem(
                        f.index,
                        "vehicles",
                        f"no vehicle has system id {missing[0]} (system ids {ranges(rows_of)})",
                    )
                if f.kind == "motor" and f.motor > n_rotors:
                    raise _problem(
                        f.index,
                        "motor",
                        f"{f.motor}: the {fleet.world.frame.name} has motors 1-{n_rotors}",
                    )
                self.rows.append(np.array(sorted(i for v in f.vehicles for i in rows_of[v])))
        except FaultError as exc:
            raise FaultError(f"{source}: {exc}" if source else str(exc)) from None
        events = [(f.at_s, _START, k) for k, f in enumerate(self.faults)]
        events += [(f.end_s, _END, k) for k, f in enumerate(self.faults) if f.duration_s]
        self._events = sorted(events)
        self._pos = 0
        self._active: set[int] = set()
        self.started = 0
        self.ended = 0
        self._up_cut = np.zeros(n, dtype=bool)
        self._down_cut = np.zeros(n, dtype=bool)
        self._drop_mah: dict[int, np.ndarray] = {}
        """Per active battery-drop fault: the charge it took from each of its rows."""
        self._lost_since = np.full(n, np.inf)
        """s: since when each vehicle has had no fix (inf: it has one)."""
        self._drift_dir = np.zeros((n, 2))
        if any(f.kind == "gps_loss" for f in self.faults):
            draws = [np.random.default_rng([seed, _SEED_TAG, i]) for i in range(n)]
            angle = np.array([rng.uniform(0.0, 2.0 * np.pi) for rng in draws])
            self._drift_dir = np.column_stack([np.cos(angle), np.sin(angle)])
            fleet.telemetry.drift_enu = np.zeros((n, 3))
        self._watch_gps = False
        self._watch_motors = False
        fleet.on_tick = self.tick

    @property
    def next_event_s(self) -> float:
        """s: when the next start or end is due (inf: none is left)."""
        return self._events[self._pos][0] if self._pos < len(self._events) else math.inf

    def active_now(self) -> tuple[Fault, ...]:
        """The faults in force, in file order."""
        return tuple(self.faults[k] for k in sorted(self._active))

    def tick(self, now: float) -> None:
        """The fleet's tick at simulated time ``now`` (s): the starts and ends now due, then
        what active faults watch every tick."""
        events = self._events
        while self._pos < len(events) and events[self._pos][0] <= now + _EPS_S:
            _, what, k = events[self._pos]
            self._pos += 1
            if what == _START:
                self._start(k, now)
            else:
                self._end(k, now)
        if self._watch_gps:
            self._tick_gps(now)
        if self._watch_motors:
            self._tick_crash()

    # ---- events ------------------------------------------------------------------------
    def _say(self, line: str) -> None:
        if self.announce is not None:
            self.announce(line)

    def _start(self, k: int, now: float) -> None:
        f, rows = self.faults[k], self.rows[k]
        fleet = self.fleet
        self._active.add(k)
        self.started += 1
        self._say(
            f"fault {f.index} {f.kind} vehicles {ranges(f.vehicles)} at {now:.2f} s {f.detail()}"
        )
        if f.kind == "battery" and f.drop_v is not None:
            mah = battery.charge_mah(fleet.states, f.drop_v)[rows]
            fleet.states.battery_used_mah[rows] += mah
            self._drop_mah[k] = mah
        self._apply(now)
        if f.kind == "reboot":
            for i in rows.tolist():  # unpowered: the motors stop (its link is cut already)
                fleet.disarm(i, force=True)

    def _end(self, k: int, now: float) -> None:
        f, rows = self.faults[k], self.rows[k]
        fleet = self.fleet
        self._active.discard(k)
        self.ended += 1
        tail = ": booted" if f.kind == "reboot" else ""
        who = ranges(f.vehicles)
        self._say(f"fault {f.index} {f.kind} vehicles {who} ended at {now:.2f} s{tail}")
        if f.kind == "reboot":
            for i in rows.tolist():
                fleet.reboot(i)
        mah = self._drop_mah.pop(k, None)
        if mah is not None:
            used = fleet.states.battery_used_mah
            used[rows] = np.maximum(used[rows] - mah, 0.0)
        self._apply(now)

    def _apply(self, now: float) -> None:
        """Every vehicle's faulted state from the faults now active (called at each start
        and end: overlapping faults of one kind on one vehicle add up)."""
        fleet, world, vs = self.fleet, self.fleet.world, self.fleet.states
        n = fleet.n
        up, down = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        failed = np.zeros_like(world.rotor_speed, dtype=bool)
        drain = np.ones(n)
        lost = np.zeros(n, dtype=bool)
        texts: list[list[str]] = [[] for _ in range(n)]
        for k in sorted(self._active):
            f, rows = self.faults[k], self.rows[k]
            if f.cuts_up:
                up[rows] = True
            if f.cuts_down:
                down[rows] = True
            if f.kind == "motor":
                failed[rows, f.motor - 1] = True
            elif f.kind == "battery" and f.drain is not None:
                drain[rows] *= f.drain
            elif f.kind == "gps_loss":
                lost[rows] = True
            elif f.kind == "refuse_arm":
                for i in rows.tolist():
                    texts[i].append(f.text)
        changed = np.flatnonzero((up != self._up_cut) | (down != self._down_cut))
        for i in changed.tolist():
            fleet.set_link(i, up=not up[i], down=not down[i])
        self._up_cut, self._down_cut = up, down
        world.failed_rotors = failed if failed.any() else None
        self._watch_motors = world.failed_rotors is not None
        vs.battery_drain[:] = drain
        self._lost_since[lost & ~vs.gps_lost] = now
        back = np.flatnonzero(~lost & vs.gps_lost)
        vs.gps_lost[:] = lost
        self._lost_since[~lost] = np.inf
        if fleet.telemetry.drift_enu is not None:
            fleet.telemetry.drift_enu[back] = 0.0
        for i in back.tolist():
            fleet.ekf_failsafe_clear(i)
        self._watch_gps = bool(lost.any())
        vs.prearm_fault[:] = [bool(t) for t in texts]
        vs.prearm_texts[:] = [tuple(t) for t in texts]

    # ---- every tick while needed ---------------------------------------------------------
    def _tick_gps(self, now: float) -> None:
        """Vehicles without a fix: the reported position drifts; armed ones that have had
        none for EKF_FAILSAFE_S start the EKF failsafe."""
        fleet, vs = self.fleet, self.fleet.states
        rows = np.flatnonzero(vs.gps_lost)
        since = now - self._lost_since[rows]
        drift = fleet.telemetry.drift_enu
        drift[rows, :2] = self._drift_dir[rows] * (DRIFT_M_S * since)[:, None]
        due = vs.armed[rows] & ~vs.failsafe_ekf[rows] & (since >= EKF_FAILSAFE_S - _EPS_S)
        for i in rows[due].tolist():
            fleet.ekf_failsafe(i)

    def _tick_crash(self) -> None:
        """Armed vehicles with a failed motor that reached the ground have crashed."""
        fleet, world = self.fleet, self.fleet.world
        crashed = (
            world.failed_rotors.any(axis=1)
            & fleet.states.flying()
            & (world.position_enu[:, 2] <= CRASH_HEIGHT_M)
        )
        for i in np.flatnonzero(crashed).tolist():
            fleet.crash(i)
