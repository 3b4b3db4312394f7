"""The link layer's settings (``LinkConfig``), in seconds of mission time."""

from __future__ import annotations

from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mav

__all__ = ["LinkConfig"]


def _default_streams() -> dict[str, float]:
    return {
        "GLOBAL_POSITION_INT": 10.0,
        "SYS_STATUS": 1.0,
        "GPS_RAW_INT": 1.0,
        "EXTENDED_SYS_STATE": 1.0,
    }


@dataclass
class LinkConfig:
    """Settings of the link layer (times in seconds of mission time: the same at any
    speed-up, which belongs to the ground station's clock)."""

    system_id: int = 255
    """Our MAVLink system id; ArduPilot's GCS failsafe listens to MAV_GCS_SYSID (SYSID_MYGCS
    before 4.7), 255 by default."""
    component_id: int = mav.MAV_COMP_ID_MISSIONPLANNER
    """Our component id (190)."""
    heartbeat_period: float = 1.0
    """GCS HEARTBEAT period."""
    lost_timeout: float = 5.0
    """A vehicle silent this long is marked lost; its next message takes it back."""
    housekeeping_period: float = 0.1
    """How often lost detection runs."""
    rate_period: float = 1.0
    """How often per-message rates and packet loss are refreshed."""
    command_timeout: float = 1.0
    """Wait for the first attempt's COMMAND_ACK (or PARAM_VALUE) until a round trip has
    been measured on the vehicle's link; then srtt + 4 rttvar (RFC 6298), at least 0.2 s."""
    command_retries: int = 10
    """Resends after the first attempt before CommandTimeout (COMMAND_LONG.confirmation
    counts them). With ``command_budget`` this survives 30 % loss each way."""
    command_backoff: float = 1.5
    """Each resend waits this many times longer than the one before..."""
    command_max_timeout: float = 3.0
    """...up to this long."""
    command_budget: float = 20.0
    """The most time one command (or parameter exchange) may take in all."""
    request_streams: bool = True
    """Ask each new (or regained) vehicle for ``stream_rates``."""
    stream_rates: dict[str, float] = field(default_factory=_default_streams)
    """Message name -> rate (Hz) to ask for; GLOBAL_POSITION_INT at 1/T or faster."""
    heard_us: float = 1.0
    """Before arming, a vehicle must have been sent our heartbeats this long after we first
    heard it: ArduPilot refuses to arm in its GCS failsafe until it hears its ground station."""
    arm_timeout: float = 20.0
    """How long arming waits for the pre-arm checks and retries a refusal that may clear."""
    arm_retry_period: float = 1.0
    """Pause between arming attempts after a refusal."""
    reason_grace: float = 0.3
    """After a refusal, wait this long for the vehicle's STATUSTEXT when none came before."""
    signing_key: bytes | None = None
    """MAVLink 2 signing key (32 bytes); None sends unsigned and checks nothing."""
    require_signed: bool = True
    """With a key: every vehicle is expected to sign, so unsigned, wrongly signed and
    replayed frames are dropped (counted per vehicle). False only to set keys up."""
    auto_origin: bool = True
    """Without a mission origin, take the first vehicle's home as the origin."""
