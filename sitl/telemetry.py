"""Telemetry streams: which messages each vehicle sends, how often, and their encoding.

Every stream of every vehicle has an interval (s) and a next-due time, held as
``(n_streams, N)`` arrays. Once per server tick :meth:`Telemetry.tick` finds the
due rows of each stream with one comparison, computes that message's fields for
all of them at once (geodesy, frame changes, unit scaling, integer clipping, in
numpy), and only then loops over the rows to hand each vehicle's values to its
own pymavlink ``MAVLink`` object, which frames the message (its sequence
number) into the vehicle's outbox. Rates are in simulated time and timestamps
are simulated time.

Rates are set per vehicle and message by MAV_CMD_SET_MESSAGE_INTERVAL (interval
in microseconds: -1 off, 0 default) and per group by REQUEST_DATA_STREAM
(ArduPilot's stream groups), capped at one message per tick.

Frames: the world is ENU with bodies FLU; MAVLink wants NED with bodies FRD:
north = y, east = x, down = -z; roll stays, pitch and the pitch/yaw rates change
sign, yaw (from north, clockwise) = pi/2 - yaw (from east, counter-clockwise).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import battery, dynamics, prearm, px4
from sitl.modes import MODES, Behaviour, LandedState, Mode, Target
from sitl.wire import BatchEncoder

if TYPE_CHECKING:
    from sitl.geodesy import LocalTangentPlane
    from sitl.gpserror import PositionError
    from sitl.state import VehicleStates
    from sitl.world import World

M = mavlink
_EPS_S = 1e-6
PHASE_SPREAD_S = 0.01
"""s: the vehicles' stream phases are spread over the ticks of this many seconds; one tick:
every vehicle on the same grid, so one message type falls due for many vehicles at once
and is framed in one batch (:mod:`sitl.wire`); spread over 100 ms, too few fell due at once
to batch and the simulator's CPU went up by half. Measured in one run,
``python3 bench/sitl_with_gcs.py --count 250 --trees WT_03f2a71 WT_712f75a .`` (vehicles on
the ground, a ground station's streams, 15 s): CPU 3.86 s before batching, 3.62 s batched,
2.11 s batched on one grid; datagrams sent 65,799, 66,573, 49,232."""


@dataclass(frozen=True)
class Stream:
    """One telemetry stream."""

    msg_id: int
    name: str
    default_hz: float
    """Default rate; 0 means sent only on request or on an event."""
    group: int
    """The REQUEST_DATA_STREAM group (MAV_DATA_STREAM_*) as ArduPilot files it; -1 for none."""


STREAMS: tuple[Stream, ...] = (
    Stream(M.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT", 1.0, -1),
    Stream(M.MAVLINK_MSG_ID_SYS_STATUS, "SYS_STATUS", 1.0, M.MAV_DATA_STREAM_EXTENDED_STATUS),
    Stream(M.MAVLINK_MSG_ID_GPS_RAW_INT, "GPS_RAW_INT", 2.0, M.MAV_DATA_STREAM_EXTENDED_STATUS),
    Stream(
        M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
        "POSITION_TARGET_GLOBAL_INT",
        1.0,
        M.MAV_DATA_STREAM_EXTENDED_STATUS,
    ),
    Stream(
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        "EXTENDED_SYS_STATE",
        1.0,
        M.MAV_DATA_STREAM_EXTENDED_STATUS,
    ),
    Stream(
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        "GLOBAL_POSITION_INT",
        4.0,
        M.MAV_DATA_STREAM_POSITION,
    ),
    Stream(
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        "LOCAL_POSITION_NED",
        4.0,
        M.MAV_DATA_STREAM_POSITION,
    ),
    Stream(M.MAVLINK_MSG_ID_ATTITUDE, "ATTITUDE", 4.0, M.MAV_DATA_STREAM_EXTRA1),
    Stream(M.MAVLINK_MSG_ID_SYSTEM_TIME, "SYSTEM_TIME", 1.0, M.MAV_DATA_STREAM_EXTRA3),
    Stream(M.MAVLINK_MSG_ID_BATTERY_STATUS, "BATTERY_STATUS", 1.0, M.MAV_DATA_STREAM_EXTRA3),
    Stream(M.MAVLINK_MSG_ID_HOME_POSITION, "HOME_POSITION", 0.2, -1),
)
STREAM_INDEX = {s.msg_id: k for k, s in enumerate(STREAMS)}
ON_REQUEST = frozenset({M.MAVLINK_MSG_ID_AUTOPILOT_VERSION})
"""Messages answered to MAV_CMD_REQUEST_MESSAGE that are not streamed."""

SENSORS_PRESENT = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
    | M.MAV_SYS_STATUS_PREARM_CHECK
)
CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
)
FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | M.FIRMWARE_VERSION_TYPE_OFFICIAL
"""Reported as ArduCopter 4.5.7, whose behaviour this SITL follows."""
_TARGET_MASK_POS = 0xFDF8  # ArduPilot's: ignore velocity, acceleration, yaw, yaw rate
_TARGET_MASK_POSVEL = 0xFDC0
_TARGET_MASK_VEL = 0xFDC7
_NO_CELL = 0xFFFF
"""BATTERY_STATUS.voltages: UINT16_MAX, no such cell (only the first carries the pack)."""
_CHARGE_STATE = np.array(
    [
        M.MAV_BATTERY_CHARGE_STATE_OK,
        M.MAV_BATTERY_CHARGE_STATE_LOW,
        M.MAV_BATTERY_CHARGE_STATE_CRITICAL,
    ]
)
"""BATTERY_STATUS.charge_state by battery failsafe level, as get_mavlink_charge_state."""


def _ints(x: np.ndarray, lo: int, hi: int) -> list[int]:
    """Round to integers, clipped to [lo, hi], NaN to 0: safe for any struct field."""
    return _int_array(x, lo, hi).tolist()


def _int_array(x: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """:func:`_ints` as an int64 array."""
    x = np.nan_to_num(np.asarray(x, dtype=float), nan=0.0, posinf=hi, neginf=lo)
    return np.clip(np.rint(x), lo, hi).astype(np.int64)


BATCH_MIN = 24
"""Messages of one type in one tick from which :class:`~sitl.wire.BatchEncoder` frames them
(numpy, one pass) rather than pymavlink one by one (measured in bench/sitl_step.py: about
equal cost at 20, the batch ahead above)."""
_BATCH: dict[type, BatchEncoder] = {}


def _batch(cls: type) -> BatchEncoder:
    """The batch encoder of a message class (its layout, and ``array_length`` per field
    for the one-by-one path), made once."""
    enc = _BATCH.get(cls)
    if enc is None:
        enc = _BATCH[cls] = BatchEncoder(cls)
    return enc


def _floats(x: np.ndarray) -> list[float]:
    return np.asarray(x, dtype=float).tolist()


def yaw_ned(yaw_enu: np.ndarray) -> np.ndarray:
    """rad from east, counter-clockwise -> rad from north, clockwise, in [-pi, pi)."""
    return (np.pi / 2.0 - yaw_enu + np.pi) % (2.0 * np.pi) - np.pi


class Telemetry:
    """Stream scheduling and encoding for every vehicle of ``states``, as the physics of
    ``world`` about ``ltp`` has them, framed by their encoders ``mav`` (one pymavlink
    ``MAVLink`` per vehicle, framing into that vehicle's outbox)."""

    def __init__(
        self,
        states: VehicleStates,
        world: World,
        ltp: LocalTangentPlane,
        mav: Sequence[mavlink.MAVLink],
        *,
        tick_s: float,
        unix_epoch_s: float = 0.0,
    ) -> None:
        self.states = states
        self.world = world
        self.ltp = ltp
        self.mav = mav
        self.unix_epoch_s = unix_epoch_s
        """s: the UNIX time that simulated time 0 stands for (SYSTEM_TIME)."""
        self.tick_s = tick_s
        n = states.n
        default = np.array([1.0 / s.default_hz if s.default_hz > 0 else np.inf for s in STREAMS])
        self.default_interval = default
        self.interval = np.repeat(np.maximum(default, tick_s)[:, None], n, axis=1)
        """(n_streams, N) s between messages (inf: off)."""
        phases = max(1, round(PHASE_SPREAD_S / tick_s))
        self.phase = (np.arange(n) % phases) * tick_s
        """(N,) s: each vehicle's streams fall due on the grid ``phase + k * interval``
        (whenever a rate is set), so the messages a vehicle sends at one tick share a
        datagram (fewer datagrams for both ends to handle); the vehicles are spread over
        the ticks of :data:`PHASE_SPREAD_S`. A vehicle that booted again starts its grid
        at its boot."""
        self.next_due = np.repeat(self.phase[None, :], len(STREAMS), axis=0)
        """(n_streams, N) s of simulated time when each stream is next due."""
        self._encoders = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: self._position_target,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            M.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        self._fix: tuple[np.ndarray, np.ndarray] | None = None
        self._fix_time = 0.0
        self._fix_tick = -1.0
        self._next_any = 0.0
        """s: the earliest next_due of all (tick does nothing before it)."""
        self.sent = np.zeros(len(STREAMS), dtype=np.int64)
        """Messages sent per stream, all vehicles (for the benchmark and the summary)."""
        self.position_error: PositionError | None = None
        """The error of the reported position (--gps-wander, --gps-glitch), added to the
        truth in GLOBAL_POSITION_INT, GPS_RAW_INT and LOCAL_POSITION_NED; None: none."""
        self._rebooted = False
        """A vehicle booted again (:meth:`reset_streams`): time_boot_ms differ per vehicle."""
        self.drift_enu: np.ndarray | None = None
        """(N, 3) m, ENU: the dead-reckoning error of vehicles without a GPS fix (a
        ``gps_loss`` fault, :mod:`sitl.faults`), added to the reported position as
        :attr:`position_error` is; None: none."""

    # ---- rates ----------------------------------------------------------------------------
    def set_interval(self, i: int, msg_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL for vehicle i -> MAV_RESULT."""
        k = STREAM_INDEX.get(msg_id)
        if k is None or not math.isfinite(interval_us):
            return M.MAV_RESULT_DENIED  # ArduPilot: "No ap_message for mavlink id"
        if interval_us == 0:
            value = max(self.default_interval[k], self.tick_s)
        elif interval_us == -1:
            value = np.inf
        elif interval_us > 0:
            value = min(max(interval_us * 1e-6, self.tick_s), 60.0)
        else:
            return M.MAV_RESULT_DENIED
        self.interval[k, i] = value
        self._due_from(k, np.array([i]), self.world.time_s)
        return M.MAV_RESULT_ACCEPTED

    def _grid_after(self, rows: np.ndarray, t: float, interval: np.ndarray) -> np.ndarray:
        """The first time at or after ``t`` on each row's grid ``phase + k * interval``
        (inf for a stream switched off)."""
        ph = self.phase[rows]
        with np.errstate(invalid="ignore"):
            due = ph + np.ceil((t - ph) / interval - 1e-9) * interval
        return np.where(np.isfinite(interval), due, np.inf)

    def _due_from(self, k: int, rows: np.ndarray, t: float) -> None:
        """Stream ``k`` of ``rows`` next due at its grid's first time at or after ``t``."""
        due = self._grid_after(rows, t, self.interval[k, rows])
        self.next_due[k, rows] = due
        self._next_any = min(self._next_any, float(due.min()))

    def report_interval(self, i: int, msg_id: int) -> int:
        """MAV_CMD_GET_MESSAGE_INTERVAL: answer with MESSAGE_INTERVAL (-1 off, 0 unknown)."""
        k = STREAM_INDEX.get(msg_id)
        if k is None:
            us = 0
        elif math.isinf(self.interval[k, i]):
            us = -1
        else:
            us = round(self.interval[k, i] * 1e6)
        self.mav[i].message_interval_send(msg_id & 0xFFFF, us)
        return M.MAV_RESULT_ACCEPTED

    def set_group_rate(self, i: int, group: int, rate_hz: float) -> None:
        """REQUEST_DATA_STREAM: every stream of ``group`` (ALL: every one but HEARTBEAT)."""
        value = np.inf if rate_hz <= 0 else min(max(1.0 / rate_hz, self.tick_s), 60.0)
        for k, s in enumerate(STREAMS):
            if s.group >= 0 and group in (s.group, M.MAV_DATA_STREAM_ALL):
                self.interval[k, i] = value
                self._due_from(k, np.array([i]), self.world.time_s)

    def reset_streams(self, i: int) -> None:
        """Vehicle i's streams back to their defaults, due at once (a vehicle that booted
        again: its ``boot_s`` is now, and its time_boot_ms count from there)."""
        self._rebooted = True
        self.interval[:, i] = np.maximum(self.default_interval, self.tick_s)
        self.phase[i] = self.world.time_s  # a fresh vehicle: its grid starts at its boot
        for k in range(len(STREAMS)):
            self._due_from(k, np.array([i]), self.world.time_s)

    # ---- sending --------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Send every stream message that is due at ``now``."""
        if now + _EPS_S < self._next_any:
            return
        for k, s in enumerate(STREAMS):
            due = self.next_due[k] <= now + _EPS_S
            if not due.any():
                continue
            rows = np.flatnonzero(due)
            interval = self.interval[k, rows]
            nxt = self.next_due[k, rows] + interval
            behind = nxt <= now + _EPS_S
            if behind.any():  # fell behind (a slow tick): the next time on its grid
                nxt[behind] = self._grid_after(rows[behind], now + _EPS_S, interval[behind])
            self.next_due[k, rows] = nxt
            self._encoders[s.msg_id](rows, now)
            self.sent[k] += rows.size
        self._next_any = float(self.next_due.min())

    def can_send(self, msg_id: int) -> bool:
        """This SITL can send ``msg_id`` (a stream or an on-request message)."""
        return msg_id in self._encoders

    def send_now(self, i: int, msg_id: int) -> bool:
        """Send message ``msg_id`` from vehicle i once (MAV_CMD_REQUEST_MESSAGE); False if none."""
        enc = self._encoders.get(msg_id)
        if enc is None:
            return False
        enc(np.array([i]), self.world.time_s)
        return True

    def _send(self, cls: type, rows: np.ndarray, fields: dict[str, object]) -> None:
        """One ``cls`` message from each vehicle of ``rows``, its fields by name (a scalar
        for all, or one value per row; missing fields are zero): framed in one batch when
        there are many and none signs, else by each vehicle's pymavlink object. Either way
        the frame, its sequence number and the counters are the vehicle's own."""
        mavs = self.mav
        idx = rows.tolist()
        if len(idx) >= BATCH_MIN and not any(mavs[i].signing.sign_outgoing for i in idx):
            frames = _batch(cls).encode(
                [mavs[i].seq for i in idx],
                [mavs[i].srcSystem for i in idx],
                mavs[idx[0]].srcComponent,
                fields,
            )
            for i, frame in zip(idx, frames, strict=True):
                m = mavs[i]
                m.file.write(frame)
                m.seq = (m.seq + 1) % 256
                m.total_packets_sent += 1
                m.total_bytes_sent += len(frame)
            return
        lengths = _batch(cls).array_length
        cols = []
        for name in cls.fieldnames:
            v = fields.get(name, [0] * lengths[name] if lengths[name] else 0)
            if isinstance(v, np.ndarray):
                cols.append(v.tolist())
            elif isinstance(v, list) and not lengths[name]:
                cols.append(v)
            else:
                cols.append([v] * len(idx))
        for k, i in enumerate(idx):
            mavs[i].send(cls(*(c[k] for c in cols)))

    # ---- encoders: rows (K,) -> K messages ---------------------------------------------------
    def _heartbeat(self, rows: np.ndarray, now: float) -> None:
        vs = self.states
        armed = vs.armed[rows]
        flying = vs.flying()[rows]
        mode = vs.mode[rows]
        pilotless = np.isin(
            mode, [int(m) for m, s in MODES.items() if s.behaviour is Behaviour.NO_PILOT]
        )
        base = (
            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            | np.where(flying & ~pilotless, M.MAV_MODE_FLAG_GUIDED_ENABLED, 0)
            | np.where(armed, M.MAV_MODE_FLAG_SAFETY_ARMED, 0)
        )
        status = np.where(
            vs.failsafe_gcs[rows],
            M.MAV_STATE_CRITICAL,
            np.where(
                vs.landed_state[rows] == LandedState.ON_GROUND,
                M.MAV_STATE_STANDBY,
                M.MAV_STATE_ACTIVE,
            ),
        )
        autopilot = vs.autopilot[rows]
        theirs = autopilot == M.MAV_AUTOPILOT_PX4
        if theirs.any():  # PX4 vehicles: PX4's flags, custom mode and status
            b4, m4, s4 = px4.heartbeat_fields(vs, rows[theirs])
            base = np.where(theirs, 0, base)
            base[theirs] = b4
            mode = mode.astype(np.int64)
            mode[theirs] = m4
            status = np.where(theirs, 0, status)
            status[theirs] = s4
        self._send(
            M.MAVLink_heartbeat_message,
            rows,
            {
                "type": M.MAV_TYPE_QUADROTOR,
                "autopilot": autopilot,
                "base_mode": np.asarray(base, dtype=np.int64),
                "custom_mode": np.asarray(mode, dtype=np.int64),
                "system_status": np.asarray(status, dtype=np.int64),
                "mavlink_version": 3,
            },
        )

    def _sys_status(self, rows: np.ndarray, now: float) -> None:
        """As ArduPilot: MAV_SYS_STATUS_PREARM_CHECK is present and enabled on every vehicle
        and healthy where its pre-arm checks pass (:func:`sitl.prearm.ok`); GPS likewise."""
        vs = self.states
        health = np.full(rows.size, SENSORS_PRESENT, dtype=np.int64)
        health &= ~np.where(vs.gps_ok()[rows], 0, M.MAV_SYS_STATUS_SENSOR_GPS)
        health &= ~np.where(prearm.ok(vs)[rows], 0, M.MAV_SYS_STATUS_PREARM_CHECK)
        # ArduCopter: the battery is unhealthy once it has failsafed
        health &= ~np.where(vs.battery_failsafe[rows] > 0, M.MAV_SYS_STATUS_SENSOR_BATTERY, 0)
        self._send(
            M.MAVLink_sys_status_message,
            rows,
            {
                "onboard_control_sensors_present": SENSORS_PRESENT,
                "onboard_control_sensors_enabled": SENSORS_PRESENT,
                "onboard_control_sensors_health": health,
                "load": 150,
                "voltage_battery": _int_array(battery.voltage(vs)[rows] * 1000.0, 0, 65535),
                "current_battery": _int_array(vs.battery_current_a[rows] * 100.0, -1, 32767),
                "battery_remaining": _int_array(battery.remaining(vs)[rows] * 100.0, 0, 100),
            },
        )

    def _gps(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """This tick's GPS fix for every vehicle (the receiver model advances once per tick)."""
        if self._fix is None or self._fix_tick != now:
            self._fix = self.world.gps_fix(now - self._fix_time)
            self._fix_time = self._fix_tick = now
        return self._fix

    def _reported(self, rows: np.ndarray, pos: np.ndarray, now: float) -> np.ndarray:
        """(K, 3) m, ENU: positions ``pos`` of ``rows`` as the vehicles report them."""
        if self.position_error is not None:
            pos = pos + self.position_error.offset_enu(now)[rows]
        if self.drift_enu is not None:
            pos = pos + self.drift_enu[rows]
        return pos

    def _boot_ms(self, rows: np.ndarray, now: float) -> list[int]:
        """Each row's time_boot_ms at ``now`` (ms since its last boot, wrapping at 2^32)."""
        if not self._rebooted:  # all booted at 0
            return [int(now * 1e3) & 0xFFFFFFFF] * rows.size
        since = (now - self.states.boot_s[rows]) * 1e3
        return (since.astype(np.int64) & 0xFFFFFFFF).tolist()

    def _boot_us(self, rows: np.ndarray, now: float) -> list[int]:
        """Each row's microseconds since its last boot at ``now`` (time_usec)."""
        if not self._rebooted:
            return [int(now * 1e6)] * rows.size
        return ((now - self.states.boot_s[rows]) * 1e6).astype(np.int64).tolist()

    def _gps_raw_int(self, rows: np.ndarray, now: float) -> None:
        vs = self.states
        pos, vel = self._gps(now)
        pos, vel = self._reported(rows, pos[rows], now), vel[rows]
        ok = vs.gps_ok()[rows]
        lat, lon, alt = self.ltp.enu_to_geodetic(pos)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        cog = np.degrees(np.arctan2(vel[:, 0], vel[:, 1])) % 360.0
        # no fix: NO_FIX with SIM_GPS_DISABLE, NO_GPS (0) for a receiver lost (gps_loss)
        none = np.where(vs.gps_lost[rows], M.GPS_FIX_TYPE_NO_GPS, M.GPS_FIX_TYPE_NO_FIX)
        alt_i = _int_array(np.where(ok, alt * 1e3, 0), -(2**31), 2**31 - 1)
        self._send(
            M.MAVLink_gps_raw_int_message,
            rows,
            {
                "time_usec": np.asarray(self._boot_us(rows, now), dtype=np.int64),
                "fix_type": np.where(ok, M.GPS_FIX_TYPE_3D_FIX, none),
                "lat": _int_array(np.where(ok, lat * 1e7, 0), -900000000, 900000000),
                "lon": _int_array(np.where(ok, lon * 1e7, 0), -1800000000, 1800000000),
                "alt": alt_i,
                "eph": 121,
                "epv": 200,
                "vel": _int_array(speed * 100.0, 0, 65534),
                "cog": _int_array(np.where(speed > 0.2, cog * 100.0, 0), 0, 35999),
                "satellites_visible": np.where(ok, 10, 0),
                "alt_ellipsoid": alt_i,
                "h_acc": 300,
                "v_acc": 500,
                "vel_acc": 100,
            },
        )

    def _global_position_int(self, rows: np.ndarray, now: float) -> None:
        vs = self.states
        w = self.world
        pos, vel = self._reported(rows, w.position_enu[rows], now), w.velocity_enu[rows]
        lat, lon, alt = self.ltp.enu_to_geodetic(pos)
        hdg = np.degrees(yaw_ned(w.euler[rows, 2])) % 360.0
        self._send(
            M.MAVLink_global_position_int_message,
            rows,
            {
                "time_boot_ms": np.asarray(self._boot_ms(rows, now), dtype=np.int64),
                "lat": _int_array(lat * 1e7, -900000000, 900000000),
                "lon": _int_array(lon * 1e7, -1800000000, 1800000000),
                "alt": _int_array(alt * 1e3, -(2**31), 2**31 - 1),
                "relative_alt": _int_array(
                    (pos[:, 2] - vs.home_enu[rows, 2]) * 1e3, -(2**31), 2**31 - 1
                ),
                "vx": _int_array(vel[:, 1] * 100.0, -32768, 32767),
                "vy": _int_array(vel[:, 0] * 100.0, -32768, 32767),
                "vz": _int_array(-vel[:, 2] * 100.0, -32768, 32767),
                "hdg": _int_array(hdg * 100.0, 0, 36000) % 36000,
            },
        )

    def _local_position_ned(self, rows: np.ndarray, now: float) -> None:
        vs = self.states
        w = self.world
        d = self._reported(rows, w.position_enu[rows], now) - vs.origin_enu[rows]
        v = w.velocity_enu[rows]
        self._send(
            M.MAVLink_local_position_ned_message,
            rows,
            {
                "time_boot_ms": np.asarray(self._boot_ms(rows, now), dtype=np.int64),
                "x": d[:, 1],
                "y": d[:, 0],
                "z": -d[:, 2],
                "vx": v[:, 1],
                "vy": v[:, 0],
                "vz": -v[:, 2],
            },
        )

    def _attitude(self, rows: np.ndarray, now: float) -> None:
        w = self.world
        e = w.euler[rows]
        rate = w.state[rows][:, dynamics.W]
        self._send(
            M.MAVLink_attitude_message,
            rows,
            {
                "time_boot_ms": np.asarray(self._boot_ms(rows, now), dtype=np.int64),
                "roll": e[:, 0],
                "pitch": -e[:, 1],
                "yaw": yaw_ned(e[:, 2]),
                "rollspeed": rate[:, 0],
                "pitchspeed": -rate[:, 1],
                "yawspeed": -rate[:, 2],
            },
        )

    def _extended_sys_state(self, rows: np.ndarray, now: float) -> None:
        self._send(
            M.MAVLink_extended_sys_state_message,
            rows,
            {
                "vtol_state": M.MAV_VTOL_STATE_UNDEFINED,
                "landed_state": self.states.landed_state[rows].astype(np.int64),
            },
        )

    def _system_time(self, rows: np.ndarray, now: float) -> None:
        self._send(
            M.MAVLink_system_time_message,
            rows,
            {
                "time_unix_usec": int((self.unix_epoch_s + now) * 1e6),
                "time_boot_ms": np.asarray(self._boot_ms(rows, now), dtype=np.int64),
            },
        )

    def _battery_status(self, rows: np.ndarray, now: float) -> None:
        """As GCS_MAVLINK::send_battery_status for battery 1 without cell voltages: the pack's
        voltage in the first cell, current, charge used, charge left, and the failsafe
        level as the charge state."""
        vs = self.states
        volts = np.full((rows.size, 10), _NO_CELL, dtype=np.int64)
        volts[:, 0] = _int_array(battery.voltage(vs)[rows] * 1000.0, 0, _NO_CELL - 1)
        self._send(
            M.MAVLink_battery_status_message,
            rows,
            {
                "id": 0,
                "battery_function": M.MAV_BATTERY_FUNCTION_UNKNOWN,
                "type": M.MAV_BATTERY_TYPE_UNKNOWN,
                "temperature": 32767,  # INT16_MAX: no temperature
                "voltages": volts,
                "current_battery": _int_array(vs.battery_current_a[rows] * 100.0, -1, 32767),
                "current_consumed": _int_array(vs.battery_used_mah[rows], 0, 2**31 - 1),
                "energy_consumed": -1,  # not measured
                "battery_remaining": _int_array(battery.remaining(vs)[rows] * 100.0, 0, 100),
                "time_remaining": 0,
                "charge_state": _CHARGE_STATE[np.clip(vs.battery_failsafe[rows], 0, 2)],
            },
        )

    def _home_position(self, rows: np.ndarray, now: float) -> None:
        vs = self.states
        home = vs.home_enu[rows]
        lat, lon, alt = self.ltp.enu_to_geodetic(home)
        lat_i = _ints(lat * 1e7, -900000000, 900000000)
        lon_i = _ints(lon * 1e7, -1800000000, 1800000000)
        alt_i = _ints(alt * 1e3, -(2**31), 2**31 - 1)
        d = home - vs.origin_enu[rows]
        ned = _floats(np.column_stack([d[:, 1], d[:, 0], -d[:, 2]]))
        t_us = self._boot_us(rows, now)
        for k, i in enumerate(rows.tolist()):
            self.mav[i].home_position_send(
                lat_i[k], lon_i[k], alt_i[k], *ned[k], [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t_us[k]
            )

    def _position_target(self, rows: np.ndarray, now: float) -> None:
        vs = self.states
        has = vs.flying()[rows] & np.isin(vs.mode[rows], [Mode.GUIDED, Mode.RTL])
        rows = rows[has]
        if rows.size == 0:
            return
        sp = self.world.setpoints
        pos, vel = sp.position_enu[rows], sp.velocity_enu[rows]
        lat, lon, alt = self.ltp.enu_to_geodetic(pos)
        vel_only = ~sp.position_valid[rows].all(axis=1)
        posvel = ~vel_only & (vs.target[rows] == Target.POSVEL)
        mask = np.where(
            vel_only, _TARGET_MASK_VEL, np.where(posvel, _TARGET_MASK_POSVEL, _TARGET_MASK_POS)
        )
        self._send(
            M.MAVLink_position_target_global_int_message,
            rows,
            {
                "time_boot_ms": np.asarray(self._boot_ms(rows, now), dtype=np.int64),
                "coordinate_frame": M.MAV_FRAME_GLOBAL,
                "type_mask": mask,
                "lat_int": _int_array(np.where(vel_only, 0, lat * 1e7), -900000000, 900000000),
                "lon_int": _int_array(np.where(vel_only, 0, lon * 1e7), -1800000000, 1800000000),
                "alt": np.where(vel_only, 0.0, alt),
                "vx": vel[:, 1],
                "vy": vel[:, 0],
                "vz": -vel[:, 2],
            },
        )

    def _autopilot_version(self, rows: np.ndarray, now: float) -> None:
        autopilot = self.states.autopilot
        for i in rows.tolist():
            uid = (0x5357 << 48) | i  # unique per simulated vehicle
            theirs = autopilot[i] == M.MAV_AUTOPILOT_PX4
            self.mav[i].autopilot_version_send(
                px4.CAPABILITIES if theirs else CAPABILITIES,
                px4.FLIGHT_SW_VERSION if theirs else FLIGHT_SW_VERSION,
                0,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0,
                0,
                uid,
                [0] * 18,
            )
