"""The flight log: one directory per flight, written as the flight goes.

    flight.tlog.gz  the MAVLink frames in and out, whole, each behind an 8-byte
                    big-endian microsecond timestamp (the .tlog format that pymavlink's
                    mavlogdump, MAVProxy, QGroundControl and Mission Planner read), gzip-
                    compressed as it is written; ``gunzip -k flight.tlog.gz`` gives the
                    plain flight.tlog, :func:`open_tlog` reads it with pymavlink as it is
                    (``compress = false``: a plain flight.tlog, as before)
    record.i32.gz   the flight record: one row per tick, every value in thousandths
                    (mm, mm/s, ms) as int32, each row the difference from the one before,
                    its bytes in four planes, gzip (``compress = false``: record.f32,
                    float32 rows); :func:`read_record` reads either
    record.json     what the columns of the record are and how it is stored (written first)
    events.jsonl    runner events, one JSON object per line
    summary.json    the result, written at the end (with ``log``: what the log holds)

What is never thinned (:data:`CONTROL`): every command and its ACK, STATUSTEXT, the
vehicles' HEARTBEATs (mode and arming), PARAM_*, MISSION_*, the landed state, home, the
signing set-up, and anything that is not a whole MAVLink frame. With a ``telemetry_rate``
every other message (positions, attitude, status, the setpoints we send, our own
HEARTBEATs) is kept at most that often per vehicle and message type; the record keeps
every tick (or ``record_rate``), so the report and ``swarmgcs tune`` lose nothing.

The tick loop never waits on the disk: :meth:`FlightLog.tick`, :meth:`tlog` and
:meth:`event` hand their bytes to a writer thread, which thins, compresses and writes
them and flushes (a gzip sync point) at least every :data:`FLUSH_S` seconds, so a killed
process loses at most the last second: a truncated flight.tlog.gz or record.i32.gz reads
back to its last flush. The writer also watches the disk: when the free space falls
under ``warn_free_bytes``, or would last less than :data:`WARN_LEFT_S` at the log's rate,
it says so once; when a write fails (a full disk) it says so once and the flight goes
on without its log.
"""

from __future__ import annotations

import collections
import contextlib
import io
import json
import math
import queue
import shutil
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FLUSH_S = 0.5
"""s: the writer thread flushes every file at least this often."""
DISK_CHECK_S = 5.0
"""s (wall): how often the writer thread looks at the free disk space."""
WARN_LEFT_S = 600.0
"""s (wall): warn when the free space would last less than this at the log's rate."""
ZLIB_LEVEL = 1
"""zlib level: 1 compresses the tlog 2.45x at about 60 MB/s a core, 6 only 2.5x at 21 MB/s
(a 250-vehicle flight's tlog, bench/log_size.py)."""

TLOG_GZ = "flight.tlog.gz"
TLOG_PLAIN = "flight.tlog"
RECORD_GZ = "record.i32.gz"
RECORD_PLAIN = "record.f32"

SCALARS = ("t", "stage", "rms_error_m", "max_error_m", "min_separation_m")
"""Per-tick scalar columns, first in every row."""
PER_VEHICLE = (
    ("position", 3),
    ("velocity", 3),
    ("setpoint_position", 3),
    ("setpoint_velocity", 3),
    ("goal", 3),
)
"""Per-vehicle blocks of a row, (N, width) each, ENU metres (and m/s)."""

RECORD_SCALE = 1e-3
"""The compressed record's unit: thousandths (mm, mm/s, ms). GLOBAL_POSITION_INT itself
carries 1e-7 deg (1.1 cm) and cm/s, so nothing the vehicles report is lost."""
_NAN_Q = np.int32(-(2**31))
"""The compressed record's code for a value that is not finite (NaN, and inf)."""
_MAX_Q = 2**31 - 1


def _row_size(n: int) -> int:
    return len(SCALARS) + n * sum(w for _, w in PER_VEHICLE)


# ---- what is never thinned --------------------------------------------------------------
CONTROL = frozenset(
    {
        "HEARTBEAT",  # from a vehicle: its mode, armed bit and state (ours are thinned)
        "COMMAND_LONG",
        "COMMAND_INT",
        "COMMAND_ACK",
        "COMMAND_CANCEL",
        "STATUSTEXT",
        "SET_MODE",
        "PARAM_REQUEST_READ",
        "PARAM_REQUEST_LIST",
        "PARAM_SET",
        "PARAM_VALUE",
        "PARAM_EXT_REQUEST_READ",
        "PARAM_EXT_REQUEST_LIST",
        "PARAM_EXT_SET",
        "PARAM_EXT_VALUE",
        "PARAM_EXT_ACK",
        "EXTENDED_SYS_STATE",  # the landed state
        "HOME_POSITION",
        "SET_HOME_POSITION",
        "GPS_GLOBAL_ORIGIN",
        "SET_GPS_GLOBAL_ORIGIN",
        "AUTOPILOT_VERSION",
        "PROTOCOL_VERSION",
        "MESSAGE_INTERVAL",
        "REQUEST_DATA_STREAM",
        "SETUP_SIGNING",
        "FILE_TRANSFER_PROTOCOL",
        "LOG_REQUEST_LIST",
        "LOG_ENTRY",
    }
)
"""Message types every frame of which the tlog keeps, whatever the telemetry rate (and
every MISSION_*, FENCE_* and RALLY_* message)."""


@dataclass(frozen=True)
class _MsgInfo:
    control: bool
    target_offset: int | None
    """Byte offset of target_system in the payload (None: the message has none)."""


_INFO: dict[int, _MsgInfo] = {}


def _info(msgid: int) -> _MsgInfo:
    info = _INFO.get(msgid)
    if info is not None:
        return info
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    cls = mavlink.mavlink_map.get(msgid)
    if cls is None:  # not in the dialect: kept, never thinned
        info = _MsgInfo(True, None)
    else:
        name = cls.msgname
        control = name in CONTROL or name.startswith(("MISSION_", "FENCE_", "RALLY_"))
        offset = None
        if "target_system" in cls.ordered_fieldnames:
            i = cls.ordered_fieldnames.index("target_system")
            fmt = cls.native_format  # b"<" then one type code per field
            offset = sum(struct.calcsize("<" + chr(fmt[k + 1])) * cls.lengths[k] for k in range(i))
        info = _MsgInfo(control, offset)
    _INFO[msgid] = info
    return info


class Thinner:
    """Which tlog frames to keep: all of :data:`CONTROL`, the rest at most ``rate_hz`` (of
    the times :meth:`keep` is given: the flight clock's) per vehicle and message type.

    A vehicle's frames are keyed by (system id, component, message); what the ground
    station (``gcs_system_id``) sends by (target_system, message), and its untargeted
    frames (its HEARTBEAT to each vehicle, which the tlog cannot tell apart) by message
    with one allowance per vehicle. Past 250 vehicles system ids repeat across networks
    (vehicle id = network * 256 + system id) and the tlog cannot tell those vehicles apart
    either: a system id shared by k vehicles gets k frames per period."""

    def __init__(self, rate_hz: float, vehicle_ids: Iterable[int], gcs_system_id: int = 255):
        if not rate_hz > 0:
            raise ValueError("the telemetry rate must be positive")
        ids = list(vehicle_ids)
        self.period_us = 0.9e6 / rate_hz  # 10 % early still counts: jitter of a stream at R
        self.gcs = gcs_system_id
        self.copies = collections.Counter(i % 256 for i in ids)
        self.n = max(1, len(ids))
        self._last: dict[int, int] = {}
        """Key -> the stamp last kept, for a key of one vehicle (the common case)."""
        self._kept: dict[int, collections.deque[int]] = {}
        """Key -> the stamps of the last kept frames, for a key shared by several vehicles."""
        self.seen = 0
        self.dropped = 0

    def keep(self, stamp_us: int, frame: bytes | memoryview, at: int = 0) -> bool:
        """Whether to keep the whole frame (MAVLink 1 or 2) at ``frame[at:]``, stamped
        ``stamp_us``. The writer's hot path: one call a frame."""
        self.seen += 1
        if frame[at] == 0xFD:
            sysid, compid = frame[at + 5], frame[at + 6]
            msgid = frame[at + 7] | frame[at + 8] << 8 | frame[at + 9] << 16
            payload = at + 10
        else:
            sysid, compid, msgid = frame[at + 3], frame[at + 4], frame[at + 5]
            payload = at + 6
        info = _INFO.get(msgid) or _info(msgid)
        gcs = sysid == self.gcs
        if info.control and not (gcs and msgid == 0):
            return True
        if gcs:
            off = info.target_offset
            if off is not None:  # MAVLink 2 trims trailing zeros: a trimmed target is 0
                target = frame[payload + off] if off < frame[at + 1] else 0
                key, allowance = 1 << 48 | target << 32 | msgid, self.copies.get(target, 1)
            else:
                key, allowance = sysid << 32 | compid << 24 | msgid, self.n
        else:
            key, allowance = sysid << 32 | compid << 24 | msgid, self.copies.get(sysid, 1)
        if allowance == 1:
            last = self._last.get(key)
            if last is None or stamp_us - last >= self.period_us:
                self._last[key] = stamp_us
                return True
            self.dropped += 1
            return False
        kept = self._kept.get(key)
        if kept is None:
            kept = self._kept[key] = collections.deque()
        if len(kept) < allowance:
            kept.append(stamp_us)
            return True
        if stamp_us - kept[0] >= self.period_us:
            kept.popleft()
            kept.append(stamp_us)
            return True
        self.dropped += 1
        return False


# ---- the files' sinks -------------------------------------------------------------------
class _Plain:
    def __init__(self, path: Path, mode: str = "ab") -> None:
        self.f = open(path, mode)  # noqa: SIM115
        self.written = 0

    def write(self, data: bytes) -> None:
        self.f.write(data)
        self.written += len(data)

    def flush(self) -> None:
        self.f.flush()

    def close(self) -> None:
        self.f.close()


class _Gzip(_Plain):
    """A gzip member written as it goes: each flush is a zlib sync point, so what was
    flushed decompresses even if the process dies before the trailer."""

    def __init__(self, path: Path, mode: str = "ab") -> None:
        super().__init__(path, mode)
        self.z = zlib.compressobj(ZLIB_LEVEL, zlib.DEFLATED, 16 + zlib.MAX_WBITS)
        self.dirty = False
        self.raw = 0

    def write(self, data: bytes) -> None:
        self.raw += len(data)
        self.dirty = True
        out = self.z.compress(data)
        if out:
            self.f.write(out)
            self.written += len(out)

    def flush(self) -> None:
        if not self.dirty:
            return
        self.dirty = False
        out = self.z.flush(zlib.Z_SYNC_FLUSH)
        self.f.write(out)
        self.written += len(out)
        self.f.flush()

    def close(self) -> None:
        out = self.z.flush(zlib.Z_FINISH)
        self.f.write(out)
        self.written += len(out)
        self.f.close()


def encode_rows(rows: np.ndarray, previous: np.ndarray) -> tuple[bytes, np.ndarray]:
    """Rows (k, w) of float32 -> the compressed record's bytes before gzip: each value in
    thousandths as int32 (:data:`_NAN_Q` where not finite), each row minus the one before
    (``previous``, uint32 (w,), wrapping), each row's bytes in four planes. Returns the
    bytes and the last row's codes (the next call's ``previous``)."""
    x = np.asarray(rows, dtype=np.float64) / RECORD_SCALE
    q = np.where(np.isfinite(x), np.clip(np.rint(np.nan_to_num(x)), -_MAX_Q, _MAX_Q), _NAN_Q)
    codes = q.astype(np.int32).view(np.uint32)
    d = np.empty_like(codes)
    d[0] = codes[0] - previous
    d[1:] = codes[1:] - codes[:-1]
    k, w = codes.shape
    planes = d.view(np.uint8).reshape(k, w, 4).transpose(0, 2, 1)
    return np.ascontiguousarray(planes).tobytes(), codes[-1].copy()


def decode_rows(data: bytes, width: int, previous: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`encode_rows` for whole rows (a torn last row is dropped):
    float64 (k, width) and the last row's codes."""
    k = len(data) // (4 * width)
    if k == 0:
        return np.empty((0, width)), previous
    planes = np.frombuffer(data, dtype=np.uint8, count=k * 4 * width).reshape(k, 4, width)
    d = planes.transpose(0, 2, 1).copy().view(np.uint32).reshape(k, width)
    d[0] += previous
    codes = np.cumsum(d, axis=0, dtype=np.uint32)
    q = codes.view(np.int32)
    out = q * RECORD_SCALE
    out[q == _NAN_Q] = np.nan
    return out, codes[-1].copy()


# ---- the log ---------------------------------------------------------------------------
class FlightLog:
    """Writes one flight's log directory. Use as a context manager or call close().

    ``telemetry_rate`` (Hz of ``flight_clock``, the mission's seconds, or without it of the
    stamps' ``clock``; None: every frame) thins the tlog (see :class:`Thinner`);
    ``record_rate`` (Hz of the rows' ``t``, None: every tick) thins the record;
    ``compress``: flight.tlog.gz and record.i32.gz, else the plain files.
    ``free_bytes(directory)`` is the free disk space (injectable); ``warn_free_bytes`` the
    level under which it warns; ``on_warning(text, fields)``, called from the writer
    thread, shows a warning (it must then log it as an event itself, as ``Runner.emit``
    does); without it the warning is written to events.jsonl here."""

    def __init__(
        self,
        directory: Path,
        vehicle_ids: list[int],
        *,
        origin: tuple[float, float, float],
        mission_name: str,
        stage_names: list[str],
        stage_kinds: list[str] | None = None,
        clock=time.time,
        flight_clock: Callable[[], float] | None = None,
        telemetry_rate: float | None = None,
        record_rate: float | None = None,
        compress: bool = True,
        gcs_system_id: int = 255,
        free_bytes: Callable[[Path], int] | None = None,
        warn_free_bytes: int = 1_000_000_000,
        on_warning: Callable[[str, dict[str, Any]], None] | None = None,
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.n = len(vehicle_ids)
        self.clock = clock
        self.flight_clock = flight_clock
        self.compress = compress
        self.telemetry_rate = telemetry_rate
        self.record_rate = record_rate
        width = _row_size(self.n)
        header = {
            "mission": mission_name,
            "vehicle_ids": list(vehicle_ids),
            "origin": list(origin),
            "stages": list(stage_names),
            "stage_kinds": list(stage_kinds or [""] * len(stage_names)),
            "scalars": list(SCALARS),
            "per_vehicle": [[name, width] for name, width in PER_VEHICLE],
            "row_floats": width,
            "dtype": "float32",
        }
        if compress:
            header.update(
                file=RECORD_GZ,
                encoding="int32-delta-planes-gzip",
                scale=RECORD_SCALE,
                dtype="int32",
            )
        header["record_rate_hz"] = record_rate
        header["telemetry_rate_hz"] = telemetry_rate
        (self.directory / "record.json").write_text(json.dumps(header, indent=1))
        sink = _Gzip if compress else _Plain
        self._files: dict[str, _Plain] = {
            # the compressed record is one chain of row differences from its record.json's
            # first row: a log written again in the same directory starts it anew
            "record": _Gzip(self.directory / RECORD_GZ, "wb")
            if compress
            else _Plain(self.directory / RECORD_PLAIN),
            "tlog": sink(self.directory / (TLOG_GZ if compress else TLOG_PLAIN)),
            "events": _Plain(self.directory / "events.jsonl"),
        }
        self._width = width
        self._previous = np.zeros(width, dtype=np.uint32)
        self._rows: list[bytes] = []
        self.thinner = (
            Thinner(telemetry_rate, vehicle_ids, gcs_system_id) if telemetry_rate else None
        )
        self._free = free_bytes or (lambda d: shutil.disk_usage(d).free)
        self.warn_free_bytes = warn_free_bytes
        self.on_warning = on_warning
        self.warned: set[str] = set()
        """Warnings said (``disk_low``, ``log_write_failed``): each once a flight."""
        self.failed: str | None = None
        self._t_start = time.monotonic()
        self._next_row_t = -math.inf
        self._queue: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
        self._writer = threading.Thread(target=self._write_loop, name="flightlog", daemon=True)
        self._writer.start()
        self._closed = False
        self.rows = 0

    # ---- producers (called from the event loop; never block) -------------------------
    def tick(
        self,
        t: float,
        stage: int,
        rms_error_m: float,
        max_error_m: float,
        min_separation_m: float,
        **blocks: np.ndarray,
    ) -> None:
        """One row: scalars plus each PER_VEHICLE block as an (N, width) array (NaN = unknown).
        With a ``record_rate`` a row less than 1/rate after the last one kept is skipped."""
        if self.record_rate is not None:
            if t < self._next_row_t:
                return
            self._next_row_t = t + 0.9 / self.record_rate  # 10 % early counts (jitter)
        row = np.empty(self._width, dtype=np.float32)
        row[: len(SCALARS)] = (t, stage, rms_error_m, max_error_m, min_separation_m)
        at = len(SCALARS)
        for name, width in PER_VEHICLE:
            block = blocks.get(name)
            size = self.n * width
            row[at : at + size] = np.nan if block is None else np.asarray(block).reshape(-1)
            at += size
        self.rows += 1
        self._queue.put(("record", row.tobytes(), 0))

    def tlog(self, data: bytes, t: float | None = None) -> None:
        """Whole MAVLink frames (either direction, from any transport), stamped with wall
        time in us.

        One call may carry several frames (a datagram, or what one stream read completed);
        the writer thread gives each frame its own timestamp, as the .tlog format (one
        frame per record) requires."""
        stamp = int((self.clock() if t is None else t) * 1e6)
        flight = stamp if self.flight_clock is None else int(self.flight_clock() * 1e6)
        self._queue.put(("tlog", struct.pack(">Q", stamp) + bytes(data), flight))

    def event(self, kind: str, **fields: Any) -> None:
        """One runner event: {"t": wall time, "kind": ..., **fields} on its own line."""
        record = {"t": round(self.clock(), 3), "kind": kind, **fields}
        self._queue.put(("events", (json.dumps(record, default=_jsonable) + "\n").encode(), 0))

    # ---- what it holds --------------------------------------------------------------------
    def bytes_written(self) -> int:
        """Bytes on disk so far (what the writer thread has handed the files)."""
        return sum(f.written for f in self._files.values())

    def stats(self) -> dict[str, Any]:
        """For the summary: the files' bytes, the frames thinned, the rates, the warnings."""
        files = {name: f.written for name, f in self._files.items()}
        tlog = self._files["tlog"]
        out: dict[str, Any] = {
            "bytes": sum(files.values()),
            "files": files,
            "compressed": self.compress,
            "telemetry_rate_hz": self.telemetry_rate,
            "record_rate_hz": self.record_rate,
            "rows": self.rows,
            "warnings": sorted(self.warned),
        }
        if isinstance(tlog, _Gzip) and tlog.written:
            out["tlog_ratio"] = round(tlog.raw / tlog.written, 2)
        if self.thinner is not None:
            out["frames_seen"] = self.thinner.seen
            out["frames_thinned"] = self.thinner.dropped
        return out

    # ---- the writer thread -----------------------------------------------------------
    def _write_loop(self) -> None:
        last_flush = last_check = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=FLUSH_S)
            except queue.Empty:
                item = ("", b"", 0)
            if item is None:
                break
            name, data, flight_us = item
            if self.failed is not None:
                continue  # the disk failed us: drain the queue, write nothing
            try:
                if name == "tlog":
                    data = self._tlog_records(data, flight_us)
                    if data:
                        self._files["tlog"].write(data)
                elif name == "record":
                    self._rows.append(data)
                elif name:
                    self._files[name].write(data)
                now = time.monotonic()
                if now - last_flush >= FLUSH_S:
                    self._flush()
                    last_flush = now
                if now - last_check >= DISK_CHECK_S:
                    self._check_disk(now)
                    last_check = now
            except OSError as exc:
                self._write_failed(exc)
        if self.failed is None:
            try:
                self._flush()
            except OSError as exc:
                self._write_failed(exc)

    def _tlog_records(self, record: bytes, flight_us: int | None = None) -> bytes:
        """[stamp][frame][frame]... -> [stamp][frame][stamp][frame]... of the frames kept
        (thinned by ``flight_us``, the flight clock's time; None: the stamp); bytes that are
        not whole frames as they are (never lost)."""
        stamp, data = record[:8], record[8:]
        sizes = _frame_lengths(data)
        thin = self.thinner
        if sizes is None:
            return record
        if thin is None and len(sizes) <= 1:
            return record
        stamp_us = struct.unpack(">Q", stamp)[0] if flight_us is None else flight_us
        parts, at = [], 0
        for size in sizes:
            if thin is None or thin.keep(stamp_us, data, at):
                parts.append(stamp)
                parts.append(data[at : at + size])
            at += size
        return b"".join(parts)

    def _flush(self) -> None:
        if self._rows:
            rows = np.frombuffer(b"".join(self._rows), dtype=np.float32).reshape(-1, self._width)
            self._rows = []
            if self.compress:
                data, self._previous = encode_rows(rows, self._previous)
            else:
                data = rows.tobytes()
            self._files["record"].write(data)
        for f in self._files.values():
            f.flush()

    def _check_disk(self, now: float) -> None:
        if "disk_low" in self.warned or self.failed:
            return
        try:
            free = int(self._free(self.directory))
        except OSError:
            return
        elapsed = max(now - self._t_start, 1e-6)
        rate = self.bytes_written() / elapsed  # bytes per wall second
        left = free / rate if rate > 0 else math.inf
        if free >= self.warn_free_bytes and left >= WARN_LEFT_S:
            return
        text = (
            f"disk: {free / 1e9:.2f} GB free for the flight log in {self.directory}, "
            f"{_duration(left)} at its {rate * 3600 / 1e6:.0f} MB per hour"
        )
        self._warn("disk_low", text, free_bytes=free, seconds_left=round(min(left, 1e9), 1))

    def _write_failed(self, exc: OSError) -> None:
        if self.failed is None:
            self.failed = f"{type(exc).__name__}: {exc}"
            self._warn(
                "log_write_failed",
                f"the flight log in {self.directory} cannot be written ({exc}): the flight "
                "goes on, unlogged from here",
            )
        self._rows = []

    def _warn(self, kind: str, text: str, **fields: Any) -> None:
        self.warned.add(kind)
        fields = {"reason": kind, **fields}
        if self.on_warning is not None:
            self.on_warning(text, fields)
            return
        line = {"t": round(self.clock(), 3), "kind": "warning", "text": text, **fields}
        if self.failed is None:
            with contextlib.suppress(OSError):
                self._files["events"].write((json.dumps(line) + "\n").encode())

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Drain the queue, close the files and write summary.json (if given), with the
        log's own figures under ``log``."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._writer.join()
        for f in self._files.values():
            with contextlib.suppress(OSError):
                f.close()
        if summary is not None:
            summary.setdefault("log", self.stats())
            path = self.directory / "summary.json"
            path.write_text(json.dumps(summary, indent=1, default=_jsonable))

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "lasting"
    if seconds < 3600:
        return f"about {seconds / 60:.0f} min"
    return f"about {seconds / 3600:.1f} h"


def _frame_lengths(data: bytes) -> list[int] | None:
    """Lengths of the MAVLink 1/2 frames that make up ``data``; None if it is not whole frames."""
    out, at = [], 0
    while at < len(data):
        if data[at] == 0xFD and at + 3 <= len(data):
            size = 12 + data[at + 1] + (13 if data[at + 2] & 0x01 else 0)
        elif data[at] == 0xFE and at + 2 <= len(data):
            size = 8 + data[at + 1]
        else:
            return None
        if at + size > len(data):
            return None
        out.append(size)
        at += size
    return out


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


# ---- how big it will be ----------------------------------------------------------------
FRAME_BYTES = {
    "HEARTBEAT": 21,
    "GLOBAL_POSITION_INT": 34,
    "LOCAL_POSITION_NED": 40,
    "ATTITUDE": 40,
    "SYS_STATUS": 43,
    "GPS_RAW_INT": 55,
    "EXTENDED_SYS_STATE": 14,
    "BATTERY_STATUS": 53,
    "SYSTEM_TIME": 23,
    "POSITION_TARGET_GLOBAL_INT": 62,
    "HOME_POSITION": 68,
    "SET_POSITION_TARGET_GLOBAL_INT": 65,
}
"""Bytes of a frame (MAVLink 2, unsigned, zero-trimmed) on average as the bundled SITL and
the ground station send them (a 250-vehicle flight, bench/log_size.py); others count 40."""
DEFAULT_STREAMS = {
    "HEARTBEAT": 1.0,
    "LOCAL_POSITION_NED": 4.0,
    "ATTITUDE": 4.0,
    "BATTERY_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "POSITION_TARGET_GLOBAL_INT": 1.0,
    "HOME_POSITION": 0.2,
}
"""Hz a vehicle sends per message without being asked (the bundled SITL, measured; an
ArduPilot with its SRn_ defaults sends more): the estimate's assumption."""
TLOG_RATIO = 2.4
"""The tlog's gzip ratio (level 1): 2.45 every frame, 2.36 at 2 Hz, 2.61 at 1 Hz (a
250-vehicle flight)."""
RECORD_RATIO = 8.0
"""The record's ratio, float32 rows -> record.i32.gz: 8.2 on a 250-vehicle flight (a ring
formed from random starts), 16.5 on 1,000 holding a grid for 8 minutes, 6.9 on the paper's
20 (bench/log_size.py)."""
STAMP_BYTES = 8


@dataclass(frozen=True)
class LogEstimate:
    """What a flight's log takes on disk, per second of flight."""

    tlog_bytes_s: float
    record_bytes_s: float
    telemetry_rate: float | None
    """Hz the telemetry is kept at (None: every frame)."""

    @property
    def bytes_s(self) -> float:
        return self.tlog_bytes_s + self.record_bytes_s

    @property
    def bytes_per_hour(self) -> float:
        return 3600.0 * self.bytes_s


def estimate(
    n: int,
    period_s: float,
    stream_rates: dict[str, float] | None = None,
    *,
    heartbeat_rate: float = 4.0,
    telemetry_rate: float | None = None,
    record_rate: float | None = None,
    compress: bool = True,
    signed: bool = False,
) -> LogEstimate:
    """The log's bytes per second of flight for ``n`` vehicles at T = ``period_s``: every
    vehicle's streams (``stream_rates``, Hz by message, over :data:`DEFAULT_STREAMS`), thinned
    to ``telemetry_rate`` but for :data:`CONTROL`, a setpoint per vehicle per tick and the
    ground station's HEARTBEAT to each at ``heartbeat_rate`` up, each frame behind its 8-byte
    stamp; the record's row per tick (or ``record_rate``); divided by the measured
    compression ratios when ``compress``."""
    rates = {**DEFAULT_STREAMS, **(stream_rates or {})}
    extra = 13 if signed else 0

    def kept(name: str, hz: float) -> float:
        if telemetry_rate is None or telemetry_rate <= 0 or name in CONTROL:
            return hz
        return min(hz, telemetry_rate)

    per = sum(
        kept(name, hz) * (FRAME_BYTES.get(name, 40) + extra + STAMP_BYTES)
        for name, hz in rates.items()
        if hz > 0
    )
    up = {"SET_POSITION_TARGET_GLOBAL_INT": 1.0 / period_s, "GCS_HEARTBEAT": heartbeat_rate}
    per += kept("SET_POSITION_TARGET_GLOBAL_INT", up["SET_POSITION_TARGET_GLOBAL_INT"]) * (
        FRAME_BYTES["SET_POSITION_TARGET_GLOBAL_INT"] + extra + STAMP_BYTES
    )
    per += kept("GCS_HEARTBEAT", heartbeat_rate) * (FRAME_BYTES["HEARTBEAT"] + extra + STAMP_BYTES)
    rows = 1.0 / period_s if record_rate is None else min(record_rate, 1.0 / period_s)
    record = rows * 4 * _row_size(n)
    if compress:
        per /= TLOG_RATIO
        record /= RECORD_RATIO
    return LogEstimate(n * per, record, telemetry_rate if telemetry_rate else None)


def plan(
    n: int,
    period_s: float,
    stream_rates: dict[str, float] | None = None,
    *,
    telemetry_rate: float | None = None,
    max_bytes_per_hour: float = 2e9,
    rates_hz: Iterable[float] = (10.0, 5.0, 2.0, 1.0, 0.5),
    **kwargs: Any,
) -> LogEstimate:
    """The log's estimate at the telemetry rate asked (0: every frame), or, none asked, at
    every frame if that fits ``max_bytes_per_hour``, else at the highest of ``rates_hz``
    that fits (the lowest if none does)."""
    if telemetry_rate is not None:
        return estimate(n, period_s, stream_rates, telemetry_rate=telemetry_rate, **kwargs)
    best = estimate(n, period_s, stream_rates, **kwargs)
    for rate in rates_hz:
        if best.bytes_per_hour <= max_bytes_per_hour:
            break
        best = estimate(n, period_s, stream_rates, telemetry_rate=rate, **kwargs)
    return best


# ---- reading it back -------------------------------------------------------------------
class GzipTail(io.RawIOBase):
    """A gzip file read as it is, members one after the other, and up to where it was cut
    off if its writer was killed (gzip.open raises EOFError there): what was flushed
    reads back."""

    CHUNK = 1 << 20

    def __init__(self, path: str | Path) -> None:
        self._f = open(path, "rb")  # noqa: SIM115
        self._z = zlib.decompressobj(16 + zlib.MAX_WBITS)
        self._buf = bytearray()
        self._pos = 0
        self._done = False

    def readable(self) -> bool:
        return True

    def _fill(self, n: int) -> None:
        while len(self._buf) < n and not self._done:
            chunk = self._z.unconsumed_tail or self._f.read(self.CHUNK)
            if not chunk:
                self._done = True
                break
            try:
                self._buf += self._z.decompress(chunk, self.CHUNK)
            except zlib.error:  # a torn or corrupt tail: what came before stands
                self._done = True
                break
            while self._z.eof:  # the next member, if any
                rest = self._z.unused_data
                self._z = zlib.decompressobj(16 + zlib.MAX_WBITS)
                if not rest:
                    break
                try:
                    self._buf += self._z.decompress(rest, self.CHUNK)
                except zlib.error:
                    self._done = True
                    break

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0:
            self._fill(1 << 62)
            n = len(self._buf)
        else:
            self._fill(n)
        out = bytes(self._buf[:n])
        del self._buf[:n]
        self._pos += len(out)
        return out

    def tell(self) -> int:
        return self._pos

    def close(self) -> None:
        self._f.close()
        super().close()


def tlog_path(directory: str | Path) -> Path:
    """A log directory's tlog (flight.tlog.gz, else flight.tlog); a file as it is."""
    p = Path(directory)
    if p.is_file():
        return p
    gz = p / TLOG_GZ
    return gz if gz.exists() else p / TLOG_PLAIN


def tlog_bytes(directory: str | Path) -> bytes:
    """The plain .tlog bytes of a log directory's tlog (or of a tlog file), compressed or
    not, up to where a killed writer left it."""
    path = tlog_path(directory)
    if path.suffix == ".gz":
        with GzipTail(path) as f:
            return f.read()
    return path.read_bytes()


def open_tlog(directory: str | Path, **kwargs: Any):
    """A pymavlink reader (``mavutil.mavlogfile``: ``recv_match``, ``recv_msg``) of a log
    directory's tlog or of a tlog file, compressed or not. For a flight.tlog.gz this is
    pymavlink's own tlog reader over the decompressed stream; the shell's equivalent is
    ``gunzip -k flight.tlog.gz``, after which any tlog tool reads flight.tlog."""
    from pymavlink import mavutil

    path = tlog_path(directory)
    if path.suffix != ".gz":
        return mavutil.mavlink_connection(str(path), **kwargs)
    conn = mavutil.mavlogfile(str(path), **kwargs)
    conn.f.close()
    conn.f = GzipTail(path)
    return conn


def record_path(directory: str | Path) -> Path:
    """A log directory's record file: record.i32.gz, else record.f32."""
    d = Path(directory)
    gz = d / RECORD_GZ
    return gz if gz.exists() else d / RECORD_PLAIN


@dataclass
class Record:
    """A flight record read back: scalars (T,) and blocks (T, N, width)."""

    header: dict[str, Any]
    scalars: dict[str, np.ndarray]
    blocks: dict[str, np.ndarray]

    @property
    def vehicle_ids(self) -> list[int]:
        return list(self.header["vehicle_ids"])


def _read_rows(directory: Path, header: dict[str, Any]) -> np.ndarray:
    width = header["row_floats"]
    if header.get("encoding") is None:
        raw = np.fromfile(directory / RECORD_PLAIN, dtype=np.float32)
        return raw[: (raw.size // width) * width].reshape(-1, width).astype(float)
    if header["encoding"] != "int32-delta-planes-gzip":
        raise ValueError(f"unknown record encoding {header['encoding']!r}")
    row_bytes = 4 * width
    parts, previous, pending = [], np.zeros(width, dtype=np.uint32), b""
    with GzipTail(directory / header.get("file", RECORD_GZ)) as f:
        while chunk := f.read(max(row_bytes, 1 << 22) // row_bytes * row_bytes):
            pending += chunk
            whole = len(pending) // row_bytes * row_bytes
            rows, previous = decode_rows(pending[:whole], width, previous)
            pending = pending[whole:]
            parts.append(rows)
    return np.concatenate(parts) if parts else np.empty((0, width))


def read_record(directory: Path) -> Record:
    """Read record.json + the record (record.i32.gz or record.f32); a torn last row (a
    killed process) is dropped."""
    directory = Path(directory)
    header = json.loads((directory / "record.json").read_text())
    rows = _read_rows(directory, header)
    scalars = {name: rows[:, i] for i, name in enumerate(header["scalars"])}
    n = len(header["vehicle_ids"])
    at = len(header["scalars"])
    blocks = {}
    for name, w in header["per_vehicle"]:
        blocks[name] = rows[:, at : at + n * w].reshape(-1, n, w)
        at += n * w
    return Record(header=header, scalars=scalars, blocks=blocks)


def read_events(directory: Path) -> list[dict[str, Any]]:
    """events.jsonl as a list; a torn last line is dropped."""
    out = []
    path = Path(directory) / "events.jsonl"
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return out
