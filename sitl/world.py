"""The simulated world: every vehicle's state in one array, and the physics step.

:class:`World` owns simulated time. Each :meth:`World.step` runs, for all N
vehicles at once, the on-board cascade (sitl.autopilot), the motors and rigid
body (sitl.dynamics), the optional wind, and the land detector. There is no
Python loop over vehicles anywhere in the step.

Per vehicle, the motors are in one of three states (:class:`Motors`): OFF
(disarmed: rotors commanded to zero), IDLE (armed on the ground: rotors at idle
speed, no lift), ACTIVE (the cascade tracks the setpoints).
"""

from __future__ import annotations

import enum

import numpy as np

from sitl import autopilot, dynamics
from sitl.environment import GpsNoise, GpsReceiver, Wind, WindField
from sitl.params import Airframe

DEFAULT_PHYSICS_RATE_HZ = 400.0
IDLE_FRACTION_OF_HOVER = 0.3
"""Armed on the ground, rotors spin at this fraction of hover speed (lift ~9 % of weight)."""
LAND_DETECT_S = 1.0
"""s: how long the land condition must hold before a vehicle counts as landed."""
LAND_MAX_SPEED_M_S = 0.5
LAND_MAX_THRUST_FRACTION = 0.8
"""Land condition: speed below this and thrust command below this fraction of hover."""


class Motors(enum.IntEnum):
    """What a vehicle's rotors are doing."""

    OFF = 0
    IDLE = 1
    ACTIVE = 2


class World:
    """N vehicles of one airframe on a flat ground at z = 0, in a local ENU frame (m)."""

    def __init__(
        self,
        frame: Airframe,
        positions_enu: np.ndarray,
        yaw_rad: np.ndarray | None = None,
        *,
        rng: np.random.Generator | None = None,
        physics_rate_hz: float = DEFAULT_PHYSICS_RATE_HZ,
        wind: Wind | None = None,
        gps: GpsNoise | None = None,
    ) -> None:
        if physics_rate_hz < 400.0:
            raise ValueError(f"physics rate {physics_rate_hz} Hz is below the 400 Hz minimum")
        self.frame = frame
        self.dt = 1.0 / physics_rate_hz
        """s: the fixed physics step."""
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.state = dynamics.initial_state(positions_enu, yaw_rad)
        """(N, 13): see sitl.dynamics for the layout."""
        self.n = self.state.shape[0]
        start_z = self.state[:, 2]
        hover = frame.hover_speed_rad_s
        airborne = start_z > 0.0
        self.rotor_speed = np.where(airborne[:, None], hover, 0.0) * np.ones((self.n, 4))
        """(N, n_rotors) rad/s."""
        self.rotor_command = self.rotor_speed.copy()
        """(N, n_rotors) rad/s: what the last step asked of the motors."""
        self.motors = np.where(airborne, Motors.ACTIVE, Motors.OFF).astype(np.int8)
        """(N,) Motors value of each vehicle."""
        self.setpoints = autopilot.Setpoints.hold(self.state)
        self.on_ground = ~airborne
        """(N,) bool: physically resting on the ground (truth, not an estimate)."""
        self.landed_timer_s = np.where(airborne, 0.0, LAND_DETECT_S)
        self.acceleration_enu = np.zeros((self.n, 3))
        """(N, 3) m/s^2, ENU: kinematic acceleration over the last step (what the IMU gives)."""
        self.time_s = 0.0
        """s: simulated time since the world began."""
        self.steps = 0
        self.wind = WindField(wind, self.n, self.rng) if wind is not None else None
        self.gps = GpsReceiver(gps, self.n, self.rng) if gps is not None else None
        self._idle_speed = IDLE_FRACTION_OF_HOVER * hover

    # ---- read-outs ------------------------------------------------------------------
    @property
    def position_enu(self) -> np.ndarray:
        """(N, 3) m, ENU (a view)."""
        return self.state[:, dynamics.P]

    @property
    def velocity_enu(self) -> np.ndarray:
        """(N, 3) m/s, ENU (a view)."""
        return self.state[:, dynamics.V]

    @property
    def euler(self) -> np.ndarray:
        """(N, 3) rad: roll, pitch, yaw (yaw from east, counter-clockwise)."""
        return dynamics.euler_zyx(self.state[:, dynamics.Q])

    @property
    def landed(self) -> np.ndarray:
        """(N,) bool: the on-board land detector's verdict."""
        return self.landed_timer_s >= LAND_DETECT_S

    def thrust_n(self) -> np.ndarray:
        """(N,) N: total rotor thrust now."""
        return dynamics.rotor_wrench(self.rotor_speed, self.frame)[:, 0]

    def gps_fix(self, dt_since_last_s: float) -> tuple[np.ndarray, np.ndarray]:
        """A GPS fix for every vehicle: (N, 3) position (m), (N, 3) velocity (m/s), ENU."""
        pos, vel = self.position_enu.copy(), self.velocity_enu.copy()
        if self.gps is None:
            return pos, vel
        return self.gps.fix(pos, vel, dt_since_last_s)

    # ---- the step -------------------------------------------------------------------
    def step(self, steps: int = 1) -> None:
        """Advance the world by ``steps`` physics steps of :attr:`dt` seconds."""
        frame = self.frame
        for _ in range(steps):
            command = autopilot.run_cascade(
                self.state, self.rotor_speed, self.setpoints, frame, self.acceleration_enu
            )
            command[self.motors == Motors.IDLE] = self._idle_speed
            command[self.motors == Motors.OFF] = 0.0
            force = self.wind.force(self.velocity_enu, self.dt) if self.wind else None
            velocity_before = self.state[:, dynamics.V]
            self.state, self.rotor_speed, self.on_ground = dynamics.step(
                self.state, self.rotor_speed, command, frame, self.dt, force
            )
            self.acceleration_enu = (self.state[:, dynamics.V] - velocity_before) / self.dt
            self.rotor_command = command
            self._detect_landing(command)
            self.steps += 1
        self.time_s = self.steps * self.dt

    def _detect_landing(self, command: np.ndarray) -> None:
        """The on-board land detector: slow and low thrust for LAND_DETECT_S seconds."""
        thrust_cmd = (command * command).sum(axis=1) * self.frame.rotors.thrust_coefficient
        speed = np.linalg.norm(self.velocity_enu, axis=1)
        calm = (speed < LAND_MAX_SPEED_M_S) & (
            thrust_cmd < LAND_MAX_THRUST_FRACTION * self.frame.hover_thrust_n
        )
        self.landed_timer_s = np.where(calm, self.landed_timer_s + self.dt, 0.0)
