"""The autopilot seam: every difference between autopilot families, one module each.

``family_of(heartbeat_autopilot)`` gives the vehicle's ``AutopilotFamily``: PX4 for
MAV_AUTOPILOT_PX4, ArduPilot for anything else that flies (ArduPilot's conventions are
MAVLink's common ones). To add a family, write a module with an ``AutopilotFamily``
subclass and add its instance to ``FAMILIES``.
"""

from __future__ import annotations

from .ardupilot import ARDUPILOT, ArduPilot, CopterMode
from .base import CUSTOM_MODE_FLAG, Autopilot, AutopilotFamily, ModeIntent, TakeoffError
from .px4 import PX4, Px4, Px4Mode

__all__ = [
    "ARDUPILOT",
    "CUSTOM_MODE_FLAG",
    "FAMILIES",
    "PX4",
    "ArduPilot",
    "Autopilot",
    "AutopilotFamily",
    "CopterMode",
    "FlightMode",
    "ModeIntent",
    "Px4",
    "Px4Mode",
    "TakeoffError",
    "family_of",
]

FlightMode = CopterMode | Px4Mode
"""A flight mode of any family."""

FAMILIES: dict[Autopilot, AutopilotFamily] = {Autopilot.PX4: PX4}
"""HEARTBEAT.autopilot -> its family, where it is not ArduPilot's."""


def family_of(autopilot: Autopilot | int) -> AutopilotFamily:
    """The family of a vehicle from its HEARTBEAT.autopilot."""
    return FAMILIES.get(Autopilot.from_heartbeat(int(autopilot)), ARDUPILOT)
