"""The flight log writes as it goes, reads back, its compressed tlog parses with pymavlink
frame for frame, a log cut off mid-stream reads back to its last flush, the telemetry is
thinned but never the control frames, and a disk running out is said once."""

from __future__ import annotations

import gzip
import json
import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarmgcs import flightlog
from swarmgcs.flightlog import (
    FlightLog,
    Thinner,
    open_tlog,
    read_events,
    read_record,
    tlog_bytes,
)


def _log(tmp_path, n=3, **kwargs):
    return FlightLog(
        tmp_path,
        [1, 2, 3][:n],
        origin=(47.0, 8.0, 500.0),
        mission_name="t",
        stage_names=["a"],
        **kwargs,
    )


def _types(reader) -> list[str]:
    out = []
    while (m := reader.recv_match()) is not None:
        out.append(m.get_type())
    return out


@pytest.mark.parametrize("compress", [True, False])
def test_record_round_trip(tmp_path, compress):
    log = _log(tmp_path, compress=compress)
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(5, 3, 3)) * 300.0
    for k in range(5):
        log.tick(k * 0.1, 1, 0.5 - k * 0.1, 1.0, 3.3, position=pos[k], goal=pos[k] + 1)
    log.event("stage", name="square", index=1)
    log.close({"result": "ok"})
    assert (tmp_path / ("record.i32.gz" if compress else "record.f32")).exists()
    rec = read_record(tmp_path)
    tol = 0.5e-3 if compress else 1e-4  # thousandths (mm) compressed, float32 plain
    np.testing.assert_allclose(rec.scalars["t"], np.arange(5) * 0.1, atol=1e-6)
    np.testing.assert_allclose(rec.scalars["stage"], 1.0)
    np.testing.assert_allclose(rec.blocks["position"], pos, atol=tol)
    np.testing.assert_allclose(rec.blocks["goal"], pos + 1, atol=tol)
    assert np.isnan(rec.blocks["velocity"]).all()
    assert read_events(tmp_path)[0]["name"] == "square"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["result"] == "ok" and summary["log"]["rows"] == 5


def test_row_codes_survive_wrapping_nan_and_the_extremes():
    rows = np.array(
        [[0.0, np.nan, 2147.0, -2147.0], [np.inf, 1.234, -0.0015, 1e9], [-1e9, 0.0, np.nan, 5.0]],
        dtype=np.float32,
    )
    data, last = flightlog.encode_rows(rows, np.zeros(4, dtype=np.uint32))
    back, last2 = flightlog.decode_rows(data, 4, np.zeros(4, dtype=np.uint32))
    assert (last == last2).all()
    want = np.array(
        [
            [0.0, np.nan, 2147.0, -2147.0],
            [np.nan, 1.234, -0.002, 2147483.647],
            [-2147483.647, 0, np.nan, 5],
        ]
    )
    np.testing.assert_allclose(back, want, atol=1e-3)


def test_the_compressed_tlog_is_read_by_pymavlink_frame_for_frame(tmp_path):
    log = _log(tmp_path)
    mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    for i in range(10):
        msg = mavlink.MAVLink_global_position_int_message(i, 473977420, 85455940, 0, i, 0, 0, 0, 0)
        log.tlog(msg.pack(mav), t=1000.0 + i)
    log.close()
    path = tmp_path / "flight.tlog.gz"
    assert path.exists() and not (tmp_path / "flight.tlog").exists()
    reader = open_tlog(tmp_path)
    got = []
    while (m := reader.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        got.append((m.get_srcSystem(), m.relative_alt, round(m._timestamp, 3)))
    assert got == [(3, i, 1000.0 + i) for i in range(10)]
    # gunzip -k flight.tlog.gz gives the plain tlog that any tool (mavutil too) reads
    plain = tmp_path / "plain.tlog"
    plain.write_bytes(gzip.decompress(path.read_bytes()))
    assert plain.read_bytes() == tlog_bytes(tmp_path)
    assert len(_types(mavutil.mavlink_connection(str(plain)))) == 10


def test_an_old_uncompressed_log_reads_as_before(tmp_path):
    log = _log(tmp_path, compress=False)
    mav = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    log.tlog(mavlink.MAVLink_heartbeat_message(2, 3, 81, 4, 3, 3).pack(mav), t=5.0)
    log.tick(0.0, 0, 0, 0, 0, position=np.ones((3, 3)))
    log.close()
    assert (tmp_path / "flight.tlog").exists() and (tmp_path / "record.f32").exists()
    header = json.loads((tmp_path / "record.json").read_text())
    assert header["dtype"] == "float32" and "encoding" not in header
    assert _types(mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))) == ["HEARTBEAT"]
    assert _types(open_tlog(tmp_path)) == ["HEARTBEAT"]
    np.testing.assert_array_equal(read_record(tmp_path).blocks["position"], np.ones((1, 3, 3)))


def test_a_log_cut_off_mid_stream_reads_back_to_its_last_flush(tmp_path):
    """Write in two flushed halves, then cut both compressed files inside the second half
    (what a SIGKILL leaves: no gzip trailer, a torn block): the first half reads back."""
    log = _log(tmp_path)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rng = np.random.default_rng(1)
    for half in range(2):
        for k in range(200):
            i = half * 200 + k
            log.tick(i * 0.1, 1, 0, 0, 0, position=rng.normal(size=(3, 3)))
            msg = mavlink.MAVLink_global_position_int_message(i, 1, 2, 3, i, 0, 0, 0, 0)
            log.tlog(msg.pack(mav), t=100.0 + i * 0.1)
        time.sleep(1.5 * flightlog.FLUSH_S)  # the writer has flushed the half
        if half == 0:
            sizes = {n: os.path.getsize(tmp_path / n) for n in ("record.i32.gz", "flight.tlog.gz")}
    log.close()
    for name, first in sizes.items():
        full = os.path.getsize(tmp_path / name)
        assert full > first
        with open(tmp_path / name, "r+b") as f:  # cut into the second half
            f.truncate(first + (full - first) // 2)
    rec = read_record(tmp_path)
    assert 200 <= rec.scalars["t"].size < 400
    np.testing.assert_allclose(rec.scalars["t"], np.arange(rec.scalars["t"].size) * 0.1, atol=1e-3)
    reader = open_tlog(tmp_path)
    alts = []
    while (m := reader.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        alts.append(m.relative_alt)
    assert 200 <= len(alts) < 400 and alts == list(range(len(alts)))
    with pytest.raises(EOFError):  # what gzip itself does with it; GzipTail does not
        gzip.decompress((tmp_path / "flight.tlog.gz").read_bytes())


def test_a_killed_process_loses_at_most_the_last_second(tmp_path):
    """The child ticks at 20 Hz, logs a frame and says each tick on stdout; SIGKILL it after
    about 3 s: the log on disk, compressed, has every tick and frame but the last second's."""
    script = textwrap.dedent(
        f"""
        import sys, time, numpy as np
        from pymavlink.dialects.v20 import ardupilotmega as mavlink
        from swarmgcs.flightlog import FlightLog
        log = FlightLog({str(tmp_path)!r}, [1], origin=(0, 0, 0), mission_name="k",
                        stage_names=["a"])
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        k = 0
        while True:
            log.tick(k * 0.05, 0, 0, 0, 0, position=np.zeros((1, 3)))
            log.tlog(mavlink.MAVLink_heartbeat_message(2, 3, 81, k, 3, 3).pack(mav))
            log.event("tick", k=k)
            print(k, flush=True)
            k += 1
            time.sleep(0.05)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    last = -1
    while last < 60:  # 3 s of ticks
        last = int(proc.stdout.readline())
    proc.kill()  # SIGKILL: no chance to flush
    proc.wait()
    rec = read_record(tmp_path)
    events = read_events(tmp_path)
    ticks_per_second = 20
    assert rec.scalars["t"].size >= last + 1 - ticks_per_second
    assert len(events) >= last + 1 - ticks_per_second
    assert events[-1]["k"] == len(events) - 1  # nothing torn or out of order
    reader = open_tlog(tmp_path)
    modes = []
    while (m := reader.recv_match(type="HEARTBEAT")) is not None:
        modes.append(m.custom_mode)
    assert len(modes) >= last + 1 - ticks_per_second and modes == list(range(len(modes)))


def test_a_datagram_of_several_frames_becomes_one_tlog_record_per_frame(tmp_path):
    log = _log(tmp_path)
    mav = mavlink.MAVLink(None, srcSystem=4, srcComponent=1)
    frames = [
        mavlink.MAVLink_heartbeat_message(2, 3, 81, 4, 3, 3).pack(mav),
        mavlink.MAVLink_sys_status_message(1, 1, 1, 500, 12000, 100, 80, 0, 0, 0, 0, 0, 0).pack(
            mav
        ),
        mavlink.MAVLink_global_position_int_message(7, 1, 2, 3, 4, 5, 6, 7, 8).pack(mav),
    ]
    log.tlog(b"".join(frames), t=50.0)
    log.tlog(b"\x01\x02garbage", t=51.0)  # kept as it is, never lost
    log.close()
    assert _types(open_tlog(tmp_path)) == [
        "HEARTBEAT",
        "SYS_STATUS",
        "GLOBAL_POSITION_INT",
        "BAD_DATA",
    ]


def _frames(sysid: int):
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)


def test_the_telemetry_is_thinned_and_every_control_frame_kept(tmp_path):
    """2 vehicles (one on each of two networks sharing system id 1, and system id 2) and the
    ground station, 10 s: positions at 20 Hz, setpoints at 10 Hz, our heartbeats at 4 Hz,
    a command, its ACK and a STATUSTEXT every second; the tlog at 2 Hz."""
    log = FlightLog(  # vehicle 257: system id 1 on network 1
        tmp_path, [1, 2, 257], origin=(0, 0, 0), mission_name="t", stage_names=["a"],
        telemetry_rate=2.0,
    )  # fmt: skip
    gcs = _frames(255)
    vehicles = {1: _frames(1), 2: _frames(2)}
    t0 = 1000.0
    for k in range(200):  # 20 Hz
        t = t0 + k * 0.05
        for sysid, mav in vehicles.items():
            for copy in range(2 if sysid == 1 else 1):  # system id 1 is two vehicles
                gpi = mavlink.MAVLink_global_position_int_message(k, 1, 2, 3, copy, 0, 0, 0, 0)
                log.tlog(gpi.pack(mav), t=t)
        if k % 2 == 0:  # 10 Hz setpoints to each vehicle (system id 1 twice)
            for target in (1, 1, 2):
                sp = mavlink.MAVLink_set_position_target_global_int_message(
                    k, target, 1, 6, 0x0DC0, 1, 2, 3.0, 0.5, 0, 0, 0, 0, 0, 0, 0
                )
                log.tlog(sp.pack(gcs), t=t)
        if k % 5 == 0:  # our heartbeat to each of the 3 vehicles at 4 Hz
            for _ in range(3):
                log.tlog(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs), t=t)
        if k % 20 == 0:  # once a second: the control plane
            cmd = mavlink.MAVLink_command_long_message(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            log.tlog(cmd.pack(gcs), t=t)
            log.tlog(mavlink.MAVLink_command_ack_message(400, 0).pack(vehicles[2]), t=t)
            text = mavlink.MAVLink_statustext_message(6, b"Arming motors")
            log.tlog(text.pack(vehicles[2]), t=t)
            log.tlog(mavlink.MAVLink_heartbeat_message(2, 3, 81, 4, 3, 3).pack(vehicles[1]), t=t)
    log.close({})
    reader = open_tlog(tmp_path)
    counts: dict[tuple, int] = {}
    while (m := reader.recv_match()) is not None:
        if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT":
            key = (m.get_type(), m.target_system)
        elif m.get_type() == "GLOBAL_POSITION_INT":
            key = (m.get_type(), m.get_srcSystem())
        else:
            key = (m.get_type(), m.get_srcSystem())
        counts[key] = counts.get(key, 0) + 1
    # 10 s at 2 Hz: 20 per vehicle and type (a shared system id: 20 per vehicle of it)
    assert 20 <= counts[("GLOBAL_POSITION_INT", 2)] <= 23
    assert 40 <= counts[("GLOBAL_POSITION_INT", 1)] <= 46
    assert 20 <= counts[("SET_POSITION_TARGET_GLOBAL_INT", 2)] <= 23
    assert 40 <= counts[("SET_POSITION_TARGET_GLOBAL_INT", 1)] <= 46
    assert 60 <= counts[("HEARTBEAT", 255)] <= 69  # ours: 2 Hz for each of the 3 vehicles
    # the control plane, every frame
    assert counts[("COMMAND_LONG", 255)] == 10
    assert counts[("COMMAND_ACK", 2)] == 10
    assert counts[("STATUSTEXT", 2)] == 10
    assert counts[("HEARTBEAT", 1)] == 10
    stats = json.loads((tmp_path / "summary.json").read_text())["log"]
    assert stats["frames_seen"] == 200 * 3 + 100 * 3 + 40 * 3 + 10 * 4
    assert stats["frames_thinned"] > 0.8 * (200 * 3 + 100 * 3 + 40 * 3)


def test_a_thinned_stream_at_the_rate_keeps_every_frame_despite_jitter():
    thin = Thinner(2.0, [1])
    mav = _frames(1)
    frame = mavlink.MAVLink_sys_status_message(1, 1, 1, 500, 12000, 100, 80, 0, 0, 0, 0, 0, 0)
    data = frame.pack(mav)
    rng = np.random.default_rng(0)
    stamps = (np.arange(100) * 0.5 + rng.uniform(-0.02, 0.02, 100)) * 1e6
    assert all(thin.keep(int(s), data) for s in stamps)


def test_a_disk_running_low_is_said_once(tmp_path, monkeypatch):
    monkeypatch.setattr(flightlog, "DISK_CHECK_S", 0.05)
    free = [50_000_000_000]
    said = []
    log = _log(
        tmp_path,
        free_bytes=lambda d: free[0],
        warn_free_bytes=2_000_000_000,
        on_warning=lambda text, fields: said.append((text, fields)),
    )
    for k in range(20):
        log.tick(k * 0.1, 0, 0, 0, 0)
        time.sleep(0.02)
    assert said == []
    free[0] = 1_500_000_000
    for k in range(40):
        log.tick(k * 0.1, 0, 0, 0, 0)
        time.sleep(0.02)
    log.close({})
    assert len(said) == 1
    text, fields = said[0]
    assert "1.50 GB free" in text and str(tmp_path) in text
    assert fields["reason"] == "disk_low" and fields["free_bytes"] == 1_500_000_000


def test_a_disk_that_would_fill_within_ten_minutes_is_said_and_logged(tmp_path, monkeypatch):
    """Without an on_warning the log writes the warning into events.jsonl itself."""
    monkeypatch.setattr(flightlog, "DISK_CHECK_S", 0.05)
    log = _log(tmp_path, n=3, free_bytes=lambda d: 5_000_000_000, warn_free_bytes=0)
    monkeypatch.setattr(flightlog, "WARN_LEFT_S", 1e12)  # any rate fills it "too soon"
    for k in range(30):
        log.tick(k * 0.1, 0, 0, 0, 0)
        time.sleep(0.02)
    log.close({})
    warnings = [e for e in read_events(tmp_path) if e["kind"] == "warning"]
    assert len(warnings) == 1 and warnings[0]["reason"] == "disk_low"
    assert "5.00 GB free" in warnings[0]["text"]


def test_a_failed_write_is_said_once_and_never_blocks_the_flight(tmp_path):
    said = []
    log = _log(tmp_path, on_warning=lambda text, fields: said.append(text))

    def full(data: bytes) -> None:
        raise OSError(28, "No space left on device")

    log._files["tlog"].write = full
    mav = _frames(1)
    for k in range(50):
        log.tlog(mavlink.MAVLink_heartbeat_message(2, 3, 81, k, 3, 3).pack(mav))
        log.tick(k * 0.1, 0, 0, 0, 0)  # the producers never raise
    log.close({})
    assert len(said) == 1 and "No space left on device" in said[0]
    assert log.failed is not None


def test_the_estimate_thins_to_fit_the_budget():
    rates = {"GLOBAL_POSITION_INT": 20.0, "SYS_STATUS": 1.0, "GPS_RAW_INT": 1.0}
    small = flightlog.plan(20, 0.1, rates)
    assert small.telemetry_rate is None and small.bytes_per_hour < 0.2e9  # every frame
    big = flightlog.plan(2000, 0.1, rates, max_bytes_per_hour=2e9)
    assert big.telemetry_rate is not None and big.bytes_per_hour <= 2e9
    assert flightlog.plan(2000, 0.1, rates, telemetry_rate=0).telemetry_rate is None
    plain = flightlog.estimate(250, 0.1, rates, compress=False)
    packed = flightlog.estimate(250, 0.1, rates)
    assert plain.bytes_s > 2.4 * packed.bytes_s


def test_a_second_log_in_the_same_directory_reads_back(tmp_path):
    """The tlog gains a second gzip member (both read); the record is the new one's."""
    mav = _frames(1)
    for run in range(2):
        log = _log(tmp_path)
        log.tlog(mavlink.MAVLink_heartbeat_message(2, 3, 81, run, 3, 3).pack(mav), t=10.0 + run)
        for k in range(3):
            log.tick(k * 0.1, 0, 0, 0, 0, position=np.full((3, 3), 100.0 * run + k))
        log.close()
    reader = open_tlog(tmp_path)
    modes = []
    while (m := reader.recv_match(type="HEARTBEAT")) is not None:
        modes.append(m.custom_mode)
    assert modes == [0, 1]
    pos = read_record(tmp_path).blocks["position"]
    np.testing.assert_allclose(pos[:, 0, 0], [100.0, 101.0, 102.0], atol=1e-3)
