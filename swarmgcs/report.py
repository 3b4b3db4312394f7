"""Figures and a summary table from a flight's log directory (``swarmgcs report LOGDIR``).

Reads only what swarmgcs.flightlog wrote. The figures follow the seed paper:

    initial_positions.png   the vehicles on the ground with their ids       (Fig. 4)
    assigned_paths.png      first formation: assigned straight-line paths    (Fig. 5)
    formation_<name>.png    each achieved formation, vehicles and goals      (Fig. 6)
    transition_paths.png    the paths flown between formations               (Fig. 7)
    formation_error.png     RMS and maximum formation error against time
    min_separation.png      the smallest distance between two vehicles against time
    altitude.png            every vehicle's altitude against time

Above :data:`LABEL_MAX` vehicles the figures drop the per-vehicle id labels (the ids
are in the log and the summary), shrink the markers, draw the paths as one line
collection each, and show the altitudes as the swarm's median, 5-95 % band and
min-max envelope instead of one line per vehicle, so a 2,000-vehicle flight still reads.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from swarmgcs.flightlog import Record, read_record


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _stage_rows(rec: Record) -> dict[int, np.ndarray]:
    stage = rec.scalars["stage"]
    return {int(s): np.flatnonzero(stage == s) for s in np.unique(stage[np.isfinite(stage)])}


LABEL_MAX = 100
"""Vehicles: above this many the figures carry no per-vehicle id labels."""
PATH_POINTS = 400
"""Points kept per flown path in transition_paths.png (the record is thinned evenly)."""


def labels_shown(n: int) -> bool:
    """Whether a figure of ``n`` vehicles labels each with its id."""
    return n <= LABEL_MAX


def _marker(n: int, size: float) -> float:
    """A scatter marker's area (pt^2) for ``n`` vehicles: ``size`` up to LABEL_MAX,
    then shrinking with the spacing of n points on a plan (1/sqrt(n)), at least 1."""
    return size if n <= LABEL_MAX else max(1.0, size * (LABEL_MAX / n) ** 0.5)


def _side(n: int) -> float:
    """in: the side of a square plan-view figure for ``n`` vehicles."""
    return 6.0 if n <= 250 else 9.0


def _ids(ax, xy: np.ndarray, ids: list[int]) -> None:
    if not labels_shown(len(ids)):
        return
    for (x, y), i in zip(xy, ids, strict=True):
        if np.isfinite(x):
            ax.annotate(str(i), (x, y), textcoords="offset points", xytext=(3, 3), fontsize=7)


def _square(ax, title: str) -> None:
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)


def write_figures(directory: Path) -> list[Path]:
    """Write the PNG figures of one flight; returns their paths."""
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    directory = Path(directory)
    rec = read_record(directory)
    if rec.scalars["t"].size == 0:
        return []
    names = rec.header["stages"]
    kinds = rec.header.get("stage_kinds", [""] * len(names))
    ids = rec.vehicle_ids
    t = rec.scalars["t"] - rec.scalars["t"][0]
    pos = rec.blocks["position"]
    goal = rec.blocks["goal"]
    rows = _stage_rows(rec)
    out: list[Path] = []

    def save(fig, name: str) -> None:
        path = directory / name
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        out.append(path)

    n = len(ids)
    side = _side(n)
    fig, ax = plt.subplots(figsize=(side, side))
    ax.scatter(pos[0, :, 0], pos[0, :, 1], s=_marker(n, 18))
    _ids(ax, pos[0, :, :2], ids)
    _square(ax, f"Initial positions ({n} vehicles)")
    save(fig, "initial_positions.png")

    formation_stages = [i for i, k in enumerate(kinds) if k == "formation" and i in rows]
    for order, s in enumerate(formation_stages):
        r = rows[s]
        start, end, g = pos[r[0]], pos[r[-1]], goal[r[0]]
        if order == 0:
            fig, ax = plt.subplots(figsize=(side, side))
            segments = np.stack([start[:, :2], g[:, :2]], axis=1)
            ax.add_collection(LineCollection(segments, lw=0.8 if n <= LABEL_MAX else 0.3))
            ax.scatter(start[:, 0], start[:, 1], s=_marker(n, 12), label="start")
            ax.scatter(g[:, 0], g[:, 1], s=_marker(n, 18), marker="x", color="k", label="goal")
            _ids(ax, start[:, :2], ids)
            ax.legend(fontsize=8)
            _square(ax, f"Assigned paths to '{names[s]}'")
            save(fig, "assigned_paths.png")
        else:
            fig, ax = plt.subplots(figsize=(side, side))
            keep = r[:: max(1, len(r) // PATH_POINTS)]
            paths = np.swapaxes(pos[keep, :, :2], 0, 1)  # (N, points, 2)
            colours = plt.get_cmap("tab10")(np.arange(n) % 10)
            ax.add_collection(
                LineCollection(paths, lw=0.8 if n <= LABEL_MAX else 0.3, colors=colours)
            )
            ax.scatter(g[:, 0], g[:, 1], s=_marker(n, 18), marker="x", color="k", label="goal")
            _ids(ax, end[:, :2], ids)
            ax.legend(fontsize=8)
            _square(ax, f"Transition to '{names[s]}': paths flown")
            save(fig, "transition_paths.png")
        fig, ax = plt.subplots(figsize=(side, side))
        ax.scatter(
            g[:, 0], g[:, 1], s=_marker(n, 60), facecolors="none", edgecolors="k", label="goal"
        )
        ax.scatter(end[:, 0], end[:, 1], s=_marker(n, 14), color="tab:red", label="vehicle")
        _ids(ax, end[:, :2], ids)
        ax.legend(fontsize=8)
        _square(ax, f"Achieved formation '{names[s]}'")
        save(fig, f"formation_{names[s]}.png")

    def stage_lines(ax) -> None:
        for s, r in rows.items():
            ax.axvline(t[r[0]], color="grey", lw=0.6, ls=":")
            ax.text(t[r[0]], ax.get_ylim()[1], f" {names[s]}", fontsize=7, va="top")

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, rec.scalars["rms_error_m"], label="RMS")
    ax.plot(t, rec.scalars["max_error_m"], label="max", alpha=0.7)
    ax.set_yscale("symlog", linthresh=0.5)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("formation error (m)")
    ax.legend()
    ax.grid(True, alpha=0.3)
    stage_lines(ax)
    save(fig, "formation_error.png")

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, rec.scalars["min_separation_m"])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("minimum separation (m)")
    ax.grid(True, alpha=0.3)
    stage_lines(ax)
    save(fig, "min_separation.png")

    fig, ax = plt.subplots(figsize=(8, 4))
    if n <= LABEL_MAX:
        ax.plot(t, pos[:, :, 2], lw=0.7)
    else:
        _altitude_band(ax, t, pos[:, :, 2])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("altitude (m)")
    ax.grid(True, alpha=0.3)
    stage_lines(ax)
    save(fig, "altitude.png")
    return out


def _altitude_band(ax, t: np.ndarray, z: np.ndarray) -> None:
    """The swarm's altitudes (T, N) as a median line, a 5-95 % band and a min-max
    envelope (vehicles with no position at a tick are left out of it)."""
    ok = np.isfinite(z).any(axis=1)
    t, z = t[ok], z[ok]
    lo, p5, med, p95, hi = np.nanpercentile(z, [0, 5, 50, 95, 100], axis=1)
    ax.fill_between(t, lo, hi, color="tab:blue", alpha=0.15, lw=0, label="min-max")
    ax.fill_between(t, p5, p95, color="tab:blue", alpha=0.35, lw=0, label="5-95 %")
    ax.plot(t, med, color="tab:blue", lw=1.0, label="median")
    ax.legend(fontsize=8, loc="lower right")


def summary_table(summary: dict) -> str:
    """The summary as a plain-text table."""
    lines = [
        f"result: {summary.get('result')}   vehicles: {summary.get('vehicles')}   "
        f"landed: {summary.get('landed')}   min separation: "
        f"{_fmt(summary.get('min_separation_m'))} m",
        f"{'stage':<12} {'kind':<10} {'done':<5} {'settle s':>9} {'final RMS m':>12} "
        f"{'overshoot m':>12}",
    ]
    for s in summary.get("stages", []):
        lines.append(
            f"{s['name']:<12} {s['kind']:<10} {'yes' if s['completed'] else 'no':<5} "
            f"{_fmt(s.get('settle_s')):>9} {_fmt(s.get('final_rms_m')):>12} "
            f"{_fmt(s.get('max_overshoot_m')):>12}"
        )
    tick = summary.get("tick")
    if tick:
        lines.append(
            f"tick: p50 {tick['p50_ms']:.1f} ms  p99 {tick['p99_ms']:.1f} ms  max "
            f"{tick['max_ms']:.1f} ms  missed {tick['missed']}"
        )
    rtf = summary.get("sitl_realtime_factor")
    if rtf:
        lines.append(
            f"simulator real-time factor: min x{rtf['min']:.2f}  median x{rtf['median']:.2f}"
            f"  (x{rtf['asked']:g} asked)"
        )
    lost = summary.get("lost") or {}
    for sysid, e in lost.items():
        again = "heard again" if e.get("heard_again") else "not heard again"
        lines.append(
            f"lost: vehicle {sysid} last heard at {e['last_heard_s']:.1f} s at "
            f"{e['lat']:.7f}, {e['lon']:.7f}, {e['alt_m']:.1f} m AMSL ({again})"
        )
    return "\n".join(lines)


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logdir", type=Path, help="a flight's log directory")


def run(args: argparse.Namespace) -> int:
    directory: Path = args.logdir
    if not (directory / "record.json").is_file():
        print(f"swarmgcs report: {directory}: not a flight log (no record.json)", file=sys.stderr)
        return 2
    figures = write_figures(directory)
    summary_path = directory / "summary.json"
    if summary_path.is_file():
        print(summary_table(json.loads(summary_path.read_text())))
    print(f"{len(figures)} figures in {directory}")
    return 0
