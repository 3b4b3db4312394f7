"""The array-backed vehicle state table."""

from __future__ import annotations

import numpy as np
import pytest

from swarmgcs.geo import MissionFrame
from swarmgcs.link.state import TRACKED_MESSAGES, VehicleTable

FRAME = MissionFrame(47.397742, 8.545594, 488.0)


def test_rows_grow_and_stay_stable():
    t = VehicleTable(FRAME, capacity=2)
    rows = [t.add(s) for s in (10, 3, 250, 7, 9)]
    assert rows == [0, 1, 2, 3, 4] and len(t) == 5
    assert t.add(3) == 1  # known vehicle keeps its row
    assert t.sysids.tolist() == [10, 3, 250, 7, 9]
    assert t.rows_of([7, 10]).tolist() == [3, 0]
    t.store["lat"][4] = 47.0
    for s in range(100, 140):
        t.add(s)  # several doublings
    assert t.lat[4] == 47.0 and len(t.lat) == 45
    assert np.isnan(t.lat[5])
    with pytest.raises(KeyError, match="system id 99"):
        t.row_of(99)


def test_positions_enu_vectorised_and_cached():
    t = VehicleTable(FRAME)
    lat = 47.397742 + np.linspace(0, 0.01, 50)
    lon = 8.545594 + np.linspace(0, 0.02, 50)
    for i in range(50):
        r = t.add(i + 1)
        t.store["lat"][r], t.store["lon"][r], t.store["alt_rel"][r] = lat[i], lon[i], float(i)
    t.position_version += 1
    xyz = t.positions_enu()
    assert xyz.shape == (50, 3)
    np.testing.assert_allclose(xyz, FRAME.to_local(lat, lon, np.arange(50.0)), atol=1e-9)
    assert t.positions_enu() is xyz  # nothing moved: the same array
    t.store["alt_rel"][0] = 3.0
    t.position_version += 1
    assert t.positions_enu()[0, 2] == 3.0
    with pytest.raises(ValueError):
        xyz[0, 0] = 1.0  # read-only for the law


def test_no_frame_means_no_enu():
    t = VehicleTable()
    t.add(1)
    with pytest.raises(RuntimeError, match="mission frame"):
        t.positions_enu()
    assert np.isnan(t.state(1).position_enu[0])


def test_rates_and_packet_loss():
    t = VehicleTable(FRAME)
    r = t.add(5)
    k = TRACKED_MESSAGES.index("GLOBAL_POSITION_INT")
    t.update_rates(0.0)
    t.store["counts"][r, k] = 10
    t.update_rates(1.0)
    assert t.rates[r, k] == 10.0  # first measurement taken as is
    t.store["counts"][r, k] = 30
    t.update_rates(2.0)
    assert t.rates[r, k] == pytest.approx(15.0)  # smoothed toward 20
    t.store["packets_received"][r], t.store["packets_lost"][r] = 90, 10
    assert t.packet_loss[r] == pytest.approx(0.1)
    s = t.state(5)
    assert s.packet_loss == pytest.approx(0.1) and s.rates["GLOBAL_POSITION_INT"] == 15.0
    assert s.mode is None and s.mode_label == "?"


def test_dispatch_learns_many_vehicles_from_one_batch_without_sockets():
    """The inbound path alone: 250 heartbeats and positions per network in one call (the
    table grows from 32 rows mid-batch), two networks reusing system ids 1-250, a gimbal
    component and a sender never heard in a heartbeat."""
    from types import SimpleNamespace

    from pymavlink.dialects.v20 import ardupilotmega as mav

    from swarmgcs.link import GroundStation
    from swarmgcs.link.codec import Codec

    gcs = GroundStation(origin=FRAME)
    gcs._clock = lambda: 100.0
    gcs._spawn = lambda coro: coro.close()  # no event loop here: no stream requests
    for net in (0, 1):
        frames = b""
        for s in range(1, 251):
            v = Codec(system_id=s, component_id=1)
            frames += v.encode(mav.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3))
            frames += v.encode(
                mav.MAVLink_global_position_int_message(
                    1, 473977420 + s, 85455940, 0, s * 10 + net, 0, 0, 0, 0
                )
            )
        gimbal = Codec(system_id=5, component_id=154)
        frames += gimbal.encode(mav.MAVLink_heartbeat_message(26, 8, 0, 0, 4, 3))
        stranger = Codec(system_id=252, component_id=1)
        frames += stranger.encode(
            mav.MAVLink_sys_status_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        )
        peer = SimpleNamespace(conn=SimpleNamespace(network=net, url=f"mem{net}"))
        gcs._on_messages(peer, gcs._codec_of(net).decode(frames))  # type: ignore[arg-type]
    t = gcs.table
    assert len(t) == 500 and gcs.handler_errors == 0
    assert gcs.ignored_messages == 4  # per network: the gimbal, and 252 (never a heartbeat)
    ids = list(range(1, 251)) + [256 + s for s in range(1, 251)]
    assert t.sysids.tolist() == ids
    assert t.network.tolist() == [0] * 250 + [1] * 250
    assert t.system_id.tolist() == list(range(1, 251)) * 2
    want = [s * 0.01 for s in range(1, 251)] + [s * 0.01 + 0.001 for s in range(1, 251)]
    np.testing.assert_allclose(t.alt_rel, want, atol=1e-12)
    assert (t.last_heard == 100.0).all() and t.armed.all()
    assert all(m is not None and m.name == "GUIDED" for m in t.mode)
    assert gcs.state(256 + 7).system_id == 7 and gcs.state(256 + 7).network == 1


def test_columns_are_declared_once_with_units_and_read_only_views():
    from swarmgcs.link.state import Column

    cols = {c.name: c for c in VehicleTable.COLUMNS}
    assert {"lat", "lon", "alt_rel", "velocities_enu", "armed", "mode", "counts"} <= set(cols)
    assert all(c.__doc__ for c in cols.values())
    assert isinstance(VehicleTable.lat, Column) and "deg" in VehicleTable.lat.__doc__
    assert "ENU" in VehicleTable.velocities_enu.__doc__ and cols["velocities_enu"].shape == (3,)
    t = VehicleTable(FRAME)
    t.add(1)
    t.add(2)
    assert t.lat.shape == (2,) and t.velocities_enu.shape == (2, 3)
    assert t.counts.shape == (2, len(TRACKED_MESSAGES))
    with pytest.raises(ValueError):
        t.lat[0] = 1.0  # readers cannot write the table
    t.store["lat"][0] = 47.5  # the decoders' full-capacity arrays
    assert t.lat[0] == 47.5 and t.column("lat")[0] == 47.5
    with pytest.raises(KeyError, match="no column 'latitude'"):
        t.column("latitude")


def test_each_decoder_stores_its_message_into_the_row():
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from swarmgcs.link.modes import CopterMode
    from swarmgcs.link.state import DECODERS

    t = VehicleTable(FRAME)
    r = t.add(7)
    msgs = [
        mav.MAVLink_heartbeat_message(2, 3, 0x81 | 0x80, 4, 4, 3),
        mav.MAVLink_global_position_int_message(
            1000, 473977420, 85455940, 518000, 30000, 120, -340, -50, 9000
        ),
        mav.MAVLink_gps_raw_int_message(0, 3, 0, 0, 0, 0, 0, 0, 0, 14),
        mav.MAVLink_sys_status_message(
            mav.MAV_SYS_STATUS_PREARM_CHECK, 0, 0, 0, 12600, -1, 77, 0, 0, 0, 0, 0, 0
        ),
        mav.MAVLink_extended_sys_state_message(0, mav.MAV_LANDED_STATE_IN_AIR),
    ]
    version = t.position_version
    for m in msgs:
        DECODERS[m.get_msgId()](t, m, r, 12.5)
    s = t.state(7)
    assert s.armed and s.mode is CopterMode.GUIDED and t.last_heartbeat[r] == 12.5
    assert s.lat == pytest.approx(47.397742) and s.lon == pytest.approx(8.545594)
    assert s.alt_msl == pytest.approx(518.0) and s.alt_rel == pytest.approx(30.0)
    assert s.velocity_enu == pytest.approx((-3.40, 1.20, 0.50))  # NED cm/s -> ENU m/s
    assert s.heading == pytest.approx(90.0) and t.position_version == version + 1
    assert s.gps_fix == 3 and s.satellites == 14
    assert s.battery_voltage == pytest.approx(12.6) and s.battery_remaining == 77.0
    assert t.prearm[r] == 0  # present, not healthy: failing
    assert s.landed_state == mav.MAV_LANDED_STATE_IN_AIR


def _gpi(t_ms: int, north_m: float = 0.0, up_m: float = 10.0, lat0: float = 47.397742):
    from pymavlink.dialects.v20 import ardupilotmega as mav

    lat = lat0 + north_m / 111_319.49
    return mav.MAVLink_global_position_int_message(
        t_ms, round(lat * 1e7), 85455940, round((488 + up_m) * 1e3), round(up_m * 1e3),
        0, 0, 0, 0,
    )


def test_a_glitching_position_is_not_believed_and_is_believed_again_when_consistent():
    from swarmgcs.link.state import DECODERS, decode_global_position_int

    t = VehicleTable(FRAME)
    r = t.add(1)
    now = 0.0
    for k in range(10):  # 10 Hz, 2 m/s north: believed
        now = k * 0.1
        decode_global_position_int(t, _gpi(k * 100, 0.2 * k), r, now)
    assert not t.degraded[r] and t.state(1).position_enu[1] == pytest.approx(1.8, abs=0.05)
    for k in range(10, 40):  # 3 s at 200 m north: a glitch
        now = k * 0.1
        decode_global_position_int(t, _gpi(k * 100, 200.0), r, now)
        assert t.degraded[r] and "jumped" in t.degraded_reason[r]
    assert t.position_rejects[r] == 30
    assert t.state(1).position_enu[1] == pytest.approx(1.8, abs=0.05)  # the last good one
    for k in range(40, 100):  # back where it was held: believed again after 3 s
        now = k * 0.1
        decode_global_position_int(t, _gpi(k * 100, 1.8), r, now)
        if k < 70:
            assert t.degraded[r], k
    assert not t.degraded[r] and t.degraded_reason[r] == ""
    # a report from before the one held (the radio reordered them) is dropped
    decode_global_position_int(t, _gpi(9_000, 50.0), r, now)
    assert t.stale_positions[r] == 1 and t.state(1).position_enu[1] == pytest.approx(1.8, abs=0.05)
    # 0/0 and kilometres away are not believed either
    zero = _gpi(10_000)
    zero.lat = zero.lon = 0
    decode_global_position_int(t, zero, r, now)
    assert t.degraded[r] and t.degraded_reason[r] == "position 0/0"
    # a lost 3D fix while armed degrades; a fix for 3 s clears it
    from pymavlink.dialects.v20 import ardupilotmega as mav

    t2 = VehicleTable(FRAME)
    r2 = t2.add(2)
    t2.store["armed"][r2] = True
    gps = mav.MAVLink_gps_raw_int_message
    DECODERS[mav.MAVLINK_MSG_ID_GPS_RAW_INT](t2, gps(0, 1, 0, 0, 0, 0, 0, 0, 0, 4), r2, 1.0)
    assert t2.degraded[r2] and t2.degraded_reason[r2].startswith("GPS fix 1")
    for k in range(2, 6):
        DECODERS[mav.MAVLINK_MSG_ID_GPS_RAW_INT](t2, gps(0, 3, 0, 0, 0, 0, 0, 0, 0, 9), r2, k)
    assert not t2.degraded[r2]
