"""The ground station: many MAVLink vehicles in one asyncio loop.

``GroundStation`` owns the connections, the shared codec, the vehicle table, the routes
(system id -> the peer it was heard from), the table of inbound message handlers, and the
background tasks (1 Hz GCS heartbeat, lost detection and rates, setpoint keep-alive, stream
requests for each new vehicle) in one TaskGroup. It is an async context manager:

    async with GroundStation("udpout:127.0.0.1:14541-14560", origin=frame) as gcs:
        ids = await gcs.wait_ready(count=20)
        await gcs.fleet.set_mode(ModeIntent.GUIDED)
        await gcs.fleet.arm()
        await gcs.fleet.takeoff(10.0)
        xyz = gcs.table.positions_enu()          # (n, 3), row order = gcs.table.rows
        gcs.send_setpoints_enu(ids, goals, vel)  # one SET_POSITION_TARGET_GLOBAL_INT each

Vehicle ids. A MAVLink system id has 8 bits, so one network (one system id space, as
MAVLink routes) holds at most 254 vehicles. Every ``sysid`` argument and table id here is
a vehicle id: the system id itself for network 0 (all connections given as ``urls``), and
``network * 256 + system id`` for the k-th entry of ``networks=[...]``, which is how a
ground station holds thousands of vehicles (e.g. 250 per SITL process or per radio).

Data flows one way: bytes -> codec -> handler -> table; setpoints -> codec -> bytes.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
from collections import deque
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.clock import MissionClock, every
from swarmgcs.geo import MissionFrame
from swarmgcs.ids import grouped_lines

from .autopilots import AutopilotFamily, TakeoffError, family_of
from .codec import Codec, MAVLinkMessage
from .commands import (
    CommandError,
    CommandTimeout,
    Expectations,
    LinkError,
    MavResult,
    ParamError,
    UnknownVehicleError,
    decode_param_value,
    encode_param_value,
    run_command,
)
from .modes import Autopilot, FlightMode, ModeIntent, decode_mode
from .setpoints import SetpointStreamer
from .state import VehicleState, VehicleTable
from .transports import Connection, Peer, open_connection
from .urls import ConnectionURL, Scheme, parse_urls

__all__ = [
    "EventKind",
    "FleetError",
    "FleetOperations",
    "FleetResult",
    "GroundStation",
    "LinkConfig",
    "LinkEvent",
]

T = TypeVar("T")

MAX_NETWORKS = 1 << 15
"""Networks (system id spaces) a ground station can hold; vehicle id = network * 256 + sysid."""
FORCE_DISARM_MAGIC = 21196.0
_UINT16_MAX = 0xFFFF
_ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED
_PREARM = mav.MAV_SYS_STATUS_PREARM_CHECK
REASON_SEVERITY = mav.MAV_SEVERITY_WARNING
"""STATUSTEXT at this severity or worse (lower) explains a refusal ("Arm: GCS failsafe on")."""
_RETRYABLE = frozenset({MavResult.FAILED, MavResult.DENIED, MavResult.TEMPORARILY_REJECTED})
"""Arming refusals that may clear by themselves (GCS failsafe, EKF settling, pre-arm)."""
_NAN = math.nan

_DATA_STREAM_OF = {
    "GLOBAL_POSITION_INT": mav.MAV_DATA_STREAM_POSITION,
    "LOCAL_POSITION_NED": mav.MAV_DATA_STREAM_POSITION,
    "SYS_STATUS": mav.MAV_DATA_STREAM_EXTENDED_STATUS,
    "GPS_RAW_INT": mav.MAV_DATA_STREAM_EXTENDED_STATUS,
    "EXTENDED_SYS_STATE": mav.MAV_DATA_STREAM_EXTENDED_STATUS,
    "ATTITUDE": mav.MAV_DATA_STREAM_EXTRA1,
}
"""The REQUEST_DATA_STREAM group that carries each message (ArduPilot's grouping)."""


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
    """Wait for each attempt's COMMAND_ACK (or PARAM_VALUE)."""
    command_retries: int = 3
    """Resends after the first attempt before CommandTimeout."""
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
    """MAVLink 2 signing key (32 bytes); None sends unsigned."""
    auto_origin: bool = True
    """Without a mission origin, take the first vehicle's home as the origin."""


class EventKind(Enum):
    FOUND = "found"
    LOST = "lost"
    REGAINED = "regained"
    STREAMS = "streams"
    STREAMS_FAILED = "streams_failed"
    ORIGIN = "origin"
    REROUTED = "rerouted"
    DUPLICATE_ID = "duplicate_id"
    """One system id heard on several connections: different vehicles sharing an id."""


@dataclass(frozen=True, slots=True)
class LinkEvent:
    kind: EventKind
    sysid: int
    time: float
    detail: str = ""


class FleetError(LinkError):
    """Some vehicles of a fleet operation failed; ``result`` has every vehicle's outcome."""

    def __init__(self, result: FleetResult) -> None:
        self.result = result
        super().__init__(
            f"{result.operation}: {len(result.errors)} of {len(result)} vehicles failed: "
            + grouped_lines(result.reasons())
        )


@dataclass
class FleetResult(Mapping[int, Any]):
    """Each vehicle's outcome of a fleet operation: its return value or its exception."""

    operation: str
    returned: dict[int, Any]
    """System id -> the value its operation returned."""
    errors: dict[int, BaseException]
    """System id -> the exception its operation raised."""

    def __getitem__(self, sysid: int) -> Any:
        if sysid in self.errors:
            return self.errors[sysid]
        return self.returned[sysid]

    def __iter__(self):
        return iter(sorted({*self.returned, *self.errors}))

    def __len__(self) -> int:
        return len(self.returned) + len(self.errors)

    @property
    def ok(self) -> bool:
        return not self.errors

    @property
    def succeeded(self) -> list[int]:
        return sorted(self.returned)

    @property
    def failed(self) -> list[int]:
        return sorted(self.errors)

    def reasons(self) -> dict[int, str]:
        """System id -> why it failed, without the "vehicle N:" prefix (for grouping)."""
        return {s: error_reason(e) for s, e in self.errors.items()}

    def raise_on_failure(self) -> FleetResult:
        if self.errors:
            raise FleetError(self)
        return self


class FleetOperations:
    """Run one command on all (or selected) vehicles concurrently.

    Each method returns a FleetResult; with ``check=True`` (the default) it raises
    FleetError after every vehicle has finished if any failed, so a partial failure is
    never silent. ``sysids=None`` means every vehicle in the table.
    """

    def __init__(self, gcs: GroundStation) -> None:
        self._gcs = gcs

    async def run(
        self,
        operation: str,
        op: Callable[[int], Awaitable[T]],
        sysids: Iterable[int] | None = None,
        *,
        check: bool = True,
        limit: int | None = None,
    ) -> FleetResult:
        ids = self._gcs.sysids() if sysids is None else [int(s) for s in sysids]
        values: dict[int, Any] = {}
        errors: dict[int, BaseException] = {}
        sem = asyncio.Semaphore(limit) if limit else None

        async def one(sysid: int) -> None:
            try:
                if sem is None:
                    values[sysid] = await op(sysid)
                else:
                    async with sem:
                        values[sysid] = await op(sysid)
            except Exception as exc:  # collected, reported below: never lost
                errors[sysid] = exc

        async with asyncio.TaskGroup() as tg:
            for s in ids:
                tg.create_task(one(s))
        result = FleetResult(operation, values, errors)
        return result.raise_on_failure() if check else result

    async def set_mode(self, mode: FlightMode | ModeIntent | str, sysids=None, **kw) -> FleetResult:
        return await self.run(
            f"set mode {mode}", lambda s: self._gcs.set_mode(s, mode), sysids, **kw
        )

    async def arm(self, sysids=None, **kw) -> FleetResult:
        return await self.run("arm", self._gcs.arm, sysids, **kw)

    async def arm_when_ready(self, sysids=None, *, on_refused=None, **kw) -> FleetResult:
        return await self.run(
            "arm", lambda s: self._gcs.arm_when_ready(s, on_refused=on_refused), sysids, **kw
        )

    async def disarm(self, sysids=None, *, force: bool = False, **kw) -> FleetResult:
        return await self.run("disarm", lambda s: self._gcs.disarm(s, force=force), sysids, **kw)

    async def takeoff(self, altitude: float, sysids=None, **kw) -> FleetResult:
        return await self.run(
            f"take off to {altitude:g} m", lambda s: self._gcs.takeoff(s, altitude), sysids, **kw
        )

    async def land(self, sysids=None, **kw) -> FleetResult:
        return await self.run("land", self._gcs.land, sysids, **kw)

    async def rtl(self, sysids=None, **kw) -> FleetResult:
        return await self.run("return to launch", self._gcs.rtl, sysids, **kw)

    async def set_param(self, name: str, value: float, sysids=None, **kw) -> FleetResult:
        return await self.run(
            f"set {name}", lambda s: self._gcs.set_param(s, name, value), sysids, **kw
        )

    async def get_param(self, name: str, sysids=None, **kw) -> FleetResult:
        return await self.run(f"get {name}", lambda s: self._gcs.get_param(s, name), sysids, **kw)

    async def set_message_interval(
        self, message: str | int, rate_hz: float | None, sysids=None, **kw
    ) -> FleetResult:
        return await self.run(
            f"set {message} interval",
            lambda s: self._gcs.set_message_interval(s, message, rate_hz),
            sysids,
            **kw,
        )


Handler = Callable[[MAVLinkMessage, int, float], None]


class GroundStation:
    """Connections, vehicle table, commands, fleet operations and setpoint streaming."""

    def __init__(
        self,
        urls: str | Sequence[str] | Sequence[ConnectionURL] = (),
        *,
        networks: Sequence[str | Sequence[str]] | None = None,
        origin: MissionFrame | tuple[float, float, float] | None = None,
        config: LinkConfig | None = None,
        clock: MissionClock | Callable[[], float] | None = None,
        **overrides: Any,
    ) -> None:
        cfg = config or LinkConfig()
        if overrides:
            cfg = dataclasses.replace(cfg, **overrides)
        self.config = cfg
        self.urls: list[tuple[int, ConnectionURL]] = []
        """(network, connection) for each connection to open."""
        if networks is not None and urls:
            raise ValueError("give either urls (one network) or networks, not both")
        for net, spec in enumerate([urls] if networks is None else networks):
            if isinstance(spec, str) or (spec and isinstance(next(iter(spec)), str)):
                parsed = parse_urls(spec)  # type: ignore[arg-type]
            else:
                parsed = list(spec)  # type: ignore[arg-type]
            self.urls.extend((net, u) for u in parsed)
        if len({n for n, _ in self.urls}) > MAX_NETWORKS:
            raise ValueError(f"at most {MAX_NETWORKS} networks")
        if isinstance(origin, tuple):
            origin = MissionFrame(*origin)
        self.codecs: dict[int, Codec] = {}
        """One codec per network: sequence numbers are tracked per (network, sysid, compid)."""
        self.codec = self._codec_of(0)
        self.table = VehicleTable(origin)
        self.connections: list[Connection] = []
        self.routes: dict[int, Peer] = {}
        """System id -> the peer (connection and address) it was last heard from."""
        self.expectations = Expectations()
        self.events: deque[LinkEvent] = deque(maxlen=10_000)
        self.statustext: deque[tuple[float, int, int, str]] = deque(maxlen=1000)
        """(time, sysid, severity, text) of the latest STATUSTEXT messages."""
        self.statustext_total = 0
        """STATUSTEXT messages received so far (the deque keeps the latest only)."""
        self._texts_of: dict[int, deque[tuple[float, int, str]]] = {}
        """System id -> its latest (time, severity, text): a refusal's reason."""
        self._id_connections: dict[int, list[Connection]] = {}
        """System id -> every connection it was heard on, in order (more than one: shared)."""
        self.first_duplicate: float | None = None
        """When a system id was first heard on a second connection (None: never)."""
        self.ignored_messages = 0
        """Messages from unknown systems (before their heartbeat) or other components."""
        self.handler_errors = 0
        self.stream_method: dict[int, str] = {}
        """How each vehicle's streams were set up: "interval", "data_stream" or "failed"."""
        self.fleet = FleetOperations(self)
        self._listeners: list[Callable[[LinkEvent], None]] = []
        self._taps: list[Callable[[bytes], None]] = []
        self._param_types: dict[tuple[int, str], int] = {}
        if not isinstance(clock, MissionClock):
            clock = MissionClock(1.0, wall=clock)
        self.clock: MissionClock = clock
        """Mission time: every period and timeout of the link is measured on it."""
        self._clock: Callable[[], float] = clock.now
        self.setpoints = SetpointStreamer(self.table, self.routes, self._clock)
        """Outbound setpoints and their keep-alive."""
        self._observe: Callable[[float], None] | None = getattr(clock, "observe", None)
        """A clock that follows a simulator is told the simulated time of each position."""
        self._t0 = 0.0
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._stream_tasks: dict[int, asyncio.Task[Any]] = {}
        self._closing = False
        self.dispatch: dict[int, Handler] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._on_global_position_int,
            mav.MAVLINK_MSG_ID_GPS_RAW_INT: self._on_gps_raw_int,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._on_sys_status,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._on_extended_sys_state,
            mav.MAVLINK_MSG_ID_COMMAND_ACK: self._on_command_ack,
            mav.MAVLINK_MSG_ID_PARAM_VALUE: self._on_param_value,
            mav.MAVLINK_MSG_ID_STATUSTEXT: self._on_statustext,
        }
        """Inbound message id -> handler(msg, row, now). Extend it to read more messages."""

    # ================================================================ lifecycle
    async def __aenter__(self) -> GroundStation:
        self._t0 = self._clock()
        self.setpoints.boot_time = self._t0
        self._closing = False
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        try:
            for net, url in self.urls:
                await self.add_connection(url, net)
            self._spawn(self._heartbeat_loop())
            self._spawn(self._housekeeping_loop())
            self._spawn(self._keepalive_loop())
        except BaseException as exc:
            await self.__aexit__(type(exc), exc, exc.__traceback__)
            raise
        return self

    async def __aexit__(self, exc_type, exc, tb) -> bool:
        self._closing = True
        for t in list(self._tasks):
            t.cancel()
        for conn in self.connections:
            conn.close()
        tg, self._tg = self._tg, None
        if tg is not None:
            # The body's own exception propagates as it is (not wrapped in an
            # ExceptionGroup); a background task's failure still raises from here.
            if exc_type is not None and issubclass(exc_type, asyncio.CancelledError):
                await tg.__aexit__(exc_type, exc, tb)
            else:
                await tg.__aexit__(None, None, None)
        return False

    def codec_of(self, network: int) -> Codec:
        """The codec of a network (one per system id space)."""
        return self._codec_of(network)

    def _codec_of(self, network: int) -> Codec:
        codec = self.codecs.get(network)
        if codec is None:
            cfg = self.config
            codec = self.codecs[network] = Codec(
                cfg.system_id, cfg.component_id, signing_key=cfg.signing_key
            )
        return codec

    async def add_connection(self, url: str | ConnectionURL, network: int = 0) -> list[Connection]:
        """Open one more connection (or several, for a port range) while running."""
        urls = parse_urls(url) if isinstance(url, str) else [url]
        out = []
        for u in urls:
            conn = open_connection(u, self._codec_of(network), self._on_messages)
            out.append(await self.attach(conn, network))
            for peer in conn.peers.values():  # udpout, tcp, serial: say hello now
                self._send_heartbeat(peer)
        return out

    async def attach(self, conn: Connection, network: int = 0) -> Connection:
        """Add a connection (one ``add_connection`` made, or an in-memory link of the fast
        lane built with ``codec_of(network)`` and ``sink``): opened and run here."""
        if not 0 <= network < MAX_NETWORKS:
            raise ValueError(f"network {network} is outside 0-{MAX_NETWORKS - 1}")
        conn.network = network
        conn.taps = self._taps
        await conn.open()
        self.connections.append(conn)
        if conn.needs_runner:
            self._spawn(conn.run())
        return conn

    @property
    def sink(self) -> Callable[[Peer, list[MAVLinkMessage]], None]:
        """Where a connection hands the messages it decoded."""
        return self._on_messages

    def _spawn(self, coro: Awaitable[Any]) -> asyncio.Task[Any] | None:
        if self._tg is None or self._closing:
            coro.close()  # type: ignore[attr-defined]
            return None
        task = self._tg.create_task(coro)  # type: ignore[arg-type]
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def now(self) -> float:
        """s of mission time (the ground station's clock)."""
        return self._clock()

    # ================================================================ events
    def add_tap(self, tap: Callable[[bytes], None]) -> None:
        """Call ``tap(data)`` with whole MAVLink frames (every datagram received, every frame
        a stream read completed, every frame sent) on every connection, now and later: a
        flight log's tlog. Keep it cheap: it is the hot path."""
        self._taps.append(tap)
        for conn in self.connections:
            conn.taps = self._taps

    def subscribe(self, listener: Callable[[LinkEvent], None]) -> None:
        """Call ``listener(event)`` for every LinkEvent (found, lost, regained, ...)."""
        self._listeners.append(listener)

    def _emit(self, kind: EventKind, sysid: int, now: float, detail: str = "") -> None:
        ev = LinkEvent(kind, sysid, now, detail)
        self.events.append(ev)
        for cb in self._listeners:
            try:
                cb(ev)
            except Exception:
                self.handler_errors += 1

    # ================================================================ inbound
    def _on_messages(self, peer: Peer, msgs: list[MAVLinkMessage]) -> None:
        """The sink of every connection: route, bookkeep, dispatch. The hot path."""
        now = self._clock()
        t = self.table
        rows = t.rows
        dispatch = self.dispatch
        colmap = t.msg_column
        counts = t._counts
        last_heard = t._last_heard
        base = peer.conn.network << 8
        for m in msgs:
            h = m._header
            sysid = base | h.srcSystem  # the vehicle id: system id within its network
            msgid = h.msgId
            row = rows.get(sysid)
            if row is None:
                if msgid != mav.MAVLINK_MSG_ID_HEARTBEAT or not self._is_vehicle(m, h.srcSystem):
                    self.ignored_messages += 1
                    continue
                row = self._learn(m, peer, now, sysid)
                counts = t._counts  # the table may have grown: take the new arrays
                last_heard = t._last_heard
            elif h.srcComponent != t._compid[row]:
                self.ignored_messages += 1
                continue
            if self.routes.get(sysid) is not peer:
                self._reroute(sysid, peer, now)
            last_heard[row] = now
            if t._lost[row]:
                self._regain(row, sysid, now)
            k = colmap.get(msgid)
            if k is not None:
                counts[row, k] += 1
            handler = dispatch.get(msgid)
            if handler is not None:
                try:
                    handler(m, row, now)
                except Exception:
                    self.handler_errors += 1

    def _is_vehicle(self, hb: MAVLinkMessage, sysid: int) -> bool:
        return (
            sysid != self.config.system_id
            and 1 <= sysid <= 254
            and hb.autopilot != mav.MAV_AUTOPILOT_INVALID
            and hb.type != mav.MAV_TYPE_GCS
        )

    def _learn(self, hb: MAVLinkMessage, peer: Peer, now: float, sysid: int) -> int:
        t = self.table
        row = t.add(sysid)
        t._system_id[row] = hb._header.srcSystem
        t._network[row] = peer.conn.network
        t._compid[row] = hb._header.srcComponent
        t._first_heard[row] = now
        self.routes[sysid] = peer
        self._emit(EventKind.FOUND, sysid, now, str(peer.conn.url))
        self._schedule_stream_request(sysid)
        return row

    def _reroute(self, sysid: int, peer: Peer, now: float) -> None:
        old = self.routes.get(sysid)
        self.routes[sysid] = peer
        if old is None:
            return
        if old.conn is peer.conn:
            self._emit(EventKind.REROUTED, sysid, now, f"{old} -> {peer}")
            return
        conns = self._id_connections.setdefault(sysid, [old.conn])
        if peer.conn not in conns:  # a second vehicle with this id, or one on two links
            conns.append(peer.conn)
            if self.first_duplicate is None:
                self.first_duplicate = now
            urls = ", ".join(str(c.url) for c in conns)
            self._emit(EventKind.DUPLICATE_ID, sysid, now, urls)

    def duplicate_ids(self) -> dict[int, list[str]]:
        """System id -> the connections (URLs) it was heard on, for every id heard on more
        than one connection: separate vehicles that were given the same id."""
        return {
            s: [str(c.url) for c in conns]
            for s, conns in sorted(self._id_connections.items())
            if len(conns) > 1
        }

    def describe_duplicates(self) -> str:
        """One line naming every shared system id, its connections, and the fix."""
        parts = []
        for sysid, urls in self.duplicate_ids().items():
            parts.append(f"system id {sysid} is used by {len(urls)} vehicles ({', '.join(urls)})")
        return (
            "; ".join(parts) + ": give each vehicle its own system id (parameter MAV_SYSID, "
            "SYSID_THISMAV before ArduPilot 4.7; PX4 MAV_SYS_ID) and reboot it"
        )

    def _regain(self, row: int, sysid: int, now: float) -> None:
        self.table._lost[row] = False
        self._emit(EventKind.REGAINED, sysid, now)
        self._schedule_stream_request(sysid)  # it may have rebooted and forgotten them

    # ---------------------------------------------------------------- handlers
    def _on_heartbeat(self, m: MAVLinkMessage, row: int, now: float) -> None:
        t = self.table
        t._last_heartbeat[row] = now
        t._autopilot[row] = m.autopilot
        t._mav_type[row] = m.type
        t._base_mode[row] = m.base_mode
        t._system_status[row] = m.system_status
        t._armed[row] = bool(m.base_mode & _ARMED)
        if m.custom_mode != t._custom_mode[row] or t._mode[row] is None:
            t._custom_mode[row] = m.custom_mode
            t._mode[row] = decode_mode(m.autopilot, m.custom_mode, m.base_mode)

    def _on_global_position_int(self, m: MAVLinkMessage, row: int, now: float) -> None:
        t = self.table
        t._lat[row] = m.lat * 1e-7
        t._lon[row] = m.lon * 1e-7
        t._alt_msl[row] = m.alt * 1e-3
        t._alt_rel[row] = m.relative_alt * 1e-3
        v = t._vel_enu
        v[row, 0] = m.vy * 0.01  # NED cm/s -> ENU m/s
        v[row, 1] = m.vx * 0.01
        v[row, 2] = m.vz * -0.01
        t._heading[row] = m.hdg * 0.01 if m.hdg != _UINT16_MAX else _NAN
        t._last_position[row] = now
        t.position_version += 1
        if self._observe is not None:
            self._observe(m.time_boot_ms * 1e-3)
        if t.frame is None and self.config.auto_origin:
            home = (m.alt - m.relative_alt) * 1e-3
            self.set_origin(m.lat * 1e-7, m.lon * 1e-7, home)
            self._emit(EventKind.ORIGIN, int(t._sysid[row]), now, str(t.frame))

    def _on_gps_raw_int(self, m: MAVLinkMessage, row: int, now: float) -> None:
        t = self.table
        t._gps_fix[row] = m.fix_type
        t._satellites[row] = m.satellites_visible if m.satellites_visible != 255 else -1

    def _on_sys_status(self, m: MAVLinkMessage, row: int, now: float) -> None:
        t = self.table
        t._battery_voltage[row] = (
            m.voltage_battery * 1e-3 if m.voltage_battery != _UINT16_MAX else _NAN
        )
        t._battery_remaining[row] = m.battery_remaining if m.battery_remaining >= 0 else _NAN
        if m.onboard_control_sensors_present & _PREARM:
            t._prearm[row] = 1 if m.onboard_control_sensors_health & _PREARM else 0

    def _on_extended_sys_state(self, m: MAVLinkMessage, row: int, now: float) -> None:
        self.table._landed_state[row] = m.landed_state

    def _on_command_ack(self, m: MAVLinkMessage, row: int, now: float) -> None:
        if m.target_system in (0, self.config.system_id):
            self.expectations.fulfil(("ack", int(self.table._sysid[row]), m.command), m)

    def _on_param_value(self, m: MAVLinkMessage, row: int, now: float) -> None:
        sysid = int(self.table._sysid[row])
        self._param_types[(sysid, m.param_id)] = m.param_type
        self.expectations.fulfil(("param", sysid, m.param_id), m)

    def _on_statustext(self, m: MAVLinkMessage, row: int, now: float) -> None:
        sysid = int(self.table._sysid[row])
        self.statustext.append((now, sysid, m.severity, m.text))
        self.statustext_total += 1
        texts = self._texts_of.get(sysid)
        if texts is None:
            texts = self._texts_of[sysid] = deque(maxlen=8)
        texts.append((now, m.severity, m.text))

    def statustext_after(self, count: int) -> list[tuple[float, int, int, str]]:
        """The STATUSTEXT messages received after the first ``count`` (those still kept)."""
        new = min(self.statustext_total - count, len(self.statustext))
        return list(self.statustext)[len(self.statustext) - new :] if new > 0 else []

    def texts_since(self, sysid: int, since: float) -> list[str]:
        """The vehicle's warnings and errors (STATUSTEXT, WARNING or worse) since ``since``,
        oldest first, each once."""
        out: list[str] = []
        for t, severity, text in self._texts_of.get(sysid, ()):
            if t >= since and severity <= REASON_SEVERITY and text not in out:
                out.append(text)
        return out

    # ================================================================ background tasks
    async def _periodic(self, period: float, body: Callable[[float], None]) -> None:
        """Run body(now) every period on absolute deadlines (no drift, no catch-up burst)."""
        await every(self.clock, period, body)

    async def _heartbeat_loop(self) -> None:
        await self._periodic(self.config.heartbeat_period, self._heartbeat_tick)

    def _heartbeat_tick(self, now: float) -> None:
        targets: dict[int, Peer] = {}
        for conn in self.connections:
            if conn.url.scheme is not Scheme.UDPIN:
                for peer in conn.peers.values():
                    targets[id(peer)] = peer
        for peer in self.routes.values():
            targets[id(peer)] = peer
        for peer in targets.values():
            self._send_heartbeat(peer)

    def _send_heartbeat(self, peer: Peer) -> None:
        errors = peer.conn.send_errors
        peer.send(
            mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3
            )
        )
        if peer.conn.send_errors == errors:
            peer.heartbeat_sent = self._clock()

    def heard_us(self, sysid: int) -> bool:
        """True once our heartbeats have gone to the vehicle for ``heard_us`` seconds since we
        first heard it (so it has heard its ground station, unless the link lost them)."""
        peer = self.routes.get(sysid)
        r = self.table.rows.get(sysid)
        if peer is None or r is None:
            return False
        return peer.heartbeat_sent - self.table._first_heard[r] >= self.config.heard_us

    async def _housekeeping_loop(self) -> None:
        last_rates = [self._clock()]

        def tick(now: float) -> None:
            self._detect_lost(now)
            if now - last_rates[0] >= self.config.rate_period:
                self._refresh_rates(now)
                last_rates[0] = now

        await self._periodic(self.config.housekeeping_period, tick)

    def _detect_lost(self, now: float) -> None:
        t = self.table
        n = len(t)
        if not n:
            return
        lost = t._lost[:n]
        with np.errstate(invalid="ignore"):
            newly = np.flatnonzero(~lost & (now - t._last_heard[:n] > self.config.lost_timeout))
        for r in newly.tolist():
            lost[r] = True
            self._emit(EventKind.LOST, int(t._sysid[r]), now)

    def _refresh_rates(self, now: float) -> None:
        t = self.table
        t.update_rates(now)
        for r in range(len(t)):
            codec = self.codecs.get(int(t._network[r]))
            if codec is None:
                continue
            st = codec.sources.get((int(t._system_id[r]) << 8) | int(t._compid[r]))
            if st is not None:
                t._packets_received[r] = st.received
                t._packets_lost[r] = st.lost

    async def _keepalive_loop(self) -> None:
        await self._periodic(self.setpoints.keepalive_step(), self.setpoints.keepalive_tick)

    # ---------------------------------------------------------------- stream requests
    def _schedule_stream_request(self, sysid: int) -> None:
        if not self.config.request_streams or not self.config.stream_rates:
            return
        old = self._stream_tasks.get(sysid)
        if old is not None and not old.done():
            return
        task = self._spawn(self._request_streams(sysid))
        if task is not None:
            self._stream_tasks[sysid] = task

    async def _request_streams(self, sysid: int) -> None:
        """SET_MESSAGE_INTERVAL for each stream; REQUEST_DATA_STREAM where refused."""
        fallback: dict[int, float] = {}
        methods = set()
        for name, rate in self.config.stream_rates.items():
            try:
                await self.set_message_interval(sysid, name, rate)
                methods.add("interval")
            except (CommandError, CommandTimeout):
                group = _DATA_STREAM_OF.get(name)
                if group is not None:
                    fallback[group] = max(rate, fallback.get(group, 0.0))
            except LinkError:  # vehicle vanished from the routes: nothing to do
                return
        for group, rate in fallback.items():
            for _ in range(2):  # no acknowledgement exists for this one: say it twice
                self.request_data_stream(sysid, group, rate)
            methods.add("data_stream")
        row = self.table.rows.get(sysid)
        if row is not None:
            self.table._streams_requested[row] = True
        how = "+".join(sorted(methods)) or "failed"
        self.stream_method[sysid] = how
        kind = EventKind.STREAMS if methods else EventKind.STREAMS_FAILED
        self._emit(kind, sysid, self._clock(), how)

    # ================================================================ vehicles
    def sysids(self) -> list[int]:
        """Every vehicle heard, in system id order."""
        return sorted(self.table.rows)

    def state(self, sysid: int) -> VehicleState:
        """A copy of one vehicle's state."""
        return self.table.state(sysid)

    def set_origin(self, lat: float, lon: float, alt: float = 0.0) -> MissionFrame:
        """Set the mission origin that ENU positions and setpoints are measured from."""
        self.table.frame = MissionFrame(float(lat), float(lon), float(alt))
        return self.table.frame

    @property
    def origin(self) -> MissionFrame | None:
        return self.table.frame

    def _route(self, sysid: int) -> Peer:
        peer = self.routes.get(sysid)
        if peer is None:
            raise UnknownVehicleError(sysid)
        return peer

    async def wait_until(
        self, predicate: Callable[[], bool], timeout: float, poll: float = 0.05
    ) -> bool:
        """Poll ``predicate`` until it holds (True) or ``timeout`` passes (False)."""
        return await self.clock.wait_until(predicate, timeout, poll)

    async def wait_for_vehicles(
        self,
        count: int | None = None,
        sysids: Iterable[int] | None = None,
        *,
        timeout: float = 10.0,
        need_position: bool = False,
    ) -> list[int]:
        """Wait for ``count`` vehicles, or for the named ones, or (neither) for ``timeout``.

        Returns the vehicles found; raises TimeoutError naming what is missing."""
        wanted = None if sysids is None else {int(s) for s in sysids}
        t = self.table

        def ready_ids() -> list[int]:
            ids = [
                s
                for s, r in t.rows.items()
                if not t._lost[r] and (not need_position or not math.isnan(t._lat[r]))
            ]
            return sorted(ids)

        def done() -> bool:
            ids = ready_ids()
            if wanted is not None:
                return wanted.issubset(ids)
            return count is not None and len(ids) >= count

        ok = await self.wait_until(done, timeout)
        ids = ready_ids()
        if ok or (wanted is None and count is None):
            return sorted(wanted) if wanted is not None else ids
        what = "with a position " if need_position else ""
        if wanted is not None:
            missing = sorted(wanted.difference(ids))
            raise TimeoutError(f"vehicles {missing} not heard {what}within {timeout:g} s")
        raise TimeoutError(f"{len(ids)} of {count} vehicles heard {what}within {timeout:g} s")

    async def wait_ready(
        self,
        count: int | None = None,
        sysids: Iterable[int] | None = None,
        *,
        timeout: float = 30.0,
        min_fix: int = 0,
    ) -> list[int]:
        """Wait until the vehicles are heard, have a position, their streams are set up,
        and (``min_fix``) a GPS fix of at least that MAV_GPS_FIX_TYPE."""
        t = self.table
        ids = await self.wait_for_vehicles(count, sysids, timeout=timeout, need_position=True)

        def streams_and_fix() -> bool:
            for s in ids:
                r = t.rows[s]
                if self.config.request_streams and not t._streams_requested[r]:
                    return False
                if t._gps_fix[r] < min_fix:
                    return False
            return True

        if not await self.wait_until(streams_and_fix, timeout):
            raise TimeoutError(f"vehicles {ids} found but not ready within {timeout:g} s")
        return ids

    # ================================================================ commands
    async def command_long(
        self,
        sysid: int,
        command: int,
        p1: float = 0.0,
        p2: float = 0.0,
        p3: float = 0.0,
        p4: float = 0.0,
        p5: float = 0.0,
        p6: float = 0.0,
        p7: float = 0.0,
        *,
        timeout: float | None = None,
        retries: int | None = None,
    ) -> MAVLinkMessage:
        """COMMAND_LONG with acknowledgement; returns the ACCEPTED COMMAND_ACK.

        Raises CommandError (carrying MAV_RESULT), CommandTimeout, UnknownVehicleError."""
        self._route(sysid)
        compid = int(self.table._compid[self.table.row_of(sysid)])

        def send(attempt: int) -> None:
            self._route(sysid).send(
                mav.MAVLink_command_long_message(
                    sysid & 0xFF, compid, command, min(attempt, 255), p1, p2, p3, p4, p5, p6, p7
                )
            )

        sent = self._clock()
        try:
            return await run_command(
                self.expectations,
                send,
                sysid,
                command,
                timeout=self.config.command_timeout if timeout is None else timeout,
                retries=self.config.command_retries if retries is None else retries,
                clock=self.clock,
            )
        except CommandError as exc:
            # a refusal that has a reason: wait a moment for its words (UNSUPPORTED has none)
            exc.reason = await self._reason(sysid, sent, wait=exc.result in _RETRYABLE)
            raise

    async def _reason(self, sysid: int, since: float, *, wait: bool = True) -> str:
        """The vehicle's own words for a refusal: its STATUSTEXT since the command went out
        (ArduPilot sends it just before the ACK; a lossy link may reorder them)."""
        texts = self.texts_since(sysid, since)
        if not texts and wait and self.config.reason_grace > 0:
            await self.wait_until(
                lambda: bool(self.texts_since(sysid, since)), self.config.reason_grace, 0.02
            )
            texts = self.texts_since(sysid, since)
        return "; ".join(texts)

    def autopilot(self, sysid: int) -> Autopilot:
        return Autopilot.from_heartbeat(int(self.table._autopilot[self.table.row_of(sysid)]))

    def family(self, sysid: int) -> AutopilotFamily:
        """The vehicle's autopilot family: its modes and wire conventions."""
        return family_of(self.table._autopilot[self.table.row_of(sysid)])

    async def set_mode(self, sysid: int, mode: FlightMode | ModeIntent | str) -> FlightMode:
        """Switch flight mode (MAV_CMD_DO_SET_MODE); returns the family's mode used.

        A family with a guided pre-roll (PX4 OFFBOARD) first gets a hold setpoint streamed
        for that long. Leaving for a non-guided mode stops this vehicle's setpoint keep-alive."""
        family = self.family(sysid)
        target = family.resolve(mode)
        if not family.is_guided(target):
            self.stop_setpoints([sysid])
        elif family.guided_preroll_s > 0:
            await self._guided_preroll(sysid, family)
        await self.command_long(sysid, mav.MAV_CMD_DO_SET_MODE, *family.mode_command_params(target))
        return target  # type: ignore[return-value]

    async def _guided_preroll(self, sysid: int, family: AutopilotFamily) -> None:
        if self.setpoints.streaming(sysid, within=0.5):
            return
        if math.isnan(self.table._lat[self.table.row_of(sysid)]):
            mode = family.intents[ModeIntent.GUIDED].label
            raise LinkError(f"vehicle {sysid}: no position yet to hold while entering {mode}")
        self.hold_position([sysid])
        await self.clock.sleep(family.guided_preroll_s)

    async def arm(self, sysid: int) -> MAVLinkMessage:
        """One arming command (MAV_CMD_COMPONENT_ARM_DISARM); see ``arm_when_ready``."""
        return await self.command_long(sysid, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    async def arm_when_ready(
        self,
        sysid: int,
        *,
        timeout: float | None = None,
        on_refused: Callable[[int, CommandError], None] | None = None,
    ) -> MAVLinkMessage:
        """Arm as a real vehicle allows: wait until it has heard our heartbeats (``heard_us``)
        and reports its pre-arm checks passing (where it reports them), then arm; a refusal
        that may clear (a GCS failsafe clears at the vehicle's next check after it hears us,
        an EKF settles) is retried every ``arm_retry_period`` until ``timeout``
        (``arm_timeout``). Every refusal goes to ``on_refused`` with the vehicle's reason.

        Raises the last CommandError (its ``reason`` is the vehicle's STATUSTEXT) or
        CommandTimeout. If the pre-arm checks never pass, one attempt is still made, so the
        vehicle says why."""
        cfg = self.config
        deadline = self._clock() + (cfg.arm_timeout if timeout is None else timeout)
        rows = self.table.rows

        def ready() -> bool:
            r = rows.get(sysid)
            return r is not None and self.heard_us(sysid) and self.table._prearm[r] != 0

        await self.wait_until(ready, max(0.0, deadline - self._clock()))
        while True:
            try:
                return await self.arm(sysid)
            except CommandError as exc:
                if on_refused is not None:
                    on_refused(sysid, exc)
                late = self._clock() + cfg.arm_retry_period > deadline
                if exc.result not in _RETRYABLE or late:
                    raise
            await self.clock.sleep(cfg.arm_retry_period)

    async def disarm(self, sysid: int, *, force: bool = False) -> MAVLinkMessage:
        """Disarm; ``force`` disarms even in flight (ArduPilot and PX4 magic 21196)."""
        return await self.command_long(
            sysid, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM_MAGIC if force else 0.0
        )

    async def takeoff(self, sysid: int, altitude: float) -> MAVLinkMessage:
        """Take off to ``altitude`` metres above home (MAV_CMD_NAV_TAKEOFF), in the
        family's terms (ArduPilot: param7 above home; PX4: above mean sea level, so it
        needs a position first)."""
        t = self.table
        r = t.row_of(sysid)
        try:
            params = self.family(sysid).takeoff_params(altitude, t._alt_msl[r] - t._alt_rel[r])
        except TakeoffError as exc:
            raise LinkError(f"vehicle {sysid}: {exc}") from None
        return await self.command_long(sysid, mav.MAV_CMD_NAV_TAKEOFF, *params)

    async def land(self, sysid: int) -> MAVLinkMessage | FlightMode:
        """Land here (MAV_CMD_NAV_LAND; the LAND mode where the command is unsupported)."""
        self.stop_setpoints([sysid])
        try:
            return await self.command_long(sysid, mav.MAV_CMD_NAV_LAND, 0, 0, 0, _NAN, 0, 0, 0)
        except CommandError as exc:
            if exc.result is not MavResult.UNSUPPORTED:
                raise
        return await self.set_mode(sysid, ModeIntent.LAND)

    async def rtl(self, sysid: int) -> MAVLinkMessage | FlightMode:
        """Return to launch (MAV_CMD_NAV_RETURN_TO_LAUNCH; the RTL mode where unsupported)."""
        self.stop_setpoints([sysid])
        try:
            return await self.command_long(sysid, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        except CommandError as exc:
            if exc.result is not MavResult.UNSUPPORTED:
                raise
        return await self.set_mode(sysid, ModeIntent.RTL)

    async def set_message_interval(
        self, sysid: int, message: str | int, rate_hz: float | None
    ) -> MAVLinkMessage:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``rate_hz`` > 0 streams at that rate, 0 stops the
        message, None restores the autopilot's default."""
        msgid = message if isinstance(message, int) else _message_id(message)
        if rate_hz is None:
            interval = 0.0
        elif rate_hz <= 0:
            interval = -1.0
        else:
            interval = 1e6 / rate_hz
        return await self.command_long(sysid, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, interval)

    def request_data_stream(self, sysid: int, stream_id: int, rate_hz: float) -> None:
        """REQUEST_DATA_STREAM (the older way; no acknowledgement exists)."""
        compid = int(self.table._compid[self.table.row_of(sysid)])
        rate = max(0, min(0xFFFF, round(rate_hz)))
        self._route(sysid).send(
            mav.MAVLink_request_data_stream_message(
                sysid & 0xFF, compid, stream_id, rate, 1 if rate else 0
            )
        )

    # ---------------------------------------------------------------- parameters
    def _bytewise(self, sysid: int) -> bool:
        return self.family(sysid).bytewise_params

    async def _param_exchange(self, sysid: int, name: str, make: Callable[[], Any]) -> Any:
        key = ("param", sysid, name)
        timeout = self.config.command_timeout
        attempts = self.config.command_retries + 1
        async with self.expectations.lock(key):
            for _ in range(attempts):
                fut = self.expectations.expect(key)
                try:
                    self._route(sysid).send(make())
                    if await self.clock.wait({fut}, timeout):
                        return fut.result()
                finally:
                    self.expectations.discard(key, fut)
        raise ParamError(
            sysid, name, f"no PARAM_VALUE after {attempts} attempt(s) of {timeout:g} s"
        )

    async def get_param(self, sysid: int, name: str) -> float | int:
        """Read one parameter (PARAM_REQUEST_READ -> PARAM_VALUE)."""
        compid = int(self.table._compid[self.table.row_of(sysid)])
        msg = await self._param_exchange(
            sysid,
            name,
            lambda: mav.MAVLink_param_request_read_message(sysid & 0xFF, compid, name.encode(), -1),
        )
        return decode_param_value(msg.param_value, msg.param_type, bytewise=self._bytewise(sysid))

    async def get_param_any(self, sysid: int, names: Sequence[str]) -> tuple[str, float | int]:
        """Read a parameter that has several spellings (ArduPilot 4.7 renamed SYSID_MYGCS to
        MAV_GCS_SYSID): all are asked at once, the first answer wins. Returns (name, value);
        raises ParamError when none answers. An autopilot stays silent for a name it does
        not have, so asking in turn would cost a whole timeout per missing spelling."""
        tasks = {asyncio.ensure_future(self.get_param(sysid, n)): n for n in names}
        try:
            pending = set(tasks)
            while pending:
                done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
                for task in done:
                    if task.exception() is None:
                        return tasks[task], task.result()
        finally:
            for task in tasks:
                task.cancel()
        raise ParamError(sysid, " / ".join(names), "no answer for any spelling")

    async def set_param(
        self, sysid: int, name: str, value: float, param_type: int | None = None
    ) -> float | int:
        """Write one parameter and check the vehicle's echo; returns the value it holds.

        The type is the one the vehicle reported (read first when unknown). Raises
        ParamError when no echo comes or the vehicle kept another value."""
        if param_type is None:
            param_type = self._param_types.get((sysid, name))
            if param_type is None:
                await self.get_param(sysid, name)
                param_type = self._param_types[(sysid, name)]
        bytewise = self._bytewise(sysid)
        wire = encode_param_value(value, param_type, bytewise=bytewise)
        compid = int(self.table._compid[self.table.row_of(sysid)])
        msg = await self._param_exchange(
            sysid,
            name,
            lambda: mav.MAVLink_param_set_message(
                sysid & 0xFF, compid, name.encode(), wire, param_type
            ),
        )
        got = decode_param_value(msg.param_value, msg.param_type, bytewise=bytewise)
        want = decode_param_value(wire, param_type, bytewise=bytewise)
        if isinstance(want, int) or isinstance(got, int):
            same = int(got) == int(want)
        else:
            same = math.isclose(got, want, rel_tol=1e-6, abs_tol=1e-9)
        if not same:
            raise ParamError(sysid, name, f"vehicle kept {got!r}, not {value!r}")
        return got

    # ================================================================ setpoints
    def send_setpoints(
        self,
        sysids: ArrayLike,
        lat: ArrayLike,
        lon: ArrayLike,
        alt_rel: ArrayLike,
        vel_enu: ArrayLike | None = None,
    ) -> int:
        """One SET_POSITION_TARGET_GLOBAL_INT per vehicle; see ``SetpointStreamer.send``."""
        return self.setpoints.send(sysids, lat, lon, alt_rel, vel_enu)

    def send_setpoints_enu(
        self, sysids: ArrayLike, pos_enu: ArrayLike, vel_enu: ArrayLike | None = None
    ) -> int:
        """The same with positions (n, 3) in the mission frame (x east, y north, z above home)."""
        return self.setpoints.send_enu(sysids, pos_enu, vel_enu)

    def hold_position(self, sysids: Iterable[int]) -> int:
        """Stream a setpoint at each vehicle's present position with zero velocity."""
        return self.setpoints.hold(sysids)

    def stop_setpoints(self, sysids: Iterable[int] | None = None) -> None:
        """Stop the keep-alive for these vehicles (all by default)."""
        self.setpoints.stop(sysids)

    # ================================================================ info
    def link_stats(self) -> dict[str, int]:
        """Totals of the link for the operator: frames, bytes, garbage, send errors."""
        cs = list(self.codecs.values())
        return {
            "frames_in": sum(c.frames_in for c in cs),
            "frames_out": sum(c.frames_out for c in cs),
            "bad_frames": sum(c.bad_frames for c in cs),
            "bad_bytes": sum(c.bad_bytes for c in cs),
            "ignored_messages": self.ignored_messages,
            "handler_errors": self.handler_errors,
            "send_errors": sum(conn.send_errors for conn in self.connections),
            "bytes_in": sum(conn.bytes_in for conn in self.connections),
            "bytes_out": sum(conn.bytes_out for conn in self.connections),
        }

    def local_addresses(self) -> list[Any]:
        """The bound address of each connection (to learn a udpin port opened as 0)."""
        return [conn.local_address for conn in self.connections]


def error_reason(exc: BaseException) -> str:
    """What went wrong for one vehicle, without its id (so vehicles can be grouped)."""
    text = str(exc)
    prefix = f"vehicle {getattr(exc, 'sysid', '')}: "
    return text.removeprefix(prefix) or type(exc).__name__


def _message_id(name: str) -> int:
    try:
        return int(getattr(mav, f"MAVLINK_MSG_ID_{name.upper()}"))
    except AttributeError:
        raise ValueError(f"no MAVLink message named {name!r}") from None
