"""The flight log: one directory per flight, written as the flight goes.

    flight.tlog     every MAVLink frame in and out, whole, each behind an 8-byte
                    big-endian microsecond timestamp (the .tlog format that
                    pymavlink's mavlogdump and MAVProxy read)
    record.f32      the flight record: one fixed-size float32 row per tick
    record.json     what the columns of record.f32 are (written first)
    events.jsonl    runner events, one JSON object per line
    summary.json    the result, written at the end

The tick loop never waits on the disk: :meth:`FlightLog.tick`, :meth:`tlog` and
:meth:`event` hand their bytes to a writer thread, which flushes at least every
:data:`FLUSH_S` seconds, so a killed process loses at most the last second.
"""

from __future__ import annotations

import json
import queue
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FLUSH_S = 0.5
"""s: the writer thread flushes every file at least this often."""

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


def _row_size(n: int) -> int:
    return len(SCALARS) + n * sum(w for _, w in PER_VEHICLE)


class FlightLog:
    """Writes one flight's log directory. Use as a context manager or call close()."""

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
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.n = len(vehicle_ids)
        self.clock = clock
        header = {
            "mission": mission_name,
            "vehicle_ids": list(vehicle_ids),
            "origin": list(origin),
            "stages": list(stage_names),
            "stage_kinds": list(stage_kinds or [""] * len(stage_names)),
            "scalars": list(SCALARS),
            "per_vehicle": [[name, width] for name, width in PER_VEHICLE],
            "row_floats": _row_size(self.n),
            "dtype": "float32",
        }
        (self.directory / "record.json").write_text(json.dumps(header, indent=1))
        self._files = {
            "record": open(self.directory / "record.f32", "ab"),  # noqa: SIM115
            "tlog": open(self.directory / "flight.tlog", "ab"),  # noqa: SIM115
            "events": open(self.directory / "events.jsonl", "ab"),  # noqa: SIM115
        }
        self._queue: queue.SimpleQueue[tuple[str, bytes] | None] = queue.SimpleQueue()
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
        """One row: scalars plus each PER_VEHICLE block as an (N, width) array (NaN = unknown)."""
        row = np.empty(_row_size(self.n), dtype=np.float32)
        row[: len(SCALARS)] = (t, stage, rms_error_m, max_error_m, min_separation_m)
        at = len(SCALARS)
        for name, width in PER_VEHICLE:
            block = blocks.get(name)
            size = self.n * width
            row[at : at + size] = np.nan if block is None else np.asarray(block).reshape(-1)
            at += size
        self.rows += 1
        self._queue.put(("record", row.tobytes()))

    def tlog(self, data: bytes, t: float | None = None) -> None:
        """Whole MAVLink frames (either direction, from any transport), stamped with wall
        time in us.

        One call may carry several frames (a datagram, or what one stream read completed);
        the writer thread gives each frame its own timestamp, as the .tlog format (one
        frame per record) requires."""
        stamp = int((self.clock() if t is None else t) * 1e6)
        self._queue.put(("tlog", struct.pack(">Q", stamp) + bytes(data)))

    def event(self, kind: str, **fields: Any) -> None:
        """One runner event: {"t": wall time, "kind": ..., **fields} on its own line."""
        record = {"t": round(self.clock(), 3), "kind": kind, **fields}
        self._queue.put(("events", (json.dumps(record, default=_jsonable) + "\n").encode()))

    # ---- the writer thread -----------------------------------------------------------
    def _write_loop(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=FLUSH_S)
            except queue.Empty:
                item = ("", b"")
            if item is None:
                break
            name, data = item
            if name == "tlog":
                data = _one_record_per_frame(data)
            if name:
                self._files[name].write(data)
            if time.monotonic() - last_flush >= FLUSH_S:
                for f in self._files.values():
                    f.flush()
                last_flush = time.monotonic()
        for f in self._files.values():
            f.flush()

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Drain the queue, close the files and write summary.json (if given)."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._writer.join()
        for f in self._files.values():
            f.close()
        if summary is not None:
            path = self.directory / "summary.json"
            path.write_text(json.dumps(summary, indent=1, default=_jsonable))

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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


def _one_record_per_frame(record: bytes) -> bytes:
    """[stamp][frame][frame]... -> [stamp][frame][stamp][frame]...; other bytes as they are."""
    stamp, data = record[:8], record[8:]
    sizes = _frame_lengths(data)
    if sizes is None or len(sizes) <= 1:
        return record
    parts, at = [], 0
    for size in sizes:
        parts.append(stamp + data[at : at + size])
        at += size
    return b"".join(parts)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


@dataclass
class Record:
    """A flight record read back: scalars (T,) and blocks (T, N, width)."""

    header: dict[str, Any]
    scalars: dict[str, np.ndarray]
    blocks: dict[str, np.ndarray]

    @property
    def vehicle_ids(self) -> list[int]:
        return list(self.header["vehicle_ids"])


def read_record(directory: Path) -> Record:
    """Read record.json + record.f32; a torn last row (killed process) is dropped."""
    directory = Path(directory)
    header = json.loads((directory / "record.json").read_text())
    width = header["row_floats"]
    raw = np.fromfile(directory / "record.f32", dtype=np.float32)
    rows = raw[: (raw.size // width) * width].reshape(-1, width).astype(float)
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
