"""Forwarding the swarm's MAVLink to another ground station (issue 16 item 4, ``--out``).

Fast lane: the URL rules and the command classification (pure), and the routing with the
bundled simulator in this process (tests/inprocess.py) on the virtual-time loop, the
outside ground station a plain UDP socket on 127.0.0.1 that the ``--out`` sends to (as
QGroundControl listens on 14550) and that sends back from the same address.

Slow: the simulator as a process over real UDP in real time and a plain pymavlink
``mavutil`` client on ``udpin:127.0.0.1:P`` standing in for QGroundControl: it sees every
vehicle's HEARTBEAT and GLOBAL_POSITION_INT at the rates the ground station receives, and
its NAV_LAND to vehicle 4 of five airborne vehicles lands vehicle 4 only.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import socket
import threading
import time
from collections import Counter

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from inprocess import InProcessSitl, flying
from pymavlink.dialects.v20 import ardupilotmega as mav
from virtualtime import run_virtual

from swarmgcs.link import EventKind, GroundStation, ModeIntent
from swarmgcs.link.forward import (
    Forwarder,
    OutURL,
    add_out_argument,
    outside_command,
    parse_outs,
    start_forwarding,
)
from swarmgcs.link.urls import Scheme

HOME = (-35.363262, 149.165237, 584.0)
OUTSIDE_SYSID = 250
"""The outside ground station's system id (not ours, 255: vehicles tell GCSs apart by it)."""


# ==================================================================== URLs (pure)
def test_out_urls_parse_as_mavproxy_spells_them():
    outs = parse_outs(
        [
            "udpout:127.0.0.1:14550",
            "udpin:0.0.0.0:14551",
            "tcp:10.0.0.2:5760",
            "tcpin:0.0.0.0:5762@1",
        ]
    )
    assert [str(o) for o in outs] == [
        "udpout:127.0.0.1:14550",
        "udpin:0.0.0.0:14551",
        "tcp:10.0.0.2:5760",
        "tcpin:0.0.0.0:5762@1",
    ]
    assert [o.network for o in outs] == [0, 0, 0, 1]
    assert outs[3].listen and outs[3].url.scheme is Scheme.TCP
    assert [o.url.port for o in parse_outs("udpout:127.0.0.1:14550-14552@2")] == [
        14550,
        14551,
        14552,
    ]
    assert parse_outs("udpout:h:1,udpout:h:2")[1].url.port == 2
    assert parse_outs([OutURL(outs[0].url)])[0].url == outs[0].url


@pytest.mark.parametrize(
    "spec, words",
    [
        ("udpout:127.0.0.1", "'udpout:127.0.0.1'"),
        ("udpout::14550", "missing host"),
        ("bogus:1:2", "'bogus:1:2'"),
        ("udpout:127.0.0.1:99999", "port 99999"),
        ("tcpin:0.0.0.0", "'tcpin:0.0.0.0'"),
        ("udpout:127.0.0.1:14550@70000", "network 70000"),
        ("", "empty"),
    ],
)
def test_a_bad_out_is_one_line_naming_it(spec, words):
    with pytest.raises(ValueError) as err:
        parse_outs([spec])
    text = str(err.value)
    assert "\n" not in text and words in text and f"--out {spec!r}" in text


def test_the_out_argument_is_repeatable_and_empty_by_default():
    p = argparse.ArgumentParser()
    add_out_argument(p)
    assert p.parse_args([]).out == []
    args = p.parse_args(["--out", "udpout:127.0.0.1:14550", "--out", "udpin:0.0.0.0:14551"])
    assert args.out == ["udpout:127.0.0.1:14550", "udpin:0.0.0.0:14551"]
    assert "MAVProxy" in p.format_help()


def _decoded(msg):
    enc = mav.MAVLink(None, srcSystem=OUTSIDE_SYSID, srcComponent=190)
    return mav.MAVLink(None).decode(bytearray(msg.pack(enc)))


def test_mode_changes_and_disarms_are_outside_commands_and_nothing_else_is():
    def cmd(c, p1=0.0, p2=0.0):
        return _decoded(mav.MAVLink_command_long_message(4, 1, c, 0, p1, p2, 0, 0, 0, 0, 0))

    assert outside_command(cmd(mav.MAV_CMD_NAV_LAND)) == "MAV_CMD_NAV_LAND"
    assert outside_command(cmd(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)) == "MAV_CMD_NAV_RETURN_TO_LAUNCH"
    assert outside_command(cmd(mav.MAV_CMD_DO_SET_MODE, 1, 9)) == "MAV_CMD_DO_SET_MODE"
    assert "disarm" in outside_command(cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    assert outside_command(cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)) is None  # arming
    assert (
        outside_command(cmd(mav.MAV_CMD_DO_FLIGHTTERMINATION, 1)) == "MAV_CMD_DO_FLIGHTTERMINATION"
    )
    assert outside_command(cmd(mav.MAV_CMD_REQUEST_MESSAGE, 33)) is None
    assert outside_command(_decoded(mav.MAVLink_set_mode_message(4, 1, 9))) == "SET_MODE"
    land_int = mav.MAVLink_command_int_message(
        4, 1, 0, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0, 0
    )
    assert outside_command(_decoded(land_int)) == "MAV_CMD_NAV_LAND"
    hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
    assert outside_command(_decoded(hb)) is None


# ==================================================================== fast lane: in process
class OutsideGcs:
    """A plain UDP socket standing in for QGroundControl: it listens where the ``--out``
    sends, and sends back to where the datagrams came from (as QGC answers its udpout)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.enc = mav.MAVLink(None, srcSystem=OUTSIDE_SYSID, srcComponent=190)
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.datagrams: list[bytes] = []
        self.msgs: list = []
        self.reply_to = None

    def drain(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                return
            self.reply_to = addr
            self.datagrams.append(data)
            self.msgs.extend(self.parser.parse_buffer(data) or [])

    def send(self, msg) -> bytes:
        self.drain()
        assert self.reply_to is not None, "nothing heard from the --out yet"
        buf = msg.pack(self.enc)
        self.sock.sendto(buf, self.reply_to)
        return bytes(buf)

    def of(self, kind: str, sysid: int | None = None) -> list:
        return [
            m
            for m in self.msgs
            if m.get_type() == kind and (sysid is None or m.get_srcSystem() == sysid)
        ]

    def close(self) -> None:
        self.sock.close()


def record_what_vehicles_get(sim: InProcessSitl) -> list[tuple[int, bytes]]:
    """(vehicle index, datagram) of everything the ground station writes to the simulator."""
    got: list[tuple[int, bytes]] = []
    receive = sim.link.receive

    def rec(data: bytes, i: int) -> None:
        got.append((i, bytes(data)))
        receive(data, i)

    sim.link.receive = rec  # type: ignore[method-assign]
    return got


def frames_to(got: list[tuple[int, bytes]], frame: bytes) -> set[int]:
    """The vehicle indices (0-based) that were sent exactly this frame."""
    return {i for i, data in got if frame in data}


async def _routing() -> dict:
    sim = InProcessSitl.build(5, home=HOME, layout="grid", min_separation=5.0)
    got = record_what_vehicles_get(sim)
    qgc = OutsideGcs()
    res: dict = {}
    try:
        async with GroundStation(origin=HOME) as gcs, flying(sim, gcs):
            ids = await gcs.wait_ready(count=5, timeout=30.0)
            assert ids == [1, 2, 3, 4, 5]
            received: list[bytes] = []
            gcs.add_inbound_tap(lambda data, net: received.append(bytes(data)))
            fwd = await start_forwarding(gcs, [f"udpout:127.0.0.1:{qgc.port}"])
            assert fwd is not None and await start_forwarding(gcs, []) is None
            res["received_before"] = len(received)
            received.clear()
            await asyncio.sleep(3.0)
            qgc.drain()
            res["forwarded"] = list(qgc.datagrams)
            res["received"] = list(received)
            res["heartbeats"] = Counter(m.get_srcSystem() for m in qgc.of("HEARTBEAT"))
            res["positions"] = Counter(m.get_srcSystem() for m in qgc.of("GLOBAL_POSITION_INT"))

            # a heartbeat from outside reaches every vehicle, as it was sent
            hb = qgc.send(
                mav.MAVLink_heartbeat_message(
                    mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3
                )
            )
            # a command to vehicle 3 reaches vehicle 3 only; its ACK comes back to us outside
            req = qgc.send(
                mav.MAVLink_command_long_message(
                    3,
                    1,
                    mav.MAV_CMD_REQUEST_MESSAGE,
                    0,
                    mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
            )
            # broadcast (target 0) to all; an unknown target to nobody
            bcast = qgc.send(
                mav.MAVLink_command_long_message(
                    0,
                    0,
                    mav.MAV_CMD_REQUEST_MESSAGE,
                    0,
                    mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
            )
            qgc.send(
                mav.MAVLink_command_long_message(
                    77, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0
                )
            )
            # QGroundControl's stream requests would re-plan everyone's telemetry: dropped
            rds = qgc.send(mav.MAVLink_request_data_stream_message(2, 1, 0, 50, 1))
            await asyncio.sleep(0.5)
            qgc.drain()
            res["hb_to"] = frames_to(got, hb)
            res["req_to"] = frames_to(got, req)
            res["bcast_to"] = frames_to(got, bcast)
            res["rds_to"] = frames_to(got, rds)
            res["acks"] = [
                (m.get_srcSystem(), m.target_system)
                for m in qgc.of("COMMAND_ACK")
                if m.command == mav.MAV_CMD_REQUEST_MESSAGE
            ]

            # our setpoints keep priority: vehicle 2 is streamed to, vehicle 5 is not
            gcs.hold_position([2])
            sp = [
                qgc.send(
                    mav.MAVLink_set_position_target_global_int_message(
                        0,
                        target,
                        1,
                        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                        0x0DF8,
                        int(HOME[0] * 1e7),
                        int(HOME[1] * 1e7),
                        5.0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                        0,
                    )
                )
                for target in (2, 5)
            ]
            ned = qgc.send(
                mav.MAVLink_set_position_target_local_ned_message(
                    0, 2, 1, mav.MAV_FRAME_LOCAL_NED, 0x0DF8, 0, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0
                )
            )
            await asyncio.sleep(0.5)
            res["sp_to"] = [frames_to(got, f) for f in sp]
            res["ned_to"] = frames_to(got, ned)
            res["stats"] = fwd.stats()[0]
            res["describe"] = fwd.describe()
            res["link"] = gcs.link_stats()
    finally:
        qgc.close()
    return res


@pytest.fixture(scope="module")
def routing():
    return run_virtual(_routing(), timeout=120.0)


def test_every_datagram_from_the_vehicles_is_forwarded_unchanged(routing):
    assert routing["received"], "the ground station heard nothing"
    # byte for byte and in order: signatures and sequence numbers survive
    assert routing["forwarded"] == routing["received"]
    assert set(routing["heartbeats"]) == {1, 2, 3, 4, 5}
    assert set(routing["positions"]) == {1, 2, 3, 4, 5}
    assert min(routing["positions"].values()) >= 25  # 10 Hz for 3 s


def test_what_the_outside_sends_goes_to_the_vehicle_it_names(routing):
    assert routing["hb_to"] == {0, 1, 2, 3, 4}  # HEARTBEAT: every vehicle sees a 2nd GCS
    assert routing["req_to"] == {2}  # vehicle 3 is index 2
    assert routing["bcast_to"] == {0, 1, 2, 3, 4}
    assert (3, OUTSIDE_SYSID) in routing["acks"]  # its answer came back out
    assert routing["stats"]["unroutable"] == 1  # target 77: nobody
    assert routing["rds_to"] == set() and routing["stats"]["dropped_stream_requests"] == 1


def test_our_setpoints_keep_priority(routing):
    to2, to5 = routing["sp_to"]
    assert to2 == set() and to5 == {4}
    assert routing["ned_to"] == set()
    assert routing["stats"]["dropped_setpoints"] == 2
    assert "setpoints dropped" in routing["describe"]


def test_the_counters_add_up(routing):
    s = routing["stats"]
    assert s["datagrams_out"] >= len(routing["forwarded"])
    assert s["frames_in"] == 8 and s["send_errors"] == 0 and s["dropped_backlog"] == 0
    assert s["our_system_id"] == 0  # the outside GCS is 250, we are 255
    # routed: heartbeat x5, request x1, broadcast x5, setpoint to 5 x1
    assert s["routed"] == 12
    assert routing["link"]["handler_errors"] == 0


async def _land_four() -> dict:
    sim = InProcessSitl.build(5, home=HOME, layout="grid", min_separation=5.0)
    qgc = OutsideGcs()
    res: dict = {}
    try:
        async with GroundStation(origin=HOME) as gcs, flying(sim, gcs):
            ids = await gcs.wait_ready(count=5, timeout=30.0, min_fix=3)
            await start_forwarding(gcs, [f"udpout:127.0.0.1:{qgc.port}"])
            assert (await gcs.fleet.set_mode(ModeIntent.GUIDED)).ok
            assert (await gcs.fleet.arm_when_ready()).ok
            assert (await gcs.fleet.takeoff(3.0)).ok
            t = gcs.table
            rows = t.rows_of(ids)
            assert await gcs.wait_until(lambda: bool(np.all(t.alt_rel[rows] > 2.7)), 20.0)
            for _ in range(3):  # QGroundControl resends until acknowledged: one event
                qgc.send(
                    mav.MAVLink_command_long_message(
                        4, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0
                    )
                )
            r4 = t.rows[4]
            res["landed"] = await gcs.wait_until(lambda: bool(t.alt_rel[r4] < 0.3), 20.0)
            res["alt"] = {s: float(t.alt_rel[t.rows[s]]) for s in ids}
            res["truth_alt"] = sim.world.position_enu[:, 2].copy()
            res["modes"] = {s: gcs.state(s).mode.name for s in ids}
            res["events"] = [e for e in gcs.events if e.kind is EventKind.OUTSIDE_COMMAND]
            qgc.drain()
            res["acks"] = [
                m.get_srcSystem()
                for m in qgc.of("COMMAND_ACK")
                if m.command == mav.MAV_CMD_NAV_LAND and m.target_system == OUTSIDE_SYSID
            ]
            await gcs.fleet.land()
    finally:
        qgc.close()
    return res


def test_an_outside_land_lands_that_vehicle_only_and_is_an_event():
    res = run_virtual(_land_four(), timeout=200.0)
    assert res["landed"], res["alt"]
    assert res["modes"][4] == "LAND"
    assert all(res["alt"][s] > 2.5 for s in (1, 2, 3, 5)), res["alt"]
    assert res["truth_alt"][3] < 0.3 and (np.delete(res["truth_alt"], 3) > 2.5).all()
    assert 4 in res["acks"]
    (ev,) = res["events"]
    assert ev.sysid == 4 and ev.detail.startswith("MAV_CMD_NAV_LAND from udpout:127.0.0.1:")


def test_an_outside_mode_change_names_the_mode():
    async def main():
        sim = InProcessSitl.build(2, home=HOME, layout="grid", min_separation=5.0)
        qgc = OutsideGcs()
        try:
            async with GroundStation(origin=HOME) as gcs, flying(sim, gcs):
                await gcs.wait_ready(count=2, timeout=30.0)
                fwd = await start_forwarding(gcs, [f"udpout:127.0.0.1:{qgc.port}"])
                await asyncio.sleep(1.0)
                qgc.send(mav.MAVLink_set_mode_message(2, 1, 5))  # LOITER
                alt_hold = (1, 2, 0, 0, 0, 0, 0)  # custom mode 2
                qgc.send(
                    mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, *alt_hold)
                )
                qgc.enc.srcSystem = 255  # an outside GCS left at QGroundControl's default id
                qgc.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, 8, 0, 0, 4, 3))
                await asyncio.sleep(0.5)
                return [
                    (e.sysid, e.detail) for e in gcs.events if e.kind is EventKind.OUTSIDE_COMMAND
                ], fwd
        finally:
            qgc.close()

    events, fwd = run_virtual(main(), timeout=60.0)
    assert sorted(events) == [
        (1, f"MAV_CMD_DO_SET_MODE ALT_HOLD from udpout:127.0.0.1:{fwd.outs[0].target.url.port}"),
        (2, f"SET_MODE LOITER from udpout:127.0.0.1:{fwd.outs[0].target.url.port}"),
    ]
    assert fwd.outs[0].commands == 2
    assert fwd.outs[0].our_system_id == 1 and "our own system id" in fwd.describe()


async def _two_networks() -> dict:
    """Two simulators, each vehicles 1-2, on networks 0 and 1 (vehicle ids 1, 2, 257, 258),
    one outside GCS per network."""
    from swarmgcs.link.transports import MemoryConnection

    homes = [HOME, (HOME[0] + 0.01, HOME[1], HOME[2])]  # 1.1 km apart: told apart by lat
    sims = [InProcessSitl.build(2, home=h, layout="grid", min_separation=5.0) for h in homes]
    got = [record_what_vehicles_get(sim) for sim in sims]
    qgcs = [OutsideGcs(), OutsideGcs()]
    res: dict = {}
    try:
        async with GroundStation(origin=HOME) as gcs:
            tasks = []
            for net, sim in enumerate(sims):
                conn = MemoryConnection(f"sitl{net}", gcs.codec_of(net), gcs.sink, sim.link.receive)
                sim.link.gcs = conn
                tasks.append(asyncio.ensure_future(sim.run()))
                await gcs.attach(conn, net)
            try:
                ids = await gcs.wait_ready(count=4, timeout=30.0)
                res["ids"] = ids
                outs = [f"udpout:127.0.0.1:{qgcs[0].port}", f"udpout:127.0.0.1:{qgcs[1].port}@1"]
                fwd = await start_forwarding(gcs, outs)
                await asyncio.sleep(2.0)
                for q in qgcs:
                    q.drain()
                res["seen"] = [
                    [(m.get_srcSystem(), m.lat * 1e-7) for m in q.of("GLOBAL_POSITION_INT")]
                    for q in qgcs
                ]
                req = mav.MAVLink_command_long_message(
                    1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0
                )
                frame = qgcs[1].send(req)  # to system 1 of network 1: vehicle 257
                await asyncio.sleep(0.5)
                res["to"] = [frames_to(g, frame) for g in got]
                res["stats"] = fwd.stats()
            finally:
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
    finally:
        for q in qgcs:
            q.close()
    return res


def test_an_out_serves_one_network_and_routes_within_it():
    res = run_virtual(_two_networks(), timeout=60.0)
    assert res["ids"] == [1, 2, 257, 258]
    seen0, seen1 = res["seen"]
    assert {s for s, _ in seen0} == {1, 2} and {s for s, _ in seen1} == {1, 2}
    assert len(seen0) > 20 and len(seen1) > 20
    # each outside GCS heard its own network only (the two fleets are 1.1 km apart)
    assert all(abs(lat - HOME[0]) < 0.001 for _, lat in seen0)
    assert all(abs(lat - HOME[0] - 0.01) < 0.001 for _, lat in seen1)
    s0, s1 = res["stats"]
    assert s0["network"] == 0 and s1["network"] == 1
    assert s0["datagrams_out"] > 0 and s1["datagrams_out"] > 0
    assert res["to"] == [set(), {0}]  # network 1's vehicle 1, not network 0's
    assert s1["routed"] == 1 and s0["frames_in"] == 0


async def _nobody_listening() -> dict:
    sim = InProcessSitl.build(3, home=HOME, layout="grid", min_separation=5.0)
    res: dict = {}
    dead = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dead.bind(("127.0.0.1", 0))
    port = dead.getsockname()[1]
    dead.close()  # nobody on this port: ICMP port unreachable for each datagram
    async with GroundStation(origin=HOME) as gcs, flying(sim, gcs):
        await gcs.wait_ready(count=3, timeout=30.0)
        t = gcs.table
        k = t.msg_column[mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
        rows = t.rows_of([1, 2, 3])
        before = t.store["counts"][rows, k].copy()
        await asyncio.sleep(2.0)
        res["without"] = t.store["counts"][rows, k] - before
        fwd = await start_forwarding(gcs, [f"udpout:127.0.0.1:{port}", "udpin:127.0.0.1:0"])
        before = t.store["counts"][rows, k].copy()
        await asyncio.sleep(2.0)
        res["with"] = t.store["counts"][rows, k] - before
        res["stats"] = fwd.stats()
        res["lost"] = [e for e in gcs.events if e.kind is EventKind.LOST]
        res["link"] = gcs.link_stats()
    res["closed"] = all(o.conn.closed for o in fwd.outs)
    return res


def test_an_out_with_nobody_listening_changes_nothing_for_the_link():
    res = run_virtual(_nobody_listening(), timeout=60.0)
    assert (res["with"] >= res["without"] - 1).all(), (res["with"], res["without"])
    udpout, udpin = res["stats"]
    assert udpout["datagrams_out"] > 0  # it tried; the errors were swallowed and counted
    assert udpout["send_errors"] > 0
    assert udpin["peers"] == 0 and udpin["datagrams_out"] == 0  # nobody connected yet
    assert res["lost"] == [] and res["link"]["handler_errors"] == 0
    assert res["closed"]  # closed with the ground station


def test_an_out_that_cannot_be_opened_or_has_no_network_is_a_value_error():
    async def main():
        async with GroundStation(origin=HOME) as gcs:
            with pytest.raises(ValueError, match=r"--out udpin:192\.0\.2\.1:9: cannot open"):
                await Forwarder(gcs, ["udpin:192.0.2.1:9"]).open()
            with pytest.raises(ValueError, match=r"--out udpout:127\.0\.0\.1:9@3: .*no network 3"):
                await Forwarder(gcs, ["udpout:127.0.0.1:9@3"]).open()
        with pytest.raises(RuntimeError, match="ground station first"):
            await Forwarder(GroundStation(), ["udpout:127.0.0.1:9"]).open()

    asyncio.run(main())


def test_tcpin_serves_a_client_and_a_slow_one_loses_datagrams_not_memory(monkeypatch):
    """tcpin: a client connects, hears the vehicles and is heard by them; while its backlog
    is over BACKLOG_BYTES (here: set to -1, as if it never read), datagrams are skipped
    and counted, and the vehicles' link goes on."""
    from swarmgcs.link import forward as forward_mod

    async def main():
        sim = InProcessSitl.build(3, home=HOME, layout="grid", min_separation=5.0)
        async with GroundStation(origin=HOME) as gcs, flying(sim, gcs):
            await gcs.wait_ready(count=3, timeout=30.0)
            fwd = await start_forwarding(gcs, ["tcpin:127.0.0.1:0"])
            host, port = fwd.local_addresses()[0][:2]
            client = socket.create_connection((host, port))
            client.setblocking(False)
            try:
                assert await gcs.wait_until(lambda: fwd.outs[0].peers == 1, 5.0)
                enc = mav.MAVLink(None, srcSystem=OUTSIDE_SYSID, srcComponent=190)
                hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, 8, 0, 0, 4, 3)
                client.sendall(hb.pack(enc))
                await asyncio.sleep(2.0)
                heard = b""
                with contextlib.suppress(BlockingIOError):
                    while chunk := client.recv(1 << 20):
                        heard += chunk
                o = fwd.outs[0]
                sent = o.datagrams_out
                monkeypatch.setattr(forward_mod, "BACKLOG_BYTES", -1)
                await asyncio.sleep(2.0)
                return o.stats(), sent, heard
            finally:
                client.close()

    stats, sent, heard = run_virtual(main(), timeout=60.0)
    assert stats["frames_in"] == 1 and stats["routed"] == 3  # its heartbeat, to 3 vehicles
    msgs = mav.MAVLink(None).parse_buffer(heard) or []
    assert {m.get_srcSystem() for m in msgs if m.get_type() == "HEARTBEAT"} == {1, 2, 3}
    assert sent > 0 and stats["datagrams_out"] == sent  # nothing written once "slow"
    assert stats["dropped_backlog"] > 0


# ==================================================================== slow: real UDP, real time
@pytest.fixture
def sitl_factory():
    from test_sitl_cli import sitl_processes

    yield from sitl_processes()


class MavutilClient:
    """A pymavlink ``mavutil`` connection on udpin:127.0.0.1:P in a thread (QGroundControl
    as far as the test is concerned): it counts what it hears per vehicle and sends its
    own heartbeat at 1 Hz."""

    def __init__(self, port: int) -> None:
        from pymavlink import mavutil

        self.m = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=OUTSIDE_SYSID, source_component=190
        )
        self.counts: Counter = Counter()
        self.window: Counter = Counter()
        self.counting = False
        self.acks: list[tuple[int, int, int]] = []
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        next_hb = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_hb:  # (mavutil's udpin sends nothing before it heard a sender)
                with self.lock:
                    self.m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4)
                next_hb = now + 1.0
            msg = self.m.recv_match(blocking=True, timeout=0.05)
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            key = (msg.get_srcSystem(), msg.get_type())
            with self.lock:
                self.counts[key] += 1
                if self.counting:
                    self.window[key] += 1
                if msg.get_type() == "COMMAND_ACK":
                    self.acks.append((msg.get_srcSystem(), msg.command, msg.target_system))

    def send(self, msg) -> None:
        with self.lock:
            self.m.mav.send(msg)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.m.close()


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.slow
def test_a_mavutil_client_on_the_out_watches_and_lands_vehicle_4(sitl_factory):
    n = 5
    sitl = sitl_factory(n)
    port = _free_udp_port()
    client = MavutilClient(port)
    urls = [f"udpout:127.0.0.1:{sitl.port(i)}" for i in range(1, n + 1)]
    window = 5.0
    res: dict = {}

    async def main():
        async with GroundStation(urls, origin=HOME) as gcs:
            ids = await gcs.wait_ready(count=n, timeout=30.0, min_fix=3)
            assert ids == [1, 2, 3, 4, 5]
            fwd = await start_forwarding(
                gcs, [f"udpout:127.0.0.1:{port}", f"udpout:127.0.0.1:{_free_udp_port()}"]
            )
            await asyncio.sleep(2.0)  # the client's first heartbeats have gone round
            t = gcs.table
            rows = t.rows_of(ids)
            kpos = t.msg_column[mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
            khb = t.msg_column[mav.MAVLINK_MSG_ID_HEARTBEAT]
            before = t.store["counts"][rows].copy()
            with client.lock:
                client.counting = True
            await asyncio.sleep(window)
            with client.lock:
                client.counting = False
                seen = dict(client.window)
            ours = t.store["counts"][rows] - before
            res["ours_pos_hz"] = ours[:, kpos] / window
            res["ours_hb_hz"] = ours[:, khb] / window
            res["their_pos_hz"] = (
                np.array([seen.get((s, "GLOBAL_POSITION_INT"), 0) for s in ids]) / window
            )
            res["their_hb_hz"] = np.array([seen.get((s, "HEARTBEAT"), 0) for s in ids]) / window

            assert (await gcs.fleet.set_mode(ModeIntent.GUIDED)).ok
            assert (await gcs.fleet.arm_when_ready()).ok
            assert (await gcs.fleet.takeoff(4.0)).ok
            assert await gcs.wait_until(lambda: bool(np.all(t.alt_rel[rows] > 3.6)), 30.0)
            gcs.hold_position(ids)  # the orchestrator streams to every vehicle
            client.send(
                mav.MAVLink_set_position_target_global_int_message(
                    0,
                    2,
                    1,
                    mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                    0x0DF8,
                    int(HOME[0] * 1e7),
                    int(HOME[1] * 1e7),
                    20.0,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
            )
            client.send(
                mav.MAVLink_command_long_message(4, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
            )
            r4 = t.rows[4]
            res["landed"] = await gcs.wait_until(lambda: bool(t.alt_rel[r4] < 0.3), 30.0)
            res["alt"] = {s: float(t.alt_rel[t.rows[s]]) for s in ids}
            res["events"] = [
                (e.sysid, e.detail) for e in gcs.events if e.kind is EventKind.OUTSIDE_COMMAND
            ]
            res["stats"] = fwd.stats()
            res["lost"] = [e.sysid for e in gcs.events if e.kind is EventKind.LOST]
            res["acks"] = list(client.acks)
            await gcs.fleet.land()

    try:
        asyncio.run(asyncio.wait_for(main(), 150.0))
    finally:
        client.close()
    ours, theirs = res["ours_pos_hz"], res["their_pos_hz"]
    print(
        f"GLOBAL_POSITION_INT Hz ours {ours.round(2)} outside {theirs.round(2)}; "
        f"HEARTBEAT Hz ours {res['ours_hb_hz'].round(2)} outside {res['their_hb_hz'].round(2)}"
    )
    assert (ours > 5.0).all(), ours  # 10 Hz asked
    np.testing.assert_allclose(theirs, ours, rtol=0.15, atol=0.5)
    np.testing.assert_allclose(res["their_hb_hz"], res["ours_hb_hz"], rtol=0.25, atol=0.3)
    assert (res["their_hb_hz"] > 0.5).all()
    assert res["landed"], res["alt"]
    assert all(res["alt"][s] > 3.0 for s in (1, 2, 3, 5)), res["alt"]
    assert (4, mav.MAV_CMD_NAV_LAND, OUTSIDE_SYSID) in res["acks"]
    assert [s for s, _ in res["events"]] == [4]
    assert res["events"][0][1] == f"MAV_CMD_NAV_LAND from udpout:127.0.0.1:{port}"
    good, dead = res["stats"]
    assert good["dropped_setpoints"] == 1  # vehicle 2 was being streamed to
    assert dead["send_errors"] > 0 and res["lost"] == []
