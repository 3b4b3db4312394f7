"""The simulator's batch encoder packs byte for byte what pymavlink packs (sitl/wire.py)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: N812 - the dialect, as sitl/

from sitl import battery, paramtable, telemetry
from sitl.geodesy import LocalTangentPlane
from sitl.modes import LandedState
from sitl.params import load_airframe
from sitl.state import VehicleStates
from sitl.telemetry import STREAMS, Telemetry
from sitl.wire import BatchEncoder
from sitl.world import World


def pymavlink_frames(cls, seqs, sysids, compid, rows):
    out = []
    for seq, sysid, args in zip(seqs, sysids, rows, strict=True):
        mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        mav.seq = seq
        out.append(cls(*args).pack(mav))
    return out


def test_global_position_int_matches_pymavlink_with_trimmed_zeros():
    rng = np.random.default_rng(3)
    n = 40
    cols = {
        "time_boot_ms": rng.integers(0, 2**32, n),
        "lat": rng.integers(-900000000, 900000000, n),
        "lon": rng.integers(-1800000000, 1800000000, n),
        "alt": rng.integers(-(2**31), 2**31, n),
        "relative_alt": rng.integers(-(2**31), 2**31, n),
        "vx": rng.integers(-32768, 32768, n),
        "vy": rng.integers(-32768, 32768, n),
        "vz": rng.integers(-32768, 32768, n),
        "hdg": rng.integers(0, 36000, n),
    }
    cols["hdg"][:10] = 0  # trailing zeros trimmed...
    cols["vz"][:5] = 0
    cols["vy"][:2] = 0
    for k in cols:  # ...down to one byte when the whole payload is zero
        cols[k][0] = 0
    seqs = rng.integers(0, 256, n).tolist()
    sysids = rng.integers(1, 251, n).tolist()
    order = M.MAVLink_global_position_int_message.fieldnames
    rows = [[int(cols[f][k]) for f in order] for k in range(n)]
    want = pymavlink_frames(M.MAVLink_global_position_int_message, seqs, sysids, 1, rows)
    got = BatchEncoder(M.MAVLink_global_position_int_message).encode(seqs, sysids, 1, cols)
    assert got == want
    assert len(got[0]) == 10 + 1 + 2  # all-zero payload: one byte kept
    decoded = M.MAVLink(None).parse_buffer(b"".join(got))
    assert [m.lat for m in decoded] == cols["lat"].tolist()


def test_floats_arrays_and_extensions_match_pymavlink():
    rng = np.random.default_rng(5)
    n = 17
    att = {f: rng.normal(size=n).astype(np.float32) for f in
           ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")}  # fmt: skip
    att["time_boot_ms"] = rng.integers(0, 2**32, n)
    att["yawspeed"][:4] = 0.0
    att["pitchspeed"][:2] = 0.0
    cls = M.MAVLink_attitude_message
    seqs, sysids = list(range(n)), [7] * n
    rows = [[float(att[f][k]) if f != "time_boot_ms" else int(att[f][k])
             for f in cls.fieldnames] for k in range(n)]  # fmt: skip
    assert BatchEncoder(cls).encode(seqs, sysids, 1, att) == pymavlink_frames(
        cls, seqs, sysids, 1, rows
    )
    # BATTERY_STATUS: an array field (voltages[10]) and extensions (voltages_ext, mode, ...)
    cls = M.MAVLink_battery_status_message
    volts = np.full((n, 10), 65535, dtype=np.int64)
    volts[:, 0] = rng.integers(10000, 17000, n)
    fields = {"id": 0, "battery_function": 0, "type": 0, "temperature": 32767,
              "voltages": volts, "current_battery": rng.integers(-1, 3000, n),
              "current_consumed": rng.integers(0, 5000, n), "energy_consumed": -1,
              "battery_remaining": rng.integers(0, 101, n), "time_remaining": 0,
              "charge_state": 1}  # fmt: skip
    rows = []
    for k in range(n):
        rows.append([0, 0, 0, 32767, volts[k].tolist(), int(fields["current_battery"][k]),
                     int(fields["current_consumed"][k]), -1, int(fields["battery_remaining"][k]),
                     0, 1, [0, 0, 0, 0], 0, 0])  # fmt: skip
    assert BatchEncoder(cls).encode(seqs, sysids, 1, fields) == pymavlink_frames(
        cls, seqs, sysids, 1, rows
    )


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 2**32 - 1),
            st.integers(0, 255),
            st.integers(0, 255),
            st.integers(0, 255),
            st.integers(0, 255),
        ),
        min_size=1,
        max_size=30,
    )
)
def test_heartbeat_matches_pymavlink_for_any_values(values):
    cls = M.MAVLink_heartbeat_message
    n = len(values)
    cm, ty, ap, bm, ss = (np.array(c) for c in zip(*values, strict=True))
    fields = {"custom_mode": cm, "type": ty, "autopilot": ap, "base_mode": bm,
              "system_status": ss, "mavlink_version": 3}  # fmt: skip
    seqs, sysids = [k % 256 for k in range(n)], [1 + k % 250 for k in range(n)]
    rows = [[int(ty[k]), int(ap[k]), int(bm[k]), int(cm[k]), int(ss[k]), 3] for k in range(n)]
    assert BatchEncoder(cls).encode(seqs, sysids, 1, fields) == pymavlink_frames(
        cls, seqs, sysids, 1, rows
    )


class _Box:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, frame: bytes) -> None:
        self.frames.append(frame)


def _every_stream_once(batch_min: int, monkeypatch) -> list[list[bytes]]:
    """40 vehicles, some flying, some on the ground, PX4 and ArduPilot: every stream sent
    once, with the batch from ``batch_min`` messages on."""
    monkeypatch.setattr(telemetry, "BATCH_MIN", batch_min)
    rng = np.random.default_rng(11)
    n = 40
    pos = np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), np.zeros(n)])
    world = World(load_airframe("f450"), pos, rng.uniform(-3, 3, n))
    world.position_enu[::2, 2] = rng.uniform(5, 30, n // 2)
    world.velocity_enu[:] = rng.normal(size=(n, 3))
    world.time_s = 73.21
    sysids = list(range(1, n + 1))
    states = VehicleStates.boot(
        world.position_enu,
        world.on_ground,
        paramtable.defaults(world.frame, sysids),
        current_a=battery.AVIONICS_CURRENT_A,
    )
    states.landed_state[::2] = LandedState.IN_AIR
    states.armed[::2] = True
    states.autopilot[::5] = M.MAV_AUTOPILOT_PX4
    boxes = [_Box() for _ in sysids]
    mavs = [M.MAVLink(b, srcSystem=s, srcComponent=1) for b, s in zip(boxes, sysids, strict=True)]
    for k, m in enumerate(mavs):
        m.seq = (k * 37) % 256
    tel = Telemetry(states, world, LocalTangentPlane(-35.36, 149.16, 584.0), mavs, tick_s=0.01)
    tel.next_due[:] = 0.0
    tel.interval[:] = 1.0
    tel.tick(world.time_s)
    tel.tick(world.time_s + 1.0)  # twice: sequence numbers carry on
    assert all(m.total_packets_sent == len(b.frames) for m, b in zip(mavs, boxes, strict=True))
    return [b.frames for b in boxes]


def test_the_telemetry_sends_the_same_bytes_batched_as_one_by_one(monkeypatch):
    one_by_one = _every_stream_once(10**9, monkeypatch)
    batched = _every_stream_once(1, monkeypatch)
    assert sum(len(f) for f in one_by_one) >= 40 * 2 * (len(STREAMS) - 2)
    assert batched == one_by_one
