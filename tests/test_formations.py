"""Formation shapes: goal counts, spacing, placement, heading, and rejection of bad specs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swarmgcs.formations import (
    SHAPES,
    FormationError,
    FormationSpec,
    goal_count,
    goals,
    min_goal_separation,
    parse_offsets_csv,
    read_offsets_csv,
    triangle_rows,
)

GENERATED = [s for s in SHAPES if s != "custom"]


def _pairwise_min(g: np.ndarray) -> float:
    d = np.linalg.norm(g[:, None, :] - g[None, :, :], axis=2)
    return float(d[np.triu_indices(len(g), 1)].min())


def test_square_of_20_is_four_rows_of_five_at_5m_and_30m():
    g = goals(FormationSpec(), 20)
    assert g.shape == (20, 3)
    assert np.allclose(g[:, 2], 30.0)
    xs = np.unique(np.round(g[:, 0], 9))
    ys = np.unique(np.round(g[:, 1], 9))
    assert np.allclose(xs, [-10, -5, 0, 5, 10])
    assert np.allclose(ys, [-7.5, -2.5, 2.5, 7.5])
    assert len({(round(x, 6), round(y, 6)) for x, y in g[:, :2]}) == 20


@pytest.mark.parametrize("shape", GENERATED)
@pytest.mark.parametrize("n", [1, 2, 3, 5, 7, 20, 33, 100])
def test_every_shape_makes_n_goals_spacing_apart_centred(shape, n):
    spec = FormationSpec(shape=shape, spacing_m=4.0, centre=(12.0, -7.0), altitude_m=25.0,
                         heading_deg=30.0)
    g = goals(spec, n)
    assert g.shape == (n, 3)
    assert np.allclose(g[:, 2], 25.0)
    assert np.allclose(g[:, :2].mean(axis=0), [12.0, -7.0], atol=1e-9)
    if n >= 2:
        sep = _pairwise_min(g)
        assert sep == pytest.approx(4.0, rel=1e-9)
        assert min_goal_separation(g) == pytest.approx(sep, rel=1e-12)


def test_triangle_rows_are_filled_and_the_last_is_partial():
    assert triangle_rows(1) == [1]
    assert triangle_rows(6) == [1, 2, 3]
    assert triangle_rows(20) == [1, 2, 3, 4, 5, 5]
    g = goals(FormationSpec(shape="triangle", spacing_m=5.0), 20)
    ys, counts = np.unique(np.round(g[:, 1], 6), return_counts=True)
    assert list(counts[::-1]) == [1, 2, 3, 4, 5, 5]  # apex (largest y, the front) first
    assert np.allclose(np.diff(ys), 5.0 * math.sqrt(3) / 2)


def test_heading_rotates_the_formation_clockwise_from_north():
    base = FormationSpec(shape="wedge", spacing_m=5.0, centre=(3.0, 4.0))
    g0 = goals(base, 9)
    g90 = goals(FormationSpec(shape="wedge", spacing_m=5.0, centre=(3.0, 4.0),
                              heading_deg=90.0), 9)
    # heading 0: the apex is the front-most (north) point; heading 90: the east-most
    assert np.argmax(g0[:, 1]) == 0
    assert np.argmax(g90[:, 0]) == 0
    # a 90 degree clockwise turn about the centre maps (dx, dy) -> (dy, -dx)
    d0 = g0[:, :2] - [3.0, 4.0]
    d90 = g90[:, :2] - [3.0, 4.0]
    assert np.allclose(d90, np.column_stack([d0[:, 1], -d0[:, 0]]), atol=1e-9)


def test_grid_rows_and_cols():
    assert goals(FormationSpec(shape="grid", rows=2, cols=3), 6).shape == (6, 3)
    # both given: M = rows * cols, whatever N is (eq. 3 allows M != N)
    spec = FormationSpec(shape="grid", rows=3, cols=3)
    assert goal_count(spec, 5) == 9
    assert goals(spec, 5).shape == (9, 3)
    # one given: the other holds N
    g = goals(FormationSpec(shape="grid", rows=2), 7)
    assert g.shape == (7, 3)
    assert len(np.unique(np.round(g[:, 1], 6))) == 2
    g = goals(FormationSpec(shape="grid", cols=2), 7)
    assert len(np.unique(np.round(g[:, 1], 6))) == 4


def test_circle_and_line_geometry():
    g = goals(FormationSpec(shape="circle", spacing_m=5.0, centre=(1.0, 2.0)), 12)
    r = np.linalg.norm(g[:, :2] - [1.0, 2.0], axis=1)
    assert np.allclose(r, 5.0 / (2 * math.sin(math.pi / 12)))
    line = goals(FormationSpec(shape="line", spacing_m=5.0), 4)
    assert np.allclose(line[:, 1], 0.0)  # heading 0: abreast, across north
    assert np.allclose(np.sort(line[:, 0]), [-7.5, -2.5, 2.5, 7.5])


def test_custom_offsets_are_rotated_and_placed_but_not_recentred():
    spec = FormationSpec(shape="custom", offsets=((0, 0), (10, 0), (0, 10, 2)),
                         centre=(100.0, 50.0), altitude_m=20.0, heading_deg=180.0)
    assert goal_count(spec, 20) == 3
    g = goals(spec, 20)
    assert np.allclose(g, [[100, 50, 20], [90, 50, 20], [100, 40, 22]], atol=1e-9)


def test_offsets_from_csv(tmp_path):
    text = "# my shape\nx,y,z\n0,0\n5, 0, 1\n\n0,5\n"
    offs = parse_offsets_csv(text)
    assert offs == ((0.0, 0.0, 0.0), (5.0, 0.0, 1.0), (0.0, 5.0, 0.0))
    path = tmp_path / "shape.csv"
    path.write_text(text)
    assert read_offsets_csv(path) == offs
    with pytest.raises(FormationError, match=r"shape\.csv:3"):
        path.write_text("x,y\n1,2\n1,two\n")
        read_offsets_csv(path)
    with pytest.raises(FormationError, match="cannot read"):
        read_offsets_csv(tmp_path / "missing.csv")


def test_spacing_inside_the_safety_radius_is_rejected_with_the_numbers():
    with pytest.raises(FormationError, match=r"2\.50 m apart.*r_s = 3\.00 m.*at least 3\.00 m"):
        goals(FormationSpec(shape="circle", spacing_m=2.5), 10)
    with pytest.raises(FormationError, match="safety radius"):
        goals(FormationSpec(shape="custom", offsets=((0, 0), (1, 1))), 2)
    with pytest.raises(FormationError, match=r"r_s = 6\.00 m"):
        goals(FormationSpec(spacing_m=5.0), 20, safety_radius_m=6.0)
    # exactly r_s apart is allowed (repulsion is zero there); no check when asked
    assert goals(FormationSpec(spacing_m=3.0), 20).shape == (20, 3)
    assert goals(FormationSpec(spacing_m=1.0), 20, safety_radius_m=None).shape == (20, 3)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(shape="hexagon"), "unknown formation shape 'hexagon'"),
        (dict(spacing_m=-1.0), "spacing must be positive"),
        (dict(spacing_m=float("nan")), "spacing must be finite"),
        (dict(altitude_m=-5.0), "altitude must be >= 0"),
        (dict(centre=(1.0,)), "centre must be two numbers"),
        (dict(rows=2), "rows/cols apply to shape 'grid' only"),
        (dict(shape="grid", rows=0), "rows must be a positive integer"),
        (dict(shape="custom"), "needs 'offsets'"),
        (dict(shape="custom", offsets=((1, 2, 3, 4),)), "offset 0 must be 2 or 3"),
        (dict(offsets=((1, 2),)), "offsets apply to shape 'custom' only"),
    ],
)
def test_bad_specs_are_rejected_with_a_message(kwargs, match):
    with pytest.raises(FormationError, match=match):
        FormationSpec(**kwargs)


def test_formation_error_is_a_value_error_and_n_must_be_positive():
    assert issubclass(FormationError, ValueError)
    with pytest.raises(FormationError, match="positive integer"):
        goals(FormationSpec(), 0)
