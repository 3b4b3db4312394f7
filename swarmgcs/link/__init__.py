"""The ground station's MAVLink link layer: many vehicles in one asyncio loop.

Modules, one responsibility each:

- ``urls``        connection strings (mavutil spelling, port ranges) -> ConnectionURL
- ``codec``       sans-I/O MAVLink 2 codec (ardupilotmega dialect), sequence-gap tracking
- ``transports``  asyncio UDP (udpin/udpout), TCP, serial transports; peers own seq numbers
- ``modes``       flight modes per autopilot family (ArduPilot Copter, PX4) and intents
- ``state``       the array-backed vehicle state table
- ``commands``    COMMAND_ACK machinery, typed errors, parameter value encoding
- ``gcs``         GroundStation: dispatch, heartbeat, lost detection, streams, fleet, setpoints
- ``forward``     Forwarder: the vehicles' MAVLink to and from other ground stations (--out)
- ``status``      the ``swarmgcs status`` command
"""

from __future__ import annotations

from .codec import Codec, SourceStats, StreamParser
from .commands import (
    CommandError,
    CommandTimeout,
    LinkError,
    MavResult,
    ParamError,
    UnknownVehicleError,
)
from .config import LinkConfig
from .fleet import FleetError, FleetOperations, FleetResult
from .forward import Forwarder, add_out_argument, parse_outs, start_forwarding
from .gcs import EventKind, GroundStation, LinkEvent
from .modes import Autopilot, CopterMode, FlightMode, ModeIntent, Px4Mode, decode_mode, resolve_mode
from .state import TRACKED_MESSAGES, VehicleState, VehicleTable
from .urls import ConnectionURL, Scheme, URLError, parse_url, parse_urls

__all__ = [
    "TRACKED_MESSAGES",
    "Autopilot",
    "Codec",
    "CommandError",
    "CommandTimeout",
    "ConnectionURL",
    "CopterMode",
    "EventKind",
    "FleetError",
    "FleetOperations",
    "FleetResult",
    "FlightMode",
    "Forwarder",
    "GroundStation",
    "LinkConfig",
    "LinkError",
    "LinkEvent",
    "MavResult",
    "ModeIntent",
    "ParamError",
    "Px4Mode",
    "Scheme",
    "SourceStats",
    "StreamParser",
    "URLError",
    "UnknownVehicleError",
    "VehicleState",
    "VehicleTable",
    "add_out_argument",
    "decode_mode",
    "parse_outs",
    "parse_url",
    "parse_urls",
    "resolve_mode",
    "start_forwarding",
]
