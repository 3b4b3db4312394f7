"""The simulated autopilot's parameter table: ArduPilot names, types, defaults and ranges.

:data:`PARAMS` lists every parameter a vehicle has, in the order PARAM_REQUEST_LIST
sends them (their index is PARAM_VALUE.param_index). Each vehicle holds one value of
each, a row of ``VehicleStates.params`` (:mod:`sitl.state`). Values are in the
parameter's own unit (cm/s, cdeg, ms... as ArduPilot has them); integer types are
carried as floats, as MAV_PARAM_TYPE C casts do on the wire. This module only says
what a value may be and how it is sent; applying one (the cascade gains, the speed
limits) is the vehicle's work (:meth:`sitl.vehicle.Fleet.set_param`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.params import Airframe


def _positive(v: float) -> bool:
    return v > 0.0


def _non_negative(v: float) -> bool:
    return v >= 0.0


def _between(lo: float, hi: float) -> Callable[[float], bool]:
    return lambda v: lo <= v <= hi


def _open_closed(lo: float, hi: float) -> Callable[[float], bool]:
    return lambda v: lo < v <= hi


@dataclass(frozen=True)
class Param:
    """One parameter: its ArduPilot name, MAVLink type, default and what it means."""

    name: str
    kind: int
    """MAV_PARAM_TYPE: REAL32 is a float; the integer types are sent as floats (cast)."""
    default: Callable[[Airframe], float]
    doc: str
    valid: Callable[[float], bool] = _non_negative


_I8, _I16, _I32, _F = (
    mavlink.MAV_PARAM_TYPE_INT8,
    mavlink.MAV_PARAM_TYPE_INT16,
    mavlink.MAV_PARAM_TYPE_INT32,
    mavlink.MAV_PARAM_TYPE_REAL32,
)


def _const(value: float) -> Callable[[Airframe], float]:
    return lambda _frame: value


_P = Param
# fmt: off
PARAMS: tuple[Param, ...] = (
    _P("SYSID_THISMAV", _I16, _const(0.0), "this vehicle's system id (read at boot)",
       _between(1, 255)),
    _P("SYSID_MYGCS", _I16, _const(255.0), "system id whose HEARTBEATs feed the GCS failsafe",
       _between(1, 255)),
    _P("FS_GCS_ENABLE", _I8, _const(0.0), "GCS failsafe: 0 off, 1/2/3/6 RTL, 4/5 LAND, 7 BRAKE",
       _between(0, 7)),
    _P("FS_GCS_TIMEOUT", _F, _const(5.0), "s without a GCS heartbeat before the failsafe",
       _positive),
    _P("GUID_TIMEOUT", _F, _const(3.0), "s: a guided velocity target not renewed stops",
       _positive),
    _P("DISARM_DELAY", _I8, _const(10.0), "s landed and idle before auto-disarm (0 never)",
       _between(0, 127)),
    _P("WPNAV_SPEED", _F, lambda f: 100.0 * f.limits.speed_horizontal_m_s,
       "cm/s horizontal speed limit", _positive),
    _P("WPNAV_SPEED_UP", _F, lambda f: 100.0 * f.limits.speed_up_m_s,
       "cm/s climb speed limit (also the take-off climb rate)", _positive),
    _P("WPNAV_SPEED_DN", _F, lambda f: 100.0 * f.limits.speed_down_m_s,
       "cm/s descent speed limit", _positive),
    _P("LAND_SPEED", _I16, _const(50.0), "cm/s final descent speed", _between(30, 200)),
    _P("LAND_SPEED_HIGH", _I16, _const(0.0), "cm/s descent above LAND_ALT_LOW (0: WPNAV_SPEED_DN)",
       _between(0, 2500)),
    _P("LAND_ALT_LOW", _I16, _const(1000.0), "cm: below this, descend at LAND_SPEED",
       _between(100, 10000)),
    _P("RTL_ALT", _I32, _const(1500.0), "cm above home to return at (0: current)",
       _between(0, 300000)),
    _P("RTL_LOITER_TIME", _I32, _const(5000.0), "ms to hover above home before landing",
       _between(0, 60000)),
    _P("ANGLE_MAX", _I16, lambda f: 100.0 * f.cascade.max_tilt_deg, "cdeg tilt limit",
       _between(1000, 8000)),
    _P("CSC_POS_KP", _F, lambda f: f.cascade.position.kp, "1/s^2 horizontal position kp",
       _between(0, 50)),
    _P("CSC_POS_KD", _F, lambda f: f.cascade.position.kd, "1/s horizontal position kd",
       _open_closed(0, 50)),
    _P("CSC_ALT_KP", _F, lambda f: f.cascade.altitude.kp, "1/s^2 altitude kp", _between(0, 50)),
    _P("CSC_ALT_KD", _F, lambda f: f.cascade.altitude.kd, "1/s altitude kd",
       _open_closed(0, 50)),
    _P("CSC_ATT_KP", _F, lambda f: f.cascade.attitude.kp, "1/s^2 roll/pitch kp",
       _between(0, 500)),
    _P("CSC_ATT_KD", _F, lambda f: f.cascade.attitude.kd, "1/s roll/pitch kd",
       _open_closed(0, 100)),
    _P("CSC_YAW_KP", _F, lambda f: f.cascade.yaw.kp, "1/s^2 yaw kp", _between(0, 500)),
    _P("CSC_YAW_KD", _F, lambda f: f.cascade.yaw.kd, "1/s yaw kd", _open_closed(0, 100)),
    _P("BATT_CAPACITY", _I32, _const(5000.0), "mAh of the battery", _positive),
    _P("BATT_ARM_VOLT", _F, _const(0.0), "V: pre-arm check, battery at least this (0: off)",
       _non_negative),
    _P("BATT_LOW_VOLT", _F, _const(10.5),
       "V: low battery failsafe below this for BATT_LOW_TIMER (0: off)", _non_negative),
    _P("BATT_LOW_MAH", _F, _const(0.0), "mAh: low battery failsafe with less left (0: off)",
       _non_negative),
    _P("BATT_CRT_VOLT", _F, _const(0.0),
       "V: critical battery failsafe below this for BATT_LOW_TIMER (0: off)", _non_negative),
    _P("BATT_CRT_MAH", _F, _const(0.0),
       "mAh: critical battery failsafe with less left (0: off)", _non_negative),
    _P("BATT_LOW_TIMER", _I8, _const(10.0),
       "s a voltage must stay below its threshold (0: no voltage failsafe)", _between(0, 120)),
    _P("BATT_FS_LOW_ACT", _I8, _const(0.0),
       "low battery: 0 none, 1 LAND, 2 RTL, 3 SmartRTL/RTL, 4 SmartRTL/LAND, 5 terminate, "
       "6 DO_LAND_START/RTL, 7 BRAKE/LAND", _between(0, 7)),
    _P("BATT_FS_CRT_ACT", _I8, _const(0.0), "critical battery: as BATT_FS_LOW_ACT",
       _between(0, 7)),
    _P("FS_EKF_ACTION", _I8, _const(1.0),
       "EKF failsafe: 1 LAND, 2 ALT_HOLD (LAND here), 3 LAND even in STABILIZE", _between(1, 3)),
    _P("FS_EKF_THRESH", _F, _const(0.8), "EKF failsafe variance threshold (0: failsafe off)",
       _non_negative),
    _P("SIM_GPS_DISABLE", _I8, _const(0.0), "1: the simulated GPS has no fix", _between(0, 1)),
)
# fmt: on
PARAM_INDEX = {p.name: k for k, p in enumerate(PARAMS)}
PARAM_ALIASES: dict[str, str] = {
    "MAV_SYSID": "SYSID_THISMAV",
    "MAV_GCS_SYSID": "SYSID_MYGCS",
}
"""ArduPilot 4.7's names -> the pre-4.7 names above. PARAMS (and so PARAM_REQUEST_LIST)
keeps the old names; PARAM_REQUEST_READ and PARAM_SET by the new name read and set the
same value, and the PARAM_VALUE reply carries the name that was asked for."""
PARAM_LOOKUP = PARAM_INDEX | {new: PARAM_INDEX[old] for new, old in PARAM_ALIASES.items()}
"""Every name a vehicle answers to (its own or a 4.7 alias) -> its index in PARAMS."""
CASCADE_PARAMS = frozenset(
    {"WPNAV_SPEED", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN", "ANGLE_MAX"}
    | {p.name for p in PARAMS if p.name.startswith("CSC_")}
)
"""Parameters that change the cascade (its gains, tilt and speed limits) when set."""
_INT_LIMITS = {_I8: (-128, 127), _I16: (-32768, 32767), _I32: (-(2**31), 2**31 - 1)}


def defaults(frame: Airframe, sysids: Sequence[int]) -> dict[str, np.ndarray]:
    """Every parameter's value for each vehicle at boot: name -> (N,) in its unit.
    SYSID_THISMAV is the vehicle's system id."""
    n = len(sysids)
    values = {p.name: np.full(n, float(p.default(frame))) for p in PARAMS}
    values["SYSID_THISMAV"][:] = np.asarray(sysids, dtype=np.int64)
    return values


def coerce(k: int, value: float) -> float | None:
    """``value`` as PARAM_SET makes it for parameter k: an integer type rounded; None if
    refused (not finite, or outside the parameter's range)."""
    p = PARAMS[k]
    if p.kind in _INT_LIMITS and math.isfinite(value):
        value = float(round(value))
    if not (math.isfinite(value) and p.valid(value)):
        return None
    return value


def send_value(
    mav: mavlink.MAVLink, values: dict[str, np.ndarray], i: int, k: int, name: str | None = None
) -> None:
    """PARAM_VALUE of vehicle i's parameter k, under ``name`` (an alias asked for) or its own."""
    p = PARAMS[k]
    mav.param_value_send(
        (name or p.name).encode(), float(values[p.name][i]), p.kind, len(PARAMS), k
    )


def send_all(mav: mavlink.MAVLink, values: dict[str, np.ndarray], i: int) -> None:
    """PARAM_REQUEST_LIST: every parameter of vehicle i, in order."""
    for k in range(len(PARAMS)):
        send_value(mav, values, i, k)


def send_requested(mav: mavlink.MAVLink, values: dict[str, np.ndarray], i: int, msg) -> bool:
    """PARAM_REQUEST_READ (by index, or by name or alias when the index is negative);
    False, and nothing sent, for a parameter vehicle i does not have."""
    if msg.param_index >= 0:
        k, name = msg.param_index, None
    else:
        k, name = PARAM_LOOKUP.get(msg.param_id, -1), msg.param_id
    if not 0 <= k < len(PARAMS):
        return False
    send_value(mav, values, i, k, name)
    return True
