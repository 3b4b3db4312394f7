"""MAVLink 2 message signing of every simulated vehicle, as ArduPilot does it.

Each vehicle has a 32-byte secret key, or none (signing off: everything is accepted
and nothing is signed). With a key, every inbound frame is checked by :meth:`Signing.check`
(https://mavlink.io/en/guide/message_signing.html) before the vehicle acts on it:

1. An unsigned frame (MAVLink 1 included) is refused, ``UNSIGNED``, except RADIO_STATUS
   and RADIO, which ArduPilot's accept_unsigned_callback lets through (a radio injects
   them and cannot sign; a wrongly signed or replayed one passes too, as there).
2. The signature, the first 6 bytes of SHA-256(key + the frame up to and including its
   link id and timestamp), must equal the frame's last 6 bytes, else ``BAD_SIGNATURE``.
3. Only then the timestamp (10 us units since 2015-01-01 UTC, 48 bits): on a known
   stream, one (link id, source system, source component), it must be strictly greater
   than the last one accepted there; a new stream's may be at most 60 s behind the
   vehicle's own timestamp; else ``REPLAY``. Accepted: the stream keeps the timestamp
   and the vehicle's own becomes the larger of the two.

Each vehicle's state is a pymavlink ``MAVLinkSigning`` (key, own timestamp, link id,
sign_outgoing, and ``stream_timestamps``, the per-stream dict): :class:`~sitl.vehicle.Fleet`
hands in its encoders' own, so the frames a vehicle sends are signed with the same key
and timestamp (pymavlink adds 1 per frame sent) that the checks use, as ArduPilot shares
one ``mavlink_signing_t``. Streams are kept across a key change, as ArduPilot keeps them.

No sockets here; files only for :func:`load_key` and the ``--state-dir`` key files
(:class:`KeyStore`). A key is never printed or logged. This module must not import swarmgcs.
"""

from __future__ import annotations

import enum
import hashlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

KEY_BYTES = 32
MAVLINK_EPOCH_UNIX_S = 1420070400
"""s: 2015-01-01 00:00 UTC as a UNIX time, the zero of signing timestamps."""
TICKS_PER_S = 100_000
"""Signing timestamps count 10 us."""
NEW_STREAM_WINDOW = 60 * TICKS_PER_S
"""A new stream's first timestamp may be this far behind the vehicle's own (60 s)."""
MAX_TIMESTAMP = (1 << 48) - 1
"""The wire carries 48 bits."""
SIGNATURE_BLOCK = 13
"""bytes at the end of a signed frame: link id (1), timestamp (6), signature (6)."""
_STX_V2 = 0xFD
_IFLAG_SIGNED = 0x01
UNSIGNED_ALLOWED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO})
"""Accepted unsigned from a vehicle with a key (ArduPilot's accept_list)."""
KEY_FILE_PATTERN = "signing-{index}.key"


class Verdict(enum.Enum):
    """What :meth:`Signing.check` makes of a frame."""

    ACCEPTED = "accepted"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad signature"
    REPLAY = "replay"

    @property
    def counter(self) -> str:
        """The Fleet counter of a refusal (``rx_unsigned``, ``rx_bad_signature``, ``rx_replay``)."""
        return "rx_" + self.value.replace(" ", "_")


REJECT_COUNTERS = tuple(v.counter for v in Verdict if v is not Verdict.ACCEPTED)


class KeyFileError(Exception):
    """A key file that cannot be used (one line naming the file, never the key)."""


def load_key(path: str | os.PathLike) -> bytes:
    """The 32 raw bytes of key file ``path``; KeyFileError if it is missing, unreadable or
    not exactly 32 bytes long."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise KeyFileError(f"signing key file {path}: no such file") from None
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise KeyFileError(f"signing key file {path}: cannot read it: {reason}") from None
    if len(data) != KEY_BYTES:
        raise KeyFileError(
            f"signing key file {path}: {len(data)} bytes, a key is exactly {KEY_BYTES} raw bytes"
        )
    return data


def timestamp_of_unix(unix_s: float) -> int:
    """The signing timestamp (10 us since 2015-01-01 UTC) of UNIX time ``unix_s`` (s), >= 0."""
    return max(0, min(MAX_TIMESTAMP, int((unix_s - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S)))


def signature(key: bytes, frame: bytes) -> bytes:
    """The 6 signature bytes of a signed ``frame`` under ``key`` (its last 6 are ignored)."""
    return hashlib.sha256(key + frame[:-6]).digest()[:6]


class Signing:
    """The signing state of N vehicles: keys, own timestamps, stream timestamps."""

    def __init__(self, n: int, states: Sequence[mavlink.MAVLinkSigning] | None = None) -> None:
        if states is None:
            states = [mavlink.MAVLinkSigning() for _ in range(n)]
        if len(states) != n:
            raise ValueError(f"{len(states)} signing states for {n} vehicles")
        self.n = n
        self.states = list(states)
        """Per vehicle: pymavlink's signing state (shared with its encoder when a Fleet's)."""
        self.keys: list[bytes | None] = [s.secret_key for s in self.states]
        """Per vehicle: the key, None when signing is off (the one test of the hot path)."""
        self.active = any(k is not None for k in self.keys)
        """Some vehicle has a key."""
        self.verified = 0
        """Frames whose signature and timestamp passed a vehicle's key, over all vehicles (the
        links let only such a frame move a keyed vehicle's reply address)."""

    def set_key(self, i: int, key: bytes | None, timestamp: int = 0) -> None:
        """Vehicle i signs and checks with ``key`` from now on (None or all zeros: signing
        off); its own timestamp becomes at least ``timestamp``."""
        if key is not None:
            key = bytes(key)
            if len(key) != KEY_BYTES:
                raise ValueError(f"a signing key is {KEY_BYTES} bytes, not {len(key)}")
            if not any(key):
                key = None
        st = self.states[i]
        st.secret_key = key
        st.sign_outgoing = key is not None
        st.link_id = 0
        self.keys[i] = key
        self.active = any(k is not None for k in self.keys)
        if key is not None:
            self.advance(i, timestamp)

    def timestamp(self, i: int) -> int:
        """Vehicle i's own signing timestamp (the next frame it sends carries it)."""
        return self.states[i].timestamp

    def advance(self, i: int, timestamp: int) -> None:
        """Vehicle i's own timestamp becomes at least ``timestamp`` (never goes back)."""
        st = self.states[i]
        st.timestamp = max(st.timestamp, min(int(timestamp), MAX_TIMESTAMP))

    def check(self, i: int, msg: mavlink.MAVLink_message) -> Verdict:
        """The verdict of vehicle i on decoded ``msg`` (its ``get_msgbuf()`` the whole frame)."""
        key = self.keys[i]
        if key is None:
            return Verdict.ACCEPTED
        verdict = self._verdict(i, key, msg)
        if verdict is Verdict.ACCEPTED:
            self.verified += 1
        elif msg.get_msgId() in UNSIGNED_ALLOWED:
            return Verdict.ACCEPTED
        return verdict

    def _verdict(self, i: int, key: bytes, msg: mavlink.MAVLink_message) -> Verdict:
        frame = bytes(msg.get_msgbuf())
        if len(frame) < SIGNATURE_BLOCK + 12 or frame[0] != _STX_V2 or not frame[2] & _IFLAG_SIGNED:
            return Verdict.UNSIGNED
        # The signature first, the timestamp after. pymavlink's own check_signature stores
        # the stream's timestamp before it compares the signature, so there one wrongly
        # signed frame with a far-future timestamp would make every later genuine frame of
        # that stream a "replay" and lock the real ground station out.
        if signature(key, frame) != frame[-6:]:
            return Verdict.BAD_SIGNATURE
        st = self.states[i]
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[-13], msg.get_srcSystem(), msg.get_srcComponent())
        last = st.stream_timestamps.get(stream)
        if last is not None:
            if stamp <= last:
                return Verdict.REPLAY
        elif stamp + NEW_STREAM_WINDOW < st.timestamp:
            return Verdict.REPLAY
        st.stream_timestamps[stream] = stamp
        if stamp > st.timestamp:
            st.timestamp = stamp
        return Verdict.ACCEPTED


class KeyStore:
    """Keys set by SETUP_SIGNING kept per vehicle index ``i`` in ``directory`` (the
    ``--state-dir``): ``signing-<i>.key``, the 32 raw bytes, mode 0600, as ArduPilot keeps
    its key in persistent storage. Signing turned off removes the file."""

    def __init__(self, directory: Path | str) -> None:
        self.directory = Path(directory)
        self._reported: set[Path] = set()

    def path(self, i: int) -> Path:
        return self.directory / KEY_FILE_PATTERN.format(index=i)

    def load(self, i: int) -> bytes | None:
        """Vehicle i's saved key, None if it has none; KeyFileError for a bad file."""
        path = self.path(i)
        return load_key(path) if path.exists() else None

    def save(self, i: int, key: bytes | None) -> None:
        """Keep ``key`` for vehicle i (None: remove it), atomically. A failure is reported
        once per file on stderr (naming the file) and does not stop the simulation."""
        path = self.path(i)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            if key is None:
                path.unlink(missing_ok=True)
                return
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.fchmod(fd, 0o600)
                os.write(fd, key)
            finally:
                os.close(fd)
            os.replace(tmp, path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            if path not in self._reported:
                self._reported.add(path)
                reason = exc.strerror or str(exc)
                print(f"sitl: cannot save the signing key to {path}: {reason}", file=sys.stderr)
