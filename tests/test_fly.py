"""`swarmgcs fly`: the paper's scenario end to end on the bundled SITL over real UDP (issue 6)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from papers_mission import assert_papers_mission_passed, papers_mission_text

from swarmgcs.flightlog import open_tlog, read_events, read_record

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "square_triangle.toml"
SPEEDUP = "4"


def _fly(*args: str, timeout: float = 240.0, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "swarmgcs", "fly", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        **kw,
    )


def _only_flight(log_dir: Path) -> Path:
    flights = [p for p in log_dir.iterdir() if p.is_dir()]
    assert len(flights) == 1, flights
    return flights[0]


@pytest.fixture(scope="module")
def paper_flight(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("flights")
    out = _fly(str(MISSION), "--speedup", SPEEDUP, "--log-dir", str(log_dir))
    return out, _only_flight(log_dir)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_papers_scenario_flies_and_lands(paper_flight):
    out, flight = paper_flight
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    summary = json.loads((flight / "summary.json").read_text())
    assert_papers_mission_passed(summary)
    assert "link budget" in out.stdout
    tick = summary["tick"]  # the law's compute time per tick (wall ms), and missed deadlines
    assert 0 < tick["p50_ms"] <= tick["p99_ms"] <= tick["max_ms"] and tick["missed"] >= 0
    rtf = summary["sitl_realtime_factor"]  # simulated s per wall s, over 10 s windows
    assert rtf["asked"] == float(SPEEDUP) and 0 < rtf["min"] <= rtf["median"] <= 1.02 * rtf["asked"]
    assert "tick p99" in out.stdout and "tick: p50" in out.stdout


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_flight_log_is_complete(paper_flight):
    _, flight = paper_flight
    rec = read_record(flight)
    t = rec.scalars["t"]
    ticks = json.loads((flight / "summary.json").read_text())["ticks"]  # missed ones skipped
    assert t.size == ticks > 250 and (t[1:] >= t[:-1]).all()  # a row for every tick
    # the record holds the formation: the last square tick is within the tolerance
    square = rec.scalars["stage"] == 1
    assert rec.scalars["rms_error_m"][square][-1] < 0.5
    events = [e["kind"] for e in read_events(flight)]
    for kind in ("stage", "assign", "armed", "takeoff", "landed"):
        assert kind in events
    # the tlog is every datagram, readable by pymavlink
    tlog = open_tlog(flight)  # flight.tlog.gz through pymavlink
    kinds: dict[str, int] = {}
    while (msg := tlog.recv_match()) is not None:
        kinds[msg.get_type()] = kinds.get(msg.get_type(), 0) + 1
    assert kinds.get("GLOBAL_POSITION_INT", 0) > 20 * 100
    assert kinds.get("SET_POSITION_TARGET_GLOBAL_INT", 0) > 20 * 100
    assert kinds.get("HEARTBEAT", 0) > 20 * 10
    for name in (
        "initial_positions",
        "assigned_paths",
        "formation_square",
        "formation_triangle",
        "transition_paths",
        "formation_error",
        "min_separation",
        "altitude",
    ):
        assert (flight / f"{name}.png").stat().st_size > 10_000, name


@pytest.mark.parametrize(
    ("old", "new", "words"),
    [
        ("spacing = 5.0              # m", "spacng = 5.0", "unknown key"),
        ("count = 20 ", 'count = "twenty" ', "whole number"),
        ("spacing = 5.0              # m", "spacing = 1.0", "safety radius"),
        ("centre = [0.0, 0.0]        # m", "centre = [500.0, 0.0] #", "outside the geofence"),
    ],
)
def test_a_bad_mission_exits_2_with_one_line_and_nothing_armed(tmp_path, old, new, words):
    text = MISSION.read_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    out = _fly(str(path), "--log-dir", str(tmp_path / "logs"), timeout=60)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and str(path) in lines[0], out.stderr
    assert "Traceback" not in out.stderr + out.stdout
    assert "starting the embedded SITL" not in out.stdout  # nothing started, nothing armed
    assert not (tmp_path / "logs").exists()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_ctrl_c_in_the_square_lands_everyone_and_keeps_the_log(tmp_path):
    mission = tmp_path / "paper.toml"
    mission.write_text(papers_mission_text())
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "swarmgcs",
            "fly",
            str(mission),
            "--speedup",
            SPEEDUP,
            "--log-dir",
            str(tmp_path),
            "--no-report",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
    )
    seen = []
    assert proc.stdout is not None
    for line in proc.stdout:
        seen.append(line)
        if "square" in line and "RMS" in line:  # the law is flying the square
            proc.send_signal(signal.SIGINT)
            break
    rest, _ = proc.communicate(timeout=240)
    text = "".join(seen) + rest
    assert proc.returncode == 130, text[-3000:]
    flight = _only_flight(tmp_path)
    summary = json.loads((flight / "summary.json").read_text())
    assert summary["result"].startswith("interrupted")
    assert summary["landed"] == 20
    names = [s["name"] for s in summary["stages"]]
    assert names == ["takeoff", "square"]  # the square stays, not completed, and why
    assert not summary["stages"][1]["completed"]
    assert summary["stages"][1]["note"].startswith("aborted: interrupted")
    events = [e["kind"] for e in read_events(flight)]
    assert "abort" in events and events[-1] == "landed"
    assert read_record(flight).scalars["t"].size > 50


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_an_internal_error_in_flight_still_lands_every_vehicle(tmp_path, monkeypatch):
    """A bug in the law mid-formation: the runner says so and brings the swarm down."""
    import asyncio
    import io

    from swarmgcs import control, mission
    from swarmgcs.clock import SimulatorClock
    from swarmgcs.fly import EmbeddedSitl
    from swarmgcs.link.gcs import GroundStation
    from swarmgcs.runner import Runner

    text = papers_mission_text().replace("count = 20 ", "count = 4 ")
    path = tmp_path / "small.toml"
    path.write_text(text)
    m = mission.load(path)
    sitl = EmbeddedSitl(m, 4.0)
    sitl.start(tmp_path / "sitl.log")

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    async def fly():
        async with GroundStation(sitl.urls, origin=m.sitl.home, clock=SimulatorClock(4.0)) as gcs:
            ids = await gcs.wait_ready(count=4, timeout=30, min_fix=3)
            monkeypatch.setattr(control, "formation_velocity", broken)
            runner = Runner(m, gcs, ids, out=io.StringIO())
            return await runner.run(), runner.out.getvalue()

    try:
        summary, said = asyncio.run(fly())
    finally:
        sitl.stop()
    assert summary["result"] == "internal error: RuntimeError: boom"
    assert summary["landed"] == 4
    assert [s["name"] for s in summary["stages"]] == ["takeoff", "square"]
    assert summary["stages"][1]["note"] == "aborted: internal error: RuntimeError: boom"
    assert "internal error" in said and "all 4 vehicles landed and disarmed" in said


def test_ports_taken_after_they_were_found_free_move_the_embedded_sitl_on(tmp_path, capsys):
    """Two flights started together both find the mission's base port free; the second
    simulator's bind then fails. Seen in the suite: fly took the simulator's "Address
    already in use" for its ready line ("ready" is in "already"), flew another test's
    simulator and spoiled both flights. Now the error is no ready line, and the embedded
    SITL is started again on the next free block."""
    import socket

    from swarmgcs import mission
    from swarmgcs.fly import READY_LINE, EmbeddedSitl
    from swarmgcs.link.ports import free_udp_block

    taken = "sitl: error: cannot listen on 127.0.0.1:14541: Address already in use"
    assert not READY_LINE.match(taken)
    assert READY_LINE.match("sitl: ready on udp 127.0.0.1:14541-14544, Ctrl-C to stop")
    base = free_udp_block(4)
    text = papers_mission_text().replace("count = 20 ", "count = 4 ")
    path = tmp_path / "small.toml"
    path.write_text(text.replace("[sitl]\n", f"[sitl]\nbase_port = {base}\n", 1))
    sitl = EmbeddedSitl(mission.load(path), 1.0)
    assert sitl.base_port == base
    thief = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    thief.bind(("127.0.0.1", base + 2))  # taken after the check, before the simulator binds
    try:
        sitl.start(tmp_path / "sitl.log")
        try:
            assert sitl.base_port > base + 2 and sitl.proc.poll() is None
            assert sitl.urls == f"udpout:127.0.0.1:{sitl.base_port}-{sitl.base_port + 3}"
            assert sum(bool(READY_LINE.match(line)) for line in sitl.lines) == 1, sitl.lines
            assert any(f"udp 127.0.0.1:{sitl.base_port} " in line for line in sitl.lines)
            probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            with pytest.raises(OSError):  # the simulator holds its ports
                probe.bind(("127.0.0.1", sitl.base_port))
            probe.close()
        finally:
            sitl.stop()
    finally:
        thief.close()
    said = capsys.readouterr().out
    assert f"tries 127.0.0.1:{sitl.base_port}-{sitl.base_port + 3}" in said
