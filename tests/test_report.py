"""`swarmgcs report` draws the paper's figures from a flight log and prints the summary."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from swarmgcs.flightlog import FlightLog


def _fake_flight(directory, n=6):
    """A small synthetic flight: ground -> square goals -> line goals, logged per tick."""
    rng = np.random.default_rng(0)
    start = np.c_[rng.uniform(-10, 10, (n, 2)), np.zeros(n)]
    square = np.c_[np.arange(n) % 3 * 5.0, np.arange(n) // 3 * 5.0, np.full(n, 30.0)]
    line = np.c_[np.arange(n) * 5.0, np.zeros(n), np.full(n, 30.0)]
    log = FlightLog(
        directory,
        list(range(1, n + 1)),
        origin=(47.0, 8.0, 500.0),
        mission_name="fake",
        stage_names=["takeoff", "square", "line", "land"],
        stage_kinds=["takeoff", "formation", "formation", "land"],
    )
    t = 0.0
    pos = start.copy()
    for stage, goal in ((0, start + [0, 0, 10]), (1, square), (2, line), (3, None)):
        target = goal if goal is not None else np.c_[pos[:, :2], np.zeros(n)]
        for _ in range(50):
            pos += 0.1 * (target - pos)
            err = np.linalg.norm(pos - target, axis=1)
            log.tick(
                t,
                stage,
                float(np.sqrt((err**2).mean())),
                float(err.max()),
                4.0,
                position=pos,
                goal=target,
            )
            t += 0.1
    summary = {
        "result": "ok",
        "vehicles": n,
        "landed": n,
        "min_separation_m": 4.0,
        "stages": [
            {
                "name": "square",
                "kind": "formation",
                "settle_s": 3.2,
                "final_rms_m": 0.1,
                "max_overshoot_m": 0.0,
                "completed": True,
            },
        ],
    }
    log.close(summary)


def test_report_writes_every_figure_and_prints_the_summary(tmp_path):
    _fake_flight(tmp_path)
    out = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "report", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "result: ok" in out.stdout and "square" in out.stdout
    expected = [
        "initial_positions.png",
        "assigned_paths.png",
        "formation_square.png",
        "transition_paths.png",
        "formation_line.png",
        "formation_error.png",
        "min_separation.png",
        "altitude.png",
    ]
    from matplotlib.image import imread

    for name in expected:
        path = tmp_path / name
        assert path.stat().st_size > 10_000, name
        image = imread(path)
        assert image.std() > 0.01, f"{name} is blank"
    assert json.loads((tmp_path / "summary.json").read_text())["vehicles"] == 6


def test_report_on_a_directory_that_is_not_a_log(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "swarmgcs", "report", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "not a flight log" in out.stderr
    assert "Traceback" not in out.stderr


def test_a_large_swarms_report_has_no_id_labels_and_every_figure(tmp_path, monkeypatch):
    """Above LABEL_MAX vehicles no figure labels each vehicle (at 2,000 the labels made
    the report take 131 s and the plans unreadable; now 3.9 s: see the note of issue 15),
    the altitudes are a band, and every figure is still drawn and not blank."""
    from matplotlib.axes import Axes
    from matplotlib.image import imread

    from swarmgcs import report

    labels = []
    annotate = Axes.annotate

    def counting(self, *a, **k):
        labels.append(a[0] if a else "")
        return annotate(self, *a, **k)

    monkeypatch.setattr(Axes, "annotate", counting)
    small = tmp_path / "small"
    _fake_flight(small, n=6)
    report.write_figures(small)
    assert len(labels) == 6 * 5  # ids on the initial, assigned, two formations, transition
    labels.clear()
    n = report.LABEL_MAX + 50
    big = tmp_path / "big"
    _fake_flight(big, n=n)
    figures = report.write_figures(big)
    assert labels == []
    assert len(figures) == 8
    for path in figures:
        assert imread(path).std() > 0.01, f"{path.name} is blank"
    assert report.labels_shown(report.LABEL_MAX) and not report.labels_shown(2000)
    assert report._marker(2000, 18) < report._marker(n, 18) < 18
