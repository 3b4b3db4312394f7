"""Flight modes: the runner's intents and each autopilot family's modes.

The runner speaks in intents (``ModeIntent``: GUIDED, LAND, RTL, ...) and ``resolve_mode``
picks the vehicle's family's mode for it (GUIDED is OFFBOARD on PX4). The modes and their
encodings live with their families in ``swarmgcs.link.autopilots``; these functions look
the family up from HEARTBEAT.autopilot.
"""

from __future__ import annotations

from .autopilots import (
    ARDUPILOT,
    CUSTOM_MODE_FLAG,
    FAMILIES,
    Autopilot,
    CopterMode,
    FlightMode,
    ModeIntent,
    Px4Mode,
    family_of,
)

__all__ = [
    "Autopilot",
    "CopterMode",
    "FlightMode",
    "ModeIntent",
    "Px4Mode",
    "decode_mode",
    "mode_command_params",
    "resolve_mode",
]


def decode_mode(
    autopilot: Autopilot | int, custom_mode: int, base_mode: int = 0
) -> FlightMode | None:
    """HEARTBEAT custom_mode -> the family's mode, or None when it is not custom or unknown."""
    if base_mode and not base_mode & CUSTOM_MODE_FLAG:
        return None
    return family_of(autopilot).decode_mode(custom_mode)  # type: ignore[return-value]


def resolve_mode(autopilot: Autopilot | int, mode: FlightMode | ModeIntent | str) -> FlightMode:
    """Turn an intent, a mode name (``"GUIDED"``, ``"AUTO.LAND"``) or a mode into the
    mode of this autopilot's family. Raises ValueError when the family has no such mode."""
    return family_of(autopilot).resolve(mode)  # type: ignore[return-value]


def mode_command_params(mode: FlightMode) -> tuple[float, float, float]:
    """Params 1-3 of MAV_CMD_DO_SET_MODE for this mode (of whichever family owns it)."""
    for family in (ARDUPILOT, *FAMILIES.values()):
        if family.owns(mode):
            return family.mode_command_params(mode)
    raise ValueError(f"{mode!r} is no autopilot family's flight mode")
