"""The simulated world: every vehicle's state in one array, and the physics step.

:class:`World` owns simulated time. Each :meth:`World.step` runs, for all N
vehicles at once, the on-board cascade (sitl.autopilot), the motors and rigid
body (sitl.dynamics), the optional wind, and the land detector. There is no
Python loop over vehicles anywhere in the step.

Per vehicle, the motors are in one of three states (:class:`Motors`): OFF
(disarmed: rotors commanded to zero), IDLE (armed on the ground: rotors at idle
speed, no lift), ACTIVE (the cascade tracks the setpoints).

Every vehicle has the same rigid body and rotors (:attr:`World.frame`), but a
group of vehicles may run the cascade with other gains, tilt limit and speed
limits (:meth:`World.set_cascade_frame`), as a parameter change on one vehicle
asks; the step still runs the cascade in one batch, each vehicle with its own
gains and limits (once per group if the groups differ in torque form or rate
feed-forward). A world in
which every vehicle is disarmed and at rest on the ground (and there is no wind)
skips the arithmetic: nothing can move, so only time and the land detector's
timer advance, exactly as the full step would leave them.

The step itself (:class:`_Step`) is sitl.autopilot.run_cascade followed by
sitl.dynamics.step with the same floating-point operations on the same numbers, so
the same bits (tests/test_sitl_vehicle.py checks it; bench/sitl_step.py --check
compares whole flights with an older tree), in fewer numpy calls on contiguous rows
of the transposed state held in buffers made once: with few vehicles a step costs
its number of numpy calls, with many the memory its operations sweep. What the
cascade and the rigid body both need (the gyroscopic drift, the thrust axis, which
shares a term with the roll angle) is worked out once.
"""

from __future__ import annotations

import enum

import numpy as np

try:
    from numpy._core.multiarray import c_einsum
except ImportError:  # numpy < 2
    from numpy.core.multiarray import c_einsum

from sitl import autopilot, dynamics
from sitl.dynamics import _clip
from sitl.environment import GpsNoise, GpsReceiver, Wind, WindField
from sitl.params import GRAVITY_M_S2, Airframe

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


_OFF, _IDLE = int(Motors.OFF), int(Motors.IDLE)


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
        self._thrust_coefficient = frame.rotors.thrust_coefficient
        self._land_max_thrust_n = LAND_MAX_THRUST_FRACTION * frame.hover_thrust_n
        self._cascade_frames: list[Airframe] = [frame]
        """The cascades in use; index 0 is :attr:`frame`."""
        self._cascade_index = np.zeros(self.n, dtype=np.int32)
        """(N,) index into _cascade_frames of the cascade each vehicle runs."""
        self._cascade_groups: list[tuple[Airframe, np.ndarray]] | None = None
        """None while every vehicle runs frame's cascade, else (cached frame, rows) per group."""
        self._stepper: _Step | None = None
        """The step's buffers and constants, made at the first step."""
        self.failed_rotors: np.ndarray | None = None
        """(N, n_rotors) bool: rotors that produce no thrust whatever they are commanded (a
        ``motor`` fault, :mod:`sitl.faults`); None: all work."""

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

    def cascade_frame(self, i: int) -> Airframe:
        """The airframe whose cascade gains and limits vehicle ``i`` runs."""
        return self._cascade_frames[int(self._cascade_index[i])]

    def set_cascade_frame(self, rows: np.ndarray | list[int] | int, frame: Airframe) -> None:
        """Vehicles ``rows`` run the cascade (gains, tilt and speed limits) of ``frame``.

        The rigid body and rotors stay :attr:`frame`'s: ``frame`` must have the same
        ``body`` and ``rotors`` sections, so only its ``cascade`` and ``limits`` matter.
        """
        if frame.body != self.frame.body or frame.rotors != self.frame.rotors:
            raise ValueError("a cascade frame must keep the world's body and rotors")
        known = self._cascade_frames
        if frame in known:
            k = known.index(frame)
        else:
            self._cascade_frames.append(frame)
            k = len(self._cascade_frames) - 1
        self._cascade_index[np.atleast_1d(np.asarray(rows, dtype=np.int64))] = k
        used = np.unique(self._cascade_index)
        if used.size == 1 and used[0] == 0:
            self._cascade_groups = None
        else:
            self._cascade_groups = [
                (self._cascade_frames[int(g)], np.flatnonzero(self._cascade_index == g))
                for g in used
            ]

    def thrust_n(self) -> np.ndarray:
        """(N,) N: total rotor thrust now."""
        return dynamics.rotor_wrench(self.rotor_speed, self.frame)[:, 0]

    def gps_fix(self, dt_since_last_s: float) -> tuple[np.ndarray, np.ndarray]:
        """A GPS fix for every vehicle: (N, 3) position (m), (N, 3) velocity (m/s), ENU."""
        pos, vel = self.position_enu.copy(), self.velocity_enu.copy()
        if self.gps is None:
            return pos, vel
        return self.gps.fix(pos, vel, dt_since_last_s)

    def place_on_ground(self, rows: np.ndarray | list[int]) -> None:
        """Put vehicles ``rows`` at rest on the ground under where they are, level, facing as
        they face, rotors stopped and OFF, landed (a rebooted vehicle, as if it had fallen
        there); their setpoints hold that place."""
        rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
        state = self.state.copy()  # a new array, as every step makes (views held stay)
        state[rows, 2] = 0.0
        state[rows, 3:6] = 0.0
        state[rows, 10:13] = 0.0
        state[rows, 6:10] = dynamics.level_attitude(state[rows, 6:10])
        self.state = state
        for name in ("rotor_speed", "rotor_command", "acceleration_enu"):
            value = getattr(self, name).copy()  # the step's arrays are new each step
            value[rows] = 0.0
            setattr(self, name, value)
        self.motors[rows] = Motors.OFF
        on_ground = self.on_ground.copy()
        on_ground[rows] = True
        self.on_ground = on_ground
        timer = self.landed_timer_s.copy()
        timer[rows] = np.maximum(timer[rows], LAND_DETECT_S)
        self.landed_timer_s = timer
        sp = self.setpoints
        sp.position_enu[rows] = state[rows, 0:3]
        sp.velocity_enu[rows] = 0.0
        sp.position_valid[rows] = True
        sp.yaw_rad[rows] = self.euler[rows, 2]

    # ---- the step -------------------------------------------------------------------
    def step(self, steps: int = 1) -> None:
        """Advance the world by ``steps`` physics steps of :attr:`dt` seconds."""
        if self._all_resting():
            self._rest(steps)
            return
        stepper = self._stepper
        if stepper is None:
            stepper = self._stepper = _Step(self)
        stepper.use_cascades(self._cascade_groups)
        stepper.begin(self)
        idle = np.flatnonzero(self.motors == _IDLE)
        off = np.flatnonzero(self.motors == _OFF)
        for _ in range(steps):
            stepper.step(self, idle, off)
            self.steps += 1
        self.time_s = self.steps * self.dt

    def _all_resting(self) -> bool:
        """Every vehicle disarmed, at rest on the ground, rotors stopped, and no wind."""
        return bool(
            self.wind is None
            and not self.motors.any()  # Motors.OFF == 0
            and self.on_ground.all()
            and not self.state[:, 3:6].any()
            and not self.state[:, 10:13].any()
            and not self.rotor_speed.any()
        )

    def _rest(self, steps: int) -> None:
        """What ``steps`` physics steps do to a world at rest: nothing moves, time passes.

        Exactly the step's result for such vehicles (no thrust, the ground holds
        them, the land detector keeps counting), without computing it.
        """
        self.acceleration_enu = np.zeros_like(self.acceleration_enu)
        self.rotor_command = np.zeros_like(self.rotor_speed)
        self.landed_timer_s = self.landed_timer_s + steps * self.dt
        self.steps += steps
        self.time_s = self.steps * self.dt

    def _run_cascade(self) -> np.ndarray:
        """(N, n_rotors) rotor command from the cascade, once per cascade group."""
        if self._cascade_groups is None:
            return autopilot.run_cascade(
                self.state,
                self.rotor_speed,
                self.setpoints,
                self.frame,
                self.acceleration_enu,
            )
        sp = self.setpoints
        command = np.empty_like(self.rotor_speed)
        for frame, rows in self._cascade_groups:
            sub = autopilot.Setpoints(
                sp.position_enu[rows],
                sp.velocity_enu[rows],
                sp.yaw_rad[rows],
                sp.position_valid[rows],
            )
            command[rows] = autopilot.run_cascade(
                self.state[rows], self.rotor_speed[rows], sub, frame, self.acceleration_enu[rows]
            )
        return command


def _c(x: float) -> np.ndarray:
    """``x`` as a 0-d float64 array: the same number in every operation, and numpy
    combines it with an array faster than a Python float."""
    return np.array(x, dtype=float)


_ZERO, _ONE, _TWO, _HALF = _c(0.0), _c(1.0), _c(2.0), _c(0.5)
_PI, _TWO_PI, _G = _c(np.pi), _c(2.0 * np.pi), _c(GRAVITY_M_S2)
_SINC_EPS = _c(dynamics._SINC_EPS)

# Rows of the transposed state that _Step gathers in one take (w = 6, x = 7, ..., r = 12).
_GATHER = np.r_[
    [6, 6, 6, 7, 9, 8, 8, 7, 9, 9, 8, 7, 7, 8, 8, 9],  # 0:16 the attitude's products
    [10, 11, 12, 10, 11],  # 16:21 [p q r p q]: omega x (I omega) in one product
    [11, 10],  # 21:23 [q p]: the rotor gyro term
    np.repeat(np.arange(6, 10), 4),  # 23:39 a_k of the Hamilton product
]
"""[w w w | x z y | y x z | z y x | x y y z]: w [x z y] and [y x z] [z y x] are the products
in the Euler angles and the thrust axis, [x y y z]^2 the squares; then omega's rows."""
# The Hamilton product a b as sum_k a_k (sign_k b[perm_k]), k = w, x, y, z, summed in that
# order: dynamics.quat_multiply's four rows, term by term (a - b c == a + b (-c) exactly).
_QMUL_B = np.array([0, 1, 2, 3, 1, 0, 3, 2, 2, 3, 0, 1, 3, 2, 1, 0])
_QMUL_SIGN = np.array([1, 1, 1, 1, -1, 1, -1, 1, -1, 1, 1, -1, -1, -1, 1, 1], dtype=float)
_WRENCH6 = np.array([0, 0, 0, 1, 2, 3])
"""[F F F tau_x tau_y tau_z]: the rows of the transposed wrench the accelerations use."""


class _CascadeNumbers:
    """The cascade's gains and limits as :class:`_Step` applies them: one column per
    vehicle (each vehicle's own, when groups of vehicles run different cascades).

    With groups the batched pass is the per-group autopilot.run_cascade for each vehicle,
    except where a group has a single vehicle: numpy's matrix product takes another
    BLAS path for one row than for several, so such a vehicle's numbers may differ in
    the last bit from the per-group code (which gave a lone vehicle other bits than a
    batch does).
    """

    def __init__(self, frames: list[tuple[Airframe, np.ndarray | slice]], n: int) -> None:
        first = frames[0][0]
        self.paper_torque = first.cascade.torque_form != "inertia"
        self.rate_feedforward = first.cascade.rate_feedforward
        self.frame = first
        """The frame passed to autopilot.acceleration_to_torque (it reads only the body)."""
        e = np.empty
        self.kp_kd = e((3, n))
        """kp / kd of the position stage, per axis."""
        self.kd = e((6, n))
        """[kd kd kd_z kd kd kd_z]: scales [a_d; its derivative]."""
        self.limits = e((2, n))
        """[speed_up, speed_horizontal] (m/s): the limits of [v_dem,z, |v_dem,xy|]."""
        self.speed_h, self.speed_up, self.speed_down_neg = e(n), e(n), e(n)
        self.attitude_gains = e((6, n))
        """[kp kp kp_yaw kd kd kd_yaw]: scales [angle errors; rate errors]."""
        self.tilt_floor, self.tilt_limit = e(n), e(n)
        for frame, rows in frames:
            k, lim = autopilot.cascade_constants(frame), frame.limits
            self.kp_kd[:, rows] = k.position_kp_over_kd[:, None]
            self.kd[:, rows] = np.tile(k.position_kd, 2)[:, None]
            self.limits[:, rows] = np.array([lim.speed_up_m_s, lim.speed_horizontal_m_s])[:, None]
            self.speed_h[rows] = lim.speed_horizontal_m_s
            self.speed_up[rows] = lim.speed_up_m_s
            self.speed_down_neg[rows] = -lim.speed_down_m_s
            gains = np.concatenate([k.attitude_kp, k.attitude_kd])
            self.attitude_gains[:, rows] = gains[:, None]
            self.tilt_floor[rows] = k.tilt_floor
            self.tilt_limit[rows] = k.tilt_limit_rad

    @staticmethod
    def batchable(frames: list[tuple[Airframe, np.ndarray]]) -> bool:
        """One batched pass serves these groups: they differ only in gains and limits."""
        c = frames[0][0].cascade
        return all(
            f.cascade.torque_form == c.torque_form
            and f.cascade.rate_feedforward == c.rate_feedforward
            for f, _ in frames
        )


class _Step:
    """One physics step of a :class:`World` (cascade, motors, rigid body, land detector).

    The arithmetic of autopilot.run_cascade, then dynamics.step and the land detector,
    operation for operation on the same operands (products commuted, a - b written
    a + (-b), both exact), so every result is the same to the bit. What changes is the
    number of numpy calls and the shape of their operands: each call costs about a
    microsecond with few vehicles, and a strided (N, 3) view costs more still, at every
    N. So the step works on the transposed state, one contiguous row of N numbers per
    quantity, in buffers made once with their views; the matrix products, einsums and
    the quaternion norm, whose summation order depends on the layout, run on (N, k)
    arrays laid out as the plain functions lay them out. The step's input is copied in,
    and what the World keeps (state, rotor speeds, command, acceleration, timers) is a
    new array each step as before, so a view a caller holds never changes under it.
    """

    def __init__(self, world: World) -> None:
        n, frame = world.n, world.frame
        self.n = n
        self.world_frame = frame
        self.dt = _c(world.dt)
        self.mass = _c(frame.body.mass_kg)
        self.inertia3 = np.repeat(frame.inertia[:, None], n, axis=1)
        self.inertia5 = np.repeat(np.r_[frame.inertia, frame.inertia[:2]][:, None], n, axis=1)
        self.rotor_inertia = _c(frame.body.rotor_inertia_kgm2)
        self.allocation_t = frame.allocation.T
        self.mixer_t = frame.mixer.T
        self.spins = np.asarray(frame.rotors.spins, dtype=float)
        self.decay = np.exp(-world.dt / frame.rotors.time_constant_s)
        self.speed_min = _c(frame.rotors.speed_min_rad_s)
        self.speed_max = _c(frame.rotors.speed_max_rad_s)
        self.idle_speed = world._idle_speed
        self.thrust_coefficient = _c(world._thrust_coefficient)
        self.land_max_thrust = _c(world._land_max_thrust_n)
        self.land_speed2 = _c(LAND_MAX_SPEED_M_S**2)
        self.qmul_sign = np.repeat(_QMUL_SIGN[:, None], n, axis=1)
        self._groups: object = False
        self.batched = True
        self.all_valid = True
        self.cascade: _CascadeNumbers | None = None
        e = np.empty
        # the state, transposed: rows P 0:3, V 3:6, q 6:10 (w x y z), omega 10:13 (p q r)
        self.s = s = e((13, n))
        self.P, self.V, self.W = s[0:3], s[3:6], s[10:13]
        self.p, self.q, self.r = s[10], s[11], s[12]
        self.new = new = e((13, n))
        self.new_P, self.new_V, self.new_W, self.new_PV = new[0:3], new[3:6], new[10:13], new[0:6]
        self.g = g = e((len(_GATHER), n))
        self.g_www, self.g_xzy, self.g_yxz, self.g_zyx = g[0:3], g[3:6], g[6:9], g[9:12]
        self.g_xyyz, self.om5, self.g_qp, self.g_a = g[12:16], g[16:21], g[21:23], g[23:39]
        # attitude
        self.wq, self.pq = e((3, n)), e((3, n))  # w [x z y]; [y z, x y, z x]
        self.num = e((6, n))
        """[roll, yaw numerators, pitch's sine; the thrust axis]."""
        self.axis = self.num[3:6]
        self.sq, self.den, self.clipped = e((4, n)), e((2, n)), e(n)
        self.euler = eu = e((6, n))
        """[roll pitch yaw; their rates] (rad, rad/s)."""
        self.roll, self.pitch, self.yaw, self.angles, self.rates = (
            eu[0],
            eu[1],
            eu[2],
            eu[:3],
            eu[3:],
        )
        # the gyroscopic drift
        self.iw5, self.p3a, self.p3b, self.drift = e((5, n)), e((3, n)), e((3, n)), e((3, n))
        self.jw, self.jw_qp = e(n), e((2, n))
        # the cascade
        self.trig = e((6, n))
        """[sin roll, cos roll, cos pitch, cos yaw, sin yaw, cos yaw]."""
        self.tan_pitch, self.m, self.s_q, self.s_r = e(n), e(n), e((2, n)), e((2, n))
        self.sp_p, self.sp_v, self.sp_valid = e((3, n)), e((3, n)), e((3, n), dtype=bool)
        self.accel, self.err, self.dv = e((3, n)), e((3, n)), e((3, n))
        self.vh = vh = e((4, n))
        """[v_dem; |v_dem,xy|] (m/s)."""
        self.v_dem, self.vz_h = vh[0:3], vh[2:4]
        self.over3, self.mask, self.scale = e((3, n), dtype=bool), e(n, dtype=bool), e(n)
        """over3: [v_dem,z > up, |v_dem,xy| > horizontal, v_dem,z < -down]."""
        self.a_d = a_d = e((6, n))
        """[a_d (m/s^2); its time derivative (m/s^3)], ENU."""
        self.a_dem, self.da_dem = a_d[0:3], a_d[3:6]
        self.tilt, self.thrust_buf, self.p1, self.p2 = e(n), e(n), e((2, n)), e((2, n))
        self.wrench_cmd = wr = e((4, n))
        """[F; tau], the cascade's wrench, transposed."""
        self.thrust, self.torque, self.wrench_rows = wr[0], wr[1:4], e((n, 4))
        self.setpoint = d = np.zeros((6, n))
        """[roll pitch yaw setpoints; their rates]: the yaw rate setpoint stays 0."""
        self.d_rp, self.d_rp_rates = d[0:2], d[3:5]
        self.error = err = e((6, n))
        self.err_angles, self.err_rates = err[0:3], err[3:6]
        self.u_pd, self.w2 = e((3, n)), e((n, 4))
        # the rigid body
        self.r2, self.wrench = e((n, 4)), e((n, 4))
        self.wrench6 = e((6, n))
        """[F F F tau_x tau_y tau_z], transposed."""
        self.acc = acc = e((6, n))
        """[linear (m/s^2, ENU); angular (rad/s^2, body)] acceleration, then times dt."""
        self.lin, self.ang = acc[0:3], acc[3:6]
        self.force = e((3, n))
        self.step_v, self.rv, self.rv_rows = e((3, n)), e((3, n)), e((n, 3))
        self.angle, self.half_angle, self.y, self.sinc = e(n), e(n), e(n), e(n)
        self.exp_q = eq = e((4, n))
        self.exp_w, self.exp_v = eq[0], eq[1:4]
        self.terms = terms = e((16, n))
        self.term_w, self.term_x, self.term_y, self.term_z = (
            terms[0:4],
            terms[4:8],
            terms[8:12],
            terms[12:16],
        )
        self.quat, self.quat_rows, self.qq, self.norm = e((4, n)), e((n, 4)), e((n, 4)), e((n, 1))
        self.lag, self.thrust_cmd = e((n, 4)), e(n)
        self.calm, self.low = e(n, dtype=bool), e(n, dtype=bool)

    def use_cascades(self, groups: list[tuple[Airframe, np.ndarray]] | None) -> None:
        """The cascades the vehicles run: World._cascade_groups (None: the world's frame)."""
        if groups is self._groups:
            return
        self._groups = groups
        self.batched = True
        every = slice(None)
        if groups is None:
            frames: list = [(self.world_frame, every)]
        elif len(groups) == 1:
            frames = [(groups[0][0], every)]
        elif _CascadeNumbers.batchable(groups):
            frames = groups
        else:
            frames, self.batched = [(groups[0][0], every)], False
        self.cascade = _CascadeNumbers(frames, self.n)
        if not self.cascade.rate_feedforward:
            self.setpoint[3:5] = 0.0  # no rate feed-forward: the rate setpoints are 0 (D4)

    def begin(self, world: World) -> None:
        """Read the setpoints, which hold over the steps of one World.step."""
        sp = world.setpoints
        self.sp_p[...] = sp.position_enu.T
        self.sp_v[...] = sp.velocity_enu.T
        valid = sp.position_valid
        self.all_valid = bool(valid.all())  # then np.where(valid, x, 0) is x
        if not self.all_valid:
            self.sp_valid[...] = valid.T
        self.setpoint[2] = sp.yaw_rad

    def step(self, world: World, idle: np.ndarray, off: np.ndarray) -> None:
        """Advance ``world`` by one physics step of dt."""
        add, sub, mul, div = np.add, np.subtract, np.multiply, np.divide
        dt, s = self.dt, self.s
        state, R = world.state, world.rotor_speed
        s[...] = state.T
        s.take(_GATHER, axis=0, out=self.g, mode="clip")

        # dynamics.euler_zyx and dynamics.thrust_axis
        wq = mul(self.g_www, self.g_xzy, self.wq)  # [w x, w z, w y]
        pq = mul(self.g_yxz, self.g_zyx, self.pq)  # [y z, x y, z x]
        num, axis = self.num, self.axis
        add(wq[0:2], pq[0:2], num[0:2])  # [w x + y z, w z + x y]
        sub(wq[2], pq[2], num[2])  # w y - z x
        add(pq[2], wq[2], axis[0])  # x z + w y
        sub(pq[0], wq[0], axis[1])  # y z - w x
        mul(num[0:5], _TWO, num[0:5])
        sq = mul(self.g_xyyz, self.g_xyyz, self.sq)  # [x x, y y, y y, z z]
        den = add(sq[0:2], sq[2:4], self.den)  # [x x + y y, y y + z z]
        mul(den, _TWO, den)
        sub(_ONE, den, den)
        axis[2] = den[0]  # 1 - 2 (x x + y y), the roll's denominator
        np.arctan2(num[0], den[0], self.roll)
        np.arctan2(num[1], den[1], self.yaw)
        np.arcsin(_clip(num[2], -1.0, 1.0, self.clipped), self.pitch)

        # dynamics.gyroscopic_acceleration and rotor_gyro_speed, for the cascade's torque
        # (D2) and the rigid body alike
        om5 = self.om5  # [p q r p q]
        iw5 = mul(om5, self.inertia5, self.iw5)
        drift = self.drift
        sub(mul(om5[1:4], iw5[2:5], self.p3a), mul(om5[2:5], iw5[1:4], self.p3b), drift)
        np.negative(drift, drift)  # -(omega x I omega)
        w_r = np.matmul(R, self.spins)
        np.negative(w_r, w_r)
        jw_qp = mul(mul(self.rotor_inertia, w_r, self.jw), self.g_qp, self.jw_qp)
        sub(drift[0], jw_qp[0], drift[0])  # - J_r w_r q
        add(drift[1], jw_qp[1], drift[1])  # + J_r w_r p
        div(drift, self.inertia3, drift)

        command = self._cascade(world) if self.batched else world._run_cascade()
        if idle.size:
            command[idle] = self.idle_speed
        if off.size:
            command[off] = 0.0
        if world.failed_rotors is not None:
            command[world.failed_rotors] = 0.0

        # dynamics.step: eqs. 21-22, semi-implicit Euler, the exponential map, the ground
        np.matmul(mul(R, R, self.r2), self.allocation_t, self.wrench)
        wrench6 = self.wrench.T.take(_WRENCH6, axis=0, out=self.wrench6, mode="clip")
        lin, ang, acc = self.lin, self.ang, self.acc
        mul(wrench6[0:3], axis, lin)
        if world.wind:
            force = self.force
            force[...] = world.wind.force(world.velocity_enu, world.dt).T
            add(lin, force, lin)
        div(lin, self.mass, lin)
        sub(lin[2], _G, lin[2])
        div(wrench6[3:6], self.inertia3, ang)
        add(ang, drift, ang)
        mul(acc, dt, acc)
        new_V = add(self.V, lin, self.new_V)
        add(self.W, ang, self.new_W)
        add(self.P, mul(new_V, dt, self.step_v), self.new_P)
        rv = mul(self.new_W, dt, self.rv)
        rv_rows = self.rv_rows
        rv_rows[...] = rv.T
        angle = np.sqrt(c_einsum("ij,ij->i", rv_rows, rv_rows, out=self.angle), self.angle)
        np.cos(div(angle, _TWO, self.half_angle), self.exp_w)  # dynamics.quat_exp
        y = mul(div(angle, _TWO_PI, self.y), _PI, self.y)  # dynamics._half_sinc
        y = np.where(y, y, _SINC_EPS)
        sinc = div(np.sin(y, self.sinc), y, self.sinc)
        mul(sinc, _HALF, sinc)
        mul(rv, sinc, self.exp_v)
        terms = self.exp_q.take(_QMUL_B, axis=0, out=self.terms, mode="clip")
        mul(terms, self.qmul_sign, terms)
        mul(terms, self.g_a, terms)
        q = add(self.term_w, self.term_x, self.quat)
        add(q, self.term_y, q)
        add(q, self.term_z, q)
        rows = self.quat_rows
        rows[...] = q.T
        state_new = np.empty_like(state)
        norm = np.add.reduce(mul(rows, rows, self.qq), axis=1, keepdims=True, out=self.norm)
        div(rows, np.sqrt(norm, norm), state_new[:, 6:10])  # dynamics.normalize_quat
        state_new[:, 0:6] = self.new_PV.T
        state_new[:, 10:13] = self.new_W.T
        contact = np.less_equal(state_new[:, 2], _ZERO)
        if np.count_nonzero(contact):
            hit = np.flatnonzero(contact)
            state_new[hit, 2] = 0.0
            state_new[hit, 3:6] = 0.0
            state_new[hit, 10:13] = 0.0
            state_new[hit, 6:10] = dynamics.level_attitude(state_new[hit, 6:10])
        lag = mul(sub(R, command, self.lag), self.decay, self.lag)  # dynamics.motor_step

        world.state = state_new
        world.rotor_speed = add(command, lag)
        world.on_ground = contact
        v = state_new[:, 3:6]
        accel = sub(v, state[:, 3:6])
        world.acceleration_enu = div(accel, dt, accel)
        world.rotor_command = command
        # the land detector: slow and low thrust for LAND_DETECT_S seconds
        thrust_cmd = c_einsum("ij,ij->i", command, command, out=self.thrust_cmd)
        mul(thrust_cmd, self.thrust_coefficient, thrust_cmd)
        calm = np.less(c_einsum("ij,ij->i", v, v), self.land_speed2, self.calm)
        np.logical_and(calm, np.less(thrust_cmd, self.land_max_thrust, self.low), calm)
        world.landed_timer_s = np.where(calm, world.landed_timer_s + dt, _ZERO)

    def _cascade(self, world: World) -> np.ndarray:
        """autopilot.run_cascade with the measured acceleration: (N, n_rotors) rad/s."""
        add, sub, mul, div = np.add, np.subtract, np.multiply, np.divide
        c = self.cascade
        eu, trig = self.euler, self.trig
        # dynamics.euler_rates, and the sines and cosines the cascade uses
        np.cos(self.angles, trig[1:4])
        np.sin(self.roll, trig[0])
        np.sin(self.yaw, trig[4])
        trig[5] = trig[3]
        cos_roll, cos_pitch = trig[1], trig[2]
        tan_pitch = np.tan(self.pitch, self.tan_pitch)
        s_q = mul(trig[0:2], self.q, self.s_q)  # [sin phi q, cos phi q]
        s_r = mul(trig[0:2], self.r, self.s_r)  # [sin phi r, cos phi r]
        m = add(s_q[0], s_r[1], self.m)
        sub(s_q[1], s_r[0], eu[4])
        add(self.p, mul(m, tan_pitch, tan_pitch), eu[3])
        div(m, cos_pitch, eu[5])

        # position_to_acceleration (eqs. 29, 39-40, D5)
        sp_p, sp_v, accel = self.sp_p, self.sp_v, self.accel
        accel[...] = world.acceleration_enu.T
        err = sub(sp_p, self.P, self.err)
        dv = mul(sub(sp_v, self.V, self.dv), c.kp_kd, self.dv)
        if not self.all_valid:
            err = np.where(self.sp_valid, err, _ZERO)
            dv = np.where(self.sp_valid, dv, _ZERO)
        v_dem = add(sp_v, mul(c.kp_kd, err, self.v_dem), self.v_dem)
        vh = self.vh
        np.hypot(vh[0], vh[1], vh[3])
        over3 = self.over3
        np.greater(self.vz_h, c.limits, over3[0:2])
        np.less(vh[2], c.speed_down_neg, over3[2])
        if np.count_nonzero(over3):
            self._limit_speed(v_dem, dv)
        a_d = self.a_d
        sub(v_dem, self.V, self.a_dem)
        sub(dv, accel, self.da_dem)
        mul(a_d, c.kd, a_d)

        # acceleration_to_thrust (eq. 28)
        tilt = mul(cos_roll, cos_pitch, self.tilt)
        np.maximum(tilt, c.tilt_floor, out=tilt)
        F = mul(add(_G, a_d[2], self.thrust_buf), self.mass, self.thrust_buf)
        np.maximum(div(F, tilt, F), _ZERO, out=self.thrust)

        # acceleration_to_attitude (eqs. 41-42, D4): a_x [sin, cos] yaw and a_y [cos, sin]
        d, p1, p2 = self.setpoint, self.p1, self.p2
        sin_cos, cos_sin = trig[4:6], trig[3:5]
        mul(sin_cos, a_d[0], p1)
        mul(cos_sin, a_d[1], p2)
        sub(p1[0], p2[0], d[0])  # a_x sin psi - a_y cos psi
        add(p1[1], p2[1], d[1])  # a_x cos psi + a_y sin psi
        div(self.d_rp, _G, self.d_rp)
        if c.rate_feedforward:
            mul(sin_cos, a_d[3], p1)
            mul(cos_sin, a_d[4], p2)
            sub(p1[0], p2[0], d[3])
            add(p1[1], p2[1], d[4])
            div(self.d_rp_rates, _G, self.d_rp_rates)
        tilt = np.hypot(d[0], d[1], self.tilt)
        over = np.greater(tilt, c.tilt_limit, self.mask)
        if np.count_nonzero(over):  # scale both angles (1.0 elsewhere), rates 0
            np.divide(c.tilt_limit, tilt, out=self.scale, where=over)
            mul(self.d_rp, np.where(over, self.scale, _ONE), self.d_rp)
            np.copyto(self.d_rp_rates, _ZERO, where=over)

        # attitude_to_acceleration (eqs. 36-38): kp wrap(angle error) + kd (rate error)
        err = sub(d, eu, self.error)
        e = self.err_angles
        add(e, _PI, e)
        np.remainder(e, _TWO_PI, e)
        sub(e, _PI, e)
        mul(err, c.attitude_gains, err)
        u_pd = add(e, self.err_rates, self.u_pd)

        # acceleration_to_torque (eqs. 30-35, D2) and wrench_to_rotor_speed (eq. 43, D6)
        torque = self.torque
        if c.paper_torque:
            torque[...] = autopilot.acceleration_to_torque(
                u_pd.T, self.W.T, self.rates.T, world.rotor_speed, c.frame
            ).T
        else:
            mul(sub(u_pd, self.drift, torque), self.inertia3, torque)
        rows = self.wrench_rows
        rows[...] = self.wrench_cmd.T
        w2 = np.matmul(rows, self.mixer_t, self.w2)
        np.sqrt(np.maximum(w2, _ZERO, out=w2), w2)
        return _clip(w2, self.speed_min, self.speed_max)

    def _limit_speed(self, v_dem: np.ndarray, dv_dem: np.ndarray) -> None:
        """position_to_acceleration's clamp of v_dem to the speed limits (D5), for a step
        in which some vehicle's demand exceeds them: where the horizontal demand h is over
        its limit, v_dem,xy times limit / h and its derivative 0 (elsewhere times 1.0, which
        changes no bit); v_dem,z clipped, its derivative 0 where it was over."""
        c, over3 = self.cascade, self.over3
        over = over3[1]
        if np.count_nonzero(over):
            scale = self.scale
            np.divide(c.speed_h, self.vh[3], out=scale, where=over)
            np.multiply(v_dem[0:2], np.where(over, scale, _ONE), v_dem[0:2])
            np.copyto(dv_dem[0:2], _ZERO, where=over)
        over = np.logical_or(over3[0], over3[2])
        if np.count_nonzero(over):
            _clip(v_dem[2], c.speed_down_neg, c.speed_up, v_dem[2])
            np.copyto(dv_dem[2], _ZERO, where=over)
