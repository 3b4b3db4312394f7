"""The flight log of a real (simulated) flight, in virtual time: its bytes per vehicle-second
under a bound, compressed and thinned, the estimate ``fly`` prints within a factor of what
was written, the compressed tlog read back by pymavlink with every frame the log kept,
``swarmgcs report`` on it, and a disk running low said once through the runner (issue 15
item 7). The bundled simulator in process (tests/inprocess.py, tests/virtualtime.py)."""

from __future__ import annotations

import asyncio
import dataclasses
import io
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from inprocess import InProcessSitl, flying
from virtualtime import run_virtual

from swarmgcs import flightlog, fly, report
from swarmgcs import mission as mission_mod
from swarmgcs.flightlog import open_tlog, read_events, read_record
from swarmgcs.link.gcs import GroundStation
from swarmgcs.link.ports import free_udp_block
from swarmgcs.runner import Runner

MISSION = """
name = "log-size"
[sitl]
params.LAND_SPEED = 150  # land at 1.5 m/s (default 0.5): not what this tests
count = 6
home = [47.397742, 8.545594, 488.0]
layout = "grid"
spread = 15.0
seed = 2
[control]
T = 0.1
k_v = 0.3
[[stage]]
kind = "takeoff"
altitude = 5.0
timeout = 40.0
[[stage]]
kind = "formation"
name = "square"
shape = "square"
spacing = 6.0
altitude = 8.0
tolerance = 0.5
hold = 20.0
timeout = 90.0
[[stage]]
kind = "land"
timeout = 60.0
{log}
"""
RATES = {"GLOBAL_POSITION_INT": 20.0, "SYS_STATUS": 1.0, "GPS_RAW_INT": 1.0,
         "EXTENDED_SYS_STATE": 2.0}  # fmt: skip
"""What ``fly`` asks of each vehicle at T = 0.1 s on a network (mission.plan_streams)."""
ROOT = Path(__file__).resolve().parents[1]
EPOCH = 1.7e9
"""s: the tlog's stamps are the virtual clock's, from here (pymavlink wants a Unix time)."""


class Tee:
    """The runner's log: every row and event to each of several flight logs."""

    def __init__(self, *logs: flightlog.FlightLog) -> None:
        self.logs = logs

    def tick(self, *args, **kwargs) -> None:
        for log in self.logs:
            log.tick(*args, **kwargs)

    def event(self, kind: str, **fields) -> None:
        for log in self.logs:
            log.event(kind, **fields)


async def fly_logged(path: Path, logs: dict[str, tuple[str, dict]]) -> dict:
    """Fly the mission at ``path`` once, logged into each of ``logs`` (label -> (directory,
    FlightLog keywords: ``telemetry_rate``, ``free_bytes``)) as ``fly`` makes its log."""
    m = mission_mod.load(path)
    sim = InProcessSitl.for_mission(m)
    loop = asyncio.get_running_loop()
    async with (
        GroundStation(origin=m.sitl.home, stream_rates=RATES) as gcs,
        flying(sim, gcs),
    ):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        made = {}
        for label, (directory, kw) in logs.items():
            rate = kw.get("telemetry_rate")
            est = fly.log_plan(dataclasses.replace(m, log=dataclasses.replace(
                m.log, telemetry_rate=rate)), len(ids), RATES)  # fmt: skip
            log = fly.make_flight_log(
                m, Path(directory), ids, m.sitl.home, est,
                free_bytes=kw.get("free_bytes", lambda d: 10**12),
                clock=lambda: EPOCH + loop.time(),
            )  # fmt: skip
            gcs.add_tap(log.tlog)
            made[label] = (log, est)
        out = io.StringIO()
        runner = Runner(m, gcs, ids, out=out, log=Tee(*(log for log, _ in made.values())))
        for log, _ in made.values():
            log.on_warning = fly.warn_through(runner, loop)
        t0 = loop.time()
        summary = await runner.run()
        await asyncio.sleep(0)  # a warning the writer posted runs on the loop
        flown = loop.time() - t0
    result = {}
    for label, (log, est) in made.items():
        log.close(dict(summary))
        result[label] = {"summary": summary, "said": out.getvalue(), "est": est, "n": len(ids),
                         "flown_s": flown, "dir": Path(logs[label][0]),
                         "log_rate": log.telemetry_rate}  # fmt: skip
    return result


def write(tmp_path: Path, log: str = "") -> Path:
    path = tmp_path / "log_size.toml"
    path.write_text(MISSION.format(log=log))
    return path


def log_bytes(d: Path) -> int:
    return sum(f.stat().st_size for f in d.iterdir() if f.name.startswith(("flight.", "record.")))


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    """One flight logged four times: with every frame (the default at 6 vehicles), at 2 Hz, at
    the rate ``fly`` would choose for 2,000 vehicles, and every frame on a disk with 0.3 GB
    free (its warning level is 1 GB)."""
    tmp = tmp_path_factory.mktemp("flights")
    at_2000 = fly.log_plan(mission_mod.load(write(tmp)), 2000, RATES).telemetry_rate
    logs = {
        "every": (tmp / "every", {}),
        "2hz": (tmp / "2hz", {"telemetry_rate": 2.0}),
        "2000": (tmp / "2000", {"telemetry_rate": at_2000}),
        "low": (tmp / "low", {"free_bytes": lambda d: 300_000_000}),
    }
    flightlog_check = flightlog.DISK_CHECK_S
    flightlog.DISK_CHECK_S = 0.0  # every item the writer handles
    try:
        return run_virtual(fly_logged(write(tmp), logs), timeout=600.0)
    finally:
        flightlog.DISK_CHECK_S = flightlog_check


def test_the_log_per_vehicle_second_is_under_its_bound(flights):
    """The field laptop's target, 2 GB an hour at 2,000 vehicles, is 278 B per vehicle-second:
    at the telemetry rate ``fly`` chooses for 2,000 vehicles the log is under it. Measured
    here (the bundled SITL's streams, T = 0.1 s, 6 vehicles): about 740 B every frame, 320 at
    2 Hz, 160 at the rate for 2,000 (0.5 Hz)."""
    per = {}
    for label, f in flights.items():
        assert f["summary"]["result"] == "ok", f["said"][-2000:]
        per[label] = log_bytes(f["dir"]) / (f["n"] * f["flown_s"])
    assert per["every"] < 1100
    assert per["2hz"] < 0.5 * per["every"]
    assert per["2000"] < 278, per


def test_the_estimate_is_within_a_factor_of_what_was_written(flights):
    for f in flights.values():
        measured = log_bytes(f["dir"]) / f["flown_s"]
        assert 0.5 < f["est"].bytes_s / measured < 2.0, (f["est"], measured)
    assert flights["every"]["est"].telemetry_rate is None  # 6 vehicles: every frame fits
    assert flights["2hz"]["est"].telemetry_rate == 2.0


def _kinds(directory: Path) -> dict[tuple[str, str], int]:
    """(message type, "gcs" or "vehicle") -> frames, read by pymavlink from the tlog."""
    reader = open_tlog(directory)
    kinds: dict[tuple[str, str], int] = {}
    while (m := reader.recv_match()) is not None:
        key = (m.get_type(), "gcs" if m.get_srcSystem() == 255 else "vehicle")
        kinds[key] = kinds.get(key, 0) + 1
    return kinds


def test_the_compressed_tlog_holds_every_frame_kept_and_pymavlink_reads_them(flights):
    """The same flight logged whole and thinned: pymavlink reads every frame each log kept,
    and the thinned ones hold every control frame the whole one does."""
    whole = _kinds(flights["every"]["dir"])
    f = flights["every"]
    assert whole[("GLOBAL_POSITION_INT", "vehicle")] / (f["n"] * f["flown_s"]) > 15  # 20 Hz
    assert whole[("COMMAND_ACK", "vehicle")] >= f["n"] * 3  # GUIDED, arm, take-off at least
    for label in ("2hz", "2000"):
        f = flights[label]
        kinds = _kinds(f["dir"])
        stats = json.loads((f["dir"] / "summary.json").read_text())["log"]
        assert ("BAD_DATA", "vehicle") not in kinds
        assert sum(kinds.values()) == stats["frames_seen"] - stats["frames_thinned"]
        for key in (("COMMAND_LONG", "gcs"), ("COMMAND_ACK", "vehicle"),
                    ("HEARTBEAT", "vehicle"), ("STATUSTEXT", "vehicle"),
                    ("PARAM_VALUE", "vehicle"), ("EXTENDED_SYS_STATE", "vehicle")):  # fmt: skip
            assert kinds.get(key) == whole.get(key), key
        rate = flights[label]["log_rate"]
        per_vehicle = kinds[("GLOBAL_POSITION_INT", "vehicle")] / (f["n"] * f["flown_s"])
        assert 0.75 * rate < per_vehicle <= 1.2 * rate, (label, per_vehicle)


def test_report_and_the_record_read_the_compressed_log(flights):
    d = flights["2hz"]["dir"]
    rec = read_record(d)
    formation = rec.scalars["stage"] == 1
    assert formation.sum() > 10 * 20  # every tick of the square (T = 0.1 s, 20 s held)
    assert abs(float(np.median(np.diff(rec.scalars["t"][formation]))) - 0.1) < 1e-3
    assert np.isfinite(rec.blocks["setpoint_position"][formation]).all()
    assert (d / "record.i32.gz").exists() and not (d / "record.f32").exists()
    figures = report.write_figures(d)
    assert len(figures) >= 5


def test_a_disk_running_low_is_said_once_through_the_runner(flights):
    f = flights["low"]
    assert f["summary"]["result"] == "ok", f["said"][-2000:]
    lines = [line for line in f["said"].splitlines() if "disk:" in line]
    assert len(lines) == 1 and "0.30 GB free" in lines[0], f["said"][-2000:]
    assert str(f["dir"]) in lines[0]
    for label in ("every", "2hz", "low"):  # the runner's events go to every log of the tee
        warnings = [e for e in read_events(flights[label]["dir"]) if e.get("reason") == "disk_low"]
        assert len(warnings) == 1 and warnings[0]["kind"] == "warning"
    stats = json.loads((f["dir"] / "summary.json").read_text())["log"]
    assert stats["warnings"] == ["disk_low"]


def test_fly_states_the_size_per_hour_and_warns_when_the_disk_is_short(tmp_path):
    m = mission_mod.load(write(tmp_path))
    est = fly.log_plan(m, 2000, RATES)
    assert est.telemetry_rate is not None and est.bytes_per_hour <= 2e9  # thinned to fit
    lines = fly.describe_log(m, est, tmp_path, 200 * 10**9)
    assert len(lines) == 1 and lines[0].startswith("log: about ")
    assert "per hour in " in lines[0] and "200.0 GB free" in lines[0]
    assert f"telemetry at {est.telemetry_rate:g} Hz" in lines[0]
    short = fly.describe_log(m, est, tmp_path, int(est.bytes_s * 60))  # a minute of it
    assert short[1].startswith("warning: the free space holds about 1 min of this log and the")
    hour = fly.describe_log(m, est, tmp_path, int(est.bytes_s * 1800))  # half an hour
    assert hour[1] == "warning: the free space holds about 30 min of this log"


@pytest.mark.slow  # real time over UDP: the embedded SITL
@pytest.mark.timeout(180)
def test_the_log_of_a_ground_station_killed_mid_flight_reads_back_to_near_the_kill(tmp_path):
    """`swarmgcs fly` gets SIGKILL in the formation stage: its compressed tlog and record,
    never closed (no gzip trailer), read back to within about a second of the kill."""
    mission = write(tmp_path)
    text = mission.read_text().replace("seed = 2", f"seed = 2\nbase_port = {_port()}")
    mission.write_text(text)
    fly_proc = subprocess.Popen(
        [sys.executable, "-m", "swarmgcs", "fly", str(mission), "--log-dir", str(tmp_path / "f"),
         "--no-report"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
    )  # fmt: skip
    assert fly_proc.stdout is not None
    said, last_t = [], None
    try:
        for line in fly_proc.stdout:
            said.append(line)
            if line.startswith("[") and " square " in line:
                last_t = float(line[1:].split("s]")[0])
                if last_t > 12.0:  # several seconds into the formation stage
                    break
        else:
            raise AssertionError("".join(said[-30:]))
        fly_proc.send_signal(signal.SIGKILL)
        killed = time.time()
        fly_proc.wait(10)
    finally:
        if fly_proc.poll() is None:
            fly_proc.kill()
    (flight,) = (tmp_path / "f").iterdir()
    rec = read_record(flight)
    assert rec.scalars["t"][-1] > last_t - 1.5
    reader = open_tlog(flight)
    kinds, stamp = {}, 0.0
    while (m := reader.recv_msg()) is not None:
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
        stamp = m._timestamp
    assert "BAD_DATA" not in kinds and kinds["SET_POSITION_TARGET_GLOBAL_INT"] > 6 * 10 * 3
    assert killed - stamp < 1.5
    assert [e["kind"] for e in read_events(flight)][:1] == ["stage"]


def _port() -> int:
    return free_udp_block(6, 28600)


@pytest.mark.parametrize(
    ("log", "problem"),
    [
        ("telemetry_rate = -1.0", "key 'log.telemetry_rate': must be at least 0.0"),
        ("record_rate = 0", "key 'log.record_rate': must be greater than 0"),
        ("compress = 1", "key 'log.compress': must be true or false"),
        ("max_gb = 2", "key 'log.max_gb': unknown key"),
    ],
)
def test_a_wrong_log_key_is_refused_by_file_line_and_key(tmp_path, log, problem):
    path = write(tmp_path, f"[log]\n{log}")
    with pytest.raises(mission_mod.MissionError) as err:
        mission_mod.load(path)
    assert problem in str(err.value) and f"{path}:" in str(err.value)


def test_the_log_keys_are_read(tmp_path):
    log = "[log]\ntelemetry_rate = 0\nrecord_rate = 5\ncompress = false"
    m = mission_mod.load(write(tmp_path, log))
    assert (m.log.telemetry_rate, m.log.record_rate, m.log.compress) == (0.0, 5.0, False)
    est = fly.log_plan(m, 2000, RATES)
    assert est.telemetry_rate is None  # 0: every frame, whatever the budget
    assert est.record_bytes_s == pytest.approx(5 * 4 * (5 + 15 * 2000))  # uncompressed, 5 Hz
