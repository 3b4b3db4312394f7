"""The sans-I/O codec: no sockets here, only bytes."""

from __future__ import annotations

import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.link.codec import Codec


def vehicle(sysid: int = 7) -> mav.MAVLink:
    return mav.MAVLink(None, srcSystem=sysid, srcComponent=1)


def frame(m: mav.MAVLink, msg) -> bytes:
    buf = msg.pack(m)
    m.seq = (m.seq + 1) % 256
    return buf


def gpi(i: int = 0):
    return mav.MAVLink_global_position_int_message(
        i, 473977420 + i, 85455940 - i, 498000, 10000 + i, -120, 340, 55, 9000
    )


def test_decode_one_frame_per_datagram_keeps_every_field():
    c = Codec()
    v = vehicle()
    (m,) = c.decode(frame(v, gpi(3)))
    assert m.get_type() == "GLOBAL_POSITION_INT"
    assert (m.lat, m.lon, m.relative_alt, m.vx, m.vy, m.vz, m.hdg) == (
        473977423,
        85455937,
        10003,
        -120,
        340,
        55,
        9000,
    )
    assert (m.get_srcSystem(), m.get_srcComponent()) == (7, 1)
    assert c.frames_in == 1 and c.bad_bytes == 0


def test_encode_is_mavlink2_with_our_ids_and_sequence():
    c = Codec(system_id=255, component_id=190)
    sp = mav.MAVLink_set_position_target_global_int_message(
        0, 3, 1, 6, 0x0DC0, 473977420, 85455940, 10.0, 1.0, 2.0, -0.5, 0, 0, 0, 0, 0
    )
    frames = [c.encode(sp) for _ in range(3)]
    assert all(f[0] == 0xFD for f in frames)
    parser = mav.MAVLink(None)
    msgs = [parser.decode(bytearray(f)) for f in frames]
    assert [m.get_seq() for m in msgs] == [0, 1, 2]
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in msgs} == {(255, 190)}
    assert (msgs[0].type_mask, msgs[0].coordinate_frame, msgs[0].vz) == (0x0DC0, 6, -0.5)
    assert parser.decode(bytearray(c.encode(sp, seq=200))).get_seq() == 200
    assert parser.decode(bytearray(c.encode(sp))).get_seq() == 3  # own counter untouched


def test_sequence_gaps_are_counted_per_source():
    c = Codec()
    a, b = vehicle(1), vehicle(2)
    for i in range(10):
        f = frame(a, gpi(i))
        if i not in (3, 4, 7):  # three frames lost on the way
            c.decode(f)
        c.decode(frame(b, gpi(i)))
    assert (c.stats(1).received, c.stats(1).lost) == (7, 3)
    assert c.stats(1).loss == pytest.approx(0.3)
    assert (c.stats(2).received, c.stats(2).lost) == (10, 0)
    # wrap-around of the 8-bit sequence is not a loss
    for i in range(300):
        c.decode(frame(b, gpi(i)))
    assert c.stats(2).lost == 0
    assert c.stats(99).received == 0


def test_several_frames_and_garbage_in_one_datagram():
    c = Codec()
    v = vehicle()
    data = b"\x00\x01junk" + frame(v, gpi(1)) + b"\xfd\x02zz" + frame(v, gpi(2)) + b"\xfd"
    msgs = c.decode(data)
    assert [m.time_boot_ms for m in msgs] == [1, 2]
    assert c.bad_bytes == 6 + 4 + 1
    assert c.stats(7).lost == 0


def test_stream_parser_at_every_split_point():
    c = Codec()
    v = vehicle()
    hb = mav.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3)
    data = frame(v, gpi(1)) + frame(v, hb) + b"\x55\x66" + frame(v, gpi(2))
    for cut in range(len(data) + 1):
        p = Codec().stream_parser()
        got = p.feed(data[:cut]) + p.feed(data[cut:])
        assert [m.get_type() for m in got] == ["GLOBAL_POSITION_INT", "HEARTBEAT",
                                               "GLOBAL_POSITION_INT"], cut  # fmt: skip
        assert p.pending == 0
    p = c.stream_parser()
    out = []
    for byte in data:
        out += p.feed(bytes([byte]))
    assert len(out) == 3


def test_corrupted_crc_is_dropped_and_counted():
    c = Codec()
    f = bytearray(frame(vehicle(), gpi(1)))
    f[12] ^= 0xFF
    assert c.decode(bytes(f)) == []
    assert c.bad_frames == 1 and c.bad_bytes == len(f)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_garbage_never_raises(data):
    c = Codec()
    c.decode(data)
    c.stream_parser().feed(data)
    assert c.bad_bytes >= 0


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=100), st.binary(max_size=100))
def test_frames_survive_surrounding_garbage_in_a_stream(pre, post):
    pre = pre.replace(b"\xfd", b"").replace(b"\xfe", b"")  # no false frame starts
    c = Codec()
    v = vehicle()
    p = c.stream_parser()
    out = p.feed(pre + frame(v, gpi(5)) + post.replace(b"\xfd", b"").replace(b"\xfe", b""))
    assert [m.time_boot_ms for m in out] == [5]


def test_signed_frames_round_trip_and_strangers_are_refused():
    key = os.urandom(32)
    gcs = Codec(signing_key=key)
    veh = Codec(system_id=3, component_id=1, signing_key=key)
    hb = mav.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3)
    f = veh.encode(hb)
    assert f[2] & mav.MAVLINK_IFLAG_SIGNED and len(f) == 21 + 13
    (m,) = gcs.decode(f)
    assert m.get_type() == "HEARTBEAT" and m.get_signed()
    stranger = Codec(system_id=3, component_id=1, signing_key=os.urandom(32))
    assert gcs.decode(stranger.encode(hb)) == []  # another key
    assert gcs.decode(Codec(system_id=3, component_id=1).encode(hb)) == []  # unsigned
    assert gcs.decode(f) == []  # the same frame again: a replay
    tampered = bytearray(veh.encode(hb))
    tampered[-1] ^= 1
    assert gcs.decode(bytes(tampered)) == []
    st = gcs.stats(3, 1)
    assert (st.received, st.signed, st.bad_signature, st.unsigned, st.replayed) == (1, 1, 2, 1, 1)
    assert st.rejected == gcs.rejected_frames == 4
    assert [x.get_type() for x in gcs.decode(veh.encode(hb))] == ["HEARTBEAT"]
    with pytest.raises(ValueError, match="32 bytes"):
        Codec(signing_key=b"short")


def test_a_wrongly_signed_frame_from_the_future_does_not_lock_a_vehicle_out():
    # pymavlink's own check stores the timestamp before checking the signature
    key = os.urandom(32)
    gcs = Codec(signing_key=key)
    veh = Codec(system_id=3, component_id=1, signing_key=key)
    hb = mav.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3)
    assert len(gcs.decode(veh.encode(hb))) == 1
    forger = Codec(system_id=3, component_id=1, signing_key=os.urandom(32))
    forger.mav.signing.timestamp = veh.mav.signing.timestamp + 10**12
    assert gcs.decode(forger.encode(hb)) == []
    assert len(gcs.decode(veh.encode(hb))) == 1


def test_without_require_signed_every_frame_is_kept_and_counted():
    key = os.urandom(32)
    setup = Codec(signing_key=key, require_signed=False)
    hb = mav.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3)
    assert len(setup.decode(Codec(system_id=7, component_id=1).encode(hb))) == 1
    other = Codec(system_id=7, component_id=1, signing_key=os.urandom(32))
    assert len(setup.decode(other.encode(hb))) == 1
    st = setup.stats(7, 1)
    assert (st.received, st.unsigned, st.bad_signature, st.rejected) == (2, 1, 1, 0)


def test_radio_status_is_taken_unsigned_as_ardupilot_does():
    gcs = Codec(signing_key=os.urandom(32))
    radio = Codec(system_id=51, component_id=68)
    rs = mav.MAVLink_radio_status_message(200, 180, 90, 10, 20, 0, 0)
    assert [m.get_type() for m in gcs.decode(radio.encode(rs))] == ["RADIO_STATUS"]
    assert gcs.rejected_frames == 0


def test_mavlink1_frames_are_understood():
    c = Codec()
    v = vehicle(9)
    f = gpi(4).pack(v, force_mavlink1=True)
    assert f[0] == 0xFE
    (m,) = c.decode(f)
    assert m.time_boot_ms == 4 and m.get_srcSystem() == 9


@pytest.mark.parametrize("signed", [False, True])
def test_batch_setpoint_encoding_is_byte_for_byte_pymavlink(signed):
    import numpy as np

    key = bytes(range(32))
    ours = Codec(signing_key=key) if signed else Codec()
    ref = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    rng = np.random.default_rng(5)
    n = 50
    lat = rng.integers(-900000000, 900000000, n)
    lon = rng.integers(-1800000000, 1800000000, n)
    alt, vx, vy, vz = (rng.normal(0, 10, n) for _ in range(4))
    sysid = rng.integers(1, 251, n)
    comp = np.ones(n, dtype=int)
    seqs = [(250 + i) % 256 for i in range(n)]
    if signed:  # pymavlink signing from the same timestamp, + 1 per frame
        ref.signing.secret_key, ref.signing.sign_outgoing = key, True
        ref.signing.timestamp = ours.mav.signing.timestamp
    frames = ours.encode_setpoints(seqs, sysid, comp, 12345, 6, 0x0DC0, lat, lon, alt, vx, vy, vz)
    parser = mav.MAVLink(None)
    for i, f in enumerate(frames):
        m = parser.decode(bytearray(f))  # pymavlink accepts it (CRC and all)
        assert (m.lat_int, m.lon_int, m.target_system, m.get_seq()) == (
            lat[i],
            lon[i],
            sysid[i],
            seqs[i],
        )
        assert m.vx == pytest.approx(vx[i], rel=1e-6) and m.type_mask == 0x0DC0
        ref.seq = seqs[i]
        want = mav.MAVLink_set_position_target_global_int_message(
            12345, int(sysid[i]), 1, 6, 0x0DC0, int(lat[i]), int(lon[i]),
            float(alt[i]), float(vx[i]), float(vy[i]), float(vz[i]), 0, 0, 0, 0, 0,
        ).pack(ref)  # fmt: skip
        assert f == want
        assert bool(f[2] & mav.MAVLINK_IFLAG_SIGNED) == signed
