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

from dataclasses import dataclass, fields

import numpy as np

from sitl.modes import BOOT_MODE, LandedState, Target

_ON_GROUND = int(LandedState.ON_GROUND)
_IN_AIR = int(LandedState.IN_AIR)
ARDUPILOT = 3
"""MAV_AUTOPILOT_ARDUPILOTMEGA: the personality of a vehicle unless told otherwise."""
PX4 = 12
"""MAV_AUTOPILOT_PX4."""
NO_FS_PRIORITY = 127
"""battery_fs_priority before any battery failsafe (INT8_MAX, as ArduPilot starts it)."""
KEPT_BY_REBOOT = frozenset(
    {
        "params",
        "battery_used_mah",
        "battery_current_a",
        "battery_drain",
        "gps_lost",
        "prearm_fault",
        "prearm_texts",
        "autopilot",
    }
)
"""What :meth:`VehicleStates.reboot` leaves as it was."""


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
    battery_drain: np.ndarray
    """(N,) factor: the charge drains this many times faster than the current says (1: as
    it should; a ``battery`` fault with ``drain``, :mod:`sitl.faults`)."""
    battery_failsafe: np.ndarray
    """(N,) int8: the battery failsafe reached, 0 none, 1 low, 2 critical
    (:mod:`sitl.battery`); it only ever rises, until a reboot."""
    battery_fs_priority: np.ndarray
    """(N,) int8: the rank of the last battery failsafe action taken (0 highest;
    :data:`NO_FS_PRIORITY` before any), as AP_BattMonitor's _highest_failsafe_priority."""
    battery_low_since: np.ndarray
    """(N,) s: since when the voltage has been below BATT_LOW_VOLT while armed (inf: it
    is not)."""
    battery_crit_since: np.ndarray
    """(N,) s: since when the voltage has been below BATT_CRT_VOLT while armed (inf: it
    is not)."""
    boot_s: np.ndarray
    """(N,) s: simulated time of the vehicle's last boot (0, or the end of a ``reboot``
    fault); its time_boot_ms count from there."""
    gps_lost: np.ndarray
    """(N,) bool: the GPS receiver lost its fix (a ``gps_loss`` fault): no fix whatever
    SIM_GPS_DISABLE says, and the reported position dead-reckons."""
    failsafe_ekf: np.ndarray
    """(N,) bool: in ArduCopter's EKF failsafe (no position estimate it trusts)."""
    prearm_fault: np.ndarray
    """(N,) bool: a failing pre-arm check put there by a ``refuse_arm`` fault; its
    STATUSTEXTs are in :attr:`prearm_texts`."""
    prearm_texts: list[tuple[str, ...]]
    """Per vehicle: the STATUSTEXTs of its ``refuse_arm`` faults (empty: none)."""
    params: dict[str, np.ndarray]
    """Parameter name (:data:`sitl.paramtable.PARAMS`, and for PX4 vehicles
    :data:`sitl.px4.PX4_PARAMS`) -> (N,) values in its own unit."""
    autopilot: np.ndarray
    """(N,) int16: the vehicle's personality as MAV_AUTOPILOT (3 ArduPilot, 12 PX4); fixed
    at boot. A PX4 vehicle flies the same :attr:`mode` behaviours underneath, and its PX4
    mode is :attr:`px4_mode` (:mod:`sitl.px4`)."""
    armed_at: np.ndarray
    """(N,) s: when the vehicle was last armed (-inf: never)."""
    px4_mode: np.ndarray
    """(N,) int64: PX4 vehicles: the flown PX4 custom_mode (main << 16 | sub << 24), what
    HEARTBEAT reports (0 for ArduPilot vehicles)."""
    px4_intended: np.ndarray
    """(N,) int64: PX4 vehicles: the mode the user last asked for (PX4's user intention);
    differs from :attr:`px4_mode` while a failsafe flies another one."""
    px4_after_disarm: np.ndarray
    """(N,) int64: PX4 vehicles: the mode a disarm returns to (UserModeIntention's
    _nav_state_after_disarming: the last armable, non-take-off mode asked for)."""
    px4_takeoff_amsl: np.ndarray
    """(N,) m AMSL: PX4 vehicles: the altitude the pending AUTO.TAKEOFF climbs to (NaN:
    MIS_TAKEOFF_ALT above home)."""
    px4_sp_last: np.ndarray
    """(N,) s: PX4 vehicles: when the last offboard setpoint arrived (-inf: never)."""
    px4_offboard_fallback: np.ndarray
    """(N,) bool: PX4 vehicles: left OFFBOARD for COM_OBL_RC_ACT's action while the user
    still intends OFFBOARD (it returns when the setpoints do)."""
    px4_failsafe_at: np.ndarray
    """(N,) s: PX4 vehicles: a delayed failsafe action (COM_FAIL_ACT_T of Hold first) is
    taken then (inf: none pending)."""
    px4_failsafe_mode: np.ndarray
    """(N,) int64: PX4 vehicles: the custom_mode the pending failsafe action switches to."""

    @classmethod
    def boot(
        cls,
        position_enu: np.ndarray,
        on_ground: np.ndarray,
        params: dict[str, np.ndarray],
        *,
        current_a: float,
        autopilot: np.ndarray | None = None,
    ) -> VehicleStates:
        """The state at power-on of vehicles at ``position_enu`` ((N, 3) m, ENU; the origin
        and home), in the boot mode and disarmed, landed where ``on_ground`` ((N,) bool);
        ``params`` their parameter values, ``current_a`` (A) what each draws idle,
        ``autopilot`` each one's MAV_AUTOPILOT (default: all ArduPilot)."""
        n = len(position_enu)
        if autopilot is None:
            autopilot = np.full(n, ARDUPILOT, dtype=np.int16)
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
            battery_drain=np.ones(n),
            battery_failsafe=np.zeros(n, dtype=np.int8),
            battery_fs_priority=np.full(n, NO_FS_PRIORITY, dtype=np.int8),
            battery_low_since=np.full(n, np.inf),
            battery_crit_since=np.full(n, np.inf),
            boot_s=np.zeros(n),
            gps_lost=np.zeros(n, dtype=bool),
            failsafe_ekf=np.zeros(n, dtype=bool),
            prearm_fault=np.zeros(n, dtype=bool),
            prearm_texts=[()] * n,
            params=params,
            autopilot=np.asarray(autopilot, dtype=np.int16).copy(),
            armed_at=np.full(n, -np.inf),
            px4_mode=np.zeros(n, dtype=np.int64),
            px4_intended=np.zeros(n, dtype=np.int64),
            px4_after_disarm=np.zeros(n, dtype=np.int64),
            px4_takeoff_amsl=np.full(n, np.nan),
            px4_sp_last=np.full(n, -np.inf),
            px4_offboard_fallback=np.zeros(n, dtype=bool),
            px4_failsafe_at=np.full(n, np.inf),
            px4_failsafe_mode=np.zeros(n, dtype=np.int64),
        )

    def reboot(self, rows: np.ndarray, position_enu: np.ndarray, now: float) -> None:
        """Vehicles ``rows`` boot again at ``now`` (s), on the ground at ``position_enu``
        ((K, 3) m, ENU: the new origin and home): every row as :meth:`boot` makes it but
        what survives a reboot, the parameters, the battery's charge (the pack is the same;
        its drain factor is hardware) and what faults put there (:data:`KEPT_BY_REBOOT`)."""
        rows = np.asarray(rows, dtype=np.int64)
        fresh = VehicleStates.boot(
            np.asarray(position_enu, dtype=float).reshape(-1, 3),
            np.ones(rows.size, dtype=bool),
            {},
            current_a=0.0,
        )
        for f in fields(self):
            if f.name not in KEPT_BY_REBOOT:
                getattr(self, f.name)[rows] = getattr(fresh, f.name)
        self.boot_s[rows] = now

    @property
    def n(self) -> int:
        """The number of vehicles (rows)."""
        return self.mode.shape[0]

    def flying(self) -> np.ndarray:
        """(N,) bool: armed and not on the ground (taking off, in the air or landing)."""
        return self.armed & (self.landed_state != _ON_GROUND)

    def gps_ok(self) -> np.ndarray:
        """(N,) bool: the GPS has a 3D fix (not disabled by SIM_GPS_DISABLE, not lost)."""
        return (self.params["SIM_GPS_DISABLE"] == 0) & ~self.gps_lost
