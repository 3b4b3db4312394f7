"""MAVLink 2 message signing: keys, and the check of every signed frame that comes in.

Signing (https://mavlink.io/en/guide/message_signing.html) appends 13 bytes to a frame:
the link id, a 48-bit timestamp (10 us units since 2015-01-01 UTC) and the first 6 bytes
of SHA-256(key + frame up to the signature). pymavlink signs what we send; this module
checks what comes in, in the order the C library and ArduPilot check it:

1. the signature (a frame signed with another key is rejected before anything else);
2. the timestamp: newer than the last one accepted on the same stream (link id, system,
   component) -- a replayed frame is rejected -- or, for a stream not seen before, at
   most a minute behind our own timestamp;
3. only then the stream's timestamp moves on, and ours to the newest seen.

pymavlink's own ``check_signature`` stores the stream's timestamp before it checks the
signature, so one wrongly signed frame with a timestamp far in the future would lock a
genuine vehicle out; that is why the check is ours (a dozen lines over ``hashlib``).

Keys are 32 bytes in a file of their own (``swarmgcs keygen``: random, or SHA-256 of a
passphrase as MAVProxy's ``signing setup`` does), mode 0600. A key is never printed or
logged: errors name the file, never the content.
"""

from __future__ import annotations

import enum
import hashlib
import os
import secrets
import stat
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mav

__all__ = [
    "KEY_BYTES",
    "SIGNATURE_BYTES",
    "UNSIGNED_ALLOWED",
    "SigningKeyError",
    "StreamCheck",
    "Verdict",
    "key_from_passphrase",
    "load_key",
    "new_key",
    "timestamp_of",
    "write_key",
]

KEY_BYTES = 32
SIGNATURE_BYTES = mav.MAVLINK_SIGNATURE_BLOCK_LEN  # 13: link id, timestamp, signature
EPOCH_UNIX_S = 1420070400
"""2015-01-01 00:00 UTC: the signing timestamp's zero."""
NEW_STREAM_WINDOW = 60 * 100_000
"""A stream not seen before may start at most one minute behind our timestamp (units)."""
UNSIGNED_ALLOWED = frozenset({mav.MAVLINK_MSG_ID_RADIO_STATUS})
"""Messages accepted unsigned from a signing peer: a SiK radio's own RADIO_STATUS, which
ArduPilot lets through too (the radio cannot sign)."""


class SigningKeyError(ValueError):
    """A key file that is missing, unreadable or not 32 bytes (the message names the file)."""


class Verdict(enum.IntEnum):
    """What the check says of one incoming frame."""

    SIGNED = 0
    """Correctly signed, newer than the last frame of its stream."""
    UNSIGNED = 1
    """No signature."""
    BAD_SIGNATURE = 2
    """Signed with another key, or changed on the way."""
    REPLAY = 3
    """Correctly signed but not newer than its stream's last frame (or too old to start one)."""


def timestamp_of(unix_s: float) -> int:
    """The signing timestamp (10 us units since 2015-01-01) of a Unix time."""
    return max(0, int((unix_s - EPOCH_UNIX_S) * 100_000))


def new_key() -> bytes:
    """32 random bytes."""
    return secrets.token_bytes(KEY_BYTES)


def key_from_passphrase(passphrase: str) -> bytes:
    """SHA-256 of the passphrase's UTF-8 bytes, as MAVProxy's ``signing setup`` makes it."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_key(path: str | Path) -> bytes:
    """The 32-byte key in ``path``; SigningKeyError (naming the file) otherwise."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise SigningKeyError(f"signing key file {p}: no such file") from None
    except OSError as exc:
        raise SigningKeyError(f"signing key file {p}: cannot read it ({exc.strerror})") from None
    if len(data) != KEY_BYTES:
        raise SigningKeyError(
            f"signing key file {p}: {len(data)} bytes, a key has exactly {KEY_BYTES} "
            "(make one with `swarmgcs keygen FILE`)"
        )
    return data


def write_key(path: str | Path, key: bytes, *, overwrite: bool = False) -> Path:
    """Write ``key`` to a new file readable by its owner only (mode 0600)."""
    if len(key) != KEY_BYTES:
        raise SigningKeyError(f"a signing key has {KEY_BYTES} bytes, not {len(key)}")
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, stat.S_IRUSR | stat.S_IWUSR)
    except FileExistsError:
        raise SigningKeyError(f"signing key file {p}: exists (--force replaces it)") from None
    except OSError as exc:
        raise SigningKeyError(f"signing key file {p}: cannot write it ({exc.strerror})") from None
    try:
        os.fchmod(fd, stat.S_IRUSR | stat.S_IWUSR)  # an existing file keeps its mode otherwise
        os.write(fd, key)
    finally:
        os.close(fd)
    return p


class StreamCheck:
    """The incoming half of signing on one network: the key, our timestamp, and the newest
    timestamp accepted from each stream (link id, system id, component id)."""

    def __init__(self, key: bytes, timestamp: int) -> None:
        if len(key) != KEY_BYTES:
            raise SigningKeyError(f"a signing key has {KEY_BYTES} bytes, not {len(key)}")
        self.key = bytes(key)
        self.timestamp = timestamp
        """Our timestamp: the newest seen (the codec signs from it on)."""
        self.streams: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes | bytearray, src_system: int, src_component: int) -> Verdict:
        """The verdict on one whole frame whose CRC has been checked."""
        if len(frame) < SIGNATURE_BYTES + 12 or frame[0] != mav.PROTOCOL_MARKER_V2:
            return Verdict.UNSIGNED
        if not frame[2] & mav.MAVLINK_IFLAG_SIGNED:
            return Verdict.UNSIGNED
        digest = hashlib.sha256(self.key + bytes(frame[:-6])).digest()
        if digest[:6] != bytes(frame[-6:]):
            return Verdict.BAD_SIGNATURE
        link_id = frame[-13]
        stamp = int.from_bytes(frame[-12:-6], "little")
        key = (link_id, src_system, src_component)
        last = self.streams.get(key)
        if last is None:
            if stamp + NEW_STREAM_WINDOW < self.timestamp:
                return Verdict.REPLAY
        elif stamp <= last:
            return Verdict.REPLAY
        self.streams[key] = stamp
        if stamp > self.timestamp:
            self.timestamp = stamp
        return Verdict.SIGNED
