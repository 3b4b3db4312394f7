"""Formation shapes -> goal positions, local ENU metres (x east, y north, z up).

A :class:`FormationSpec` names a shape and where to put it; :func:`goals` turns it
into one goal position per slot. Shapes are laid out in the *formation frame*
(x_f to the formation's right, y_f toward its front, z up), centred on their
centroid, then rotated by the heading and moved to ``centre`` and ``altitude_m``.

Heading is a compass heading: degrees clockwise from north, the direction the
formation's front faces. Heading 0 makes the formation frame the ENU frame
(right = east, front = north), so a square at heading 0 is aligned with the axes.

Shapes (``spacing_m`` is the nearest-neighbour distance in every generated shape):

``square``    the most square grid that holds N: cols = ceil(sqrt(N)) per row,
              rows = ceil(N / cols); 20 vehicles make 4 rows of 5 (20 m x 15 m at 5 m).
``grid``      ``rows`` x ``cols`` as given; with only one of them the other is the
              smallest that holds N; with neither it is ``square``.
``triangle``  filled triangular rows of 1, 2, 3, ... on an equilateral lattice, apex
              at the front; rows are added until they hold N, and the last row takes
              its lattice slots nearest its middle (ties toward +x_f), so the spacing
              stays exact: 20 vehicles make rows 1, 2, 3, 4, 5 and 5 of 6 slots.
``circle``    N points evenly on a circle whose chord between neighbours is the
              spacing, the first at the front; one vehicle sits at the centre.
``line``      line abreast: N points across the heading (along x_f).
``wedge``     a V with its apex at the front and two arms going back at 45 degrees
              either side of the rear axis; the right arm takes the odd one out.
``custom``    ``offsets``: (x_f, y_f) or (x_f, y_f, z_f) metres in the formation
              frame, relative to ``centre`` and ``altitude_m``, taken as given (not
              re-centred, not scaled by the spacing). From a mission table or a CSV
              file (:func:`read_offsets_csv`).

Goal counts (paper eq. 3 allows M != N): every shape makes exactly N goals for N
vehicles, except a ``grid`` with both ``rows`` and ``cols`` (M = rows * cols) and
``custom`` (M = number of offsets). :func:`goal_count` says which; the assignment
leaves goals empty or vehicles unassigned.

Every goal set is checked against the safety radius: goals closer together than
r_s would sit inside each other's repulsion (control.py) and the formation could
never settle, so :func:`goals` rejects them with a :class:`FormationError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

SHAPES = ("square", "grid", "triangle", "circle", "line", "wedge", "custom")
"""The shape names a mission may use (``shape = "..."``)."""

DEFAULT_SAFETY_RADIUS_M = 3.0
"""r_s, m: the repulsion's safety radius; the same default as control.LawParams.r_s."""

WEDGE_HALF_ANGLE_DEG = 45.0
"""Angle of each wedge arm from the formation's rear axis, degrees."""


class FormationError(ValueError):
    """A formation spec is malformed or its goals are too close for the safety radius."""


def _finite(name: str, value: object) -> float:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise FormationError(f"formation {name} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise FormationError(f"formation {name} must be finite, got {value!r}")
    return x


def _count(name: str, value: object) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise FormationError(f"formation {name} must be a positive integer, got {value!r}")
    return int(value)


def _offsets_tuple(offsets: object) -> tuple[tuple[float, float, float], ...]:
    try:
        rows = list(offsets)  # type: ignore[call-overload]
    except TypeError:
        raise FormationError(f"custom formation offsets must be a list, got {offsets!r}") from None
    out = []
    for k, row in enumerate(rows):
        try:
            vals = [float(x) for x in row]
        except (TypeError, ValueError):
            raise FormationError(
                f"custom formation offset {k} must be 2 or 3 numbers (x, y[, z]) m, got {row!r}"
            ) from None
        if len(vals) not in (2, 3) or not all(math.isfinite(x) for x in vals):
            raise FormationError(
                f"custom formation offset {k} must be 2 or 3 finite numbers (x, y[, z]) m, "
                f"got {row!r}"
            )
        out.append((vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0))
    if not out:
        raise FormationError("custom formation needs at least one offset")
    return tuple(out)


@dataclass(frozen=True)
class FormationSpec:
    """Where and in what shape the swarm should fly (one mission formation table)."""

    shape: str = "square"
    """One of :data:`SHAPES`."""
    spacing_m: float = 5.0
    """m: nearest-neighbour distance of generated shapes (unused by ``custom``)."""
    heading_deg: float = 0.0
    """deg, compass (clockwise from north): the direction the formation's front faces."""
    centre: tuple[float, float] = (0.0, 0.0)
    """(x, y) m, local ENU: the goals' horizontal centroid (``custom``: the offsets' origin)."""
    altitude_m: float = 30.0
    """m above the local origin (ENU z) of the formation plane."""
    rows: int | None = None
    """``grid`` only: number of rows (across the heading), front to back."""
    cols: int | None = None
    """``grid`` only: vehicles per row."""
    offsets: tuple[tuple[float, float, float], ...] | None = None
    """``custom`` only: (x_f, y_f, z_f) m in the formation frame (2-element rows get z_f = 0)."""

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise FormationError(
                f"unknown formation shape {self.shape!r}; expected one of {', '.join(SHAPES)}"
            )
        spacing = _finite("spacing", self.spacing_m)
        if spacing <= 0.0:
            raise FormationError(f"formation spacing must be positive, got {self.spacing_m!r} m")
        altitude = _finite("altitude", self.altitude_m)
        if altitude < 0.0:
            raise FormationError(f"formation altitude must be >= 0 m, got {self.altitude_m!r}")
        try:
            cx, cy = self.centre
        except (TypeError, ValueError):
            raise FormationError(
                f"formation centre must be two numbers (x, y) m, got {self.centre!r}"
            ) from None
        rows, cols = _count("rows", self.rows), _count("cols", self.cols)
        if self.shape != "grid" and (rows is not None or cols is not None):
            raise FormationError(
                f"rows/cols apply to shape 'grid' only, not {self.shape!r}"
            )
        if self.shape == "custom":
            if self.offsets is None:
                raise FormationError("custom formation needs 'offsets' (a list of [x, y(, z)] m)")
            offsets = _offsets_tuple(self.offsets)
        elif self.offsets is not None:
            raise FormationError(f"offsets apply to shape 'custom' only, not {self.shape!r}")
        else:
            offsets = None
        set_ = object.__setattr__
        set_(self, "spacing_m", spacing)
        set_(self, "heading_deg", _finite("heading", self.heading_deg))
        set_(self, "centre", (_finite("centre x", cx), _finite("centre y", cy)))
        set_(self, "altitude_m", altitude)
        set_(self, "rows", rows)
        set_(self, "cols", cols)
        set_(self, "offsets", offsets)


def goal_count(spec: FormationSpec, n: int) -> int:
    """Number of goals M the spec makes for n vehicles (n unless the spec fixes its size)."""
    if spec.shape == "custom":
        assert spec.offsets is not None
        return len(spec.offsets)
    if spec.shape == "grid" and spec.rows is not None and spec.cols is not None:
        return spec.rows * spec.cols
    return n


def _rows_layout(counts: list[int], capacity: list[int], pitch_x: float, pitch_y: float):
    """Rows front to back; row r holds counts[r] of its capacity[r] lattice slots, centred."""
    pts = []
    for r, (m, cap) in enumerate(zip(counts, capacity, strict=True)):
        slots = (np.arange(cap) - (cap - 1) / 2.0) * pitch_x
        # the m slots nearest the middle; ties (equal |x|) go to +x first
        order = np.lexsort((-slots, np.abs(slots)))
        xs = np.sort(slots[order[:m]])
        pts.extend((x, -r * pitch_y) for x in xs)
    return np.array(pts, dtype=float).reshape(-1, 2)


def grid_shape(n: int, rows: int | None = None, cols: int | None = None) -> tuple[int, int]:
    """(rows, cols) of the grid for n vehicles; the most square grid when neither is given."""
    if rows is None and cols is None:
        cols = math.ceil(math.sqrt(n))
        rows = math.ceil(n / cols)
    elif cols is None:
        assert rows is not None
        cols = math.ceil(n / rows)
    elif rows is None:
        rows = math.ceil(n / cols)
    return rows, cols


def triangle_rows(n: int) -> list[int]:
    """Vehicles per triangle row, front (apex) first: 1, 2, 3, ... and a partial last row."""
    counts, k = [], 1
    while sum(counts) < n:
        counts.append(min(k, n - sum(counts)))
        k += 1
    return counts


def _shape_offsets(spec: FormationSpec, n: int) -> np.ndarray:
    """(M, 2) m in the formation frame (x_f right, y_f front), centred on their centroid."""
    s = spec.spacing_m
    if spec.shape in ("square", "grid"):
        rows, cols = grid_shape(n, spec.rows, spec.cols)
        m = goal_count(spec, n)
        counts = [min(cols, m - r * cols) for r in range(rows)]
        counts = [c for c in counts if c > 0]
        xy = _rows_layout(counts, [cols] * len(counts), s, s)
    elif spec.shape == "triangle":
        counts = triangle_rows(n)
        xy = _rows_layout(counts, list(range(1, len(counts) + 1)), s, s * math.sqrt(3) / 2)
    elif spec.shape == "circle":
        if n == 1:
            xy = np.zeros((1, 2))
        else:
            radius = s / (2.0 * math.sin(math.pi / n))
            ang = math.pi / 2 - 2 * math.pi * np.arange(n) / n
            xy = radius * np.column_stack([np.cos(ang), np.sin(ang)])
    elif spec.shape == "line":
        xy = np.column_stack([(np.arange(n) - (n - 1) / 2.0) * s, np.zeros(n)])
    elif spec.shape == "wedge":
        a = math.radians(WEDGE_HALF_ANGLE_DEG)
        k = np.arange(n)
        rank = (k + 1) // 2  # 0 (apex), 1, 1, 2, 2, ...
        side = np.where(k % 2 == 1, 1.0, -1.0)  # odd k -> right arm
        xy = np.column_stack([side * rank * s * math.sin(a), -rank * s * math.cos(a)])
    else:  # pragma: no cover - SHAPES is checked in __post_init__
        raise FormationError(f"unknown formation shape {spec.shape!r}")
    return xy - xy.mean(axis=0)


def formation_to_enu(spec: FormationSpec, offsets_f: np.ndarray) -> np.ndarray:
    """(M, 3) m formation-frame offsets -> (M, 3) m local ENU goal positions."""
    h = math.radians(spec.heading_deg)
    right = np.array([math.cos(h), -math.sin(h)])  # ENU (x, y) of the formation's +x_f
    front = np.array([math.sin(h), math.cos(h)])  # ENU (x, y) of the formation's +y_f
    out = np.empty((offsets_f.shape[0], 3))
    out[:, :2] = (
        np.asarray(spec.centre) + offsets_f[:, :1] * right + offsets_f[:, 1:2] * front
    )
    out[:, 2] = spec.altitude_m + offsets_f[:, 2]
    return out


def min_goal_separation(goal_positions: np.ndarray) -> float:
    """Smallest distance (m) between any two of the (M, 3) goals; inf for M < 2."""
    g = np.asarray(goal_positions, dtype=float)
    if g.shape[0] < 2:
        return math.inf
    d, _ = cKDTree(g).query(g, k=2)
    return float(d[:, 1].min())


def check_spacing(
    goal_positions: np.ndarray, safety_radius_m: float, shape: str = "formation"
) -> None:
    """Raise FormationError if any two (M, 3) m goals are closer than safety_radius_m."""
    sep = min_goal_separation(goal_positions)
    if sep < safety_radius_m * (1.0 - 1e-9):
        raise FormationError(
            f"{shape} formation puts goals {sep:.2f} m apart, inside the safety radius "
            f"r_s = {safety_radius_m:.2f} m: increase its spacing to at least "
            f"{safety_radius_m:.2f} m (or lower r_s)"
        )


def goals(
    spec: FormationSpec, n: int, *, safety_radius_m: float | None = DEFAULT_SAFETY_RADIUS_M
) -> np.ndarray:
    """(M, 3) m local ENU goal positions of ``spec`` for n vehicles (M = goal_count(spec, n)).

    Raises FormationError when the goals are closer than ``safety_radius_m``
    (None skips the check) or the spec cannot hold n vehicles as asked.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise FormationError(f"number of vehicles must be a positive integer, got {n!r}")
    n = int(n)
    if spec.shape == "custom":
        assert spec.offsets is not None
        off = np.array(spec.offsets, dtype=float)
    else:
        xy = _shape_offsets(spec, n)
        off = np.column_stack([xy, np.zeros(xy.shape[0])])
    g = formation_to_enu(spec, off)
    if safety_radius_m is not None:
        check_spacing(g, safety_radius_m, spec.shape)
    return g


def parse_offsets_csv(text: str, source: str = "<csv>") -> tuple[tuple[float, float, float], ...]:
    """CSV text of 'x,y' or 'x,y,z' rows (m, formation frame) -> offsets for a custom spec.

    Blank lines and lines starting with '#' are skipped; so is a first line that is
    not numbers (a header).
    """
    rows: list[tuple[float, ...]] = []
    first = True
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cells = [c.strip() for c in line.split(",")]
        try:
            vals = tuple(float(c) for c in cells)
        except ValueError:
            if first:
                first = False
                continue
            raise FormationError(
                f"{source}:{lineno}: expected numbers 'x,y' or 'x,y,z' (m), got {line!r}"
            ) from None
        first = False
        if len(vals) not in (2, 3) or not all(math.isfinite(v) for v in vals):
            raise FormationError(
                f"{source}:{lineno}: expected 2 or 3 finite numbers 'x,y[,z]' (m), got {line!r}"
            )
        rows.append(vals)
    if not rows:
        raise FormationError(f"{source}: no offsets found")
    return _offsets_tuple(rows)


def read_offsets_csv(path: str | Path) -> tuple[tuple[float, float, float], ...]:
    """Read a custom formation's offsets from a CSV file (see :func:`parse_offsets_csv`)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise FormationError(f"cannot read formation offsets {p}: {exc.strerror}") from None
    return parse_offsets_csv(text, source=str(p))
