"""The on-board cascade (paper eqs. 28-43), vectorised over N vehicles.

Outermost first; each stage is one function, named for what goes in and what
comes out:

    position_to_acceleration   (p_d, v_d) - (p, v)  -> acceleration demand a_d    eqs. 29, 39-40
    acceleration_to_thrust     a_d,z and attitude   -> total thrust F             eq. 28
    acceleration_to_attitude   a_d,xy and yaw       -> angle setpoint (+ rate)    eqs. 41-42
    attitude_to_acceleration   angle error          -> angular accel. demand u_pd eqs. 36-38
    acceleration_to_torque     u_pd                 -> body torque tau            eqs. 30-35
    wrench_to_rotor_speed      (F, tau)             -> rotor speed command        eq. 43

:func:`run_cascade` chains them. The cascade is made well-posed as
docs/deviations.md describes (D2 torque form, D4 rate feed-forward and tilt
limit, D5 speed limits); ``f450-paper`` selects the printed forms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sitl import dynamics
from sitl.dynamics import _clip
from sitl.params import GRAVITY_M_S2, Airframe


@dataclass
class Setpoints:
    """What the cascade is asked to track, one row per vehicle."""

    position_enu: np.ndarray
    """(N, 3) m, world ENU."""
    velocity_enu: np.ndarray
    """(N, 3) m/s, world ENU: feed-forward (or the whole target when position_valid is False)."""
    yaw_rad: np.ndarray
    """(N,) rad, from east, counter-clockwise."""
    position_valid: np.ndarray
    """(N, 3) bool: axes whose position error is used; False tracks velocity alone."""

    @classmethod
    def hold(cls, state: np.ndarray) -> Setpoints:
        """Hold where each vehicle is now, at its current heading."""
        n = state.shape[0]
        return cls(
            position_enu=state[:, dynamics.P].copy(),
            velocity_enu=np.zeros((n, 3)),
            yaw_rad=dynamics.euler_zyx(state[:, dynamics.Q])[:, 2],
            position_valid=np.ones((n, 3), dtype=bool),
        )


@dataclass(frozen=True)
class CascadeConstants:
    """The numbers of one airframe's cascade as the stages use them, made once per airframe
    (:func:`cascade_constants`) instead of once per stage and step."""

    position_kp: np.ndarray
    """(3,) 1/s^2: [kp, kp, kp_altitude] of the position stage."""
    position_kd: np.ndarray
    """(3,) 1/s: [kd, kd, kd_altitude]."""
    position_kp_over_kd: np.ndarray
    """(3,) 1/s: position_kp / position_kd."""
    attitude_kp: np.ndarray
    """(3,) 1/s^2: [kp, kp, kp_yaw] of the attitude stage."""
    attitude_kd: np.ndarray
    """(3,) 1/s: [kd, kd, kd_yaw]."""
    tilt_limit_rad: np.floating
    """rad: max_tilt_deg."""
    tilt_floor: np.floating
    """cos(max_tilt_deg): the floor of cos(theta) cos(phi) in eq. 28."""


def cascade_constants(frame: Airframe) -> CascadeConstants:
    """``frame``'s :class:`CascadeConstants` (kept for the airframes last asked for)."""
    k = _CONSTANTS.get(id(frame))
    if k is not None and k[0] is frame:
        return k[1]
    c = frame.cascade
    kp = np.array([c.position.kp, c.position.kp, c.altitude.kp])
    kd = np.array([c.position.kd, c.position.kd, c.altitude.kd])
    tilt = np.radians(c.max_tilt_deg)
    out = CascadeConstants(
        position_kp=kp,
        position_kd=kd,
        position_kp_over_kd=kp / kd,
        attitude_kp=np.array([c.attitude.kp, c.attitude.kp, c.yaw.kp]),
        attitude_kd=np.array([c.attitude.kd, c.attitude.kd, c.yaw.kd]),
        tilt_limit_rad=tilt,
        tilt_floor=np.cos(tilt),
    )
    for a in (out.position_kp, out.position_kd, out.position_kp_over_kd):
        a.setflags(write=False)
    out.attitude_kp.setflags(write=False)
    out.attitude_kd.setflags(write=False)
    if len(_CONSTANTS) > 64:
        _CONSTANTS.clear()
    _CONSTANTS[id(frame)] = (frame, out)
    return out


_CONSTANTS: dict[int, tuple[Airframe, CascadeConstants]] = {}


def position_to_acceleration(
    position: np.ndarray,
    velocity: np.ndarray,
    acceleration: np.ndarray,
    sp: Setpoints,
    frame: Airframe,
) -> tuple[np.ndarray, np.ndarray]:
    """Position PD (eqs. 29, 39-40) -> (N, 3) acceleration demand and its time derivative.

    Written as a velocity demand v_dem = v_d + (kp/kd) e, clamped to the speed
    limits, then a_d = kd (v_dem - v): exactly kp e + kd (v_d - v) while the
    clamp is inactive (deviation D5). The derivative (m/s^3) is analytic, with
    the setpoint held: d/dt a_d = kp (v_d - v) - kd a on free axes, -kd a where
    the speed demand is clamped. ``acceleration`` is the measured (N, 3) m/s^2.
    """
    k = cascade_constants(frame)
    kd, kp_kd = k.position_kd, k.position_kp_over_kd
    err = np.where(sp.position_valid, sp.position_enu - position, 0.0)
    v_dem = sp.velocity_enu + kp_kd * err
    dv_dem = np.where(sp.position_valid, kp_kd * (sp.velocity_enu - velocity), 0.0)

    lim = frame.limits
    h = np.hypot(v_dem[:, 0], v_dem[:, 1])
    over_h = h > lim.speed_horizontal_m_s
    if over_h.any():
        scale = lim.speed_horizontal_m_s / h[over_h]
        v_dem[over_h, :2] *= scale[:, None]
        dv_dem[over_h, :2] = 0.0
    over_z = (v_dem[:, 2] > lim.speed_up_m_s) | (v_dem[:, 2] < -lim.speed_down_m_s)
    _clip(v_dem[:, 2], -lim.speed_down_m_s, lim.speed_up_m_s, out=v_dem[:, 2])
    dv_dem[over_z, 2] = 0.0

    a_d = kd * (v_dem - velocity)
    da_d = kd * (dv_dem - acceleration)
    return a_d, da_d


def acceleration_to_thrust(a_z: np.ndarray, euler: np.ndarray, frame: Airframe) -> np.ndarray:
    """Eq. 28: (N,) vertical acceleration demand (m/s^2) and attitude -> (N,) thrust F (N).

    F = m (g + a_z) / (cos theta cos phi); the cosine product is kept above the
    cosine of the tilt limit so the division stays bounded, and F >= 0.
    """
    tilt = np.cos(euler[:, 0]) * np.cos(euler[:, 1])
    floor = cascade_constants(frame).tilt_floor
    F = frame.body.mass_kg * (GRAVITY_M_S2 + a_z) / np.maximum(tilt, floor)
    return np.maximum(F, 0.0)


def acceleration_to_attitude(
    a_xy: np.ndarray, da_xy: np.ndarray, yaw: np.ndarray, frame: Airframe
) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. 41-42: (N, 2) horizontal acceleration demand -> (N, 2) (phi_d, theta_d) and rates.

    phi_d = (a_x sin psi - a_y cos psi) / g, theta_d = (a_x cos psi + a_y sin psi) / g.
    The tilt sqrt(phi_d^2 + theta_d^2) is limited to max_tilt_deg by scaling both
    (direction kept). The rate is the analytic derivative with the yaw held
    (rad/s); zero where the limit is active or rate_feedforward is off (D4).
    """
    s, c = np.sin(yaw), np.cos(yaw)
    ax, ay = a_xy[:, 0], a_xy[:, 1]
    angles = np.empty((yaw.shape[0], 2))
    np.subtract(ax * s, ay * c, out=angles[:, 0])
    np.add(ax * c, ay * s, out=angles[:, 1])
    angles /= GRAVITY_M_S2
    rates = np.zeros_like(angles)
    if frame.cascade.rate_feedforward:
        dax, day = da_xy[:, 0], da_xy[:, 1]
        np.subtract(dax * s, day * c, out=rates[:, 0])
        np.add(dax * c, day * s, out=rates[:, 1])
        rates /= GRAVITY_M_S2
    limit = cascade_constants(frame).tilt_limit_rad
    tilt = np.hypot(angles[:, 0], angles[:, 1])
    over = tilt > limit
    if over.any():
        angles[over] *= (limit / tilt[over])[:, None]
        rates[over] = 0.0
    return angles, rates


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def attitude_to_acceleration(
    euler: np.ndarray,
    euler_rate: np.ndarray,
    euler_d: np.ndarray,
    euler_rate_d: np.ndarray,
    frame: Airframe,
) -> np.ndarray:
    """Eqs. 36-38: angle and rate errors -> (N, 3) angular acceleration demand u_pd (rad/s^2)."""
    k = cascade_constants(frame)
    err = wrap_angle(euler_d - euler)
    return k.attitude_kp * err + k.attitude_kd * (euler_rate_d - euler_rate)


def acceleration_to_torque(
    u_pd: np.ndarray,
    omega_body: np.ndarray,
    euler_rate: np.ndarray,
    rotor_speed: np.ndarray,
    frame: Airframe,
) -> np.ndarray:
    """Eqs. 30-35: (N, 3) angular acceleration demand -> (N, 3) body torque tau (N m).

    "inertia" (default, D2): tau = I (u_pd - f) with f the gyroscopic drift of
    eq. 22, so omega_dot = u_pd exactly. "paper": tau = (u + u_pd) I / l for roll
    and pitch and (u + u_pd) I_zz for yaw, with u from eqs. 33-35.
    """
    inertia = frame.inertia
    w_r = dynamics.rotor_gyro_speed(rotor_speed, frame)
    if frame.cascade.torque_form == "inertia":
        drift = dynamics.gyroscopic_acceleration(omega_body, w_r, frame)
        return inertia * (u_pd - drift)
    Ixx, Iyy, Izz = inertia
    Jr = frame.body.rotor_inertia_kgm2
    dphi, dtheta, dpsi = euler_rate[:, 0], euler_rate[:, 1], euler_rate[:, 2]
    u = np.empty((u_pd.shape[0], 3))
    np.subtract(dtheta * dpsi * (Iyy - Izz) / Ixx, dtheta * w_r * Jr / Ixx, out=u[:, 0])
    np.add(dphi * dpsi * (Izz - Ixx) / Iyy, dphi * w_r * Jr / Iyy, out=u[:, 1])
    np.divide(dphi * dtheta * (Ixx - Iyy), Izz, out=u[:, 2])
    scale = np.array([Ixx / frame.body.arm_length_m, Iyy / frame.body.arm_length_m, Izz])
    return (u + u_pd) * scale


def wrench_to_rotor_speed(thrust: np.ndarray, torque: np.ndarray, frame: Airframe) -> np.ndarray:
    """Eq. 43 with the mixer derived from geometry: (N,) F and (N, 3) tau -> (N, n) rad/s.

    Squared speeds below zero become zero; the speed is then saturated in rad/s to
    [w_min, w_max] (deviation D6: the paper saturates the square).
    """
    wrench = np.empty((thrust.shape[0], 4))
    wrench[:, 0] = thrust
    wrench[:, 1:] = torque
    w2 = wrench @ frame.mixer.T
    r = frame.rotors
    return _clip(np.sqrt(np.maximum(w2, 0.0)), r.speed_min_rad_s, r.speed_max_rad_s)


def measured_acceleration(
    state: np.ndarray, rotor_speed: np.ndarray, frame: Airframe
) -> np.ndarray:
    """(N, 3) m/s^2, ENU: the acceleration that thrust and attitude alone would give."""
    wrench = dynamics.rotor_wrench(rotor_speed, frame)
    a = wrench[:, :1] * dynamics.thrust_axis(state[:, dynamics.Q]) / frame.body.mass_kg
    a[:, 2] -= GRAVITY_M_S2
    return a


def attitude_to_rotor_speed(
    state: np.ndarray,
    rotor_speed: np.ndarray,
    euler: np.ndarray,
    euler_rate: np.ndarray,
    euler_d: np.ndarray,
    euler_rate_d: np.ndarray,
    thrust: np.ndarray,
    frame: Airframe,
) -> np.ndarray:
    """The inner loop: angle setpoint (+ rates) and thrust F -> (N, n) rotor command (rad/s)."""
    omega = state[:, dynamics.W]
    u_pd = attitude_to_acceleration(euler, euler_rate, euler_d, euler_rate_d, frame)
    torque = acceleration_to_torque(u_pd, omega, euler_rate, rotor_speed, frame)
    return wrench_to_rotor_speed(thrust, torque, frame)


def run_cascade(
    state: np.ndarray,
    rotor_speed: np.ndarray,
    sp: Setpoints,
    frame: Airframe,
    acceleration_enu: np.ndarray | None = None,
) -> np.ndarray:
    """The whole cascade: (N, 13) state, (N, n) rotor speeds, setpoints -> (N, n) rotor command.

    ``acceleration_enu`` (N, 3) m/s^2 is what the IMU measures (the World passes
    the kinematic acceleration of the last step, wind included); without it the
    cascade infers it from thrust and attitude.
    """
    euler = dynamics.euler_zyx(state[:, dynamics.Q])
    rate = dynamics.euler_rates(euler, state[:, dynamics.W])
    accel = acceleration_enu
    if accel is None:
        accel = measured_acceleration(state, rotor_speed, frame)
    a_d, da_d = position_to_acceleration(
        state[:, dynamics.P], state[:, dynamics.V], accel, sp, frame
    )
    thrust = acceleration_to_thrust(a_d[:, 2], euler, frame)
    angles_d, rates_d = acceleration_to_attitude(a_d[:, :2], da_d[:, :2], euler[:, 2], frame)
    euler_d = np.empty((state.shape[0], 3))
    euler_d[:, :2] = angles_d
    euler_d[:, 2] = sp.yaw_rad
    rate_d = np.zeros((state.shape[0], 3))
    rate_d[:, :2] = rates_d
    return attitude_to_rotor_speed(state, rotor_speed, euler, rate, euler_d, rate_d, thrust, frame)
