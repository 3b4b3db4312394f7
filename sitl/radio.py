"""One serial link for every vehicle, as a telemetry radio's (a SiK on /dev/ttyUSB0 at 57600).

In the field the ground station's radio is one serial port that every vehicle's telemetry
shares, told apart by system id. :class:`SerialLink` is that link for the simulator: a
pseudo-terminal pair it creates (``--serial-pty``: the ground station opens the slave,
``/dev/pts/N``, as it opens a radio) or a terminal device it is given
(``--serial-device PATH``: one end of a ``socat`` pty pair, or a real port wired to the
ground station's). Both ends are raw (no line discipline: no echo, no CR/NL translation,
no line editing, all eight bits), so MAVLink's bytes pass untouched.

The line carries ``baud / 10`` bytes a second each way (8N1: a start bit, eight data
bits and a stop bit per byte; 57600 baud is 5760 B/s). :class:`RadioQueue` is one
direction: whole frames through the same :class:`sitl.impair.Serializer` the per-vehicle
``--baud`` radio uses, in order, with a queue of at most ``queue_bytes`` (the one on the
air included) that drops whole new frames when it is full, as a radio's buffer does. A
frame reaches the far end (is written into the terminal, or handled by its vehicle) at
the first tick at or after the moment its last byte is through, so the bytes the ground
station reads in any window of ``t`` seconds are at most ``baud / 10 * t`` plus a tick's
worth. The line's clock is the wall clock times ``--speedup`` (:meth:`SerialLink.clock`),
not the simulated time: a simulator that falls behind and then catches up (ticks back to
back, up to a quarter of a second of simulated time) would otherwise send that burst
faster than the line can. And when this process is stalled (a busy machine) for longer
than :data:`STALL_S` between two ticks, the line counts as paused for the rest of the
stall: what fell due meanwhile goes on at the line's rate afterwards, later, instead of
all at once. At x1 the line runs at its baud rate per wall second; at ``--speedup X`` X
times faster, as the vehicles' streams.

Inbound bytes are a stream: one parser keeps a partial frame until the rest arrives
(:func:`sitl.server.parse_stream`); each message is routed by ``target_system``
(:class:`sitl.server.SystemIdLink`, as the shared UDP link routes). Outbound, each tick's
frames are offered to the radio vehicle by vehicle from a rotating start, so when the line
is saturated no vehicle is always last in line and never heard. With per-vehicle
impairments (``--loss``, ``--latency-ms``, ...) each frame, once through the line, passes
its vehicle's channel (a frame is the unit of loss on a serial link; the channel keeps
order, as a serial line does), and a message from the ground station, once through,
passes the channel of each vehicle it is for.

What the ground station does not read waits in the terminal (the kernel holds some
kilobytes: 18 kB here) and then in :data:`MAX_PENDING` bytes here; past that whole frames
are dropped and counted ``unread``. A pyserial client empties the terminal's input when it
opens, so a ground station that comes late does not read old telemetry. The created pty's
slave stays open in this process, so a ground station may close it and open it again; a
taken device whose far end goes away (EIO) is given up, with one line on stderr.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import select
import sys
import termios
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sitl.impair import BITS_PER_BYTE, Serializer
from sitl.server import (
    MAX_BURST,
    RECV_SIZE,
    LinkError,
    LinkStats,
    SystemIdLink,
    _parser,
    parse_stream,
)
from sitl.vehicle import Fleet

DEFAULT_BAUD = 57600
"""bit/s of a serial link when no --baud is given: a SiK telemetry radio's usual rate."""
STALL_S = 0.05
"""s of the line's clock: a gap between two ticks longer than this is a stalled process,
and the line is taken to have paused for the rest of it (no burst afterwards)."""
MAX_PENDING = 4096
"""bytes: through the line but not yet taken by the terminal (its reader is not reading);
past it, whole new frames are dropped (``unread``)."""
_EPS_S = 1e-9


class RadioQueue:
    """One direction of a serial line of ``baud`` bit/s: frames go out whole, one after the
    other, through a :class:`Serializer` whose queue holds at most ``queue_bytes``.

    :meth:`offer` a frame at time ``now`` (s, the line's clock; False: the queue was full, it is
    dropped and counted); :meth:`due` gives the frames whose last byte is through by
    ``now``, in the order offered. Pure: no I/O, tested on its own.
    """

    def __init__(self, baud: float, queue_bytes: int) -> None:
        self.baud = float(baud)
        self.serializer = Serializer(baud / BITS_PER_BYTE, queue_bytes)
        self.waiting: deque[tuple[float, Any]] = deque()
        """(s when its last byte is through, item), in order."""
        self.frames = 0
        """Frames taken."""
        self.bytes = 0
        """Bytes taken."""
        self.dropped = 0
        """Frames dropped: the queue was full."""

    def offer(self, now: float, nbytes: int, item: Any) -> bool:
        done = self.serializer.admit(now, nbytes)
        if done is None:
            self.dropped += 1
            return False
        self.frames += 1
        self.bytes += nbytes
        self.waiting.append((done, item))
        return True

    def due(self, now: float) -> list[Any]:
        waiting = self.waiting
        out = []
        while waiting and waiting[0][0] <= now + _EPS_S:
            out.append(waiting.popleft()[1])
        return out

    def backlog(self, now: float) -> float:
        """Bytes taken but not yet through at ``now``."""
        return self.serializer.backlog(now)


@dataclass
class SerialStats:
    """What the serial line did, beyond :class:`sitl.server.LinkStats`."""

    unread: int = 0
    """Frames dropped because the far end did not read (MAX_PENDING bytes waiting)."""
    hangups: int = 0
    """Times the device went away (a taken device whose far end closed)."""


def set_raw(fd: int, baud: float) -> None:
    """Terminal ``fd`` raw (no echo, no line editing or translation, 8 bits, no flow
    control) at ``baud`` when the terminal has such a speed (a pty ignores it, but
    ``stty`` shows it)."""
    tty.setraw(fd)
    attrs = termios.tcgetattr(fd)
    attrs[0] &= ~(termios.IXON | termios.IXOFF | termios.IXANY)
    attrs[2] &= ~termios.CRTSCTS
    attrs[2] |= termios.CLOCAL | termios.CREAD
    speed = getattr(termios, f"B{int(baud)}", None) if baud > 0 else None
    if speed is not None:
        attrs[4] = attrs[5] = speed
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


def open_pty(baud: float) -> tuple[int, int, str]:
    """A raw pseudo-terminal pair: (master fd, non-blocking; slave fd, kept open; the
    slave's path, which the ground station opens)."""
    master, slave = os.openpty()
    try:
        set_raw(slave, baud)
        path = os.ttyname(slave)
    except OSError:
        os.close(master)
        os.close(slave)
        raise
    os.set_blocking(master, False)
    return master, slave, path


def open_device(path: str, baud: float) -> int:
    """Terminal device ``path`` opened raw, non-blocking and locked (as pyserial's
    ``exclusive`` locks it); LinkError if it cannot be, is not a terminal, or is in use."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as exc:
        raise LinkError(exc.errno, f"cannot open {path}: {exc.strerror}") from None
    try:
        if not os.isatty(fd):
            raise LinkError(0, f"{path} is not a terminal (a serial device or a pty)")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise LinkError(0, f"{path} is in use by another process") from None
        try:
            set_raw(fd, baud)
        except termios.error as exc:
            raise LinkError(0, f"cannot set {path} raw: {exc}") from None
    except BaseException:
        os.close(fd)
        raise
    return fd


class SerialLink(SystemIdLink):
    """Every vehicle on one serial line (terminal ``fd``, named ``device``) of ``baud``
    bit/s each way (0: no limit), queues of ``queue_bytes``; ``hold``: a descriptor kept
    open until :meth:`close` (the created pty's slave)."""

    kind = "serial"

    def __init__(
        self,
        fleet: Fleet,
        fd: int,
        device: str,
        *,
        baud: float = DEFAULT_BAUD,
        queue_bytes: int = 4096,
        hold: int | None = None,
        created: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.fleet = fleet
        self.fd = fd
        self.device = device
        self.baud = float(baud)
        self.created = created
        """True: a pty this process created (``--serial-pty``); False: a device it took."""
        self.hold = hold
        self._wall = clock
        self._paused = 0.0
        """s the line stood still while this process was stalled."""
        self._last_seen: float | None = None
        """``clock`` when the line's clock was last read (every tick at least)."""
        self.stats = LinkStats()
        self.serial = SerialStats()
        self._index_sysids()
        self.parser = _parser()
        limited = self.baud > 0
        self.down = RadioQueue(self.baud, queue_bytes) if limited else None
        """vehicles -> ground station; None: no limit."""
        self.up = RadioQueue(self.baud, queue_bytes) if limited else None
        """ground station -> vehicles; None: no limit."""
        self.pending = bytearray()
        """Bytes through the line that the terminal has not taken yet (whole frames)."""
        self._turn = 0
        self._poller: select.epoll | None = None
        self.hung = False

    def clock(self) -> float:
        """s: the line's clock: ``clock`` (the wall clock times the speed-up) less the time
        the line stood still during stalls (a gap of more than STALL_S since it was last
        read: the server reads it every tick). The radio queues run on it; the per-vehicle
        impairments on simulated time."""
        wall = self._wall()
        last, self._last_seen = self._last_seen, wall
        if last is not None and wall - last > STALL_S:  # stalled: the line paused too
            self._paused += wall - last - STALL_S
        return wall - self._paused

    @property
    def url(self) -> str:
        """How the ground station names the far end (the created pty's slave)."""
        return f"{self.device},{self.baud:g}" if self.baud > 0 else self.device

    def filenos(self) -> list[int]:
        return [] if self.hung else [self.fd]

    def attach(self, poller: select.epoll | None) -> None:
        self._poller = poller

    def describe(self, i: int) -> str:
        return f"serial {self.device}"

    # ---- ground station -> vehicles ----------------------------------------------------
    def read(self, fd: int) -> None:
        fleet, stats, up = self.fleet, self.stats, self.up
        for _ in range(MAX_BURST):
            try:
                data = os.read(self.fd, RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # EIO: the far end of a taken device is gone
                self._hangup(exc)
                return
            if not data:
                self._hangup(None)
                return
            stats.datagrams_in += 1
            stats.bytes_in += len(data)
            msgs, bad = parse_stream(self.parser, data)
            if bad:
                fleet.counters["rx_bad"][0] += bad
            now = self.clock()
            for m in msgs:
                size = len(m.get_msgbuf())
                if up is None:
                    self._arrive(m, size)
                else:
                    up.offer(now, size, (m, size))

    def _arrive(self, m, size: int) -> None:
        """A message through the line: to the vehicle it names (through its channel, when
        impaired)."""
        if self.impair is None:
            self._route(m)
        else:
            self._route_impaired([m], size, None)

    # ---- vehicles -> ground station ----------------------------------------------------
    def flush(self) -> None:
        """Every vehicle's waiting frames into the line, from a rotating first vehicle."""
        fleet = self.fleet
        dirty = fleet.dirty
        if dirty:
            down, outbox = self.down, fleet.outbox
            now = self.clock() if down is not None else 0.0
            k = self._turn % len(dirty)
            self._turn += 1
            boxes = [(row, outbox[row].frames) for row in dirty[k:] + dirty[:k]]
            if down is None:
                for row, box in boxes:
                    for fr in box:
                        self._through(row, fr)
            else:  # each vehicle's first frame, then each one's second, ...
                for j in range(max(len(box) for _, box in boxes)):
                    for row, box in boxes:
                        if j < len(box):
                            fr = box[j]
                            down.offer(now, len(fr), (row, fr))
            for _, box in boxes:
                box.clear()
            dirty.clear()
        self._write()

    def tick(self, now: float) -> None:
        """The line's tick: what the ground station sent that is through now reaches its
        vehicles, the vehicles' frames go into the line, and what is through goes out."""
        imp = self.impair
        if self.up is not None:
            for m, size in self.up.due(self.clock()):
                self._arrive(m, size)
        if imp is not None:
            for row, payload in imp.up.due(now):
                self._deliver(row, payload)
        self.flush()
        if self.down is not None:
            for row, fr in self.down.due(self.clock()):
                self._through(row, fr)
        if imp is not None:
            outbox = self.fleet.outbox
            for row, fr in imp.down.due(now):
                if not outbox[row].muted:  # sent before its link went down: lost
                    self._put(fr)
        self._write()

    def _through(self, row: int, frame: bytes) -> None:
        """Vehicle ``row``'s frame is through the line: to the terminal (through its
        vehicle's channel first, when impaired)."""
        imp = self.impair
        if imp is None:
            self._put(frame)
            return
        for _ in range(imp.down.submit(self.fleet.world.time_s, row, frame, len(frame))):
            self._put(frame)

    def _emit(self, row: int, payload: bytes) -> None:
        self._put(payload)

    def _put(self, frame: bytes) -> None:
        pending = self.pending
        if pending and len(pending) + len(frame) > MAX_PENDING:
            self.serial.unread += 1
            return
        pending += frame

    def _write(self) -> None:
        pending = self.pending
        if not pending or self.hung:
            return
        try:
            n = os.write(self.fd, pending)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._hangup(exc)
            return
        self.stats.datagrams_out += 1
        self.stats.bytes_out += n
        del pending[:n]

    def _hangup(self, exc: OSError | None) -> None:
        """The device is gone: stop polling it, say so once."""
        if self.hung:
            return
        self.hung = True
        self.serial.hangups += 1
        self.pending.clear()
        if self._poller is not None:
            with contextlib.suppress(OSError, ValueError):
                self._poller.unregister(self.fd)
        why = exc.strerror if exc is not None and exc.strerror else "end of file"
        print(f"sitl: serial {self.device}: {why}; the link is given up", file=sys.stderr)

    def close(self) -> None:
        for fd in (self.fd, self.hold):
            if fd is not None and fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.fd = -1
        self.hold = None

    def dropped(self) -> str:
        """The frames the line dropped, for the stop line."""
        down = self.down.dropped if self.down is not None else 0
        up = self.up.dropped if self.up is not None else 0
        return (
            f"serial {down} frames dropped down, {up} up (queue full), {self.serial.unread} unread"
        )

    def summary(self) -> str:
        """One line of what went through the line, for the exit summary."""
        rate = f"{self.baud:g} baud" if self.baud > 0 else "no rate limit"
        parts = []
        for name, q in (("down", self.down), ("up", self.up)):
            if q is not None:
                parts.append(f"{name} {q.frames} frames ({q.bytes} B) taken")
        if self.serial.hangups:
            parts.append(f"{self.serial.hangups} hang-ups")
        return f"serial {self.device} at {rate}" + (": " + ", ".join(parts) if parts else "")
