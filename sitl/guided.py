"""Guided-mode targets: SET_POSITION_TARGET_GLOBAL_INT / _LOCAL_NED, as ArduCopter flies them.

A target is checked when it arrives (its frame) and queued with the vehicle's
``epoch``; once per tick :meth:`GuidedTargets.apply` turns everything queued into
setpoints in one vectorised batch (the last target of each vehicle wins; one queued
before a mode change, take-off or reposition is dropped), because the physics only
moves at ticks anyway. :meth:`GuidedTargets.tick` then moves a position+velocity
target with its velocity, turns a yaw-rate target, and stops a moving target not
renewed within GUID_TIMEOUT.

Frames: MAVLink sends NED (yaw from north, clockwise); the world and its setpoints
are ENU (yaw from east, counter-clockwise). Global targets are WGS-84 degrees times
1e7 with an altitude above mean sea level, home or the (flat) terrain.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.geodesy import LocalTangentPlane
from sitl.modes import LandedState, Mode, Target
from sitl.state import VehicleStates
from sitl.world import World

_IN_AIR = int(LandedState.IN_AIR)
_TAKEOFF = int(LandedState.TAKEOFF)
_T_HOLD = int(Target.HOLD)
_T_VELOCITY = int(Target.VELOCITY)
_T_POSVEL = int(Target.POSVEL)
_MODE_GUIDED = int(Mode.GUIDED)

# Frames of SET_POSITION_TARGET_GLOBAL_INT / COMMAND_INT by what their altitude means.
_AMSL_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT})
_RELATIVE_FRAMES = frozenset(
    {mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
)
_TERRAIN_FRAMES = frozenset(
    {mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
)
GLOBAL_FRAMES = _AMSL_FRAMES | _RELATIVE_FRAMES | _TERRAIN_FRAMES
FRAME_CODE = {f: 0 for f in _AMSL_FRAMES} | {f: 1 for f in _RELATIVE_FRAMES}
FRAME_CODE |= {f: 2 for f in _TERRAIN_FRAMES}
LOCAL_FRAMES = frozenset(
    {
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
        mavlink.MAV_FRAME_BODY_NED,
        mavlink.MAV_FRAME_BODY_OFFSET_NED,
    }
)

# POSITION_TARGET_TYPEMASK bits.
_POS_BITS = 0b111
_VEL_BITS = 0b111 << 3
_YAW_IGNORE = 1 << 10
_YAW_RATE_IGNORE = 1 << 11


class GuidedTargets:
    """The guided targets of every vehicle of ``states``, flown as setpoints of ``world``
    (about ``ltp``). A target refused when it arrives or when it is applied counts in
    ``ignored`` ((N,) int64, the vehicle's rx_ignored counter); ``stop(rows)`` brings
    vehicles ``rows`` to a halt at their stopping point (the vehicle's hold)."""

    def __init__(
        self,
        states: VehicleStates,
        world: World,
        ltp: LocalTangentPlane,
        *,
        ignored: np.ndarray,
        stop: Callable[[np.ndarray], None],
    ) -> None:
        self.states = states
        self.world = world
        self.ltp = ltp
        self.ignored = ignored
        self.stop = stop
        self._pending_global: list[tuple] = []
        """Global targets since the last apply: row, epoch, frame code, then the message's
        type_mask, lat_int, lon_int, alt, vx, vy, vz, yaw, yaw_rate."""
        self._pending_enu: list[tuple] = []
        """Local targets since the last apply, already ENU: row, epoch, type_mask, e, n, u,
        ve, vn, vu (m, m/s), then yaw, yaw_rate as sent (NED)."""

    def on_global(self, i: int, msg) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT for vehicle i: queued, unless its frame is not global."""
        frame = msg.coordinate_frame
        if frame not in GLOBAL_FRAMES:
            self.ignored[i] += 1
            return
        self._pending_global.append(
            (
                i,
                self.states.epoch[i],
                FRAME_CODE[frame],
                msg.type_mask,
                msg.lat_int,
                msg.lon_int,
                msg.alt,
                msg.vx,
                msg.vy,
                msg.vz,
                msg.yaw,
                msg.yaw_rate,
            )
        )

    def on_local(self, i: int, msg) -> None:
        """SET_POSITION_TARGET_LOCAL_NED for vehicle i: made ENU against where the vehicle
        is now (or its origin, for LOCAL_NED) and queued, unless its frame is not local."""
        frame = msg.coordinate_frame
        if frame not in LOCAL_FRAMES:
            self.ignored[i] += 1
            return
        # NED -> ENU; body frames are rotated by the current heading (ArduPilot:
        # rotate_body_frame_to_NE); offset frames are relative to the current position.
        east, north, up = msg.y, msg.x, -msg.z
        ve, vn, vu = msg.vy, msg.vx, -msg.vz
        if frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
            yaw = float(self.world.euler[i, 2])  # from east, CCW; body x is forward
            c, s = math.cos(yaw), math.sin(yaw)
            fwd, right = msg.x, msg.y
            east, north = fwd * c + right * s, fwd * s - right * c
            vf, vr = msg.vx, msg.vy
            ve, vn = vf * c + vr * s, vf * s - vr * c
        if frame == mavlink.MAV_FRAME_LOCAL_NED:
            base = self.states.origin_enu[i]
        else:
            base = self.world.position_enu[i]
        self._pending_enu.append(
            (
                i,
                self.states.epoch[i],
                msg.type_mask,
                base[0] + east,
                base[1] + north,
                base[2] + up,
                ve,
                vn,
                vu,
                msg.yaw,
                msg.yaw_rate,
            )
        )

    def global_to_enu(
        self,
        rows: np.ndarray,
        lat_e7: np.ndarray,
        lon_e7: np.ndarray,
        alt: np.ndarray,
        code: np.ndarray,
    ) -> np.ndarray:
        """(K, 3) m ENU of global targets; code 0 AMSL, 1 above home, 2 above terrain."""
        ground_amsl = self.ltp.alt_m  # the simulated ground is flat at the origin's height
        home_amsl = ground_amsl + self.states.home_enu[rows, 2]
        amsl = np.where(code == 0, alt, np.where(code == 1, home_amsl + alt, ground_amsl + alt))
        return self.ltp.geodetic_to_enu(lat_e7 * 1e-7, lon_e7 * 1e-7, amsl)

    def apply(self) -> None:
        """Turn the guided targets queued since the last tick into setpoints, in one batch."""
        if not (self._pending_global or self._pending_enu):
            return
        vs = self.states
        parts = []
        if self._pending_global:
            g = np.array(self._pending_global, dtype=float)
            self._pending_global.clear()
            uses_pos = (g[:, 3].astype(np.int64) & _POS_BITS) == 0
            ok = ~uses_pos | ((np.abs(g[:, 4]) <= 90e7) & (np.abs(g[:, 5]) <= 180e7))
            rows = g[:, 0].astype(np.int64)
            enu = self.global_to_enu(rows, g[:, 4], g[:, 5], g[:, 6], g[:, 2])
            # columns: row, epoch, mask, e, n, u, ve, vn, vu, yaw, yaw_rate
            parts.append(
                np.column_stack(
                    [g[:, 0], g[:, 1], g[:, 3], enu, g[:, 8], g[:, 7], -g[:, 9], g[:, 10], g[:, 11]]
                )[ok]
            )
            bad = rows[~ok]
            np.add.at(self.ignored, bad, 1)
        if self._pending_enu:
            parts.append(np.array(self._pending_enu, dtype=float).reshape(-1, 11))
            self._pending_enu.clear()
        t = np.concatenate(parts) if len(parts) > 1 else parts[0]
        if t.shape[0] == 0:
            return
        # The last target of each vehicle wins.
        rows_all = t[:, 0].astype(np.int64)
        _, last = np.unique(rows_all[::-1], return_index=True)
        t = t[t.shape[0] - 1 - last]
        rows = t[:, 0].astype(np.int64)
        mask = t[:, 2].astype(np.int64)
        use_pos = (mask & _POS_BITS) == 0
        use_vel = (mask & _VEL_BITS) == 0
        finite = (~use_pos | np.all(np.isfinite(t[:, 3:6]), axis=1)) & (
            ~use_vel | np.all(np.isfinite(t[:, 6:9]), axis=1)
        )
        live = (
            (t[:, 1] == vs.epoch[rows])
            & (vs.mode[rows] == _MODE_GUIDED)
            & vs.flying()[rows]
            & finite
        )
        np.add.at(self.ignored, rows[~live], 1)
        t, rows, mask = t[live], rows[live], mask[live]
        use_pos, use_vel = use_pos[live], use_vel[live]
        if rows.size == 0:
            return
        sp = self.world.setpoints
        now = self.world.time_s
        # position and velocity, position only, velocity only; anything else stops.
        both, pos_only, vel_only = use_pos & use_vel, use_pos & ~use_vel, ~use_pos & use_vel
        r = rows[both]
        sp.position_enu[r] = t[both, 3:6]
        sp.velocity_enu[r] = t[both, 6:9]
        sp.position_valid[r] = True
        vs.target[r] = _T_POSVEL
        vs.target_time[r] = now
        r = rows[pos_only]
        sp.position_enu[r] = t[pos_only, 3:6]
        sp.velocity_enu[r] = 0.0
        sp.position_valid[r] = True
        vs.target[r] = _T_HOLD
        r = rows[vel_only]
        sp.velocity_enu[r] = t[vel_only, 6:9]
        sp.position_valid[r] = False
        vs.target[r] = _T_VELOCITY
        vs.target_time[r] = now
        neither = ~(use_pos | use_vel)
        if neither.any():
            self.stop(rows[neither])
        # Yaw: an angle (NED, from north clockwise) wins over a rate.
        use_yaw = (mask & _YAW_IGNORE) == 0
        use_rate = ~use_yaw & ((mask & _YAW_RATE_IGNORE) == 0)
        yaw_ok = use_yaw & np.isfinite(t[:, 9])
        sp.yaw_rad[rows[yaw_ok]] = np.pi / 2.0 - t[yaw_ok, 9]
        vs.yaw_rate[rows[yaw_ok]] = 0.0
        rate_ok = use_rate & np.isfinite(t[:, 10])
        vs.yaw_rate[rows[rate_ok]] = -t[rate_ok, 10]
        if rate_ok.any():
            vs.target_time[rows[rate_ok]] = now
        vs.landed_state[rows[vs.landed_state[rows] == _TAKEOFF]] = _IN_AIR

    def tick(self, now: float, dt: float, flying: np.ndarray) -> None:
        """A position+velocity target moves with its velocity (ArduPilot integrates it),
        a yaw rate turns the yaw target, and a moving target not renewed within
        GUID_TIMEOUT stops."""
        vs = self.states
        in_guided = vs.mode == _MODE_GUIDED
        guided = in_guided & flying
        if not guided.any():
            return
        sp = self.world.setpoints
        moving = guided & (vs.target == _T_POSVEL)
        if moving.any():
            sp.position_enu[moving] += sp.velocity_enu[moving] * dt
        turning = guided & (vs.yaw_rate != 0.0)
        if turning.any():
            sp.yaw_rad[turning] += vs.yaw_rate[turning] * dt
        stale = in_guided & (now - vs.target_time > vs.params["GUID_TIMEOUT"])
        stale &= (vs.target != _T_HOLD) | (vs.yaw_rate != 0.0)
        if stale.any():
            vel_rows = np.flatnonzero(stale & (vs.target == _T_VELOCITY))
            if vel_rows.size:
                self.stop(vel_rows)
            pv_rows = np.flatnonzero(stale & (vs.target == _T_POSVEL))
            sp.velocity_enu[pv_rows] = 0.0
            vs.target[stale] = _T_HOLD
            vs.yaw_rate[stale] = 0.0
