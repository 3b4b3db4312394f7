"""A mixed fleet over real UDP (issue 16 item 3): `swarmgcs fly` of the paper's mission on
10 ArduPilot and 10 PX4 personalities of the bundled simulator (the embedded SITL, started
with --autopilot-of 11-20=px4), at tests/test_fly.py's speed-up and with its pass
criteria; each family's failsafe parameters checked in what the simulator itself kept
(its --state-dir). And a PX4-only swarm whose ground station is killed in flight lands by
its own data-link-loss failsafe. Real time: marked slow."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from papers_mission import assert_papers_mission_passed
from pymavlink import mavutil
from test_fly import SPEEDUP, _fly, _only_flight
from test_fly_field import Sitl, small_mission
from test_fly_gcs_killed import heights

from swarmgcs.flightlog import open_tlog, read_events
from swarmgcs.link.ports import free_udp_block
from swarmgcs.truth import true_min_separation

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
MIXED = ROOT / "missions" / "square_triangle_mixed.toml"
PX4_IDS = list(range(11, 21))
AP_IDS = list(range(1, 11))


@pytest.fixture(scope="module")
def mixed_flight(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("flights")
    started = time.monotonic()
    out = _fly(str(MIXED), "--speedup", SPEEDUP, "--log-dir", str(log_dir), "--no-report")
    return out, _only_flight(log_dir), time.monotonic() - started


@pytest.mark.timeout(300)
def test_the_mixed_paper_mission_flies_and_lands(mixed_flight):
    out, flight, _took = mixed_flight
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    summary = json.loads((flight / "summary.json").read_text())
    assert_papers_mission_passed(summary)
    assert summary["autopilots"] == {"ArduPilot": 10, "PX4": 10}
    # safety by the simulator's truth, not the ground station's belief
    sep = true_min_separation(flight / "truth.csv", vehicle_ids=list(range(1, 21)))
    assert sep.min_m >= 2.0, sep
    assert summary["true_min_separation_m"] == pytest.approx(sep.min_m, abs=1e-3)
    said = out.stdout
    assert "GUIDED 1-10, AUTO.LOITER 11-20" in said
    assert "10 vehicles in OFFBOARD after the climb" in said
    assert "all 20 vehicles landed and disarmed" in said


@pytest.mark.timeout(300)
def test_the_simulator_flew_ten_of_each_and_holds_each_familys_failsafe(mixed_flight):
    out, flight, _took = mixed_flight
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    sitl_log = (flight / "sitl.log").read_text()
    assert "autopilots:" in sitl_log
    # what each vehicle kept of the PARAM_SETs it accepted (vehicle-<i>.json, i from 0)
    kept = {
        i + 1: json.loads((flight / "sitl-state" / f"vehicle-{i}.json").read_text())["params"]
        for i in range(20)
    }
    for v in AP_IDS:
        assert kept[v] == {"FS_GCS_ENABLE": 5.0}, (v, kept[v])
    for v in PX4_IDS:
        assert kept[v] == {
            "COM_OBL_RC_ACT": 5.0,
            "COM_DL_LOSS_T": 5.0,
            "COM_FAIL_ACT_T": 0.0,
            "NAV_DLL_ACT": 3.0,
        }, (v, kept[v])
    # the wire says who is who: PX4's HEARTBEAT and custom modes from 11-20 only
    tlog = open_tlog(flight)
    autopilot: dict[int, set[int]] = {}
    offboard: set[int] = set()
    while (msg := tlog.recv_match(type="HEARTBEAT")) is not None:
        if msg.type == mavutil.mavlink.MAV_TYPE_GCS:
            continue
        sysid = msg.get_srcSystem()
        autopilot.setdefault(sysid, set()).add(msg.autopilot)
        if msg.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4 and msg.custom_mode == 6 << 16:
            offboard.add(sysid)
    assert {s for s, a in autopilot.items() if a == {mavutil.mavlink.MAV_AUTOPILOT_PX4}} == set(
        PX4_IDS
    )
    assert {
        s for s, a in autopilot.items() if a == {mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA}
    } == set(AP_IDS)
    assert offboard == set(PX4_IDS)  # every PX4 vehicle flew the formation in OFFBOARD
    summary = json.loads((flight / "summary.json").read_text())
    assert {int(s) for s, p in summary["failsafe_params"].items() if "NAV_DLL_ACT" in p} == set(
        PX4_IDS
    )
    events = [e for e in read_events(flight) if e["kind"] == "failsafe"]
    assert events and "ArduPilot 1-10: FS_GCS_ENABLE=5" in events[0]["text"]


@pytest.mark.timeout(180)
def test_px4_vehicles_land_by_their_failsafe_when_the_ground_station_is_killed(tmp_path):
    n = 4
    base = free_udp_block(n, 25800)
    urls = [f"udpout:127.0.0.1:{base + i}" for i in range(n)]
    mission = small_mission(tmp_path / "small.toml", urls)
    truth = tmp_path / "truth.csv"
    with Sitl(n, base, "--autopilot", "px4", "--truth-log", str(truth)):
        fly = subprocess.Popen(
            [sys.executable, "-m", "swarmgcs", "fly", str(mission), "--log-dir",
             str(tmp_path / "f"), "--no-report"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
        )  # fmt: skip
        assert fly.stdout is not None
        said = []
        try:
            for line in fly.stdout:
                said.append(line)
                if "stage 2/" in line:  # take-off done, in OFFBOARD at 3 m
                    break
            else:
                raise AssertionError("".join(said[-30:]))
            fly.send_signal(signal.SIGKILL)
            killed = time.monotonic()
            fly.wait(10)
        finally:
            if fly.poll() is None:
                fly.kill()
        text = "".join(said)
        assert "GCS failsafe: 4 vehicles land if this ground station falls silent" in text
        assert "4 vehicles in OFFBOARD after the climb" in text
        # offboard loss after 1 s: Hold (COM_OBL_RC_ACT 5); COM_DL_LOSS_T 5 s: Land at once
        # (COM_FAIL_ACT_T 0) from 3 m: about 10 s; 40 s allowed
        while time.monotonic() - killed < 40.0:
            time.sleep(1.0)
            last = {s: tr[-1][1] for s, tr in heights(truth).items()}
            if len(last) == n and max(last.values()) < 0.1:
                break
        waited = time.monotonic() - killed
    tracks = heights(truth)
    assert sorted(tracks) == [1, 2, 3, 4]
    for sysid, track in tracks.items():
        top = max(z for _, z in track)
        t_end, z_end = track[-1]
        assert top > 2.5, (sysid, top)  # it was in the air when the ground station died
        assert z_end < 0.1, (sysid, z_end, waited)  # and is on the ground now, by itself
        assert waited < 30.0
        up_at_kill = [z for t, z in track if t >= t_end - waited][:1]
        assert up_at_kill and up_at_kill[0] > 2.0, (sysid, up_at_kill)
        # it came down where it was (Land), not home at RTL_RETURN_ALT (Return)
        assert top < 10.0, (sysid, top)
