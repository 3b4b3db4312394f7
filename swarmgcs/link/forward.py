"""Forwarding the swarm's MAVLink to other ground stations (MAVProxy's ``--out``).

A ``Forwarder`` attaches to an opened ``GroundStation`` and to one connection per
``--out`` (mavutil spelling: ``udpout:HOST:PORT``, ``udpin:HOST:PORT``, ``tcp:HOST:PORT``,
``tcpin:HOST:PORT``, a serial device), so QGroundControl or MAVProxy can watch and command
the vehicles beside the orchestrator:

    async with GroundStation(...) as gcs:
        fwd = await start_forwarding(gcs, args.out)  # None without --out; closed with gcs
        ...
        if fwd is not None:
            print(fwd.describe())                    # counters, one line per --out
            summary["forward"] = fwd.stats()

``add_out_argument(parser)`` adds the repeatable ``--out URL``; ``parse_outs(args.out)``
checks the values before anything opens (ValueError, one line naming the value).

Both ways:

- Vehicles -> outside. Every datagram (every run of whole frames on a stream) received
  from a vehicle's network is written, unchanged, to every ``--out`` of that network: one
  write per datagram and far end, no decode, so signatures and sequence numbers survive.
  What the ground station sends itself is not forwarded. A far end that is not there
  (``udpout`` to nobody) costs a counted send error, never the vehicles' link; a slow one
  (TCP) whose backlog passes ``BACKLOG_BYTES`` loses datagrams (counted), not memory.
- Outside -> vehicles. What an ``--out`` sends is decoded (its own codec) and each frame
  goes, as received, down the route of the vehicle it names: ``target_system`` within the
  ``--out``'s network. ``target_system`` 0, HEARTBEAT and messages without a target go to
  every vehicle of the network (so vehicles see a second GCS, as with MAVProxy); a target
  that is no vehicle heard (another ground station) is dropped, counted ``unroutable``.

Networks. A system id is only unique within its network (vehicle id = network * 256 +
system id), so an ``--out`` serves exactly one network: ``URL`` is network 0, ``URL@N``
network N (``--out udpout:h:14550 --out udpout:h:14560@1``, one outside GCS per system id
space, as one MAVProxy per radio). Forwarding several networks to one port would show the
outside GCS two vehicles under each id.

The orchestrator keeps priority:

- SET_POSITION_TARGET_GLOBAL_INT / _LOCAL_NED from outside addressed to a vehicle the
  ground station's ``SetpointStreamer`` is streaming to are dropped (``dropped_setpoints``);
  to any other vehicle they pass.
- With ``keep_stream_rates`` (the default) REQUEST_DATA_STREAM and
  MAV_CMD_SET_MESSAGE_INTERVAL from outside are dropped (``dropped_stream_requests``): the
  ground station planned the telemetry to fit the radio, and QGroundControl's own requests
  would change it for everyone. The outside GCS sees the rates the mission asked for.
- A command from outside that changes the mode (MAV_CMD_DO_SET_MODE, SET_MODE,
  MAV_CMD_NAV_LAND, MAV_CMD_NAV_RETURN_TO_LAUNCH) or disarms (MAV_CMD_COMPONENT_ARM_DISARM
  param1 0, MAV_CMD_DO_FLIGHTTERMINATION) is passed on and is a link event
  ``EventKind.OUTSIDE_COMMAND`` for each vehicle it goes to, detail ``"MAV_CMD_NAV_LAND
  from udpout:127.0.0.1:14550"`` (a resend of the same command within ``EVENT_REPEAT_S``
  is not a second event).

Signing: frames are passed as they are, never re-signed; with a signing key on the
vehicles the outside GCS needs the key itself. Give it a system id other than the ground
station's (``LinkConfig.system_id``, 255): vehicles tell ground stations apart by it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from .autopilots import ARDUPILOT, FAMILIES
from .codec import Codec, MAVLinkMessage
from .commands import LinkError
from .gcs import MAX_NETWORKS, EventKind, GroundStation
from .transports import Connection, Peer, TcpServerConnection, open_connection
from .urls import ConnectionURL, Scheme, URLError, parse_url, parse_urls

__all__ = [
    "BACKLOG_BYTES",
    "Forwarder",
    "Out",
    "OutURL",
    "add_out_argument",
    "outside_command",
    "parse_outs",
    "start_forwarding",
]

BACKLOG_BYTES = 1 << 20
"""An ``--out`` with more than this queued (a slow TCP reader) skips datagrams."""
EVENT_REPEAT_S = 1.0
"""s of mission time: the same outside command to the same vehicle again within this is a
resend (QGroundControl retries until acknowledged), not a second event."""

SETPOINT_IDS = frozenset(
    (
        mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT,
        mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
    )
)
_HEARTBEAT = mav.MAVLINK_MSG_ID_HEARTBEAT
_COMMANDS = frozenset((mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_COMMAND_INT))
_MODE_COMMANDS = {
    mav.MAV_CMD_DO_SET_MODE: "MAV_CMD_DO_SET_MODE",
    mav.MAV_CMD_NAV_LAND: "MAV_CMD_NAV_LAND",
    mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: "MAV_CMD_NAV_RETURN_TO_LAUNCH",
}
OUT_HELP = (
    "forward MAVLink to/from another ground station (repeatable), as MAVProxy's --out: "
    "udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or a serial "
    "device; URL@N forwards network N (default 0). E.g. --out udpout:127.0.0.1:14550 "
    "for QGroundControl"
)


# ==================================================================== URLs
@dataclass(frozen=True, slots=True)
class OutURL:
    """One ``--out`` connection and the network (system id space) it serves."""

    url: ConnectionURL
    network: int = 0
    listen: bool = False
    """``tcpin``: listen for TCP clients (``url`` then holds the address as ``tcp``)."""

    def __str__(self) -> str:
        text = f"tcpin:{self.url.host}:{self.url.port}" if self.listen else str(self.url)
        return f"{text}@{self.network}" if self.network else text


_NET_RE = re.compile(r"^(.*)@(\d+)$")


def parse_outs(specs: str | Sequence[str]) -> list[OutURL]:
    """``--out`` values -> connections. Each value is ``URL[@NETWORK]`` (a comma list or
    a port range names several, all of that network). Raises ValueError, one line naming
    the value."""
    out: list[OutURL] = []
    for spec in [specs] if isinstance(specs, str) else list(specs):
        if isinstance(spec, OutURL):
            out.append(spec)
            continue
        text = str(spec).strip()
        network = 0
        m = _NET_RE.match(text)
        if m:
            text, network = m.group(1), int(m.group(2))
            if network >= MAX_NETWORKS:
                raise ValueError(
                    f"bad --out {spec!r}: network {network} is outside 0-{MAX_NETWORKS - 1}"
                )
        try:
            pieces = [p.strip() for p in text.split(",")]
            plain = [p for p in pieces if not p.startswith("tcpin:")]
            for p in pieces:
                if p.startswith("tcpin:"):
                    # spelled as udpin (an empty host is every address, port 0 any)
                    for u in parse_url("udpin:" + p[len("tcpin:") :]):
                        tcp = ConnectionURL(Scheme.TCP, u.host, u.port)
                        out.append(OutURL(tcp, network, listen=True))
            if plain or not pieces:
                out.extend(OutURL(u, network) for u in parse_urls(",".join(plain)))
        except URLError as exc:
            raise ValueError(f"bad --out {spec!r}: {exc.reason}") from None
    if not out:
        raise ValueError("no --out named")
    return out


def add_out_argument(parser: argparse.ArgumentParser) -> None:
    """Add the repeatable ``--out URL`` (``args.out``: a list of strings, [] when absent)."""
    parser.add_argument("--out", action="append", default=[], metavar="URL", help=OUT_HELP)


# ==================================================================== what a command is
def outside_command(m: MAVLinkMessage) -> str | None:
    """The name of a command that changes a vehicle's mode or disarms it
    (``"MAV_CMD_NAV_LAND"``, ``"SET_MODE"``, ...), or None for anything else."""
    msgid = m._header.msgId if hasattr(m, "_header") else m.id
    if msgid == mav.MAVLINK_MSG_ID_SET_MODE:
        return "SET_MODE"
    if msgid not in _COMMANDS:
        return None
    cmd = m.command
    name = _MODE_COMMANDS.get(cmd)
    if name is not None:
        return name
    if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 0:
        return "MAV_CMD_COMPONENT_ARM_DISARM (disarm)"
    if cmd == mav.MAV_CMD_DO_FLIGHTTERMINATION and m.param1 > 0.5:
        return "MAV_CMD_DO_FLIGHTTERMINATION"
    return None


def _is_stream_request(m: MAVLinkMessage) -> bool:
    msgid = m._header.msgId
    if msgid == mav.MAVLINK_MSG_ID_REQUEST_DATA_STREAM:
        return True
    return msgid in _COMMANDS and m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL


# ==================================================================== one --out
@dataclass(eq=False)
class Out:
    """One ``--out``: its connection and counters (plain ints, for a summary)."""

    target: OutURL
    conn: Connection | None = None
    datagrams_out: int = 0
    """Datagrams (runs of frames) from vehicles written to it (once per far end)."""
    bytes_out: int = 0
    frames_in: int = 0
    """Frames decoded from it."""
    routed: int = 0
    """Frames from it written to vehicles' routes (a broadcast counts once per route)."""
    dropped_setpoints: int = 0
    """Its setpoints not passed on: the vehicle was streamed to by the ground station."""
    dropped_stream_requests: int = 0
    """Its telemetry-rate requests not passed on (``keep_stream_rates``)."""
    unroutable: int = 0
    """Its frames addressed to no vehicle heard on its network."""
    dropped_backlog: int = 0
    """Datagrams not written to it because its backlog passed BACKLOG_BYTES."""
    commands: int = 0
    """Outside commands (mode changes, disarms) passed on, resends included."""
    our_system_id: int = 0
    """Its frames sent with the ground station's own system id (QGroundControl's default
    is 255 too): vehicles cannot tell the two apart, e.g. for their GCS failsafe."""
    last_command: str = ""
    _events: dict[tuple[int, str], float] = field(default_factory=dict, repr=False)

    @property
    def name(self) -> str:
        return str(self.target)

    @property
    def network(self) -> int:
        return self.target.network

    @property
    def send_errors(self) -> int:
        return self.conn.send_errors if self.conn is not None else 0

    @property
    def peers(self) -> int:
        """Far ends now: 1 for udpout/tcp/serial, the clients heard on udpin/tcpin."""
        return len(self.conn.peers) if self.conn is not None else 0

    def stats(self) -> dict[str, Any]:
        return {
            "url": self.name,
            "network": self.network,
            "peers": self.peers,
            "datagrams_out": self.datagrams_out,
            "bytes_out": self.bytes_out,
            "frames_in": self.frames_in,
            "routed": self.routed,
            "dropped_setpoints": self.dropped_setpoints,
            "dropped_stream_requests": self.dropped_stream_requests,
            "unroutable": self.unroutable,
            "dropped_backlog": self.dropped_backlog,
            "send_errors": self.send_errors,
            "commands": self.commands,
            "our_system_id": self.our_system_id,
        }

    def describe(self) -> str:
        s = (
            f"--out {self.name}: {self.datagrams_out} datagrams out, {self.frames_in} frames in, "
            f"{self.routed} to vehicles"
        )
        dropped = [
            f"{n} {what}"
            for n, what in (
                (self.dropped_setpoints, "setpoints dropped (ours have priority)"),
                (self.dropped_stream_requests, "stream-rate requests dropped"),
                (self.unroutable, "to no vehicle"),
                (self.dropped_backlog, "skipped (slow reader)"),
                (self.send_errors, "send errors"),
                (self.commands, "mode/disarm commands"),
                (self.our_system_id, "frames with our own system id (give it another)"),
            )
            if n
        ]
        return s + (f"; {', '.join(dropped)}" if dropped else "")


# ==================================================================== the forwarder
class Forwarder:
    """The swarm's MAVLink to and from other ground stations; see the module doc.

    ``await Forwarder(gcs, outs).open()`` on an entered ground station: the connections
    close with it (or with ``close()``); ``async with Forwarder(gcs, outs):`` for a block.
    URLs are checked in the constructor (ValueError, one line)."""

    def __init__(
        self,
        gcs: GroundStation,
        outs: str | Sequence[str] | Sequence[OutURL],
        *,
        keep_stream_rates: bool = True,
    ) -> None:
        self.gcs = gcs
        self.outs: list[Out] = [Out(u) for u in parse_outs(outs)]
        self.keep_stream_rates = keep_stream_rates
        self._by_network: dict[int, list[Out]] = {}
        for o in self.outs:
            self._by_network.setdefault(o.network, []).append(o)
        self._opened = False
        self._closed = False

    # ---------------------------------------------------------------- lifecycle
    async def open(self) -> Forwarder:
        """Open every ``--out`` and start forwarding. Raises ValueError naming an
        ``--out`` that cannot be opened or whose network the ground station has not."""
        gcs = self.gcs
        if gcs._tg is None:
            raise RuntimeError("open the ground station first (async with GroundStation...)")
        if self._opened:
            return self
        networks = {n for n, _ in gcs.urls} | {c.network for c in gcs.connections} | {0}
        for o in self.outs:
            if o.network not in networks:
                have = ", ".join(str(n) for n in sorted(networks))
                raise ValueError(
                    f"--out {o.name}: the ground station has no network {o.network} ({have})"
                )
        try:
            for o in self.outs:
                o.conn = self._connection(o)
                try:
                    await o.conn.open()
                except (LinkError, OSError) as exc:
                    raise ValueError(f"--out {o.name}: cannot open: {exc}") from None
                if o.conn.needs_runner:
                    gcs._spawn(o.conn.run())
        except BaseException:
            self.close()
            raise
        self._opened = True
        gcs.add_inbound_tap(self._to_outside)
        gcs._spawn(self._close_with_ground_station())
        return self

    def _connection(self, o: Out) -> Connection:
        cfg = self.gcs.config
        codec = Codec(cfg.system_id, cfg.component_id)  # decodes only: frames go as they came
        sink = partial(self._from_outside, o)
        if o.target.listen:
            return TcpServerConnection(o.target.url, codec, sink)
        return open_connection(o.target.url, codec, sink)

    async def _close_with_ground_station(self) -> None:
        try:
            await asyncio.get_running_loop().create_future()  # until the gcs cancels us
        finally:
            self.close()

    def close(self) -> None:
        """Stop forwarding and close every ``--out`` (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.gcs.remove_inbound_tap(self._to_outside)
        for o in self.outs:
            if o.conn is not None:
                with contextlib.suppress(Exception):
                    o.conn.close()

    async def __aenter__(self) -> Forwarder:
        return await self.open()

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- vehicles -> outside
    def _to_outside(self, data: bytes, network: int) -> None:
        """Every datagram from a vehicle's network, as received: the hot path."""
        outs = self._by_network.get(network)
        if outs is None:
            return
        n = len(data)
        for o in outs:
            conn = o.conn
            if conn is None or conn.closed:
                continue
            if conn.backlog > BACKLOG_BYTES:
                o.dropped_backlog += 1
                continue
            for peer in conn.peers.values():
                conn.write(data, peer.addr)
                o.datagrams_out += 1
                o.bytes_out += n

    # ---------------------------------------------------------------- outside -> vehicles
    def _from_outside(self, o: Out, _peer: Peer, msgs: list[MAVLinkMessage]) -> None:
        gcs = self.gcs
        routes = gcs.routes
        base = o.network << 8
        ours = gcs.config.system_id
        for m in msgs:
            o.frames_in += 1
            h = m._header
            if h.srcSystem == ours:
                o.our_system_id += 1
            msgid = h.msgId
            target = 0 if msgid == _HEARTBEAT else getattr(m, "target_system", 0)
            if target:
                vid = base | target
                if vid not in routes:
                    o.unroutable += 1
                    continue
                vids = [vid]
            else:
                vids = [v for v in routes if v >> 8 == o.network]
                if not vids:
                    continue
            if self.keep_stream_rates and _is_stream_request(m):
                o.dropped_stream_requests += len(vids)
                continue
            if msgid in SETPOINT_IDS:
                within = self._streaming_window()
                kept = [v for v in vids if not gcs.setpoints.streaming(v, within)]
                o.dropped_setpoints += len(vids) - len(kept)
                vids = kept
            what = outside_command(m) if msgid not in SETPOINT_IDS else None
            frame = m.get_msgbuf()
            sent: set[int] = set()
            blocked = set()
            if msgid in SETPOINT_IDS and not target:
                # a broadcast setpoint must not reach a streamed vehicle behind a shared route
                blocked = {id(routes[v]) for v in routes if v >> 8 == o.network and v not in vids}
            for v in vids:
                peer = routes[v]
                if id(peer) in sent or id(peer) in blocked:
                    continue
                sent.add(id(peer))
                peer.conn.write(frame, peer.addr)
                o.routed += 1
            if what is not None:
                o.commands += 1
                self._tell(o, m, what, vids)

    def _streaming_window(self) -> float:
        # the keep-alive resends within the family's limit while a vehicle is streamed
        return 2.0 * max(f.setpoint_keepalive_s for f in (ARDUPILOT, *FAMILIES.values())) + 1.0

    def _tell(self, o: Out, m: MAVLinkMessage, what: str, vids: list[int]) -> None:
        gcs = self.gcs
        now = gcs.now()
        for v in vids:
            detail = f"{what}{self._mode_of(m, v)} from {o.name}"
            key = (v, detail)
            last = o._events.get(key)
            o._events[key] = now
            if last is not None and now - last < EVENT_REPEAT_S:
                continue
            o.last_command = detail
            gcs._emit(EventKind.OUTSIDE_COMMAND, v, now, detail)

    def _mode_of(self, m: MAVLinkMessage, vid: int) -> str:
        """`` LAND`` for a mode change to a mode the vehicle's family knows, else ''."""
        try:
            family = self.gcs.family(vid)
            msgid = m._header.msgId
            if msgid == mav.MAVLINK_MSG_ID_SET_MODE:
                mode = family.decode_mode(int(m.custom_mode))
            elif m.command == mav.MAV_CMD_DO_SET_MODE:
                mode = next(
                    (
                        md
                        for md in family.modes
                        if family.mode_command_params(md)[1:] == (float(m.param2), float(m.param3))
                    ),
                    None,
                ) or next(
                    (
                        md
                        for md in family.modes
                        if family.mode_command_params(md)[1] == float(m.param2)
                    ),
                    None,
                )
            else:
                return ""
        except Exception:  # an unknown vehicle or family: the command's name says enough
            return ""
        return f" {mode.name}" if mode is not None else ""

    # ---------------------------------------------------------------- counters
    def stats(self) -> list[dict[str, Any]]:
        """Per ``--out``: its counters (for a flight summary)."""
        return [o.stats() for o in self.outs]

    def totals(self) -> dict[str, int]:
        keys = [k for k, v in self.outs[0].stats().items() if isinstance(v, int) and k != "network"]
        return {k: sum(o.stats()[k] for o in self.outs) for k in keys}

    def describe(self) -> str:
        """One line per ``--out`` for the operator."""
        return "\n".join(o.describe() for o in self.outs)

    def local_addresses(self) -> list[Any]:
        """Each ``--out``'s bound address (a udpin/tcpin opened on port 0)."""
        return [o.conn.local_address if o.conn is not None else None for o in self.outs]


async def start_forwarding(
    gcs: GroundStation, outs: str | Sequence[str], **kw: Any
) -> Forwarder | None:
    """Start forwarding on an entered ground station (None when ``outs`` is empty): the
    one call ``fly --out`` and ``tui --out`` make. Closed with the ground station."""
    if not outs:
        return None
    return await Forwarder(gcs, outs, **kw).open()
