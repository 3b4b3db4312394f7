"""``python -m sitl --tcp``: vehicle i listens on TCP base + i, as ArduPilot SITL does.

pymavlink's ``tcp:`` connections fly it over real loopback sockets; raw sockets
check the stream itself: a frame written one byte at a time is reassembled, one
client at a time (a new one replaces the old), and a client that stops reading
gets whole frames only. :func:`parse_stream` is tested on its own too.
"""

from __future__ import annotations

import contextlib
import select
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_sitl_cli import REPO, Gcs, M, free_tcp_block, sitl_processes

from sitl import server as server_mod
from sitl.geodesy import LocalTangentPlane
from sitl.params import load_airframe
from sitl.server import Server, TcpVehiclePorts, parse_stream
from sitl.vehicle import Fleet
from sitl.world import World

pytestmark = pytest.mark.slow  # the simulator process over real TCP, in real time

GUIDED, STABILIZE = 4, 0
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED
BYTE_PAUSE_S = 0.003
"""s between the single-byte writes: long enough for each to be its own TCP segment."""
SLOW_READ_BYTES = 200
"""bytes a slow client reads per tick: a little more than 1 kHz ATTITUDE and position send."""
SLOW_READ_TICKS = 1500


@pytest.fixture
def sitl_factory():
    yield from sitl_processes()


def parser() -> mavlink.MAVLink:
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    return p


def encoder() -> mavlink.MAVLink:
    return mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


class RawClient:
    """A plain TCP socket to one vehicle, decoding what it sends with one stream parser."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.parser = parser()
        self.bad = 0

    def messages(self, seconds: float) -> list:
        """Everything decoded within ``seconds`` (wall), or until the vehicle hangs up."""
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            ready, _, _ = select.select([self.sock], [], [], max(0.0, end - time.monotonic()))
            if not ready:
                break
            data = self.sock.recv(65536)
            if not data:
                break
            msgs = self.parser.parse_buffer(data) or []
            self.bad += sum(isinstance(m, mavlink.MAVLink_bad_data) for m in msgs)
            out += [m for m in msgs if not isinstance(m, mavlink.MAVLink_bad_data)]
        return out

    def wait(self, mtype: str, cond=lambda m: True, seconds: float = 5.0):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for m in self.messages(0.2):
                if m.get_type() == mtype and cond(m):
                    return m
        raise AssertionError(f"no {mtype} within {seconds} s")

    def hung_up(self, seconds: float = 3.0) -> bool:
        """The vehicle closed this connection (EOF) within ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ready, _, _ = select.select([self.sock], [], [], 0.1)
            if ready:
                try:
                    if not self.sock.recv(65536):
                        return True
                except ConnectionResetError:
                    return True
        return False

    def close(self) -> None:
        self.sock.close()


# ---- the stream parser --------------------------------------------------------------------


def test_parse_stream_reassembles_frames_cut_at_every_byte():
    enc = encoder()
    frames = [
        enc.heartbeat_encode(6, 8, 0, 0, 0).pack(enc),
        enc.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc),
        enc.param_set_encode(1, 1, b"FS_GCS_ENABLE", 5, 2).pack(enc),
    ]
    stream = b"".join(frames)
    p = parser()
    got, bad = [], 0
    for k in range(len(stream)):
        msgs, b = parse_stream(p, stream[k : k + 1])
        got += msgs
        bad += b
    assert [m.get_type() for m in got] == ["HEARTBEAT", "COMMAND_LONG", "PARAM_SET"] and bad == 0
    assert got[1].command == 400 and got[2].param_id == "FS_GCS_ENABLE"
    # Garbage between frames costs only itself; a corrupted frame is counted.
    broken = bytearray(frames[1])
    broken[-1] ^= 0xFF
    msgs, bad = parse_stream(p, b"\x01\x02junk" + bytes(broken) + frames[0][:5])
    msgs2, bad2 = parse_stream(p, frames[0][5:])
    assert [m.get_type() for m in msgs + msgs2] == ["HEARTBEAT"] and bad + bad2 >= 1


# ---- the link in process: a client that does not read ---------------------------------------


def test_a_client_that_stops_reading_gets_whole_frames_only(monkeypatch):
    monkeypatch.setattr(server_mod, "MAX_TCP_PENDING", 4096)
    frame = load_airframe("f450")
    world = World(frame, np.zeros((1, 3)), np.full(1, np.pi / 2), rng=np.random.default_rng(0))
    fleet = Fleet(world, LocalTangentPlane(-35.36, 149.16, 584.0), [1])
    base = free_tcp_block(1)
    link = TcpVehiclePorts(fleet, "127.0.0.1", base)
    ep = select.epoll()
    client = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        link.attach(ep)
        client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        client.connect(("127.0.0.1", base))
        link.read(link.filenos()[0])  # the listening socket: accept
        assert link.clients[0] is not None and link.stats.connections == 1
        link.clients[0].setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        for msg_id in (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            fleet.telemetry.set_interval(0, msg_id, 10_000)  # every tick
        srv = Server(fleet, link)
        for _ in range(3000):  # 30 s of telemetry into a client that reads nothing
            srv.tick()
            assert len(link.pending[0]) <= 4096
        assert link.stats.dropped_frames > 1000
        client.setblocking(False)
        p, msgs, bad = parser(), [], 0
        for _ in range(SLOW_READ_TICKS):  # now it reads, slowly: the sender keeps backing up
            srv.tick()
            with contextlib.suppress(BlockingIOError):
                got = p.parse_buffer(client.recv(SLOW_READ_BYTES)) or []
                bad += sum(isinstance(m, mavlink.MAVLink_bad_data) for m in got)
                msgs += got
        # Every byte it got is part of a whole frame, in order.
        assert bad == 0 and p.buf_len() < 300  # at most one frame in flight
        assert len(msgs) > 1000 and {m.get_type() for m in msgs} >= {"ATTITUDE", "HEARTBEAT"}
    finally:
        client.close()
        link.attach(None)
        link.close()
        ep.close()


# ---- the process -------------------------------------------------------------------------


def armed(hb) -> bool:
    return bool(hb.base_mode & ARMED)


@pytest.mark.timeout(90)
def test_two_vehicles_over_pymavlink_tcp(sitl_factory):
    sitl = sitl_factory(2, tcp=True, speedup=5)
    ready = [line for line in sitl.lines if "ready" in line]
    assert ready == [
        f"sitl: ready on tcp 127.0.0.1:{sitl.base}-{sitl.base + 1}, one client per vehicle, "
        "Ctrl-C to stop"
    ]
    assert [(v["transport"], v["port"]) for _, v in sorted(sitl.vehicles.items())] == [
        ("tcp", sitl.base),
        ("tcp", sitl.base + 1),
    ]
    gcs = {i: Gcs(f"tcp:127.0.0.1:{sitl.port(i)}", target=i, speedup=5) for i in (1, 2)}
    try:
        for i, g in gcs.items():
            g.beat(force=True)
            hb = g.wait("HEARTBEAT")
            assert hb.get_srcSystem() == i and hb.custom_mode == STABILIZE and not armed(hb)
            pos = g.wait("GLOBAL_POSITION_INT")
            assert pos.lat * 1e-7 == pytest.approx(sitl.vehicles[i]["lat"], abs=2e-7)
            assert pos.lon * 1e-7 == pytest.approx(sitl.vehicles[i]["lon"], abs=2e-7)
            assert abs(pos.relative_alt) < 50
        one, two = gcs[1], gcs[2]
        assert one.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
        assert one.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert armed(one.wait("HEARTBEAT", armed))
        assert "Arming motors" in one.texts
        hb2 = two.wait("HEARTBEAT")
        assert not armed(hb2) and hb2.get_srcSystem() == 2  # the other one is untouched
        assert one.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
        assert not armed(one.wait("HEARTBEAT", lambda h: not armed(h)))
    finally:
        for g in gcs.values():
            g.close()
    code, rest, err = sitl.stop()
    assert code == 0 and "Traceback" not in err
    summary = next(line for line in rest if line.startswith("sitl: stopped"))
    assert "0 bad" in summary and "2 tcp clients" in summary


@pytest.mark.timeout(60)
def test_a_command_long_written_one_byte_at_a_time_is_acked(sitl_factory):
    sitl = sitl_factory(1, tcp=True, speedup=1)
    client = RawClient(sitl.port(1))
    try:
        client.wait("HEARTBEAT")
        enc = encoder()
        frame = enc.command_long_encode(
            1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        ).pack(enc)
        for k in range(len(frame)):
            client.sock.sendall(frame[k : k + 1])
            time.sleep(BYTE_PAUSE_S)
        ack = client.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_COMPONENT_ARM_DISARM)
        assert ack.result == M.MAV_RESULT_ACCEPTED  # STABILIZE arms without a fix
        assert armed(client.wait("HEARTBEAT", armed))
        assert client.bad == 0
    finally:
        client.close()
    code, rest, _ = sitl.stop()
    assert code == 0
    summary = next(line for line in rest if line.startswith("sitl: stopped"))
    reads = int(summary.split("rx ")[1].split(" reads")[0])
    assert reads >= len(frame) // 2  # it really arrived in pieces
    assert "1 handled, 0 bad" in summary


@pytest.mark.timeout(60)
def test_one_client_at_a_time_a_new_one_replaces_the_old(sitl_factory):
    sitl = sitl_factory(1, tcp=True, speedup=5)
    first = RawClient(sitl.port(1))
    second = third = None
    try:
        first.wait("HEARTBEAT")
        second = RawClient(sitl.port(1))
        assert first.hung_up()  # the vehicle closed the old connection
        assert second.wait("HEARTBEAT").get_srcSystem() == 1
        second.close()
        third = RawClient(sitl.port(1))  # after a client leaves the vehicle waits for the next
        hb = third.wait("HEARTBEAT")
        assert hb.get_srcSystem() == 1 and third.bad == 0
    finally:
        for c in (first, second, third):
            if c is not None:
                c.close()
    code, rest, _ = sitl.stop()
    assert code == 0
    summary = next(line for line in rest if line.startswith("sitl: stopped"))
    assert "3 tcp clients" in summary


@pytest.mark.timeout(30)
def test_a_tcp_port_in_use_is_one_line_exit_1():
    base = free_tcp_block(2)
    taken = socket.create_server(("127.0.0.1", base + 1))
    try:
        r = subprocess.run(
            [sys.executable, "-m", "sitl", "--count", "2", "--tcp", "--base-port", str(base)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=20,
        )
    finally:
        taken.close()
    assert r.returncode == 1
    assert r.stderr.strip().count("\n") == 0
    assert f"cannot listen on 127.0.0.1:{base + 1}" in r.stderr
