"""Airframe parameters (paper Table 2) and cascade gains, loaded from TOML.

An airframe file lives in ``sitl/airframes/NAME.toml`` (or anywhere, by path). A
file may say ``extends = "other"`` to start from another airframe and override
some keys; ``f450-paper`` extends ``f450`` this way. Unknown keys are rejected
with their dotted name, so a typo never silently falls back to a default.

Frames: body FLU (x forward, y left, z up); world ENU (z up).
"""

from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

AIRFRAME_DIR = Path(__file__).with_name("airframes")
GRAVITY_M_S2 = 9.81
"""g, m/s^2 (the paper's gravity constant)."""


class AirframeError(ValueError):
    """An airframe file is missing, malformed or has an unknown or bad key."""


@dataclass(frozen=True)
class Body:
    mass_kg: float
    """m, kg."""
    arm_length_m: float
    """l, m: centre of mass to rotor axis."""
    inertia_kgm2: tuple[float, float, float]
    """(I_xx, I_yy, I_zz), kg m^2: the diagonal of the inertia tensor in FLU."""
    rotor_inertia_kgm2: float
    """J_r, kg m^2: one rotor with its motor bell."""


@dataclass(frozen=True)
class Rotors:
    thrust_coefficient: float
    """k_F, N/(rad/s)^2: thrust of one rotor F_i = k_F w_i^2."""
    moment_coefficient: float
    """k_M, N m/(rad/s)^2: reaction moment of one rotor M_i = k_M w_i^2."""
    speed_min_rad_s: float
    """w_min, rad/s: the saturation's lower bound."""
    speed_max_rad_s: float
    """w_max, rad/s: the saturation's upper bound."""
    time_constant_s: float
    """s: first-order motor, dw/dt = (w_des - w) / time_constant_s."""
    positions: tuple[tuple[float, float], ...]
    """Rotor axis positions (x, y) in the body FLU plane, in multiples of l."""
    spins: tuple[int, ...]
    """+1 where a rotor's reaction moment about body z is +k_M w^2, else -1."""


@dataclass(frozen=True)
class Gains:
    kp: float
    """Proportional gain, 1/s^2."""
    kd: float
    """Derivative gain, 1/s."""


@dataclass(frozen=True)
class Cascade:
    torque_form: str
    """"inertia": tau = I (u_pd - f) (well-posed); "paper": tau = (u + u_pd) I / l."""
    rate_feedforward: bool
    """Feed the analytic derivative of the angle setpoint into the rate term."""
    max_tilt_deg: float
    """deg: limit on the roll and pitch setpoints."""
    position: Gains
    """(x_d, y_d, v_d) -> horizontal acceleration demand (eqs. 39-40)."""
    altitude: Gains
    """(z_d, vz_d) -> vertical acceleration demand -> thrust (eqs. 28-29)."""
    attitude: Gains
    """(phi_d, theta_d) -> roll and pitch angular acceleration demand (eqs. 36-37)."""
    yaw: Gains
    """psi_d -> yaw angular acceleration demand (eq. 38)."""


@dataclass(frozen=True)
class Limits:
    speed_horizontal_m_s: float
    """m/s: the position stage's horizontal speed demand is clamped to this."""
    speed_up_m_s: float
    """m/s: the climb-rate demand is clamped to this."""
    speed_down_m_s: float
    """m/s: the descent-rate demand is clamped to this (a positive number)."""


@dataclass(frozen=True)
class Airframe:
    name: str
    """Short name, e.g. "f450"."""
    description: str
    """One line for people."""
    body: Body
    rotors: Rotors
    cascade: Cascade
    limits: Limits

    @property
    def hover_thrust_n(self) -> float:
        """N: total thrust that balances gravity."""
        return self.body.mass_kg * GRAVITY_M_S2

    @property
    def hover_speed_rad_s(self) -> float:
        """rad/s: rotor speed at hover, all rotors equal."""
        n = len(self.rotors.spins)
        return math.sqrt(self.hover_thrust_n / (n * self.rotors.thrust_coefficient))

    @functools.cached_property
    def inertia(self) -> np.ndarray:
        """(3,) kg m^2: diagonal inertia in body FLU (computed once: the physics reads it
        several times per step)."""
        return _frozen(np.asarray(self.body.inertia_kgm2, dtype=float))

    @functools.cached_property
    def allocation(self) -> np.ndarray:
        """(4, n) map from squared rotor speeds (rad/s)^2 to [F, tau_x, tau_y, tau_z].

        Derived from geometry: rotor i at r_i = l (x_i, y_i, 0) pushes k_F w_i^2
        along body z, so tau = r_i x F_i = l k_F w_i^2 (y_i, -x_i, 0), and its
        reaction moment adds spin_i k_M w_i^2 about z. For the paper's layout this
        is eq. 43's matrix times k_F.
        """
        arm = self.body.arm_length_m
        k_F = self.rotors.thrust_coefficient
        k_M = self.rotors.moment_coefficient
        pos = np.asarray(self.rotors.positions, dtype=float)
        spins = np.asarray(self.rotors.spins, dtype=float)
        return _frozen(
            np.vstack(
                [
                    k_F * np.ones(len(spins)),
                    k_F * arm * pos[:, 1],
                    -k_F * arm * pos[:, 0],
                    k_M * spins,
                ]
            )
        )

    @functools.cached_property
    def mixer(self) -> np.ndarray:
        """(n, 4) inverse of :attr:`allocation`: [F, tau] -> squared rotor speeds."""
        return _frozen(np.linalg.pinv(self.allocation))


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


_SECTIONS = {"body": Body, "rotors": Rotors, "cascade": Cascade, "limits": Limits}


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    """Build dataclass ``cls`` from ``data``, rejecting unknown and missing keys."""
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise AirframeError(f"{where}: unknown key '{where_key(where, unknown[0])}'")
    missing = sorted(set(names) - set(data))
    if missing:
        raise AirframeError(f"{where}: missing key '{where_key(where, missing[0])}'")
    kwargs: dict[str, Any] = {}
    for name, f in names.items():
        value = data[name]
        key = where_key(where, name)
        if f.type == "Gains":
            if not isinstance(value, dict):
                raise AirframeError(f"'{key}' must be a table with kp and kd")
            value = _build(Gains, value, key)
        elif f.type == "float":
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise AirframeError(f"'{key}' must be a number, not {value!r}")
            value = float(value)
        elif f.type == "bool":
            if not isinstance(value, bool):
                raise AirframeError(f"'{key}' must be true or false, not {value!r}")
        elif f.type == "str":
            if not isinstance(value, str):
                raise AirframeError(f"'{key}' must be a string, not {value!r}")
        elif f.type.startswith("tuple"):
            if not isinstance(value, list):
                raise AirframeError(f"'{key}' must be a list, not {value!r}")
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        kwargs[name] = value
    return cls(**kwargs)


def where_key(where: str, name: str) -> str:
    section = where.split(":", 1)[-1]
    return f"{section}.{name}" if section else name


def _read(name_or_path: str, seen: tuple[str, ...] = ()) -> tuple[dict[str, Any], str]:
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = AIRFRAME_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in AIRFRAME_DIR.glob("*.toml")))
        raise AirframeError(f"airframe '{name_or_path}' not found (known: {known})")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise AirframeError(f"{path}: {exc}") from None
    parent = data.pop("extends", None)
    if parent is not None:
        if parent in seen:
            raise AirframeError(f"{path}: 'extends' loops back to '{parent}'")
        base, _ = _read(parent, (*seen, parent))
        data = _merge(base, data)
    return data, str(path)


def load_airframe(name_or_path: str = "f450") -> Airframe:
    """Load an airframe by name (``f450``, ``f450-paper``) or by path to a TOML file."""
    data, path = _read(name_or_path)
    top = {"name", "description", *_SECTIONS}
    unknown = sorted(set(data) - top)
    if unknown:
        raise AirframeError(f"{path}: unknown key '{unknown[0]}'")
    kwargs: dict[str, Any] = {}
    for key in ("name", "description"):
        if not isinstance(data.get(key), str):
            raise AirframeError(f"{path}: '{key}' must be a string")
        kwargs[key] = data[key]
    for key, cls in _SECTIONS.items():
        if not isinstance(data.get(key), dict):
            raise AirframeError(f"{path}: missing table [{key}]")
        kwargs[key] = _build(cls, data[key], f"{path}:{key}")
    frame = Airframe(**kwargs)
    _validate(frame, path)
    return frame


def _validate(frame: Airframe, path: str) -> None:
    r = frame.rotors
    if len(r.positions) != len(r.spins) or any(len(p) != 2 for p in r.positions):
        raise AirframeError(f"{path}: rotors.positions must be (x, y) pairs, one per spin")
    if not 0.0 <= r.speed_min_rad_s < r.speed_max_rad_s:
        raise AirframeError(f"{path}: need 0 <= rotors.speed_min_rad_s < speed_max_rad_s")
    if r.time_constant_s <= 0.0 or frame.body.mass_kg <= 0.0:
        raise AirframeError(f"{path}: rotors.time_constant_s and body.mass_kg must be > 0")
    if frame.cascade.torque_form not in ("inertia", "paper"):
        raise AirframeError(f"{path}: cascade.torque_form must be 'inertia' or 'paper'")
    if not 0.0 < frame.cascade.max_tilt_deg < 90.0:
        raise AirframeError(f"{path}: cascade.max_tilt_deg must be in (0, 90)")
    if np.linalg.matrix_rank(frame.allocation) < 4:
        raise AirframeError(f"{path}: the rotor layout cannot produce independent F and torques")
