"""The pass criteria of the paper's mission (missions/square_triangle.toml), one place for
every lane that flies it: over real UDP (test_fly.py) and in memory (test_fast_mission.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

MISSION = Path(__file__).resolve().parents[1] / "missions" / "square_triangle.toml"


def papers_mission_text() -> str:
    """missions/square_triangle.toml for a test that flies it as the backdrop of something
    else (a lossy link, signing, a serial line): the vehicles land at 1.5 m/s (LAND_SPEED
    150, default 50 cm/s below 10 m), 13 s less of the 30 m descent to simulate. The
    paper's mission itself (test_fly.py, test_fast_mission.py) lands at the default."""
    text = MISSION.read_text()
    out = text.replace("[sitl]\n", "[sitl]\nparams.LAND_SPEED = 150\n", 1)
    assert out != text
    return out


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
