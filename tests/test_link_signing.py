"""MAVLink 2 signing on the ground station's side: keys, keygen, the drop-and-count of
frames that are unsigned, signed with another key or replayed, and how the operator is
told (the table's column, the event, status). The vehicles here are written directly on
pymavlink over a real UDP socket; the simulator's side is tests/test_sitl_signing.py."""

from __future__ import annotations

import asyncio
import hashlib
import os
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs import mission
from swarmgcs.link.gcs import EventKind, GroundStation
from swarmgcs.link.signatures import SigningKeyError, load_key, timestamp_of, write_key
from swarmgcs.link.status import format_table

ROOT = Path(__file__).resolve().parents[1]


def swarmgcs(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarmgcs", *args],
        capture_output=True, text=True, input=stdin, timeout=60,
    )  # fmt: skip


@pytest.mark.slow  # `python -m swarmgcs` processes: about 1.5 s of imports each
def test_keygen_writes_32_random_bytes_readable_by_the_owner_only(tmp_path):
    a, b = tmp_path / "a.key", tmp_path / "b.key"
    r = swarmgcs("keygen", str(a))
    assert r.returncode == 0, r.stderr
    assert swarmgcs("keygen", str(b)).returncode == 0
    assert len(a.read_bytes()) == 32 and a.read_bytes() != b.read_bytes()
    assert stat.S_IMODE(a.stat().st_mode) == 0o600
    assert a.read_bytes().hex() not in r.stdout + r.stderr  # never printed
    again = swarmgcs("keygen", str(a))
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and str(a) in again.stderr
    assert "Traceback" not in again.stderr


@pytest.mark.slow  # `python -m swarmgcs` processes: about 1.5 s of imports each
def test_keygen_from_a_passphrase_gives_mavproxys_key(tmp_path):
    k = tmp_path / "p.key"
    r = swarmgcs("keygen", str(k), "--passphrase", stdin="correct horse\n")
    assert r.returncode == 0, r.stderr
    assert k.read_bytes() == hashlib.sha256(b"correct horse").digest()  # MAVProxy's rule
    assert "correct horse" not in r.stdout + r.stderr
    assert swarmgcs("keygen", str(k), "--passphrase", "--force", stdin="\n").returncode == 2


@pytest.mark.parametrize("size", [0, 31, 33])
def test_a_key_file_of_the_wrong_size_is_refused_naming_the_file(tmp_path, size):
    k = tmp_path / "bad.key"
    k.write_bytes(os.urandom(size))
    with pytest.raises(SigningKeyError, match=f"{k}: {size} bytes"):
        load_key(k)


@pytest.mark.slow  # `python -m swarmgcs` processes: about 1.5 s of imports each
def test_every_command_refuses_a_bad_key_file_in_one_line_with_exit_2(tmp_path):
    k = tmp_path / "bad.key"
    k.write_bytes(os.urandom(31))
    m = tmp_path / "m.toml"  # the paper's mission, with the key beside it
    text = (ROOT / "missions" / "square_triangle.toml").read_text()
    m.write_text(text.replace("[swarm]\n", '[swarm]\nsigning_key = "bad.key"\n', 1))
    for argv in (
        ("fly", str(m)),
        ("status", "-c", "udpout:127.0.0.1:9", "--signing-key", str(k)),
        ("tui", "--connect", "udpout:127.0.0.1:9", "--signing-key", str(k)),
        ("signing", "setup", "--key", str(k), "-c", "udpout:127.0.0.1:9"),
    ):
        r = swarmgcs(*argv)
        assert r.returncode == 2, (argv, r.stderr)
        assert r.stderr.count("\n") == 1 and str(k) in r.stderr and "Traceback" not in r.stderr


def test_a_missing_key_file_is_named(tmp_path):
    with pytest.raises(SigningKeyError, match="no such file"):
        load_key(tmp_path / "none.key")
    with pytest.raises(SigningKeyError, match="exists"):
        write_key(tmp_path / "k", os.urandom(32)) and write_key(tmp_path / "k", os.urandom(32))


def test_the_link_budget_counts_13_bytes_a_signed_frame():
    rates = {"GLOBAL_POSITION_INT": 10.0, "SYS_STATUS": 1.0}
    plain = mission.stream_bytes_per_s(20, rates)
    signed = mission.stream_bytes_per_s(20, rates, signed=True)
    assert signed - plain == pytest.approx(20 * 13 * (1 + 10 + 1))
    up0, down0 = mission.link_budget_bytes_per_s(20, 0.1)
    up1, down1 = mission.link_budget_bytes_per_s(20, 0.1, signed=True)
    assert up1 - up0 == pytest.approx(20 * 13 / 0.1 + 13)
    assert down1 - down0 == pytest.approx(20 * 13 * (10 + 2))


class Vehicle:
    """A vehicle on pymavlink that sends to the ground station's udpin port."""

    def __init__(self, sysid: int, addr, key: bytes | None) -> None:
        self.mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = timestamp_of(__import__("time").time())
        self.addr = addr
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def frame(self, msg) -> bytes:
        return msg.pack(self.mav)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def heartbeat(self) -> bytes:
        return self.frame(mav.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3))

    def position(self, lat: float, boot_ms: int = 1000) -> bytes:
        return self.frame(mav.MAVLink_global_position_int_message(
            boot_ms, int(lat * 1e7), 85455940, 518000, 30000, 0, 0, 0, 9000))  # fmt: skip


async def _spoofed_positions_are_dropped_and_told(key: bytes) -> None:
    gcs = GroundStation("udpin:127.0.0.1:0", signing_key=key, rate_period=0.2)
    events = []
    gcs.subscribe(events.append)
    async with gcs:
        addr = gcs.local_addresses()[0]
        real = Vehicle(3, addr, key)
        real.send(real.heartbeat())
        real.send(real.position(47.0))
        assert await gcs.wait_until(lambda: gcs.table.rows.get(3) is not None, 2.0)
        assert await gcs.wait_until(lambda: gcs.state(3).lat == pytest.approx(47.0, abs=1e-9), 2.0)
        captured = real.position(47.0)
        real.send(captured)  # it went out once, was heard, and was recorded by an attacker
        attackers = [Vehicle(3, addr, None), Vehicle(3, addr, os.urandom(32))]
        for i in range(100):
            for a in attackers:
                a.send(a.position(47.0 + i * 1e-6, 2000 + i))
            real.send(captured)  # replayed, again and again
        stranger = Vehicle(9, addr, None)
        stranger.send(stranger.heartbeat())
        await asyncio.sleep(0.6)
        assert gcs.state(3).lat == 47.0  # no spoofed position believed
        assert 9 not in gcs.table.rows  # an unsigned newcomer is not a vehicle
        st = gcs.codec.stats(3, 1)
        assert (st.unsigned, st.bad_signature, st.replayed) == (100, 100, 100)
        assert gcs.signing_rejected() == {3: 300, 9: 1}
        assert gcs.state(3).signing_rejected == 300
        told = [e for e in events if e.kind is EventKind.SIGNING_REJECTED]
        assert sorted(e.sysid for e in told) == [3, 9]  # once per source
        assert "unsigned" in told[0].detail
        table = format_table(gcs.table.states(), gcs.now(), gcs.signing_rejected())
        assert "REJECTED" in table and "system ids not heard signed: 9" in table
        real.send(real.position(47.000001, 5000))  # the real vehicle is still believed
        assert await gcs.wait_until(
            lambda: gcs.state(3).lat == pytest.approx(47.000001, abs=1e-9), 2.0
        )


def test_spoofed_replayed_and_unsigned_telemetry_is_dropped_counted_and_told():
    asyncio.run(asyncio.wait_for(_spoofed_positions_are_dropped_and_told(os.urandom(32)), 20))


async def _unsigned_ground_station_believes_the_spoofer() -> None:
    async with GroundStation("udpin:127.0.0.1:0", rate_period=0.2) as gcs:
        addr = gcs.local_addresses()[0]
        real, attacker = Vehicle(3, addr, None), Vehicle(3, addr, None)
        real.send(real.heartbeat())
        real.send(real.position(47.0))
        assert await gcs.wait_until(lambda: 3 in gcs.table.rows, 2.0)
        attacker.send(attacker.position(47.000001, 2000))
        assert await gcs.wait_until(
            lambda: gcs.state(3).lat == pytest.approx(47.000001, abs=1e-9), 2.0
        )


def test_without_a_key_the_same_spoofed_position_is_believed():
    """The control of the test above: what signing is there to stop."""
    asyncio.run(asyncio.wait_for(_unsigned_ground_station_believes_the_spoofer(), 20))
