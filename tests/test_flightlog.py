"""The flight log writes as it goes, reads back exactly, and its tlog parses with pymavlink."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarmgcs.flightlog import FlightLog, read_events, read_record


def _log(tmp_path, n=3):
    return FlightLog(
        tmp_path, [1, 2, 3][:n], origin=(47.0, 8.0, 500.0), mission_name="t", stage_names=["a"]
    )


def test_record_round_trip(tmp_path):
    log = _log(tmp_path)
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(5, 3, 3))
    for k in range(5):
        log.tick(k * 0.1, 1, 0.5 - k * 0.1, 1.0, 3.3, position=pos[k], goal=pos[k] + 1)
    log.event("stage", name="square", index=1)
    log.close({"result": "ok"})
    rec = read_record(tmp_path)
    np.testing.assert_allclose(rec.scalars["t"], np.arange(5) * 0.1, atol=1e-6)
    np.testing.assert_allclose(rec.blocks["position"], pos, atol=1e-6)
    np.testing.assert_allclose(rec.blocks["goal"], pos + 1, atol=1e-6)
    assert np.isnan(rec.blocks["velocity"]).all()
    assert read_events(tmp_path)[0]["name"] == "square"
    assert (tmp_path / "summary.json").read_text().count('"ok"') == 1


def test_tlog_is_readable_by_pymavlink(tmp_path):
    log = _log(tmp_path)
    mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    for i in range(10):
        msg = mavlink.MAVLink_global_position_int_message(i, 473977420, 85455940, 0, i, 0, 0, 0, 0)
        log.tlog(msg.pack(mav), t=1000.0 + i)
    log.close()
    reader = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    got = []
    while (m := reader.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        got.append((m.get_srcSystem(), m.relative_alt, round(m._timestamp, 3)))
    assert got == [(3, i, 1000.0 + i) for i in range(10)]


def test_a_killed_process_loses_at_most_the_last_second(tmp_path):
    """The child ticks at 20 Hz and says each tick on stdout; SIGKILL it after about
    3 s: the log on disk has every tick but those of the last second."""
    script = textwrap.dedent(
        f"""
        import sys, time, numpy as np
        from swarmgcs.flightlog import FlightLog
        log = FlightLog({str(tmp_path)!r}, [1], origin=(0, 0, 0), mission_name="k",
                        stage_names=["a"])
        k = 0
        while True:
            log.tick(k * 0.05, 0, 0, 0, 0, position=np.zeros((1, 3)))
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
    assert os.path.getsize(tmp_path / "record.f32") % 4 == 0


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
    reader = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    got = []
    while (m := reader.recv_match()) is not None:
        got.append(m.get_type())
    assert got == ["HEARTBEAT", "SYS_STATUS", "GLOBAL_POSITION_INT", "BAD_DATA"]
