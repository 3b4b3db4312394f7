"""Hosts N simulated vehicles behind MAVLink over UDP, and owns the simulation clock.

One process, one thread, one ``select.epoll`` loop:

* **Links.** :class:`VehiclePorts` gives every vehicle its own UDP socket on
  ``host:base_port + i`` (a ground station reaches it with pymavlink's
  ``udpout:host:port``; the vehicle answers whoever wrote to it last).
  :class:`SharedPort` puts all vehicles behind one socket (``--gcs udpout:`` or
  ``udpin:``), told apart by system id as on a real telemetry network; inbound
  messages are routed by ``target_system`` (0 or none: every vehicle).
* **Decoding.** Each datagram is parsed on its own by a pymavlink parser
  (``parse_buffer``; a frame cut off at the end of a datagram is counted and
  dropped, never glued to the next datagram); bad frames, foreign or unknown
  messages are counted and ignored. A socket is read at most ``MAX_BURST``
  datagrams per round, so a flood on one vehicle cannot starve the others or
  the clock.
* **Clock.** Simulated time advances in ticks of ``tick_s`` (10 ms: four 400 Hz
  physics steps), against an absolute wall-clock deadline ``t0 + k tick_s /
  speedup`` that does not drift. Each tick: queued guided targets become
  setpoints, the world steps, the vehicles' mode logic runs, due telemetry is
  encoded, and every vehicle's outbox goes out as one datagram (more if it is
  long). If the process cannot keep up it runs as fast as it can; after
  ``max_lag_s`` behind it stops trying to catch up (simulated time then runs
  slower than asked; :class:`Stats` says by how much).

Why epoll and not asyncio: with a thousand sockets, asyncio's datagram
transports cost a callback, a handle object and a single ``recvfrom`` per
readiness event and per loop iteration, plus a transport ``sendto`` per frame;
here one ``poll`` returns every ready socket, each is drained in a tight loop,
and a vehicle's frames of a tick share one ``sendto``. There is nothing else to
schedule: everything happens in this loop, in order, so there is no task to
leak and shutdown is closing the sockets.
"""

from __future__ import annotations

import os
import select
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.vehicle import Fleet

MAX_DATAGRAM = 1400
"""bytes: outbound datagrams are filled with whole frames up to this size."""
MAX_BURST = 64
"""Datagrams read from one socket per poll round."""
RECV_SIZE = 65535
SOCKET_BUFFER = 1 << 20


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
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:  # the parser must never take the process down
        return [], 1
    good = [m for m in msgs if not isinstance(m, mavlink.MAVLink_bad_data)]
    bad = len(msgs) - len(good)
    if parser.buf_len() > 0:
        bad += 1
    return good, bad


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


@dataclass
class LinkStats:
    datagrams_in: int = 0
    datagrams_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    send_errors: int = 0
    misaddressed: int = 0
    """Messages on the shared link for a system id no vehicle has."""


class Link:
    """What the server needs of a transport."""

    stats: LinkStats

    def filenos(self) -> list[int]:
        raise NotImplementedError

    def read(self, fd: int) -> None:
        """Drain up to MAX_BURST datagrams of socket ``fd`` into the fleet."""
        raise NotImplementedError

    def flush(self) -> None:
        """Send every vehicle's waiting frames."""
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
    """One UDP socket per vehicle on ``host:base_port + i``; replies go to the last sender."""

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
            self.peer[i] = addr
            msgs, bad = parse_datagram(parser, data)
            if bad:
                fleet.counters["rx_bad"][i] += bad
            for m in msgs:
                _handle(fleet, i, m)

    def flush(self) -> None:
        fleet = self.fleet
        for i in fleet.dirty:
            box = fleet.outbox[i].frames
            peer = self.peer[i]
            if peer is not None:
                sock = self.socks[i]
                if len(box) == 1:
                    self._sendto(sock, box[0], peer)
                else:
                    for d in _pack(box):
                        self._sendto(sock, d, peer)
            box.clear()
        fleet.dirty.clear()

    def close(self) -> None:
        for s in self.socks:
            s.close()
        self.socks = []


class SharedPort(Link):
    """Every vehicle behind one UDP socket, routed by system id.

    ``udpout:HOST:PORT``: send everything to that address (the GCS listens there).
    ``udpin:HOST:PORT``: listen there; send to whoever wrote last.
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
        self.row_of_sysid = {s: i for i, s in enumerate(fleet.sysids)}
        if len(self.row_of_sysid) != fleet.n:
            raise ValueError("vehicles sharing one link need distinct system ids")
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
            if self.kind == "udpin":
                self.peer = addr
            msgs, bad = parse_datagram(self.parser, data)
            if bad:
                fleet.counters["rx_bad"][0] += bad
            for m in msgs:
                self._route(m)

    def _route(self, m) -> None:
        fleet = self.fleet
        target = getattr(m, "target_system", None)
        if target:
            i = self.row_of_sysid.get(target)
            if i is None:
                self.stats.misaddressed += 1
            else:
                _handle(fleet, i, m)
        elif m.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            fleet.heartbeat_from(m.get_srcSystem())
            fleet.counters["rx_messages"] += 1
        else:
            for i in range(fleet.n):
                _handle(fleet, i, m)

    def flush(self) -> None:
        fleet = self.fleet
        if not fleet.dirty:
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

    def tick(self) -> None:
        """Advance simulated time by one tick and send what is due."""
        fleet = self.fleet
        fleet.apply_targets()
        fleet.world.step(self.steps_per_tick)
        fleet.tick(self.tick_s)
        fleet.telemetry.tick(fleet.world.time_s)
        self.link.flush()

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
            return self._loop(ep, should_stop, stats_every_s, on_stats, set(wakeup_fds))
        finally:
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
