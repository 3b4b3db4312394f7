"""MAVLink 2 signing in the simulator (sitl/signing.py, issue 14).

Three layers: the check itself on frames made by pymavlink and decoded as the server
decodes them (no key on the parser); a Fleet in process (what a refused frame does and
does not do, the signing clock, the links' reply address); and ``python -m sitl`` as a
process attacked over loopback UDP by a stranger written directly on pymavlink (a raw
socket and a ``MAVLink`` encoder), beside a ground station that has the key.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: speak MAVLink 2

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import cli, signing
from sitl.geodesy import LocalTangentPlane
from sitl.params import load_airframe
from sitl.server import SharedPort, VehiclePorts, _parser, parse_datagram
from sitl.signing import KeyFileError, KeyStore, Signing, Verdict, load_key
from sitl.vehicle import TEXT_SIGNING_ARMED, Fleet
from sitl.world import World

M = mavlink
REPO = Path(__file__).resolve().parents[1]
KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM
GUIDED = 4
TICKS = signing.TICKS_PER_S
SUMMARY = re.compile(r"signing refused (\d+) unsigned, (\d+) bad signature, (\d+) replay")


# ---- helpers -----------------------------------------------------------------------------
class Sink:
    """A pymavlink ``file``: keeps every frame written."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


def encoder(
    key: bytes | None = None, timestamp: int = 0, sysid: int = 255, comp: int = 190, link_id=0
) -> tuple[M.MAVLink, Sink]:
    sink = Sink()
    mav = M.MAVLink(sink, srcSystem=sysid, srcComponent=comp)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = timestamp
    return mav, sink


def arm_frame(mav: M.MAVLink, sink: Sink, target: int = 1, arm: float = 1.0) -> bytes:
    mav.command_long_send(target, 1, ARM, 0, arm, 0, 0, 0, 0, 0, 0)
    return sink.frames[-1]


def decode(frame: bytes):
    """One frame decoded as the server decodes it (a parser without a key)."""
    msgs, bad = parse_datagram(_parser(), frame)
    assert bad == 0 and len(msgs) == 1
    return msgs[0]


def stamp_of(frame: bytes) -> int:
    return int.from_bytes(frame[-12:-6], "little")


def with_crc(frame: bytearray, msg_id: int) -> bytes:
    """``frame`` (signed, MAVLink 2) with its CRC made right again after an edit."""
    n = frame[1]
    crc = M.x25crc(bytes(frame[1 : 10 + n]))
    crc.accumulate(bytes([M.mavlink_map[msg_id].crc_extra]))
    frame[10 + n : 12 + n] = crc.crc.to_bytes(2, "little")
    return bytes(frame)


def keyed(own: int = 1000 * TICKS) -> Signing:
    s = Signing(1)
    s.set_key(0, KEY, own)
    return s


def now_stamp() -> int:
    return signing.timestamp_of_unix(time.time())


# ---- the check ---------------------------------------------------------------------------
def test_no_key_accepts_everything_and_a_zero_key_is_no_key():
    s = Signing(2)
    mav, sink = encoder(OTHER_KEY, 5)
    assert s.check(0, decode(arm_frame(mav, sink))) is Verdict.ACCEPTED
    assert s.check(0, decode(arm_frame(*encoder()))) is Verdict.ACCEPTED
    assert not s.active
    s.set_key(1, bytes(32), 123)
    assert s.keys == [None, None] and not s.active and not s.states[1].sign_outgoing
    s.set_key(1, KEY)
    assert s.active and s.states[1].sign_outgoing and s.states[1].secret_key == KEY
    assert s.check(0, decode(arm_frame(*encoder()))) is Verdict.ACCEPTED  # vehicle 0: no key
    with pytest.raises(ValueError):
        s.set_key(0, KEY[:31])


def test_a_good_signature_is_accepted_and_raises_the_own_timestamp():
    s = keyed(own=1000 * TICKS)
    mav, sink = encoder(KEY, 1000 * TICKS + 777, sysid=255, comp=190, link_id=3)
    frame = arm_frame(mav, sink)
    assert s.check(0, decode(frame)) is Verdict.ACCEPTED
    assert s.states[0].stream_timestamps == {(3, 255, 190): 1000 * TICKS + 777}
    assert s.timestamp(0) == 1000 * TICKS + 777
    assert s.verified == 1


def test_wrong_key_and_tampered_bytes_are_bad_signatures():
    s = keyed()
    stamp = 1000 * TICKS + 1
    wrong = arm_frame(*encoder(OTHER_KEY, stamp))
    assert s.check(0, decode(wrong)) is Verdict.BAD_SIGNATURE
    good = arm_frame(*encoder(KEY, stamp))
    # A payload byte changed (param1: disarm -> something else) with the CRC made right,
    # the timestamp moved on by one, the link id, and the signature itself.
    payload = bytearray(good)
    payload[10] ^= 0x40
    edits = [with_crc(payload, M.MAVLINK_MSG_ID_COMMAND_LONG)]
    for offset in (-12, -13, -1):
        b = bytearray(good)
        b[offset] ^= 0x01
        edits.append(bytes(b))
    for frame in edits:
        assert s.check(0, decode(frame)) is Verdict.BAD_SIGNATURE
    assert s.states[0].stream_timestamps == {} and s.timestamp(0) == 1000 * TICKS
    assert s.check(0, decode(good)) is Verdict.ACCEPTED  # the untouched frame still is


def test_unsigned_frames_are_refused_mavlink_1_too():
    s = keyed()
    assert s.check(0, decode(arm_frame(*encoder()))) is Verdict.UNSIGNED
    mav, sink = encoder()
    mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0, force_mavlink1=True)
    assert sink.frames[-1][0] == 0xFE
    assert s.check(0, decode(sink.frames[-1])) is Verdict.UNSIGNED
    assert s.verified == 0


def test_the_same_bytes_twice_and_an_older_timestamp_are_replays():
    s = keyed()
    mav, sink = encoder(KEY, 1000 * TICKS + 10)
    first = arm_frame(mav, sink)
    second = arm_frame(mav, sink)  # timestamp + 1
    assert s.check(0, decode(first)) is Verdict.ACCEPTED
    assert s.check(0, decode(first)) is Verdict.REPLAY  # the same bytes again
    assert s.check(0, decode(second)) is Verdict.ACCEPTED
    mav.signing.timestamp = 1000 * TICKS + 5  # older than the stream's last
    assert s.check(0, decode(arm_frame(mav, sink))) is Verdict.REPLAY
    mav.signing.timestamp = 1000 * TICKS + 11  # equal to the stream's last
    assert s.check(0, decode(arm_frame(mav, sink))) is Verdict.REPLAY
    # Another stream (component, link id) may be older than that one: it is new.
    other = arm_frame(*encoder(KEY, 1000 * TICKS + 5, comp=191))
    assert s.check(0, decode(other)) is Verdict.ACCEPTED
    other = arm_frame(*encoder(KEY, 1000 * TICKS + 5, link_id=1))
    assert s.check(0, decode(other)) is Verdict.ACCEPTED
    assert s.states[0].stream_timestamps[(0, 255, 190)] == 1000 * TICKS + 11


def test_a_new_stream_may_be_60_s_behind_not_61():
    s = keyed(own=5000 * TICKS)
    behind_61 = arm_frame(*encoder(KEY, (5000 - 61) * TICKS, sysid=250))
    assert s.check(0, decode(behind_61)) is Verdict.REPLAY
    assert (0, 250, 190) not in s.states[0].stream_timestamps
    exactly_60 = arm_frame(*encoder(KEY, (5000 - 60) * TICKS, sysid=251))
    assert s.check(0, decode(exactly_60)) is Verdict.ACCEPTED
    behind_59 = arm_frame(*encoder(KEY, (5000 - 59) * TICKS, sysid=250))
    assert s.check(0, decode(behind_59)) is Verdict.ACCEPTED
    assert s.timestamp(0) == 5000 * TICKS  # never moved back


def test_radio_status_passes_unsigned_and_badly_signed_but_is_not_verified():
    s = keyed()
    for mav, sink in (encoder(), encoder(OTHER_KEY, 2000 * TICKS)):
        mav.radio_status_send(200, 190, 100, 20, 30, 0, 0)
        assert s.check(0, decode(sink.frames[-1])) is Verdict.ACCEPTED
    assert s.verified == 0 and s.states[0].stream_timestamps == {}
    mav, sink = encoder()
    mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert s.check(0, decode(sink.frames[-1])) is Verdict.UNSIGNED


def test_a_forged_far_future_timestamp_does_not_lock_the_ground_station_out():
    s = keyed()
    gcs, gcs_sink = encoder(KEY, 1000 * TICKS + 1)
    assert s.check(0, decode(arm_frame(gcs, gcs_sink))) is Verdict.ACCEPTED
    # The attacker uses the ground station's stream with a timestamp years ahead.
    forged = arm_frame(*encoder(OTHER_KEY, 1000 * TICKS + 10**12))
    assert s.check(0, decode(forged)) is Verdict.BAD_SIGNATURE
    assert s.check(0, decode(arm_frame(gcs, gcs_sink))) is Verdict.ACCEPTED
    assert s.timestamp(0) < 1000 * TICKS + 10**6  # the forged stamp moved nothing
    # pymavlink's own check_signature stores the timestamp first: it would lock out.
    p = M.MAVLink(None)
    p.signing.secret_key, p.signing.timestamp = KEY, 1000 * TICKS
    assert p.check_signature(bytearray(forged), 255, 190) is False
    assert p.check_signature(bytearray(arm_frame(gcs, gcs_sink)), 255, 190) is False


def test_load_key_names_the_file_and_never_shows_the_key(tmp_path):
    good = tmp_path / "good.key"
    good.write_bytes(KEY)
    assert load_key(good) == KEY
    short = tmp_path / "short.key"
    short.write_bytes(KEY[:31])
    cases = [(short, "31 bytes"), (tmp_path / "missing.key", "no such file"), (tmp_path, "read")]
    for path, needle in cases:
        with pytest.raises(KeyFileError) as err:
            load_key(path)
        text = str(err.value)
        assert str(path) in text and needle in text and "\n" not in text
        assert KEY[:31].hex() not in text


def test_key_store_keeps_keys_mode_0600_and_forgets_them(tmp_path):
    store = KeyStore(tmp_path)
    assert store.load(0) is None
    store.save(0, KEY)
    path = tmp_path / "signing-0.key"
    assert path.read_bytes() == KEY and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert store.load(0) == KEY and store.load(1) is None
    store.save(0, None)
    assert not path.exists() and store.load(0) is None
    (tmp_path / "signing-1.key").write_bytes(b"x")
    with pytest.raises(KeyFileError, match=r"signing-1\.key: 1 bytes"):
        store.load(1)


def test_cli_keys_at_start_signing_key_overrides_the_state_dir(tmp_path):
    KeyStore(tmp_path).save(1, OTHER_KEY)
    f = tmp_path / "k.bin"
    f.write_bytes(KEY)
    ns = argparse.Namespace(state_dir=str(tmp_path), signing_key=None, count=3)
    _, keys, source = cli._load_keys(ns)
    assert keys == [None, OTHER_KEY, None] and source == str(tmp_path)
    ns.signing_key = str(f)
    _, keys, source = cli._load_keys(ns)
    assert keys == [KEY] * 3 and source == str(f)
    ns.signing_key = str(tmp_path / "nope")
    with pytest.raises(cli.UsageError, match="nope: no such file"):
        cli._load_keys(ns)
    text = " ".join(cli.build_parser().format_help().split())
    assert "--signing-key FILE" in text and "SETUP_SIGNING" in text and "32 raw bytes" in text


# ---- a Fleet in process ------------------------------------------------------------------
def make_fleet(n: int = 2, epoch: float | None = None) -> Fleet:
    pos = np.column_stack([np.arange(n) * 10.0, np.zeros(n), np.zeros(n)])
    world = World(load_airframe("f450"), pos, np.full(n, np.pi / 2), rng=np.random.default_rng(0))
    ltp = LocalTangentPlane(-35.363262, 149.165237, 584.0)
    epoch = time.time() if epoch is None else epoch
    return Fleet(world, ltp, list(range(1, n + 1)), unix_epoch_s=epoch)


def decode_all(frame: bytes) -> list:
    msgs, _ = parse_datagram(_parser(), frame)
    return msgs


def sent(fleet: Fleet, i: int) -> list[bytes]:
    frames = list(fleet.outbox[i].frames)
    fleet.outbox[i].frames.clear()
    fleet.dirty.clear()
    return frames


def test_a_refused_command_changes_nothing_and_everything_sent_is_signed():
    f = make_fleet()
    f.set_signing_key(0, KEY)
    for frame in (
        arm_frame(*encoder()),
        arm_frame(*encoder(OTHER_KEY, now_stamp())),
    ):
        assert f.handle(0, decode(frame)) is False
    assert not f.states.armed[0] and sent(f, 0) == []
    assert f.totals()["rx_messages"] == 0
    assert (f.counters["rx_unsigned"][0], f.counters["rx_bad_signature"][0]) == (1, 1)
    # The vehicle without a key obeys the unsigned arm and answers unsigned.
    assert f.handle(1, decode(arm_frame(*encoder(), target=2))) is True
    assert f.states.armed[1] and all(not fr[2] & 1 for fr in sent(f, 1))
    gcs, sink = encoder(KEY, now_stamp())
    assert f.handle(0, decode(arm_frame(gcs, sink))) is True
    assert f.states.armed[0]
    for _ in range(150):  # 1.5 s of telemetry
        f.world.step(4)
        f.tick(0.01)
        f.telemetry.tick(f.now)
    frames = sent(f, 0)
    checker = M.MAVLink(None)
    checker.signing.secret_key = KEY
    types = [m.get_type() for fr in frames for m in checker.parse_buffer(fr)]
    assert "COMMAND_ACK" in types and "HEARTBEAT" in types and len(types) == len(frames) > 20
    assert checker.signing.goodsig_count == len(frames) and checker.signing.badsig_count == 0
    stamps = [stamp_of(fr) for fr in frames]
    assert stamps == sorted(set(stamps))  # strictly increasing


def test_the_signing_clock_follows_simulated_time_ahead_of_the_wall():
    epoch = time.time()
    f = make_fleet(1, epoch=epoch)
    f.set_signing_key(0, KEY)
    start = f.signing.timestamp(0)
    assert abs(start - signing.timestamp_of_unix(epoch)) <= 1
    # 100 s of simulated time in a moment of wall time (a speed-up), one tick.
    f.world.steps = round(100.0 / f.world.dt)
    f.world.time_s = f.world.steps * f.world.dt
    f.tick(0.01)
    assert f.signing.timestamp(0) >= signing.timestamp_of_unix(epoch + 100.0)
    # A ground station that starts its stream from the wall clock is 100 s behind: a new
    # stream too old. Having read a signed frame of the vehicle, it signs after it: fine.
    late = arm_frame(*encoder(KEY, now_stamp()))
    assert f.handle(0, decode(late)) is False and f.counters["rx_replay"][0] == 1
    f.text(0, 6, "hello")
    heard = stamp_of(sent(f, 0)[-1])
    assert f.handle(0, decode(arm_frame(*encoder(KEY, heard + 1)))) is True
    assert f.states.armed[0]


def test_setup_signing_in_process_armed_refused_zero_key_off(tmp_path):
    f = make_fleet()
    store = KeyStore(tmp_path)
    f.on_signing_key = store.save
    mav, sink = encoder()
    mav.setup_signing_send(1, 1, list(KEY), now_stamp())
    setup = decode(sink.frames[-1])
    f.handle(0, decode(arm_frame(*encoder())))
    assert f.handle(0, setup) is True and f.signing.keys[0] is None
    texts = [m for fr in sent(f, 0) for m in decode_all(fr) if m.get_type() == "STATUSTEXT"]
    assert (texts[-1].severity, texts[-1].text) == (M.MAV_SEVERITY_WARNING, TEXT_SIGNING_ARMED)
    f.handle(0, decode(arm_frame(*encoder(), arm=0.0)))
    sent(f, 0)
    mav.setup_signing_send(2, 1, list(KEY), now_stamp())  # for vehicle 2: not vehicle 1's
    assert f.handle(0, decode(sink.frames[-1])) is False and f.signing.keys[0] is None
    assert f.handle(0, setup) is True
    assert f.signing.keys[0] == KEY and f.signing.keys[1] is None and sent(f, 0) == []
    assert store.load(0) == KEY
    mav.setup_signing_send(1, 1, [0] * 32, 0)  # unsigned: refused, the key stays
    assert f.handle(0, decode(sink.frames[-1])) is False and f.signing.keys[0] == KEY
    gcs, gsink = encoder(KEY, now_stamp())
    gcs.setup_signing_send(1, 1, [0] * 32, 0)
    assert f.handle(0, decode(gsink.frames[-1])) is True and f.signing.keys[0] is None
    assert store.load(0) is None and not f.signing.active


def test_unsigned_datagrams_do_not_take_the_replies_elsewhere():
    f = make_fleet(1)
    f.set_signing_key(0, KEY)
    link = VehiclePorts(f, "127.0.0.1", 0)
    port = link.socks[0].getsockname()[1]
    gcs_sock, stranger = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    try:
        for s in (gcs_sock, stranger):
            s.bind(("127.0.0.1", 0))
        gcs, sink = encoder(KEY, now_stamp())

        def deliver(sock, frame):
            sock.sendto(frame, ("127.0.0.1", port))
            time.sleep(0.02)
            link.read(link.socks[0].fileno())

        deliver(gcs_sock, arm_frame(gcs, sink, arm=0.0))
        assert link.peer[0] == gcs_sock.getsockname()
        deliver(stranger, arm_frame(*encoder()))
        deliver(stranger, arm_frame(*encoder(OTHER_KEY, now_stamp())))
        assert link.peer[0] == gcs_sock.getsockname()
        deliver(stranger, arm_frame(gcs, sink, arm=0.0))  # a signed frame, relayed: it moves
        assert link.peer[0] == stranger.getsockname()
        # The shared link: an unsigned broadcast HEARTBEAT no longer reaches any vehicle.
        shared = SharedPort(f, "udpout:127.0.0.1:9")
        try:
            mav, hb = encoder()
            mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            shared._route(decode(hb.frames[-1]))
            assert not np.isfinite(f.states.gcs_seen[0])
            gcs.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            shared._route(decode(sink.frames[-1]))
            assert f.states.gcs_seen[0] == f.now
        finally:
            shared.close()
    finally:
        link.close()
        gcs_sock.close()
        stranger.close()


# ---- the process, attacked ----------------------------------------------------------------
def run_sitl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sitl", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )


@pytest.mark.timeout(60)
def test_a_bad_key_file_is_one_line_and_exit_2(tmp_path):
    short = tmp_path / "short.key"
    short.write_bytes(KEY[:31])
    for path, needle in ((short, "31 bytes"), (tmp_path / "missing.key", "no such file")):
        r = run_sitl("--count", "2", "--signing-key", str(path))
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0] and needle in lines[0], r.stderr
        assert "Traceback" not in r.stderr and r.stdout == ""


@pytest.fixture
def sitl_factory():
    # test_sitl_cli's process helpers, imported here so the tests above need only sitl
    from test_sitl_cli import sitl_processes

    yield from sitl_processes()


def signed_gcs(port: int, key: bytes | None, target: int = 1):
    """test_sitl_cli's Gcs on ``port``, signing with ``key``; it records, of every frame from
    the target, whether it verified (``seen[True]``) or not (``seen[False]``)."""
    from test_sitl_cli import Gcs

    class SigningGcs(Gcs):
        def __init__(self) -> None:
            super().__init__(f"udpout:127.0.0.1:{port}", target=target)
            self.seen = {True: 0, False: 0}
            self.acks = 0
            self.use_key(key)

        def use_key(self, k: bytes | None) -> None:
            # signing needs MAVLink 2 from the start (tests/conftest.py says why)
            assert self.m.WIRE_PROTOCOL_VERSION == "2.0", self.m.WIRE_PROTOCOL_VERSION
            if k is None:
                self.m.disable_signing()
            else:  # accept all, so that unverified frames are seen (and counted)
                self.m.setup_signing(k, True, lambda mav, msg_id: True, None, 0)

        def recv(self, timeout: float = 0.05):
            msg = super().recv(timeout)
            if msg is not None and msg.get_srcSystem() == self.target:
                self.seen[bool(getattr(msg, "_signed", False))] += 1
                self.acks += msg.get_type() == "COMMAND_ACK"
            return msg

        def pump(self, seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                self.recv()

        def no_ack(self, send, seconds: float = 1.0) -> bool:
            """True if ``send()`` gets no COMMAND_ACK within ``seconds``."""
            before = self.acks
            send()
            self.pump(seconds)
            return self.acks == before

    return SigningGcs()


def stranger() -> tuple[socket.socket, M.MAVLink, Sink]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    mav, sink = encoder(sysid=255, comp=190)  # posing as the ground station
    return s, mav, sink


def attack(sock: socket.socket, mav: M.MAVLink, sink: Sink, port: int, count: int) -> None:
    """``count`` commands, one per datagram: arm (forced), GUIDED, take-off, a setpoint."""
    lat, lon = int(-35.3628 * 1e7), int(149.1660 * 1e7)
    sends = [
        lambda: mav.command_long_send(1, 1, ARM, 0, 1, 2989, 0, 0, 0, 0, 0),
        lambda: mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0),
        lambda: mav.command_long_send(1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 20),
        lambda: mav.set_position_target_global_int_send(
            0, 1, 1, 6, 0x0DF8, lat, lon, 30, 0, 0, 0, 0, 0, 0, 0, 0
        ),
    ]
    for k in range(count):
        sends[k % 4]()
        sock.sendto(sink.frames[-1], ("127.0.0.1", port))
        if k % 50 == 49:
            time.sleep(0.01)  # let the socket buffer drain


def received(sock: socket.socket) -> int:
    n = 0
    while True:
        try:
            sock.recvfrom(65535)
        except BlockingIOError:
            return n
        n += 1


def metres(a, b) -> float:
    dn = (a.lat - b.lat) * 1e-7 * 111_320.0
    de = (a.lon - b.lon) * 1e-7 * 111_320.0 * math.cos(math.radians(a.lat * 1e-7))
    return math.hypot(dn, de)


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_strangers_are_ignored_and_the_key_holder_obeyed(sitl_factory, tmp_path):
    key_file = tmp_path / "k.bin"
    key_file.write_bytes(KEY)
    sitl = sitl_factory(2, "--signing-key", str(key_file))
    assert any("signing: vehicles 1-2, key from" in line for line in sitl.lines)
    port = sitl.port(1)
    gcs = signed_gcs(port, KEY)
    sock, mav, sink = stranger()
    try:
        gcs.beat(force=True)
        before_hb = gcs.wait("HEARTBEAT")
        before = gcs.wait("GLOBAL_POSITION_INT")
        assert not before_hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        # 1000 unsigned commands, then 1000 signed with the wrong key.
        acks = gcs.acks
        attack(sock, mav, sink, port, 1000)
        gcs.pump(0.5)
        mav.signing.secret_key, mav.signing.sign_outgoing = OTHER_KEY, True
        mav.signing.timestamp = now_stamp()
        attack(sock, mav, sink, port, 1000)
        gcs.pump(1.0)
        hb = gcs.wait("HEARTBEAT")
        after = gcs.wait("GLOBAL_POSITION_INT")
        assert gcs.acks == acks and received(sock) == 0  # no ACK, not even a reply
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == before_hb.custom_mode
        assert metres(before, after) < 0.3 and abs(after.relative_alt - before.relative_alt) < 300
        # The key holder is obeyed, and every frame the vehicle sends verifies. (Longer
        # than the usual 3 s: on a loaded machine the simulator may still be working
        # through the 2,000 refused frames; CI once saw no answer within 3 s.)
        assert gcs.set_mode(GUIDED, timeout=10.0) == M.MAV_RESULT_ACCEPTED
        arm = gcs.m.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
        captured = arm.pack(gcs.m.mav)  # signed, kept for a replay
        gcs.m.write(captured)
        gcs.wait("HEARTBEAT", lambda h: h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        assert gcs.command(ARM, 0) == M.MAV_RESULT_ACCEPTED
        gcs.wait("HEARTBEAT", lambda h: not h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        # The captured arm, replayed from the stranger's socket and from the ground
        # station's own: refused, no ACK, still disarmed.
        acks = gcs.acks
        for _ in range(3):
            sock.sendto(captured, ("127.0.0.1", port))
            gcs.m.write(captured)
        gcs.pump(1.0)
        hb = gcs.wait("HEARTBEAT")
        assert gcs.acks == acks and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert gcs.seen[False] == 0 and gcs.seen[True] > 50
    finally:
        gcs.close()
        sock.close()
    code, rest, err = sitl.stop()
    assert code == 0, err
    summary = next(line for line in rest if line.startswith("sitl: stopped at"))
    assert SUMMARY.search(summary).groups() == ("1000", "1000", "6"), summary


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_setup_signing_turns_signing_on_and_off(sitl_factory, tmp_path):
    sitl = sitl_factory(2, "--state-dir", str(tmp_path))
    port = sitl.port(1)
    gcs = signed_gcs(port, None)
    sock, mav, sink = stranger()
    key_path = tmp_path / "signing-0.key"
    stamp = now_stamp()
    try:
        gcs.beat(force=True)
        gcs.wait("HEARTBEAT")
        assert gcs.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED  # unsigned works: no key yet
        # Armed: refused with ArduPilot's STATUSTEXT, and nothing changes.
        assert gcs.command(ARM, 1) == M.MAV_RESULT_ACCEPTED
        gcs.m.mav.setup_signing_send(1, 1, list(KEY), stamp)
        text = gcs.wait("STATUSTEXT", lambda m: m.text == TEXT_SIGNING_ARMED)
        assert text.severity == M.MAV_SEVERITY_WARNING
        assert gcs.command(ARM, 0) == M.MAV_RESULT_ACCEPTED  # still unsigned
        assert not key_path.exists()
        # Disarmed: signing on from the next frame; unsigned commands get nothing.
        gcs.m.mav.setup_signing_send(1, 1, list(KEY), stamp)
        gcs.wait("HEARTBEAT", lambda h: h.get_header().incompat_flags & 1)
        assert key_path.read_bytes() == KEY
        assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
        assert gcs.no_ack(lambda: gcs.m.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
        # The stranger's unsigned SETUP_SIGNING (a zero key; its own key) changes nothing.
        mav.setup_signing_send(1, 1, [0] * 32, 0)
        sock.sendto(sink.frames[-1], ("127.0.0.1", port))
        mav.setup_signing_send(1, 1, list(OTHER_KEY), now_stamp())
        sock.sendto(sink.frames[-1], ("127.0.0.1", port))
        gcs.pump(0.5)
        gcs.wait("HEARTBEAT", lambda h: h.get_header().incompat_flags & 1)
        assert key_path.read_bytes() == KEY
        # With the key, commands work and everything from the vehicle verifies.
        gcs.use_key(KEY)
        gcs.seen = {True: 0, False: 0}
        assert gcs.command(ARM, 1) == M.MAV_RESULT_ACCEPTED
        assert gcs.command(ARM, 0) == M.MAV_RESULT_ACCEPTED
        assert gcs.seen[False] == 0 and gcs.seen[True] > 5
        # Vehicle 2 was never keyed: it still obeys unsigned commands.
        other = signed_gcs(sitl.port(2), None, target=2)
        try:
            other.beat(force=True)
            assert other.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
        finally:
            other.close()
        # A signed all-zero key turns signing off: unsigned works again.
        gcs.m.mav.setup_signing_send(1, 1, [0] * 32, 0)
        gcs.wait("HEARTBEAT", lambda h: not h.get_header().incompat_flags & 1)
        assert not key_path.exists()
        gcs.use_key(None)
        assert gcs.command(ARM, 1) == M.MAV_RESULT_ACCEPTED
        assert gcs.command(ARM, 0) == M.MAV_RESULT_ACCEPTED
    finally:
        gcs.close()
        sock.close()
    code, rest, err = sitl.stop()
    assert code == 0, err
    summary = next(line for line in rest if line.startswith("sitl: stopped at"))
    unsigned, bad, replay = (int(g) for g in SUMMARY.search(summary).groups())
    assert unsigned >= 3 and bad == 0 and replay == 0, summary  # the GCS's heartbeats too
