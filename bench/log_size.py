"""Benchmark: the flight log's bytes per hour of flight, by file and by message type.

Run by hand (not part of the test suite):

    python3 bench/log_size.py fly --count 250 --hold 120   # fly (embedded SITL), then measure
    python3 bench/log_size.py LOGDIR [LOGDIR ...]          # measure logs already flown
    python3 bench/log_size.py --rewrite LOGDIR             # a log again at each telemetry rate

``fly`` writes a mission (a random start, a square grid held ``--hold`` s, land) and flies
it with ``swarmgcs fly``; a LOGDIR is measured as it is: each file's bytes per hour of
flight (the span of the tlog's stamps) and per vehicle-second, the tlog's frames by
message type and direction (decompressed bytes), and the estimate ``fly`` would print
(``flightlog.estimate``). ``--rewrite`` writes a log's tlog frames (with their stamps) and
record rows through this tree's FlightLog again, at every frame and at each of
``--rates``, and prints what each would take per hour of flight, per vehicle-second, and
extrapolated to 1,000 and 2,000 vehicles (bytes per vehicle-second times N: every stream
is per vehicle). Truth.csv (the embedded SITL's own truth, 10 Hz, CSV) is listed but not
part of the flight log a field laptop keeps: real vehicles have none.

Results here (2 cores shared with other work, one run each, T = 0.1 s, the bundled SITL's
default streams plus GLOBAL_POSITION_INT at 20 Hz; per hour and per vehicle-second of
flight, the record's mission time; GB = 10^9 bytes):

- Before (flight.tlog, record.f32 uncompressed), ``python3 bench/log_size.py LOGDIR`` of
  a 250-vehicle ring held 90 s (173 s of flight): tlog 93.5 MB, record 18.5 MB: 2.33 GB
  per hour, 2,588 B per vehicle-second (tlog 2,161, record 427); truth.csv 0.62 GB per
  hour more. By type GLOBAL_POSITION_INT 38 %, our SET_POSITION_TARGET_GLOBAL_INT 23 %,
  LOCAL_POSITION_NED and ATTITUDE 9 % each, our HEARTBEATs 5 %. At 2,000: 18.6 GB/h.
- That log rewritten, ``python3 bench/log_size.py --rewrite LOGDIR`` (tlog + record, B per
  vehicle-second; GB/h at 250 / 1,000 / 2,000 = that times N):
  every frame 881 + 52 = 933 (0.84 / 3.36 / 6.72); 10 Hz 721 (0.65 / 2.60 / 5.19);
  5 Hz 583 (0.53 / 2.10 / 4.20); 2 Hz 368 (0.33 / 1.32 / 2.65); 1 Hz 264
  (0.24 / 0.95 / 1.90); 0.5 Hz 182 (0.16 / 0.66 / 1.31). Writer thread CPU 0.09-0.16 ms
  per vehicle-second.
- Flown, ``python3 bench/log_size.py fly --count 250 --hold 120``: 162 s of flight, every
  frame (fly's choice), 36 MB: 0.80 GB per hour, 889 B per vehicle-second (tlog 858,
  record 30); fly estimated 0.98 GB per hour.
- Flown, ``python3 bench/log_size.py fly --count 1000 --hold 540``: 636 s of mission (610 s
  of record), telemetry at 2 Hz (fly's choice), 146 MB: 0.83-0.86 GB per hour, 239 B per
  vehicle-second (tlog 221, record 18); fly estimated 1.54 GB per hour. That ground
  station missed 3,472 ticks and lost about half the 1 Hz status in the sockets; truth.csv
  took 450 MB more.
"""

from __future__ import annotations

import argparse
import collections
import json
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarmgcs import flightlog
from swarmgcs.flightlog import FlightLog, read_record, tlog_bytes

ROOT = Path(__file__).resolve().parents[1]
LOG_FILES = ("flight.tlog", "record.", "events.jsonl", "summary.json")
"""The flight log's own files (not the figures, the SITL's log or its truth.csv)."""
MISSION = """# bench/log_size.py: {count} vehicles, a square grid held {hold:g} s
name = "log{count}"
[sitl]
count = {count}
layout = "random"
spread = {spread:.0f}
min_separation = 4.0
seed = 3
base_port = {port}
[control]
T = 0.1
k_v = 0.3
r_s = 3.0
[[stage]]
kind = "takeoff"
altitude = 8.0
timeout = 120.0
[[stage]]
kind = "formation"
name = "grid"
shape = "square"
spacing = 5.0
altitude = 15.0
tolerance = 1.0
hold = {hold:g}
timeout = {timeout:g}
[[stage]]
kind = "land"
timeout = 180.0
[safety]
geofence_radius = 800.0
abort_separation = 1.0
"""


def frames(data: bytes):
    """(stamp us, frame bytes) of every tlog record."""
    at = 0
    while at + 9 < len(data):
        stamp = struct.unpack_from(">Q", data, at)[0]
        f = at + 8
        if data[f] == 0xFD:
            size = 12 + data[f + 1] + (13 if data[f + 2] & 1 else 0)
        elif data[f] == 0xFE:
            size = 8 + data[f + 1]
        else:
            return
        yield stamp, data[f : f + size]
        at = f + size


def msg_of(frame: bytes) -> tuple[int, int]:
    if frame[0] == 0xFD:
        return frame[5], frame[7] | frame[8] << 8 | frame[9] << 16
    return frame[3], frame[5]


def span_s(data: bytes) -> float:
    first = last = None
    for stamp, _ in frames(data):
        first = stamp if first is None else first
        last = stamp
    return (last - first) / 1e6 if first is not None else 0.0


def measure(d: Path) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mav

    header = json.loads((d / "record.json").read_text())
    n = len(header["vehicle_ids"])
    data = tlog_bytes(d)
    by: collections.Counter[tuple[str, str]] = collections.Counter()
    count: collections.Counter[tuple[str, str]] = collections.Counter()
    first = last = None
    for stamp, frame in frames(data):
        first = stamp if first is None else first
        last = stamp
        sysid, msgid = msg_of(frame)
        cls = mav.mavlink_map.get(msgid)
        key = ("out" if sysid == 255 else "in", cls.msgname if cls else str(msgid))
        by[key] += len(frame) + 8
        count[key] += 1
    wall = (last - first) / 1e6 if first is not None else float("nan")
    t = read_record(d).scalars["t"]
    dur = float(t[-1] - t[0]) if t.size > 1 else wall
    print(
        f"{d}: {n} vehicles, {dur:.0f} s of flight (the record's mission time; tlog {wall:.0f} s)"
    )
    total = 0
    for f in sorted(d.iterdir()):
        if f.is_file():
            size = f.stat().st_size
            if f.name.startswith(LOG_FILES):
                total += size
            per_h = size / dur * 3600
            print(
                f"  {f.name:16s} {size / 1e6:9.2f} MB  {per_h / 1e9:7.3f} GB/h  "
                f"{size / dur / n:8.1f} B per vehicle-second"
            )
    per_vs = total / dur / n
    print(
        f"  the log ({', '.join(LOG_FILES)}): {total / dur * 3600 / 1e9:.3f} GB per hour, "
        f"{per_vs:.0f} B per vehicle-second; at 1,000 vehicles {per_vs * 3600e3 / 1e9:.2f} "
        f"GB/h, at 2,000 {per_vs * 7200e3 / 1e9:.2f} GB/h"
    )
    raw = sum(by.values())
    print(f"  tlog decompressed {raw / 1e6:.1f} MB ({raw / dur / n:.0f} B per vehicle-second)")
    for (way, name), b in by.most_common(14):
        print(
            f"    {way:3s} {name:32s} {100 * b / raw:5.1f} %  {count[way, name] / dur / n:6.2f} "
            "per vehicle-second"
        )
    summary = d / "summary.json"
    if summary.exists():
        log = json.loads(summary.read_text()).get("log")
        if log:
            print(f"  summary log: {log}")


def rewrite(d: Path, rates: list[float | None]) -> None:
    """The log's frames and rows through this tree's FlightLog again, at each rate."""
    header = json.loads((d / "record.json").read_text())
    ids = header["vehicle_ids"]
    n = len(ids)
    data = tlog_bytes(d)
    rec = read_record(d)
    t = rec.scalars["t"]
    dur = float(t[-1] - t[0]) if t.size > 1 else span_s(data)  # s of flight
    records = [struct.pack(">Q", s) + bytes(f) for s, f in frames(data)]
    rows = np.concatenate(
        [np.column_stack([rec.scalars[k] for k in header["scalars"]])]
        + [
            rec.blocks[name].reshape(rec.blocks[name].shape[0], -1)
            for name, _ in header["per_vehicle"]
        ],
        axis=1,
    ).astype(np.float32)
    print(f"{d}: {n} vehicles, {len(records)} frames and {rows.shape[0]} rows over {dur:.0f} s")
    for rate in rates:
        with tempfile.TemporaryDirectory() as tmp:
            log = FlightLog(
                Path(tmp), ids, origin=(0, 0, 0), mission_name="r", stage_names=["a"],
                telemetry_rate=rate,
            )  # fmt: skip
            t0 = time.process_time()
            for r in records:  # the writer thread's own work, in this thread: its CPU
                out = log._tlog_records(r)
                if out:
                    log._files["tlog"].write(out)
            for k in range(0, rows.shape[0], 5):  # flushed as the writer does, 5 rows a time
                log._rows = [row.tobytes() for row in rows[k : k + 5]]
                log._flush()
            cpu = time.process_time() - t0
            log.close()
            tlog = (Path(tmp) / flightlog.TLOG_GZ).stat().st_size
            record = (Path(tmp) / flightlog.RECORD_GZ).stat().st_size
        per = (tlog + record) / dur / n
        label = "every frame" if rate is None else f"{rate:g} Hz"
        print(
            f"  {label:12s} tlog {tlog / dur / n:6.0f} + record {record / dur / n:5.0f} = "
            f"{per:6.0f} B per vehicle-second: {per * 3600 * n / 1e9:.3f} GB/h here, "
            f"{per * 3600e3 / 1e9:.2f} at 1,000, {per * 7200e3 / 1e9:.2f} at 2,000; writer CPU "
            f"{cpu / dur * 1e3 / n:.2f} ms per vehicle-second"
        )


def fly(count: int, hold: float, port: int) -> Path:
    spread = max(40.0, 8.0 * count**0.5)
    with tempfile.TemporaryDirectory() as tmp:
        mission = Path(tmp) / f"log{count}.toml"
        mission.write_text(
            MISSION.format(count=count, hold=hold, spread=spread, port=port, timeout=hold + 400)
        )
        log_dir = ROOT / "flights" / "bench"
        before = set(log_dir.glob("*")) if log_dir.exists() else set()
        cmd = [sys.executable, "-m", "swarmgcs", "fly", str(mission), "--log-dir", str(log_dir),
               "--no-report"]  # fmt: skip
        print(" ".join(cmd))
        subprocess.run(cmd, cwd=ROOT, check=False)
    (new,) = set(log_dir.glob("*")) - before
    return new


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", nargs="+", help="'fly', or log directories")
    ap.add_argument("--count", type=int, default=250)
    ap.add_argument("--hold", type=float, default=120.0)
    ap.add_argument("--base-port", type=int, default=35000)
    ap.add_argument("--rewrite", action="store_true", help="rewrite each log at each rate")
    ap.add_argument("--rates", default="10,5,2,1,0.5", help="Hz, comma-separated")
    a = ap.parse_args()
    dirs = [fly(a.count, a.hold, a.base_port)] if a.what == ["fly"] else [Path(p) for p in a.what]
    rates: list[float | None] = [None, *(float(x) for x in a.rates.split(","))]
    for d in dirs:
        if a.rewrite:
            rewrite(d, rates)
        else:
            measure(d)


if __name__ == "__main__":
    main()
