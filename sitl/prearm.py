"""ArduCopter's pre-arm checks over every vehicle's :class:`~sitl.state.VehicleStates`.

The vehicle layer refuses an arm with their STATUSTEXTs; the telemetry reports them as
SYS_STATUS's MAV_SYS_STATUS_PREARM_CHECK health.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from sitl import battery
from sitl.modes import MODES

if TYPE_CHECKING:
    from sitl.state import VehicleStates

TEXT_GCS_FAILSAFE_ON = "Arm: GCS failsafe on"
"""AP_Arming_Copter::gcs_failsafe_check while failsafe_gcs is set."""
_NEEDS_GPS = [int(m) for m, s in MODES.items() if s.requires_gps]


def ok(states: VehicleStates) -> np.ndarray:
    """(N,) bool: ArduCopter's pre-arm checks pass (the SYS_STATUS PREARM_CHECK health).

    They are: a GPS fix if the current mode needs one, no GCS failsafe
    (AP_Arming_Copter::gcs_failsafe_check), the battery at or above
    BATT_ARM_VOLT when that is set, and no failing check of a ``refuse_arm`` fault
    (:mod:`sitl.faults`). An armed vehicle passes: ArduCopter stops running them once
    armed.
    """
    needs_gps = np.isin(states.mode, _NEEDS_GPS)
    gps = states.gps_ok() | ~needs_gps
    passing = gps & ~states.failsafe_gcs & ~battery.below_arming(states) & ~states.prearm_fault
    return states.armed | passing


def failures(states: VehicleStates, i: int) -> list[str]:
    """STATUSTEXTs of vehicle i's failing pre-arm checks that a forced arm skips, in
    ArduCopter's order; all of them, as run_pre_arm_checks reports every failure."""
    texts = []
    if states.failsafe_gcs[i]:
        texts.append(TEXT_GCS_FAILSAFE_ON)
    if battery.below_arming(states)[i]:
        texts.append(battery.TEXT_BATTERY_LOW)
    if states.prearm_fault[i]:
        texts.extend(states.prearm_texts[i])
    return texts
