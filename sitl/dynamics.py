"""Rigid-body quadrotor dynamics (paper eqs. 21-27), vectorised over N vehicles.

Pure functions on arrays; nothing here holds state. Every vehicle is one row.

State layout, one row per vehicle, ``state`` is (N, 13):

    [0:3]   p      position of the centre of mass, world ENU, m
    [3:6]   v      velocity, world ENU, m/s
    [6:10]  q      attitude quaternion (w, x, y, z), rotates body FLU -> world ENU
    [10:13] omega  body angular rate, body FLU, rad/s

Rotor speeds are a separate (N, n_rotors) array in rad/s.

Integrator: semi-implicit (symplectic) Euler at a fixed step, with the motor's
first-order lag integrated exactly over the step and the attitude advanced by
the exponential map of the body rate. One derivative evaluation per step keeps
thousands of vehicles real-time at 400 Hz; the fastest mode is the 30 ms motor,
which the exact lag update integrates without a stability limit, and the next
(the attitude loop, about 3 rad/s) is resolved a hundredfold at dt = 2.5 ms.
"""

from __future__ import annotations

import numpy as np

try:
    from numpy._core.umath import clip as _clip
except ImportError:  # numpy < 2
    from numpy.core.umath import clip as _clip

from sitl.params import GRAVITY_M_S2, Airframe

P = slice(0, 3)
V = slice(3, 6)
Q = slice(6, 10)
W = slice(10, 13)
STATE_SIZE = 13


def initial_state(positions_enu: np.ndarray, yaw_rad: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) positions (m, ENU) and optional (N,) yaw (rad, from east, CCW) -> (N, 13) at rest."""
    positions_enu = np.atleast_2d(np.asarray(positions_enu, dtype=float))
    n = positions_enu.shape[0]
    yaw = np.zeros(n) if yaw_rad is None else np.asarray(yaw_rad, dtype=float)
    state = np.zeros((n, STATE_SIZE))
    state[:, P] = positions_enu
    state[:, 6] = np.cos(yaw / 2.0)
    state[:, 9] = np.sin(yaw / 2.0)
    return state


# The functions below write their columns into one output array rather than stacking
# them (np.stack / np.concatenate cost several arithmetic operations each on the arrays
# of a few vehicles) and call the ufunc behind np.clip (_clip) directly; the arithmetic,
# and so every bit of each result, is that of the equations in the docstrings.
_TWO_PI = 2.0 * np.pi
_SINC_EPS = np.finfo(np.float64).eps
"""np.sinc's stand-in for 0 (numpy 2: where(x, x, eps); numpy 1 used 1e-20: sin(y) / y is
1.0 for either)."""


def _rotor_constants(frame: Airframe) -> tuple[np.ndarray, np.ndarray]:
    """(allocation.T, spins as floats) of ``frame``, made once per airframe."""
    k = _ROTOR_CONSTANTS.get(id(frame))
    if k is None or k[0] is not frame:
        if len(_ROTOR_CONSTANTS) > 64:
            _ROTOR_CONSTANTS.clear()
        k = (frame, frame.allocation.T, np.asarray(frame.rotors.spins, dtype=float))
        _ROTOR_CONSTANTS[id(frame)] = k
    return k[1], k[2]


_ROTOR_CONSTANTS: dict[int, tuple[Airframe, np.ndarray, np.ndarray]] = {}


def thrust_axis(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternion -> (N, 3) body z axis in ENU: R_body_to_enu e3 (eq. 26, 3rd column).

    [2 (x z + w y), 2 (y z - w x), 1 - 2 (x^2 + y^2)].
    """
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty((q.shape[0], 3))
    np.add(x * z, w * y, out=out[:, 0])
    np.subtract(y * z, w * x, out=out[:, 1])
    out[:, :2] *= 2.0
    np.subtract(1.0, 2.0 * (x * x + y * y), out=out[:, 2])
    return out


def euler_zyx(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternion -> (N, 3) Z-Y-X Euler angles (roll phi, pitch theta, yaw psi), rad.

    roll = atan2(2 (w x + y z), 1 - 2 (x^2 + y^2)), pitch = asin(2 (w y - z x)) (the
    argument clipped to [-1, 1]), yaw = atan2(2 (w z + x y), 1 - 2 (y^2 + z^2)).
    """
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty((q.shape[0], 3))
    np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y), out=out[:, 0])
    np.arcsin(_clip(2.0 * (w * y - z * x), -1.0, 1.0), out=out[:, 1])
    np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z), out=out[:, 2])
    return out


def euler_rates(euler: np.ndarray, omega_body: np.ndarray) -> np.ndarray:
    """(N, 3) angles and (N, 3) body rates (rad/s) -> (N, 3) Euler angle rates (rad/s).

    [p + (sin phi q + cos phi r) tan theta, cos phi q - sin phi r,
    (sin phi q + cos phi r) / cos theta].
    """
    sr, cr = np.sin(euler[:, 0]), np.cos(euler[:, 0])
    cp = np.cos(euler[:, 1])
    tp = np.tan(euler[:, 1])
    p, q, r = omega_body[:, 0], omega_body[:, 1], omega_body[:, 2]
    m = sr * q + cr * r
    out = np.empty((euler.shape[0], 3))
    np.add(p, m * tp, out=out[:, 0])
    np.subtract(cr * q, sr * r, out=out[:, 1])
    np.divide(m, cp, out=out[:, 2])
    return out


def rotor_wrench(rotor_speed: np.ndarray, frame: Airframe) -> np.ndarray:
    """(N, n) rotor speeds (rad/s) -> (N, 4) [F (N), tau_xyz (N m, body)], eqs. 23-25."""
    return (rotor_speed * rotor_speed) @ _rotor_constants(frame)[0]


def rotor_gyro_speed(rotor_speed: np.ndarray, frame: Airframe) -> np.ndarray:
    """(N, n) rotor speeds -> (N,) w_r = -w1 + w2 - w3 + w4 (rad/s), the paper's signed sum."""
    return -(rotor_speed @ _rotor_constants(frame)[1])


def gyroscopic_acceleration(
    omega_body: np.ndarray, rotor_gyro: np.ndarray, frame: Airframe
) -> np.ndarray:
    """Body angular acceleration with zero input torque (rad/s^2), the drift f of eq. 22.

    I omega_dot = -omega x I omega - J_r w_r (omega x e3) + tau, so with tau = 0
    f = I^-1 (-omega x I omega - J_r w_r (q, -p, 0)).
    """
    inertia = frame.inertia
    Iw = omega_body * inertia
    p, q, r = omega_body[:, 0], omega_body[:, 1], omega_body[:, 2]
    Jr_wr = frame.body.rotor_inertia_kgm2 * rotor_gyro
    fx = -(q * Iw[:, 2] - r * Iw[:, 1]) - Jr_wr * q
    fy = -(r * Iw[:, 0] - p * Iw[:, 2]) + Jr_wr * p
    fz = -(p * Iw[:, 1] - q * Iw[:, 0])
    out = np.empty((omega_body.shape[0], 3))
    np.divide(fx, inertia[0], out=out[:, 0])
    np.divide(fy, inertia[1], out=out[:, 1])
    np.divide(fz, inertia[2], out=out[:, 2])
    return out


def accelerations(
    state: np.ndarray,
    rotor_speed: np.ndarray,
    frame: Airframe,
    external_force_enu: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. 21-22: -> (N, 3) linear acceleration (m/s^2, ENU), (N, 3) angular (rad/s^2, body)."""
    wrench = rotor_wrench(rotor_speed, frame)
    q = state[:, Q]
    force = wrench[:, :1] * thrust_axis(q)
    if external_force_enu is not None:
        force = force + external_force_enu
    lin = force / frame.body.mass_kg
    lin[:, 2] -= GRAVITY_M_S2
    omega = state[:, W]
    ang = gyroscopic_acceleration(omega, rotor_gyro_speed(rotor_speed, frame), frame)
    ang = ang + wrench[:, 1:] / frame.inertia
    return lin, ang


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (N, 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    out = np.empty((a.shape[0], 4))
    np.subtract(aw * bw - ax * bx - ay * by, az * bz, out=out[:, 0])
    np.subtract(aw * bx + ax * bw + ay * bz, az * by, out=out[:, 1])
    np.add(aw * by - ax * bz + ay * bw, az * bx, out=out[:, 2])
    np.add(aw * bz + ax * by - ay * bx, az * bw, out=out[:, 3])
    return out


def quat_exp(rotation_vector: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors (rad) -> (N, 4) unit quaternions."""
    angle = np.sqrt(np.einsum("ij,ij->i", rotation_vector, rotation_vector))
    out = np.empty((angle.shape[0], 4))
    np.cos(angle / 2.0, out=out[:, 0])
    np.multiply(rotation_vector, _half_sinc(angle)[:, None], out=out[:, 1:])
    return out


def _half_sinc(angle: np.ndarray) -> np.ndarray:
    """sin(angle / 2) / angle, finite at angle = 0: 0.5 np.sinc(angle / 2 pi), whose
    arithmetic (numpy 2: y = pi x, y = where(y, y, eps), sin(y) / y) it repeats inline."""
    y = angle / _TWO_PI
    y *= np.pi
    y = np.where(y, y, _SINC_EPS)
    s = np.sin(y)
    s /= y
    s *= 0.5
    return s


def normalize_quat(q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(N, 4) -> (N, 4) unit quaternions: q / np.linalg.norm(q, axis=1, keepdims=True),
    with norm's own arithmetic (sqrt of add.reduce of q * q along the row)."""
    norm = np.sqrt(np.add.reduce(q * q, axis=1, keepdims=True))
    return np.divide(q, norm, out=out)


def motor_step(
    rotor_speed: np.ndarray, rotor_command: np.ndarray, frame: Airframe, dt: float
) -> np.ndarray:
    """Eq. 27 integrated exactly over dt with the command held: first-order lag (rad/s)."""
    decay = np.exp(-dt / frame.rotors.time_constant_s)
    return rotor_command + (rotor_speed - rotor_command) * decay


def level_attitude(q: np.ndarray) -> np.ndarray:
    """(N, 4) -> (N, 4): the same heading with zero roll and pitch (a vehicle resting flat)."""
    yaw = np.arctan2(
        2.0 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1.0 - 2.0 * (q[:, 2] ** 2 + q[:, 3] ** 2)
    )
    out = np.zeros_like(q)
    out[:, 0] = np.cos(yaw / 2.0)
    out[:, 3] = np.sin(yaw / 2.0)
    return out


def step(
    state: np.ndarray,
    rotor_speed: np.ndarray,
    rotor_command: np.ndarray,
    frame: Airframe,
    dt: float,
    external_force_enu: np.ndarray | None = None,
    ground_z_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance every vehicle by dt seconds.

    In: (N, 13) state, (N, n) rotor speeds (rad/s), (N, n) rotor commands (rad/s, held
    over the step), optional (N, 3) external force (N, ENU, e.g. wind drag).
    Out: the new state, the new rotor speeds, and an (N,) bool: in contact with the
    ground plane z = ground_z_m. A vehicle whose thrust cannot lift it rests on the
    ground: flat, at rest, never below it (perfectly inelastic contact, no bounce).
    """
    lin, ang = accelerations(state, rotor_speed, frame, external_force_enu)
    new = np.empty_like(state)
    np.add(state[:, V], lin * dt, out=new[:, V])
    np.add(state[:, W], ang * dt, out=new[:, W])
    np.add(state[:, P], new[:, V] * dt, out=new[:, P])
    q = quat_multiply(state[:, Q], quat_exp(new[:, W] * dt))
    normalize_quat(q, out=new[:, Q])

    contact = new[:, 2] <= ground_z_m
    if np.count_nonzero(contact):
        rows = np.flatnonzero(contact)
        new[rows, 2] = ground_z_m
        new[rows, 3:6] = 0.0
        new[rows, 10:13] = 0.0
        new[rows, 6:10] = level_attitude(new[rows, 6:10])
    return new, motor_step(rotor_speed, rotor_command, frame, dt), contact
