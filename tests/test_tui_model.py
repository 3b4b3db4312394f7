"""The TUI's model and rasters: pure functions on arrays, no Textual, no SITL (issue 7)."""

from __future__ import annotations

import math
import time
from collections import deque
from types import SimpleNamespace

import numpy as np
import pytest

from swarmgcs.geo import MissionFrame
from swarmgcs.link.gcs import EventKind, LinkEvent
from swarmgcs.link.modes import CopterMode
from swarmgcs.link.state import VehicleTable
from swarmgcs.mission import FormationStage, LandStage
from swarmgcs.runner import Status
from swarmgcs.tui.model import (
    EventFeed,
    History,
    LiveSource,
    Thresholds,
    VState,
    classify,
    compact_ids,
    demo_snapshot,
)
from swarmgcs.tui.widgets import map_raster, plot_raster, sort_order

TH = Thresholds()


def _classify(pos, goal=None, lost=None, batt=None, heard=None, tol=0.5, close=2.0):
    n = len(pos)
    pos = np.asarray(pos, dtype=float)
    goal = np.full((n, 3), np.nan) if goal is None else np.asarray(goal, dtype=float)
    lost = np.zeros(n, bool) if lost is None else np.asarray(lost)
    batt = np.full(n, 90.0) if batt is None else np.asarray(batt, dtype=float)
    heard = np.full(n, 0.05) if heard is None else np.asarray(heard, dtype=float)
    return classify(pos, goal, lost, batt, heard, tolerance_m=tol, close_m=close, thresholds=TH)


def test_classify_picks_the_worst_state_of_each_vehicle():
    pos = [[0, 0, 10], [1.5, 0, 10], [20, 0, 10], [40, 0, 10], [60, 0, 10], [80, 0, 10]]
    goal = [[0, 0, 10], [1.5, 0, 10], [20, 0, 10], [40, 0, 10], [60, 0, 10], [80, 9, 10]]
    state, nearest = _classify(pos, goal, lost=[0, 0, 1, 0, 0, 0], batt=[90, 90, 90, 10, 90, 90],
                               heard=[0.05, 0.05, 9.0, 0.05, 3.0, 0.05])
    assert [VState(s) for s in state] == [VState.TOO_CLOSE, VState.TOO_CLOSE, VState.LOST,
                                          VState.LOW_BATTERY, VState.LAGGING, VState.LAGGING]
    assert nearest[0] == pytest.approx(1.5) and nearest[1] == pytest.approx(1.5)
    assert math.isinf(nearest[2])  # a lost vehicle does not count for separation
    assert nearest[3] == pytest.approx(20.0)


def test_classify_ground_vehicles_are_never_too_close_and_lag_is_relative():
    # on the ground (z < 1 m) 0.5 m apart: not "too close" (the runner counts airborne only)
    state, nearest = _classify([[0, 0, 0], [0.5, 0, 0]])
    assert list(state) == [0, 0] and np.isinf(nearest).all()
    # all far from their goals (a transition just began): nobody lags behind the others
    pos = np.array([[0, 0, 10], [10, 0, 10], [20, 0, 10]], float)
    state, _ = _classify(pos, pos + [12, 0, 0])
    assert list(state) == [0, 0, 0]
    # one 2 m off while the others sit on their goals: 2 m > 3 x max(0.5 tolerance, 0)
    state, _ = _classify(pos, pos + [[0, 0, 0], [0, 0, 0], [2, 0, 0]])
    assert list(state) == [0, 0, VState.LAGGING]
    state, _ = _classify(pos, pos + [[0, 0, 0], [0, 0, 0], [1.4, 0, 0]])
    assert list(state) == [0, 0, 0]


def test_compact_ids():
    assert compact_ids([3, 1, 2, 7, 9, 10, 10]) == "1-3, 7, 9-10"
    assert compact_ids(range(0, 40, 2), limit=3) == "0, 2, 4, ... (20)"
    assert compact_ids([]) == ""


def test_history_keeps_a_window_and_survives_overflow():
    h = History(capacity=100)
    for k in range(1000):
        h.append(k * 0.5, k, 2 * k, math.nan)
    w = h.window(10.0)
    assert w.t[-1] == pytest.approx(499.5) and w.t[0] == pytest.approx(489.5)
    assert np.all(np.diff(w.t) > 0) and w.rms_m[-1] == 999 and w.max_m[-1] == 1998
    h.append(499.5, -1, -1, 3.0)  # the same instant again: replaced, not duplicated
    assert h.window(0.0).rms_m.tolist() == [-1]


def _gcs(table=None, now=100.0):
    return SimpleNamespace(table=table or VehicleTable(), now=lambda: now, events=deque(),
                           statustext=deque(maxlen=5), config=SimpleNamespace(lost_timeout=5.0))


def test_event_feed_groups_statustext_and_link_events_and_orders_by_time():
    gcs = _gcs()
    feed = EventFeed()
    for s in range(1, 5):
        gcs.statustext.append((99.0, s, 6, "Arming motors"))
    gcs.statustext.append((99.5, 3, 4, "Battery low"))
    gcs.events.extend(LinkEvent(EventKind.LOST, s, 98.0) for s in (7, 8, 9))
    feed.push_runner("stage", {"text": "stage 2/3: square", "mission_t": 12.0})
    feed.drain(gcs, 12.5, to_mission=lambda t: t - 90.0)
    texts = [(e.t, e.level, e.text) for e in feed.lines]
    assert texts == [
        (8.0, 2, "lost vehicles 7-9 (silent)"),
        (9.0, 0, "[1-4] Arming motors"),
        (9.5, 2, "[3] Battery low"),
        (12.0, 1, "stage 2/3: square"),
    ]
    # only new items next time, even after the deque (maxlen 5) dropped old ones
    for s in range(10, 16):
        gcs.statustext.append((100.0, s, 3, "EKF failsafe"))
    feed.drain(gcs, 13.0, to_mission=lambda t: t - 90.0)
    assert [e.text for e in feed.lines][4:] == ["[11-15] EKF failsafe"]  # 10 fell off
    assert [e.seq for e in feed.lines] == [1, 2, 3, 4, 5]


def test_the_safety_rules_acting_are_warnings_in_the_event_pane():
    feed = EventFeed()
    for kind in ("fence", "battery", "degraded", "arm_refused", "vehicles_failed", "assign"):
        feed.push_runner(kind, {"text": kind, "mission_t": 1.0})
    feed.drain(_gcs(), 1.0, to_mission=lambda t: t)
    level = {e.text: e.level for e in feed.lines}
    assert level == {"fence": 2, "battery": 2, "degraded": 2, "arm_refused": 2,
                     "vehicles_failed": 2, "assign": 0}  # fmt: skip


def test_live_source_snapshot_from_a_table_and_a_runner_status():
    frame = MissionFrame(47.0, 8.0, 0.0)
    table = VehicleTable(frame)
    for s in (1, 2, 3):
        table.add(s)
    lat, lon, _ = frame.from_local(np.array([[0.0, 0.0, 0], [10.0, 0.0, 0], [0.0, 1.0, 0]]))
    # write the rows as the link does (scalar stores into the full-capacity arrays)
    table.store["lat"][:3], table.store["lon"][:3] = lat, lon
    table.store["alt_rel"][:3] = [10.0, 10.0, 0.0]
    table.position_version += 1
    table.store["armed"][:3] = [True, True, False]
    table.store["mode"][:3] = [CopterMode.GUIDED, CopterMode.GUIDED, CopterMode.LAND]
    table.store["battery_remaining"][:3] = [80.0, 15.0, 70.0]
    table.store["last_heard"][:3] = [99.9, 99.9, 99.9]
    table.store["lost"][2] = True
    table.store["gps_fix"][:3] = 3
    gcs = _gcs(table)
    stages = (FormationStage("formation", tolerance=0.7, name="sq"), LandStage("land"))
    mission = SimpleNamespace(name="m", stages=stages, law=SimpleNamespace(T=0.1),
                              safety=SimpleNamespace(abort_separation=1.0))
    goals = np.array([[0.0, 0.0, 10.0], [10.0, 0.0, 10.0], [0.0, 1.0, 10.0]])
    status = Status(stage="sq", stage_index=0, elapsed_s=5.0, rms_error_m=0.3, max_error_m=0.4,
                    min_separation_m=10.0, vehicles=3, goals=goals, starts=goals - [5, 0, 0])
    runner = SimpleNamespace(mission=mission, status=status, rows=np.arange(3), on_event=None,
                             now=lambda: 5.0, speedup=1.0)
    snap = LiveSource(gcs, runner).snapshot()
    assert snap.mode == "fly" and snap.stage == "sq" and snap.tolerance_m == 0.7
    assert snap.sysid.tolist() == [1, 2, 3] and snap.mode_label == ("GUIDED", "GUIDED", "LAND")
    np.testing.assert_allclose(snap.position[:, 0], [0.0, 10.0, 0.0], atol=0.01)
    np.testing.assert_allclose(snap.to_goal_m[:2], [0.0, 0.0], atol=0.01)
    assert [VState(s) for s in snap.state] == [VState.OK, VState.LOW_BATTERY, VState.LOST]
    assert snap.heard_s[0] == pytest.approx(0.1) and snap.ready == 2 and snap.lost_count == 1
    assert snap.on_ground.tolist() == [False, False, True]
    assert snap.armed_or_flying_ids() == [1, 2]
    table.store["alt_rel"][0] = 11.0  # the snapshot is a copy, not a view
    assert snap.alt[0] == 10.0
    # outside a formation stage there is no goal to show
    status.stage_index, status.stage = 1, "land"
    snap = LiveSource(gcs, runner).snapshot()
    assert np.isnan(snap.goal).all() and math.isnan(snap.tolerance_m)


# ------------------------------------------------------------------------ rasters
def test_map_places_vehicles_north_up_and_labels_trouble_first():
    snap = demo_snapshot(20)
    r = map_raster(snap, 80, 24)
    # east is right, north is up
    east = int(snap.sysid[np.argmax(snap.position[:, 0])])
    west = int(snap.sysid[np.argmin(snap.position[:, 0])])
    north = int(snap.sysid[np.argmax(snap.position[:, 1])])
    south = int(snap.sysid[np.argmin(snap.position[:, 1])])
    assert r.cell_of[east][1] > r.cell_of[west][1] + 40
    assert r.cell_of[north][0] < r.cell_of[south][0] - 10
    # the scale fits the swarm with the aspect of a terminal cell (2:1)
    span = snap.position[:, :2].max(axis=0) - snap.position[:, :2].min(axis=0)
    assert span[0] / r.metres_per_col <= 80 and span[1] / (2 * r.metres_per_col) <= 24
    assert r.chars[r.cell_of[3]] == "✕" and r.chars[r.cell_of[9]] == "◉"
    assert len(r.labelled) == 20  # 20 vehicles: every id fits


def test_map_with_1000_vehicles_stays_readable_and_fast():
    snap = demo_snapshot(1000, spacing_m=3.0)
    t0 = time.perf_counter()
    r = map_raster(snap, 100, 30)
    took = time.perf_counter() - t0
    assert took < 0.1, took
    trouble = set(snap.sysid[snap.state > 0].tolist())
    assert len(trouble) >= 5
    # every vehicle in trouble is named: beside it, or listed where it found no room
    assert trouble == (r.labelled & trouble) | set(r.unnamed_trouble)
    assert {3, 5, 7} <= r.labelled  # the lost, the low battery and the lagging one
    assert len(r.labelled) < 300  # and the rest only where there is room
    text = "".join(r.chars.ravel().tolist())
    assert any(d in text for d in "23456789#")  # crowded cells show a count


def test_plot_draws_the_threshold_line_where_it_belongs_and_breaks_on_gaps():
    t = np.arange(0.0, 60.0, 0.5)
    v = np.where((t > 20) & (t < 30), np.nan, 4.0)
    r = plot_raster(t, [v], [2.0], width=67, height=9)  # 60 cells x 8 rows of braille
    assert r.y_max == 5.0  # 4.0 * 1.05 -> 5
    body = r.styles[:8, 7:]
    thr_rows = {int(y) for y in np.flatnonzero((body == 1).any(axis=1))}
    series_rows = {int(y) for y in np.flatnonzero((body == 2).any(axis=1))}
    assert thr_rows == {4}  # 2.0 of 5.0 -> pixel 18 of 32 -> cell row 4
    assert series_rows == {1}  # 4.0 of 5.0 -> pixel 6 -> cell row 1
    gap_cols = np.flatnonzero((body == 2).any(axis=0) == 0)
    assert 8 <= gap_cols.size <= 11  # the NaN stretch (10 s of 60 s: 10 cells) stays empty
    assert "".join(r.chars[8]).strip().startswith("└0 s")


def test_sort_order_puts_trouble_first_and_unknowns_last():
    snap = demo_snapshot(20)
    order = sort_order(snap, "state")
    states = snap.state[order]
    assert list(states) == sorted(states, reverse=True)
    assert snap.sysid[order[0]] == 3  # lost
    batt = snap.battery_pct.copy()
    batt[0] = np.nan
    snap2 = demo_snapshot(20)
    object.__setattr__(snap2, "battery_pct", batt)
    order = sort_order(snap2, "batt")
    assert snap2.sysid[order[0]] == 5 and snap2.sysid[order[-1]] == 1


def test_a_vehicle_whose_position_is_not_believed_shows_held_unless_worse():
    pos = np.array([[0, 0, 10.0], [20, 0, 10.0], [40, 0, 10.0], [41, 0, 10.0]])
    state, _ = classify(pos, pos, np.array([0, 0, 1, 0]), np.full(4, 90.0), np.zeros(4),
                        tolerance_m=0.5, close_m=2.0, thresholds=TH,
                        held=np.array([0, 1, 1, 0]))  # fmt: skip
    assert [VState(s).label for s in state] == ["ok", "held", "LOST", "ok"]
    assert VState.LOW_BATTERY < VState.HELD < VState.TOO_CLOSE < VState.LOST
