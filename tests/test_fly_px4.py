"""A mixed fleet (issue 16 item 3): the paper's mission on 10 ArduPilot and 10 PX4
personalities of the bundled simulator, each flown through the autopilot seam in its own
family's terms (ArduPilot: GUIDED, arm, NAV_TAKEOFF; PX4: Hold, arm, NAV_TAKEOFF into
AUTO.TAKEOFF, then the OFFBOARD pre-roll after the climb) and each given its own failsafe
parameters. The fast lane flies it in memory in virtual time (tests/inprocess.py); the
[sitl] keys that ask for it are checked here too. The real flight over UDP is
tests/test_fly_px4_slow.py."""

from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np
import pytest
from inprocess import InProcessSitl, MemoryLink, flying
from papers_mission import assert_papers_mission_passed
from virtualtime import run_virtual

from sitl.cli import default_spread, layout_positions, system_ids
from sitl.geodesy import LocalTangentPlane
from sitl.params import load_airframe
from sitl.px4 import Px4Mode as SimPx4Mode
from sitl.server import Server
from sitl.state import PX4 as SIM_PX4
from sitl.vehicle import Fleet
from sitl.world import World
from swarmgcs import mission as mission_mod
from swarmgcs.fly import EmbeddedSitl
from swarmgcs.link.autopilots import ARDUPILOT, PX4, ModeIntent
from swarmgcs.link.gcs import GroundStation
from swarmgcs.mission import MissionError
from swarmgcs.runner import Runner

ROOT = Path(__file__).resolve().parents[1]
MIXED = ROOT / "missions" / "square_triangle_mixed.toml"
ARDUPILOT_ID = 3  # MAV_AUTOPILOT_ARDUPILOTMEGA


def mixed_sim(m: mission_mod.Mission) -> InProcessSitl:
    """As `python -m sitl` builds the mission's world, each vehicle with its personality."""
    s = m.sitl
    frame = load_airframe(s.airframe)
    rng = np.random.default_rng(s.seed)
    side = s.spread or default_spread(s.count, s.min_separation)
    xy = layout_positions(s.count, s.layout, side, s.min_separation, rng)
    world = World(
        frame, np.column_stack([xy, np.zeros(s.count)]), np.full(s.count, np.pi / 2), rng=rng
    )
    kinds = [SIM_PX4 if a == "px4" else ARDUPILOT_ID for a in s.autopilots()]
    fleet = Fleet(
        world,
        LocalTangentPlane(*s.home),
        system_ids(s.count),
        unix_epoch_s=time.time(),
        autopilots=kinds,
    )
    link = MemoryLink(fleet)
    return InProcessSitl(world, fleet, Server(fleet, link, tick_s=0.01), link)


async def fly_mixed(m: mission_mod.Mission):
    sim = mixed_sim(m)
    rates = {
        "GLOBAL_POSITION_INT": 2.0 / m.law.T,
        "SYS_STATUS": 1.0,
        "GPS_RAW_INT": 1.0,
        "EXTENDED_SYS_STATE": 2.0,
    }
    events: list[tuple[str, dict]] = []
    async with GroundStation(origin=m.sitl.home, stream_rates=rates) as gcs, flying(sim, gcs):
        ids = await gcs.wait_ready(count=m.sitl.count, timeout=30.0, min_fix=3)
        out = io.StringIO()
        runner = Runner(m, gcs, ids, out=out, on_event=lambda k, f: events.append((k, f)))
        summary = await runner.run()
        families = {s: gcs.family(s) for s in ids}
        return summary, out.getvalue(), sim, events, families


@pytest.fixture(scope="module")
def mixed_flight():
    m = mission_mod.load(MIXED)
    return run_virtual(fly_mixed(m), timeout=900.0)


def test_the_mixed_mission_flies_in_virtual_time(mixed_flight):
    summary, said, _sim, _events, families = mixed_flight
    assert summary["result"] == "ok", said[-4000:]
    assert_papers_mission_passed(summary)
    assert summary["autopilots"] == {"ArduPilot": 10, "PX4": 10}
    assert [s for s, f in families.items() if f is PX4] == list(range(11, 21))
    assert "10 vehicles in OFFBOARD after the climb" in said
    assert "GUIDED 1-10" in said and "AUTO.LOITER 11-20" in said


def test_each_family_holds_its_own_failsafe(mixed_flight):
    """By the simulator's parameters, not the ground station's belief."""
    summary, said, sim, _events, _families = mixed_flight
    p = sim.fleet.states.params
    ap, px4 = np.arange(10), np.arange(10, 20)
    assert (p["FS_GCS_ENABLE"][ap] == 5).all()
    assert (p["NAV_DLL_ACT"][px4] == 3).all()
    assert (p["COM_DL_LOSS_T"][px4] == 5).all()
    assert (p["COM_FAIL_ACT_T"][px4] == 0).all()
    assert (p["COM_OBL_RC_ACT"][px4] == 5).all()
    assert (p["NAV_DLL_ACT"][ap] == 0).all()  # the ArduPilot vehicles were not sent PX4's
    held = summary["failsafe_params"]
    assert all(held[str(s)] == {"FS_GCS_ENABLE": 5} for s in range(1, 11))
    want = {"COM_OBL_RC_ACT": 5, "COM_DL_LOSS_T": 5, "COM_FAIL_ACT_T": 0.0, "NAV_DLL_ACT": 3}
    assert all(held[str(s)] == want for s in range(11, 21))
    assert "GCS failsafe: 20 vehicles land if this ground station falls silent" in said
    assert "ArduPilot 1-10: FS_GCS_ENABLE=5" in said and "PX4 11-20: COM_OBL_RC_ACT=5" in said


def test_px4_vehicles_flew_offboard_and_landed_in_auto_land(mixed_flight):
    _summary, _said, sim, events, _families = mixed_flight
    vs = sim.fleet.states
    assert not vs.armed.any()
    assert (sim.world.position_enu[:, 2] < 0.05).all()
    # back in the mode after disarming (the last one a user asked for: OFFBOARD)
    assert (vs.px4_mode[10:] == int(SimPx4Mode.OFFBOARD)).all()
    assert not vs.px4_offboard_fallback.any()  # setpoints never stalled into a failsafe
    kinds = [k for k, _ in events]
    assert kinds.index("armed") < kinds.index("takeoff") < kinds.index("stage_end")


# ---- the [sitl] keys ---------------------------------------------------------------------


def test_families_say_how_they_take_off_and_what_failsafe_they_get():
    assert ARDUPILOT.takeoff_intent is ModeIntent.GUIDED and not ARDUPILOT.guided_after_takeoff
    assert PX4.takeoff_intent is ModeIntent.LOITER and PX4.guided_after_takeoff
    assert ARDUPILOT.failsafe_params("land") == {"FS_GCS_ENABLE": 5}
    assert ARDUPILOT.failsafe_params("keep") == {}
    assert list(PX4.failsafe_params("rtl")) == [
        "COM_OBL_RC_ACT",
        "COM_DL_LOSS_T",
        "COM_FAIL_ACT_T",
        "NAV_DLL_ACT",
    ]
    assert PX4.failsafe_params("rtl")["NAV_DLL_ACT"] == 2
    assert PX4.failsafe_params("keep") == {"COM_OBL_RC_ACT": 5}


def test_the_mixed_mission_asks_the_simulator_for_its_personalities():
    m = mission_mod.load(MIXED)
    assert m.sitl.autopilots() == ["ardupilot"] * 10 + ["px4"] * 10
    argv = EmbeddedSitl(m, 4.0).argv
    assert argv[-2:] == ["--autopilot-of", "11-20=px4"]
    assert "--autopilot" not in argv  # every other vehicle: the default, ArduPilot


def _with_sitl(tmp_path: Path, lines: str) -> Path:
    text = (ROOT / "missions" / "square_triangle.toml").read_text()
    anchor = "speedup = 1.0              # simulated time per wall time\n"
    assert anchor in text
    path = tmp_path / "m.toml"
    path.write_text(text.replace(anchor, anchor + lines))
    return path


def test_all_px4_and_per_vehicle_lists(tmp_path):
    m = mission_mod.load(_with_sitl(tmp_path, 'autopilot = "px4"\nardupilot = [2, 5, 6, 7]\n'))
    assert m.sitl.autopilot_argv() == ["--autopilot", "px4", "--autopilot-of", "2,5-7=ardupilot"]
    assert m.sitl.autopilots()[:3] == ["px4", "ardupilot", "px4"]
    plain = mission_mod.load(ROOT / "missions" / "square_triangle.toml")
    assert plain.sitl.autopilot_argv() == []


@pytest.mark.parametrize(
    ("lines", "key", "words"),
    [
        ('autopilot = "inav"\n', "sitl.autopilot", "must be one of 'ardupilot', 'px4'"),
        ("px4 = [3, 21]\n", "sitl.px4[1]", "vehicle 21 is not one of 1..20"),
        ("px4 = [0]\n", "sitl.px4[0]", "not one of 1..20"),
        ("px4 = [3, 3]\n", "sitl.px4[1]", "named twice"),
        ("px4 = [3]\nardupilot = [4]\n", "sitl.ardupilot", "every vehicle is already ardupilot"),
        ('px4 = ["3-4"]\n', "sitl.px4[0]", "whole number"),
        ('autopilot = "px4"\npx4 = [1]\n', "sitl.px4", "every vehicle is already px4"),
    ],
)
def test_bad_autopilot_keys_are_one_line_with_file_line_and_key(tmp_path, lines, key, words):
    path = _with_sitl(tmp_path, lines)
    with pytest.raises(MissionError) as err:
        mission_mod.load(path)
    text = str(err.value)
    assert "\n" not in text and f"{path}:" in text and f"key '{key}'" in text, text
    assert words in text, text
