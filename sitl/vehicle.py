"""Per-vehicle MAVLink behaviour of every simulated vehicle: ArduPilot Copter semantics.

:class:`Fleet` is the autopilot of all N vehicles of one :class:`~sitl.world.World`.
Its state is :class:`~sitl.state.VehicleStates` (``Fleet.states``), arrays with one
row per vehicle (mode, armed, landed state, guided target kind, failsafe timers,
battery, parameters), which the telemetry reads. Two kinds of work:

* Reacting to a message (:meth:`Fleet.handle`): a command, a mode change, a
  parameter, a setpoint. This is scalar work for one row, dispatched through
  tables (message id -> handler, command id -> handler). Setpoints are queued and
  converted to ENU in one vectorised batch at the next tick (``Fleet.guided``,
  :mod:`sitl.guided`), because the physics only moves at ticks anyway.
* Mode logic (:meth:`Fleet.tick`, once per server tick, e.g. 100 Hz): take-off
  completion, the guided setpoint timeout, landing descent, RTL stages,
  touchdown, auto-disarm, the battery (:mod:`sitl.battery`); the GCS failsafe
  check at ArduCopter's 3 Hz. Vectorised over rows; Python runs per vehicle only
  on the rare rows where an event happens.

The parameter table is :mod:`sitl.paramtable`, the pre-arm checks :mod:`sitl.prearm`.
The physics stays batched in the World; the Fleet only writes
``world.setpoints`` and ``world.motors``. Everything runs on simulated time,
``world.time_s``. Outgoing bytes are framed by one pymavlink ``MAVLink`` object
per vehicle (srcSystem = sysid, srcComponent = 1, MAVLink 2 sequence numbers)
into that vehicle's outbox; the server sends the outboxes. Telemetry streams
live in :mod:`sitl.telemetry` (:attr:`Fleet.telemetry`, built here over the same
states and encoders). A vehicle with a MAVLink 2 signing key (:attr:`Fleet.signing`,
:mod:`sitl.signing`; ``--signing-key`` or SETUP_SIGNING) signs all it sends, and
:meth:`Fleet.handle` drops, counted, every frame that fails its check before anything
else looks at it. A vehicle's link may be cut (:meth:`Fleet.set_link`, the ``link_down``
and ``reboot`` faults of :mod:`sitl.faults`): what it sends never reaches its outbox, what
it is sent never reaches :meth:`Fleet.handle`, on every transport alike. This module must
not import swarmgcs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import battery, guided, paramtable, prearm, px4, signing
from sitl.geodesy import LocalTangentPlane
from sitl.guided import GuidedTargets
from sitl.modes import MODES, Behaviour, LandedState, Mode, RtlPhase, Target
from sitl.modes import mode_from_number as _mode_from_number
from sitl.params import Gains, Limits
from sitl.paramtable import CASCADE_PARAMS, PARAM_LOOKUP, PARAMS
from sitl.signing import Signing, Verdict
from sitl.state import ARDUPILOT, VehicleStates
from sitl.telemetry import Telemetry
from sitl.world import Motors, World

# ---- constants ---------------------------------------------------------------------------
AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
FORCE_ARM = 2989.0
"""param2 of ARM_DISARM that skips the (non-mandatory) pre-arm checks, as ArduPilot."""
FORCE_DISARM = 21196.0
"""param2 of ARM_DISARM that disarms even in the air, as ArduPilot."""
LAND_PAUSE_S = 4.0
"""s: a failsafe LAND first hovers this long (ArduCopter set_mode_land_with_pause)."""
TAKEOFF_DONE_M = 0.1
"""m: take-off is complete within this of the target altitude."""
RTL_CLIMB_DONE_M = 0.5
"""m: the RTL climb is complete within this of the return altitude."""
RTL_ARRIVED_M = 1.0
"""m: RTL has arrived above home within this horizontal distance."""
TOUCHDOWN_GRACE_S = 1.5
"""s: the land detector is not trusted this soon after a take-off starts."""
MAX_TEXT = 50
"""STATUSTEXT.text is char[50]."""
FS_GCS_CHECK_HZ = 3.0
"""Hz: ArduCopter checks the GCS failsafe in three_hz_loop (failsafe_gcs_check)."""
FS_GCS_CHECK_PERIOD_S = 1.0 / FS_GCS_CHECK_HZ
"""s: the check runs when simulated time crosses a multiple of this."""
_SLOT_EPS = 1e-9
"""Slack (in periods) so that a time on a boundary, in floating point, counts as on it."""

# STATUSTEXTs of refused arming (severity CRITICAL), before the COMMAND_ACK.
TEXT_MODE_NOT_ARMABLE = "Arm: Mode not armable"
TEXT_NEED_FIX = "PreArm: Need 3D Fix"
TEXT_NEED_POSITION = "Arm: Need Position Estimate"
"""The mandatory check (still made on a forced arm) of a mode that needs a position."""
TEXT_SIGNING_ARMED = "ERROR: Won't setup signing when armed"
"""SETUP_SIGNING refused while armed (severity WARNING), as GCS_MAVLINK::handle_setup_signing."""
# The pre-arm checks' own texts are in sitl.prearm and sitl.battery.

# Plain ints for the vectorised code (enum attribute access is slow in 3.11).
_ON_GROUND = int(LandedState.ON_GROUND)
_IN_AIR = int(LandedState.IN_AIR)
_TAKEOFF = int(LandedState.TAKEOFF)
_LANDING = int(LandedState.LANDING)
_T_HOLD = int(Target.HOLD)
_RTL_CLIMB = int(RtlPhase.CLIMB)
_RTL_RETURN = int(RtlPhase.RETURN)
_RTL_LOITER = int(RtlPhase.LOITER)
_RTL_DESCEND = int(RtlPhase.DESCEND)
_M_OFF = int(Motors.OFF)
_M_IDLE = int(Motors.IDLE)
_M_ACTIVE = int(Motors.ACTIVE)
_MODE_GUIDED = int(Mode.GUIDED)
_MODE_RTL = int(Mode.RTL)
_MODE_LAND = int(Mode.LAND)
_MODE_STABILIZE = int(Mode.STABILIZE)

TEXT_CRASH = "Crash: Disarming"
"""ArduCopter's crash check (severity EMERGENCY) before it disarms a vehicle that fell."""
TEXT_EKF_VARIANCE = "EKF variance"
"""ArduCopter's ekf_check (severity CRITICAL) when the EKF failsafe starts."""
TEXT_EKF_CLEARED = "EKF Failsafe Cleared"

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
FAILED = mavlink.MAV_RESULT_FAILED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED

SEVERITY_EMERGENCY = mavlink.MAV_SEVERITY_EMERGENCY
SEVERITY_CRITICAL = mavlink.MAV_SEVERITY_CRITICAL
SEVERITY_WARNING = mavlink.MAV_SEVERITY_WARNING
SEVERITY_INFO = mavlink.MAV_SEVERITY_INFO


def _as_int(x: float, default: int = -1) -> int:
    """A command's float parameter as an integer; ``default`` for NaN or infinity (a
    client's garbage must be refused with a MAV_RESULT, never raise)."""
    return int(x) if math.isfinite(x) else default


@dataclass(frozen=True)
class VehicleCommand:
    """COMMAND_LONG and COMMAND_INT, made one shape (x, y in degrees times 1e7 when is_int)."""

    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: float
    y: float
    z: float
    frame: int | None
    """COMMAND_INT's frame; None for COMMAND_LONG."""
    source: tuple[int, int]
    """(system, component) of the sender, for the ACK."""


class _Sink:
    """A pymavlink ``file``: frames written by one vehicle's MAVLink object land in its outbox
    (none while it is ``muted``: its link is down, :meth:`Fleet.set_link`)."""

    __slots__ = ("dirty", "frames", "muted", "row")

    def __init__(self, row: int, dirty: list[int]) -> None:
        self.row = row
        self.frames: list[bytes] = []
        self.dirty = dirty
        self.muted = False

    def write(self, frame: bytes) -> None:
        if self.muted:
            return
        if not self.frames:
            self.dirty.append(self.row)
        self.frames.append(frame)


class Fleet:
    """The autopilot of every vehicle in ``world``: modes, arming, commands, parameters."""

    def __init__(
        self,
        world: World,
        ltp: LocalTangentPlane,
        sysids: Sequence[int],
        *,
        unix_epoch_s: float = 0.0,
        tick_s: float = 0.01,
        autopilots: Sequence[int] | None = None,
    ) -> None:
        n = world.n
        if len(sysids) != n:
            raise ValueError(f"{len(sysids)} system ids for {n} vehicles")
        self.world = world
        self.ltp = ltp
        self.n = n
        self.tick_s = tick_s
        self.unix_epoch_s = unix_epoch_s
        """s: the UNIX time that simulated time 0 stands for (SYSTEM_TIME, signing clock)."""
        self.sysids: list[int] = [int(s) for s in sysids]

        # One encoder per vehicle; its file is the vehicle's outbox.
        self.dirty: list[int] = []
        """Rows whose outbox has frames waiting (each row once)."""
        self.outbox = [_Sink(i, self.dirty) for i in range(n)]
        self.mav = [
            mavlink.MAVLink(self.outbox[i], srcSystem=s, srcComponent=AUTOPILOT_COMPONENT)
            for i, s in enumerate(self.sysids)
        ]
        self.signing = Signing(n, [m.signing for m in self.mav])
        """MAVLink 2 signing per vehicle (:mod:`sitl.signing`), over the encoders' own state:
        a vehicle with a key signs every frame it sends and refuses what fails the check."""
        self._signing_keys = self.signing.keys
        self._signing_slot = -1
        """The last whole simulated second the signing clocks were advanced in."""
        self.on_signing_key: Callable[[int, bytes | None], object] | None = None
        """Called (row, key or None) when a SETUP_SIGNING changed a vehicle's key (the
        --state-dir key store listens here)."""

        autopilot = np.full(n, ARDUPILOT, dtype=np.int16)
        if autopilots is not None:
            if len(autopilots) != n:
                raise ValueError(f"{len(autopilots)} autopilots for {n} vehicles")
            autopilot[:] = autopilots
        px4_rows = px4.is_px4(autopilot)
        values = paramtable.defaults(world.frame, sysids)
        if px4_rows.any():
            px4.add_defaults(values, world.frame, self.sysids, px4_rows)
        self.states = VehicleStates.boot(
            world.position_enu,
            world.on_ground,
            values,
            current_a=battery.AVIONICS_CURRENT_A,
            autopilot=autopilot,
        )
        """Every vehicle's autopilot state (mode, arming, targets, timers, battery, parameters)."""
        self._failsafe_slot = self._check_slot(world.time_s)
        """The last FS_GCS_CHECK_PERIOD_S slot of simulated time the check ran in."""
        self._battery_slot = math.floor(world.time_s * battery.FS_CHECK_HZ + _SLOT_EPS)
        """The last 10 Hz slot of simulated time the battery failsafe was checked in."""
        self.deaf: set[int] = set()
        """Rows whose inbound link is down: nothing sent to them reaches them."""
        self.on_tick: Callable[[float], object] | None = None
        """Called with the simulated time at the start of every :meth:`tick`, before the
        mode logic (the ``--faults`` schedule, :mod:`sitl.faults`)."""

        self.counters = {
            name: np.zeros(n, dtype=np.int64)
            for name in (
                "rx_messages",
                "rx_bad",
                "rx_misaddressed",
                "rx_unhandled",
                "rx_ignored",
                *signing.REJECT_COUNTERS,
            )
        }
        """Per vehicle: messages handled, bad frames, wrongly addressed, unhandled, ignored;
        refused by the signing check: unsigned, bad signature, replayed."""

        self.on_param_set: Callable[[int, str, float], object] | None = None
        """Called (row, name under PARAMS, value) for every value a PARAM_SET made current
        (the --state-dir store listens here)."""
        self._after_ack: list[Callable[[], object]] = []
        """Replies that go out after the COMMAND_ACK of the command that asked for them."""
        self.guided = GuidedTargets(
            self.states,
            world,
            ltp,
            ignored=self.counters["rx_ignored"],
            stop=lambda rows: self._hold(rows, stopping=True),
        )
        """SET_POSITION_TARGET_* queued as they come, applied at the next tick."""
        self._handlers: dict[int, Callable] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            mavlink.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            mavlink.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            mavlink.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self.guided.on_global,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self.guided.on_local,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            mavlink.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            mavlink.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self._on_request_data_stream,
            mavlink.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            mavlink.MAVLINK_MSG_ID_SETUP_SIGNING: self._on_setup_signing,
        }
        self._commands: dict[int, Callable[[int, VehicleCommand], int]] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: lambda i, c: self._cmd_mode(i, Mode.LAND),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda i, c: self._cmd_mode(i, Mode.RTL),
            mavlink.MAV_CMD_NAV_LOITER_UNLIM: lambda i, c: self._cmd_mode(i, Mode.LOITER),
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            mavlink.MAV_CMD_DO_CHANGE_SPEED: self._cmd_change_speed,
            mavlink.MAV_CMD_PREFLIGHT_CALIBRATION: self._cmd_calibration,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }
        self._thrust_coefficient = world.frame.rotors.thrust_coefficient
        # The personality seam: a PX4 vehicle's messages and commands go to its own tables
        # (sitl.px4), everything else is this class's ArduPilot Copter behaviour.
        self.px4: px4.Px4 | None = None
        """The PX4 personality of the PX4 vehicles (None: there are none)."""
        self.disarm_on_touchdown = ~px4_rows
        """(N,) bool: a landing disarms at touchdown (ArduPilot); PX4 lands, then its
        COM_DISARM_LAND auto-disarm does it."""
        self._row_handlers = [self._handlers] * n
        self._row_commands = [self._commands] * n
        if px4_rows.any():
            for i in np.flatnonzero(px4_rows).tolist():
                self._apply_cascade_params(i)
            self.px4 = px4.Px4(self, px4_rows)
            for i in np.flatnonzero(px4_rows).tolist():
                self._row_handlers[i] = self.px4.handlers
                self._row_commands[i] = self.px4.commands
        self._px4_row = px4_rows.tolist()
        self.telemetry = Telemetry(
            self.states, world, ltp, self.mav, tick_s=tick_s, unix_epoch_s=unix_epoch_s
        )

    @property
    def message_handlers(self) -> dict[int, Callable]:
        """ArduPilot's message handlers (message id -> handler), the base of a personality's."""
        return self._handlers

    @property
    def command_handlers(self) -> dict[int, Callable[[int, VehicleCommand], int]]:
        """ArduPilot's command handlers (MAV_CMD -> handler returning a MAV_RESULT)."""
        return self._commands

    # ---- derived state ---------------------------------------------------------------------
    @property
    def now(self) -> float:
        """s: simulated time."""
        return self.world.time_s

    @property
    def armed(self) -> np.ndarray:
        """(N,) bool: ``states.armed`` (read by tests/test_fast_mission.py)."""
        return self.states.armed

    def landing_rows(self) -> np.ndarray:
        """(N,) bool: in a landing descent (LAND, or the last stage of RTL)."""
        vs = self.states
        return (vs.mode == _MODE_LAND) | ((vs.mode == _MODE_RTL) & (vs.rtl_phase == _RTL_DESCEND))

    def speed_limits(self, i: int) -> tuple[float, float, float]:
        """m/s: vehicle i's horizontal, climb and descent limits (DO_CHANGE_SPEED or params)."""
        vs = self.states
        base = (
            vs.params["WPNAV_SPEED"][i] / 100.0,
            vs.params["WPNAV_SPEED_UP"][i] / 100.0,
            vs.params["WPNAV_SPEED_DN"][i] / 100.0,
        )
        o = vs.speed_override[i]
        return tuple(float(b if np.isnan(v) else v) for b, v in zip(base, o, strict=True))

    # ---- messages in -----------------------------------------------------------------------
    def handle(self, i: int, msg: mavlink.MAVLink_message) -> bool:
        """React to one decoded message for vehicle ``i``; False if it was not for us, unknown,
        or refused by the signing check (then nothing at all happens: no reply, no change),
        or its inbound link is down (:meth:`set_link`: it never arrived)."""
        if self.deaf and i in self.deaf:
            return False
        if self._signing_keys[i] is not None:
            verdict = self.signing.check(i, msg)
            if verdict is not Verdict.ACCEPTED:
                self.counters[verdict.counter][i] += 1
                return False
        target = getattr(msg, "target_system", None)
        if target is not None and target != 0 and target != self.sysids[i]:
            self.counters["rx_misaddressed"][i] += 1
            return False
        comp = getattr(msg, "target_component", None)
        if comp is not None and comp != 0 and comp != AUTOPILOT_COMPONENT:
            self.counters["rx_misaddressed"][i] += 1
            return False
        handler = self._row_handlers[i].get(msg.get_msgId())
        if handler is None:
            self.counters["rx_unhandled"][i] += 1
            return False
        self.counters["rx_messages"][i] += 1
        handler(i, msg)
        return True

    def heartbeat_from(self, source_system: int, rows: np.ndarray | None = None) -> None:
        """A HEARTBEAT from ``source_system`` reached ``rows`` (all vehicles if None)."""
        mine = self.states.params["SYSID_MYGCS"] == source_system
        if self.px4 is not None:
            mine |= self.px4.rows  # PX4 counts any ground station's heartbeat
        if rows is not None:
            sel = np.zeros(self.n, dtype=bool)
            sel[rows] = True
            mine &= sel
        if self.deaf:
            mine[list(self.deaf)] = False
        self.states.gcs_seen[mine] = self.now

    def set_link(self, i: int, *, up: bool, down: bool) -> None:
        """Vehicle i's link: ``up`` (ground station -> vehicle) and ``down`` (vehicle ->
        ground station) working or cut. Cut down, nothing it sends reaches its outbox (so
        leaves on no transport); cut up, nothing sent to it reaches :meth:`handle` or
        :meth:`heartbeat_from`. The one place every link type goes through."""
        self.outbox[i].muted = not down
        if up:
            self.deaf.discard(i)
        else:
            self.deaf.add(i)

    def _on_heartbeat(self, i: int, msg) -> None:
        if msg.get_srcSystem() == self.states.params["SYSID_MYGCS"][i]:
            self.states.gcs_seen[i] = self.now

    # ---- signing -------------------------------------------------------------------------
    def set_signing_key(self, i: int, key: bytes | None, timestamp: int = 0) -> None:
        """Vehicle i signs with ``key`` from its next frame on (None or zeros: off); its own
        timestamp becomes at least ``timestamp`` and the simulated clock's."""
        self.signing.set_key(i, key, timestamp)
        self._advance_signing_clock(i)

    def signing_clock(self) -> int:
        """The signing timestamp of the simulated time now (10 us since 2015-01-01 UTC)."""
        return signing.timestamp_of_unix(self.unix_epoch_s + self.now)

    def _advance_signing_clock(self, i: int) -> None:
        if self._signing_keys[i] is not None:
            self.signing.advance(i, self.signing_clock())

    def _tick_signing(self, now: float) -> None:
        """Once per simulated second: every vehicle with a key moves its own timestamp up to
        the simulated clock (ArduPilot's update_signing_timestamp from the GPS time)."""
        slot = math.floor(now)
        if slot <= self._signing_slot:
            return
        self._signing_slot = slot
        clock = self.signing_clock()
        for i, key in enumerate(self._signing_keys):
            if key is not None:
                self.signing.advance(i, clock)

    def _on_setup_signing(self, i: int, msg) -> None:
        # Addressed to this vehicle (handle checked it) and, while it has a key, signed with
        # that key (the check let it through): no stranger can re-key or unkey it.
        if self.states.armed[i]:
            self.text(i, SEVERITY_WARNING, TEXT_SIGNING_ARMED)
            return
        key = bytes(msg.secret_key)
        if len(key) != signing.KEY_BYTES:
            self.counters["rx_ignored"][i] += 1
            return
        new = key if any(key) else None
        self.set_signing_key(i, new, int(msg.initial_timestamp))
        if self.on_signing_key is not None:
            self.on_signing_key(i, new)
        # No COMMAND_ACK: SETUP_SIGNING is a message, and ArduPilot answers none.

    def _on_timesync(self, i: int, msg) -> None:
        if msg.tc1 == 0:  # a request: answer with our clock (ns since boot)
            self.mav[i].timesync_send(int((self.now - self.states.boot_s[i]) * 1e9), msg.ts1)

    # ---- commands ------------------------------------------------------------------------
    def _on_command_long(self, i: int, msg) -> None:
        c = VehicleCommand(
            msg.command,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
            None,
            (msg.get_srcSystem(), msg.get_srcComponent()),
        )
        self._run_command(i, c)

    def _on_command_int(self, i: int, msg) -> None:
        c = VehicleCommand(
            msg.command,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            float(msg.x),
            float(msg.y),
            msg.z,
            msg.frame,
            (msg.get_srcSystem(), msg.get_srcComponent()),
        )
        self._run_command(i, c)

    def _run_command(self, i: int, c: VehicleCommand) -> None:
        handler = self._row_commands[i].get(c.command)
        result = UNSUPPORTED if handler is None else handler(i, c)
        self.ack(i, c.command, result, c.source)
        while self._after_ack:
            self._after_ack.pop(0)()

    def ack(self, i: int, command: int, result: int, source: tuple[int, int]) -> None:
        """COMMAND_ACK to the sender (the MAVLink 2 target fields say who asked)."""
        self.mav[i].command_ack_send(command, result, 0, 0, source[0], source[1])

    def text(self, i: int, severity: int, text: str) -> None:
        """One STATUSTEXT from vehicle i."""
        self.mav[i].statustext_send(severity, text[:MAX_TEXT].encode(), 0, 0)

    def _cmd_arm_disarm(self, i: int, c: VehicleCommand) -> int:
        if c.param1 == 1.0:
            return self.arm(i, force=c.param2 == FORCE_ARM)
        if c.param1 == 0.0:
            return self.disarm(i, force=c.param2 == FORCE_DISARM)
        return UNSUPPORTED

    def arm(self, i: int, *, force: bool = False, text: str = "Arming motors") -> int:
        """Arm vehicle i as ArduPilot would: the mode must allow it and, if it needs one, a
        fix; then the pre-arm checks (:func:`sitl.prearm.failures`), which ``force`` (param2
        2989) skips. Every failing check sends its STATUSTEXT before the FAILED ack."""
        vs = self.states
        if vs.armed[i]:
            return ACCEPTED
        spec = MODES[Mode(int(vs.mode[i]))]
        if not spec.allows_arming:
            self.text(i, SEVERITY_CRITICAL, TEXT_MODE_NOT_ARMABLE)
            return FAILED
        if spec.requires_gps and not vs.gps_ok()[i]:
            # Mandatory for a mode that needs a position, so the force value does not help.
            self.text(i, SEVERITY_CRITICAL, TEXT_NEED_POSITION if force else TEXT_NEED_FIX)
            return FAILED
        failures = [] if force else prearm.failures(vs, i)
        for text in failures:
            self.text(i, SEVERITY_CRITICAL, text)
        if failures:
            return FAILED
        now = self.now
        vs.armed[i] = True
        vs.epoch[i] += 1
        if self.world.on_ground[i]:
            self.world.motors[i] = _M_IDLE
            vs.landed_state[i] = _ON_GROUND
            vs.ground_since[i] = now
            self._hold(np.array([i]))
            self.world.setpoints.yaw_rad[i] = self.world.euler[i, 2]
            vs.home_enu[i] = self.world.position_enu[i]
            self.telemetry.send_now(i, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        else:  # armed while falling: the motors start and the mode takes over
            self.world.motors[i] = _M_ACTIVE
            vs.landed_state[i] = _IN_AIR
            self._enter(i, Mode(int(vs.mode[i])))
        self.text(i, SEVERITY_INFO, text)
        return ACCEPTED

    def disarm(self, i: int, *, force: bool = False) -> int:
        """Disarm vehicle i; refused in the air unless forced (param2 21196)."""
        if not self.states.armed[i]:
            return ACCEPTED
        if not force and self.states.landed_state[i] != _ON_GROUND:
            return FAILED
        self._disarm(i)
        return ACCEPTED

    def disarm_now(self, i: int, text: str) -> None:
        """Disarm vehicle i at once, wherever it is, saying ``text``."""
        self._disarm(i, text)

    def _disarm(self, i: int, text: str = "Disarming motors") -> None:
        vs = self.states
        vs.armed[i] = False
        self.world.motors[i] = _M_OFF
        vs.landed_state[i] = _ON_GROUND
        vs.target[i] = _T_HOLD
        vs.yaw_rate[i] = 0.0
        vs.epoch[i] += 1
        self.text(i, SEVERITY_INFO, text)
        if self._px4_row[i]:
            self.px4.disarmed(i)

    def _cmd_takeoff(self, i: int, c: VehicleCommand) -> int:
        if c.frame is not None and c.frame not in (
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        ):
            return DENIED
        return self.takeoff(i, c.z)

    def takeoff(self, i: int, altitude_m: float) -> int:
        """Climb to ``altitude_m`` above home (ArduPilot Mode::do_user_takeoff's checks)."""
        vs = self.states
        spec = MODES[Mode(int(vs.mode[i]))]
        if not (spec.user_takeoff and vs.armed[i]):
            return FAILED
        if vs.landed_state[i] != _ON_GROUND:
            return FAILED  # can't take off again
        target_z = vs.home_enu[i, 2] + float(altitude_m)
        if not math.isfinite(target_z) or target_z <= self.world.position_enu[i, 2]:
            return FAILED  # can't take off downwards
        sp = self.world.setpoints
        sp.position_enu[i, :2] = self.world.position_enu[i, :2]
        sp.position_enu[i, 2] = target_z
        sp.velocity_enu[i] = 0.0
        sp.position_valid[i] = True
        vs.target[i] = _T_HOLD
        vs.yaw_rate[i] = 0.0
        vs.takeoff_z[i] = target_z
        vs.takeoff_time[i] = self.now
        vs.landed_state[i] = _TAKEOFF
        self.world.motors[i] = _M_ACTIVE
        vs.epoch[i] += 1
        return ACCEPTED

    def _cmd_mode(self, i: int, mode: Mode) -> int:
        return ACCEPTED if self.set_mode(i, mode) else FAILED

    def _cmd_set_mode(self, i: int, c: VehicleCommand) -> int:
        return self._set_mode_common(i, _as_int(c.param1), c.param2)

    def _on_set_mode(self, i: int, msg) -> None:
        result = self._set_mode_common(i, msg.base_mode, msg.custom_mode)
        # ArduPilot acks the SET_MODE message with command = its message id (11).
        self.ack(
            i,
            mavlink.MAVLINK_MSG_ID_SET_MODE,
            result,
            (msg.get_srcSystem(), msg.get_srcComponent()),
        )

    def _set_mode_common(self, i: int, base_mode: int, custom_mode: float) -> int:
        if not int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return UNSUPPORTED
        mode = _mode_from_number(int(custom_mode)) if math.isfinite(custom_mode) else None
        if mode is None:
            self.text(i, SEVERITY_WARNING, f"No such mode {custom_mode:g}")
            return FAILED
        return ACCEPTED if self.set_mode(i, mode) else FAILED

    def set_mode(self, i: int, mode: Mode, *, land_pause_s: float = 0.0) -> bool:
        """Change vehicle i's mode (ArduPilot Copter::set_mode); False if refused."""
        vs = self.states
        if int(vs.mode[i]) == mode:
            return True
        spec = MODES[mode]
        if vs.armed[i] and spec.requires_gps and not vs.gps_ok()[i]:
            self.text(i, SEVERITY_WARNING, f"Mode change to {spec.name} failed: requires position")
            return False
        if vs.landed_state[i] in (_TAKEOFF, _LANDING):
            vs.landed_state[i] = _IN_AIR  # take-off / landing cancelled
        vs.mode[i] = mode
        vs.epoch[i] += 1
        if not np.isnan(vs.speed_override[i]).all():  # DO_CHANGE_SPEED lasts one mode
            vs.speed_override[i] = np.nan
            self._apply_cascade_params(i)
        self._enter(i, mode, land_pause_s=land_pause_s)
        if self._px4_row[i]:
            self.px4.behaviour_changed(i, mode)
        return True

    def enter(self, i: int, mode: Mode) -> None:
        """Start behaviour ``mode`` afresh for vehicle i from where it is (a personality's
        mode change between two modes of the same behaviour)."""
        self.states.epoch[i] += 1
        self._enter(i, mode)

    def launch(self, i: int) -> None:
        """Vehicle i, armed on the ground, spins up and holds where it is, airborne for the
        guided targets (PX4 OFFBOARD lifts off on a setpoint; no NAV_TAKEOFF)."""
        vs = self.states
        if not vs.armed[i] or vs.landed_state[i] != _ON_GROUND:
            return
        self._hold(np.array([i]))
        vs.takeoff_z[i] = self.world.position_enu[i, 2]
        vs.takeoff_time[i] = self.now
        vs.landed_state[i] = _TAKEOFF
        self.world.motors[i] = _M_ACTIVE

    def _enter(self, i: int, mode: Mode, *, land_pause_s: float = 0.0) -> None:
        """Initialise mode ``mode`` for vehicle i (its setpoints) from where it is now."""
        vs = self.states
        rows = np.array([i])
        vs.target[i] = _T_HOLD
        vs.yaw_rate[i] = 0.0
        if not vs.flying()[i]:
            self._hold(rows)
            return
        behaviour = MODES[mode].behaviour
        if behaviour in (Behaviour.GUIDED, Behaviour.HOLD):
            self._hold(rows, stopping=True)
        elif behaviour is Behaviour.LAND:
            self._start_landing(rows, land_pause_s)
        elif behaviour is Behaviour.RETURN:
            stop = self._stopping_point(rows)
            z = self.world.position_enu[i, 2]
            vs.rtl_phase[i] = _RTL_CLIMB
            vs.rtl_z[i] = max(z, vs.home_enu[i, 2] + vs.params["RTL_ALT"][i] / 100.0)
            sp = self.world.setpoints
            sp.position_enu[i, :2] = stop[0, :2]
            sp.position_enu[i, 2] = vs.rtl_z[i]
            sp.velocity_enu[i] = 0.0
            sp.position_valid[i] = True
        else:  # NO_PILOT: no throttle ever arrives, so it sinks
            sp = self.world.setpoints
            sp.position_valid[i] = False
            sp.velocity_enu[i] = (0.0, 0.0, -vs.params["LAND_SPEED"][i] / 100.0)

    def _stopping_point(self, rows: np.ndarray) -> np.ndarray:
        """(K, 3) m ENU: where the position PD brings each vehicle to rest without overshoot.

        With the target at p + v kd/kp the PD's speed demand starts equal to v, so it
        decelerates smoothly onto the point (ArduPilot's get_stopping_point, for this PD).
        """
        p = self.states.params
        with np.errstate(divide="ignore", invalid="ignore"):
            h = p["CSC_POS_KD"][rows] / p["CSC_POS_KP"][rows]
            v = p["CSC_ALT_KD"][rows] / p["CSC_ALT_KP"][rows]
        lag = np.column_stack([h, h, v])
        lag = np.where(np.isfinite(lag), lag, 0.0)  # kp = 0: no position loop, no lead
        return self.world.position_enu[rows] + self.world.velocity_enu[rows] * lag

    def _hold(self, rows: np.ndarray, *, stopping: bool = False) -> None:
        sp = self.world.setpoints
        sp.position_enu[rows] = (
            self._stopping_point(rows) if stopping else self.world.position_enu[rows]
        )
        sp.velocity_enu[rows] = 0.0
        sp.position_valid[rows] = True
        self.states.target[rows] = _T_HOLD
        self.states.yaw_rate[rows] = 0.0

    def _start_landing(self, rows: np.ndarray, pause_s: float = 0.0) -> None:
        vs = self.states
        sp = self.world.setpoints
        sp.position_enu[rows, :2] = self._stopping_point(rows)[:, :2]
        sp.position_valid[rows] = (True, True, False)
        sp.velocity_enu[rows] = 0.0
        vs.land_pause_until[rows] = self.now + pause_s
        flying = vs.flying()[rows]
        vs.landed_state[rows[flying]] = _LANDING

    def _cmd_reposition(self, i: int, c: VehicleCommand) -> int:
        vs = self.states
        change_mode = _as_int(c.param2, 0) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if vs.mode[i] != _MODE_GUIDED and not change_mode:
            return DENIED
        lat_e7, lon_e7 = (c.x, c.y) if c.frame is not None else (c.x * 1e7, c.y * 1e7)
        frame = c.frame if c.frame is not None else mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
        if not (abs(lat_e7) <= 90e7 and abs(lon_e7) <= 180e7) or frame not in guided.GLOBAL_FRAMES:
            return DENIED
        if not math.isfinite(c.z):
            return DENIED
        if not self.set_mode(i, Mode.GUIDED):
            return FAILED
        if not vs.flying()[i]:
            return ACCEPTED  # ArduPilot accepts it, but a landed copter does not move
        enu = self.guided.global_to_enu(
            np.array([i]),
            np.array([lat_e7]),
            np.array([lon_e7]),
            np.array([c.z]),
            np.array([guided.FRAME_CODE[frame]]),
        )[0]
        sp = self.world.setpoints
        sp.position_enu[i] = enu
        sp.velocity_enu[i] = 0.0
        sp.position_valid[i] = True
        vs.target[i] = _T_HOLD
        vs.yaw_rate[i] = 0.0
        if vs.landed_state[i] == _TAKEOFF:
            vs.landed_state[i] = _IN_AIR
        vs.epoch[i] += 1
        return ACCEPTED

    def _cmd_change_speed(self, i: int, c: VehicleCommand) -> int:
        if not c.param2 > 0.0:
            return DENIED
        axis = {0: 0, 1: 0, 2: 1, 3: 2}.get(_as_int(c.param1))
        if axis is None:
            return DENIED
        if self.states.mode[i] not in (Mode.GUIDED, Mode.RTL):
            return FAILED
        self.states.speed_override[i, axis] = c.param2
        self._apply_cascade_params(i)
        return ACCEPTED

    def _cmd_calibration(self, i: int, c: VehicleCommand) -> int:
        # ArduPilot: "*preflight*, remember?" The simulated sensors need no calibration.
        return TEMPORARILY_REJECTED if self.states.armed[i] else ACCEPTED

    def _cmd_set_message_interval(self, i: int, c: VehicleCommand) -> int:
        return self.telemetry.set_interval(i, _as_int(c.param1), c.param2)

    def _cmd_get_message_interval(self, i: int, c: VehicleCommand) -> int:
        return self.telemetry.report_interval(i, _as_int(c.param1))

    def _cmd_request_message(self, i: int, c: VehicleCommand) -> int:
        # ArduPilot acks first and sends the message after it.
        msg_id = int(c.param1) if math.isfinite(c.param1) else -1
        if not self.telemetry.can_send(msg_id):
            return FAILED
        self._after_ack.append(lambda: self.telemetry.send_now(i, msg_id))
        return ACCEPTED

    def _cmd_request_capabilities(self, i: int, c: VehicleCommand) -> int:
        msg_id = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
        self._after_ack.append(lambda: self.telemetry.send_now(i, msg_id))
        return ACCEPTED

    def _on_request_data_stream(self, i: int, msg) -> None:
        rate = float(msg.req_message_rate) if msg.start_stop else 0.0
        if msg.start_stop and rate <= 0.0:
            return
        self.telemetry.set_group_rate(i, msg.req_stream_id, rate)

    # ---- parameters ------------------------------------------------------------------------
    def _on_param_request_list(self, i: int, msg) -> None:
        paramtable.send_all(self.mav[i], self.states.params, i)

    def _on_param_request_read(self, i: int, msg) -> None:
        if not paramtable.send_requested(self.mav[i], self.states.params, i, msg):
            self.counters["rx_ignored"][i] += 1

    def _on_param_set(self, i: int, msg) -> None:
        k = PARAM_LOOKUP.get(msg.param_id)
        if k is None:
            self.counters["rx_ignored"][i] += 1
            return  # ArduPilot does not answer a set of a parameter it does not have
        name = PARAMS[k].name
        if self.set_param(i, name, float(msg.param_value)) and self.on_param_set is not None:
            self.on_param_set(i, name, float(self.states.params[name][i]))
        # Answer with the value now in force (unchanged if the new one was refused).
        paramtable.send_value(self.mav[i], self.states.params, i, k, msg.param_id)

    def set_param(self, i: int, name: str, value: float) -> bool:
        """Make ``value`` vehicle i's parameter ``name`` (or a 4.7 alias) as PARAM_SET does:
        integer types rounded, checked against the parameter's range, cascade gains and
        limits applied. False (nothing changes) for an unknown name or a refused value.
        A PX4 vehicle has PX4's table (:meth:`sitl.px4.Px4.set_param`)."""
        if self._px4_row[i]:
            return self.px4.set_param(i, name, value)
        k = PARAM_LOOKUP.get(name)
        value = None if k is None else paramtable.coerce(k, value)
        if value is None:
            return False
        p = PARAMS[k]
        self.states.params[p.name][i] = value
        if p.name in CASCADE_PARAMS:
            self._apply_cascade_params(i)
        return True

    def has_param(self, i: int, name: str) -> bool:
        """Vehicle i answers to parameter ``name`` (its personality's table, or an alias)."""
        if self._px4_row[i]:
            return self.px4.has_param(name)
        return name in PARAM_LOOKUP

    def set_underneath(self, i: int, name: str, value: float) -> None:
        """Set ArduPilot parameter column ``name`` of vehicle i without a range check (a
        personality's twin of its own parameter), applied to the cascade if it is a gain."""
        self.states.params[name][i] = value
        if name in CASCADE_PARAMS:
            self._apply_cascade_params(i)

    def _apply_cascade_params(self, i: int) -> None:
        """Vehicle i's cascade gains, tilt and speed limits from its parameters."""
        v = {name: float(self.states.params[name][i]) for name in CASCADE_PARAMS}
        base = self.world.frame
        cascade = replace(
            base.cascade,
            position=Gains(v["CSC_POS_KP"], v["CSC_POS_KD"]),
            altitude=Gains(v["CSC_ALT_KP"], v["CSC_ALT_KD"]),
            attitude=Gains(v["CSC_ATT_KP"], v["CSC_ATT_KD"]),
            yaw=Gains(v["CSC_YAW_KP"], v["CSC_YAW_KD"]),
            max_tilt_deg=v["ANGLE_MAX"] / 100.0,
        )
        h, up, down = self.speed_limits(i)
        frame = replace(base, cascade=cascade, limits=Limits(h, up, down))
        self.world.set_cascade_frame(i, frame)

    # ---- the tick --------------------------------------------------------------------------
    def tick(self, dt: float) -> None:
        """Mode logic for every vehicle after the world advanced ``dt`` seconds."""
        vs = self.states
        now = self.now
        if self.on_tick is not None:
            self.on_tick(now)
        if vs.armed.any():
            flying = vs.flying()
            self.guided.tick(now, dt, flying)
            done = (vs.landed_state == _TAKEOFF) & (
                self.world.position_enu[:, 2] >= vs.takeoff_z - TAKEOFF_DONE_M
            )
            if done.any():
                vs.landed_state[done] = _IN_AIR
            self._tick_rtl(now, flying)
            landing = self.landing_rows()
            self._tick_descents(now, flying, landing)
            self._tick_touchdown(now, landing)
            self._tick_auto_disarm(now)
        if self.px4 is not None:
            self.px4.tick(now)
        if self._failsafe_check_due(now):
            self._tick_failsafe(now)
        if self.signing.active:
            self._tick_signing(now)
        battery.tick(vs, self.world.rotor_speed, self._thrust_coefficient, dt)
        slot = math.floor(now * battery.FS_CHECK_HZ + _SLOT_EPS)
        if slot > self._battery_slot:
            self._battery_slot = slot
            timing = np.isfinite(vs.battery_low_since) | np.isfinite(vs.battery_crit_since)
            if vs.armed.any() or timing.any():
                self._tick_battery_failsafe(now)

    @staticmethod
    def _check_slot(time_s: float) -> int:
        """The number of whole FS_GCS_CHECK_PERIOD_S periods in ``time_s`` (s)."""
        return math.floor(time_s * FS_GCS_CHECK_HZ + _SLOT_EPS)

    def _failsafe_check_due(self, now: float) -> bool:
        """True once per FS_GCS_CHECK_PERIOD_S: simulated time ``now`` (s) has crossed a
        multiple of it since the last check (ArduCopter's three_hz_loop)."""
        slot = self._check_slot(now)
        if slot <= self._failsafe_slot:
            return False
        self._failsafe_slot = slot
        return True

    def _tick_rtl(self, now: float, flying: np.ndarray) -> None:
        vs = self.states
        rtl = (vs.mode == _MODE_RTL) & flying
        if not rtl.any():
            return
        sp = self.world.setpoints
        pos = self.world.position_enu
        climb = rtl & (vs.rtl_phase == _RTL_CLIMB) & (pos[:, 2] >= vs.rtl_z - RTL_CLIMB_DONE_M)
        if climb.any():
            vs.rtl_phase[climb] = _RTL_RETURN
            sp.position_enu[climb, :2] = vs.home_enu[climb, :2]
            sp.position_enu[climb, 2] = vs.rtl_z[climb]
        away = np.hypot(*(pos[:, :2] - vs.home_enu[:, :2]).T)
        arrived = rtl & (vs.rtl_phase == _RTL_RETURN) & (away < RTL_ARRIVED_M)
        if arrived.any():
            vs.rtl_phase[arrived] = _RTL_LOITER
            vs.rtl_loiter_until[arrived] = now + vs.params["RTL_LOITER_TIME"][arrived] / 1e3
        descend = rtl & (vs.rtl_phase == _RTL_LOITER) & (now >= vs.rtl_loiter_until)
        if descend.any():
            rows = np.flatnonzero(descend)
            vs.rtl_phase[rows] = _RTL_DESCEND
            self._start_landing(rows)
            sp.position_enu[rows, :2] = vs.home_enu[rows, :2]

    def _tick_descents(self, now: float, flying: np.ndarray, landing: np.ndarray) -> None:
        vs = self.states
        sp = self.world.setpoints
        landing = landing & flying
        if landing.any():
            alt = self.world.position_enu[:, 2] - vs.home_enu[:, 2]
            high = np.where(
                vs.params["LAND_SPEED_HIGH"] > 0,
                vs.params["LAND_SPEED_HIGH"],
                vs.params["WPNAV_SPEED_DN"],
            )
            low = np.minimum(vs.params["LAND_SPEED"], high)
            speed = np.where(alt > vs.params["LAND_ALT_LOW"] / 100.0, high, low) / 100.0
            speed = np.where(now < vs.land_pause_until, 0.0, speed)
            sp.velocity_enu[landing, 2] = -speed[landing]
            vs.landed_state[landing] = _LANDING
        sinking = (vs.mode == _MODE_STABILIZE) & flying
        if sinking.any():
            sp.position_valid[sinking] = False
            sp.velocity_enu[sinking] = 0.0
            sp.velocity_enu[sinking, 2] = -vs.params["LAND_SPEED"][sinking] / 100.0

    def _tick_touchdown(self, now: float, landing: np.ndarray) -> None:
        vs = self.states
        world = self.world
        down = (
            vs.armed
            & world.landed
            & ((vs.landed_state == _IN_AIR) | (vs.landed_state == _LANDING))
            & (world.motors == _M_ACTIVE)
            & (now - vs.takeoff_time > TOUCHDOWN_GRACE_S)
        )
        # LAND (and RTL's descent) disarm at once on touchdown; an armed landed vehicle
        # in LAND disarms too.
        disarm = (down | (vs.armed & world.landed & ~vs.flying())) & landing
        disarm &= self.disarm_on_touchdown
        for i in np.flatnonzero(disarm):
            self._disarm(int(i))
        rest = down & ~disarm
        if rest.any():
            vs.landed_state[rest] = _ON_GROUND
            world.motors[rest] = _M_IDLE
            vs.ground_since[rest] = now
            self._hold(np.flatnonzero(rest))

    def _tick_auto_disarm(self, now: float) -> None:
        vs = self.states
        delay = vs.params["DISARM_DELAY"]
        idle = (
            vs.armed
            & (vs.landed_state == _ON_GROUND)
            & (delay > 0)
            & (now - vs.ground_since >= delay)
        )
        for i in np.flatnonzero(idle):
            self._disarm(int(i))

    def _tick_failsafe(self, now: float) -> None:
        """ArduCopter failsafe_gcs_check at simulated time ``now`` (s), armed or not.

        Only vehicles with FS_GCS_ENABLE > 0 that have heard SYSID_MYGCS at least once
        are checked (as ArduCopter returns early otherwise, a failsafe that is on when
        FS_GCS_ENABLE is set to 0 stays on). Silent longer than FS_GCS_TIMEOUT (s): the
        failsafe starts; heard again within it: it clears.
        """
        vs = self.states
        checked = (vs.params["FS_GCS_ENABLE"] > 0) & np.isfinite(vs.gcs_seen)
        if not checked.any():
            return
        silent_s = now - vs.gcs_seen
        timeout_s = vs.params["FS_GCS_TIMEOUT"]
        recovered = checked & vs.failsafe_gcs & (silent_s < timeout_s)
        for i in np.flatnonzero(recovered):
            vs.failsafe_gcs[i] = False
            self.text(int(i), SEVERITY_WARNING, "GCS Failsafe Cleared")
        trigger = checked & ~vs.failsafe_gcs & (silent_s > timeout_s)
        for i in np.flatnonzero(trigger):
            vs.failsafe_gcs[i] = True
            self._failsafe_action(int(i))

    def _failsafe_action(self, i: int) -> None:
        """ArduPilot failsafe_gcs_on_event: what FS_GCS_ENABLE asks, or disarm on the ground."""
        vs = self.states
        if not vs.armed[i]:
            self.text(i, SEVERITY_WARNING, "GCS Failsafe")
            return
        if vs.landed_state[i] == _ON_GROUND:
            self._disarm(i)
            self.text(i, SEVERITY_WARNING, "GCS Failsafe - Disarming")
            return
        if self.landing_rows()[i]:
            self.text(i, SEVERITY_WARNING, "GCS Failsafe - Continuing Landing")
            return
        self.text(i, SEVERITY_WARNING, "GCS Failsafe")
        action = int(vs.params["FS_GCS_ENABLE"][i])
        if action in (4, 5):
            self.set_mode(i, Mode.LAND, land_pause_s=LAND_PAUSE_S)
        elif action == 7:
            if not self.set_mode(i, Mode.BRAKE):
                self.set_mode(i, Mode.LAND, land_pause_s=LAND_PAUSE_S)
        elif not self.set_mode(i, Mode.RTL):
            self.set_mode(i, Mode.LAND, land_pause_s=LAND_PAUSE_S)

    def _tick_battery_failsafe(self, now: float) -> None:
        """AP_BattMonitor::check_failsafes at 10 Hz: a vehicle whose battery reached a higher
        failsafe level says so and, if the level's action ranks at least as high as the one
        taken before (ArduCopter's _failsafe_priorities), takes it."""
        vs = self.states
        level = battery.failsafe_check(vs, now)
        rising = level > vs.battery_failsafe
        if not rising.any():
            return
        volts = battery.voltage(vs)
        for i in np.flatnonzero(rising).tolist():
            new = int(level[i])
            vs.battery_failsafe[i] = new
            self.text(
                i,
                SEVERITY_WARNING,
                battery.failsafe_text(new, float(volts[i]), float(vs.battery_used_mah[i])),
            )
            name = "BATT_FS_CRT_ACT" if new == battery.FS_CRITICAL else "BATT_FS_LOW_ACT"
            action = int(vs.params[name][i])
            rank = battery.action_priority(action)
            if rank <= vs.battery_fs_priority[i]:
                vs.battery_fs_priority[i] = rank
                self._battery_failsafe_action(i, action)

    def _battery_failsafe_action(self, i: int, action: int) -> None:
        """Copter::handle_battery_failsafe: on the ground disarm, else do ``action`` (a
        BATT_FS_*_ACT value; this SITL has no SmartRTL or mission, so 3 and 6 are RTL, 4
        LAND)."""
        vs = self.states
        if vs.landed_state[i] == _ON_GROUND:
            self._disarm(i)
            self.text(i, SEVERITY_WARNING, "Battery Failsafe - Disarming")
            return
        self.text(i, SEVERITY_WARNING, "Battery Failsafe")
        if action in (1, 4):
            self.set_mode(i, Mode.LAND, land_pause_s=LAND_PAUSE_S)
        elif action in (2, 3, 6):
            if not self.set_mode(i, Mode.RTL):
                self.set_mode(i, Mode.LAND, land_pause_s=LAND_PAUSE_S)
        elif action == 5:
            self._disarm(i)  # terminate: the motors stop where it is
        elif action == 7 and not self.set_mode(i, Mode.BRAKE):
            self.set_mode(i, Mode.LAND, land_pause_s=LAND_PAUSE_S)

    def crash(self, i: int) -> None:
        """Vehicle i fell (a failed motor) and hit the ground: ArduCopter's crash check says
        so and disarms it."""
        if self.states.armed[i]:
            self.text(i, SEVERITY_EMERGENCY, TEXT_CRASH)
            self._disarm(i)

    def ekf_failsafe(self, i: int) -> None:
        """Copter::failsafe_ekf_event for vehicle i (its EKF lost the position): in a mode
        that needs a position (or with FS_EKF_ACTION 3 in any), LAND after a pause (ALT_HOLD,
        action 2, is not modelled: LAND as its fallback)."""
        vs = self.states
        if vs.failsafe_ekf[i] or vs.params["FS_EKF_THRESH"][i] <= 0 or not vs.armed[i]:
            return
        vs.failsafe_ekf[i] = True
        self.text(i, SEVERITY_CRITICAL, TEXT_EKF_VARIANCE)
        spec = MODES[Mode(int(vs.mode[i]))]
        if vs.mode[i] == _MODE_LAND:
            return  # already landing (without GPS)
        if not spec.requires_gps and vs.params["FS_EKF_ACTION"][i] != 3:
            return
        self.set_mode(i, Mode.LAND, land_pause_s=LAND_PAUSE_S)
        self.text(i, SEVERITY_CRITICAL, f"EKF Failsafe: changed to {MODES[Mode.LAND].name} Mode")

    def ekf_failsafe_clear(self, i: int) -> None:
        """Copter::failsafe_ekf_off_event: the position is back; the mode is not given back."""
        if self.states.failsafe_ekf[i]:
            self.states.failsafe_ekf[i] = False
            self.text(i, SEVERITY_CRITICAL, TEXT_EKF_CLEARED)

    def reboot(self, i: int) -> None:
        """Vehicle i boots again now, on the ground under where it is (see
        :meth:`World.place_on_ground`): disarmed in the boot mode, its autopilot state as at
        power-on (:meth:`VehicleStates.reboot`: parameters, charge and faults kept), its
        streams at their defaults, queued guided targets dropped, time_boot_ms from 0."""
        world = self.world
        world.place_on_ground([i])
        vs = self.states
        epoch = int(vs.epoch[i])
        vs.reboot(np.array([i]), world.position_enu[i : i + 1], self.now)
        vs.epoch[i] = epoch + 1  # what was queued before is dropped
        if self._px4_row[i]:
            self.px4.boot(np.array([i]))
        self._apply_cascade_params(i)
        self.telemetry.reset_streams(i)

    # ---- summary ---------------------------------------------------------------------------
    def totals(self) -> dict[str, int]:
        """Counter totals over all vehicles."""
        return {name: int(c.sum()) for name, c in self.counters.items()}
