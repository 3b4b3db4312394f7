"""Reading the simulator's truth log back (swarmgcs/truth.py)."""

from __future__ import annotations

import math

import pytest

from swarmgcs.truth import true_min_separation

HEADER = "t_s,sysid,lat,lon,alt_m,east_m,north_m,up_m\n"


def test_the_closest_approach_of_two_airborne_vehicles(tmp_path):
    rows = []
    for k in range(11):  # 1 s at 10 Hz: vehicle 2 flies past vehicle 1 at 1.5 m
        t = k / 10
        rows.append(f"{t},1,0,0,0,0.0,0.0,10.0")
        rows.append(f"{t},2,0,0,0,{-5.0 + k},1.5,10.0")
        rows.append(f"{t},3,0,0,0,0.2,0.0,0.5")  # on the ground beside vehicle 1: not counted
    path = tmp_path / "truth.csv"
    path.write_text(HEADER + "\n".join(rows) + "\n")
    sep = true_min_separation(path)
    assert sep.min_m == pytest.approx(1.5) and sep.t_s == pytest.approx(0.5)
    assert sep.pair == (1, 2) and sep.samples == 11


def test_an_empty_or_grounded_log_has_no_separation(tmp_path):
    path = tmp_path / "truth.csv"
    path.write_text(HEADER)
    assert math.isinf(true_min_separation(path).min_m)
    path.write_text(HEADER + "0.0,1,0,0,0,0,0,0.1\n0.0,2,0,0,0,1,0,0.1\n")
    sep = true_min_separation(path)
    assert math.isinf(sep.min_m) and math.isnan(sep.t_s) and sep.samples == 1
