"""asyncio transports: UDP (udpin/udpout), TCP, serial (where pyserial is present).

A connection turns bytes from the operating system into messages with the shared codec
(datagrams one by one; streams through their own StreamParser) and hands them to the
ground station's sink together with the ``Peer`` they came from. A peer is one far end
(one address on a udpin port; the single far end of udpout, TCP and serial) and owns
the sequence number of the frames we send it. Nothing here blocks, and nothing here
knows what a message means.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import math
import os
import socket
from collections.abc import Callable
from typing import Any

from .codec import Codec, MAVLinkMessage, StreamParser
from .commands import LinkError
from .urls import ConnectionURL, Scheme

__all__ = [
    "Connection",
    "MemoryConnection",
    "Peer",
    "SerialConnection",
    "TcpConnection",
    "TcpServerConnection",
    "UdpConnection",
    "open_connection",
]

Sink = Callable[["Peer", list[MAVLinkMessage]], None]
"""Called with the peer and the messages of each datagram or stream chunk."""

SOCKET_BUFFER_BYTES = 4 << 20
"""Requested SO_RCVBUF / SO_SNDBUF of one socket (the kernel caps it at
net.core.rmem_max/wmem_max, and doubles it for its own accounting)."""
RECEIVE_BUDGET_BYTES = 2 << 20
"""Requested SO_RCVBUF of all UDP sockets of a ground station together, shared equally
(:func:`receive_buffer_bytes`). A ground station that cannot keep up (its CPU taken) must
lose datagrams, as over a radio, not queue them: with a 4 MB buffer on each of 260
vehicle sockets the kernel held a minute of telemetry, and every ACK and position was
read a minute late (measured: NAV_TAKEOFF ACKs 60-80 s after the command, the take-off
failed). The kernel counts about 840 bytes for each small datagram, so 2 MB over 260
sockets (8 KB each, 16 KB counted) holds about 19 datagrams a vehicle, about 1.5 s of its
telemetry; one socket for everything still gets the whole 2 MB."""
MIN_RECEIVE_BUFFER_BYTES = 8 << 10
"""The least SO_RCVBUF requested for one UDP socket (about 19 small datagrams)."""


def receive_buffer_bytes(udp_sockets: int) -> int:
    """SO_RCVBUF to request for each of ``udp_sockets`` UDP sockets: an equal share of
    :data:`RECEIVE_BUDGET_BYTES`, at least :data:`MIN_RECEIVE_BUFFER_BYTES`."""
    share = RECEIVE_BUDGET_BYTES // max(1, udp_sockets)
    return max(MIN_RECEIVE_BUFFER_BYTES, min(SOCKET_BUFFER_BYTES, share))


class Peer:
    """One far end of a connection; what a vehicle's route points at."""

    __slots__ = ("addr", "conn", "heartbeat_sent", "seq")

    def __init__(self, conn: Connection, addr: Any) -> None:
        self.conn = conn
        self.addr = addr
        self.seq = 0
        self.heartbeat_sent = -math.inf
        """When our last heartbeat went to this peer (the ground station's clock)."""

    def send(self, msg: MAVLinkMessage) -> None:
        """Encode with this peer's next sequence number and send."""
        conn = self.conn
        conn.write(conn.codec.encode(msg, self.seq), self.addr)
        self.seq = (self.seq + 1) & 0xFF

    def send_frame(self, frame: bytes) -> None:
        """Send an already encoded frame (e.g. one heartbeat to every peer)."""
        self.conn.write(frame, self.addr)

    def __repr__(self) -> str:
        return f"Peer({self.conn.url}, {self.addr})"


class Connection:
    """Base of the transports. Counters are plain ints for the status display."""

    def __init__(self, url: ConnectionURL, codec: Codec, sink: Sink) -> None:
        self.url = url
        self.codec = codec
        self.sink = sink
        self.network = 0
        """The system id space this connection belongs to (vehicle id = network*256 + sysid)."""
        self.taps: list[Callable[[bytes], None]] = []
        """Called with whole MAVLink frames only (a tlog): every datagram in, every frame
        completed by a stream read (TCP, serial: a partial frame waits for the rest) and
        every frame out."""
        self.inbound: list[Callable[[bytes, int], None]] = []
        """Called with ``(data, network)`` for what came in only (every datagram, every
        run of frames a stream read completed), as received and before it is decoded:
        the forwarding of the vehicles' MAVLink to other ground stations."""
        self.peers: dict[Any, Peer] = {}
        self.bytes_in = 0
        self.bytes_out = 0
        self.packets_in = 0
        self.send_errors = 0
        self.last_error: BaseException | None = None
        self.closed = False

    @property
    def needs_runner(self) -> bool:
        """True when ``run()`` must run in a task (it keeps a stream reconnecting)."""
        return False

    async def open(self) -> None:
        raise NotImplementedError

    async def run(self) -> None:  # pragma: no cover - only stream transports override it
        return None

    def write(self, data: bytes, addr: Any = None) -> None:
        raise NotImplementedError

    def _datagram(self, data: bytes, peer: Peer) -> None:
        """One datagram in from ``peer`` (whole frames): counted, tapped, decoded, sunk."""
        self.bytes_in += len(data)
        self.packets_in += 1
        if self.taps:
            for tap in self.taps:
                tap(data)
        if self.inbound:
            for hook in self.inbound:
                hook(data, self.network)
        msgs = self.codec.decode(data)
        if msgs:
            self.sink(peer, msgs)

    def _write_to(self, t: asyncio.Transport | None, data: bytes) -> None:
        """Write to a stream transport (counted, tapped); a closed one is a send error."""
        if t is None or t.is_closing():
            self.send_errors += 1
            return
        t.write(data)
        self.bytes_out += len(data)
        if self.taps:
            for tap in self.taps:
                tap(data)

    def close(self) -> None:
        self.closed = True

    @property
    def local_address(self) -> Any:
        return None

    @property
    def backlog(self) -> int:
        """Bytes written but not yet handed to the operating system (a slow far end)."""
        t = getattr(self, "_transport", None)
        return t.get_write_buffer_size() if t is not None else 0

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url})"


def _tune_socket(sock: socket.socket | None, receive_bytes: int = SOCKET_BUFFER_BYTES) -> None:
    if sock is None:
        return
    for opt, size in ((socket.SO_RCVBUF, receive_bytes), (socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, opt, size)


class UdpConnection(Connection, asyncio.DatagramProtocol):
    """``udpin`` binds and answers every sender; ``udpout`` sends to one address."""

    def __init__(self, url: ConnectionURL, codec: Codec, sink: Sink) -> None:
        super().__init__(url, codec, sink)
        self._transport: asyncio.DatagramTransport | None = None
        self._fixed_peer: Peer | None = None
        self.receive_buffer = SOCKET_BUFFER_BYTES
        """SO_RCVBUF requested at open (the ground station shares its budget out)."""

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        family = socket.AF_INET6 if ":" in self.url.host else socket.AF_INET
        try:
            if self.url.scheme is Scheme.UDPIN:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: self, local_addr=(self.url.host, self.url.port), family=family
                )
            else:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: self, remote_addr=(self.url.host, self.url.port), family=family
                )
        except OSError as exc:
            raise LinkError(f"{self.url}: cannot open UDP socket: {exc.strerror or exc}") from exc
        self._transport = transport  # type: ignore[assignment]
        _tune_socket(transport.get_extra_info("socket"), self.receive_buffer)
        if self.url.scheme is Scheme.UDPOUT:
            self._fixed_peer = Peer(self, None)
            self.peers[(self.url.host, self.url.port)] = self._fixed_peer

    # asyncio.DatagramProtocol
    def datagram_received(self, data: bytes, addr: Any) -> None:
        peer = self._fixed_peer
        if peer is None:
            peer = self.peers.get(addr)
            if peer is None:
                peer = self.peers[addr] = Peer(self, addr)
        self._datagram(data, peer)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable on udpout while the vehicle is away: count, carry on
        self.send_errors += 1
        self.last_error = exc

    def connection_lost(self, exc: Exception | None) -> None:
        self._transport = None

    def write(self, data: bytes, addr: Any = None) -> None:
        t = self._transport
        if t is None:
            self.send_errors += 1
            return
        try:
            t.sendto(data, addr)
        except OSError as exc:
            self.send_errors += 1
            self.last_error = exc
            return
        self.bytes_out += len(data)
        if self.taps:
            for tap in self.taps:
                tap(data)

    def close(self) -> None:
        super().close()
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    @property
    def local_address(self) -> Any:
        t = self._transport
        return t.get_extra_info("sockname") if t is not None else None


class _StreamConnection(Connection):
    """A byte stream with one peer; its partial frame lives in a StreamParser."""

    def __init__(self, url: ConnectionURL, codec: Codec, sink: Sink) -> None:
        super().__init__(url, codec, sink)
        self._parser: StreamParser = codec.stream_parser()
        self._peer = Peer(self, None)
        self.peers[None] = self._peer
        self.connected = asyncio.Event()

    def _feed(self, data: bytes) -> None:
        self.bytes_in += len(data)
        self.packets_in += 1
        msgs = self._parser.feed(data)
        if not msgs:
            return
        if self.taps or self.inbound:  # whole frames only: a read may end mid-frame
            frames = b"".join(m.get_msgbuf() for m in msgs)
            for tap in self.taps:
                tap(frames)
            for hook in self.inbound:
                hook(frames, self.network)
        self.sink(self._peer, msgs)

    def _reset_parser(self) -> None:
        self._parser = self.codec.stream_parser()


class TcpConnection(_StreamConnection, asyncio.Protocol):
    """``tcp:HOST:PORT``: a client that reconnects (1 s, 2 s, ... up to 5 s apart)."""

    retry_min = 1.0
    retry_max = 5.0

    def __init__(self, url: ConnectionURL, codec: Codec, sink: Sink) -> None:
        super().__init__(url, codec, sink)
        self._transport: asyncio.Transport | None = None
        self._lost = asyncio.Event()
        self.connects = 0
        """Connections made so far (reconnections included)."""

    @property
    def needs_runner(self) -> bool:
        return True

    async def _connect(self) -> None:
        loop = asyncio.get_running_loop()
        self._lost.clear()
        await loop.create_connection(lambda: self, self.url.host, self.url.port)

    async def open(self) -> None:
        # A vehicle that is not up yet is not an error: run() keeps trying.
        with contextlib.suppress(OSError):
            await self._connect()

    async def run(self) -> None:
        delay = self.retry_min
        while not self.closed:
            if self._transport is None:
                try:
                    await self._connect()
                    delay = self.retry_min
                except OSError as exc:
                    self.last_error = exc
                    await asyncio.sleep(delay)
                    delay = min(self.retry_max, 2 * delay)
                    continue
            await self._lost.wait()

    # asyncio.Protocol
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._transport = transport  # type: ignore[assignment]
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._reset_parser()
        self.connects += 1
        self.connected.set()

    def data_received(self, data: bytes) -> None:
        self._feed(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self._transport = None
        self.last_error = exc
        self.connected.clear()
        self._lost.set()

    def write(self, data: bytes, addr: Any = None) -> None:
        self._write_to(self._transport, data)

    def close(self) -> None:
        super().close()
        if self._transport is not None:
            self._transport.close()
        self._lost.set()

    @property
    def local_address(self) -> Any:
        t = self._transport
        return t.get_extra_info("sockname") if t is not None else None


class TcpServerConnection(Connection):
    """``tcpin:HOST:PORT``: listen for TCP clients; each client is a peer (its address),
    read through its own StreamParser. What ``forward.Forwarder`` serves other ground
    stations on; vehicles connect out, so this is no vehicle link."""

    def __init__(self, url: ConnectionURL, codec: Codec, sink: Sink) -> None:
        super().__init__(url, codec, sink)
        self._server: asyncio.Server | None = None
        self._clients: dict[Any, _TcpClient] = {}

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            self._server = await loop.create_server(
                lambda: _TcpClient(self), self.url.host, self.url.port
            )
        except OSError as exc:
            raise LinkError(f"tcpin:{self.url.host}:{self.url.port}: cannot listen: {exc}") from exc

    def write(self, data: bytes, addr: Any = None) -> None:
        client = self._clients.get(addr)
        self._write_to(client.transport if client is not None else None, data)

    @property
    def backlog(self) -> int:
        sizes = [c.transport.get_write_buffer_size() for c in self._clients.values() if c.transport]
        return max(sizes, default=0)

    def close(self) -> None:
        super().close()
        if self._server is not None:
            self._server.close()
            self._server = None
        for c in list(self._clients.values()):
            if c.transport is not None:
                c.transport.close()

    @property
    def local_address(self) -> Any:
        s = self._server
        return s.sockets[0].getsockname() if s is not None and s.sockets else None


class _TcpClient(asyncio.Protocol):
    """One client of a TcpServerConnection."""

    def __init__(self, server: TcpServerConnection) -> None:
        self.server = server
        self.transport: asyncio.Transport | None = None
        self.parser = server.codec.stream_parser()
        self.addr: Any = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.addr = transport.get_extra_info("peername")
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s = self.server
        s._clients[self.addr] = self
        s.peers[self.addr] = Peer(s, self.addr)

    def data_received(self, data: bytes) -> None:
        s = self.server
        s.bytes_in += len(data)
        s.packets_in += 1
        msgs = self.parser.feed(data)
        if msgs:
            s.sink(s.peers[self.addr], msgs)

    def connection_lost(self, exc: Exception | None) -> None:
        s = self.server
        s._clients.pop(self.addr, None)
        s.peers.pop(self.addr, None)
        self.transport = None


SERIAL_PENDING_BYTES = 4096
"""bytes a serial connection holds for the device when the device takes them slower than
they are written (a radio's line at its baud rate); past it the oldest whole frames not
yet started are dropped, so the line always carries whole frames and the freshest."""


class SerialConnection(_StreamConnection):
    """A serial device (a telemetry radio, or a pseudo-terminal) through pyserial, read and
    written non-blocking with the loop's reader and writer callbacks (POSIX).

    What the device does not take at once waits, whole frames in order; past
    :data:`SERIAL_PENDING_BYTES` the oldest waiting frames that have not started are
    dropped (counted in ``send_errors`` and ``dropped_frames``): a setpoint late by a
    second is worth less than the newest. The device gone (EIO, end of file) closes the
    connection (``last_error`` says why)."""

    def __init__(self, url: ConnectionURL, codec: Codec, sink: Sink) -> None:
        super().__init__(url, codec, sink)
        self._serial: Any = None
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._chunks: collections.deque[bytes] = collections.deque()
        """Writes (whole frames) not yet taken by the device, oldest first."""
        self._head_sent = 0
        """Bytes of the first chunk already taken (it has started: never dropped)."""
        self._pending_bytes = 0
        self._writing = False
        self.dropped_frames = 0
        """Writes dropped because the device fell SERIAL_PENDING_BYTES behind."""

    async def open(self) -> None:
        try:
            import serial  # type: ignore[import-not-found,import-untyped]
        except ImportError as exc:
            raise LinkError(f"{self.url}: serial links need pyserial") from exc
        try:
            self._serial = serial.Serial(
                self.url.device, self.url.baud, timeout=0, write_timeout=0, exclusive=True
            )
        except (OSError, ValueError, serial.SerialException) as exc:
            raise LinkError(f"{self.url}: cannot open serial device: {exc}") from exc
        self._fd = self._serial.fileno()
        os.set_blocking(self._fd, False)
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self._fd, self._readable)
        self.connected.set()

    def _readable(self) -> None:
        if self._fd is None:
            return
        try:
            data = os.read(self._fd, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # EIO: the far end of a pty closed, a USB radio unplugged
            self.last_error = exc
            self.close()
            return
        if not data:  # end of file: the device is gone (else the reader would spin)
            self.last_error = EOFError(f"{self.url}: end of file")
            self.close()
            return
        self._feed(data)

    def write(self, data: bytes, addr: Any = None) -> None:
        if self._fd is None:
            self.send_errors += 1
            return
        if self.taps:
            for tap in self.taps:
                tap(data)
        self._chunks.append(bytes(data))
        self._pending_bytes += len(data)
        self._drain()
        self._trim()

    def _trim(self) -> None:
        """Drop the oldest chunks that have not started until the rest fit."""
        chunks = self._chunks
        while self._pending_bytes > SERIAL_PENDING_BYTES and len(chunks) > 1:
            i = 1 if self._head_sent else 0
            dropped = chunks[i]
            del chunks[i]
            self._pending_bytes -= len(dropped)
            self.dropped_frames += 1
            self.send_errors += 1

    def _drain(self) -> None:
        """Hand the device what it takes now; wait for it to be writable for the rest."""
        fd, chunks = self._fd, self._chunks
        if fd is None:
            return
        while chunks:
            head = chunks[0]
            try:
                n = os.write(fd, memoryview(head)[self._head_sent :])
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self.send_errors += 1
                self.last_error = exc
                self.close()
                return
            self.bytes_out += n
            self._pending_bytes -= n
            self._head_sent += n
            if self._head_sent < len(head):
                break
            chunks.popleft()
            self._head_sent = 0
        want = bool(chunks)
        if want != self._writing and self._loop is not None:
            if want:
                self._loop.add_writer(fd, self._drain)
            else:
                self._loop.remove_writer(fd)
            self._writing = want

    @property
    def backlog(self) -> int:
        return self._pending_bytes

    def close(self) -> None:
        super().close()
        fd, loop = self._fd, self._loop
        self._fd = None
        if fd is not None and loop is not None and not loop.is_closed():
            loop.remove_reader(fd)
            loop.remove_writer(fd)
        self._writing = False
        self._chunks.clear()
        self._pending_bytes = self._head_sent = 0
        if self._serial is not None:
            with contextlib.suppress(Exception):
                self._serial.close()
            self._serial = None


class MemoryConnection(Connection):
    """An in-process link: datagrams handed over by function calls, for tests that join
    the ground station to a simulator in the same process (the fast lane). ``deliver`` is
    the far end's send (bytes and the sender's address, e.g. a vehicle index); what the
    ground station writes goes to ``far_end(data, addr)``. Like ``udpin``: a peer per
    address heard, answered at that address."""

    def __init__(
        self, name: str, codec: Codec, sink: Sink, far_end: Callable[[bytes, Any], None]
    ) -> None:
        super().__init__(ConnectionURL(Scheme.MEMORY, host=name), codec, sink)
        self.far_end = far_end

    async def open(self) -> None:
        return None

    def deliver(self, data: bytes, addr: Any) -> None:
        """One datagram from the far end, from ``addr``."""
        if self.closed:
            return
        peer = self.peers.get(addr)
        if peer is None:
            peer = self.peers[addr] = Peer(self, addr)
        self._datagram(data, peer)

    def write(self, data: bytes, addr: Any = None) -> None:
        if self.closed:
            self.send_errors += 1
            return
        self.bytes_out += len(data)
        if self.taps:
            for tap in self.taps:
                tap(data)
        self.far_end(data, addr)


def open_connection(url: ConnectionURL, codec: Codec, sink: Sink) -> Connection:
    """The transport for a parsed connection string (not yet opened)."""
    if url.scheme in (Scheme.UDPIN, Scheme.UDPOUT):
        return UdpConnection(url, codec, sink)
    if url.scheme is Scheme.TCP:
        return TcpConnection(url, codec, sink)
    return SerialConnection(url, codec, sink)
