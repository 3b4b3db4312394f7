"""One vehicle, plain Python: the paper's equations written out, to check the batched code.

This module is not used by the simulator. It is the readable reference the
vectorised sitl.dynamics and sitl.autopilot are tested against
(tests/test_reference.py): the same physics step and the same cascade, one
vehicle at a time, scalars and the ``math`` module only, equation numbers of
the seed paper beside each line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl.params import GRAVITY_M_S2, Airframe


@dataclass
class Vehicle:
    """One quadrotor: world ENU position and velocity, body FLU rates, (w, x, y, z) attitude."""

    p: list[float]
    v: list[float]
    q: list[float]
    omega: list[float]
    rotors: list[float]
    """rad/s, motors 1-4 in the paper's order."""


@dataclass
class Target:
    p: list[float]
    """m, ENU."""
    v: list[float]
    """m/s, ENU."""
    yaw: float
    """rad."""
    p_valid: tuple[bool, bool, bool] = (True, True, True)


def euler(q: list[float]) -> tuple[float, float, float]:
    """Z-Y-X angles (phi, theta, psi) of the rotation matrix R^W of eq. 26."""
    w, x, y, z = q
    phi = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    theta = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    psi = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return phi, theta, psi


def wrench(rotors: list[float], fr: Airframe) -> tuple[float, float, float, float]:
    """Eqs. 23-25 for the paper's layout: F, tau_phi, tau_theta, tau_psi."""
    k_F, k_M, arm = fr.rotors.thrust_coefficient, fr.rotors.moment_coefficient, fr.body.arm_length_m
    F1, F2, F3, F4 = (k_F * w * w for w in rotors)
    M1, M2, M3, M4 = (k_M * w * w for w in rotors)
    return (
        F1 + F2 + F3 + F4,
        arm * (F2 - F4),  # eq. 23
        arm * (F3 - F1),  # eq. 24
        M1 - M2 + M3 - M4,  # eq. 25
    )


def gyro(omega: list[float], rotors: list[float], fr: Airframe) -> list[float]:
    """Drift f of eq. 22 with the rotor term: I^-1 (-Omega x I Omega - J_r w_r Omega x e3)."""
    Ixx, Iyy, Izz = fr.body.inertia_kgm2
    p, q, r = omega
    w_r = -rotors[0] + rotors[1] - rotors[2] + rotors[3]
    Jr = fr.body.rotor_inertia_kgm2
    return [
        (q * r * (Iyy - Izz) - Jr * w_r * q) / Ixx,
        (p * r * (Izz - Ixx) + Jr * w_r * p) / Iyy,
        (p * q * (Ixx - Iyy)) / Izz,
    ]


def cascade(veh: Vehicle, tgt: Target, fr: Airframe) -> list[float]:
    """Eqs. 28-43 for one vehicle -> rotor speed commands (rad/s)."""
    c, lim, g, m = fr.cascade, fr.limits, GRAVITY_M_S2, fr.body.mass_kg
    phi, theta, psi = euler(veh.q)
    p_, q_, r_ = veh.omega
    dphi = p_ + (math.sin(phi) * q_ + math.cos(phi) * r_) * math.tan(theta)
    dtheta = math.cos(phi) * q_ - math.sin(phi) * r_
    dpsi = (math.sin(phi) * q_ + math.cos(phi) * r_) / math.cos(theta)

    # Measured acceleration from thrust and attitude (eq. 21).
    F_now = wrench(veh.rotors, fr)[0]
    w, x, y, z = veh.q
    axis = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    acc = [F_now * axis[0] / m, F_now * axis[1] / m, F_now * axis[2] / m - g]

    # Position PD (eqs. 29, 39-40) as a clamped velocity demand.
    kp = (c.position.kp, c.position.kp, c.altitude.kp)
    kd = (c.position.kd, c.position.kd, c.altitude.kd)
    v_dem, dv_dem = [0.0] * 3, [0.0] * 3
    for i in range(3):
        e = tgt.p[i] - veh.p[i] if tgt.p_valid[i] else 0.0
        v_dem[i] = tgt.v[i] + kp[i] / kd[i] * e
        dv_dem[i] = kp[i] / kd[i] * (tgt.v[i] - veh.v[i]) if tgt.p_valid[i] else 0.0
    h = math.hypot(v_dem[0], v_dem[1])
    if h > lim.speed_horizontal_m_s:
        v_dem[0] *= lim.speed_horizontal_m_s / h
        v_dem[1] *= lim.speed_horizontal_m_s / h
        dv_dem[0] = dv_dem[1] = 0.0
    if v_dem[2] > lim.speed_up_m_s or v_dem[2] < -lim.speed_down_m_s:
        v_dem[2] = max(-lim.speed_down_m_s, min(lim.speed_up_m_s, v_dem[2]))
        dv_dem[2] = 0.0
    u = [kd[i] * (v_dem[i] - veh.v[i]) for i in range(3)]
    du = [kd[i] * (dv_dem[i] - acc[i]) for i in range(3)]

    # Altitude (eq. 28).
    cos_floor = math.cos(math.radians(c.max_tilt_deg))
    F = max(0.0, m * (g + u[2]) / max(math.cos(theta) * math.cos(phi), cos_floor))

    # Angle setpoints (eqs. 41-42), tilt limit and rate feed-forward.
    phi_d = (u[0] * math.sin(psi) - u[1] * math.cos(psi)) / g
    theta_d = (u[0] * math.cos(psi) + u[1] * math.sin(psi)) / g
    if c.rate_feedforward:
        dphi_d = (du[0] * math.sin(psi) - du[1] * math.cos(psi)) / g
        dtheta_d = (du[0] * math.cos(psi) + du[1] * math.sin(psi)) / g
    else:
        dphi_d = dtheta_d = 0.0
    limit = math.radians(c.max_tilt_deg)
    tilt = math.hypot(phi_d, theta_d)
    if tilt > limit:
        phi_d, theta_d = phi_d * limit / tilt, theta_d * limit / tilt
        dphi_d = dtheta_d = 0.0

    # Attitude PD (eqs. 36-38).
    def wrap(a: float) -> float:
        return (a + math.pi) % (2 * math.pi) - math.pi

    u_phi = c.attitude.kp * wrap(phi_d - phi) + c.attitude.kd * (dphi_d - dphi)
    u_theta = c.attitude.kp * wrap(theta_d - theta) + c.attitude.kd * (dtheta_d - dtheta)
    u_psi = c.yaw.kp * wrap(tgt.yaw - psi) + c.yaw.kd * (0.0 - dpsi)

    # Torques (eqs. 30-35).
    Ixx, Iyy, Izz = fr.body.inertia_kgm2
    if c.torque_form == "inertia":
        f = gyro(veh.omega, veh.rotors, fr)
        tau = (Ixx * (u_phi - f[0]), Iyy * (u_theta - f[1]), Izz * (u_psi - f[2]))
    else:
        Jr, arm = fr.body.rotor_inertia_kgm2, fr.body.arm_length_m
        w_r = -veh.rotors[0] + veh.rotors[1] - veh.rotors[2] + veh.rotors[3]
        up = dtheta * dpsi * (Iyy - Izz) / Ixx - dtheta * w_r * Jr / Ixx  # eq. 33
        ut = dphi * dpsi * (Izz - Ixx) / Iyy + dphi * w_r * Jr / Iyy  # eq. 34
        us = dphi * dtheta * (Ixx - Iyy) / Izz  # eq. 35
        tau = ((up + u_phi) * Ixx / arm, (ut + u_theta) * Iyy / arm, (us + u_psi) * Izz)

    # Mixer (eq. 43), solved by hand for the plus layout; saturate in rad/s.
    k_F, arm = fr.rotors.thrust_coefficient, fr.body.arm_length_m
    kappa = fr.rotors.moment_coefficient / k_F
    T_phi, T_theta, T_psi = tau[0] / arm, tau[1] / arm, tau[2] / kappa
    sq = [
        (F / 4 - T_theta / 2 + T_psi / 4) / k_F,
        (F / 4 + T_phi / 2 - T_psi / 4) / k_F,
        (F / 4 + T_theta / 2 + T_psi / 4) / k_F,
        (F / 4 - T_phi / 2 - T_psi / 4) / k_F,
    ]
    lo, hi = fr.rotors.speed_min_rad_s, fr.rotors.speed_max_rad_s
    return [min(hi, max(lo, math.sqrt(max(s, 0.0)))) for s in sq]


def qmul(a: list[float], b: list[float]) -> list[float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]


def step(veh: Vehicle, command: list[float], fr: Airframe, dt: float) -> bool:
    """Eqs. 21, 22, 27 over dt (semi-implicit Euler, exact motor lag); returns ground contact."""
    m, g = fr.body.mass_kg, GRAVITY_M_S2
    F, tx, ty, tz = wrench(veh.rotors, fr)
    w, x, y, z = veh.q
    axis = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    acc = [F * axis[0] / m, F * axis[1] / m, F * axis[2] / m - g]  # eq. 21
    f = gyro(veh.omega, veh.rotors, fr)
    Ixx, Iyy, Izz = fr.body.inertia_kgm2
    dom = [f[0] + tx / Ixx, f[1] + ty / Iyy, f[2] + tz / Izz]  # eq. 22
    veh.v = [veh.v[i] + acc[i] * dt for i in range(3)]
    veh.omega = [veh.omega[i] + dom[i] * dt for i in range(3)]
    veh.p = [veh.p[i] + veh.v[i] * dt for i in range(3)]
    rv = [o * dt for o in veh.omega]
    angle = math.sqrt(sum(r * r for r in rv))
    s = math.sin(angle / 2) / angle if angle > 0 else 0.5
    q = qmul(veh.q, [math.cos(angle / 2), rv[0] * s, rv[1] * s, rv[2] * s])
    norm = math.sqrt(sum(c * c for c in q))
    veh.q = [c / norm for c in q]
    decay = math.exp(-dt / fr.rotors.time_constant_s)  # eq. 27, exact over dt
    veh.rotors = [c + (r - c) * decay for r, c in zip(veh.rotors, command, strict=True)]
    if veh.p[2] <= 0.0:
        veh.p[2] = 0.0
        veh.v = [0.0, 0.0, 0.0]
        veh.omega = [0.0, 0.0, 0.0]
        w, x, y, z = veh.q
        psi = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        veh.q = [math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)]
        return True
    return False
