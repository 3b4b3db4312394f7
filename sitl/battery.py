"""The battery model: the current the rotors draw, the charge used, voltage and charge left.

Ideal momentum theory for the rotors (T^1.5 / sqrt(2 rho A)) over an efficiency, plus
the avionics; a 3S LiPo with a linear discharge curve and an internal resistance. The
state is two rows of :class:`~sitl.state.VehicleStates` (``battery_used_mah``,
``battery_current_a``); the capacity and the arming voltage are the parameters
BATT_CAPACITY (mAh) and BATT_ARM_VOLT (V).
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
    states.battery_used_mah += states.battery_current_a * dt / 3.6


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
