"""Hosts N simulated vehicles behind MAVLink over UDP or TCP, and owns the simulation clock.

One process, one thread, one ``select.epoll`` loop:

* **Links.** :class:`VehiclePorts` gives every vehicle its own UDP socket on
  ``host:base_port + i`` (a ground station reaches it with pymavlink's
  ``udpout:host:port``; the vehicle answers whoever wrote to it last; with a signing
  key, a datagram moves the answers elsewhere only if one of its frames passes the key,
  so an unsigned flood from another address cannot take the telemetry away).
  :class:`SharedPort` puts all vehicles behind one socket (``--gcs udpout:`` or
  ``udpin:``), told apart by system id as on a real telemetry network; inbound
  messages are routed by ``target_system`` (0 or none: every vehicle) in
  :class:`SystemIdLink`, which :class:`sitl.radio.SerialLink` (every vehicle on one
  serial line, ``--serial-pty``) shares.
  :class:`TcpVehiclePorts` (``--tcp``) is ArduPilot SITL's way: vehicle i
  listens on TCP ``host:base_port + i`` for one client at a time (pymavlink's
  ``tcp:host:port``); a new client replaces the old one, and after a client
  leaves the vehicle waits for the next. Listening and client sockets are all
  non-blocking and in the same epoll; the link registers clients as they come.
* **Decoding.** Each datagram is parsed on its own by a pymavlink parser
  (``parse_buffer``; a frame cut off at the end of a datagram is counted and
  dropped, never glued to the next datagram); bad frames, foreign or unknown
  messages are counted and ignored. A signed frame is decoded without the key
  and checked by ``Fleet.handle`` (:mod:`sitl.signing`). TCP is a byte stream
  instead: each client has one parser that keeps its buffer between reads
  (:func:`parse_stream`), so a frame split across reads is reassembled. A socket
  is read at most ``MAX_BURST`` times per round, so a flood on one vehicle cannot
  starve the others or the clock.
* **Field conditions.** With ``Link.impair`` set (``--loss``, ``--latency-ms``, ...:
  :mod:`sitl.impair`), each datagram in and out passes its vehicle's impaired channel
  for its direction; what is not due at once waits in that direction's heap and is
  handled (in) or sent (out) at the first tick at or after its due time
  (:meth:`Link.tick`). Without it nothing on the path changes. A vehicle whose link is
  down (``Fleet.set_link``, ``--faults``) is cut in the Fleet, the same for every link:
  its outbox stays empty and ``Fleet.handle`` drops what comes in; a datagram of it still
  in an impaired heap when its link goes down is lost too.
* **Clock.** Simulated time advances in ticks of ``tick_s`` (10 ms: four 400 Hz
  physics steps), against an absolute wall-clock deadline ``t0 + k tick_s /
  speedup`` that does not drift. Each tick: queued guided targets become
  setpoints, the world steps, the vehicles' mode logic runs, due telemetry is
  encoded, and every vehicle's outbox goes out as one datagram (more if it is
  long), or one TCP write; then the ``after_tick`` hooks run (the truth log).
  If the process cannot keep up it runs as fast as it can; after ``max_lag_s``
  behind it stops trying to catch up (simulated time then runs slower than asked;
  :class:`Stats` says by how much).

Why epoll and not asyncio: with a thousand sockets, asyncio's datagram
transports cost a callback, a handle object and a single ``recvfrom`` per
readiness event and per loop iteration, plus a transport ``sendto`` per frame;
here one ``poll`` returns every ready socket, each is drained in a tight loop,
and a vehicle's frames of a tick share one ``sendto``. There is nothing else to
schedule: everything happens in this loop, in order, so there is no task to
leak and shutdown is closing the sockets.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.impair import Impairment
from sitl.vehicle import Fleet

MAX_DATAGRAM = 1400
"""bytes: outbound datagrams are filled with whole frames up to this size."""
MAX_BURST = 64
"""Datagrams read from one socket per poll round."""
RECV_SIZE = 65535
SOCKET_BUFFER = 1 << 20
TCP_BACKLOG = 4
"""Connections a vehicle's listening socket queues (the newest one accepted wins)."""
MAX_TCP_PENDING = 1 << 20
"""bytes: written to a TCP client that does not read; past it, whole new frames are dropped."""


class LinkError(OSError):
    """A socket could not be opened (port in use, bad address)."""


def _parser() -> mavlink.MAVLink:
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    return p


def parse_datagram(parser: mavlink.MAVLink, data: bytes) -> tuple[list, int]:
    """One datagram -> (decoded messages, number of bad or truncated frames).

    The parser starts clean for each datagram: MAVLink over UDP puts whole frames
    in a datagram, so leftover bytes are a truncated frame, not the start of one.
    """
    _reset(parser)
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:  # the parser must never take the process down
        return [], 1
    good = [m for m in msgs if not isinstance(m, mavlink.MAVLink_bad_data)]
    bad = len(msgs) - len(good)
    if parser.buf_len() > 0:
        bad += 1
    return good, bad


def parse_stream(parser: mavlink.MAVLink, data: bytes) -> tuple[list, int]:
    """The next bytes of a stream (TCP) -> (decoded messages, number of bad frames).

    Unlike :func:`parse_datagram` the parser keeps what it holds: the start of a
    frame waits in its buffer for the rest, whatever the read boundaries.
    """
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:  # the parser must never take the process down: resynchronise
        _reset(parser)
        return [], 1
    good = [m for m in msgs if not isinstance(m, mavlink.MAVLink_bad_data)]
    return good, len(msgs) - len(good)


def _reset(parser: mavlink.MAVLink) -> None:
    """Empty a parser's buffer, as a fresh one."""
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False


_reported: set[str] = set()


def _handle(fleet: Fleet, i: int, msg) -> None:
    """``fleet.handle`` that cannot take the server down: a handler that raises is a bug,
    reported once per message type on stderr, and the message is counted as bad."""
    try:
        fleet.handle(i, msg)
    except Exception as exc:  # pragma: no cover - only a bug gets here
        fleet.counters["rx_bad"][i] += 1
        kind = msg.get_type()
        if kind not in _reported:
            _reported.add(kind)
            print(
                f"sitl: vehicle row {i}: {kind} raised {type(exc).__name__}: {exc}", file=sys.stderr
            )


def _pack(frames: list[bytes]) -> list[bytes]:
    """Whole frames -> datagrams of at most MAX_DATAGRAM bytes (a longer frame alone)."""
    out, cur, size = [], [], 0
    for fr in frames:
        if cur and size + len(fr) > MAX_DATAGRAM:
            out.append(b"".join(cur))
            cur, size = [], 0
        cur.append(fr)
        size += len(fr)
    if cur:
        out.append(b"".join(cur))
    return out


def _udp_socket(host: str, port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
        s.bind((host, port))
    except OSError as exc:
        s.close()
        raise LinkError(exc.errno, f"cannot listen on {host}:{port}: {exc.strerror}") from None
    s.setblocking(False)
    return s


def _tcp_listener(host: str, port: int) -> socket.socket:
    """A non-blocking TCP socket listening on host:port (LinkError if it cannot)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # restart on the same port
        s.bind((host, port))
        s.listen(TCP_BACKLOG)
    except OSError as exc:
        s.close()
        raise LinkError(exc.errno, f"cannot listen on {host}:{port}: {exc.strerror}") from None
    s.setblocking(False)
    return s


@dataclass
class LinkStats:
    datagrams_in: int = 0
    """Datagrams received (TCP: reads)."""
    datagrams_out: int = 0
    """Datagrams sent (TCP: writes)."""
    bytes_in: int = 0
    bytes_out: int = 0
    send_errors: int = 0
    misaddressed: int = 0
    """Messages on the shared link for a system id no vehicle has."""
    connections: int = 0
    """TCP clients accepted."""
    dropped_frames: int = 0
    """TCP frames not sent because the client had MAX_TCP_PENDING bytes unread."""


class Link:
    """What the server needs of a transport.

    With :attr:`impair` set (``--loss``, ``--latency-ms``, ... : :mod:`sitl.impair`),
    every datagram in and out goes through its vehicle's impaired channel: what is due
    at once is handled or sent at once, the rest waits in the impairment's heaps until
    the first tick at or after its due time (:meth:`tick`). The impairment works on
    payloads it does not look into; each link gives its own to :meth:`_deliver` (in)
    and :meth:`_emit` (out).
    """

    stats: LinkStats
    fleet: Fleet
    kind = "udp"
    """The transport, for the start-up and summary lines."""
    impair: Impairment | None = None
    """The field conditions of every vehicle's link; None: perfect links."""

    def filenos(self) -> list[int]:
        """The sockets to poll from the start."""
        raise NotImplementedError

    def attach(self, poller: select.epoll | None) -> None:
        """The server's epoll while it runs (None after): a link whose sockets come and go
        (TCP clients) registers them there. Others need nothing."""

    def read(self, fd: int) -> None:
        """Drain up to MAX_BURST datagrams of socket ``fd`` into the fleet."""
        raise NotImplementedError

    def flush(self) -> None:
        """Send every vehicle's waiting frames."""
        raise NotImplementedError

    def tick(self, now: float) -> None:
        """The server's tick at simulated time ``now``: the impaired inbound datagrams now
        due are handled, every vehicle's waiting frames sent, then the impaired outbound
        datagrams now due go out."""
        imp = self.impair
        if imp is None:
            self.flush()
            return
        for row, payload in imp.up.due(now):
            self._deliver(row, payload)  # Fleet.handle drops it if the link is down now
        self.flush()
        outbox = self.fleet.outbox
        for row, payload in imp.down.due(now):
            if not outbox[row].muted:  # sent before the link went down: lost in the air
                self._emit(row, payload)

    def _submit_up(self, row: int, payload, nbytes: int) -> int:
        """An inbound payload of vehicle ``row`` offered to its impaired channel now: how
        many copies arrive at once (the rest wait in the heap). None while its link is
        down (``Fleet.set_link``): sent into the cut, it is lost even if it would arrive
        after the link is back."""
        if row in self.fleet.deaf:
            return 0
        return self.impair.up.submit(self.fleet.world.time_s, row, payload, nbytes)

    def _deliver(self, row: int, payload) -> None:
        """An impaired inbound payload of vehicle ``row`` arrives (links with impairments)."""
        raise NotImplementedError

    def _emit(self, row: int, payload) -> None:
        """An impaired outbound payload of vehicle ``row`` goes out (links with impairments)."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def describe(self, i: int) -> str:
        """How a ground station reaches vehicle i, for the start-up lines."""
        raise NotImplementedError

    def _sendto(self, sock: socket.socket, data: bytes, peer: tuple[str, int]) -> None:
        try:
            sock.sendto(data, peer)
        except OSError:  # buffer full, ICMP port unreachable from a gone client, ...
            self.stats.send_errors += 1
            return
        self.stats.datagrams_out += 1
        self.stats.bytes_out += len(data)


class VehiclePorts(Link):
    """One UDP socket per vehicle on ``host:base_port + i``; replies go to the last sender
    (of a verified frame, for a vehicle with a signing key that has a peer already)."""

    def __init__(self, fleet: Fleet, host: str, base_port: int) -> None:
        self.fleet = fleet
        self.host = host
        self.base_port = base_port
        self.stats = LinkStats()
        self.socks: list[socket.socket] = []
        try:
            for i in range(fleet.n):
                self.socks.append(_udp_socket(host, base_port + i))
        except LinkError:
            self.close()
            raise
        self.row_of_fd = {s.fileno(): i for i, s in enumerate(self.socks)}
        self.peer: list[tuple[str, int] | None] = [None] * fleet.n
        self.parsers = [_parser() for _ in range(fleet.n)]

    def filenos(self) -> list[int]:
        return list(self.row_of_fd)

    def describe(self, i: int) -> str:
        return f"udp {self.host}:{self.base_port + i}"

    def read(self, fd: int) -> None:
        i = self.row_of_fd[fd]
        sock, parser, fleet = self.socks[i], self.parsers[i], self.fleet
        stats = self.stats
        for _ in range(MAX_BURST):
            try:
                data, addr = sock.recvfrom(RECV_SIZE)
            except BlockingIOError:
                return
            except OSError:  # e.g. ECONNREFUSED queued by an earlier send
                continue
            stats.datagrams_in += 1
            stats.bytes_in += len(data)
            peer = self.peer[i]
            moved = None
            if peer != addr:
                if peer is not None and fleet.signing.keys[i] is not None:
                    moved = addr  # only if a frame in it passes the vehicle's key
                else:
                    self.peer[i] = addr
            if self.impair is not None:
                payload = (moved, data)
                for _ in range(self._submit_up(i, payload, len(data))):
                    self._deliver(i, payload)
                continue
            verified = fleet.signing.verified
            msgs, bad = parse_datagram(parser, data)
            if bad:
                fleet.counters["rx_bad"][i] += bad
            for m in msgs:
                _handle(fleet, i, m)
            if moved is not None and fleet.signing.verified != verified:
                self.peer[i] = moved

    def _deliver(self, row: int, payload: tuple[tuple[str, int] | None, bytes]) -> None:
        moved, data = payload
        fleet = self.fleet
        verified = fleet.signing.verified
        msgs, bad = parse_datagram(self.parsers[row], data)
        if bad:
            fleet.counters["rx_bad"][row] += bad
        for m in msgs:
            _handle(fleet, row, m)
        if moved is not None and fleet.signing.verified != verified:
            self.peer[row] = moved

    def flush(self) -> None:
        fleet = self.fleet
        imp = self.impair
        for i in fleet.dirty:
            box = fleet.outbox[i].frames
            peer = self.peer[i]
            if peer is not None:
                sock = self.socks[i]
                if imp is not None:
                    now = fleet.world.time_s
                    for d in box if len(box) == 1 else _pack(box):
                        for _ in range(imp.down.submit(now, i, d, len(d))):
                            self._sendto(sock, d, peer)
                elif len(box) == 1:
                    self._sendto(sock, box[0], peer)
                else:
                    for d in _pack(box):
                        self._sendto(sock, d, peer)
            box.clear()
        fleet.dirty.clear()

    def _emit(self, row: int, payload: bytes) -> None:
        peer = self.peer[row]
        if peer is not None:
            self._sendto(self.socks[row], payload, peer)

    def close(self) -> None:
        for s in self.socks:
            s.close()
        self.socks = []


class TcpVehiclePorts(Link):
    """Vehicle i listens on TCP ``host:base_port + i`` for one client at a time.

    As ArduPilot SITL's serial0: a client that connects replaces the one before
    (which is closed); when the client leaves, the vehicle waits for the next,
    telemetry going nowhere meanwhile. Inbound bytes are a stream: each client
    gets its own parser, which keeps a partial frame until the rest arrives.
    Outbound frames of a tick go out in one write; what the socket does not
    take waits (at most MAX_TCP_PENDING bytes, then whole new frames are dropped,
    so the stream always stays made of whole frames) and is retried each flush.

    Impaired (:attr:`Link.impair`, built ``fifo``): a "datagram" is one read in and one
    tick's frames out; a stream keeps its order, so jitter delays but never reorders,
    and a chunk still due for a client that has since been replaced is dropped.
    """

    kind = "tcp"

    def __init__(self, fleet: Fleet, host: str, base_port: int) -> None:
        self.fleet = fleet
        self.host = host
        self.base_port = base_port
        self.stats = LinkStats()
        self.clients: list[socket.socket | None] = [None] * fleet.n
        self.row_of_client: dict[int, int] = {}
        self.parsers: list[mavlink.MAVLink | None] = [None] * fleet.n
        self.pending = [bytearray() for _ in range(fleet.n)]
        """Per vehicle: bytes of whole frames its client has not taken yet."""
        self.backlog: set[int] = set()
        """Rows with pending bytes."""
        self.generation = [0] * fleet.n
        """Per vehicle: clients accepted so far (an impaired chunk belongs to one)."""
        self.poller: select.epoll | None = None
        self.listeners: list[socket.socket] = []
        try:
            for i in range(fleet.n):
                self.listeners.append(_tcp_listener(host, base_port + i))
        except LinkError:
            self.close()
            raise
        self.row_of_listener = {s.fileno(): i for i, s in enumerate(self.listeners)}

    def filenos(self) -> list[int]:
        return list(self.row_of_listener)

    def attach(self, poller: select.epoll | None) -> None:
        self.poller = poller
        if poller is not None:
            for fd in self.row_of_client:
                poller.register(fd, select.EPOLLIN)

    def describe(self, i: int) -> str:
        return f"tcp {self.host}:{self.base_port + i}"

    def read(self, fd: int) -> None:
        i = self.row_of_listener.get(fd)
        if i is not None:
            self._accept(i)
            return
        i = self.row_of_client.get(fd)
        if i is not None:  # else a client dropped earlier in this poll round
            self._receive(i)

    def _accept(self, i: int) -> None:
        """Take the newest waiting connection of vehicle i; it replaces the current client."""
        conn = None
        for _ in range(TCP_BACKLOG):
            try:
                new, _addr = self.listeners[i].accept()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNABORTED: that one gave up while queued
                continue
            if conn is not None:
                conn.close()
            conn = new
        if conn is None:
            return
        self._drop(i)
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.clients[i] = conn
        self.row_of_client[conn.fileno()] = i
        self.parsers[i] = _parser()
        self.generation[i] += 1
        self.stats.connections += 1
        if self.poller is not None:
            self.poller.register(conn.fileno(), select.EPOLLIN)

    def _receive(self, i: int) -> None:
        """Read what vehicle i's client sent (at most MAX_BURST reads) into the fleet."""
        sock, parser, fleet, stats = self.clients[i], self.parsers[i], self.fleet, self.stats
        for _ in range(MAX_BURST):
            try:
                data = sock.recv(RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # reset by the peer
                self._drop(i)
                return
            if not data:  # the client closed its end
                self._drop(i)
                return
            stats.datagrams_in += 1
            stats.bytes_in += len(data)
            if self.impair is not None:
                chunk = (self.generation[i], data)
                for _ in range(self._submit_up(i, chunk, len(data))):
                    self._deliver(i, chunk)
                continue
            msgs, bad = parse_stream(parser, data)
            if bad:
                fleet.counters["rx_bad"][i] += bad
            for m in msgs:
                _handle(fleet, i, m)

    def _deliver(self, row: int, payload: tuple[int, bytes]) -> None:
        generation, data = payload
        parser = self.parsers[row]
        if parser is None or generation != self.generation[row]:
            return  # that client is gone
        msgs, bad = parse_stream(parser, data)
        if bad:
            self.fleet.counters["rx_bad"][row] += bad
        for m in msgs:
            _handle(self.fleet, row, m)

    def _drop(self, i: int) -> None:
        """Close vehicle i's client, if it has one; the vehicle waits for the next."""
        sock = self.clients[i]
        if sock is None:
            return
        fd = sock.fileno()
        if self.poller is not None:
            with contextlib.suppress(OSError, ValueError):
                self.poller.unregister(fd)
        self.row_of_client.pop(fd, None)
        sock.close()
        self.clients[i] = None
        self.parsers[i] = None
        self.pending[i].clear()
        self.backlog.discard(i)

    def flush(self) -> None:
        fleet = self.fleet
        imp = self.impair
        for i in fleet.dirty:
            box = fleet.outbox[i].frames
            if self.clients[i] is not None:
                if imp is None:
                    self._queue(i, box)
                else:
                    chunk = (self.generation[i], tuple(box))
                    size = sum(len(fr) for fr in box)
                    for _ in range(imp.down.submit(fleet.world.time_s, i, chunk, size)):
                        self._queue(i, box)
            box.clear()
        fleet.dirty.clear()
        for i in list(self.backlog):
            self._write(i)

    def _emit(self, row: int, payload: tuple[int, tuple[bytes, ...]]) -> None:
        generation, frames = payload
        if self.clients[row] is None or generation != self.generation[row]:
            return  # that client is gone
        self._queue(row, frames)
        if row in self.backlog:
            self._write(row)

    def _queue(self, i: int, frames: list[bytes]) -> None:
        """Append whole frames to vehicle i's pending bytes, while they fit."""
        buf = self.pending[i]
        for fr in frames:
            if len(buf) + len(fr) > MAX_TCP_PENDING:
                self.stats.dropped_frames += 1
            else:
                buf += fr
        if buf:
            self.backlog.add(i)

    def _write(self, i: int) -> None:
        """Send as much of vehicle i's pending bytes as its socket takes."""
        sock, buf = self.clients[i], self.pending[i]
        try:
            sent = sock.send(buf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # the client is gone (EPIPE, ECONNRESET)
            self.stats.send_errors += 1
            self._drop(i)
            return
        self.stats.datagrams_out += 1
        self.stats.bytes_out += sent
        del buf[:sent]
        if not buf:
            self.backlog.discard(i)

    def close(self) -> None:
        for i in range(len(self.clients)):
            self._drop(i)
        for s in self.listeners:
            s.close()
        self.listeners = []


class SystemIdLink(Link):
    """A link that carries every vehicle at once, told apart by system id (:class:`SharedPort`
    over UDP, :class:`sitl.radio.SerialLink` over a serial line): an inbound message goes
    to the vehicle its ``target_system`` names (0 or none: every vehicle; an unknown id is
    counted ``misaddressed``). Impaired (:attr:`Link.impair`), every vehicle still has its
    own channel, as behind its own radio: the messages for a vehicle are offered to its
    inbound channel together."""

    row_of_sysid: dict[int, int]

    def _index_sysids(self) -> None:
        """The row of every system id (ValueError if two vehicles share one)."""
        self.row_of_sysid = {s: i for i, s in enumerate(self.fleet.sysids)}
        if len(self.row_of_sysid) != self.fleet.n:
            raise ValueError("vehicles sharing one link need distinct system ids")

    def _route(self, m) -> None:
        fleet = self.fleet
        target = getattr(m, "target_system", None)
        if target:
            i = self.row_of_sysid.get(target)
            if i is None:
                self.stats.misaddressed += 1
            else:
                _handle(fleet, i, m)
        elif m.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT and not fleet.signing.active:
            # every vehicle at once; with signing, each vehicle checks it (the loop below)
            fleet.heartbeat_from(m.get_srcSystem())
            rx = fleet.counters["rx_messages"]
            rx += 1
            if fleet.deaf:  # a vehicle whose link is down never got it
                rx[list(fleet.deaf)] -= 1
        else:
            for i in range(fleet.n):
                _handle(fleet, i, m)

    def _route_impaired(self, msgs: list, nbytes: int, moved: tuple[str, int] | None) -> None:
        """Messages (of ``nbytes`` on the wire; from ``moved``, the reply address if a frame
        passes the signing check, or None), grouped by the vehicle they are for, each group
        offered to that vehicle's inbound channel."""
        fleet = self.fleet
        groups: dict[int, list] = {}
        for m in msgs:
            target = getattr(m, "target_system", None)
            if target:
                i = self.row_of_sysid.get(target)
                if i is None:
                    self.stats.misaddressed += 1
                else:
                    groups.setdefault(i, []).append(m)
            else:
                for i in range(fleet.n):
                    groups.setdefault(i, []).append(m)
        for i, group in groups.items():
            payload = (moved, tuple(group))
            for _ in range(self._submit_up(i, payload, nbytes)):
                self._deliver(i, payload)

    def _deliver(self, row: int, payload: tuple) -> None:
        moved, msgs = payload
        verified = self.fleet.signing.verified
        for m in msgs:
            _handle(self.fleet, row, m)
        if moved is not None and self.fleet.signing.verified != verified:
            self._moved_to(moved)

    def _moved_to(self, addr: tuple[str, int]) -> None:
        """A frame from ``addr`` passed a vehicle's key: answers go there now (UDP)."""


class SharedPort(SystemIdLink):
    """Every vehicle behind one UDP socket, routed by system id.

    ``udpout:HOST:PORT``: send everything to that address (the GCS listens there).
    ``udpin:HOST:PORT``: listen there; send to whoever wrote last (with signing on, the last
    to send a frame that passed a vehicle's key, once there is a peer).

    Impaired (:attr:`Link.impair`), every vehicle still has its own link, as behind its
    own radio: each tick's frames are packed into datagrams per vehicle, and an inbound
    datagram reaches each vehicle it addresses (every vehicle, for a broadcast) through
    that vehicle's channel, as the messages for it.
    """

    def __init__(self, fleet: Fleet, url: str) -> None:
        kind, host, port = parse_udp_url(url)
        self.fleet = fleet
        self.url = url
        self.stats = LinkStats()
        if kind == "udpin":
            self.sock = _udp_socket(host, port)
            self.peer: tuple[str, int] | None = None
        else:
            self.sock = _udp_socket("0.0.0.0", 0)
            self.peer = (host, port)
        self.kind = kind
        self.parser = _parser()
        self._index_sysids()
        self._all = np.arange(fleet.n)

    def filenos(self) -> list[int]:
        return [self.sock.fileno()]

    def describe(self, i: int) -> str:
        return f"gcs {self.url}"

    def read(self, fd: int) -> None:
        fleet, stats = self.fleet, self.stats
        for _ in range(MAX_BURST):
            try:
                data, addr = self.sock.recvfrom(RECV_SIZE)
            except BlockingIOError:
                return
            except OSError:
                continue
            stats.datagrams_in += 1
            stats.bytes_in += len(data)
            moved = None
            if self.kind == "udpin" and self.peer != addr:
                if self.peer is not None and fleet.signing.active:
                    moved = addr  # only if a frame in it passes a vehicle's key
                else:
                    self.peer = addr
            msgs, bad = parse_datagram(self.parser, data)
            if bad:
                fleet.counters["rx_bad"][0] += bad
            if self.impair is not None:
                self._route_impaired(msgs, len(data), moved)
                continue
            verified = fleet.signing.verified
            for m in msgs:
                self._route(m)
            if moved is not None and fleet.signing.verified != verified:
                self.peer = moved

    def _moved_to(self, addr: tuple[str, int]) -> None:
        self.peer = addr

    def flush(self) -> None:
        fleet = self.fleet
        if not fleet.dirty:
            return
        if self.impair is not None:
            self._flush_impaired()
            return
        frames: list[bytes] = []
        for i in fleet.dirty:
            box = fleet.outbox[i].frames
            frames.extend(box)
            box.clear()
        fleet.dirty.clear()
        if self.peer is not None:
            for d in _pack(frames):
                self._sendto(self.sock, d, self.peer)

    def _flush_impaired(self) -> None:
        """Each vehicle's frames in datagrams of their own, through its outbound channel."""
        fleet, down, peer = self.fleet, self.impair.down, self.peer
        now = fleet.world.time_s
        for i in fleet.dirty:
            box = fleet.outbox[i].frames
            if peer is not None:
                for d in _pack(box):
                    for _ in range(down.submit(now, i, d, len(d))):
                        self._sendto(self.sock, d, peer)
            box.clear()
        fleet.dirty.clear()

    def _emit(self, row: int, payload: bytes) -> None:
        if self.peer is not None:
            self._sendto(self.sock, payload, self.peer)

    def close(self) -> None:
        self.sock.close()


def parse_udp_url(url: str) -> tuple[str, str, int]:
    """``udpin:HOST:PORT`` or ``udpout:HOST:PORT`` -> (kind, host, port); ValueError if not."""
    parts = url.split(":")
    if len(parts) != 3 or parts[0] not in ("udpin", "udpout"):
        raise ValueError(f"'{url}' is not udpin:HOST:PORT or udpout:HOST:PORT")
    kind, host, port_s = parts
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"'{url}': port '{port_s}' is not a number") from None
    if not (0 < port < 65536) or (kind == "udpout" and not host):
        raise ValueError(f"'{url}': bad host or port")
    return kind, host or "0.0.0.0", port


@dataclass
class Stats:
    """How the clock kept up."""

    wall_start: float = 0.0
    wall_s: float = 0.0
    sim_s: float = 0.0
    ticks: int = 0
    resyncs: int = 0
    """Times the loop fell more than max_lag_s behind and gave the backlog up."""
    cpu_s: float = 0.0
    history: list[tuple[float, float, float]] = field(default_factory=list)
    """(wall s, sim s, cpu s) samples, one per stats interval."""

    @property
    def ratio(self) -> float:
        """Achieved simulated / wall time."""
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0


class Server:
    """The loop: I/O on ``link``, the world and the fleet stepped on the simulated clock."""

    def __init__(
        self,
        fleet: Fleet,
        link: Link,
        *,
        speedup: float = 1.0,
        tick_s: float = 0.01,
        max_lag_s: float = 0.25,
        clock: Callable[[], float] = time.monotonic,
        cpu_clock: Callable[[], float] = time.process_time,
    ) -> None:
        if not speedup > 0:
            raise ValueError("speedup must be positive")
        world = fleet.world
        steps = round(tick_s / world.dt)
        if steps < 1 or abs(steps * world.dt - tick_s) > 1e-9:
            raise ValueError(f"tick {tick_s} s is not a whole number of {world.dt} s steps")
        self.fleet = fleet
        self.link = link
        self.speedup = speedup
        self.tick_s = tick_s
        self.steps_per_tick = steps
        self.max_lag_s = max_lag_s
        self.clock = clock
        self.cpu_clock = cpu_clock
        self.stats = Stats()
        self.after_tick: list[Callable[[float], object]] = []
        """Called with the simulated time after every tick (the --truth-log)."""

    def tick(self) -> None:
        """Advance simulated time by one tick and send what is due."""
        fleet = self.fleet
        fleet.guided.apply()
        fleet.world.step(self.steps_per_tick)
        now = fleet.world.time_s
        fleet.tick(self.tick_s)
        fleet.telemetry.tick(now)
        self.link.tick(now)
        for hook in self.after_tick:
            hook(now)

    def run(
        self,
        should_stop: Callable[[], bool],
        *,
        stats_every_s: float = 0.0,
        on_stats: Callable[[Stats], None] | None = None,
        wakeup_fds: Sequence[int] = (),
    ) -> Stats:
        """Serve until ``should_stop()`` is true; returns the clock statistics."""
        ep = select.epoll()
        try:
            for fd in self.link.filenos():
                ep.register(fd, select.EPOLLIN)
            for fd in wakeup_fds:
                ep.register(fd, select.EPOLLIN)
            self.link.attach(ep)
            return self._loop(ep, should_stop, stats_every_s, on_stats, set(wakeup_fds))
        finally:
            self.link.attach(None)
            ep.close()

    def _loop(self, ep, should_stop, stats_every_s, on_stats, wakeups) -> Stats:
        clock, link = self.clock, self.link
        wall_tick = self.tick_s / self.speedup
        st = self.stats
        st.wall_start = start = clock()
        cpu0 = self.cpu_clock()
        sim0 = self.fleet.world.time_s
        deadline = start
        next_stats = start + stats_every_s if stats_every_s > 0 else float("inf")
        while not should_stop():
            now = clock()
            try:
                events = ep.poll(max(0.0, deadline - now))
            except InterruptedError:  # pragma: no cover - PEP 475 retries for us
                events = []
            for fd, _ in events:
                if fd in wakeups:
                    _drain(fd)
                    continue
                link.read(fd)
            if events:
                link.flush()
            now = clock()
            if now < deadline:
                continue
            self.tick()
            st.ticks += 1
            deadline += wall_tick
            if now - deadline > self.max_lag_s:
                deadline = now
                st.resyncs += 1
                if st.resyncs == 1:
                    # said once: simulated time now runs slower than asked, and a ground
                    # station that follows it (swarmgcs fly) slows down with it
                    print(
                        f"sitl: warning: cannot hold x{self.speedup:g}: simulated time "
                        f"fell {self.max_lag_s:g} s behind and now runs as fast as it can",
                        file=sys.stderr,
                        flush=True,
                    )
            if now >= next_stats:
                self._sample(start, sim0, cpu0)
                if on_stats is not None:
                    on_stats(st)
                next_stats += stats_every_s
        self._sample(start, sim0, cpu0)
        return st

    def _sample(self, start: float, sim0: float, cpu0: float) -> None:
        st = self.stats
        st.wall_s = self.clock() - start
        st.sim_s = self.fleet.world.time_s - sim0
        st.cpu_s = self.cpu_clock() - cpu0
        st.history.append((st.wall_s, st.sim_s, st.cpu_s))


def _drain(fd: int) -> None:
    """Empty a non-blocking wake-up pipe (signal.set_wakeup_fd writes a byte per signal)."""
    try:
        while os.read(fd, 4096):
            pass
    except (BlockingIOError, InterruptedError):
        pass
