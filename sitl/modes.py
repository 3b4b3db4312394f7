"""Flight modes as ArduPilot Copter numbers them, and a table of what each one runs.

No magic integers elsewhere: the vehicle layer asks :data:`MODES` whether a mode
may be armed in, needs a GPS fix, takes a user take-off or accepts guided
targets, and which :class:`Behaviour` it runs every tick. The semantics follow
ArduCopter's ``mode.h`` (``allows_arming``, ``requires_GPS``, ``has_user_takeoff``,
``in_guided_mode``); the differences are listed in the SITL notes.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Mode(enum.IntEnum):
    """ArduPilot Copter ``custom_mode`` numbers (HEARTBEAT.custom_mode)."""

    STABILIZE = 0
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    BRAKE = 17


class Behaviour(enum.Enum):
    """What a mode makes an airborne vehicle do, tick by tick."""

    NO_PILOT = "no pilot: throttle never arrives, so it sinks at LAND_SPEED holding no position"
    GUIDED = "fly the last guided target (position, velocity or both)"
    HOLD = "brake to a stop, then hold that position"
    RETURN = "climb to RTL_ALT, fly home, loiter RTL_LOITER_TIME, land"
    LAND = "descend (LAND_SPEED_HIGH then LAND_SPEED) holding x/y, disarm on touchdown"


@dataclass(frozen=True)
class ModeSpec:
    """One row of the mode table."""

    name: str
    """As ArduPilot spells it in STATUSTEXT and GCS menus."""
    behaviour: Behaviour
    requires_gps: bool
    """Refused (when armed) and not armable without a 3D GPS fix."""
    allows_arming: bool
    """MAV_CMD_COMPONENT_ARM_DISARM may arm in this mode."""
    user_takeoff: bool
    """MAV_CMD_NAV_TAKEOFF is accepted in this mode."""
    guided: bool
    """SET_POSITION_TARGET_* and DO_REPOSITION targets are accepted in this mode."""
    landing: bool
    """The mode is a landing (EXTENDED_SYS_STATE reports LANDING; touchdown disarms)."""


MODES: dict[Mode, ModeSpec] = {
    Mode.STABILIZE: ModeSpec("STABILIZE", Behaviour.NO_PILOT, False, True, False, False, False),
    Mode.GUIDED: ModeSpec("GUIDED", Behaviour.GUIDED, True, True, True, True, False),
    Mode.LOITER: ModeSpec("LOITER", Behaviour.HOLD, True, True, True, False, False),
    Mode.RTL: ModeSpec("RTL", Behaviour.RETURN, True, False, False, False, False),
    Mode.LAND: ModeSpec("LAND", Behaviour.LAND, False, False, False, False, True),
    Mode.BRAKE: ModeSpec("BRAKE", Behaviour.HOLD, True, False, False, False, False),
}

BOOT_MODE = Mode.STABILIZE
"""ArduPilot's INITIAL_MODE default."""


def mode_from_number(number: int) -> Mode | None:
    """A ``custom_mode`` number -> the :class:`Mode`, or None if this SITL has no such mode."""
    try:
        return Mode(int(number))
    except (ValueError, OverflowError):
        return None


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE, as EXTENDED_SYS_STATE reports it."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class RtlPhase(enum.IntEnum):
    """The stages of RTL (ArduCopter ModeRTL::SubMode, without the cone and final altitude)."""

    CLIMB = 0
    RETURN = 1
    LOITER = 2
    DESCEND = 3


class Target(enum.IntEnum):
    """What the last guided target asked for (the 3 s timeout applies to the moving ones)."""

    HOLD = 0
    """A fixed position (take-off, DO_REPOSITION, a position-only target, or a stop)."""
    VELOCITY = 1
    """Velocity only: the vehicle stops if it is not renewed within the timeout."""
    POSVEL = 2
    """Position with velocity feed-forward: the position target moves with the velocity."""
