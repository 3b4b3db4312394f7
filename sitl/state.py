"""The autopilot state of every simulated vehicle: one array per quantity, one row per vehicle.

:class:`VehicleStates` is what the vehicle layer (:class:`sitl.vehicle.Fleet`) changes
and the telemetry (:class:`sitl.telemetry.Telemetry`) reads; neither needs the other
to exist, and this module imports neither. The physics' own state (position, velocity,
attitude, rotor speeds, setpoints) stays in :class:`sitl.world.World`.

Units are SI unless a name says otherwise; positions are metres in the world's ENU
frame about the simulator's local tangent plane (:mod:`sitl.geodesy`); times are
seconds of simulated time (``World.time_s``). Enumerated quantities hold the plain
integer of their Enum (:mod:`sitl.modes`), so the vectorised code compares ints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sitl.modes import BOOT_MODE, LandedState, Target

_ON_GROUND = int(LandedState.ON_GROUND)
_IN_AIR = int(LandedState.IN_AIR)


@dataclass(eq=False)
class VehicleStates:
    """Every vehicle's autopilot state, (N,) or (N, 3) arrays changed in place (never
    rebound, so a reader may hold on to one)."""

    mode: np.ndarray
    """(N,) int16: the flight mode, ArduCopter's custom_mode number (:class:`Mode`)."""
    armed: np.ndarray
    """(N,) bool: the motors are armed."""
    landed_state: np.ndarray
    """(N,) int8: MAV_LANDED_STATE (:class:`LandedState`) as EXTENDED_SYS_STATE reports it."""
    origin_enu: np.ndarray
    """(N, 3) m, ENU: the EKF origin (boot position); LOCAL_POSITION_NED is relative to it."""
    home_enu: np.ndarray
    """(N, 3) m, ENU: home, reset to the current position at arming."""
    epoch: np.ndarray
    """(N,) int64: bumped by every mode change, take-off or reposition: older queued targets
    drop."""
    target: np.ndarray
    """(N,) int8: the kind of guided target being flown (:class:`Target`)."""
    target_time: np.ndarray
    """(N,) s: when the last guided velocity / position+velocity target arrived."""
    yaw_rate: np.ndarray
    """(N,) rad/s, ENU (counter-clockwise): guided yaw-rate target (integrated into the yaw
    setpoint)."""
    takeoff_z: np.ndarray
    """(N,) m, ENU up: the altitude a take-off climbs to."""
    takeoff_time: np.ndarray
    """(N,) s: when the last take-off started (-inf: never)."""
    ground_since: np.ndarray
    """(N,) s: when the vehicle was last armed on, or landed on, the ground."""
    land_pause_until: np.ndarray
    """(N,) s: a landing hovers until then before it descends (-inf: no pause)."""
    rtl_phase: np.ndarray
    """(N,) int8: the stage of RTL (:class:`RtlPhase`)."""
    rtl_z: np.ndarray
    """(N,) m, ENU up: the altitude RTL returns at."""
    rtl_loiter_until: np.ndarray
    """(N,) s: RTL hovers above home until then, then descends."""
    gcs_seen: np.ndarray
    """(N,) s: last HEARTBEAT from SYSID_MYGCS (-inf: never, so no failsafe yet)."""
    failsafe_gcs: np.ndarray
    """(N,) bool: in the GCS failsafe (set and cleared only by the 3 Hz check)."""
    speed_override: np.ndarray
    """(N, 3) m/s: DO_CHANGE_SPEED's horizontal, up, down limits (NaN: the parameters)."""
    battery_used_mah: np.ndarray
    """(N,) mAh: charge drawn from the battery since boot."""
    battery_current_a: np.ndarray
    """(N,) A: the current drawn now (:mod:`sitl.battery`)."""
    params: dict[str, np.ndarray]
    """Parameter name (:data:`sitl.paramtable.PARAMS`) -> (N,) values in its own unit."""

    @classmethod
    def boot(
        cls,
        position_enu: np.ndarray,
        on_ground: np.ndarray,
        params: dict[str, np.ndarray],
        *,
        current_a: float,
    ) -> VehicleStates:
        """The state at power-on of vehicles at ``position_enu`` ((N, 3) m, ENU; the origin
        and home), in the boot mode and disarmed, landed where ``on_ground`` ((N,) bool);
        ``params`` their parameter values, ``current_a`` (A) what each draws idle."""
        n = len(position_enu)
        return cls(
            mode=np.full(n, int(BOOT_MODE), dtype=np.int16),
            armed=np.zeros(n, dtype=bool),
            landed_state=np.where(on_ground, _ON_GROUND, _IN_AIR).astype(np.int8),
            origin_enu=position_enu.copy(),
            home_enu=position_enu.copy(),
            epoch=np.zeros(n, dtype=np.int64),
            target=np.full(n, int(Target.HOLD), dtype=np.int8),
            target_time=np.zeros(n),
            yaw_rate=np.zeros(n),
            takeoff_z=np.zeros(n),
            takeoff_time=np.full(n, -np.inf),
            ground_since=np.zeros(n),
            land_pause_until=np.full(n, -np.inf),
            rtl_phase=np.zeros(n, dtype=np.int8),
            rtl_z=np.zeros(n),
            rtl_loiter_until=np.zeros(n),
            gcs_seen=np.full(n, -np.inf),
            failsafe_gcs=np.zeros(n, dtype=bool),
            speed_override=np.full((n, 3), np.nan),
            battery_used_mah=np.zeros(n),
            battery_current_a=np.full(n, current_a),
            params=params,
        )

    @property
    def n(self) -> int:
        """The number of vehicles (rows)."""
        return self.mode.shape[0]

    def flying(self) -> np.ndarray:
        """(N,) bool: armed and not on the ground (taking off, in the air or landing)."""
        return self.armed & (self.landed_state != _ON_GROUND)

    def gps_ok(self) -> np.ndarray:
        """(N,) bool: the GPS has a 3D fix."""
        return self.params["SIM_GPS_DISABLE"] == 0
