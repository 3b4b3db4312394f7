"""One serial line for every vehicle (issue 12 item 5): the simulator's pseudo-terminal radio.

``python -m sitl --serial-pty`` creates a raw pty pair, prints its slave in the ready line
and serves every vehicle on it, routed by system id, no faster than ``--baud / 10`` bytes a
second each way. Here: the pure radio queue, the link in this process (a pymavlink
reader and the ground station's own SerialConnection on the slave), the line's rate
measured from outside over the command line, the options that do not go together, and the
ground station's serial writes when the device falls behind. The mission over the pty is
in test_fly_serial.py (slow).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import serial
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from sitl import cli, radio
from sitl.server import LinkError
from swarmgcs.link import GroundStation
from swarmgcs.link.codec import Codec
from swarmgcs.link.transports import SERIAL_PENDING_BYTES, SerialConnection
from swarmgcs.link.urls import parse_url

ROOT = Path(__file__).resolve().parents[1]
READY = re.compile(r"ready on serial (/\S+),(\d+),")
STOP = re.compile(r"serial (\d+) frames dropped down, (\d+) up \(queue full\), (\d+) unread")
BYTES_PER_S = 57600 / 10
MAX_FRAME = 280
"""bytes: the longest MAVLink 2 frame (signed)."""
LATE_BYTES = BYTES_PER_S * radio.STALL_S
"""What the line carries while the simulator is late by up to STALL_S (a frame is written
at the first tick at or after its last byte is through; a longer stall pauses the line):
what a reader may get at once beyond the rate, on a busy machine."""


# ---- the line, pure ----------------------------------------------------------------------
def test_the_radio_queue_sends_whole_frames_at_the_line_rate_and_drops_new_ones_when_full():
    q = radio.RadioQueue(57600, queue_bytes=200)
    taken = [q.offer(0.0, 50, k) for k in range(6)]
    assert taken == [True, True, True, True, False, False]  # 4 x 50 B fill the 200 B queue
    assert q.dropped == 2 and q.frames == 4 and q.bytes == 200
    assert q.due(50 / BYTES_PER_S - 1e-6) == []  # the first is not through yet
    assert q.due(50 / BYTES_PER_S) == [0]
    assert q.due(1.0) == [1, 2, 3]  # in order, each 50 / 5760 s after the one before
    assert q.offer(1.0, 50, 6) and q.due(1.0 + 50 / BYTES_PER_S) == [6]


def test_a_stalled_simulator_pauses_its_line_instead_of_bursting_afterwards():
    args = cli.build_parser().parse_args(["--count", "1", "--serial-pty"])
    link = cli.build(args).server.link
    try:
        wall = [100.0]
        link._wall = lambda: wall[0]
        assert link.clock() == 100.0
        wall[0] = 100.04  # a late tick: the line runs on
        assert link.clock() == pytest.approx(100.04)
        wall[0] = 101.04  # stalled for a second: the line ran STALL_S of it
        assert link.clock() == pytest.approx(100.04 + radio.STALL_S)
        wall[0] = 101.05
        assert link.clock() == pytest.approx(100.05 + radio.STALL_S)
    finally:
        link.close()


# ---- the link in this process ----------------------------------------------------------------
@contextlib.contextmanager
def serial_sitl(count: int, *argv: str, link: str = "--serial-pty"):
    """The simulator on one serial line (``--serial-pty`` unless ``link`` says otherwise)
    served by a thread of this process."""
    args = cli.build_parser().parse_args(
        ["--count", str(count), *link.split(), "--layout", "grid", *argv]
    )
    sim = cli.build(args)
    stop = threading.Event()
    thread = threading.Thread(target=sim.server.run, args=(stop.is_set,), daemon=True)
    thread.start()
    try:
        yield sim
    finally:
        stop.set()
        thread.join(10)
        sim.server.link.close()


def acks(conn, seconds: float, command: int) -> list:
    """The COMMAND_ACKs for ``command`` heard on ``conn`` within ``seconds``."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.05)
        if m is not None and m.command == command:
            out.append(m)
    return out


def test_the_pty_carries_every_vehicles_heartbeat_and_routes_commands_by_target_system():
    with serial_sitl(3) as sim:
        link = sim.server.link
        assert isinstance(link, radio.SerialLink) and link.device.startswith("/dev/")
        conn = mavutil.mavlink_connection(
            link.device, baud=57600, source_system=255, source_component=190
        )
        try:
            heard: set[int] = set()
            end = time.monotonic() + 5
            while heard != {1, 2, 3} and time.monotonic() < end:
                m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
                if m is not None:
                    heard.add(m.get_srcSystem())
            assert heard == {1, 2, 3}
            conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4)
            cmd = mav.MAV_CMD_SET_MESSAGE_INTERVAL
            conn.mav.command_long_send(2, 1, cmd, 0, 33, 200000, 0, 0, 0, 0, 0)
            to_two = acks(conn, 1.0, cmd)
            assert [a.get_srcSystem() for a in to_two] == [2]
            assert to_two[0].result == mav.MAV_RESULT_ACCEPTED
            conn.mav.command_long_send(0, 0, cmd, 0, 33, 200000, 0, 0, 0, 0, 0)
            assert sorted(a.get_srcSystem() for a in acks(conn, 1.0, cmd)) == [1, 2, 3]
        finally:
            conn.close()
    counters = sim.fleet.counters
    # routed: vehicles 1 and 3 never saw the command for 2 (a broadcast link would have
    # handed it to them, and they would have counted it misaddressed)
    assert counters["rx_misaddressed"].tolist() == [0, 0, 0]
    assert counters["rx_bad"].tolist() == [0, 0, 0]
    assert (sim.fleet.states.gcs_seen > -1e9).all()  # our heartbeat reached every vehicle
    assert link.stats.misaddressed == 0 and link.down.dropped == 0


def test_the_ground_stations_serial_connection_flies_commands_over_the_pty():
    async def main(device: str) -> None:
        async with GroundStation(f"{device},57600") as gcs:
            ids = await gcs.wait_for_vehicles(count=2, timeout=8.0, need_position=True)
            assert ids == [1, 2]
            ack = await gcs.command_long(2, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 33, 250000)
            assert ack.result == mav.MAV_RESULT_ACCEPTED
            stats = gcs.link_stats()
            assert stats["bad_frames"] == 0 and stats["bytes_out"] > 0

    with serial_sitl(2) as sim:
        asyncio.run(asyncio.wait_for(main(sim.server.link.device), 20))
    assert sim.fleet.counters["rx_messages"][1] > 0


def test_the_line_toward_the_vehicles_is_rate_limited_too_and_drops_whole_frames():
    """200 commands written at once (9 kB): the line takes --queue-bytes of them, they reach
    the vehicle one frame time apart (the last about 0.7 s after the write), the rest are
    dropped and counted."""
    with serial_sitl(1) as sim:
        link = sim.server.link
        conn = mavutil.mavlink_connection(
            link.device, baud=57600, source_system=255, source_component=190
        )
        try:
            cmd = mav.MAV_CMD_SET_MESSAGE_INTERVAL
            enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
            burst = b"".join(
                mav.MAVLink_command_long_message(1, 1, cmd, 0, 33, 200000 + k, 0, 0, 0, 0, 0).pack(
                    enc
                )
                for k in range(200)
            )
            conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
            os.write(conn.port.fileno(), burst)
            t0 = time.monotonic()
            got, times = 0, []
            end = t0 + 3.0
            while time.monotonic() < end:
                m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.05)
                if m is not None and m.command == cmd:
                    got += 1
                    times.append(time.monotonic())
        finally:
            conn.close()
    up = link.up
    frame = len(burst) // 200
    assert up.frames + up.dropped == 200 and up.dropped > 0
    # --queue-bytes (the default 4096), plus what went on through the line while the
    # burst was being read in
    assert 4096 - frame < up.bytes <= 4096 + 0.25 * BYTES_PER_S
    assert got == up.frames  # every command the line took was answered
    # the last one taken was through the line (bytes / 5760 s after the write) before its
    # vehicle could answer it (a stalled tick only delays, never hastens, an answer)
    last = times[-1] - t0
    assert last >= (up.bytes - frame) / BYTES_PER_S, (last, up.bytes)


def test_per_vehicle_loss_and_latency_apply_to_each_frame_after_the_line():
    """--loss 0.3 --latency-ms 40 on the pty: frames are lost whole (the stream stays
    clean), the rest arrive, and a command re-sent a few times is answered."""
    with serial_sitl(2, "--loss", "0.3", "--latency-ms", "40", "--seed", "5") as sim:
        link = sim.server.link
        conn = mavutil.mavlink_connection(
            link.device, baud=57600, source_system=255, source_component=190
        )
        try:
            cmd = mav.MAV_CMD_SET_MESSAGE_INTERVAL
            answered = []
            for _ in range(10):
                conn.mav.command_long_send(1, 1, cmd, 0, 33, 200000, 0, 0, 0, 0, 0)
                answered = acks(conn, 0.3, cmd)
                if answered:
                    break
            assert answered and answered[0].get_srcSystem() == 1
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                conn.recv_match(blocking=True, timeout=0.05)
        finally:
            conn.close()
    down, up = link.impair.down.totals(), link.impair.up.totals()
    assert down.lost > 0 and down.delivered > 0 and up.datagrams > 0
    assert 0.15 < down.lost / down.datagrams < 0.45  # a frame is the unit of loss
    assert down.delayed > 0 and down.reordered == 0  # a serial line keeps its order
    assert sim.fleet.counters["rx_bad"].sum() == 0


# ---- the command line --------------------------------------------------------------------
def test_the_printed_pty_is_served_no_faster_than_its_baud_rate_and_overflow_is_counted():
    """20 vehicles' default streams (about 27 kB/s) into a 57600 baud line: what a reader of
    the printed device gets in 3 s is at most 5760 B/s, and the stop line counts the
    frames the line dropped."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--count", "20", "--serial-pty", "--baud", "57600"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            m = READY.search(line)
            if m or "ready" in line:
                break
        assert m, "".join(lines) + proc.stderr.read()
        device, baud = m.group(1), int(m.group(2))
        assert baud == 57600
        assert any(f"serial {device}" in line for line in lines if line.startswith("vehicle 20"))
        port = serial.Serial(device, baud, timeout=0.05)
        try:
            time.sleep(1.0)  # the line is saturated by now
            port.reset_input_buffer()
            t0 = time.monotonic()
            n = 0
            while time.monotonic() - t0 < 3.0:
                n += len(port.read(4096))
            t = time.monotonic() - t0
        finally:
            port.close()
        # one frame over the rate on an idle machine (17,795 B in 3.08 s here); a tick the
        # loaded machine delays lets at most STALL_S of the line out at once
        assert n <= BYTES_PER_S * t + MAX_FRAME + LATE_BYTES, (n, t)
        assert n >= 0.7 * BYTES_PER_S * t, (n, t)  # busy all the time: the streams exceed it
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    stop = [line for line in out.splitlines() if "stopped at" in line]
    assert len(stop) == 1
    m = STOP.search(stop[0])
    assert m and int(m.group(1)) > 0, stop[0]


@pytest.mark.parametrize(
    ("extra", "text"),
    [
        (["--serial-pty", "--gcs", "udpin:127.0.0.1:0"], "--gcs and a serial link"),
        (["--serial-pty", "--tcp"], "--tcp and a serial link"),
        (["--serial-pty", "--serial-device", "/dev/null"], "give one of them"),
        (["--serial-pty", "--link-spec", "3:baud=9600"], "every vehicle shares its rate"),
    ],
)
def test_options_that_do_not_go_together_are_one_line_errors(extra, text):
    args = cli.build_parser().parse_args(["--count", "3", *extra])
    with pytest.raises(cli.UsageError, match=re.escape(text)):
        cli.build(args)


def test_a_device_that_is_not_a_terminal_is_refused(tmp_path):
    path = tmp_path / "not-a-tty"
    path.write_bytes(b"")
    args = cli.build_parser().parse_args(["--count", "2", "--serial-device", str(path)])
    with pytest.raises(LinkError, match="is not a terminal"):
        cli.build(args)


def test_a_taken_pty_end_serves_the_vehicles_and_its_baud_is_the_lines_not_each_vehicles():
    """--serial-device on one end of a pty pair this test made (as socat makes them): the
    vehicles' frames come out of the other end; --loss still applies per vehicle, --baud
    is the line's and not each vehicle's too; when the other end goes, the line is given
    up with one line on stderr and the simulator serves on."""
    master, slave = os.openpty()
    os.set_blocking(master, False)
    device = os.ttyname(slave)
    try:
        extra = ("--baud", "19200", "--loss", "0.2")
        with serial_sitl(2, *extra, link=f"--serial-device {device}") as sim:
            link = sim.server.link
            assert link.baud == 19200 and not link.created and link.device == device
            assert all(s.baud == 0 and s.loss == 0.2 for s in link.impair.down.specs)
            parser = mav.MAVLink(None)
            parser.robust_parsing = True
            heard: set[int] = set()
            end = time.monotonic() + 5
            while heard != {1, 2} and time.monotonic() < end:
                with contextlib.suppress(BlockingIOError):
                    for m in parser.parse_buffer(os.read(master, 4096)) or []:
                        if m.get_type() == "HEARTBEAT":
                            heard.add(m.get_srcSystem())
                time.sleep(0.02)
            assert heard == {1, 2}
            # the far end goes away (socat ended): the line is given up, not spun on
            os.close(master)
            master = -1
            end = time.monotonic() + 3
            while not link.hung and time.monotonic() < end:
                time.sleep(0.02)
            assert link.hung and link.serial.hangups == 1
            ticks = sim.server.stats.ticks
            time.sleep(0.3)  # still serving the clock
            assert sim.server.stats.ticks > ticks
    finally:
        for fd in (master, slave):
            with contextlib.suppress(OSError):
                os.close(fd)


# ---- the ground station's side: a device that falls behind -------------------------------
def test_a_serial_connection_that_falls_behind_drops_the_oldest_whole_frames():
    """The far end of the pty reads nothing for a while: the ground station's writes wait,
    at most SERIAL_PENDING_BYTES of them, the oldest dropped first; once it reads, what
    arrives is whole frames in order, the newest among them."""
    master, slave = os.openpty()
    os.set_blocking(master, False)
    device = os.ttyname(slave)
    n = 8000

    async def main() -> tuple[SerialConnection, bytes]:
        conn = SerialConnection(parse_url(f"{device},57600")[0], Codec(), lambda peer, m: None)
        await conn.open()
        enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        for k in range(n):
            conn.write(
                mav.MAVLink_command_long_message(1, 1, 511, 0, 33, k, 0, 0, 0, 0, 0).pack(enc)
            )
        assert conn.dropped_frames > 0 and 0 < conn.backlog <= SERIAL_PENDING_BYTES
        data = bytearray()
        end = time.monotonic() + 5
        # the writer callback hands the rest on as the far end reads; the kernel passes
        # what the slave took to the master a moment later
        while (conn.backlog or len(data) < conn.bytes_out) and time.monotonic() < end:
            with contextlib.suppress(BlockingIOError):
                data += os.read(master, 65536)
            await asyncio.sleep(0.01)
        return conn, bytes(data)

    conn, data = asyncio.run(main())
    try:
        parser = mav.MAVLink(None)
        parser.robust_parsing = True
        msgs = parser.parse_buffer(data) or []
        assert not any(isinstance(m, mav.MAVLink_bad_data) for m in msgs)
        assert parser.buf_len() == 0  # the stream ends on a frame boundary
        ks = [round(m.param2) for m in msgs]
        assert ks == sorted(ks) and ks[-1] == n - 1  # in order, the newest arrived
        assert len(ks) + conn.dropped_frames == n and conn.send_errors == conn.dropped_frames
    finally:
        conn.close()
        os.close(master)
        os.close(slave)
