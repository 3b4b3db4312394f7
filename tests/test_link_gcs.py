"""The ground station against fake vehicles over real UDP sockets on 127.0.0.1.

The fake (tests/fakevehicle.py) is written against pymavlink directly; vehicle i has
system id i, listens on its own port and answers the last sender (like ArduPilot's udpin),
or sends to one shared ground-station port. All ports are ephemeral.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time

import numpy as np
import pytest
from fakevehicle import HOME, FakeFleet
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.geo import MissionFrame
from swarmgcs.link import (
    CommandError,
    CommandTimeout,
    CopterMode,
    EventKind,
    FleetError,
    GroundStation,
    MavResult,
    ModeIntent,
    ParamError,
    Px4Mode,
    UnknownVehicleError,
)
from swarmgcs.link.autopilots import PX4
from swarmgcs.link.commands import Confirmed

pytestmark = pytest.mark.slow  # fake vehicles over real UDP, in real time

ORIGIN = MissionFrame(HOME[0], HOME[1], HOME[2])


def run(coro, timeout: float = 40.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


def udpout_urls(ports: list[int]) -> list[str]:
    return [f"udpout:127.0.0.1:{p}" for p in ports]


async def climb_to(gcs: GroundStation, ids: list[int], alt: float, timeout: float = 8.0) -> None:
    t = gcs.table
    rows = t.rows_of(ids)
    ok = await gcs.wait_until(lambda: bool(np.all(np.abs(t.alt_rel[rows] - alt) < 0.05)), timeout)
    assert ok, f"altitudes {t.alt_rel[rows]} did not reach {alt}"


def table_matches_truth(gcs: GroundStation, fleet: FakeFleet) -> bool:
    try:
        assert_table_matches_truth(gcs, fleet)
    except AssertionError:
        return False
    return True


def assert_table_matches_truth(gcs: GroundStation, fleet: FakeFleet) -> None:
    t = gcs.table
    ids = [v.sysid for v in fleet.vehicles]
    rows = t.rows_of(ids)
    truth_lat = np.array([v.lat for v in fleet.vehicles])
    truth_lon = np.array([v.lon for v in fleet.vehicles])
    truth_alt = np.array([v.alt_rel for v in fleet.vehicles])
    # degE7 and mm on the wire: 1.1 cm and 1 mm of quantisation
    np.testing.assert_allclose(t.lat[rows], truth_lat, atol=2e-7)
    np.testing.assert_allclose(t.lon[rows], truth_lon, atol=2e-7)
    np.testing.assert_allclose(t.alt_rel[rows], truth_alt, atol=2e-3)
    enu_truth = ORIGIN.to_local(truth_lat, truth_lon, truth_alt)
    np.testing.assert_allclose(t.positions_enu()[rows], enu_truth, atol=0.02)


async def _fly_twenty(shared_port: bool) -> None:
    fleet = FakeFleet.make(20)
    if not shared_port:
        ports = await fleet.serve_each()
        urls: str | list[str] = udpout_urls(ports)
    else:
        urls = "udpin:127.0.0.1:0"
    async with fleet, GroundStation(urls, origin=ORIGIN) as gcs:
        if shared_port:
            host, port = gcs.local_addresses()[0]
            await fleet.connect_all(host, port)  # vehicles that send to a GCS speak first
        ids = await gcs.wait_ready(count=20, timeout=10)
        assert ids == list(range(1, 21))
        started = time.monotonic()
        await gcs.fleet.set_mode(ModeIntent.GUIDED)
        await gcs.fleet.arm()
        res = await gcs.fleet.takeoff(10.0)
        assert res.ok and res.succeeded == ids
        # concurrently: 60 acknowledged commands in about one command timeout (1 s), not 60
        assert time.monotonic() - started < 2.0
        assert all(v.custom_mode == 4 and v.armed for v in fleet.vehicles)
        await climb_to(gcs, ids, 10.0)
        ok = await gcs.wait_until(
            lambda: all(gcs.state(s).mode is CopterMode.GUIDED and gcs.state(s).armed for s in ids),
            3.0,
        )
        assert ok
        # the table holds the last report: give the one after the climb time to arrive
        await gcs.wait_until(lambda: table_matches_truth(gcs, fleet), 2.0)
        assert_table_matches_truth(gcs, fleet)
        assert gcs.link_stats()["bad_frames"] == 0
        assert float(np.max(gcs.table.packet_loss)) == 0.0


def test_twenty_vehicles_on_twenty_ports_take_off_together():
    run(_fly_twenty(shared_port=False))


def test_twenty_vehicles_sharing_one_gcs_port_take_off_together():
    run(_fly_twenty(shared_port=True))


async def _lost_at_default_timeout() -> None:
    fleet = FakeFleet.make(3)
    ports = await fleet.serve_each()
    async with fleet, GroundStation(udpout_urls(ports), origin=ORIGIN) as gcs:
        assert gcs.config.lost_timeout == 5.0
        await gcs.wait_ready(count=3, timeout=5)
        lost_at: dict[int, float] = {}

        def on_event(e) -> None:
            if e.kind is EventKind.LOST:
                lost_at.setdefault(e.sysid, time.monotonic())

        gcs.subscribe(on_event)
        silent = fleet.by_sysid(2)
        silent.pause()
        paused_at = time.monotonic()
        assert await gcs.wait_until(lambda: 2 in lost_at, 7.0)
        took = lost_at[2] - paused_at
        assert 4.8 <= took <= 6.0, took
        assert gcs.table.lost.tolist() == [False, True, False]
        assert all(gcs.now() - gcs.state(s).last_heard < 0.5 for s in (1, 3))  # unaffected
        before = silent.commands[mav.MAV_CMD_SET_MESSAGE_INTERVAL]
        silent.resume()
        assert await gcs.wait_until(lambda: not gcs.table.lost[gcs.table.rows[2]], 2.0)
        assert any(e.kind is EventKind.REGAINED and e.sysid == 2 for e in gcs.events)
        # taken back: its streams are asked for again
        assert await gcs.wait_until(
            lambda: silent.commands[mav.MAV_CMD_SET_MESSAGE_INTERVAL] > before, 2.0
        )
        await gcs.arm(2)  # and it obeys again
        assert silent.armed


def test_silent_vehicle_is_lost_within_six_seconds_and_taken_back():
    run(_lost_at_default_timeout())


async def _port_goes_silent() -> None:
    fleet = FakeFleet.make(4)
    ports = await fleet.serve_each()
    async with fleet, GroundStation(udpout_urls(ports), origin=ORIGIN, lost_timeout=1.0) as gcs:
        await gcs.wait_ready(count=4, timeout=5)
        v = fleet.by_sysid(3)
        v.close()  # the port is gone: ICMP unreachable for our heartbeats
        closed_at = time.monotonic()
        assert await gcs.wait_until(lambda: bool(gcs.table.lost[gcs.table.rows[3]]), 3.0)
        assert time.monotonic() - closed_at <= 2.0
        assert gcs.table.lost.tolist() == [False, False, True, False]
        await asyncio.sleep(0.5)
        await v.serve(ports[2])  # the process comes back on its port, knowing no peer
        # it answers once our next 1 Hz heartbeat reaches it
        assert await gcs.wait_until(lambda: not gcs.table.lost[gcs.table.rows[3]], 2.5)
        assert await gcs.wait_until(lambda: not math.isnan(gcs.state(3).lat), 2.0)
        assert gcs.table.lost.tolist() == [False] * 4


def test_closed_port_is_lost_and_taken_back_when_it_reopens():
    run(_port_goes_silent())


async def _refused_and_unanswered() -> None:
    fleet = FakeFleet.make(2)
    ports = await fleet.serve_each()
    v1, v2 = fleet.vehicles
    v1.refuse[mav.MAV_CMD_COMPONENT_ARM_DISARM] = mav.MAV_RESULT_DENIED
    v2.ignore.add(mav.MAV_CMD_NAV_TAKEOFF)
    cfg = {"command_timeout": 0.2, "command_retries": 2}
    async with fleet, GroundStation(udpout_urls(ports), origin=ORIGIN, **cfg) as gcs:
        await gcs.wait_ready(count=2, timeout=5)
        with pytest.raises(CommandError) as err:
            await gcs.arm(1)
        assert err.value.result is MavResult.DENIED
        assert (err.value.sysid, err.value.command) == (1, mav.MAV_CMD_COMPONENT_ARM_DISARM)
        assert v1.commands[mav.MAV_CMD_COMPONENT_ARM_DISARM] == 1  # a refusal is not retried
        await gcs.set_mode(2, "GUIDED")
        await gcs.arm(2)
        t0 = time.monotonic()
        with pytest.raises(CommandTimeout) as tmo:
            await gcs.takeoff(2, 10.0)
        took = time.monotonic() - t0
        assert tmo.value.attempts == 3 and tmo.value.sysid == 2
        assert 0.55 <= took <= 1.5, took
        assert v2.commands[mav.MAV_CMD_NAV_TAKEOFF] == 3
        assert [c for cmd, c, _ in v2.command_log if cmd == mav.MAV_CMD_NAV_TAKEOFF] == [0, 1, 2]
        assert len(gcs.expectations) == 0  # nothing left waiting
        with pytest.raises(CommandError) as mode_err:
            await gcs.set_mode(2, CopterMode.ACRO)  # the fake knows no ACRO: FAILED
        assert mode_err.value.result is MavResult.FAILED
        with pytest.raises(UnknownVehicleError):
            await gcs.arm(77)


def test_refused_command_raises_typed_error_and_unanswered_times_out():
    run(_refused_and_unanswered())


async def _lost_acks() -> None:
    fleet = FakeFleet.make(2)
    ports = await fleet.serve_each()
    v1, v2 = fleet.vehicles
    # vehicle 1: the ACKs of its mode change, arming and take-off are all lost
    for cmd in (mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_COMPONENT_ARM_DISARM):
        v1.drop_acks[cmd] = 99
    v1.drop_acks[mav.MAV_CMD_NAV_TAKEOFF] = 99
    # vehicle 2: the take-off ACK is lost; the resend is refused (FAILED: already flying)
    v2.drop_acks[mav.MAV_CMD_NAV_TAKEOFF] = 1
    async with fleet, GroundStation(udpout_urls(ports), origin=ORIGIN) as gcs:
        await gcs.wait_ready(count=2, timeout=5)
        mode = await gcs.fleet.set_mode("GUIDED")
        assert set(mode.returned.values()) == {CopterMode.GUIDED}
        await gcs.fleet.arm()
        res = await gcs.fleet.takeoff(5.0)
        assert res.ok and v1.armed and v2.armed
        assert isinstance(res[1], Confirmed) and res[1].result is None  # seen climbing
        # seen climbing before a resend, or the resend refused while it climbs (that order
        # is pinned down in tests/test_link_commands.py)
        assert isinstance(res[2], Confirmed) and res[2].result in (None, MavResult.FAILED)
        confirmations = [c for cmd, c, _ in v2.command_log if cmd == mav.MAV_CMD_NAV_TAKEOFF]
        assert confirmations in ([0], [0, 1])  # a resend carries confirmation 1
        assert v1.commands[mav.MAV_CMD_NAV_TAKEOFF] <= 2  # not resent once it climbed
        assert await gcs.wait_until(lambda: v1.z > 4.5 and v2.z > 4.5, 10.0)


def test_commands_whose_acks_are_lost_are_done_by_the_vehicles_state():
    run(_lost_acks())


async def _climb_seen_without_heartbeats() -> None:
    fleet = FakeFleet.make(1)
    ports = await fleet.serve_each()
    (v,) = fleet.vehicles
    v.drop_acks[mav.MAV_CMD_NAV_TAKEOFF] = 99
    async with fleet, GroundStation(udpout_urls(ports), origin=ORIGIN) as gcs:
        await gcs.wait_ready(count=1, timeout=5)
        await gcs.set_mode(1, "GUIDED")
        v.heartbeat_period = v._next_hb = 1e12  # from here on every HEARTBEAT is lost
        await gcs.arm(1)  # its ACK says so
        assert not gcs.table.armed[gcs.table.row_of(1)]  # no HEARTBEAT has shown it
        res = await gcs.takeoff(1, 5.0)
        assert isinstance(res, Confirmed) and v.z >= 1.0


def test_a_take_off_seen_in_the_air_is_done_though_no_heartbeat_showed_it_armed():
    """At 30 % bursty loss 7 s of a vehicle's HEARTBEATs were lost while it climbed to
    10 m and its take-off ACK too: its position alone shows the take-off worked."""
    run(_climb_seen_without_heartbeats())


async def _fleet_partial_failure() -> None:
    fleet = FakeFleet.make(5)
    ports = await fleet.serve_each()
    fleet.by_sysid(3).refuse[mav.MAV_CMD_COMPONENT_ARM_DISARM] = mav.MAV_RESULT_TEMPORARILY_REJECTED
    async with fleet, GroundStation(udpout_urls(ports), origin=ORIGIN) as gcs:
        await gcs.wait_ready(count=5, timeout=5)
        with pytest.raises(FleetError) as err:
            await gcs.fleet.arm()
        res = err.value.result
        assert res.failed == [3] and res.succeeded == [1, 2, 4, 5]
        assert isinstance(res[3], CommandError)
        assert res[3].result is MavResult.TEMPORARILY_REJECTED
        assert "1 of 5 vehicles failed" in str(err.value)
        assert [v.armed for v in fleet.vehicles] == [True, True, False, True, True]
        res2 = await gcs.fleet.disarm([1, 2], check=False)
        assert res2.ok and len(res2) == 2
        assert [v.armed for v in fleet.vehicles] == [False, False, False, True, True]


def test_fleet_operation_reports_every_vehicle_and_never_hides_a_failure():
    run(_fleet_partial_failure())


async def _setpoints() -> None:
    fleet = FakeFleet.make(3)
    ports = await fleet.serve_each()
    async with fleet, GroundStation(udpout_urls(ports), origin=ORIGIN) as gcs:
        ids = await gcs.wait_ready(count=3, timeout=5)
        await gcs.fleet.set_mode(ModeIntent.GUIDED)
        await gcs.fleet.arm()
        await gcs.fleet.takeoff(5.0)
        await climb_to(gcs, ids, 5.0)
        goal = np.array([[20.0, -10.0, 12.0], [25.0, -10.0, 12.0], [30.0, -10.0, 12.0]])
        vel = np.array([[1.0, 2.0, 0.5], [1.0, 2.0, 0.5], [1.0, 2.0, 0.5]])  # east, north, up
        for v in fleet.vehicles:
            v.setpoints.clear()
        assert gcs.send_setpoints_enu(ids, goal, vel) == 3
        await asyncio.sleep(0.1)
        lat, lon, _ = ORIGIN.from_local(goal)
        for i, v in enumerate(fleet.vehicles):
            (sp,) = v.setpoints
            assert (sp.frame, sp.type_mask) == (6, 0x0DC0)
            assert (sp.target_system, sp.target_component) == (v.sysid, 1)
            assert sp.lat_int == round(lat[i] * 1e7) and sp.lon_int == round(lon[i] * 1e7)
            assert sp.alt == pytest.approx(12.0)
            assert (sp.vx, sp.vy, sp.vz) == pytest.approx((2.0, 1.0, -0.5))  # NED
        # closed loop: the vehicles fly there and the table sees them arrive
        t = gcs.table
        rows = t.rows_of(ids)
        ok = await gcs.wait_until(
            lambda: float(np.max(np.abs(t.positions_enu()[rows] - goal))) < 0.05, 8.0
        )
        assert ok, t.positions_enu()[rows] - goal
        # keep-alive: silent caller -> the last setpoint is resent as a hold at 1 Hz
        for v in fleet.vehicles:
            v.setpoints.clear()
        await asyncio.sleep(2.3)
        for v in fleet.vehicles:
            assert 2 <= len(v.setpoints) <= 3, len(v.setpoints)
            assert all((s.vx, s.vy, s.vz) == (0.0, 0.0, 0.0) for s in v.setpoints)
        with pytest.raises(ValueError, match="non-finite"):
            gcs.send_setpoints([1], [math.nan], [8.5], [10.0])
        with pytest.raises(UnknownVehicleError):
            gcs.send_setpoints([99], [47.0], [8.5], [10.0])
        await gcs.fleet.land()
        for v in fleet.vehicles:
            v.setpoints.clear()
        await asyncio.sleep(1.3)
        assert all(not v.setpoints for v in fleet.vehicles)  # landing stops the keep-alive
        await climb_to(gcs, ids, 0.0)
        assert await gcs.wait_until(lambda: not any(t.armed[rows]), 3.0)


def test_setpoints_are_encoded_per_vehicle_followed_and_kept_alive():
    run(_setpoints())


async def _px4() -> None:
    fleet = FakeFleet.make(2, autopilot="px4")
    ports = await fleet.serve_each()
    async with fleet, GroundStation(udpout_urls(ports), origin=ORIGIN) as gcs:
        ids = await gcs.wait_ready(count=2, timeout=5)
        assert all(gcs.state(s).mode is Px4Mode.POSCTL for s in ids)
        await gcs.fleet.arm()
        await gcs.fleet.takeoff(10.0)
        # PX4 takes the takeoff altitude above mean sea level
        for v in fleet.vehicles:
            (p,) = [p for cmd, _, p in v.command_log if cmd == mav.MAV_CMD_NAV_TAKEOFF]
            assert p[6] == pytest.approx(HOME[2] + 10.0, abs=0.01)
        await climb_to(gcs, ids, 10.0)
        assert await gcs.wait_until(
            lambda: all(gcs.state(s).mode is Px4Mode.AUTO_TAKEOFF for s in ids), 2.0
        )
        t0 = time.monotonic()
        res = await gcs.fleet.set_mode(ModeIntent.GUIDED)  # OFFBOARD after a setpoint preroll
        assert set(res.returned.values()) == {Px4Mode.OFFBOARD}
        assert time.monotonic() - t0 >= PX4.guided_preroll_s
        v = fleet.vehicles[0]
        n0 = len(v.setpoints)
        await asyncio.sleep(1.0)
        assert len(v.setpoints) - n0 >= 4  # the keep-alive holds OFFBOARD above 2 Hz
        assert await gcs.wait_until(
            lambda: all(gcs.state(s).mode is Px4Mode.OFFBOARD for s in ids), 2.0
        )
        assert gcs.state(1).mode.label == "OFFBOARD"
        await gcs.fleet.set_mode(ModeIntent.LAND)
        assert await gcs.wait_until(lambda: gcs.state(1).mode_label == "AUTO.LAND", 2.0)


def test_px4_offboard_preroll_keepalive_and_amsl_takeoff():
    run(_px4())


async def _streams_fallback_and_params() -> None:
    fleet = FakeFleet.make(1, supports_message_interval=False)
    ports = await fleet.serve_each()
    v = fleet.vehicles[0]
    # a 3 s budget: the unknown parameter below is given up on after it, not after 20 s
    gcs = GroundStation(udpout_urls(ports), command_timeout=0.2, command_budget=3.0)
    async with fleet, gcs:
        tapped: list[bytes] = []
        gcs.add_tap(tapped.append)
        assert await gcs.wait_ready(count=1, timeout=5) == [1]
        assert gcs.stream_method[1] == "data_stream"
        groups = {g for g, _ in v.data_stream_requests}
        assert groups == {mav.MAV_DATA_STREAM_POSITION, mav.MAV_DATA_STREAM_EXTENDED_STATUS}
        assert (mav.MAV_DATA_STREAM_POSITION, 10) in v.data_stream_requests
        # the origin is learned from the first vehicle's home when none was given
        assert gcs.origin is not None and gcs.origin.lat == pytest.approx(HOME[0])
        await asyncio.sleep(2.2)
        rate = gcs.state(1).rates["GLOBAL_POSITION_INT"]
        assert 6.0 <= rate <= 11.0, rate
        assert await gcs.get_param(1, "WPNAV_SPEED") == 500.0
        assert await gcs.get_param(1, "FENCE_ENABLE") == 0
        assert await gcs.set_param(1, "WPNAV_SPEED", 750.0) == 750.0
        assert v.params["WPNAV_SPEED"][0] == 750.0
        assert await gcs.set_param(1, "FENCE_ENABLE", 1) == 1
        with pytest.raises(ParamError, match="kept 1"):
            await gcs.set_param(1, "SYSID_THISMAV", 9)
        with pytest.raises(ParamError, match="no PARAM_VALUE"):
            await gcs.get_param(1, "NO_SUCH_PARAM")
        ids = [f[7] | f[8] << 8 | f[9] << 16 for f in tapped if f[:1] == b"\xfd"]
        assert ids.count(mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ) >= 4  # out (incl. retries)
        assert ids.count(mav.MAVLINK_MSG_ID_PARAM_VALUE) >= 5  # in
        assert mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT in ids
        assert gcs.state(1).gps_fix == 3 and gcs.state(1).satellites == 14
        assert gcs.state(1).battery_voltage == pytest.approx(16.2)


def test_stream_fallback_origin_from_home_and_parameters():
    run(_streams_fallback_and_params())


async def _garbage() -> None:
    fleet = FakeFleet.make(2)
    async with fleet, GroundStation("udpin:127.0.0.1:0", origin=ORIGIN) as gcs:
        host, port = gcs.local_addresses()[0]
        await fleet.connect_all(host, port)
        rng = np.random.default_rng(7)
        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for i in range(200):
                data = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8)
                if i % 3 == 0:
                    data[0] = 0xFD  # looks like a frame start
                junk.sendto(data.tobytes(), (host, port))
            junk.sendto(b"\xfd\x09\x00\x00\x00\x05\x01\x00\x00", (host, port))  # truncated
            ids = await gcs.wait_ready(count=2, timeout=5)
        finally:
            junk.close()
        assert ids == [1, 2]
        stats = gcs.link_stats()
        assert stats["bad_bytes"] > 0 and stats["handler_errors"] == 0
        await gcs.fleet.arm()
        assert all(v.armed for v in fleet.vehicles)
        # a heartbeat from another ground station does not become a vehicle
        other = mav.MAVLink(None, srcSystem=200, srcComponent=190)
        gcs_hb = mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3
        )
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.sendto(gcs_hb.pack(other), (host, port))
        s.close()
        await asyncio.sleep(0.2)
        assert sorted(gcs.table.rows) == [1, 2]


def test_garbage_datagrams_are_counted_and_dropped():
    run(_garbage())


async def _tcp() -> None:
    fleet = FakeFleet.make(2)
    ports = await fleet.serve_tcp_each()
    urls = [f"tcp:127.0.0.1:{p}" for p in ports]
    async with fleet, GroundStation(urls, origin=ORIGIN) as gcs:
        ids = await gcs.wait_ready(count=2, timeout=5)
        await gcs.fleet.set_mode("GUIDED")
        await gcs.fleet.arm()
        assert all(v.armed for v in fleet.vehicles) and ids == [1, 2]
        # the vehicle drops the connection; the transport reconnects by itself
        v = fleet.vehicles[0]
        for w in list(v.tcp_writers):
            w.close()
        conn = gcs.connections[0]
        assert conn.connects == 1
        assert await gcs.wait_until(lambda: conn.connects == 2 and bool(v.tcp_writers), 4.0)
        await gcs.disarm(1)
        assert not v.armed


def test_tcp_transport_carries_commands_and_reconnects():
    run(_tcp())
