"""Many MAVLink 2 frames of one message type at once, byte for byte what pymavlink packs.

The telemetry of hundreds of vehicles is the simulator's largest cost: pymavlink packs one
message at a time in Python (about 15 us each here, some 70 % of the simulator's CPU at
500 vehicles by cProfile), so :class:`BatchEncoder` lays the header and payload of every
frame out with numpy in the dialect's wire order (the message class's
``ordered_fieldnames`` and ``native_format``), trims each payload's trailing zero bytes as
MAVLink 2 does (at least one byte kept), and computes every frame's CRC (X.25 with the
message's CRC extra) in one vectorised pass over byte positions. Unsigned frames only: a
signing vehicle's frames go through pymavlink (its signature is per frame).
``bench/sitl_step.py`` and ``tests/test_sitl_wire.py`` measure and check it against
pymavlink. This module must not import swarmgcs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["BatchEncoder"]

_NP_OF_STRUCT = {
    "Q": "<u8", "q": "<i8", "I": "<u4", "i": "<i4", "H": "<u2", "h": "<i2",
    "B": "u1", "b": "i1", "f": "<f4", "d": "<f8", "c": "S1",
}  # fmt: skip
_HEADER = mavlink.HEADER_LEN_V2  # 10 bytes: STX, len, incompat, compat, seq, sys, comp, id x3


class BatchEncoder:
    """Frames of message class ``cls`` for many senders at once."""

    def __init__(self, cls: type[mavlink.MAVLink_message]) -> None:
        self.cls = cls
        codes = cls.native_format.decode()[1:]
        fields = []
        for name, code, n in zip(cls.ordered_fieldnames, codes, cls.array_lengths, strict=True):
            dt = _NP_OF_STRUCT[code]
            fields.append((name, dt, (n,)) if n else (name, dt))
        self.array_length = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        """Field name -> its array length (0: a scalar)."""
        self.payload = np.dtype(fields)
        """The payload as pymavlink packs it before trimming (packed, little-endian)."""
        self.size = self.payload.itemsize
        self.msg_id = cls.id
        self.crc_extra = cls.crc_extra

    def encode(
        self,
        seqs: Sequence[int],
        sysids: Sequence[int],
        compid: int,
        fields: Mapping[str, object],
    ) -> list[bytes]:
        """One frame per sender: ``seqs`` and ``sysids`` per frame, ``fields`` each a scalar
        (every frame) or an array of one value per frame (or of shape (K, n) for an array
        field); fields not given are zero, as pymavlink's defaults would be."""
        n = len(seqs)
        if n == 0:
            return []
        p = np.zeros(n, dtype=self.payload)
        for name, value in fields.items():
            p[name] = value
        body = p.view(np.uint8).reshape(n, self.size)
        nonzero = body != 0
        # MAVLink 2 trims trailing zero bytes, keeping at least one
        lens = np.maximum(self.size - np.argmax(nonzero[:, ::-1], axis=1), 1)
        lens[~nonzero.any(axis=1)] = 1
        width = _HEADER + self.size + 2
        frames = np.zeros((n, width), dtype=np.uint8)
        frames[:, 0] = mavlink.PROTOCOL_MARKER_V2
        frames[:, 1] = lens
        frames[:, 4] = np.asarray(seqs, dtype=np.int64) & 0xFF
        frames[:, 5] = np.asarray(sysids, dtype=np.int64) & 0xFF
        frames[:, 6] = compid
        frames[:, 7] = self.msg_id & 0xFF
        frames[:, 8] = (self.msg_id >> 8) & 0xFF
        frames[:, 9] = self.msg_id >> 16
        frames[:, _HEADER : _HEADER + self.size] = body
        crc = _x25(frames, lens, self.crc_extra)
        rows = np.arange(n)
        end = _HEADER + lens
        frames[rows, end] = crc & 0xFF
        frames[rows, end + 1] = crc >> 8
        raw = frames.tobytes()
        return [
            raw[o : o + e + 2]
            for o, e in zip(range(0, n * width, width), end.tolist(), strict=True)
        ]


def _crc_table() -> np.ndarray:
    """MAVLink's X.25 step ``crc' = (crc >> 8) ^ T[(crc ^ byte) & 0xFF]``: its terms in
    ``tmp = (byte ^ crc) & 0xFF`` (mavcrc.x25crc.accumulate) for every byte value."""
    x = np.arange(256, dtype=np.int32)
    t = (x ^ (x << 4)) & 0xFF
    return ((t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF


_TABLE = _crc_table()


def _x25(frames: np.ndarray, lens: np.ndarray, crc_extra: int) -> np.ndarray:
    """(K,) the MAVLink CRC of each frame: X.25 (CRC-16/MCRF4XX) over the header after
    STX and the first ``lens`` payload bytes, then the CRC extra."""
    crc = np.full(frames.shape[0], 0xFFFF, dtype=np.int32)
    data = frames.T.astype(np.int32)  # one row per byte position
    shortest = _HEADER + int(lens.min())
    longest = _HEADER + int(lens.max())
    table = _TABLE
    for j in range(1, longest):
        new = (crc >> 8) ^ table[(crc ^ data[j]) & 0xFF]
        crc = new if j < shortest else np.where(j < _HEADER + lens, new, crc)
    return (crc >> 8) ^ table[(crc ^ crc_extra) & 0xFF]
