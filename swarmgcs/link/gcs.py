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
import contextlib
import dataclasses
import math
from collections import deque
from collections.abc import Awaitable, Callable, Iterable, Sequence
from dataclasses import dataclass
from enum import Enum
from functools import partial
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.clock import MissionClock, every
from swarmgcs.geo import MissionFrame

from .autopilots import AutopilotFamily
from .codec import Codec, MAVLinkMessage
from .commander import Commander
from .commands import REASON_SEVERITY, CommandError, CommandTimeout, LinkError, UnknownVehicleError
from .config import LinkConfig
from .fleet import FleetOperations
from .modes import Autopilot, FlightMode, ModeIntent
from .setpoints import SetpointStreamer
from .state import DECODERS, VehicleState, VehicleTable, decode_global_position_int
from .transports import (
    SOCKET_BUFFER_BYTES,
    Connection,
    Peer,
    UdpConnection,
    open_connection,
    receive_buffer_bytes,
)
from .urls import ConnectionURL, Scheme, parse_urls

__all__ = ["EventKind", "GroundStation", "LinkEvent"]

T = TypeVar("T")

MAX_NETWORKS = 1 << 15
"""Networks (system id spaces) a ground station can hold; vehicle id = network * 256 + sysid."""
_UINT16_MAX = 0xFFFF
_ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED
_PREARM = mav.MAV_SYS_STATUS_PREARM_CHECK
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
    SIGNING_REJECTED = "signing_rejected"
    """Frames with this system id started to be dropped by the signing check (once per
    system and component): an attacker, or a vehicle without our key."""
    OUTSIDE_COMMAND = "outside_command"
    """Another ground station (a ``--out`` of ``forward.Forwarder``) sent this vehicle a
    command that changes its mode or disarms it; the detail names the command and the
    ``--out``. It was passed on."""


@dataclass(frozen=True, slots=True)
class LinkEvent:
    kind: EventKind
    sysid: int
    time: float
    detail: str = ""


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
        self._listeners: list[Callable[[LinkEvent], None]] = []
        self._taps: list[Callable[[bytes], None]] = []
        self._inbound: list[Callable[[bytes, int], None]] = []
        if not isinstance(clock, MissionClock):
            clock = MissionClock(1.0, wall=clock)
        self.clock: MissionClock = clock
        """Mission time: every period and timeout of the link is measured on it."""
        self._clock: Callable[[], float] = clock.now
        self.setpoints = SetpointStreamer(self.table, self.routes, self._clock)
        """Outbound setpoints and their keep-alive."""
        self.commander = Commander(
            self.table,
            self.routes,
            cfg,
            clock,
            self.setpoints,
            texts_since=self.texts_since,
            heard_us=self.heard_us,
        )
        """Commands and parameters, one vehicle at a time."""
        self.expectations = self.commander.expectations
        self.fleet = FleetOperations(self.commander)
        """The same commands on many vehicles at once."""
        self._observe: Callable[[float], None] | None = getattr(clock, "observe", None)
        """A clock that follows a simulator is told the simulated time of each position."""
        self._t0 = 0.0
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._stream_tasks: dict[int, asyncio.Task[Any]] = {}
        self._closing = False
        self._receive_buffer = SOCKET_BUFFER_BYTES
        """SO_RCVBUF each UDP connection asks for (set at entry from how many there are)."""
        self.dispatch: dict[int, Handler] = {
            **{msgid: partial(decode, self.table) for msgid, decode in DECODERS.items()},
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._on_global_position_int,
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
            udp = sum(u.scheme in (Scheme.UDPIN, Scheme.UDPOUT) for _, u in self.urls)
            self._receive_buffer = receive_buffer_bytes(udp)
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
                cfg.system_id,
                cfg.component_id,
                signing_key=cfg.signing_key,
                require_signed=cfg.require_signed,
            )
        return codec

    async def add_connection(self, url: str | ConnectionURL, network: int = 0) -> list[Connection]:
        """Open one more connection (or several, for a port range) while running."""
        urls = parse_urls(url) if isinstance(url, str) else [url]
        out = []
        for u in urls:
            conn = open_connection(u, self._codec_of(network), self._on_messages)
            if isinstance(conn, UdpConnection):  # a share of the receive budget
                conn.receive_buffer = self._receive_buffer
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
        conn.inbound = self._inbound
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

    def add_inbound_tap(self, tap: Callable[[bytes, int], None]) -> None:
        """Call ``tap(data, network)`` with what every connection receives (each datagram,
        each run of whole frames a stream read completed), as received, before it is
        decoded; never with what we send. The forwarding to other ground stations
        (``forward.Forwarder``). The hot path: keep it cheap."""
        self._inbound.append(tap)

    def remove_inbound_tap(self, tap: Callable[[bytes, int], None]) -> None:
        with contextlib.suppress(ValueError):
            self._inbound.remove(tap)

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
        counts = t.store["counts"]
        last_heard = t.store["last_heard"]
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
                counts = t.store["counts"]  # the table may have grown: take the new arrays
                last_heard = t.store["last_heard"]
            elif h.srcComponent != t.store["compid"][row]:
                self.ignored_messages += 1
                continue
            if self.routes.get(sysid) is not peer:
                self._reroute(sysid, peer, now)
            last_heard[row] = now
            if t.store["lost"][row]:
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
        t.store["system_id"][row] = hb._header.srcSystem
        t.store["network"][row] = peer.conn.network
        t.store["compid"][row] = hb._header.srcComponent
        t.store["first_heard"][row] = now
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
        self.table.store["lost"][row] = False
        self._emit(EventKind.REGAINED, sysid, now)
        self._schedule_stream_request(sysid)  # it may have rebooted and forgotten them

    # ---------------------------------------------------------------- handlers
    def _on_global_position_int(self, m: MAVLinkMessage, row: int, now: float) -> None:
        t = self.table
        decode_global_position_int(t, m, row, now)
        if self._observe is not None:
            self._observe(m.time_boot_ms * 1e-3)
        if t.frame is None and self.config.auto_origin:
            home = (m.alt - m.relative_alt) * 1e-3
            self.set_origin(m.lat * 1e-7, m.lon * 1e-7, home)
            self._emit(EventKind.ORIGIN, int(t.sysids[row]), now, str(t.frame))

    def _on_command_ack(self, m: MAVLinkMessage, row: int, now: float) -> None:
        if m.target_system in (0, self.config.system_id):
            self.commander.on_command_ack(int(self.table.store["sysids"][row]), m)

    def _on_param_value(self, m: MAVLinkMessage, row: int, now: float) -> None:
        sysid = int(self.table.store["sysids"][row])
        self.commander.on_param_value(sysid, m)

    def _on_statustext(self, m: MAVLinkMessage, row: int, now: float) -> None:
        sysid = int(self.table.store["sysids"][row])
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
        return peer.heartbeat_sent - self.table.store["first_heard"][r] >= self.config.heard_us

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
        lost = t.store["lost"][:n]
        with np.errstate(invalid="ignore"):
            newly = np.flatnonzero(
                ~lost & (now - t.store["last_heard"][:n] > self.config.lost_timeout)
            )
        for r in newly.tolist():
            lost[r] = True
            self._emit(EventKind.LOST, int(t.store["sysids"][r]), now)

    def _refresh_rates(self, now: float) -> None:
        t = self.table
        t.update_rates(now)
        for r in range(len(t)):
            codec = self.codecs.get(int(t.store["network"][r]))
            if codec is None:
                continue
            st = codec.sources.get((int(t.store["system_id"][r]) << 8) | int(t.store["compid"][r]))
            if st is not None:
                t.store["packets_received"][r] = st.received
                t.store["packets_lost"][r] = st.lost
                t.store["signing_rejected"][r] = st.rejected
        self._tell_rejected(now)

    def _tell_rejected(self, now: float) -> None:
        """One SIGNING_REJECTED event per source whose frames began to be dropped."""
        for network, codec in self.codecs.items():
            fresh, codec.new_rejected_sources = codec.new_rejected_sources, []
            for key in fresh:
                st = codec.sources[key]
                why = ", ".join(
                    f"{n} {what}"
                    for n, what in (
                        (st.unsigned, "unsigned"),
                        (st.bad_signature, "with another key"),
                        (st.replayed, "replayed"),
                    )
                    if n
                )
                self._emit(
                    EventKind.SIGNING_REJECTED,
                    (network << 8) | (key >> 8),
                    now,
                    f"{why} (component {key & 0xFF})",
                )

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
            self.table.store["streams_requested"][row] = True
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

    def send(self, sysid: int, msg: MAVLinkMessage) -> None:
        """Send one message to a vehicle on the link it was last heard on (no answer is
        waited for: commands and parameters have their own calls)."""
        self._route(sysid).send(msg)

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
                if not t.store["lost"][r]
                and (not need_position or not math.isnan(t.store["lat"][r]))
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
        setup_timeout: float | None = None,
    ) -> list[int]:
        """Wait until the vehicles are heard, have a position (``timeout``), then until their
        streams are set up and (``min_fix``) a GPS fix of at least that MAV_GPS_FIX_TYPE
        (``setup_timeout``, default ``timeout``: over a lossy radio each stream request may
        take several resends)."""
        t = self.table
        ids = await self.wait_for_vehicles(count, sysids, timeout=timeout, need_position=True)
        timeout = timeout if setup_timeout is None else setup_timeout

        def streams_and_fix() -> bool:
            for s in ids:
                r = t.rows[s]
                if self.config.request_streams and not t.store["streams_requested"][r]:
                    return False
                if t.store["gps_fix"][r] < min_fix:
                    return False
            return True

        if not await self.wait_until(streams_and_fix, timeout):
            raise TimeoutError(f"vehicles {ids} found but not ready within {timeout:g} s")
        return ids

    # ================================================================ commands
    # The Commander's per-vehicle commands, here for callers holding the ground station.
    async def command_long(self, sysid: int, command: int, *params: float, **kw: Any):
        """COMMAND_LONG with acknowledgement; see ``Commander.command_long``."""
        return await self.commander.command_long(sysid, command, *params, **kw)

    def autopilot(self, sysid: int) -> Autopilot:
        return self.commander.autopilot(sysid)

    def family(self, sysid: int) -> AutopilotFamily:
        """The vehicle's autopilot family: its modes and wire conventions."""
        return self.commander.family(sysid)

    async def set_mode(self, sysid: int, mode: FlightMode | ModeIntent | str) -> FlightMode:
        return await self.commander.set_mode(sysid, mode)

    async def arm(self, sysid: int) -> MAVLinkMessage:
        return await self.commander.arm(sysid)

    async def arm_when_ready(self, sysid: int, **kw: Any) -> MAVLinkMessage:
        return await self.commander.arm_when_ready(sysid, **kw)

    async def disarm(self, sysid: int, *, force: bool = False) -> MAVLinkMessage:
        return await self.commander.disarm(sysid, force=force)

    async def takeoff(self, sysid: int, altitude: float) -> MAVLinkMessage:
        return await self.commander.takeoff(sysid, altitude)

    async def land(self, sysid: int) -> MAVLinkMessage | FlightMode:
        return await self.commander.land(sysid)

    async def rtl(self, sysid: int) -> MAVLinkMessage | FlightMode:
        return await self.commander.rtl(sysid)

    async def set_message_interval(
        self, sysid: int, message: str | int, rate_hz: float | None
    ) -> MAVLinkMessage:
        return await self.commander.set_message_interval(sysid, message, rate_hz)

    def request_data_stream(self, sysid: int, stream_id: int, rate_hz: float) -> None:
        self.commander.request_data_stream(sysid, stream_id, rate_hz)

    async def get_param(self, sysid: int, name: str) -> float | int:
        return await self.commander.get_param(sysid, name)

    async def get_param_any(self, sysid: int, names: Sequence[str]) -> tuple[str, float | int]:
        return await self.commander.get_param_any(sysid, names)

    async def set_param(
        self, sysid: int, name: str, value: float, param_type: int | None = None
    ) -> float | int:
        return await self.commander.set_param(sysid, name, value, param_type)

    # ---------------------------------------------------------------- parameters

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
            "signing_rejected": sum(c.rejected_frames for c in cs),
            "ignored_messages": self.ignored_messages,
            "handler_errors": self.handler_errors,
            "send_errors": sum(conn.send_errors for conn in self.connections),
            "bytes_in": sum(conn.bytes_in for conn in self.connections),
            "bytes_out": sum(conn.bytes_out for conn in self.connections),
        }

    def signing_rejected(self) -> dict[int, int]:
        """Vehicle id (network * 256 + system id) -> frames with that id the signing check
        dropped, for every id it dropped any of (heard as a vehicle or not)."""
        out: dict[int, int] = {}
        for net, codec in self.codecs.items():
            for key, st in codec.sources.items():
                if st.rejected:
                    vid = (net << 8) | (key >> 8)
                    out[vid] = out.get(vid, 0) + st.rejected
        return out

    def local_addresses(self) -> list[Any]:
        """The bound address of each connection (to learn a udpin port opened as 0)."""
        return [conn.local_address for conn in self.connections]
