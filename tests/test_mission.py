"""Mission files: the example loads; bad files are refused naming file, line and key."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarmgcs import mission

EXAMPLE = Path(__file__).resolve().parents[1] / "missions" / "square_triangle.toml"


def test_example_mission_loads_with_the_papers_scenario():
    m = mission.load(EXAMPLE)
    assert m.uses_sitl and m.sitl.count == 20
    assert [s.kind for s in m.stages] == ["takeoff", "formation", "formation", "land"]
    assert [s.name for s in m.stages] == ["takeoff", "square", "triangle", "land"]
    assert m.stages[1].altitude == 30.0 and m.stages[1].spacing == 5.0
    law = m.law
    assert (law.k_f, law.k_g, law.v_max, law.r_s, law.T) == (0.6, 0.4, 4.0, 3.0, 0.1)


def _edit(tmp_path: Path, old: str, new: str) -> Path:
    text = EXAMPLE.read_text()
    assert old in text
    path = tmp_path / "m.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def _line_of(path: Path, needle: str) -> int:
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if needle in line:
            return number
    raise AssertionError(needle)


@pytest.mark.parametrize(
    ("old", "new", "key", "words"),
    [
        ("spacing = 5.0              # m", "spacng = 5.0", "stage[1].spacng", "unknown key"),
        ("spacing = 5.0              # m", 'spacing = "wide"', "stage[1].spacing", "a number"),
        ("count = 20 ", "count = 20.5 ", "sitl.count", "whole number"),
        ('law = "normalised"', 'law = "fast"', "control.law", "one of 'normalised', 'paper'"),
        ('shape = "triangle"', 'shape = "hexagon"', "stage[2].shape", "must be one of"),
        ("T = 0.1 ", "T = -0.1 ", "control.T", "greater than 0"),
        ('kind = "land"', 'kind = "dance"', "stage[3].kind", "must be one of"),
        ("[safety]", "[safty]", "safty", "unknown key"),
        ("[sitl]\n", "[sitl]\nparams = 150\n", "sitl.params", "must be a table"),
        ("[sitl]\n", '[sitl]\nparams = { land_speed = 150 }\n', "sitl.params.land_speed",
         "not a parameter name"),
        ("[sitl]\n", '[sitl]\nparams = { LAND_SPEED = "fast" }\n', "sitl.params.LAND_SPEED",
         "a number"),
    ],
)
def test_bad_mission_names_file_line_and_key(tmp_path, old, new, key, words):
    path = _edit(tmp_path, old, new)
    with pytest.raises(mission.MissionError) as err:
        mission.load(path)
    message = str(err.value)
    line = _line_of(path, new.strip().splitlines()[-1])
    assert message.startswith(f"{path}:{line}: key '{key}'"), message
    assert words in message
    assert "\n" not in message


def test_malformed_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[swarm\nvehicles = 1\n")
    with pytest.raises(mission.MissionError, match=r"bad.toml: not valid TOML: .*line 1"):
        mission.load(bad)
    with pytest.raises(mission.MissionError, match=r"nope.toml: cannot read"):
        mission.load(tmp_path / "nope.toml")


def test_stage_order_is_checked(tmp_path):
    path = _edit(tmp_path, 'kind = "takeoff"', 'kind = "formation"')
    with pytest.raises(mission.MissionError, match=r"stage\[0\].kind': the first stage"):
        mission.load(path)


def test_link_budget_matches_the_design_figure():
    """20 vehicles at 10 Hz need about 13 kB/s up (design.md section 4)."""
    up, down = mission.link_budget_bytes_per_s(20, 0.1)
    assert 12_000 < up < 14_000
    assert down > 20 * 10 * 30  # at least a 30-byte frame per position report


def test_the_example_is_feasible_for_twenty():
    assert mission.check_feasible(mission.load(EXAMPLE), 20) == []


@pytest.mark.parametrize(
    ("old", "new", "key", "words"),
    [
        ("spacing = 5.0              # m", "spacing = 2.0", "stage[1].spacing", "safety radius"),
        (
            "centre = [0.0, 0.0]        # m",
            "centre = [400.0, 0.0] #",
            "stage[1].centre",
            "outside the geofence",
        ),
        ('law = "normalised"', 'law = "paper"', "control", "diverge"),
        ("altitude = 10.0 ", "altitude = 150.0 ", "stage[0].altitude", "above the geofence"),
    ],
)
def test_infeasible_mission_is_refused_before_flight(tmp_path, old, new, key, words):
    path = _edit(tmp_path, old, new)
    m = mission.load(path)
    with pytest.raises(mission.MissionError) as err:
        mission.check_feasible(m, 20)
    message = str(err.value)
    assert message.startswith(f"{path}:"), message
    assert f"key '{key}'" in message and words in message, message
    assert "\n" not in message


@pytest.mark.parametrize("path", sorted(EXAMPLE.parent.glob("*.toml")), ids=lambda p: p.name)
def test_every_example_mission_loads_and_is_feasible(path):
    m = mission.load(path)
    n = m.sitl.count if m.uses_sitl else 8
    assert mission.check_feasible(m, n) == []


def test_docs_name_every_mission_key():
    """docs/missions.md stays true to the schema: every key of every table is in it."""
    import dataclasses

    from swarmgcs.config import toml_key

    text = (EXAMPLE.parents[1] / "docs" / "missions.md").read_text()
    classes = (
        mission.Swarm,
        mission.Sitl,
        mission.Control,
        mission.LinkSettings,
        mission.SitlLink,
        mission.GpsGlitch,
        mission.Safety,
        mission.TakeoffStage,
        mission.FormationStage,
        mission.LandStage,
    )
    for cls in classes:
        for f in dataclasses.fields(cls):
            assert f"`{toml_key(f)}`" in text, f"{cls.__name__}.{toml_key(f)}"


def test_a_tight_radio_gets_only_the_streams_the_mission_reads():
    rich = mission.plan_streams(20, 0.1, None)
    assert not rich.tight and rich.rates["GLOBAL_POSITION_INT"] == 20.0 and rich.note == ""
    lan = mission.plan_streams(20, 0.1, 10e6)
    assert not lan.tight and lan.rates == rich.rates
    radio = 57600 / 10  # a SiK radio: 5.76 kB/s
    lean = mission.plan_streams(20, 0.5, radio)
    assert lean.tight and lean.rates["GLOBAL_POSITION_INT"] == 2.0
    assert lean.rates["SYS_STATUS"] == 0.5 and lean.rates["ATTITUDE"] == 0.0
    assert sum(1 for r in lean.rates.values() if r == 0.0) == len(mission.UNNEEDED_STREAMS)
    assert mission.stream_bytes_per_s(20, lean.rates) <= 0.8 * radio
    assert "still too much" not in lean.note and "20 vehicles at T = 0.5 s" in lean.note
    # at T = 0.1 s twenty vehicles cannot fit: the note says which T would
    fast = mission.plan_streams(20, 0.1, radio)
    assert fast.tight and "still too much: T = " in fast.note
    t_fit = float(fast.note.rsplit("T = ", 1)[1].split(" s")[0])
    assert 0.25 < t_fit < 0.35

    def need(t: float) -> float:
        up = mission.link_budget_bytes_per_s(20, t)[0]
        return max(up, mission.stream_bytes_per_s(20, {**fast.rates, "GLOBAL_POSITION_INT": 1 / t}))

    # the smallest T that fits, said to 10 ms and rounded up (it once said 0.31 s for
    # 0.305 s, just past the law's stability limit of 0.306 s at the paper's gains)
    assert need(t_fit) <= 0.8 * radio < need(t_fit - 0.01)


def test_sitl_params_load_and_reach_the_simulator_command_line(tmp_path):
    from swarmgcs.fly import EmbeddedSitl

    path = _edit(tmp_path, "[sitl]\n", "[sitl]\nparams = { LAND_SPEED = 150, RTL_ALT = 1500.5 }\n")
    m = mission.load(path)
    assert m.sitl.params == {"LAND_SPEED": 150.0, "RTL_ALT": 1500.5}
    argv = EmbeddedSitl(m, 1.0).argv
    at = [i for i, a in enumerate(argv) if a == "--param"]
    assert [argv[i + 1] for i in at] == ["LAND_SPEED=150", "RTL_ALT=1500.5"]
    assert mission.load(EXAMPLE).sitl.params == {}
