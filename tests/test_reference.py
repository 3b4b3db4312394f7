"""The batched dynamics and cascade equal the one-vehicle reference (sitl/reference.py)."""

from __future__ import annotations

import numpy as np
import pytest

from sitl import autopilot, dynamics, reference
from sitl.params import load_airframe


def _random_fleet(n: int, rng: np.random.Generator):
    p = rng.uniform(-20, 20, (n, 3))
    p[:, 2] = rng.uniform(2, 40, n)
    state = dynamics.initial_state(p, rng.uniform(-np.pi, np.pi, n))
    state[:, dynamics.V] = rng.normal(0, 1.5, (n, 3))
    tilt = dynamics.quat_exp(rng.normal(0, 0.15, (n, 3)))
    state[:, dynamics.Q] = dynamics.quat_multiply(state[:, dynamics.Q], tilt)
    state[:, dynamics.W] = rng.normal(0, 0.5, (n, 3))
    rotors = rng.uniform(300, 550, (n, 4))
    sp = autopilot.Setpoints(
        position_enu=p + rng.uniform(-15, 15, (n, 3)),
        velocity_enu=rng.normal(0, 2, (n, 3)),
        yaw_rad=rng.uniform(-np.pi, np.pi, n),
        position_valid=rng.random((n, 3)) < 0.8,
    )
    return state, rotors, sp


def _to_reference(state, rotors, sp, i):
    veh = reference.Vehicle(
        p=list(state[i, 0:3]),
        v=list(state[i, 3:6]),
        q=list(state[i, 6:10]),
        omega=list(state[i, 10:13]),
        rotors=list(rotors[i]),
    )
    tgt = reference.Target(
        p=list(sp.position_enu[i]),
        v=list(sp.velocity_enu[i]),
        yaw=float(sp.yaw_rad[i]),
        p_valid=tuple(bool(b) for b in sp.position_valid[i]),
    )
    return veh, tgt


@pytest.mark.parametrize("airframe", ["f450", "f450-paper"])
@pytest.mark.parametrize("n", [1, 37])
def test_batched_equals_reference(airframe, n):
    """400 steps (1 s) of cascade + physics from random states agree to 1e-9."""
    fr = load_airframe(airframe)
    rng = np.random.default_rng(n)
    state, rotors, sp = _random_fleet(n, rng)
    refs = [_to_reference(state, rotors, sp, i) for i in range(n)]
    dt = 1.0 / 400.0
    worst = 0.0
    for _ in range(400):
        cmd = autopilot.run_cascade(state, rotors, sp, fr)
        ref_cmd = np.array([reference.cascade(veh, tgt, fr) for veh, tgt in refs])
        # rotor commands are ~1e3 rad/s: compare relative to their scale
        worst = max(worst, float(np.max(np.abs(cmd - ref_cmd))) / 1e3)
        state, rotors, contact = dynamics.step(state, rotors, cmd, fr, dt)
        ref_contact = [
            reference.step(veh, list(c), fr, dt) for (veh, _), c in zip(refs, cmd, strict=True)
        ]
        assert list(contact) == ref_contact
    ref_state = np.array([[*v.p, *v.v, *v.q, *v.omega] for v, _ in refs])
    ref_rotors = np.array([v.rotors for v, _ in refs])
    assert worst < 1e-9
    np.testing.assert_allclose(state, ref_state, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rotors, ref_rotors, rtol=0, atol=1e-9 * 1e3)


def test_mixer_from_geometry_is_the_papers_matrix():
    """The allocation derived from motor positions is eq. 43's matrix times k_F."""
    fr = load_airframe("f450")
    arm, k_F = fr.body.arm_length_m, fr.rotors.thrust_coefficient
    kappa = fr.rotors.moment_coefficient / k_F
    paper = np.array(
        [[1, 1, 1, 1], [0, arm, 0, -arm], [-arm, 0, arm, 0], [kappa, -kappa, kappa, -kappa]]
    )
    np.testing.assert_allclose(fr.allocation, k_F * paper, rtol=1e-12, atol=1e-18)
