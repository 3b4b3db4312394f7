"""A sans-I/O MAVLink 2 codec around pymavlink's generated ardupilotmega dialect.

Bytes in, messages out; messages in, bytes out. No sockets, no clock, no threads: the
transports hand it datagrams or stream chunks and send what it returns, and tests use it
with plain bytes. It frames the bytes itself (pymavlink's byte-at-a-time parser is
bypassed), lets pymavlink check the CRC and build the message, checks signatures itself
(:mod:`.signatures`, with a key), and keeps per
source (system id, component id) the count of frames received and of frames missing from
gaps in the sequence numbers. Bad input is counted and dropped, never raised.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from .signatures import UNSIGNED_ALLOWED, StreamCheck, Verdict, timestamp_of

try:  # pymavlink's own fast CRC, when present
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover - the pure-Python x25crc then
    _mcrf4xx = None

__all__ = ["Codec", "MAVLinkMessage", "SourceStats", "StreamParser", "source_key"]

MAVLinkMessage = mav.MAVLink_message

_V1 = mav.PROTOCOL_MARKER_V1  # 0xFE
_V2 = mav.PROTOCOL_MARKER_V2  # 0xFD
_SIGNED = mav.MAVLINK_IFLAG_SIGNED
_SIG_LEN = mav.MAVLINK_SIGNATURE_BLOCK_LEN  # 13
_V2_OVERHEAD = mav.HEADER_LEN_V2 + 2  # 10-byte header + CRC
_V1_OVERHEAD = mav.HEADER_LEN_V1 + 2


_SP = mav.MAVLink_set_position_target_global_int_message
_NP_OF_STRUCT = {"I": "<u4", "i": "<i4", "f": "<f4", "H": "<u2", "B": "u1"}
_SP_DTYPE = np.dtype(
    [(f"h{k}", "u1") for k in range(mav.HEADER_LEN_V2)]
    + [
        (name, _NP_OF_STRUCT[code])
        for name, code in zip(_SP.ordered_fieldnames, _SP.native_format.decode()[1:], strict=True)
    ]
)
"""One unsigned MAVLink 2 SET_POSITION_TARGET_GLOBAL_INT frame without its CRC."""


def _crc(body: bytes, crc_extra: int) -> int:
    if _mcrf4xx is not None:
        return _mcrf4xx(body + bytes((crc_extra,)), 0xFFFF)
    c = mav.x25crc(body)  # pragma: no cover
    c.accumulate(bytes((crc_extra,)))
    return c.crc


def source_key(system_id: int, component_id: int) -> int:
    """The integer key of a (system, component) source in ``Codec.sources``."""
    return (system_id << 8) | component_id


@dataclass(slots=True)
class SourceStats:
    """Sequence bookkeeping for one (system id, component id) sender."""

    received: int = 0
    """Frames decoded from this source."""
    lost: int = 0
    """Frames missing from gaps in the sequence (mod 256)."""
    last_seq: int = -1
    """Sequence number of the newest frame (-1 before the first)."""
    signed: int = 0
    """With signing on: frames correctly signed."""
    unsigned: int = 0
    """With signing on: frames without a signature."""
    bad_signature: int = 0
    """With signing on: frames signed with another key or changed on the way."""
    replayed: int = 0
    """With signing on: correctly signed frames not newer than their stream's last."""
    rejected: int = 0
    """Frames of this source dropped by the signing check (not in ``received``)."""

    @property
    def loss(self) -> float:
        """Fraction of this source's frames that never arrived."""
        total = self.received + self.lost
        return self.lost / total if total else 0.0


class Codec:
    """Encode messages from the ground station and decode frames from vehicles.

    One codec serves every connection (sequence tracking is by source, not by link);
    a stream connection keeps its partial frame in its own ``StreamParser``.
    """

    def __init__(
        self,
        system_id: int = 255,
        component_id: int = mav.MAV_COMP_ID_MISSIONPLANNER,
        *,
        signing_key: bytes | None = None,
        link_id: int = 0,
        require_signed: bool = True,
    ) -> None:
        if not 1 <= system_id <= 255:
            raise ValueError(f"system id {system_id} is outside 1-255")
        self.system_id = system_id
        self.component_id = component_id
        self._mav = mav.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        """Encodes (and signs, with a key) what we send."""
        self._rx = mav.MAVLink(None)
        """Decodes what comes in; it never holds a key (signatures are :attr:`signing`'s)."""
        self._rx.robust_parsing = True
        self._seq = 0
        self.sources: dict[int, SourceStats] = {}
        """Per-source statistics, keyed by ``source_key(sysid, compid)``."""
        self.frames_in = 0
        self.frames_out = 0
        self.bytes_out = 0
        self.bad_frames = 0
        """Candidate frames that failed their CRC or payload checks."""
        self.bad_bytes = 0
        """Bytes dropped: garbage between frames, truncated frames, rejected frames."""
        self.unknown_messages = 0
        """Well-formed frames of a message id the dialect does not know."""
        self.signing: StreamCheck | None = None
        """The check of incoming signatures (None: signing off)."""
        self.require_signed = require_signed
        """With a key: drop frames that are unsigned (but UNSIGNED_ALLOWED), wrongly signed
        or replayed. False (``swarmgcs signing setup``): keep them, only count them."""
        self.rejected_frames = 0
        """Frames dropped by the signing check (per source in ``sources``)."""
        self.new_rejected_sources: list[int] = []
        """Source keys whose first frame was dropped by the signing check, in order; the
        ground station takes them out to tell the operator once per source."""
        if signing_key is not None:
            self.set_signing(signing_key, link_id=link_id, require_signed=require_signed)

    # ---------------------------------------------------------------- signing
    def set_signing(self, key: bytes, *, link_id: int = 0, require_signed: bool = True) -> None:
        """Sign what we send with a 32-byte key (MAVLink 2 signing) and check what we get."""
        if len(key) != 32:
            raise ValueError(f"a MAVLink signing key has 32 bytes, not {len(key)}")
        s = self._mav.signing
        s.secret_key = bytes(key)
        s.link_id = link_id
        s.sign_outgoing = True
        s.timestamp = max(s.timestamp, timestamp_of(time.time()))
        self.signing = StreamCheck(key, s.timestamp)
        self.require_signed = require_signed

    @property
    def signed(self) -> bool:
        """True when we sign what we send."""
        return self.signing is not None

    # ---------------------------------------------------------------- encode
    def encode(self, msg: MAVLinkMessage, seq: int | None = None) -> bytes:
        """One message -> one MAVLink 2 frame with our system and component id.

        ``seq`` is the frame's sequence number; the transports keep one counter per far
        end (a vehicle counts gaps per link). Without it the codec's own counter is used.
        """
        m = self._mav
        if seq is None:
            seq = self._seq
            self._seq = (seq + 1) & 0xFF
        m.seq = seq
        if self.signing is not None and m.signing.timestamp < self.signing.timestamp:
            m.signing.timestamp = self.signing.timestamp  # never behind what we heard
        buf = msg.pack(m)
        self.frames_out += 1
        self.bytes_out += len(buf)
        return buf

    def encode_setpoints(
        self,
        seqs: Sequence[int],
        target_system: np.ndarray,
        target_component: np.ndarray,
        time_boot_ms: int,
        coordinate_frame: int,
        type_mask: int,
        lat_int: np.ndarray,
        lon_int: np.ndarray,
        alt: np.ndarray,
        vx: np.ndarray,
        vy: np.ndarray,
        vz: np.ndarray,
    ) -> list[bytes]:
        """Many SET_POSITION_TARGET_GLOBAL_INT frames at once, byte for byte what pymavlink
        packs (the dialect's field order and CRC extra), from arrays: the header and payload
        of all frames are laid out by numpy, then each frame gets its CRC. Velocities NED
        m/s; accelerations, yaw and yaw rate zero. With a key each frame is signed as
        pymavlink's ``sign_packet`` does it (link id, timestamp + 1 per frame, SHA-256)."""
        n = len(seqs)
        if coordinate_frame == 0:
            # (frame 0 would end the payload in zeros, which MAVLink 2 truncates)
            return [
                self.encode(
                    _SP(
                        time_boot_ms,
                        int(target_system[i]),
                        int(target_component[i]),
                        coordinate_frame,
                        type_mask,
                        int(lat_int[i]),
                        int(lon_int[i]),
                        float(alt[i]),
                        float(vx[i]),
                        float(vy[i]),
                        float(vz[i]),
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                    ),
                    seqs[i],
                )
                for i in range(n)
            ]
        a = np.zeros(n, dtype=_SP_DTYPE)
        a["h0"] = mav.PROTOCOL_MARKER_V2
        a["h1"] = _SP_DTYPE.itemsize - mav.HEADER_LEN_V2
        a["h4"] = np.asarray(seqs, dtype=np.int64) & 0xFF
        a["h5"] = self.system_id
        a["h6"] = self.component_id
        a["h7"] = _SP.id & 0xFF
        a["h8"] = (_SP.id >> 8) & 0xFF
        a["h9"] = _SP.id >> 16
        a["time_boot_ms"] = time_boot_ms
        a["lat_int"] = lat_int
        a["lon_int"] = lon_int
        a["alt"] = alt
        a["vx"] = vx
        a["vy"] = vy
        a["vz"] = vz
        a["type_mask"] = type_mask
        a["target_system"] = target_system
        a["target_component"] = target_component
        a["coordinate_frame"] = coordinate_frame
        size = _SP_DTYPE.itemsize
        extra = _SP.crc_extra
        out = []
        if self.signing is not None:
            a["h2"] = _SIGNED
            raw = a.tobytes()
            sg = self._mav.signing
            key, link = sg.secret_key, bytes((sg.link_id,))
            stamp = max(sg.timestamp, self.signing.timestamp)
            sha256 = hashlib.sha256
            for off in range(0, n * size, size):
                body = raw[off : off + size]
                f = body + _crc(body[1:], extra).to_bytes(2, "little") + link
                f += stamp.to_bytes(6, "little")
                out.append(f + sha256(key + f).digest()[:6])
                stamp += 1
            sg.timestamp = stamp
            self.frames_out += n
            self.bytes_out += n * (size + 2 + _SIG_LEN)
            return out
        raw = a.tobytes()
        for off in range(0, n * size, size):
            body = raw[off : off + size]
            out.append(body + _crc(body[1:], extra).to_bytes(2, "little"))
        self.frames_out += n
        self.bytes_out += n * (size + 2)
        return out

    @property
    def dialect(self):  # -> module
        """The pymavlink dialect module (message classes and enums)."""
        return mav

    @property
    def mav(self) -> mav.MAVLink:
        """pymavlink's MAVLink object, for its ``*_encode`` helpers (never call ``*_send``)."""
        return self._mav

    # ---------------------------------------------------------------- decode
    def decode(self, data: bytes | bytearray | memoryview) -> list[MAVLinkMessage]:
        """All frames in one datagram -> messages. Garbage and truncated tails are counted
        and dropped (a datagram never continues in the next one)."""
        out: list[MAVLinkMessage] = []
        n = len(data)
        if n and data[0] == _V2 and n >= 3:
            # fast path: the usual datagram is exactly one unsigned or signed v2 frame
            size = data[1] + _V2_OVERHEAD + (_SIG_LEN if data[2] & _SIGNED else 0)
            if size == n:
                m = self._decode_frame(bytearray(data), True)
                if m is not None:
                    out.append(m)
                return out
        end = self._scan(data, 0, out)
        if end < n:
            self.bad_bytes += n - end
        return out

    def stream_parser(self) -> StreamParser:
        """A parser that keeps a partial frame between chunks of a byte stream."""
        return StreamParser(self)

    def _scan(self, data, start: int, out: list[MAVLinkMessage]) -> int:
        """Decode whole frames from data[start:]; return where an incomplete frame begins."""
        i = start
        n = len(data)
        while i < n:
            b = data[i]
            if b == _V2:
                if n - i < 3:
                    return i
                size = data[i + 1] + _V2_OVERHEAD + (_SIG_LEN if data[i + 2] & _SIGNED else 0)
            elif b == _V1:
                if n - i < 2:
                    return i
                size = data[i + 1] + _V1_OVERHEAD
            else:
                j = i + 1
                while j < n and data[j] != _V2 and data[j] != _V1:
                    j += 1
                self.bad_bytes += j - i
                i = j
                continue
            if n - i < size:
                return i
            m = self._decode_frame(bytearray(data[i : i + size]), False)
            if m is None:
                # not a frame after all: the marker was a payload byte; resync one byte on
                self.bad_bytes -= size - 1
                i += 1
                continue
            out.append(m)
            i += size
        return i

    def _decode_frame(self, frame: bytearray, whole_datagram: bool) -> MAVLinkMessage | None:
        try:
            m = self._rx.decode(frame)
        except Exception:  # MAVError, struct.error, bad field values: all garbage to us
            self.bad_frames += 1
            self.bad_bytes += len(frame)
            return None
        if isinstance(m, mav.MAVLink_unknown):
            # An unknown id has no CRC extra, so nothing vouches for it. A datagram that is
            # exactly one frame is believed (a newer dialect's message) but not returned;
            # inside a byte run it may be a false start, so the scanner resyncs past it.
            if whole_datagram:
                self.unknown_messages += 1
                return None
            self.bad_bytes += len(frame)
            return None
        h = m._header
        key = (h.srcSystem << 8) | h.srcComponent
        st = self.sources.get(key)
        if st is None:
            st = self.sources[key] = SourceStats()
        if self.signing is not None and not self._signature_ok(m, frame, h, st):
            return None
        if st.last_seq >= 0:
            st.lost += (h.seq - st.last_seq - 1) & 0xFF
        st.last_seq = h.seq
        st.received += 1
        self.frames_in += 1
        return m

    def _signature_ok(self, m: MAVLinkMessage, frame: bytearray, h, st: SourceStats) -> bool:
        """Check a decoded frame's signature; count the verdict on its source. False: drop."""
        verdict = self.signing.check(frame, h.srcSystem, h.srcComponent)  # type: ignore[union-attr]
        if verdict is Verdict.SIGNED:
            st.signed += 1
            m._signed = True
            m._link_id = frame[-13]
            return True
        if verdict is Verdict.UNSIGNED:
            st.unsigned += 1
            if h.msgId in UNSIGNED_ALLOWED:
                return True
        elif verdict is Verdict.BAD_SIGNATURE:
            st.bad_signature += 1
        else:
            st.replayed += 1
        if not self.require_signed:
            return True
        st.rejected += 1
        if st.rejected == 1:
            self.new_rejected_sources.append(source_key(h.srcSystem, h.srcComponent))
        self.rejected_frames += 1
        self.bad_bytes += len(frame)
        return False

    def stats(self, system_id: int, component_id: int = 1) -> SourceStats:
        """Statistics of one source (zeros when never heard)."""
        return self.sources.get(source_key(system_id, component_id)) or SourceStats()


class StreamParser:
    """Frames a byte stream (TCP, serial) for a codec; keeps the partial frame at the end."""

    def __init__(self, codec: Codec) -> None:
        self._codec = codec
        self._buf = bytearray()

    def feed(self, data: bytes | bytearray | memoryview) -> list[MAVLinkMessage]:
        """Add bytes from the stream; return every message completed by them."""
        buf = self._buf
        buf += data
        out: list[MAVLinkMessage] = []
        end = self._codec._scan(buf, 0, out)
        del buf[:end]  # what stays is one incomplete frame: under 280 bytes
        return out

    @property
    def pending(self) -> int:
        """Bytes of an incomplete frame waiting for the rest."""
        return len(self._buf)
