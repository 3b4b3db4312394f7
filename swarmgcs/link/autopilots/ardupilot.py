"""ArduPilot Copter: its flight modes and wire conventions.

The mode number is HEARTBEAT.custom_mode and MAV_CMD_DO_SET_MODE's param2. NAV_TAKEOFF's
param7 is metres above home. GUIDED follows SET_POSITION_TARGET_*; it stops a velocity
target after 3 s without a new one, so the ground station resends at least every second.
The GCS failsafe (FS_GCS_ENABLE) counts heartbeats from MAV_GCS_SYSID (SYSID_MYGCS before
ArduPilot 4.7) only.
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import Enum
from typing import ClassVar

from .base import CUSTOM_MODE_FLAG, Autopilot, AutopilotFamily, ModeIntent

__all__ = ["ARDUPILOT", "ArduPilot", "CopterMode"]


class CopterMode(Enum):
    """ArduPilot Copter flight modes; the value is HEARTBEAT.custom_mode."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27
    TURTLE = 28

    @property
    def custom_mode(self) -> int:
        return self.value

    @property
    def label(self) -> str:
        return self.name


_BY_NUMBER = {m.value: m for m in CopterMode}


class ArduPilot(AutopilotFamily):
    autopilot = Autopilot.ARDUPILOT
    modes = CopterMode
    intents: ClassVar[Mapping[ModeIntent, Enum]] = {
        ModeIntent.GUIDED: CopterMode.GUIDED,
        ModeIntent.LAND: CopterMode.LAND,
        ModeIntent.RTL: CopterMode.RTL,
        ModeIntent.LOITER: CopterMode.LOITER,
        ModeIntent.BRAKE: CopterMode.BRAKE,
    }
    setpoint_keepalive_s = 1.0
    gcs_sysid_params = ("MAV_GCS_SYSID", "SYSID_MYGCS")
    gcs_failsafe_actions: ClassVar[Mapping[str, Mapping[str, float]]] = {
        "land": {"FS_GCS_ENABLE": 5},
        "rtl": {"FS_GCS_ENABLE": 1},
    }
    """FS_GCS_ENABLE 5: land; 1: RTL (ArduCopter's GCS failsafe actions)."""

    def decode_mode(self, custom_mode: int) -> CopterMode | None:
        return _BY_NUMBER.get(custom_mode)

    def mode_command_params(self, mode: Enum) -> tuple[float, float, float]:
        return float(CUSTOM_MODE_FLAG), float(mode.value), 0.0


ARDUPILOT = ArduPilot()
