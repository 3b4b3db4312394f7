"""Persistent parameters (``--state-dir``): the store, its files, and the process across a restart.

The store is tested on its own (file layout, atomic replacement, corrupt files);
the start-up path in process (``cli.build``: saved values applied as PARAM_SET
would, SYSID_THISMAV read at boot); and ``python -m sitl`` twice over real UDP.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from test_sitl_cli import REPO, Gcs, M, free_base_port, sitl_processes

from sitl import cli, paramstore
from sitl.paramstore import ParamStore, StateError

pytestmark = pytest.mark.slow  # the simulator process, restarted, in real time


@pytest.fixture
def sitl_factory():
    yield from sitl_processes()


def state_doc(path) -> dict:
    return json.loads(path.read_text())


# ---- the store ---------------------------------------------------------------------------


def test_a_vehicle_without_a_file_has_nothing_saved_and_nothing_is_written(tmp_path):
    store = ParamStore(tmp_path / "new" / "dir")  # made if missing
    assert store.load(0) == {} and store.load(7) == {}
    assert list((tmp_path / "new" / "dir").iterdir()) == []


def test_each_accepted_value_is_saved_in_the_vehicles_own_file(tmp_path):
    store = ParamStore(tmp_path)
    store.load(1)
    store.record(1, "FS_GCS_ENABLE", 5)
    store.record(1, "WPNAV_SPEED", 300.0)
    store.record(1, "FS_GCS_ENABLE", 4)  # the latest value wins
    assert sorted(p.name for p in tmp_path.iterdir()) == ["vehicle-1.json"]  # no temp left
    assert state_doc(tmp_path / "vehicle-1.json") == {
        "format": 1,
        "params": {"FS_GCS_ENABLE": 4.0, "WPNAV_SPEED": 300.0},
    }
    again = ParamStore(tmp_path)
    assert again.load(1) == {"FS_GCS_ENABLE": 4.0, "WPNAV_SPEED": 300.0}
    assert again.load(0) == {}
    again.record(1, "RTL_ALT", 2000)  # keeps what it loaded
    assert state_doc(tmp_path / "vehicle-1.json")["params"] == {
        "FS_GCS_ENABLE": 4.0,
        "RTL_ALT": 2000.0,
        "WPNAV_SPEED": 300.0,
    }


def test_a_failed_write_leaves_the_old_file_whole_and_does_not_raise(tmp_path, monkeypatch, capsys):
    store = ParamStore(tmp_path)
    store.record(0, "FS_GCS_ENABLE", 5)
    before = (tmp_path / "vehicle-0.json").read_bytes()

    def no_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(paramstore.os, "replace", no_replace)
    store.record(0, "FS_GCS_ENABLE", 1)
    store.record(0, "FS_GCS_ENABLE", 2)
    assert (tmp_path / "vehicle-0.json").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["vehicle-0.json"]  # temp removed
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"sitl: cannot save parameters to {tmp_path / 'vehicle-0.json'}: No space left on device"
    ]  # once per file
    assert store.values[0] == {"FS_GCS_ENABLE": 2.0}


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (b"{not json", "not JSON"),
        (b"", "not JSON"),
        (b"\xff\xfe\x00garbage", "cannot read it"),
        (b"[1, 2]", "not a format 1 SITL state file"),
        (b'{"format": 2, "params": {}}', "not a format 1 SITL state file"),
        (b'{"format": 1, "params": [1]}', "'params' is not a table"),
        (b'{"format": 1, "params": {"FS_GCS_ENABLE": "5"}}', "FS_GCS_ENABLE = '5' is not a number"),
        (b'{"format": 1, "params": {"FS_GCS_ENABLE": true}}', "is not a number"),
        (b'{"format": 1, "params": {"FS_GCS_ENABLE": NaN}}', "is not a number"),
        (b'{"format": 1, "params": {"FS_GCS_ENABLE": 1e999}}', "is not a number"),
        (b'{"format": 1, "params": {"X": ' + b"9" * 400 + b"}}", "is not a number"),
        (b"[" * 100_000, "not JSON"),
    ],
)
def test_a_corrupt_state_file_is_one_line_naming_it(tmp_path, content, needle):
    path = tmp_path / "vehicle-0.json"
    path.write_bytes(content)
    with pytest.raises(StateError) as err:
        ParamStore(tmp_path).load(0)
    message = str(err.value)
    assert message.startswith(f"state file {path}: ") and needle in message
    assert "\n" not in message and len(message) < 300


def test_an_unreadable_state_file_or_directory_is_a_state_error(tmp_path):
    (tmp_path / "vehicle-0.json").mkdir()  # a directory where the file should be
    with pytest.raises(StateError, match=r"vehicle-0\.json: cannot read it"):
        ParamStore(tmp_path).load(0)
    (tmp_path / "plain").write_text("x")
    with pytest.raises(StateError, match=r"state directory .*plain: "):
        ParamStore(tmp_path / "plain")


# ---- start-up in process ----------------------------------------------------------------


def build(tmp_path, count: int, *extra: str) -> cli.Sim:
    args = cli.build_parser().parse_args(
        ["--count", str(count), "--base-port", str(free_base_port(count)), *extra]
    )
    return cli.build(args)


def param_set(fleet, i: int, name: str, value: float) -> None:
    """A PARAM_SET from system 255 handled by vehicle row i, as the server would."""
    enc = M.MAVLink(None, srcSystem=255, srcComponent=190)
    msg = enc.param_set_encode(i + 1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
    assert fleet.handle(i, enc.decode(bytearray(msg.pack(enc))))


def test_saved_values_are_applied_as_param_set_would_and_later_sets_are_saved(tmp_path, capsys):
    (tmp_path / "vehicle-1.json").write_text(
        json.dumps(
            {
                "format": 1,
                "params": {
                    "WPNAV_SPEED": 200.0,  # a cascade limit: applied to the physics too
                    "FS_GCS_ENABLE": 4.6,  # an integer: rounded
                    "RTL_ALT": -5.0,  # out of range: refused, default kept
                    "NO_SUCH_PARAM": 1.0,
                    "SYSID_THISMAV": 42.0,  # read at boot: the system id
                },
            }
        )
    )
    sim = build(tmp_path, 2, "--state-dir", str(tmp_path))
    try:
        fleet = sim.fleet
        assert fleet.sysids == [1, 42]
        assert fleet.states.params["SYSID_THISMAV"].tolist() == [1.0, 42.0]
        assert fleet.states.params["WPNAV_SPEED"].tolist() == [500.0, 200.0]
        assert fleet.speed_limits(1)[0] == pytest.approx(2.0)
        assert sim.world._cascade_groups is not None  # vehicle 2 flies its own limits
        assert fleet.states.params["FS_GCS_ENABLE"].tolist() == [0.0, 5.0]
        assert fleet.states.params["RTL_ALT"].tolist() == [1500.0, 1500.0]
        warnings = capsys.readouterr().err.splitlines()
        assert len(warnings) == 2
        prefix = f"sitl: warning: {tmp_path / 'vehicle-1.json'}: "
        assert all(w.startswith(prefix) for w in warnings)
        assert "RTL_ALT = -5 ignored" in warnings[0] and "NO_SUCH_PARAM" in warnings[1]
        # A PARAM_SET (by the 4.7 name) is saved under the old name, on the vehicle's file.
        param_set(fleet, 0, "MAV_GCS_SYSID", 250.0)
        assert state_doc(tmp_path / "vehicle-0.json") == {
            "format": 1,
            "params": {"SYSID_MYGCS": 250.0},
        }
        param_set(fleet, 0, "FS_GCS_TIMEOUT", -1.0)  # refused: not saved
        assert state_doc(tmp_path / "vehicle-0.json")["params"] == {"SYSID_MYGCS": 250.0}
    finally:
        sim.server.link.close()


def test_without_a_state_dir_nothing_is_saved(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sim = build(tmp_path, 1)
    try:
        assert sim.store is None and sim.fleet.on_param_set is None
    finally:
        sim.server.link.close()
    assert list(tmp_path.iterdir()) == []


def test_saved_system_ids_that_collide_on_a_shared_link_are_a_usage_error(tmp_path):
    for i in (0, 1):
        (tmp_path / f"vehicle-{i}.json").write_text('{"format": 1, "params": {"SYSID_THISMAV": 9}}')
    args = cli.build_parser().parse_args(
        ["--count", "2", "--gcs", "udpout:127.0.0.1:14550", "--state-dir", str(tmp_path)]
    )
    with pytest.raises(cli.UsageError, match="same"):
        cli.build(args)


# ---- the process ------------------------------------------------------------------------


@pytest.mark.timeout(120)
def test_a_parameter_set_over_udp_survives_a_restart(sitl_factory, tmp_path):
    state = tmp_path / "state"
    sitl = sitl_factory(2, "--state-dir", str(state), speedup=10)
    assert any(f"parameters kept in {state}" in line for line in sitl.lines)
    gcs = Gcs(f"udpout:127.0.0.1:{sitl.port(2)}", target=2, speedup=10)
    try:
        gcs.beat(force=True)
        gcs.wait("HEARTBEAT")
        assert gcs.get_param("FS_GCS_ENABLE") == 0
        assert gcs.set_param("FS_GCS_ENABLE", 5, M.MAV_PARAM_TYPE_INT8) == 5
        assert gcs.set_param("MAV_GCS_SYSID", 250, M.MAV_PARAM_TYPE_INT16) == 250
    finally:
        gcs.close()
    code, _, err = sitl.stop()
    assert code == 0, err
    assert sorted(os.listdir(state)) == ["vehicle-1.json"]  # vehicle 2 is index 1
    assert state_doc(state / "vehicle-1.json") == {
        "format": 1,
        "params": {"FS_GCS_ENABLE": 5.0, "SYSID_MYGCS": 250.0},
    }

    again = sitl_factory(2, "--state-dir", str(state), speedup=10)
    for target, want in ((2, (5.0, 250.0)), (1, (0.0, 255.0))):
        gcs = Gcs(f"udpout:127.0.0.1:{again.port(target)}", target=target, speedup=10)
        try:
            gcs.beat(force=True)
            gcs.wait("HEARTBEAT")
            assert (gcs.get_param("FS_GCS_ENABLE"), gcs.get_param("SYSID_MYGCS")) == want
        finally:
            gcs.close()
    code, _, err = again.stop()
    assert code == 0, err


@pytest.mark.timeout(30)
def test_a_corrupt_state_file_stops_the_start_with_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "vehicle-1.json"
    bad.write_text('{"format": 1, "params": {')
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sitl",
            "--count",
            "2",
            "--base-port",
            str(free_base_port(2)),
            "--state-dir",
            str(tmp_path),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"sitl: error: state file {bad}: not JSON")
    assert "Traceback" not in r.stderr and r.stdout == ""
    assert bad.read_text() == '{"format": 1, "params": {'  # left as it was
