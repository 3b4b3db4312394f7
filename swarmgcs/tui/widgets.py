"""The TUI's widgets: each draws a :class:`~swarmgcs.tui.model.Snapshot` and nothing else.

Every widget has ``show(snapshot, ...)``, called by the app's 5 Hz timer; it keeps the
snapshot, marks itself for repaint (never for a new layout) and draws lazily from it
through Textual's line API. The raster work is in pure functions (:func:`map_raster`,
:func:`plot_raster`, :func:`sort_order`) on numpy arrays, so 1000 vehicles cost about as
much as 20: the map bins vehicles into cells, the table formats only the visible rows.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from rich.segment import Segment
from rich.style import Style
from rich.text import Text
from textual import events
from textual.binding import Binding, BindingType
from textual.geometry import Size
from textual.message import Message
from textual.scroll_view import ScrollView
from textual.strip import Strip
from textual.widget import Widget
from textual.widgets import RichLog

from .model import Snapshot, VState

__all__ = [
    "COLUMNS",
    "STATE_STYLE",
    "EventPane",
    "MapRaster",
    "StatusBar",
    "SwarmMap",
    "TimePlot",
    "VehicleGrid",
    "map_raster",
    "plot_raster",
    "sort_order",
]

STATE_COLOUR = {
    VState.OK: "green3",
    VState.LAGGING: "yellow",
    VState.LOW_BATTERY: "magenta",
    VState.HELD: "dark_orange",
    VState.TOO_CLOSE: "bright_red",
    VState.LOST: "red",
}
STATE_STYLE = {s: Style(color=c, bold=s >= VState.TOO_CLOSE) for s, c in STATE_COLOUR.items()}
STATE_GLYPH = {
    VState.OK: "●",
    VState.LAGGING: "●",
    VState.LOW_BATTERY: "●",
    VState.HELD: "◌",
    VState.TOO_CLOSE: "◉",
    VState.LOST: "✕",
}
LEVEL_STYLE = [
    Style(dim=True),
    Style(color="cyan"),
    Style(color="yellow"),
    Style(color="red", bold=True),
]


def _strip_from_cells(chars: np.ndarray, styles: np.ndarray, palette: Sequence[Style]) -> Strip:
    """One row of characters and style indices -> a Strip (runs of one style, one Segment)."""
    if chars.size == 0:
        return Strip([])
    cuts = np.flatnonzero(np.diff(styles)) + 1
    bounds = [0, *cuts.tolist(), chars.size]
    text = "".join(chars.tolist())
    segs = [Segment(text[a:b], palette[int(styles[a])]) for a, b in itertools.pairwise(bounds)]
    return Strip(segs, chars.size)


def _nice_step(x: float) -> float:
    """The 1-2-5 number nearest below ``x`` (x > 0)."""
    e = math.floor(math.log10(x))
    for m in (5.0, 2.0, 1.0):
        if m * 10**e <= x:
            return m * 10**e
    return 10**e


def _nice_ceil(x: float) -> float:
    """A round number >= x for an axis top (1, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10 x 10^k)."""
    if not math.isfinite(x) or x <= 0:
        return 1.0
    e = math.floor(math.log10(x))
    for m in (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0):
        if m * 10**e >= x * (1 - 1e-9):
            return m * 10**e
    return 10 ** (e + 1)


# =============================================================================== header
class StatusBar(Widget):
    """Two lines: mission, stage, time, T, ticks and overruns; vehicles ready / lost, the
    formation error and separation now, PAUSED and the mission's result."""

    DEFAULT_CSS = "StatusBar { height: 2; padding: 0 1; background: $panel; }"

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.snap: Snapshot | None = None

    def show(self, snap: Snapshot) -> None:
        self.snap = snap
        self.refresh()

    def render(self) -> Text:
        s = self.snap
        if s is None:
            return Text("waiting for the first snapshot ...")
        t = Text(no_wrap=True, overflow="ellipsis")
        t.append("swarmgcs ", "bold")
        t.append(s.mission, "bold cyan")
        if s.mode == "fly":
            t.append(f"   stage {s.stage_index + 1}/{s.stage_count} ")
            t.append(s.stage, "bold")
        else:
            t.append("   monitor (no mission)", "bold")
        t.append(f"   t {s.elapsed_s:7.1f} s")
        if math.isfinite(s.period_s):
            t.append(f"   T {s.period_s:.3f} s   ticks {s.ticks}   overruns ")
            t.append(str(s.overruns), "bold red" if s.overruns else "")
        if s.paused:
            t.append("   PAUSED", "bold black on yellow")
        if s.result is not None:
            ok = s.result == "ok"
            t.append(f"   mission ended: {s.result}", "bold green" if ok else "bold red")
        t.append("\n")
        t.append(f"vehicles {s.n}   ready {s.ready}   lost ")
        t.append(str(s.lost_count), "bold red" if s.lost_count else "")
        trouble = [(st, s.count(st)) for st in VState if st is not VState.OK]
        bad = [(st, k) for st, k in trouble if k]
        t.append("   trouble ")
        if not bad:
            t.append("none", STATE_STYLE[VState.OK])
        for i, (st, k) in enumerate(bad):
            t.append(("" if i == 0 else " ") + f"{st.label} {k}", STATE_STYLE[st])
        t.append(f"   RMS {_fmt(s.rms_m, 2)} m   max {_fmt(s.max_m, 2)} m   min sep ")
        low = math.isfinite(s.min_sep_m) and s.min_sep_m < s.close_m
        t.append(f"{_fmt(s.min_sep_m, 2)} m", "bold red" if low else "")
        return t


def _fmt(x: float, digits: int = 1, width: int = 0) -> str:
    if x is None or not math.isfinite(x):
        return "-".rjust(width)
    return f"{x:{width}.{digits}f}"


# =============================================================================== plots
_BRAILLE = np.array([[0x01, 0x08], [0x02, 0x10], [0x04, 0x20], [0x40, 0x80]], dtype=np.uint8)
"""Bit of the dot at (row 0-3, column 0-1) of a braille cell."""


@dataclass(frozen=True, eq=False)
class PlotRaster:
    chars: np.ndarray
    """(rows, cols) one character each: braille dots, axis labels."""
    styles: np.ndarray
    """(rows, cols) index into the plot's palette: 0 axis, 1 threshold, 2.. the series."""
    y_max: float
    t_min: float
    t_max: float


def plot_raster(
    t: np.ndarray,
    series: Sequence[np.ndarray],
    thresholds: Sequence[float],
    width: int,
    height: int,
    *,
    window_s: float = 120.0,
    lower: Sequence[bool] = (),
) -> PlotRaster:
    """Draw time series as braille dots (2 x 4 per cell) with dotted threshold lines.

    y runs from 0 to a round number above every visible value and threshold; per pixel
    column a series keeps its largest sample (its smallest where ``lower[k]``, so a dip
    in separation is never hidden). The first 7 columns hold the y labels, the last row
    the time labels.
    """
    label_w = 7
    pw, ph = max(1, width - label_w), max(1, height - 1)
    px, py = 2 * pw, 4 * ph
    chars = np.full((height, width), " ", dtype="<U1")
    styles = np.zeros((height, width), dtype=np.int8)
    t = np.asarray(t, dtype=float)
    t_max = float(t[-1]) if t.size else 0.0
    t_min = max(float(t[0]) if t.size else 0.0, t_max - window_s)
    if t_max - t_min < 1.0:
        t_min = t_max - 1.0
    keep = t >= t_min
    vals = [np.asarray(s, dtype=float)[keep] for s in series]
    finite = [v[np.isfinite(v)] for v in vals]
    tops = [float(v.max()) for v in finite if v.size]
    top = max([*tops, *(x for x in thresholds if math.isfinite(x)), 0.0])
    y_max = _nice_ceil(top * 1.05)
    bits = np.zeros((len(series) + 1, ph, pw), dtype=np.uint8)

    def dots(layer: int, xs: np.ndarray, ys: np.ndarray) -> None:
        ok = (xs >= 0) & (xs < px) & (ys >= 0) & (ys < py)
        xs, ys = xs[ok], ys[ok]
        np.bitwise_or.at(bits[layer], (ys // 4, xs // 2), _BRAILLE[ys % 4, xs % 2])

    def y_pixel(v: np.ndarray) -> np.ndarray:
        return np.rint((1.0 - np.clip(v, 0.0, y_max) / y_max) * (py - 1)).astype(np.int64)

    for value in thresholds:
        if math.isfinite(value):
            xs = np.arange(0, px, 3)
            dots(0, xs, np.full(xs.size, y_pixel(np.array([value]))[0]))
    tt = t[keep]
    x_of = np.rint((tt - t_min) / (t_max - t_min) * (px - 1)).astype(np.int64)
    for k, v in enumerate(vals):
        low = k < len(lower) and lower[k]
        col = np.full(px, np.inf if low else -np.inf)
        good = np.isfinite(v)
        (np.minimum if low else np.maximum).at(col, x_of[good], v[good])
        gap = np.zeros(px, dtype=bool)  # a pixel column with samples, none of them finite
        gap[x_of[~good]] = True
        gap &= ~np.isfinite(col)
        xs = np.flatnonzero(np.isfinite(col))
        if xs.size == 0:
            continue
        ys = y_pixel(col[xs])
        dots(k + 1, xs, ys)
        # join successive samples (unless missing data lies between) so the line reads as one
        broken = np.cumsum(gap)[xs]
        for i in np.flatnonzero((np.diff(xs) > 1) | (np.abs(np.diff(ys)) > 1)).tolist():
            if broken[i + 1] != broken[i]:
                continue
            steps = int(max(xs[i + 1] - xs[i], abs(ys[i + 1] - ys[i]))) + 1
            f = np.linspace(0.0, 1.0, steps)
            dots(k + 1, np.rint(xs[i] + f * (xs[i + 1] - xs[i])).astype(np.int64),
                 np.rint(ys[i] + f * (ys[i + 1] - ys[i])).astype(np.int64))
    body = np.zeros((ph, pw), dtype=np.uint8)
    style = np.zeros((ph, pw), dtype=np.int8)
    for layer in range(bits.shape[0]):
        on = bits[layer] > 0
        body |= bits[layer]
        style[on] = layer + 1
    glyphs = np.array([chr(0x2800 + b) for b in range(256)], dtype="<U1")
    cells = np.where(body > 0, glyphs[body], " ")
    chars[:ph, label_w:] = cells
    styles[:ph, label_w:] = style
    for row in range(ph):
        if row in (0, ph // 2, ph - 1):
            v = y_max * (1.0 - row / max(1, ph - 1))
            label = f"{v:6.4g}"[:6].rjust(6) + "┤"
        else:
            label = "      │"
        chars[row, :label_w] = list(label)
    axis = f"{t_min:.0f} s".ljust(pw // 2) + f"{t_max:.0f} s".rjust(pw - pw // 2)
    chars[ph, label_w:] = list(axis[:pw].ljust(pw))
    chars[ph, :label_w] = list("      └")
    return PlotRaster(chars, styles, y_max, t_min, t_max)


class TimePlot(Widget):
    """One plot against mission time: series and horizontal threshold lines."""

    DEFAULT_CSS = "TimePlot { border: round $primary-darken-2; height: 1fr; }"

    def __init__(self, title: str, series_styles: Sequence[str], threshold_style: str = "red",
                 *, window_s: float = 120.0, **kw) -> None:
        super().__init__(**kw)
        self.border_title = title
        self.window_s = window_s
        self.palette = [Style(dim=True), Style.parse(threshold_style)] + [
            Style.parse(s) for s in series_styles
        ]
        self._data: tuple[np.ndarray, list[np.ndarray], list[float], list[bool]] | None = None
        self._strips: list[Strip] | None = None

    def show(self, t: np.ndarray, series: list[np.ndarray], thresholds: list[float],
             lower: Sequence[bool] = ()) -> None:
        self._data = (t, series, thresholds, list(lower))
        self._strips = None
        self.refresh()

    def on_resize(self, event: events.Resize) -> None:
        self._strips = None

    def render_line(self, y: int) -> Strip:
        w, h = self.size
        if self._strips is None or len(self._strips) != h:
            if self._data is None or w < 10 or h < 2:
                self._strips = [Strip.blank(w)] * h
            else:
                t, series, thresholds, lower = self._data
                r = plot_raster(t, series, thresholds, w, h, window_s=self.window_s, lower=lower)
                self._strips = [_strip_from_cells(r.chars[i], r.styles[i], self.palette)
                                for i in range(h)]
        return self._strips[y] if y < len(self._strips) else Strip.blank(w)


# =============================================================================== the map
@dataclass(frozen=True, eq=False)
class MapRaster:
    chars: np.ndarray
    """(rows, cols) characters."""
    styles: np.ndarray
    """(rows, cols) index into MAP_PALETTE."""
    metres_per_col: float
    centre: tuple[float, float]
    cell_of: dict[int, tuple[int, int]]
    """sysid -> (row, col) where the vehicle is drawn (finite positions only)."""
    labelled: frozenset[int]
    """Vehicles whose id is written beside them."""
    unnamed_trouble: tuple[int, ...] = ()
    """Vehicles in trouble (worst first) whose id found no room on the map."""


CELL_ASPECT = 2.0
"""A terminal cell is about twice as tall as it is wide."""
_P_BLANK, _P_PATH, _P_GOAL, _P_LABEL = 0, 1, 2, 3
_P_STATE = 4  # + VState: the vehicle glyphs
_P_SELECTED = _P_STATE + len(VState)  # + VState: selected vehicles and their labels
_P_CURSOR = _P_SELECTED + len(VState)  # the vehicle under the table's cursor
MAP_PALETTE: list[Style] = (
    [Style(), Style(color="grey42"), Style(color="cyan", dim=True), Style(color="grey70")]
    + [STATE_STYLE[s] for s in VState]
    + [STATE_STYLE[s] + Style(bold=True, underline=True) for s in VState]
    + [Style(reverse=True, bold=True)]
)


def map_raster(
    snap: Snapshot,
    width: int,
    height: int,
    *,
    selected: frozenset[int] = frozenset(),
    cursor: int | None = None,
    path_limit: int = 60,
    label_budget: int = 400,
) -> MapRaster:
    """The top-down map as characters: paths (start -> goal, dotted), goals (+), vehicles
    (one glyph per cell coloured by the worst state in it; a digit when several share a
    cell) and ids beside vehicles where they fit, trouble first. North is up; the scale
    fits every vehicle and goal. All paths are drawn up to ``path_limit`` vehicles; above
    that only those of selected vehicles and vehicles in trouble.

    When more than a tenth of the occupied cells hold several vehicles (hundreds of
    vehicles in a small window) the map turns to braille: every vehicle and every goal
    is one of the 2 x 4 dots of its cell, so the formation's shape shows; vehicles in
    trouble keep their glyph and are named first."""
    chars = np.full((height, width), " ", dtype="<U1")
    styles = np.zeros((height, width), dtype=np.int8)
    pos = snap.position
    have = np.isfinite(pos[:, :2]).all(axis=1)
    goal_ok = np.isfinite(snap.goal[:, :2]).all(axis=1)
    pts = [pos[have, :2], snap.goal[goal_ok, :2]]
    allp = np.concatenate(pts) if any(p.size for p in pts) else np.zeros((0, 2))
    if allp.size == 0 or width < 3 or height < 3:
        return MapRaster(chars, styles, math.nan, (0.0, 0.0), {}, frozenset())
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    centre = (lo + hi) / 2.0
    span = np.maximum(hi - lo, 10.0) * 1.08 + 2.0
    mpc = max(span[0] / width, span[1] / (height * CELL_ASPECT))

    def to_frac(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fc = (xy[:, 0] - centre[0]) / mpc + width / 2.0
        fr = (centre[1] - xy[:, 1]) / (mpc * CELL_ASPECT) + height / 2.0
        return np.clip(fr, 0, height - 1e-6), np.clip(fc, 0, width - 1e-6)

    def to_cell(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fr, fc = to_frac(xy)
        return fr.astype(np.int64), fc.astype(np.int64)

    def to_dot(xy: np.ndarray) -> np.ndarray:
        """flat cell index * 256 + the braille bit of the point's dot in its cell"""
        fr, fc = to_frac(xy)
        r, c = fr.astype(np.int64), fc.astype(np.int64)
        bit = _BRAILLE[((fr - r) * 4).astype(np.int64), ((fc - c) * 2).astype(np.int64)]
        return (r * width + c) * 256 + bit

    state = snap.state.astype(np.int64)
    sysid = snap.sysid
    sel = np.isin(sysid, list(selected)) if selected else np.zeros(sysid.size, dtype=bool)
    # paths
    start_ok = np.isfinite(snap.start[:, :2]).all(axis=1) & goal_ok & have
    draw = start_ok if start_ok.sum() <= path_limit else start_ok & (sel | (state > 0))
    idx = np.flatnonzero(draw)[:path_limit]
    if idx.size:
        r0, c0 = to_cell(snap.start[idx, :2])
        r1, c1 = to_cell(snap.goal[idx, :2])
        steps = np.maximum(np.abs(r1 - r0), np.abs(c1 - c0)) + 1
        f = np.concatenate([np.linspace(0.0, 1.0, int(k)) for k in steps])
        rep = np.repeat(np.arange(idx.size), steps)
        rr = np.rint(r0[rep] + f * (r1 - r0)[rep]).astype(np.int64)
        cc = np.rint(c0[rep] + f * (c1 - c0)[rep]).astype(np.int64)
        chars[rr, cc] = "·"
        styles[rr, cc] = _P_PATH
    # vehicles: count and worst state per cell
    vid = np.flatnonzero(have)
    vr, vc = to_cell(pos[vid, :2])
    flat = vr * width + vc
    count = np.zeros(height * width, dtype=np.int64)
    worst = np.full(height * width, -1, dtype=np.int64)
    np.add.at(count, flat, 1)
    np.maximum.at(worst, flat, state[vid])
    anysel = np.zeros(height * width, dtype=bool)
    np.logical_or.at(anysel, flat, sel[vid])
    cells = np.flatnonzero(count)
    crowded = int((count > 1).sum()) > 0.1 * max(1, cells.size)
    glyphs = np.array([STATE_GLYPH[s] for s in VState], dtype="<U1")
    braille = np.array([chr(0x2800 + b) for b in range(256)], dtype="<U1")
    flat_chars, flat_styles = chars.reshape(-1), styles.reshape(-1)
    # goals: "+" (crowded: a dim dot each, so the formation's shape shows)
    if goal_ok.any():
        if crowded:
            dots = to_dot(snap.goal[goal_ok, :2])
            gbits = np.zeros(height * width, dtype=np.uint8)
            np.bitwise_or.at(gbits, dots // 256, (dots % 256).astype(np.uint8))
            gcells = np.flatnonzero(gbits)
            flat_chars[gcells] = braille[gbits[gcells]]
            flat_styles[gcells] = _P_GOAL
        else:
            gr, gc = to_cell(snap.goal[goal_ok, :2])
            chars[gr, gc] = "+"
            styles[gr, gc] = _P_GOAL
    k, w = count[cells], worst[cells]
    glyph = glyphs[w]
    if crowded:
        # one braille dot per vehicle, the cell coloured by its worst vehicle; a cell with a
        # vehicle in trouble shows that vehicle's glyph instead
        dots = to_dot(pos[vid, :2])
        vbits = np.zeros(height * width, dtype=np.uint8)
        np.bitwise_or.at(vbits, dots // 256, (dots % 256).astype(np.uint8))
        flat_chars[cells] = np.where(w > VState.OK, glyph, braille[vbits[cells]])
    else:
        first = np.full(height * width, -1, dtype=np.int64)
        first[flat[::-1]] = vid[::-1]
        ground = (w == VState.OK) & snap.on_ground[first[cells]]
        glyph = np.where(ground, "○", glyph)
        many = np.where(k < 10, k.astype(str), "#")
        flat_chars[cells] = np.where(k == 1, glyph, many)
    flat_styles[cells] = np.where(anysel[cells], _P_SELECTED, _P_STATE) + w
    cell_of = {int(sysid[i]): (int(r), int(c)) for i, r, c in zip(vid, vr, vc, strict=False)}
    # the cursor vehicle
    if cursor is not None and cursor in cell_of:
        r, c = cell_of[cursor]
        styles[r, c] = _P_CURSOR
    # labels: cursor, selected, then trouble (worst first), then the rest by id
    occupied = styles != _P_BLANK
    occupied &= styles != _P_PATH
    prio = np.lexsort((sysid[vid], -state[vid], ~sel[vid], sysid[vid] != (cursor or -1)))
    labelled = []
    for j in prio[:label_budget].tolist():
        i = int(vid[j])
        sid = int(sysid[i])
        r, c = int(vr[j]), int(vc[j])
        text = str(sid)
        n = len(text)
        for c0 in (c + 1, c - n):
            if c0 < 0 or c0 + n > width or occupied[r, c0 : c0 + n].any():
                continue
            chars[r, c0 : c0 + n] = list(text)
            st = int(state[i])
            if sid == cursor:
                styles[r, c0 : c0 + n] = _P_CURSOR
            elif sel[i]:
                styles[r, c0 : c0 + n] = _P_SELECTED + st
            else:
                styles[r, c0 : c0 + n] = _P_LABEL if st == VState.OK else _P_STATE + st
            occupied[r, max(0, c0 - 1) : c0 + n + 1] = True
            labelled.append(sid)
            break
    named = set(labelled)
    unnamed = [int(sysid[vid[j]]) for j in prio.tolist()
               if state[vid[j]] > 0 and int(sysid[vid[j]]) not in named]
    return MapRaster(chars, styles, float(mpc), (float(centre[0]), float(centre[1])), cell_of,
                     frozenset(labelled), tuple(unnamed))


class SwarmMap(Widget):
    """Top-down map of the swarm (north up) with a legend and a scale bar on the last line."""

    DEFAULT_CSS = "SwarmMap { border: round $primary-darken-2; height: 1fr; }"

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.border_title = "map (top-down, north up)"
        self.snap: Snapshot | None = None
        self.selected: frozenset[int] = frozenset()
        self.cursor: int | None = None
        self.raster: MapRaster | None = None
        self._strips: list[Strip] | None = None

    def show(self, snap: Snapshot, selected: frozenset[int] = frozenset(),
             cursor: int | None = None) -> None:
        self.snap, self.selected, self.cursor = snap, frozenset(selected), cursor
        self._strips = None
        self.refresh()

    def on_resize(self, event: events.Resize) -> None:
        self._strips = None

    def _build(self, w: int, h: int) -> list[Strip]:
        if self.snap is None or h < 3 or w < 10:
            return [Strip.blank(w)] * h
        snap = self.snap
        r = map_raster(snap, w, h - 1, selected=self.selected, cursor=self.cursor)
        if r.unnamed_trouble:  # room for the ids the map could not write: one line less
            r = map_raster(snap, w, h - 2, selected=self.selected, cursor=self.cursor)
        self.raster = r
        rows = r.chars.shape[0]
        strips = [_strip_from_cells(r.chars[i], r.styles[i], MAP_PALETTE) for i in range(rows)]
        if r.unnamed_trouble:
            state_of = dict(zip(snap.sysid.tolist(), snap.state.tolist(), strict=False))
            segs = [Segment("also in trouble: ", Style(bold=True))]
            for sid in r.unnamed_trouble:
                st = VState(int(state_of[sid]))
                segs.append(Segment(f"{STATE_GLYPH[st]}{sid} ", STATE_STYLE[st]))
            strips.append(Strip(segs).crop_extend(0, w, None))
        segs: list[Segment] = []
        for st in VState:
            segs += [Segment(STATE_GLYPH[st], STATE_STYLE[st]), Segment(f" {st.label} ")]
        segs += [Segment("+", MAP_PALETTE[_P_GOAL]), Segment(" goal "),
                 Segment("·", MAP_PALETTE[_P_PATH]), Segment(" path  ")]
        if math.isfinite(r.metres_per_col):
            metres = _nice_step(r.metres_per_col * max(6, w // 5))
            cols = max(2, round(metres / r.metres_per_col))
            segs += [Segment("├" + "─" * (cols - 2) + "┤", Style(bold=True)),
                     Segment(f" {metres:g} m")]
        else:
            segs += [Segment("no positions yet", Style(dim=True))]
        strips.append(Strip(segs).crop_extend(0, w, None))
        return strips

    def render_line(self, y: int) -> Strip:
        w, h = self.size
        if self._strips is None or len(self._strips) != h:
            self._strips = self._build(w, h)
        return self._strips[y] if y < len(self._strips) else Strip.blank(w)


# =============================================================================== the table
@dataclass(frozen=True)
class Column:
    key: str
    header: str
    width: int
    right: bool = True


COLUMNS: tuple[Column, ...] = (
    Column("id", "id", 5),
    Column("state", "state", 5, right=False),
    Column("mode", "mode", 9, right=False),
    Column("armed", "arm", 3, right=False),
    Column("gps", "gps", 6, right=False),
    Column("batt", "batt%", 5),
    Column("alt", "alt m", 6),
    Column("speed", "m/s", 5),
    Column("goal", "goal m", 6),
    Column("loss", "loss%", 5),
    Column("rej", "rej", 4),
    Column("heard", "heard s", 7),
)
_FIX = {0: "--", 1: "no", 2: "2D", 3: "3D", 4: "DG", 5: "RF", 6: "RX"}


def _sort_key(snap: Snapshot, key: str) -> np.ndarray:
    if key == "id":
        return snap.sysid
    if key == "state":
        return -snap.state.astype(np.int64)
    if key == "mode":
        return np.array(snap.mode_label, dtype=object).astype(str)
    if key == "armed":
        return (~snap.armed).astype(np.int64)
    if key == "gps":
        return snap.gps_fix * 1000 + snap.satellites
    col = {
        "batt": snap.battery_pct,
        "alt": snap.alt,
        "speed": snap.speed,
        "goal": snap.to_goal_m,
        "loss": snap.packet_loss,
        "rej": snap.signing_rejected,
        "heard": snap.heard_s,
    }[key]
    return np.where(np.isfinite(col), col, np.inf)


def sort_order(snap: Snapshot, key: str, reverse: bool = False) -> np.ndarray:
    """Row indices of the snapshot sorted by a column (ties by id; unknown values last)."""
    order = np.lexsort((snap.sysid, _sort_key(snap, key)))
    return order[::-1] if reverse else order


def _rejected(n: int) -> str:
    """Frames dropped by the signing check, in four cells: '-' for none, 9999+ beyond."""
    return "-" if n == 0 else (str(n) if n < 10_000 else "9999+")


def format_row(snap: Snapshot, i: int) -> list[str]:
    """The table's cells for row ``i`` of the snapshot."""
    fix = int(snap.gps_fix[i])
    sats = int(snap.satellites[i])
    return [
        str(int(snap.sysid[i])),
        VState(int(snap.state[i])).label,
        snap.mode_label[i],
        "yes" if snap.armed[i] else "no",
        f"{_FIX.get(fix, str(fix))} {sats if sats >= 0 else '-'}",
        _fmt(float(snap.battery_pct[i]), 0),
        _fmt(float(snap.alt[i]), 1),
        _fmt(float(snap.speed[i]), 1),
        _fmt(float(snap.to_goal_m[i]), 2),
        _fmt(100.0 * float(snap.packet_loss[i]), 1),
        _rejected(int(snap.signing_rejected[i])),
        _fmt(float(snap.heard_s[i]), 2),
    ]


class VehicleGrid(ScrollView, can_focus=True):
    """One row per vehicle, sortable, problem rows coloured; a cursor and a selection.

    Keys: up/down/page/home/end move, space selects the vehicle under the cursor, ``a``
    selects every vehicle in trouble, escape clears, ``s``/``S`` sort by the next column
    or reverse; a click on a header sorts by it."""

    DEFAULT_CSS = "VehicleGrid { border: round $primary-darken-2; height: 1fr; }"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("up", "move(-1)", show=False),
        Binding("down", "move(1)", show=False),
        Binding("pageup", "page(-1)", show=False),
        Binding("pagedown", "page(1)", show=False),
        Binding("home", "move(-1000000)", show=False),
        Binding("end", "move(1000000)", show=False),
        Binding("space", "toggle", "Select"),
        Binding("a", "select_trouble", "Select trouble", show=False),
        Binding("escape", "clear", "Clear sel.", show=False),
        Binding("s", "sort(1)", "Sort"),
        Binding("S", "sort(-1)", show=False),
    ]

    class SelectionChanged(Message):
        pass

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.border_title = "vehicles"
        self.snap: Snapshot | None = None
        self.order = np.zeros(0, dtype=np.int64)
        self.sort_key = "id"
        self.reverse = False
        self.cursor_pos = 0
        self.cursor_sysid: int | None = None
        self.selected: set[int] = set()
        self._width = sum(c.width + 1 for c in COLUMNS) + 1

    # ---- data
    def show(self, snap: Snapshot) -> None:
        self.snap = snap
        self._resort()
        self.refresh()

    def _resort(self) -> None:
        snap = self.snap
        if snap is None:
            return
        self.order = sort_order(snap, self.sort_key, self.reverse)
        n = snap.n
        self.virtual_size = Size(self._width, n + 1)
        if n == 0:
            self.cursor_pos, self.cursor_sysid = 0, None
            return
        if self.cursor_sysid is not None:
            hits = np.flatnonzero(snap.sysid[self.order] == self.cursor_sysid)
            if hits.size:
                self.cursor_pos = int(hits[0])
        self.cursor_pos = min(max(self.cursor_pos, 0), n - 1)
        self.cursor_sysid = int(snap.sysid[self.order[self.cursor_pos]])
        self._sort_label()

    def _sort_label(self) -> None:
        arrow = "▼" if self.reverse else "▲"
        extra = f"  {len(self.selected)} selected" if self.selected else ""
        self.border_subtitle = f"sort {self.sort_key} {arrow}{extra}"

    @property
    def targets(self) -> list[int]:
        """The vehicles a 'selected' command acts on: the selection, else the cursor's."""
        if self.selected:
            return sorted(self.selected)
        return [] if self.cursor_sysid is None else [self.cursor_sysid]

    # ---- actions
    def _scroll_to_cursor(self) -> None:
        rows = max(1, self.size.height - 1)
        top = int(self.scroll_offset.y)
        if self.cursor_pos < top:
            self.scroll_to(y=self.cursor_pos, animate=False)
        elif self.cursor_pos >= top + rows:
            self.scroll_to(y=self.cursor_pos - rows + 1, animate=False)

    def action_move(self, delta: int) -> None:
        if self.snap is None or self.snap.n == 0:
            return
        self.cursor_pos = min(max(self.cursor_pos + int(delta), 0), self.snap.n - 1)
        self.cursor_sysid = int(self.snap.sysid[self.order[self.cursor_pos]])
        self._scroll_to_cursor()
        self.refresh()
        self.post_message(self.SelectionChanged())

    def action_page(self, direction: int) -> None:
        self.action_move(direction * max(1, self.size.height - 2))

    def action_toggle(self) -> None:
        if self.cursor_sysid is None:
            return
        self.selected.symmetric_difference_update({self.cursor_sysid})
        self._changed()

    def action_select_trouble(self) -> None:
        if self.snap is not None:
            self.selected = set(self.snap.sysid[self.snap.state > 0].tolist())
            self._changed()

    def action_clear(self) -> None:
        self.selected.clear()
        self._changed()

    def select(self, sysids: Sequence[int]) -> None:
        self.selected = set(int(s) for s in sysids)
        self._changed()

    def _changed(self) -> None:
        self._sort_label()
        self.refresh()
        self.post_message(self.SelectionChanged())

    def action_sort(self, step: int) -> None:
        keys = [c.key for c in COLUMNS]
        if step < 0:
            self.reverse = not self.reverse
        else:
            self.sort_key = keys[(keys.index(self.sort_key) + 1) % len(keys)]
            self.reverse = False
        self._resort()
        self._scroll_to_cursor()
        self.refresh()

    def on_click(self, event: events.Click) -> None:
        x = event.x + int(self.scroll_offset.x) - 2
        if event.y == 0:
            edge = 0
            for c in COLUMNS:
                edge += c.width + 1
                if x < edge:
                    if c.key == self.sort_key:
                        self.reverse = not self.reverse
                    else:
                        self.sort_key, self.reverse = c.key, False
                    self._resort()
                    self.refresh()
                    return
        elif self.snap is not None and self.snap.n:
            pos = int(self.scroll_offset.y) + event.y - 1
            self.action_move(pos - self.cursor_pos)

    # ---- drawing
    def _line(self, cells: list[str]) -> str:
        parts = [(v.rjust(c.width) if c.right else v.ljust(c.width))[: c.width]
                 for c, v in zip(COLUMNS, cells, strict=False)]
        return " ".join(parts)

    def render_line(self, y: int) -> Strip:
        w = self.size.width
        sx, sy = int(self.scroll_offset.x), int(self.scroll_offset.y)
        if y == 0:
            head = [c.header + ("▲" if not self.reverse else "▼") * (c.key == self.sort_key)
                    for c in COLUMNS]
            strip = Strip([Segment("  " + self._line(head), Style(bold=True, underline=True))])
            return strip.crop_extend(sx, sx + w, None)
        snap = self.snap
        pos = sy + y - 1
        if snap is None or pos >= snap.n:
            return Strip.blank(w)
        i = int(self.order[pos])
        sid = int(snap.sysid[i])
        st = VState(int(snap.state[i]))
        style = STATE_STYLE[st] if st is not VState.OK else Style()
        mark = "▶ " if sid in self.selected else "  "
        if sid in self.selected:
            style = style + Style(bold=True, bgcolor="grey23")
        if pos == self.cursor_pos:
            style = style + Style(reverse=True)
        text = mark + self._line(format_row(snap, i))
        return Strip([Segment(text, style)]).crop_extend(sx, sx + w, style)


# =============================================================================== events
class EventPane(RichLog):
    """STATUSTEXT from the vehicles, stage changes, link events and warnings, newest last."""

    DEFAULT_CSS = "EventPane { border: round $primary-darken-2; height: 1fr; }"

    def __init__(self, **kw) -> None:
        super().__init__(max_lines=500, wrap=False, markup=False, highlight=False, **kw)
        self.border_title = "events"
        self.last_seq = 0

    def show(self, snap: Snapshot) -> None:
        for ev in snap.events:
            if ev.seq <= self.last_seq:
                continue
            self.last_seq = ev.seq
            line = Text(no_wrap=True)
            line.append(f"{ev.t:7.1f} ", Style(dim=True))
            line.append(ev.text, LEVEL_STYLE[max(0, min(3, ev.level))])
            self.write(line)
