"""The PX4 personality: PX4's modes, parameters, commands and failsafes over the same physics.

A vehicle whose ``VehicleStates.autopilot`` is MAV_AUTOPILOT_PX4 speaks PX4 on the wire
and the :class:`Px4` object here is its autopilot: the Fleet (:mod:`sitl.vehicle`) hands
it that vehicle's messages and commands and calls :meth:`Px4.tick` once a tick. Underneath,
every PX4 mode runs one of the Fleet's existing behaviours (:data:`PX4_MODES`: hold,
land, return, guided setpoints), so no new physics is needed; ``VehicleStates.mode``
holds that behaviour and ``VehicleStates.px4_mode`` the PX4 custom_mode HEARTBEAT reports.

What follows PX4's source (v1.15/main):

* Modes (``px4_custom_mode.h``): custom_mode = main << 16 | sub << 24; MAV_CMD_DO_SET_MODE
  param1 MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 main, param3 sub; SET_MODE likewise
  (``Commander::handle_command``). A mode change is always allowed while disarmed; armed,
  the mode must be able to run (``UserModeIntention::change``), else
  MAV_RESULT_TEMPORARILY_REJECTED with "Switching to X is currently not possible". This
  SITL has no RC: the manual modes (Manual, Altitude, Position, Acro, Stabilized) cannot
  run armed, nor be armed in, and a vehicle boots in Hold (AUTO.LOITER), as PX4 switches a
  vehicle without manual control to Hold. Mission has no mission to fly: refused armed.
* HEARTBEAT (``mavlink/streams/HEARTBEAT.hpp``): MAV_AUTOPILOT_PX4, base_mode
  CUSTOM_MODE_ENABLED | SAFETY_ARMED when armed | MANUAL_INPUT in manual modes |
  STABILIZE | AUTO + GUIDED in the AUTO modes; system_status STANDBY disarmed, ACTIVE armed,
  CRITICAL armed in a failsafe.
* Arming (``Commander::arm``/``disarm``): refused with TEMPORARILY_REJECTED and the failing
  check's STATUSTEXT; a GCS's arm always runs the checks (the 21196 force only forces a
  disarm); disarm in the air refused ("Disarming denied: not landed"). Auto-disarm on the
  ground after COM_DISARM_LAND s once it has flown, COM_DISARM_PRFLT s if it never took off.
* NAV_TAKEOFF (``Commander`` + ``navigator/takeoff.cpp``): switches to AUTO.TAKEOFF (also
  disarmed: the vehicle then waits, and climbs when armed); param7 is the altitude AMSL,
  NaN: MIS_TAKEOFF_ALT above home; higher already: "Already higher than takeoff altitude"
  and it holds; at the altitude, AUTO.LOITER.
* OFFBOARD (``mavlink_receiver.cpp``, ``HealthAndArmingChecks/checks/offboardCheck.cpp``,
  ``failsafe/failsafe.cpp``): SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT addressed to the
  vehicle are the offboard signal; they are flown only in OFFBOARD (the ArduPilot guided
  path, :mod:`sitl.guided`). Entering OFFBOARD armed needs the signal: as offboardCheck.cpp
  has it, a setpoint less than COM_OF_LOSS_T s old (PX4's user guide asks for a stream
  faster than 2 Hz; the check itself accepts one recent setpoint, and MAVSDK's Offboard
  plugin relies on that: one setpoint, then start). Without a setpoint for COM_OF_LOSS_T s
  the vehicle takes COM_OBL_RC_ACT's action
  (checkModeFallback): 0 Position, 1 Altitude, 2 Stabilized all need manual control, which
  this SITL never has, so they end in Return (as PX4's fallback chain does); 3 Return,
  4 Land, 5 Hold, 6 Terminate and 7 Disarm (motors off). The user still intends OFFBOARD:
  when the setpoints come back the vehicle returns to it (the fallback clears with its
  condition).
* Data-link loss (``failsafe.cpp``): no GCS HEARTBEAT for COM_DL_LOSS_T s while armed (not
  in Land) takes NAV_DLL_ACT's action: 0 none (PX4's default), 1 Hold, 2 Return, 3 Land,
  5 Terminate, 6 Disarm; Return and Land first hold COM_FAIL_ACT_T s ("Failsafe activated:
  entering Hold for N seconds"); it stays until the user changes mode (OnModeChangeOrDisarm).
* RTL (``navigator/rtl``): climb to RTL_RETURN_ALT above home (or stay higher), fly home,
  descend to RTL_DESCEND_ALT, hover RTL_LAND_DELAY s, land. Land descends at
  MPC_Z_VEL_MAX_DN then MPC_LAND_SPEED below MPC_LAND_ALT2.
* Parameters (``mavlink_parameters.cpp``): PX4 names; INT32 values travel bytewise (the
  integer's 4 bytes in PARAM_VALUE's float), floats as floats; a vehicle has this table,
  never ArduPilot's. Setting a PX4 parameter that has an ArduPilot twin underneath
  (:attr:`Px4Param.mirror`) also sets the twin, so the shared behaviours obey it.
* Commands PX4's Commander does not take answer MAV_RESULT_UNSUPPORTED.

This module never imports :mod:`sitl.vehicle` (the Fleet hands itself in).
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import battery
from sitl.modes import LandedState, Mode, RtlPhase
from sitl.params import Airframe
from sitl.state import PX4 as MAV_AUTOPILOT_PX4

if TYPE_CHECKING:
    from sitl.state import VehicleStates

Fleet = Any
"""sitl.vehicle.Fleet, which hands itself in (not imported: no import circle)."""
VehicleCommand = Any
"""sitl.vehicle.VehicleCommand."""

M = mavlink
ACCEPTED = M.MAV_RESULT_ACCEPTED
DENIED = M.MAV_RESULT_DENIED
TEMPORARILY_REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED
UNSUPPORTED = M.MAV_RESULT_UNSUPPORTED
FAILED = M.MAV_RESULT_FAILED
CRITICAL = M.MAV_SEVERITY_CRITICAL
INFO = M.MAV_SEVERITY_INFO
WARNING = M.MAV_SEVERITY_WARNING

FORCE_MAGIC = 21196
"""param2 of ARM_DISARM that forces (PX4: a disarm in the air; a GCS arm is always checked)."""
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (4 << 8) | M.FIRMWARE_VERSION_TYPE_OFFICIAL
"""Reported as PX4 v1.15.4 (major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE)."""
CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
)
"""AUTOPILOT_VERSION.capabilities of a PX4 vehicle (what this SITL implements of PX4's)."""

_ON_GROUND = int(LandedState.ON_GROUND)
_TAKEOFF = int(LandedState.TAKEOFF)
_IN_AIR = int(LandedState.IN_AIR)
_RTL_LOITER = int(RtlPhase.LOITER)


def custom_mode(main: int, sub: int = 0) -> int:
    """px4_custom_mode.h: main_mode in bits 16-23, sub_mode in bits 24-31."""
    return (main << 16) | (sub << 24)


class Px4Mode(enum.IntEnum):
    """PX4 modes by their HEARTBEAT custom_mode."""

    MANUAL = custom_mode(1)
    ALTCTL = custom_mode(2)
    POSCTL = custom_mode(3)
    AUTO_TAKEOFF = custom_mode(4, 2)
    AUTO_LOITER = custom_mode(4, 3)
    AUTO_MISSION = custom_mode(4, 4)
    AUTO_RTL = custom_mode(4, 5)
    AUTO_LAND = custom_mode(4, 6)
    ACRO = custom_mode(5)
    OFFBOARD = custom_mode(6)
    STABILIZED = custom_mode(7)


@dataclass(frozen=True)
class Px4ModeSpec:
    """What a PX4 mode is here."""

    label: str
    """As PX4 names it to the user (STATUSTEXT, QGC)."""
    behaviour: Mode
    """The Fleet behaviour (an ArduPilot mode of :mod:`sitl.modes`) it runs."""
    manual: bool = False
    """Needs manual control (RC): never runs armed here, cannot be armed in."""
    position: bool = False
    """Needs a position estimate (a GPS fix)."""
    auto: bool = False
    """An AUTO mode (HEARTBEAT AUTO | GUIDED flags)."""
    prevents_arming: bool = False
    """PX4's mode_req_prevent_arming: cannot be armed in."""
    mission: bool = False
    """Needs a mission (this SITL has none)."""


PX4_MODES: dict[Px4Mode, Px4ModeSpec] = {
    Px4Mode.MANUAL: Px4ModeSpec("Manual", Mode.STABILIZE, manual=True),
    Px4Mode.ALTCTL: Px4ModeSpec("Altitude", Mode.STABILIZE, manual=True),
    Px4Mode.POSCTL: Px4ModeSpec("Position", Mode.LOITER, manual=True, position=True),
    Px4Mode.AUTO_TAKEOFF: Px4ModeSpec("Takeoff", Mode.LOITER, position=True, auto=True),
    Px4Mode.AUTO_LOITER: Px4ModeSpec("Hold", Mode.LOITER, position=True, auto=True),
    Px4Mode.AUTO_MISSION: Px4ModeSpec(
        "Mission", Mode.LOITER, position=True, auto=True, mission=True
    ),
    Px4Mode.AUTO_RTL: Px4ModeSpec(
        "Return", Mode.RTL, position=True, auto=True, prevents_arming=True
    ),
    Px4Mode.AUTO_LAND: Px4ModeSpec("Land", Mode.LAND, auto=True, prevents_arming=True),
    Px4Mode.ACRO: Px4ModeSpec("Acro", Mode.STABILIZE, manual=True),
    Px4Mode.OFFBOARD: Px4ModeSpec("Offboard", Mode.GUIDED, position=True),
    Px4Mode.STABILIZED: Px4ModeSpec("Stabilized", Mode.STABILIZE, manual=True),
}
BOOT_MODE = Px4Mode.AUTO_LOITER
"""No manual control here: PX4 puts such a vehicle in Hold."""
_FROM_BEHAVIOUR = {
    Mode.STABILIZE: Px4Mode.STABILIZED,
    Mode.GUIDED: Px4Mode.OFFBOARD,
    Mode.LOITER: Px4Mode.AUTO_LOITER,
    Mode.BRAKE: Px4Mode.AUTO_LOITER,
    Mode.RTL: Px4Mode.AUTO_RTL,
    Mode.LAND: Px4Mode.AUTO_LAND,
}
"""A behaviour a shared path (EKF or battery failsafe) switched to -> the PX4 mode shown."""
_MANUAL_MODES = [int(m) for m, s in PX4_MODES.items() if s.manual]
_AUTO_MODES = [int(m) for m, s in PX4_MODES.items() if s.auto]
_OFFBOARD = int(Px4Mode.OFFBOARD)
_TAKEOFF_MODE = int(Px4Mode.AUTO_TAKEOFF)
_LOITER_MODE = int(Px4Mode.AUTO_LOITER)
_LAND_MODE = int(Px4Mode.AUTO_LAND)
_RTL_MODE = int(Px4Mode.AUTO_RTL)


def mode_of(main: int, sub: int) -> Px4Mode | None:
    """DO_SET_MODE's main and sub mode -> the mode (sub mode ignored outside AUTO; AUTO
    with sub 0 is Mission, as Commander has it); None if this SITL has no such mode."""
    value = custom_mode(4, sub if sub > 0 else 4) if main == 4 else custom_mode(main)
    try:
        return Px4Mode(value)
    except ValueError:
        return None


def heartbeat_fields(
    states: VehicleStates, rows: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(base_mode, custom_mode, system_status) of PX4 vehicles ``rows`` (HEARTBEAT.hpp)."""
    mode = states.px4_mode[rows]
    armed = states.armed[rows]
    manual = np.isin(mode, _MANUAL_MODES)
    auto = np.isin(mode, _AUTO_MODES)
    base = (
        M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | np.where(armed, M.MAV_MODE_FLAG_SAFETY_ARMED, 0)
        | np.where(manual, M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED, 0)
        | np.where(mode != int(Px4Mode.ACRO), M.MAV_MODE_FLAG_STABILIZE_ENABLED, 0)
        | np.where(auto, M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED, 0)
    )
    failsafe = states.px4_offboard_fallback[rows] | (
        states.failsafe_gcs[rows] & (states.px4_mode[rows] != states.px4_intended[rows])
    )
    status = np.where(
        armed, np.where(failsafe, M.MAV_STATE_CRITICAL, M.MAV_STATE_ACTIVE), M.MAV_STATE_STANDBY
    )
    return base, mode, status


# ---- parameters ------------------------------------------------------------------------------
_INT32 = M.MAV_PARAM_TYPE_INT32
_REAL32 = M.MAV_PARAM_TYPE_REAL32


@dataclass(frozen=True)
class Px4Param:
    """One PX4 parameter: name, MAVLink type (INT32 or REAL32), default, meaning."""

    name: str
    kind: int
    default: Callable[[Airframe], float]
    doc: str
    valid: Callable[[float], bool] = lambda v: True
    mirror: tuple[str, float] | None = None
    """(ArduPilot parameter underneath, factor): setting this one sets that to value x factor
    (the shared behaviours read the ArduPilot names)."""


def _c(v: float) -> Callable[[Airframe], float]:
    return lambda _f: v


def _between(lo: float, hi: float) -> Callable[[float], bool]:
    return lambda v: lo <= v <= hi


def _pos(v: float) -> bool:
    return v > 0


_P = Px4Param
# fmt: off
PX4_PARAMS: tuple[Px4Param, ...] = (
    _P("MAV_SYS_ID", _INT32, _c(1), "this vehicle's system id (read at boot)", _between(1, 250)),
    _P("MIS_TAKEOFF_ALT", _REAL32, _c(2.5), "m above home a take-off without altitude climbs to",
       _between(0, 80)),
    _P("COM_OF_LOSS_T", _REAL32, _c(1.0), "s without offboard setpoints before the failsafe",
       _between(0, 60)),
    _P("COM_OBL_RC_ACT", _INT32, _c(0),
       "offboard loss: 0 Position, 1 Altitude, 2 Stabilized (no RC here: all Return), 3 Return, "
       "4 Land, 5 Hold, 6 Terminate, 7 Disarm", _between(0, 7)),
    _P("NAV_DLL_ACT", _INT32, _c(0),
       "data-link loss: 0 disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm",
       lambda v: v in (0, 1, 2, 3, 5, 6)),
    _P("NAV_RCL_ACT", _INT32, _c(2), "manual-control loss: 1 Hold, 2 Return, 3 Land, ...",
       _between(0, 7)),
    _P("COM_DL_LOSS_T", _INT32, _c(10), "s without a GCS heartbeat before the data link is lost",
       _between(5, 300)),
    _P("COM_FAIL_ACT_T", _REAL32, _c(5.0), "s of Hold before a failsafe's Return or Land",
       _between(0, 25)),
    _P("COM_DISARM_LAND", _REAL32, _c(2.0), "s landed before auto-disarm (<= 0: never)",
       _between(-1, 20)),
    _P("COM_DISARM_PRFLT", _REAL32, _c(10.0), "s armed without taking off before auto-disarm "
       "(<= 0: never)", _between(-1, 20)),
    _P("RTL_RETURN_ALT", _REAL32, _c(60.0), "m above home Return flies home at",
       _between(0, 150), ("RTL_ALT", 100.0)),
    _P("RTL_DESCEND_ALT", _REAL32, _c(30.0), "m above home Return descends to over home",
       _between(0, 100)),
    _P("RTL_LAND_DELAY", _REAL32, _c(0.0), "s Return hovers at RTL_DESCEND_ALT before landing",
       _between(0, 300), ("RTL_LOITER_TIME", 1000.0)),
    _P("MPC_XY_VEL_MAX", _REAL32, lambda f: f.limits.speed_horizontal_m_s,
       "m/s horizontal speed limit (default: the airframe's)", _pos, ("WPNAV_SPEED", 100.0)),
    _P("MPC_Z_VEL_MAX_UP", _REAL32, lambda f: f.limits.speed_up_m_s,
       "m/s climb speed limit (default: the airframe's)", _pos, ("WPNAV_SPEED_UP", 100.0)),
    _P("MPC_Z_VEL_MAX_DN", _REAL32, lambda f: f.limits.speed_down_m_s,
       "m/s descent speed limit (default: the airframe's)", _pos, ("WPNAV_SPEED_DN", 100.0)),
    _P("MPC_LAND_SPEED", _REAL32, _c(0.7), "m/s final landing descent speed", _between(0.3, 2.0),
       ("LAND_SPEED", 100.0)),
    _P("MPC_LAND_ALT2", _REAL32, _c(5.0), "m above home below which landing is at MPC_LAND_SPEED",
       _between(1, 100), ("LAND_ALT_LOW", 100.0)),
    _P("MPC_TILTMAX_AIR", _REAL32, lambda f: f.cascade.max_tilt_deg, "deg tilt limit",
       _between(10, 80), ("ANGLE_MAX", 100.0)),
    _P("CSC_POS_KP", _REAL32, lambda f: f.cascade.position.kp, "1/s^2 horizontal position kp",
       _between(0, 50), ("CSC_POS_KP", 1.0)),
    _P("CSC_POS_KD", _REAL32, lambda f: f.cascade.position.kd, "1/s horizontal position kd",
       lambda v: 0 < v <= 50, ("CSC_POS_KD", 1.0)),
    _P("CSC_ALT_KP", _REAL32, lambda f: f.cascade.altitude.kp, "1/s^2 altitude kp",
       _between(0, 50), ("CSC_ALT_KP", 1.0)),
    _P("CSC_ALT_KD", _REAL32, lambda f: f.cascade.altitude.kd, "1/s altitude kd",
       lambda v: 0 < v <= 50, ("CSC_ALT_KD", 1.0)),
    _P("CSC_ATT_KP", _REAL32, lambda f: f.cascade.attitude.kp, "1/s^2 roll/pitch kp",
       _between(0, 500), ("CSC_ATT_KP", 1.0)),
    _P("CSC_ATT_KD", _REAL32, lambda f: f.cascade.attitude.kd, "1/s roll/pitch kd",
       lambda v: 0 < v <= 100, ("CSC_ATT_KD", 1.0)),
    _P("CSC_YAW_KP", _REAL32, lambda f: f.cascade.yaw.kp, "1/s^2 yaw kp", _between(0, 500),
       ("CSC_YAW_KP", 1.0)),
    _P("CSC_YAW_KD", _REAL32, lambda f: f.cascade.yaw.kd, "1/s yaw kd", lambda v: 0 < v <= 100,
       ("CSC_YAW_KD", 1.0)),
    _P("BAT1_CAPACITY", _REAL32, _c(5000.0), "mAh of the battery", _pos,
       ("BATT_CAPACITY", 1.0)),
    _P("SIM_GPS_DISABLE", _INT32, _c(0), "1: the simulated GPS has no fix", _between(0, 1),
       ("SIM_GPS_DISABLE", 1.0)),
)
# fmt: on
PX4_INDEX = {p.name: k for k, p in enumerate(PX4_PARAMS)}
PX4_PARAM_COLUMNS = (
    frozenset(PX4_INDEX)
    - {"SIM_GPS_DISABLE"}
    - {p.name for p in PX4_PARAMS if p.name.startswith("CSC_")}
)
"""The columns of ``VehicleStates.params`` only PX4 vehicles have (the CSC_* gains and
SIM_GPS_DISABLE are the ArduPilot table's own columns, shared)."""
UNDERNEATH = {
    "FS_GCS_ENABLE": 0.0,
    "GUID_TIMEOUT": math.inf,
    "DISARM_DELAY": 0.0,
    "LAND_SPEED_HIGH": 0.0,
    "BATT_LOW_VOLT": 0.0,
    "BATT_CRT_VOLT": 0.0,
    "BATT_LOW_MAH": 0.0,
    "BATT_CRT_MAH": 0.0,
    "BATT_FS_LOW_ACT": 0.0,
    "BATT_FS_CRT_ACT": 0.0,
}
"""ArduPilot behaviours a PX4 vehicle does not have, switched off underneath: the GCS and
battery failsafes, the guided timeout and DISARM_DELAY (PX4's own replace them); landing
above MPC_LAND_ALT2 at MPC_Z_VEL_MAX_DN."""


def encode_value(kind: int, value: float) -> float:
    """PARAM_VALUE.param_value: an INT32's four bytes as the float (bytewise), a float as is."""
    if kind == _INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_value(kind: int, value: float) -> float:
    """PARAM_SET.param_value -> the parameter's value (bytewise for INT32)."""
    if kind == _INT32:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


def add_defaults(
    values: dict[str, np.ndarray], frame: Airframe, sysids: list[int], rows: np.ndarray
) -> None:
    """Give ``values`` (name -> (N,) array, the ArduPilot table's) PX4's columns and, on PX4
    vehicles ``rows`` ((N,) bool), PX4's defaults underneath (:data:`UNDERNEATH`, mirrors)."""
    n = len(sysids)
    for p in PX4_PARAMS:
        if p.name not in values:
            values[p.name] = np.full(n, float(p.default(frame)))
        if p.mirror is not None:
            twin, factor = p.mirror
            values[twin][rows] = float(p.default(frame)) * factor
    values["MAV_SYS_ID"][:] = np.asarray(sysids, dtype=np.int64)
    for name, v in UNDERNEATH.items():
        values[name][rows] = v


# ---- the personality -------------------------------------------------------------------------
class Px4:
    """The PX4 autopilot of the Fleet's PX4 vehicles (``rows``: (N,) bool)."""

    def __init__(self, fleet: Fleet, rows: np.ndarray) -> None:
        self.fleet = fleet
        self.states = fleet.states
        self.rows = rows
        self.handlers: dict[int, Callable] = dict(fleet.message_handlers)
        self.handlers.update(
            {
                M.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
                M.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
                M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_global,
                M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_local,
                M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
                M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
                M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            }
        )
        shared = fleet.command_handlers
        self.commands: dict[int, Callable[[int, VehicleCommand], int]] = {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            M.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            M.MAV_CMD_NAV_LAND: self._cmd_land,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            M.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            M.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            M.MAV_CMD_PREFLIGHT_CALIBRATION: shared[M.MAV_CMD_PREFLIGHT_CALIBRATION],
            M.MAV_CMD_SET_MESSAGE_INTERVAL: shared[M.MAV_CMD_SET_MESSAGE_INTERVAL],
            M.MAV_CMD_GET_MESSAGE_INTERVAL: shared[M.MAV_CMD_GET_MESSAGE_INTERVAL],
            M.MAV_CMD_REQUEST_MESSAGE: shared[M.MAV_CMD_REQUEST_MESSAGE],
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: shared[
                M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
            ],
        }
        self.boot(np.flatnonzero(rows))

    def boot(self, rows: np.ndarray) -> None:
        """PX4 vehicles ``rows`` at power-on: Hold, disarmed."""
        vs = self.states
        vs.px4_mode[rows] = vs.px4_intended[rows] = vs.px4_after_disarm[rows] = int(BOOT_MODE)
        vs.mode[rows] = int(PX4_MODES[BOOT_MODE].behaviour)

    # ---- modes --------------------------------------------------------------------------------
    def can_run(self, i: int, mode: Px4Mode) -> str | None:
        """None if vehicle i can fly ``mode`` now, else why not (for the STATUSTEXT)."""
        spec = PX4_MODES[mode]
        vs = self.states
        if spec.manual:
            return "no manual control input"
        if spec.mission:
            return "no valid mission"
        if spec.position and not vs.gps_ok()[i]:
            return "no valid position estimate"
        if mode is Px4Mode.OFFBOARD and not self.offboard_signal(i):
            return "no offboard signal"
        return None

    def offboard_signal(self, i: int) -> bool:
        """The offboard signal is there: the last setpoint is less than COM_OF_LOSS_T s old
        (offboardCheck.cpp's ``data_is_recent``)."""
        vs = self.states
        return self.fleet.now - vs.px4_sp_last[i] < vs.params["COM_OF_LOSS_T"][i]

    def request_mode(self, i: int, mode: Px4Mode) -> int:
        """A mode change the user asked for (UserModeIntention::change) -> MAV_RESULT."""
        vs = self.states
        if vs.armed[i]:
            why = self.can_run(i, mode)
            if why is not None:
                self.fleet.text(
                    i, CRITICAL, f"Switching to {PX4_MODES[mode].label} is currently not possible"
                )
                return TEMPORARILY_REJECTED
        spec = PX4_MODES[mode]
        vs.px4_intended[i] = int(mode)
        if not spec.prevents_arming and mode is not Px4Mode.AUTO_TAKEOFF:
            vs.px4_after_disarm[i] = int(mode)
        vs.px4_offboard_fallback[i] = False
        vs.px4_failsafe_at[i] = np.inf  # a user's mode change ends a failsafe
        if mode is Px4Mode.AUTO_TAKEOFF:
            return self._start_takeoff(i)
        self.fly(i, mode)
        return ACCEPTED

    def fly(self, i: int, mode: Px4Mode) -> None:
        """Vehicle i flies ``mode`` now (its behaviour underneath), whoever asked."""
        vs = self.states
        behaviour = PX4_MODES[mode].behaviour
        if int(vs.mode[i]) != behaviour:
            self.fleet.set_mode(i, behaviour)
        elif mode is not Px4Mode(int(vs.px4_mode[i])) and behaviour in (Mode.LOITER, Mode.GUIDED):
            self.fleet.enter(i, behaviour)  # e.g. Takeoff -> Hold: stop where it is
        vs.px4_mode[i] = int(mode)

    def behaviour_changed(self, i: int, behaviour: Mode) -> None:
        """A shared path (a failsafe of the Fleet) switched vehicle i's behaviour."""
        self.states.px4_mode[i] = int(_FROM_BEHAVIOUR[behaviour])

    def _cmd_set_mode(self, i: int, c: VehicleCommand) -> int:
        return self._set_mode(i, c.param1, c.param2, c.param3)

    def _on_set_mode(self, i: int, msg) -> None:
        cm = int(msg.custom_mode)
        result = self._set_mode(i, msg.base_mode, (cm >> 16) & 0xFF, (cm >> 24) & 0xFF)
        self.fleet.ack(
            i, M.MAV_CMD_DO_SET_MODE, result, (msg.get_srcSystem(), msg.get_srcComponent())
        )

    def _set_mode(self, i: int, base: float, main: float, sub: float) -> int:
        if not all(math.isfinite(x) for x in (base, main, sub)):
            return DENIED
        if not int(base) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return UNSUPPORTED  # PX4's base-mode-only switching is not modelled
        mode = mode_of(int(main) & 0xFF, int(sub) & 0xFF)
        if mode is None:
            if int(main) == 4:
                self.fleet.text(i, CRITICAL, "Unsupported auto mode")
            return TEMPORARILY_REJECTED
        return self.request_mode(i, mode)

    # ---- arming -------------------------------------------------------------------------------
    def arm_failures(self, i: int) -> list[str]:
        """The STATUSTEXTs of vehicle i's failing arming checks (PX4's health and arming
        checks for the current mode); empty: it may arm."""
        vs = self.states
        mode = Px4Mode(int(vs.px4_mode[i]))
        spec = PX4_MODES[mode]
        out = []
        if spec.manual:
            out.append("Preflight Fail: No manual control input")
        elif spec.prevents_arming:
            out.append(f"Arming denied: {spec.label} mode not suitable for arming")
        elif spec.mission:
            out.append("Arming denied: no valid mission")
        elif mode is Px4Mode.OFFBOARD and not self.offboard_signal(i):
            out.append("Arming denied: no offboard signal")
        if not vs.gps_ok()[i] and (spec.position or spec.auto):
            out.append("Preflight Fail: No valid global position estimate")
        if battery.below_arming(vs)[i]:
            out.append("Preflight Fail: low battery")
        if vs.prearm_fault[i]:
            out.extend(vs.prearm_texts[i])
        return out

    def _cmd_arm_disarm(self, i: int, c: VehicleCommand) -> int:
        action = round(c.param1) if math.isfinite(c.param1) else -1
        forced = math.isfinite(c.param2) and round(c.param2) == FORCE_MAGIC
        if action == 1:
            return self.arm(i)
        if action == 0:
            return self.disarm(i, forced=forced)
        self.fleet.text(i, CRITICAL, f"Unsupported ARM_DISARM param: {c.param1:.3f}")
        return UNSUPPORTED

    def arm(self, i: int) -> int:
        """Commander::arm from a GCS: the checks always run; TEMPORARILY_REJECTED with their
        STATUSTEXTs. Armed in AUTO.TAKEOFF, the take-off starts."""
        vs = self.states
        if vs.armed[i]:
            return ACCEPTED
        failures = self.arm_failures(i)
        for text in failures:
            self.fleet.text(i, CRITICAL, text)
        if failures:
            return TEMPORARILY_REJECTED
        self.fleet.arm(i, force=True, text="Armed by external command")
        vs.armed_at[i] = self.fleet.now
        if vs.px4_mode[i] == _TAKEOFF_MODE:
            self._start_takeoff(i)
        return ACCEPTED

    def disarm(self, i: int, *, forced: bool = False) -> int:
        vs = self.states
        if not vs.armed[i]:
            return ACCEPTED
        if not forced and vs.landed_state[i] != _ON_GROUND:
            self.fleet.text(i, CRITICAL, "Disarming denied: not landed")
            return TEMPORARILY_REJECTED
        self.fleet.disarm_now(i, "Disarmed by external command")
        return ACCEPTED

    def disarmed(self, i: int) -> None:
        """Vehicle i was disarmed (by anything): back to the mode after disarming."""
        vs = self.states
        mode = Px4Mode(int(vs.px4_after_disarm[i]))
        vs.px4_intended[i] = int(mode)
        vs.px4_offboard_fallback[i] = False
        vs.px4_failsafe_at[i] = np.inf
        vs.px4_takeoff_amsl[i] = np.nan
        self.fly(i, mode)

    # ---- take-off, land, return -------------------------------------------------------------
    def _cmd_takeoff(self, i: int, c: VehicleCommand) -> int:
        vs = self.states
        if vs.armed[i] and self.can_run(i, Px4Mode.AUTO_TAKEOFF) is not None:
            self.fleet.text(i, CRITICAL, "Switching to Takeoff is currently not possible")
            return TEMPORARILY_REJECTED
        vs.px4_takeoff_amsl[i] = c.z if math.isfinite(c.z) else np.nan
        return self.request_mode(i, Px4Mode.AUTO_TAKEOFF)

    def _start_takeoff(self, i: int) -> int:
        """AUTO.TAKEOFF: climb to the asked altitude (AMSL; NaN: MIS_TAKEOFF_ALT above home),
        then Hold. Disarmed it waits for the arm."""
        vs = self.states
        fleet = self.fleet
        vs.px4_mode[i] = _TAKEOFF_MODE
        behaviour = PX4_MODES[Px4Mode.AUTO_TAKEOFF].behaviour
        if int(vs.mode[i]) != behaviour:
            fleet.set_mode(i, behaviour)
            vs.px4_mode[i] = _TAKEOFF_MODE
        if not vs.armed[i]:
            return ACCEPTED
        ground_amsl = fleet.ltp.alt_m
        home_amsl = ground_amsl + vs.home_enu[i, 2]
        amsl = vs.px4_takeoff_amsl[i]
        if not math.isfinite(amsl):
            amsl = home_amsl + vs.params["MIS_TAKEOFF_ALT"][i]
        target_rel = float(amsl - home_amsl)
        z = fleet.world.position_enu[i, 2]
        if vs.home_enu[i, 2] + target_rel <= z + 0.05:
            if vs.flying()[i]:
                fleet.text(i, CRITICAL, "Already higher than takeoff altitude")
                self.fly(i, Px4Mode.AUTO_LOITER)
                vs.px4_intended[i] = _LOITER_MODE
            return ACCEPTED
        if vs.flying()[i]:
            fleet.enter(i, behaviour)
            sp = fleet.world.setpoints
            sp.position_enu[i, 2] = vs.home_enu[i, 2] + target_rel
            vs.takeoff_z[i] = vs.home_enu[i, 2] + target_rel
            vs.landed_state[i] = _TAKEOFF
            vs.epoch[i] += 1
            return ACCEPTED
        fleet.takeoff(i, target_rel)
        return ACCEPTED

    def _cmd_land(self, i: int, c: VehicleCommand) -> int:
        result = self._command_mode(i, Px4Mode.AUTO_LAND)
        if result == ACCEPTED:
            self.fleet.text(i, INFO, "Landing at current position")
        return result

    def _cmd_rtl(self, i: int, c: VehicleCommand) -> int:
        result = self._command_mode(i, Px4Mode.AUTO_RTL)
        if result == ACCEPTED:
            self.fleet.text(i, INFO, "Returning to launch")
        return result

    def _command_mode(self, i: int, mode: Px4Mode) -> int:
        return self.request_mode(i, mode)

    def _cmd_reposition(self, i: int, c: VehicleCommand) -> int:
        """DO_REPOSITION: only with the change-mode flag (else UNSUPPORTED, as Commander);
        Hold, then fly to the position (NaN lat/lon: stay; NaN alt: keep the altitude)."""
        flags = round(c.param2) if math.isfinite(c.param2) else 0
        if (flags & 1) == 0 or (flags & ~1) != 0:
            return UNSUPPORTED
        result = self.request_mode(i, Px4Mode.AUTO_LOITER)
        if result != ACCEPTED or not self.states.flying()[i]:
            return result
        fleet = self.fleet
        pos = fleet.world.position_enu[i].copy()
        lat_e7, lon_e7 = (c.x, c.y) if c.frame is not None else (c.x * 1e7, c.y * 1e7)
        target = pos.copy()
        if math.isfinite(lat_e7) and math.isfinite(lon_e7) and (lat_e7 or lon_e7):
            alt = c.z if math.isfinite(c.z) else fleet.ltp.alt_m + pos[2]
            enu = fleet.guided.global_to_enu(
                np.array([i]),
                np.array([lat_e7]),
                np.array([lon_e7]),
                np.array([alt]),
                np.array([0]),
            )[0]
            target[:2] = enu[:2]
            if math.isfinite(c.z):
                target[2] = enu[2]
        elif math.isfinite(c.z):
            target[2] = c.z - fleet.ltp.alt_m
        sp = fleet.world.setpoints
        sp.position_enu[i] = target
        sp.velocity_enu[i] = 0.0
        sp.position_valid[i] = True
        return ACCEPTED

    # ---- setpoints and heartbeats -----------------------------------------------------------
    def _setpoint(self, i: int) -> None:
        """An offboard setpoint reached vehicle i: the signal's clock; armed on the ground
        in OFFBOARD, the motors spin up so the setpoint can lift it."""
        vs = self.states
        vs.px4_sp_last[i] = self.fleet.now
        if vs.px4_mode[i] == _OFFBOARD and vs.armed[i] and vs.landed_state[i] == _ON_GROUND:
            self.fleet.launch(i)

    def _on_global(self, i: int, msg) -> None:
        self._setpoint(i)
        self.fleet.guided.on_global(i, msg)

    def _on_local(self, i: int, msg) -> None:
        self._setpoint(i)
        self.fleet.guided.on_local(i, msg)

    def _on_heartbeat(self, i: int, msg) -> None:
        if msg.type == M.MAV_TYPE_GCS:  # PX4 counts any ground station's heartbeat
            self.states.gcs_seen[i] = self.fleet.now

    # ---- parameters ---------------------------------------------------------------------------
    def _send_param(self, i: int, k: int) -> None:
        p = PX4_PARAMS[k]
        value = encode_value(p.kind, float(self.states.params[p.name][i]))
        self.fleet.mav[i].param_value_send(p.name.encode(), value, p.kind, len(PX4_PARAMS), k)

    def _on_param_request_list(self, i: int, msg) -> None:
        for k in range(len(PX4_PARAMS)):
            self._send_param(i, k)

    def _on_param_request_read(self, i: int, msg) -> None:
        k = msg.param_index if msg.param_index >= 0 else PX4_INDEX.get(msg.param_id, -1)
        if not 0 <= k < len(PX4_PARAMS):
            self.fleet.counters["rx_ignored"][i] += 1
            return
        self._send_param(i, k)

    def _on_param_set(self, i: int, msg) -> None:
        k = PX4_INDEX.get(msg.param_id)
        if k is None:
            self.fleet.counters["rx_ignored"][i] += 1
            self.fleet.text(i, INFO, f"[pm] unknown param: {msg.param_id}")
            return
        p = PX4_PARAMS[k]
        value = decode_value(p.kind, float(msg.param_value))
        if self.set_param(i, p.name, value) and self.fleet.on_param_set is not None:
            self.fleet.on_param_set(i, p.name, float(self.states.params[p.name][i]))
        self._send_param(i, k)

    @staticmethod
    def has_param(name: str) -> bool:
        """A PX4 vehicle has parameter ``name``."""
        return name in PX4_INDEX

    def set_param(self, i: int, name: str, value: float) -> bool:
        """Set PX4 parameter ``name`` of vehicle i (integers rounded, range checked, its
        ArduPilot twin underneath set too); False, nothing changed, if unknown or refused."""
        k = PX4_INDEX.get(name)
        if k is None or not math.isfinite(value):
            return False
        p = PX4_PARAMS[k]
        if p.kind == _INT32:
            value = float(round(value))
        if not p.valid(value):
            return False
        self.states.params[p.name][i] = value
        if p.mirror is not None:
            twin, factor = p.mirror
            self.fleet.set_underneath(i, twin, value * factor)
        return True

    # ---- the tick -----------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """PX4's own mode logic for its vehicles, after the Fleet's (vectorised over rows)."""
        vs = self.states
        px4 = self.rows
        armed = px4 & vs.armed
        if armed.any():
            self._tick_takeoff_done(armed)
            self._tick_rtl_descend(armed)
            self._tick_offboard(now, armed)
            self._tick_failsafe_due(now, armed)
            self._tick_auto_disarm(now, armed)
        self._tick_datalink(now, px4)

    def _tick_takeoff_done(self, armed: np.ndarray) -> None:
        vs = self.states
        done = armed & (vs.px4_mode == _TAKEOFF_MODE) & (vs.landed_state == _IN_AIR)
        for i in np.flatnonzero(done).tolist():
            vs.px4_takeoff_amsl[i] = np.nan
            vs.px4_mode[i] = vs.px4_intended[i] = _LOITER_MODE

    def _tick_rtl_descend(self, armed: np.ndarray) -> None:
        vs = self.states
        over_home = armed & (vs.mode == int(Mode.RTL)) & (vs.rtl_phase == _RTL_LOITER)
        if over_home.any():
            sp = self.fleet.world.setpoints
            low = vs.home_enu[over_home, 2] + vs.params["RTL_DESCEND_ALT"][over_home]
            sp.position_enu[over_home, 2] = np.minimum(sp.position_enu[over_home, 2], low)

    def _tick_offboard(self, now: float, armed: np.ndarray) -> None:
        vs = self.states
        silent = now - vs.px4_sp_last
        lost = armed & (vs.px4_mode == _OFFBOARD) & (silent > vs.params["COM_OF_LOSS_T"])
        for i in np.flatnonzero(lost).tolist():
            self._offboard_lost(i)
        back = armed & vs.px4_offboard_fallback & (vs.px4_intended == _OFFBOARD)
        for i in np.flatnonzero(back).tolist():
            if self.offboard_signal(i) and self.can_run(i, Px4Mode.OFFBOARD) is None:
                vs.px4_offboard_fallback[i] = False
                self.fly(i, Px4Mode.OFFBOARD)
                self.fleet.text(i, INFO, "Failsafe cleared: back to Offboard")

    def _offboard_lost(self, i: int) -> None:
        """checkModeFallback for the offboard signal: COM_OBL_RC_ACT's action."""
        vs = self.states
        action = int(vs.params["COM_OBL_RC_ACT"][i])
        self.fleet.text(i, CRITICAL, "Offboard control signal lost")
        if action in (6, 7):
            self.fleet.text(i, CRITICAL, "Failsafe activated: disarming")
            self.fleet.disarm_now(i, "Disarmed by failsafe")
            return
        mode = {4: Px4Mode.AUTO_LAND, 5: Px4Mode.AUTO_LOITER}.get(action, Px4Mode.AUTO_RTL)
        mode = self._runnable(i, mode)
        vs.px4_offboard_fallback[i] = True
        self.fleet.text(i, CRITICAL, f"Failsafe activated: switching to {PX4_MODES[mode].label}")
        self.fly(i, mode)

    def _runnable(self, i: int, mode: Px4Mode) -> Px4Mode:
        """A failsafe's mode, or Land if it cannot run (no position for Hold or Return)."""
        return mode if self.can_run(i, mode) is None else Px4Mode.AUTO_LAND

    def _tick_datalink(self, now: float, px4: np.ndarray) -> None:
        """The GCS link: lost after COM_DL_LOSS_T s without a GCS heartbeat (once one was
        heard), regained when one comes; NAV_DLL_ACT's action armed and in the air."""
        vs = self.states
        heard = px4 & np.isfinite(vs.gcs_seen)
        if not heard.any():
            return
        silent = now - vs.gcs_seen
        timeout = vs.params["COM_DL_LOSS_T"]
        regained = heard & vs.failsafe_gcs & (silent < timeout)
        for i in np.flatnonzero(regained).tolist():
            vs.failsafe_gcs[i] = False
            self.fleet.text(i, INFO, "Data link regained")
        lost = heard & ~vs.failsafe_gcs & (silent > timeout)
        for i in np.flatnonzero(lost).tolist():
            vs.failsafe_gcs[i] = True
            self.fleet.text(i, CRITICAL, "Connection to ground station lost")
            self._datalink_lost(i)

    def _datalink_lost(self, i: int) -> None:
        vs = self.states
        action = int(vs.params["NAV_DLL_ACT"][i])
        if action == 0 or not vs.armed[i] or vs.px4_intended[i] == _LAND_MODE:
            return
        if vs.landed_state[i] == _ON_GROUND:
            return
        if action in (5, 6):
            self.fleet.text(i, CRITICAL, "Failsafe activated: disarming")
            self.fleet.disarm_now(i, "Disarmed by failsafe")
            return
        mode = {1: Px4Mode.AUTO_LOITER, 2: Px4Mode.AUTO_RTL}.get(action, Px4Mode.AUTO_LAND)
        mode = self._runnable(i, mode)
        delay = float(vs.params["COM_FAIL_ACT_T"][i])
        if mode is not Px4Mode.AUTO_LOITER and delay > 0.1:
            self.fleet.text(
                i, CRITICAL, f"Failsafe activated: entering Hold for {delay:.0f} seconds"
            )
            hold = self._runnable(i, Px4Mode.AUTO_LOITER)
            self.fly(i, hold)
            if hold is Px4Mode.AUTO_LOITER:
                vs.px4_failsafe_at[i] = self.fleet.now + delay
                vs.px4_failsafe_mode[i] = int(mode)
                return
        self.fleet.text(i, CRITICAL, f"Failsafe activated: switching to {PX4_MODES[mode].label}")
        self.fly(i, mode)

    def _tick_failsafe_due(self, now: float, armed: np.ndarray) -> None:
        vs = self.states
        due = armed & (vs.px4_failsafe_at <= now)
        for i in np.flatnonzero(due).tolist():
            vs.px4_failsafe_at[i] = np.inf
            mode = self._runnable(i, Px4Mode(int(vs.px4_failsafe_mode[i])))
            self.fleet.text(
                i, CRITICAL, f"Failsafe activated: switching to {PX4_MODES[mode].label}"
            )
            self.fly(i, mode)

    def _tick_auto_disarm(self, now: float, armed: np.ndarray) -> None:
        """COM_DISARM_LAND s after landing, COM_DISARM_PRFLT s after an arm without take-off
        (<= 0: never)."""
        vs = self.states
        flew = vs.takeoff_time >= vs.armed_at
        delay = np.where(flew, vs.params["COM_DISARM_LAND"], vs.params["COM_DISARM_PRFLT"])
        idle = (
            armed & (vs.landed_state == _ON_GROUND) & (delay > 0) & (now - vs.ground_since >= delay)
        )
        for i in np.flatnonzero(idle).tolist():
            why = "landing" if flew[i] else "auto preflight disarming"
            self.fleet.disarm_now(i, f"Disarmed by {why}")


def is_px4(autopilot: np.ndarray) -> np.ndarray:
    """(N,) bool: the rows of PX4 vehicles."""
    return np.asarray(autopilot) == MAV_AUTOPILOT_PX4
