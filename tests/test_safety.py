"""swarmgcs/safety.py: the [safety] rules and the geofence on every setpoint, as numbers."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from swarmgcs import formations, safety
from swarmgcs import mission as mission_mod
from swarmgcs.mission import FormationStage, MissionError, Safety
from swarmgcs.safety import (
    Abort,
    BatteryAction,
    End,
    Fence,
    OnLost,
    OnTimeout,
    Regained,
    Rules,
    airborne_separation,
    fence_setpoints,
)

MISSIONS = Path(__file__).resolve().parent.parent / "missions"
FENCE = Fence(radius_m=50.0, max_altitude_m=40.0)  # margin 1 m: inside r 49, z 39


def rules(**changes) -> Rules:
    return Rules.of(replace(Safety(), **changes))


# ---- policies -----------------------------------------------------------------------------
def test_policies_are_strings_that_compare_print_and_serialise_as_their_value():
    s = Safety(on_lost="land", on_timeout="continue", gcs_failsafe="keep")
    assert s.on_lost is OnLost.LAND and s.on_lost == "land"
    assert s.on_timeout is OnTimeout.CONTINUE and s.end is End.LAND
    assert f"{s.on_lost} all" == "land all" and str(s.gcs_failsafe) == "keep"
    assert json.dumps({"how": s.end, "gcs": s.gcs_failsafe}) == '{"how": "land", "gcs": "keep"}'
    assert {"land": 5}.get(s.battery_action) == 5  # family tables keyed by the spelling


def test_an_unknown_policy_is_refused_with_the_same_one_line_error(tmp_path):
    text = (MISSIONS / "square_triangle.toml").read_text()
    assert 'on_lost = "continue"' in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('on_lost = "continue"', 'on_lost = "panic"'))
    with pytest.raises(MissionError) as err:
        mission_mod.load(bad)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{bad}:")
    assert "key 'safety.on_lost': must be one of 'continue', 'land', 'rtl', not 'panic'" in msg
    with pytest.raises(ValueError):
        Safety(end="continue")  # built in code: still refused


def test_the_loaded_mission_holds_enums():
    m = mission_mod.load(MISSIONS / "square_triangle.toml")
    assert m.safety.on_lost is OnLost.CONTINUE
    assert isinstance(m.safety.battery_action, BatteryAction)
    assert m.safety.fence == Fence(300.0, 120.0)


# ---- separation ---------------------------------------------------------------------------
def test_separation_of_airborne_live_vehicles_only():
    p = np.array([[0, 0, 10], [0.5, 0, 10], [3, 0, 10], [0, 0.2, 0.5], [np.nan, 0, 10]], float)
    live = np.array([True, True, True, True, True])
    assert airborne_separation(p, live) == pytest.approx(0.5)  # the ground one never counts
    live[1] = False
    assert airborne_separation(p, live) == pytest.approx(3.0)
    assert airborne_separation(p[:1], live[:1]) == math.inf


def test_separation_under_the_abort_distance_ends_the_mission_unless_descending():
    r = rules(abort_separation=1.0, end="rtl")
    assert r.separation(0.99) == Abort("two vehicles 0.99 m apart", End.RTL)
    assert r.separation(0.99, descending=True) is None
    assert r.separation(1.0) is None
    assert r.separation(math.inf) is None


# ---- lost, left out, regained ---------------------------------------------------------------
def test_lost_vehicles_end_the_mission_only_when_on_lost_says_so():
    assert rules(on_lost="continue").lost([3]) is None
    assert rules(on_lost="land").lost([]) is None
    abort = rules(on_lost="rtl").lost([3, 4])
    assert abort == Abort("vehicles [3, 4] lost", End.RTL) and abort.how == "rtl"


def test_lost_vehicles_end_the_mission_when_fewer_than_min_vehicles_are_left():
    r = rules(on_lost="continue", end="rtl")
    assert r.lost([3], left=19, need=19) is None
    assert r.lost([3], left=19) is None  # no [swarm] min_vehicles: on_lost alone decides
    abort = r.lost([3, 4], left=18, need=19)
    assert abort == Abort("vehicles [3, 4] lost: 18 left, [swarm] min_vehicles is 19", End.RTL)
    assert r.lost([], left=0, need=19) is None


def test_flying_on_without_vehicles_by_min_vehicles_and_on_lost():
    assert rules().fly_on_without(left=3, need=3) is None
    assert rules().fly_on_without(left=2, need=3) == "2 would be left, [swarm] min_vehicles is 3"
    assert rules(on_lost="land").fly_on_without(left=9, need=3) == "[safety] on_lost = 'land'"


def test_a_vehicle_heard_again():
    rejoin, land = rules(on_regained="rejoin"), rules(on_regained="land")
    assert rejoin.regained(airborne=False, formation_stage=True) is Regained.MARK_LANDED
    assert rejoin.regained(airborne=True, formation_stage=True) is Regained.REJOIN
    assert rejoin.regained(airborne=True, formation_stage=False) is Regained.LAND
    assert land.regained(airborne=True, formation_stage=True) is Regained.LAND


# ---- battery, timeout -------------------------------------------------------------------------
def test_battery_under_the_limit_lands_those_in_the_mission():
    r = rules(battery_land_pct=15.0, battery_action="rtl")
    pct = np.array([80.0, 14.0, 9.0, np.nan, 14.9])
    member = np.array([True, True, False, True, True])
    low = r.battery(pct, member)
    assert low is not None and low.rows == (1, 4) and low.how is BatteryAction.RTL
    assert low.why == ("battery 14 % (under 15 %): rtl", "battery 15 % (under 15 %): rtl")
    assert r.battery(np.array([15.0, 50.0]), np.array([True, True])) is None
    assert rules(battery_land_pct=0.0).battery(np.array([1.0]), np.array([True])) is None


def test_a_stage_that_times_out_ends_the_mission_by_on_timeout():
    note = "timed out after 90 s at RMS error 2.00 m"
    r = rules(on_timeout="rtl")
    assert r.timeout("square", note, completed=False, skipped=False, landing=False) == Abort(
        f"stage 'square' {note}", End.RTL
    )
    assert r.timeout("square", note, completed=True, skipped=False, landing=False) is None
    assert r.timeout("square", note, completed=False, skipped=True, landing=False) is None
    assert r.timeout("land", note, completed=False, skipped=False, landing=True) is None
    cont = rules(on_timeout="continue")
    assert cont.timeout("square", note, completed=False, skipped=False, landing=False) is None


# ---- the fence --------------------------------------------------------------------------------
def test_points_inside_are_unchanged_exactly():
    rng = np.random.default_rng(1)
    ang = rng.uniform(0, 2 * np.pi, 200)
    rad = rng.uniform(0, 49.0, 200)
    p = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-1, 39, 200)])
    v = rng.normal(0, 3, (200, 3))
    out = fence_setpoints(p, v, FENCE)
    assert not out.clamped.any()
    assert np.array_equal(out.position, p) and np.array_equal(out.velocity, v)
    assert out.position is not p  # a new array: the caller's is never written


def test_outside_goes_radially_onto_the_boundary_less_the_margin():
    p = np.array([[60.0, 0, 10], [0, -49.5, 10], [300.0, 400.0, 10]])
    out = fence_setpoints(p, np.zeros((3, 3)), FENCE)
    assert out.clamped.tolist() == [True, True, True]
    np.testing.assert_allclose(out.position[0], [49.0, 0, 10])
    np.testing.assert_allclose(out.position[1], [0, -49.0, 10])  # inside the fence, not its margin
    np.testing.assert_allclose(out.position[2], [29.4, 39.2, 10])  # direction kept: 3-4-5
    np.testing.assert_allclose(np.hypot(*out.position[:, :2].T), 49.0)


def test_altitude_is_clamped_under_the_ceiling_less_the_margin():
    p = np.array([[0.0, 0, 45], [10.0, 0, 39.0], [60.0, 0, 100]])
    v = np.array([[1.0, 2, 3], [0, 0, 3], [0, 0, -2]])
    out = fence_setpoints(p, v, FENCE)
    assert out.clamped.tolist() == [True, False, True]
    np.testing.assert_allclose(out.position, [[0, 0, 39], [10, 0, 39], [49, 0, 39]])
    np.testing.assert_allclose(out.velocity, [[1, 2, 0], [0, 0, 3], [0, 0, -2]])  # down kept


def test_the_outward_velocity_is_removed_and_the_tangential_kept():
    p = np.array([[60.0, 0, 10], [0, 70.0, 10], [-80.0, 0, 10]])
    v = np.array([[3.0, 2, -1], [1, -4, 0.5], [5, -1, 0]])  # out+tangent, inward, inward
    out = fence_setpoints(p, v, FENCE)
    np.testing.assert_allclose(out.velocity[0], [0, 2, -1])
    np.testing.assert_allclose(out.velocity[1], [1, -4, 0.5])  # already inward: unchanged
    np.testing.assert_allclose(out.velocity[2], [5, -1, 0])
    # diagonal: the radial part goes, the part along the boundary stays
    q = fence_setpoints(np.array([[40.0, 40, 10]]), np.array([[2.0, 0, 0]]), FENCE)
    np.testing.assert_allclose(q.velocity[0], [1.0, -1.0, 0], atol=1e-12)


def test_nan_rows_are_untouched_and_not_counted():
    p = np.array([[np.nan, 0, 10], [80.0, 0, np.nan], [90.0, 0, 10]])
    v = np.array([[5.0, 0, 0], [5.0, 0, 0], [np.nan, 0, 0]])
    out = fence_setpoints(p, v, FENCE)
    assert not out.clamped.any()
    np.testing.assert_array_equal(out.position, p)
    np.testing.assert_array_equal(out.velocity, v)


def test_a_mixed_batch():
    p = np.array([[10.0, 10, 20], [100.0, 0, 20], [np.nan] * 3, [0, 0, 60], [0, -49, 39]])
    v = np.array([[1.0, 1, 1], [4.0, 1, 0], [0, 0, 0], [0, 1, 2], [0, -3, 1]])
    out = fence_setpoints(p, v, FENCE)
    assert out.clamped.tolist() == [False, True, False, True, False]
    np.testing.assert_allclose(out.position[1], [49, 0, 20])
    np.testing.assert_allclose(out.velocity[1], [0, 1, 0])
    np.testing.assert_allclose(out.position[3], [0, 0, 39])
    np.testing.assert_allclose(out.velocity[3], [0, 1, 0])
    for k in (0, 4):  # inside (on the inner boundary counts as inside): exactly as given
        assert np.array_equal(out.position[k], p[k]) and np.array_equal(out.velocity[k], v[k])
    assert np.isnan(out.position[2]).all()


def test_the_fence_margin_and_a_fence_smaller_than_it():
    f = Fence(0.5, 0.5)
    assert f.inner_radius_m == 0.0 and f.inner_altitude_m == 0.0
    out = fence_setpoints(np.array([[3.0, 4, 2]]), np.array([[1.0, 1, 1]]), f)
    np.testing.assert_allclose(out.position, [[0, 0, 0]])
    assert np.isfinite(out.velocity).all()
    assert safety.FENCE_MARGIN_M == 1.0 == FENCE.margin_m
    assert Rules.of(Safety(geofence_radius=50.0, geofence_max_altitude=40.0)).fence == FENCE


def test_a_goal_inside_the_fence_but_not_its_margin_is_refused(tmp_path):
    """Setpoints are held inside the fence less its margin, so a goal there would never be
    reached: the mission is refused before flight."""
    text = (MISSIONS / "square_triangle.toml").read_text()
    assert "geofence_radius = 300.0" in text
    m = mission_mod.load(MISSIONS / "square_triangle.toml")
    radius = 0.0
    for stage in m.stages:
        if isinstance(stage, FormationStage):
            g = formations.goals(stage.spec(MISSIONS), m.sitl.count, safety_radius_m=m.law.r_s)
            radius = max(radius, float(np.hypot(g[:, 0], g[:, 1]).max()))
    tight = tmp_path / "tight.toml"
    tight.write_text(text.replace("geofence_radius = 300.0", f"geofence_radius = {radius + 0.5}"))
    with pytest.raises(MissionError, match="outside the geofence"):
        mission_mod.check_feasible(mission_mod.load(tight), m.sitl.count)
    tight.write_text(text.replace("geofence_radius = 300.0", f"geofence_radius = {radius + 1.5}"))
    mission_mod.check_feasible(mission_mod.load(tight), m.sitl.count)


def test_a_vehicle_in_the_mission_seen_disarmed_or_long_out_of_guided_is_out():
    armed = np.array([True, False, False, True, True])
    in_mission = np.array([True, True, False, True, True])
    away = np.array([np.nan, np.nan, np.nan, 2.0, 1.9])  # s out of the guided mode
    rows = safety.Rules.left_on_their_own(armed, in_mission, away_s=away, after_s=2.0)
    assert rows == (1, 3)  # disarmed; out of guided 2 s (1.9 s is a dip, not yet)
    none = safety.Rules.left_on_their_own(
        np.ones(3, bool), np.ones(3, bool), away_s=np.full(3, np.nan), after_s=2.0
    )
    assert none == ()
    never = safety.Rules.left_on_their_own(
        np.zeros(2, bool), np.ones(2, bool), away_s=np.full(2, np.nan), after_s=2.0,
        was_armed=np.array([True, False]),
    )  # fmt: skip
    assert never == (0,)  # one never armed cannot have disarmed in flight
