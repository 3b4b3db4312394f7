"""Flight modes by autopilot family, and the HEARTBEAT custom_mode encoding of each.

ArduPilot Copter puts its mode number in ``custom_mode``. PX4 packs a main mode and a
sub mode: ``custom_mode = main << 16 | sub << 24`` (px4_custom_mode.h). Both are set with
MAV_CMD_DO_SET_MODE and MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: ArduPilot takes the mode in
param2, PX4 takes main mode in param2 and sub mode in param3.

The runner speaks in intents (``ModeIntent``: GUIDED, LAND, RTL, ...) and ``resolve_mode``
picks each family's mode for it (GUIDED is OFFBOARD on PX4).
"""

from __future__ import annotations

from enum import Enum, IntEnum

from pymavlink.dialects.v20 import ardupilotmega as mav

__all__ = [
    "Autopilot",
    "CopterMode",
    "FlightMode",
    "ModeIntent",
    "Px4Mode",
    "decode_mode",
    "family_of",
    "mode_command_params",
    "resolve_mode",
]


class Autopilot(IntEnum):
    """HEARTBEAT.autopilot values the ground station tells apart (MAV_AUTOPILOT)."""

    GENERIC = mav.MAV_AUTOPILOT_GENERIC
    ARDUPILOT = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    INVALID = mav.MAV_AUTOPILOT_INVALID
    PX4 = mav.MAV_AUTOPILOT_PX4

    @classmethod
    def from_heartbeat(cls, value: int) -> Autopilot:
        try:
            return cls(value)
        except ValueError:
            return cls.GENERIC

    @property
    def label(self) -> str:
        return {Autopilot.ARDUPILOT: "ArduPilot", Autopilot.PX4: "PX4"}.get(self, self.name.title())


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


FlightMode = CopterMode | Px4Mode

_COPTER_BY_NUMBER = {m.value: m for m in CopterMode}
_PX4_BY_PAIR = {m.value: m for m in Px4Mode}


class ModeIntent(Enum):
    """What the runner wants, independent of the autopilot family."""

    GUIDED = "guided"
    """Follow the ground station's setpoints (Copter GUIDED, PX4 OFFBOARD)."""
    LAND = "land"
    RTL = "rtl"
    LOITER = "loiter"
    BRAKE = "brake"
    """Stop now and hold (Copter BRAKE; PX4 has none, AUTO.LOITER holds)."""


_INTENTS: dict[Autopilot, dict[ModeIntent, FlightMode]] = {
    Autopilot.ARDUPILOT: {
        ModeIntent.GUIDED: CopterMode.GUIDED,
        ModeIntent.LAND: CopterMode.LAND,
        ModeIntent.RTL: CopterMode.RTL,
        ModeIntent.LOITER: CopterMode.LOITER,
        ModeIntent.BRAKE: CopterMode.BRAKE,
    },
    Autopilot.PX4: {
        ModeIntent.GUIDED: Px4Mode.OFFBOARD,
        ModeIntent.LAND: Px4Mode.AUTO_LAND,
        ModeIntent.RTL: Px4Mode.AUTO_RTL,
        ModeIntent.LOITER: Px4Mode.AUTO_LOITER,
        ModeIntent.BRAKE: Px4Mode.AUTO_LOITER,
    },
}


def family_of(autopilot: Autopilot | int) -> Autopilot:
    """The mode family of an autopilot: PX4, or ArduPilot for anything else that flies."""
    ap = Autopilot.from_heartbeat(int(autopilot))
    return Autopilot.PX4 if ap is Autopilot.PX4 else Autopilot.ARDUPILOT


def decode_mode(
    autopilot: Autopilot | int, custom_mode: int, base_mode: int = 0
) -> FlightMode | None:
    """HEARTBEAT custom_mode -> the family's mode, or None when it is not custom or unknown."""
    if base_mode and not base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return None
    if family_of(autopilot) is Autopilot.PX4:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        mode = _PX4_BY_PAIR.get((main, sub))
        if mode is None and main != 4:  # non-AUTO modes carry no sub mode
            mode = _PX4_BY_PAIR.get((main, 0))
        return mode
    return _COPTER_BY_NUMBER.get(custom_mode)


def resolve_mode(autopilot: Autopilot | int, mode: FlightMode | ModeIntent | str) -> FlightMode:
    """Turn an intent, a mode name (``"GUIDED"``, ``"AUTO.LAND"``) or a mode into the
    mode of this autopilot's family. Raises ValueError when the family has no such mode."""
    family = family_of(autopilot)
    if isinstance(mode, ModeIntent):
        return _INTENTS[family][mode]
    if isinstance(mode, CopterMode | Px4Mode):
        if (family is Autopilot.PX4) != isinstance(mode, Px4Mode):
            raise ValueError(f"{mode} is not a mode of {family.label}")
        return mode
    name = str(mode).strip().upper().replace(".", "_").replace("-", "_")
    table: type[CopterMode] | type[Px4Mode] = Px4Mode if family is Autopilot.PX4 else CopterMode
    if name in table.__members__:
        return table[name]
    try:
        return _INTENTS[family][ModeIntent(name.lower())]
    except ValueError:
        raise ValueError(f"{family.label} has no flight mode {mode!r}") from None


def mode_command_params(mode: FlightMode) -> tuple[float, float, float]:
    """Params 1-3 of MAV_CMD_DO_SET_MODE for this mode."""
    flag = float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if isinstance(mode, Px4Mode):
        return flag, float(mode.main_mode), float(mode.sub_mode)
    return flag, float(mode.value), 0.0
