"""The F450 in the SITL flies like the paper's vehicle, made well-posed (issue 2)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl import autopilot, dynamics
from sitl.environment import GpsNoise, Wind
from sitl.params import load_airframe
from sitl.world import Motors, World

pytestmark = pytest.mark.slow  # long simulations of the cascade (tens of simulated seconds)

RATE = 400.0


def fly(world: World, seconds: float) -> np.ndarray:
    """Step the world; return (steps, N, 3) positions sampled every physics step."""
    steps = round(seconds * RATE)
    out = np.empty((steps, world.n, 3))
    for k in range(steps):
        world.step()
        out[k] = world.position_enu
    return out


def settle_time(signal: np.ndarray, target: float, band: float) -> float:
    """s after which |signal - target| stays within band (signal sampled at RATE)."""
    outside = np.flatnonzero(np.abs(signal - target) > band)
    return 0.0 if outside.size == 0 else (outside[-1] + 1) / RATE


@pytest.fixture(scope="module")
def flights():
    """One world, four vehicles flown at once (60 s simulated):
    0 hovers at 10 m; 1 steps 5 m in x at 10 m; 2 climbs from the ground to 30 m;
    3 steps 5 m in a direction 30 deg off x at a 40 deg heading.
    """
    fr = load_airframe("f450")
    start = np.array([[0, 0, 10.0], [20, 0, 10.0], [40, 0, 0.0], [60, 0, 10.0]])
    yaw = np.array([0.0, 0.0, 0.0, np.radians(40)])
    world = World(fr, start, yaw)
    world.motors[:] = Motors.ACTIVE
    sp = world.setpoints
    sp.position_enu[1, 0] += 5.0
    sp.position_enu[2, 2] = 30.0
    sp.position_enu[3, :2] += 5.0 * np.array([np.cos(np.radians(30)), np.sin(np.radians(30))])
    rotors_at_hover = None
    path = fly(world, 60.0)
    rotors_at_hover = world.rotor_speed[0].copy()
    return fr, start, path, rotors_at_hover, world


def test_hover_rotor_speed(flights):
    fr, _, _, rotors, _ = flights
    assert fr.hover_speed_rad_s == pytest.approx(421.0, abs=0.5)
    np.testing.assert_allclose(rotors, 421.0, atol=0.5)


def test_hover_drifts_less_than_1cm_in_60s(flights):
    _, start, path, _, _ = flights
    drift = np.linalg.norm(path[:, 0] - start[0], axis=1)
    assert drift.max() < 0.01


def test_5m_step_settles_within_7s_without_overshoot(flights):
    _, start, path, _, _ = flights
    x = path[:, 1, 0] - start[1, 0]
    overshoot = (x.max() - 5.0) / 5.0
    assert overshoot < 0.05
    assert settle_time(x, 5.0, 0.02 * 5.0) <= 7.0
    # the altitude holds during the manoeuvre
    assert np.abs(path[:, 1, 2] - 10.0).max() < 0.1


def test_5m_step_at_a_heading_settles_along_its_direction(flights):
    _, start, path, _, _ = flights
    d = np.array([np.cos(np.radians(30)), np.sin(np.radians(30)), 0.0])
    along = (path[:, 3] - start[3]) @ d
    across = np.linalg.norm((path[:, 3] - start[3]) - along[:, None] * d, axis=1)
    assert (along.max() - 5.0) / 5.0 < 0.05
    assert settle_time(along, 5.0, 0.1) <= 7.0
    assert across.max() < 0.1


def test_30m_climb_from_the_ground_settles_without_overshoot(flights):
    _, _, path, _, world = flights
    z = path[:, 2, 2]
    assert z.max() - 30.0 < 0.3
    assert settle_time(z, 30.0, 0.3) < 20.0  # 2.5 m/s climb limit: 12 s + the approach
    assert not world.landed[2] and not world.on_ground[2]


def test_roll_step_is_well_damped():
    """A 10 deg roll step of the attitude loop alone, at hover thrust: overshoot < 10 %."""
    fr = load_airframe("f450")
    state = dynamics.initial_state(np.array([[0, 0, 50.0]]))
    rotors = np.full((1, 4), fr.hover_speed_rad_s)
    target = np.array([[np.radians(10), 0.0, 0.0]])
    rolls = []
    for _ in range(round(3.0 * RATE)):
        euler = dynamics.euler_zyx(state[:, dynamics.Q])
        rate = dynamics.euler_rates(euler, state[:, dynamics.W])
        thrust = autopilot.acceleration_to_thrust(np.zeros(1), euler, fr)
        cmd = autopilot.attitude_to_rotor_speed(
            state, rotors, euler, rate, target, np.zeros((1, 3)), thrust, fr
        )
        state, rotors, _ = dynamics.step(state, rotors, cmd, fr, 1 / RATE)
        rolls.append(dynamics.euler_zyx(state[:, dynamics.Q])[0, 0])
    roll = np.degrees(np.array(rolls))
    assert (roll.max() - 10.0) / 10.0 < 0.10
    assert abs(roll[-1] - 10.0) < 0.2
    assert settle_time(roll, 10.0, 0.5) < 2.5


def test_paper_preset_does_not_settle():
    """The printed cascade (motor gain 0.5721, /l torques, no feed-forward) does not
    settle a 5 m step: this is what justifies deviations D2-D4."""
    fr = load_airframe("f450-paper")
    assert fr.cascade.torque_form == "paper"
    assert fr.rotors.time_constant_s == pytest.approx(1 / 0.5721)
    world = World(fr, np.array([[0, 0, 10.0]]))
    world.setpoints.position_enu[0, 0] = 5.0
    path = fly(world, 20.0)
    err = np.linalg.norm(path[:, 0] - np.array([5.0, 0, 10.0]), axis=1)
    # still far from the target after 20 s: it never entered and stayed in a 2 % band
    assert settle_time(err, 0.0, 0.1) >= 19.9
    assert err[-round(5 * RATE) :].max() > 1.0


def test_motors_off_vehicle_falls_and_rests_on_the_ground():
    fr = load_airframe("f450")
    world = World(fr, np.array([[0, 0, 5.0]]))
    world.motors[:] = Motors.OFF
    path = fly(world, 3.0)
    assert path[:, 0, 2].min() == 0.0  # reaches the ground, never below it
    assert world.on_ground[0] and world.landed[0]
    np.testing.assert_array_equal(world.velocity_enu, 0.0)


def test_idle_on_the_ground_stays_put_and_landing_is_detected():
    fr = load_airframe("f450")
    world = World(fr, np.array([[0, 0, 0.0], [10, 0, 0.0]]))
    assert world.landed.all() and world.on_ground.all()
    world.motors[:] = Motors.IDLE
    path = fly(world, 2.0)
    assert np.abs(path[:, :, 2]).max() == 0.0 and world.landed.all()
    # take off, then descend as LAND does (velocity only on z) until the detector fires
    world.motors[:] = Motors.ACTIVE
    world.setpoints.position_enu[:, 2] = 10.0
    fly(world, 12.0)
    assert np.allclose(world.position_enu[:, 2], 10.0, atol=0.05) and not world.landed.any()
    world.setpoints.position_valid[:, 2] = False
    world.setpoints.velocity_enu[:, 2] = -1.0
    t0 = world.time_s
    while not world.landed.all() and world.time_s - t0 < 30.0:
        world.step(40)
    assert world.landed.all() and world.on_ground.all()
    assert world.time_s - t0 < 10.0 + 1.0 + 1.0  # 10 m at <= 1 m/s + detector + margin


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    scale=st.sampled_from([1.0, 1e2, 1e4, 1e6]),
    airframe=st.sampled_from(["f450", "f450-paper"]),
)
def test_rotor_speed_stays_within_limits(seed, scale, airframe):
    """Whatever the command, no rotor goes below 0 or above 1425 rad/s."""
    fr = load_airframe(airframe)
    rng = np.random.default_rng(seed)
    n = 16
    p = rng.normal(0, scale, (n, 3))
    p[:, 2] = np.abs(p[:, 2]) + 1
    state = dynamics.initial_state(p, rng.uniform(-4, 4, n))
    state[:, dynamics.V] = rng.normal(0, scale, (n, 3))
    state[:, dynamics.W] = rng.normal(0, min(scale, 50.0), (n, 3))
    rotors = rng.uniform(0, 1425, (n, 4))
    sp = autopilot.Setpoints(
        position_enu=rng.normal(0, scale, (n, 3)),
        velocity_enu=rng.normal(0, scale, (n, 3)),
        yaw_rad=rng.uniform(-10, 10, n),
        position_valid=rng.random((n, 3)) < 0.5,
    )
    for _ in range(20):
        cmd = autopilot.run_cascade(state, rotors, sp, fr)
        assert np.all(np.isfinite(cmd))
        assert cmd.min() >= 0.0 and cmd.max() <= 1425.0
        state, rotors, _ = dynamics.step(state, rotors, cmd, fr, 1 / RATE)
        assert rotors.min() >= 0.0 and rotors.max() <= 1425.0


def _noisy_world(seed: int) -> World:
    fr = load_airframe("f450")
    start = np.array([[0, 0, 10.0], [8, 3, 12.0], [-5, 4, 0.0]])
    world = World(
        fr,
        start,
        rng=np.random.default_rng(seed),
        wind=Wind(mean_enu_m_s=(3.0, -1.0, 0.0), gust_sigma_m_s=1.5),
        gps=GpsNoise(),
    )
    world.motors[:] = Motors.ACTIVE
    world.setpoints.position_enu[:] = start + [4.0, -2.0, 5.0]
    return world


def test_same_seed_same_trajectory_bit_for_bit():
    runs = []
    for seed in (7, 7, 8):
        world = _noisy_world(seed)
        fixes = []
        for _ in range(10):
            world.step(40)
            fixes.append(world.gps_fix(0.1)[0])
        runs.append((world.state.copy(), world.rotor_speed.copy(), np.array(fixes)))
    for a, b in zip(runs[0], runs[1], strict=True):
        assert np.array_equal(a, b)
    # a different seed gives a different flight (the noise is really used)
    assert not np.array_equal(runs[0][0], runs[2][0])
    assert not np.array_equal(runs[0][2], runs[2][2])


def test_wind_pushes_and_the_cascade_holds_against_it():
    """A 3 m/s wind displaces a hovering vehicle (no integrator: a steady offset of
    drag * wind / (m kp)) but the vehicle stays within a metre of its setpoint."""
    fr = load_airframe("f450")
    world = World(fr, np.array([[0, 0, 10.0]]), wind=Wind(mean_enu_m_s=(3.0, 0.0, 0.0)))
    fly(world, 20.0)
    offset = world.position_enu[0, 0]
    expected = 0.25 * 3.0 / (fr.body.mass_kg * fr.cascade.position.kp)
    assert offset == pytest.approx(expected, rel=0.1)


def test_gps_noise_has_the_configured_spread():
    fr = load_airframe("f450")
    n = 4000
    world = World(fr, np.zeros((n, 3)), rng=np.random.default_rng(3), gps=GpsNoise())
    pos, _ = world.gps_fix(0.2)
    err = pos - world.position_enu
    nz = GpsNoise()
    expect_h = np.hypot(nz.horizontal_sigma_m, nz.bias_sigma_m)
    expect_v = np.hypot(nz.vertical_sigma_m, nz.bias_sigma_m)
    assert err[:, 0].std() == pytest.approx(expect_h, rel=0.08)
    assert err[:, 2].std() == pytest.approx(expect_v, rel=0.08)
    assert abs(err.mean()) < 0.05


def _variant(**changes):
    import dataclasses

    base = load_airframe("f450")
    cascade = dataclasses.replace(
        base.cascade, **{k: v for k, v in changes.items() if k != "time_constant_s"}
    )
    rotors = dataclasses.replace(
        base.rotors, **{k: v for k, v in changes.items() if k == "time_constant_s"}
    )
    return dataclasses.replace(base, cascade=cascade, rotors=rotors)


@pytest.mark.parametrize(
    "change",
    [
        {"rate_feedforward": False},  # D4: without it the step rings for ~29 s
        {"time_constant_s": 1 / 0.5721},  # D3: eq. 27's tau_m read as a gain, 1/s
        {"time_constant_s": 0.5721},  # D3: tau_m read as a time constant, s
    ],
)
def test_each_cascade_deviation_is_needed(change):
    """Undo one deviation and the 5 m step no longer settles within 7 s (2 %)."""
    world = World(_variant(**change), np.array([[0, 0, 10.0]]))
    world.setpoints.position_enu[0, 0] = 5.0
    x = fly(world, 10.0)[:, 0, 0]
    settled = settle_time(x, 5.0, 0.1) <= 7.0 and (x.max() - 5.0) / 5.0 < 0.05
    assert not settled


@pytest.mark.parametrize(("form", "factor"), [("inertia", 1.0), ("paper", 1 / 0.22)])
def test_torque_form_angular_acceleration(form, factor):
    """D2: with tau = I (u_pd - f) the body angular acceleration is u_pd exactly; the
    printed eqs. 30-32 divide by l and the mixer multiplies by it again: 4.5 u_pd."""
    fr = _variant(torque_form=form)
    rng = np.random.default_rng(1)
    n = 8
    state = dynamics.initial_state(np.zeros((n, 3)) + [0, 0, 10])
    state[:, dynamics.W] = rng.normal(0, 0.3, (n, 3)) * (form == "inertia")
    rotors = np.full((n, 4), fr.hover_speed_rad_s)
    u_pd = rng.normal(0, 2.0, (n, 3))
    euler = dynamics.euler_zyx(state[:, dynamics.Q])
    rate = dynamics.euler_rates(euler, state[:, dynamics.W])
    tau = autopilot.acceleration_to_torque(u_pd, state[:, dynamics.W], rate, rotors, fr)
    thrust = np.full(n, fr.hover_thrust_n)
    cmd_sq = np.concatenate([thrust[:, None], tau], axis=1) @ fr.mixer.T
    # drift at the rotor speeds the torque law saw, plus the torque the mixed rotors give
    drift = dynamics.gyroscopic_acceleration(
        state[:, dynamics.W], dynamics.rotor_gyro_speed(rotors, fr), fr
    )
    ang = drift + dynamics.rotor_wrench(np.sqrt(cmd_sq), fr)[:, 1:] / fr.inertia
    expected = u_pd.copy()
    expected[:, :2] *= factor
    np.testing.assert_allclose(ang, expected, rtol=1e-9, atol=1e-9)
