"""PX4: its flight modes and wire conventions.

HEARTBEAT.custom_mode packs a main mode and a sub mode, ``main << 16 | sub << 24``
(px4_custom_mode.h); MAV_CMD_DO_SET_MODE takes the main mode in param2 and the sub mode in
param3. NAV_TAKEOFF's param7 is the altitude above mean sea level. OFFBOARD is accepted only
while setpoints stream faster than 2 Hz (so a hold is streamed first) and is left when they
stop (COM_OF_LOSS_T). Parameters travel bytewise: an integer's bytes sit in PARAM_VALUE's
float. The data-link-loss failsafe is NAV_DLL_ACT (after COM_DL_LOSS_T), from any ground
station's heartbeat.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from enum import Enum
from typing import ClassVar

from .base import CUSTOM_MODE_FLAG, Autopilot, AutopilotFamily, ModeIntent, TakeoffError

__all__ = ["DATALINK_LOSS_S", "PX4", "Px4", "Px4Mode"]

DATALINK_LOSS_S = 5
"""s without a GCS heartbeat before a PX4 vehicle's data link is lost (COM_DL_LOSS_T, INT32;
PX4's minimum and ArduPilot's FS_GCS_TIMEOUT default; the ground station's lost_timeout)."""


class Px4Mode(Enum):
    """PX4 flight modes; the value is (main mode, sub mode)."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_READY = (4, 1)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    AUTO_RTGS = (4, 7)
    AUTO_FOLLOW_TARGET = (4, 8)
    AUTO_PRECLAND = (4, 9)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)
    RATTITUDE = (8, 0)

    @property
    def main_mode(self) -> int:
        return self.value[0]

    @property
    def sub_mode(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        return (self.main_mode << 16) | (self.sub_mode << 24)

    @property
    def label(self) -> str:
        return self.name.replace("_", ".", 1) if self.name.startswith("AUTO_") else self.name


_BY_PAIR = {m.value: m for m in Px4Mode}
_AUTO = 4


class Px4(AutopilotFamily):
    autopilot = Autopilot.PX4
    modes = Px4Mode
    intents: ClassVar[Mapping[ModeIntent, Enum]] = {
        ModeIntent.GUIDED: Px4Mode.OFFBOARD,
        ModeIntent.LAND: Px4Mode.AUTO_LAND,
        ModeIntent.RTL: Px4Mode.AUTO_RTL,
        ModeIntent.LOITER: Px4Mode.AUTO_LOITER,
        ModeIntent.BRAKE: Px4Mode.AUTO_LOITER,
    }
    setpoint_keepalive_s = 0.2
    guided_preroll_s = 1.0
    bytewise_params = True
    gcs_failsafe_actions: ClassVar[Mapping[str, Mapping[str, float]]] = {
        "land": {"COM_DL_LOSS_T": DATALINK_LOSS_S, "COM_FAIL_ACT_T": 0.0, "NAV_DLL_ACT": 3},
        "rtl": {"COM_DL_LOSS_T": DATALINK_LOSS_S, "COM_FAIL_ACT_T": 0.0, "NAV_DLL_ACT": 2},
    }
    """NAV_DLL_ACT 3: Land mode; 2: Return mode (PX4's data-link-loss actions), after
    COM_DL_LOSS_T (INT32 s, default 10) without a GCS heartbeat, and COM_FAIL_ACT_T (float
    s, default 5) of Hold first: 0, so a PX4 vehicle acts when an ArduPilot one does
    (FS_GCS_TIMEOUT 5 s) and the ground station has just marked it lost."""
    setpoint_loss_params: ClassVar[Mapping[str, float]] = {"COM_OBL_RC_ACT": 5}
    """COM_OBL_RC_ACT 5: Hold when the offboard setpoints stop for COM_OF_LOSS_T (default
    0, Position, which without RC falls back to Return: a climb to RTL_RETURN_ALT and a
    flight home across the swarm)."""
    takeoff_intent = ModeIntent.LOITER
    """Armed in Hold: NAV_TAKEOFF takes a vehicle out of OFFBOARD into AUTO.TAKEOFF and the
    climb ends in AUTO.LOITER, so OFFBOARD (its pre-roll first) comes after the climb."""
    takeoff_accepted_disarmed = True

    def decode_mode(self, custom_mode: int) -> Px4Mode | None:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        mode = _BY_PAIR.get((main, sub))
        if mode is None and main != _AUTO:  # non-AUTO modes carry no sub mode
            mode = _BY_PAIR.get((main, 0))
        return mode

    def mode_command_params(self, mode: Enum) -> tuple[float, float, float]:
        main, sub = mode.value
        return float(CUSTOM_MODE_FLAG), float(main), float(sub)

    def takeoff_params(self, altitude: float, home_msl: float) -> tuple[float, ...]:
        if math.isnan(home_msl):
            raise TakeoffError("no position yet, PX4 takeoff needs home")
        nan = math.nan
        return (-1.0, 0.0, 0.0, nan, nan, nan, home_msl + float(altitude))


PX4 = Px4()
