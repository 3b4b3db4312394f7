"""What every autopilot family answers: the interface of the autopilot seam.

The ground station speaks in intents (``ModeIntent``) and asks the vehicle's family how to
say them on the wire: which flight mode follows setpoints, how a mode is encoded in
HEARTBEAT and in MAV_CMD_DO_SET_MODE, what NAV_TAKEOFF's altitude is relative to, how
parameters travel, how often setpoints must come, and which parameters make the vehicle
land or return when the ground station falls silent. One module per family
(``ardupilot.py``, ``px4.py``) implements it; adding a family is one new module registered
in ``swarmgcs.link.autopilots``.
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import Enum, IntEnum
from typing import ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mav

__all__ = ["CUSTOM_MODE_FLAG", "Autopilot", "AutopilotFamily", "ModeIntent", "TakeoffError"]

CUSTOM_MODE_FLAG = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
"""HEARTBEAT.base_mode / DO_SET_MODE param1 flag: custom_mode holds the family's mode."""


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


class ModeIntent(Enum):
    """What the runner wants, independent of the autopilot family."""

    GUIDED = "guided"
    """Follow the ground station's setpoints (Copter GUIDED, PX4 OFFBOARD)."""
    LAND = "land"
    RTL = "rtl"
    LOITER = "loiter"
    BRAKE = "brake"
    """Stop now and hold (Copter BRAKE; PX4 has none, AUTO.LOITER holds)."""


class TakeoffError(ValueError):
    """The family cannot encode this take-off yet (PX4 needs the home altitude)."""


class AutopilotFamily:
    """One autopilot family's wire conventions. Subclasses set the class attributes and
    implement ``decode_mode`` and ``mode_command_params``."""

    autopilot: ClassVar[Autopilot]
    """The HEARTBEAT.autopilot value of this family."""
    modes: ClassVar[type[Enum]]
    """The family's flight modes; each has ``custom_mode`` and ``label``."""
    intents: ClassVar[Mapping[ModeIntent, Enum]]
    """The family's mode for each intent."""
    setpoint_keepalive_s: ClassVar[float]
    """Longest gap between setpoints the guided mode tolerates before it stops following:
    the ground station resends the last setpoint as a hold when the caller is silent."""
    guided_preroll_s: ClassVar[float] = 0.0
    """Stream a hold setpoint this long before asking for the guided mode (PX4 OFFBOARD)."""
    bytewise_params: ClassVar[bool] = False
    """PARAM_VALUE carries integers bytewise in the float (PX4) rather than cast (ArduPilot)."""
    gcs_sysid_params: ClassVar[tuple[str, ...]] = ()
    """Parameter names (newest first) holding the system id whose heartbeats the vehicle's
    GCS failsafe listens to; empty when the family listens to any ground station."""
    gcs_failsafe_actions: ClassVar[Mapping[str, Mapping[str, float]]] = {}
    """Mission policy ("land", "rtl") -> the parameters that make the vehicle do it when
    the ground station falls silent (set in this order)."""
    setpoint_loss_params: ClassVar[Mapping[str, float]] = {}
    """Parameters that make the vehicle hold where it is when the setpoint stream stops
    in the guided mode (the runner treats a vehicle whose setpoints stall as holding and
    keeps the others clear of it); empty when it holds by itself (ArduPilot GUIDED)."""
    takeoff_intent: ClassVar[ModeIntent] = ModeIntent.GUIDED
    """The mode a vehicle is armed in and sent NAV_TAKEOFF from. When it is not the guided
    mode (PX4: NAV_TAKEOFF switches to AUTO.TAKEOFF and the climb ends in Hold), the
    vehicle is put in the guided mode after the climb (``guided_after_takeoff``)."""
    takeoff_accepted_disarmed: ClassVar[bool] = False
    """NAV_TAKEOFF is accepted while disarmed and the vehicle then waits for the arm (PX4),
    rather than refused (ArduPilot: FAILED). A vehicle that disarmed itself on the ground
    before the command came is armed again after it."""

    @property
    def label(self) -> str:
        return self.autopilot.label

    @property
    def guided_after_takeoff(self) -> bool:
        """The vehicle leaves (or is never in) the guided mode for its take-off and must be
        put in it once it has climbed."""
        return self.takeoff_intent is not ModeIntent.GUIDED

    def decode_mode(self, custom_mode: int) -> Enum | None:
        """HEARTBEAT custom_mode -> the family's mode (None when unknown)."""
        raise NotImplementedError

    def mode_command_params(self, mode: Enum) -> tuple[float, float, float]:
        """Params 1-3 of MAV_CMD_DO_SET_MODE for this mode."""
        raise NotImplementedError

    def owns(self, mode: object) -> bool:
        return isinstance(mode, self.modes)

    def resolve(self, mode: object) -> Enum:
        """An intent, a mode name (``"GUIDED"``, ``"AUTO.LAND"``) or one of the family's
        modes -> the family's mode. Raises ValueError when the family has no such mode."""
        if isinstance(mode, ModeIntent):
            return self.intents[mode]
        if isinstance(mode, Enum) and not isinstance(mode, str):
            if not self.owns(mode):
                raise ValueError(f"{mode} is not a mode of {self.label}")
            return mode
        name = str(mode).strip().upper().replace(".", "_").replace("-", "_")
        if name in self.modes.__members__:
            return self.modes[name]
        try:
            return self.intents[ModeIntent(name.lower())]
        except ValueError:
            raise ValueError(f"{self.label} has no flight mode {mode!r}") from None

    def is_guided(self, mode: Enum) -> bool:
        """The mode follows the ground station's setpoints."""
        return mode is self.intents[ModeIntent.GUIDED]

    def takeoff_params(self, altitude: float, home_msl: float) -> tuple[float, ...]:
        """The seven params of MAV_CMD_NAV_TAKEOFF to climb ``altitude`` m above home
        (``home_msl``: the home altitude above mean sea level, NaN when not known)."""
        return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(altitude))

    def gcs_failsafe_params(self, policy: str) -> Mapping[str, float]:
        """The parameters that make a vehicle of this family follow ``policy`` ("land",
        "rtl") when it stops hearing the ground station; empty when there are none."""
        return self.gcs_failsafe_actions.get(policy, {})

    def failsafe_params(self, policy: str) -> Mapping[str, float]:
        """Every parameter the ground station sets before arming, in order: the setpoint-loss
        hold, then the GCS failsafe for ``policy`` (none of it for "keep" but the hold)."""
        return {**self.setpoint_loss_params, **self.gcs_failsafe_params(policy)}
