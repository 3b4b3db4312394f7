"""Lost vehicles as obstacles (swarmgcs/obstacles.py): the keep-out's size and the push."""

from __future__ import annotations

import numpy as np
import pytest

from swarmgcs.control import repulsion_magnitude
from swarmgcs.obstacles import keep_out, keep_out_distance, keep_out_repulsion, outside

A, B, RS = 10.0, 1.0, 3.0


def one(top=(0.0, 0.0, 30.0), v=(0.0, 0.0, 0.0), age=0.0, cap=10.0, margin=2.0):
    return keep_out(np.array([top]), np.array([v]), np.array([age]), cap_m=cap, margin_m=margin)


def test_the_keep_out_grows_with_speed_and_time_up_to_its_cap():
    assert one().radius[0] == pytest.approx(2.0)
    assert one(v=(1.5, 0.0, -1.0), age=2.0).radius[0] == pytest.approx(2.0 + 2 * 1.5)
    # horizontally by the horizontal speed; a climb raises the column, a descent stays in it
    climbing = one(top=(0.0, 0.0, 2.0), v=(0.3, 0.4, 1.5), age=2.0)
    assert climbing.radius[0] == pytest.approx(2.0 + 2 * 0.5)
    np.testing.assert_allclose(climbing.top[0], [0.0, 0.0, 2.0 + 2 * 1.5])
    np.testing.assert_allclose(one(v=(1.5, 0.0, -1.0), age=2.0).top[0], [0.0, 0.0, 30.0])
    assert one(v=(5.0, 0.0, 0.0), age=60.0).radius[0] == pytest.approx(12.0)
    assert one(v=(np.nan, np.nan, np.nan), age=1.0).radius[0] == pytest.approx(12.0)


def test_the_keep_out_stops_growing_once_the_autopilot_has_stopped_the_vehicle():
    """A target not renewed stops (ArduPilot's GUID_TIMEOUT): a vehicle lost at 0.2 m/s
    covers 0.2 m/s x 5 s, not 0.2 m/s x its whole silence (12 m after a minute)."""
    v = np.array([[0.2, 0.0, 0.0], [3.0, 0.0, 0.0]])
    ko = keep_out(np.zeros((2, 3)), v, np.array([60.0, 2.0]), cap_m=10.0, margin_m=2.0,
                  coast_s=5.0)  # fmt: skip
    np.testing.assert_allclose(ko.radius, [2.0 + 0.2 * 5.0, 2.0 + 3.0 * 2.0])
    grown = keep_out(np.zeros((2, 3)), v, np.array([60.0, 2.0]), cap_m=10.0, margin_m=2.0)
    np.testing.assert_allclose(grown.radius, [12.0, 8.0])  # no coast given: for ever


def test_distance_is_to_the_column_below_the_last_position():
    ko = one(top=(0.0, 0.0, 30.0))
    p = np.array([[5.0, 0.0, 30.0], [5.0, 0.0, 10.0], [0.0, 0.0, 35.0], [0.0, 4.0, 0.0]])
    np.testing.assert_allclose(keep_out_distance(p, ko)[:, 0], [3.0, 3.0, 3.0, 2.0])
    # above the vehicle the keep-out is round, not a column upward
    assert keep_out_distance(np.array([[5.0, 0.0, 40.0]]), ko)[0, 0] == pytest.approx(
        np.hypot(5.0, 10.0) - 2.0
    )


def test_the_push_is_eq16_on_the_distance_to_the_surface_away_from_the_column():
    ko = one(top=(0.0, 0.0, 30.0))
    p = np.array([[3.0, 0.0, 20.0], [0.0, -4.0, 30.0], [0.0, 0.0, 15.0], [6.0, 0.0, 20.0]])
    u = keep_out_repulsion(p, ko, A, B, RS)
    np.testing.assert_allclose(u[0], [repulsion_magnitude(1.0, A, B, RS), 0.0, 0.0])
    np.testing.assert_allclose(u[1], [0.0, -repulsion_magnitude(2.0, A, B, RS), 0.0])
    assert np.linalg.norm(u[2]) == pytest.approx(repulsion_magnitude(0.0, A, B, RS))  # inside
    assert u[2][2] == 0.0  # on the column: pushed sideways, not up or down into it
    np.testing.assert_allclose(u[3], 0.0, atol=1e-12)  # 4 m beyond the surface: r_s is 3 m
    assert not keep_out_repulsion(p, one(), 0.0, B, RS).any()


def test_no_keep_outs_no_push_and_nan_positions_get_none():
    empty = keep_out(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), cap_m=10, margin_m=2)
    p = np.array([[0.0, 0.0, 1.0], [np.nan, np.nan, np.nan]])
    assert not keep_out_repulsion(p, empty, A, B, RS).any()
    assert np.isfinite(keep_out_repulsion(p, one(), A, B, RS)).all()
    assert outside(p[:1], empty, 3.0).all()


def test_goals_inside_the_keep_out_plus_clearance_are_not_clear():
    ko = one(top=(0.0, 0.0, 30.0))
    goals = np.array([[0.0, 4.0, 30.0], [0.0, 5.0, 30.0], [0.0, 5.1, 30.0], [20.0, 0.0, 30.0]])
    assert outside(goals, ko, 3.0).tolist() == [False, True, True, True]
