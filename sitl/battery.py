"""The battery model: the current the rotors draw, the charge used, voltage and charge left.

Ideal momentum theory for the rotors (T^1.5 / sqrt(2 rho A)) over an efficiency, plus
the avionics; a 3S LiPo with a linear discharge curve and an internal resistance. The
state is rows of :class:`~sitl.state.VehicleStates` (``battery_used_mah``,
``battery_current_a``, ``battery_drain``, the failsafe's ``battery_*``); the capacity
and the arming voltage are the parameters BATT_CAPACITY (mAh) and BATT_ARM_VOLT (V).

The battery failsafe is AP_BattMonitor's (ArduPilot 4.5), checked at 10 Hz while armed:
the voltage under load below BATT_LOW_VOLT (BATT_CRT_VOLT) for more than BATT_LOW_TIMER
seconds, or the charge left below BATT_LOW_MAH (BATT_CRT_MAH) at once, raises the level
to low (critical); a level is reached once and only ever rises (until a reboot). What the
vehicle then does (BATT_FS_LOW_ACT, BATT_FS_CRT_ACT) is :class:`sitl.vehicle.Fleet`'s.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sitl.state import VehicleStates

AIR_DENSITY_KG_M3 = 1.225
ROTOR_DISC_AREA_M2 = 4 * math.pi * 0.127**2
"""m^2: four 10-inch rotors, the F450's usual props."""
POWER_EFFICIENCY = 0.35
"""Figure of merit times motor and ESC efficiency: hover draws about 8 A at 11.1 V."""
AVIONICS_CURRENT_A = 0.3
BATTERY_FULL_V = 12.6
BATTERY_EMPTY_V = 10.5
BATTERY_NOMINAL_V = 11.1
BATTERY_RESISTANCE_OHM = 0.02

TEXT_BATTERY_LOW = "Arm: Battery 1 below minimum arming voltage"
"""AP_BattMonitor's arming check: battery voltage below BATT_ARM_VOLT."""

FS_NONE, FS_LOW, FS_CRITICAL = 0, 1, 2
"""Battery failsafe levels (AP_BattMonitor::Failsafe)."""
FS_NAMES = {FS_LOW: "low", FS_CRITICAL: "critical"}
FS_CHECK_HZ = 10.0
"""Hz: AP_BattMonitor::read (and so check_failsafes) runs in ArduCopter's 10 Hz loop."""
FS_ACTION_PRIORITIES = (5, 1, 2, 4, 3, 0)
"""ArduCopter's _failsafe_priorities, most important first: Terminate, Land, RTL,
SmartRTL or Land, SmartRTL or RTL, None; an action not listed ranks after them all."""


def failsafe_text(level: int, volts: float, used_mah: float) -> str:
    """AP_BattMonitor::check_failsafes' STATUSTEXT (severity WARNING) for battery 1."""
    return f"Battery 1 is {FS_NAMES[level]} {volts:.2f}V used {used_mah:.0f} mAh"


def action_priority(action: int) -> int:
    """The rank of BATT_FS_*_ACT ``action`` in :data:`FS_ACTION_PRIORITIES` (0 first)."""
    try:
        return FS_ACTION_PRIORITIES.index(action)
    except ValueError:
        return len(FS_ACTION_PRIORITIES)


def tick(
    states: VehicleStates, rotor_speed: np.ndarray, thrust_coefficient: float, dt: float
) -> None:
    """Draw, for ``dt`` seconds, the current of rotors turning at ``rotor_speed`` ((N, 4)
    rad/s) with ``thrust_coefficient`` (k_F, N/(rad/s)^2)."""
    w = rotor_speed
    thrust = np.einsum("ij,ij->i", w, w) * thrust_coefficient
    power_w = thrust**1.5 / math.sqrt(2.0 * AIR_DENSITY_KG_M3 * ROTOR_DISC_AREA_M2)
    states.battery_current_a[:] = AVIONICS_CURRENT_A + power_w / POWER_EFFICIENCY / (
        BATTERY_NOMINAL_V
    )
    states.battery_used_mah += states.battery_current_a * states.battery_drain * dt / 3.6


def remaining(states: VehicleStates) -> np.ndarray:
    """(N,) fraction 0..1 of the battery left."""
    cap = states.params["BATT_CAPACITY"]
    return np.clip(1.0 - states.battery_used_mah / cap, 0.0, 1.0)


def voltage(states: VehicleStates) -> np.ndarray:
    """(N,) V: open-circuit voltage from the charge left, minus the sag under load."""
    ocv = BATTERY_EMPTY_V + (BATTERY_FULL_V - BATTERY_EMPTY_V) * remaining(states)
    return ocv - BATTERY_RESISTANCE_OHM * states.battery_current_a


def below_arming(states: VehicleStates) -> np.ndarray:
    """(N,) bool: BATT_ARM_VOLT (V) is set (> 0) and the battery voltage is below it."""
    limit = states.params["BATT_ARM_VOLT"]
    return (limit > 0.0) & (voltage(states) < limit)


def charge_mah(states: VehicleStates, volts: np.ndarray | float) -> np.ndarray:
    """(N,) mAh: the charge whose loss lowers each vehicle's open-circuit voltage by
    ``volts`` (V) on the linear discharge curve."""
    return np.asarray(volts) / (BATTERY_FULL_V - BATTERY_EMPTY_V) * states.params["BATT_CAPACITY"]


def failsafe_check(states: VehicleStates, now: float) -> np.ndarray:
    """AP_BattMonitor_Backend::update_failsafes for every vehicle at ``now`` (s): each one's
    failsafe level now, FS_NONE for a disarmed one (whose voltage timers restart)."""
    p = states.params
    armed = states.armed
    v = voltage(states)
    left = p["BATT_CAPACITY"] - states.battery_used_mah
    timeout = p["BATT_LOW_TIMER"]
    level = np.zeros(states.n, dtype=np.int8)
    for threshold, since, mah, value in (
        ("BATT_LOW_VOLT", states.battery_low_since, "BATT_LOW_MAH", FS_LOW),
        ("BATT_CRT_VOLT", states.battery_crit_since, "BATT_CRT_MAH", FS_CRITICAL),
    ):
        below = armed & (p[threshold] > 0.0) & (v < p[threshold])
        since[below & np.isinf(since)] = now
        since[~below] = np.inf
        timed_out = below & (timeout > 0) & (now - since > timeout)
        short = armed & (p[mah] > 0.0) & (left < p[mah])
        level[timed_out | short] = value  # critical is written last: it wins
    return level
