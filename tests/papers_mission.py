"""The pass criteria of the paper's mission (missions/square_triangle.toml), one place for
every lane that flies it: over real UDP (test_fly.py) and in memory (test_fast_mission.py)."""

from __future__ import annotations

from typing import Any


def assert_papers_mission_passed(summary: dict[str, Any]) -> None:
    """20 vehicles up, square and triangle settled without overshoot or collision, all down."""
    assert summary["result"] == "ok"
    assert summary["vehicles"] == 20 and summary["landed"] == 20
    assert summary["min_separation_m"] >= 2.0
    stages = {s["name"]: s for s in summary["stages"]}
    assert [s["kind"] for s in summary["stages"]] == ["takeoff", "formation", "formation", "land"]
    assert all(s["completed"] for s in summary["stages"])
    for name in ("square", "triangle"):
        assert stages[name]["final_rms_m"] < 0.5
        assert stages[name]["max_overshoot_m"] < 0.5
        assert stages[name]["settle_s"] is not None
    assert stages["square"]["settle_s"] < 30.0
    assert stages["triangle"]["settle_s"] < 10.0
