"""MAVLink 2 frames of one message for many vehicles at once, with numpy.

The swarm sends the same messages for hundreds of vehicles at the same
instant. Instead of packing and framing each in Python (:mod:`framing`), a
message's payloads for all of them are one structured array (the message
class's own wire layout as a numpy dtype), and their frames one uint8 matrix:

* :class:`RowPacker` -- field values (arrays, or scalars alike for all) into
  payload rows, with the dtype built from the generated class's tables.
* :func:`frame_rows` -- the frames of those payloads: MAVLink 2 truncation of
  trailing zeros per row, the header, and the CRC-16/MCRF4XX computed across
  all rows at once, two bytes per step with a 64 Ki-entry table. Truncation
  makes the rows' CRC inputs differ in length; the CRC runs over the full
  payloads and then takes back, per row, the zero bytes truncation removed
  (a zero byte moves the CRC register by an invertible linear map, so its
  inverse powers are two lookup tables each).
* :func:`concatenate_rows` -- several messages' frames per vehicle into one
  buffer and each vehicle's slice of it: what one link of one vehicle sends at
  one instant, ready to be its datagram.

The bytes are exactly those of pymavlink's ``pack()`` (tests pin them), so the
generated dialect stays the only source of message definitions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.framing import CHECKSUM_LEN, HEADER_LEN, MAGIC_V2

FRAME_OVERHEAD = HEADER_LEN + CHECKSUM_LEN      # 12 bytes around an unsigned MAVLink 2 payload

# struct codes of pymavlink's native_format -> numpy, little-endian like the wire
_DTYPE_OF_CODE = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4",
                  "Q": "<u8", "q": "<i8", "f": "<f4", "d": "<f8"}


def payload_dtype(message_class: type[mavlink2.MAVLink_message]) -> np.dtype:
    """The class's payload as a packed numpy record, fields in wire order."""
    kinds = bytes(message_class.native_format)[1:].decode()
    layout = []
    for name, kind, length in zip(message_class.ordered_fieldnames, kinds, message_class.array_lengths):
        if kind == "c":
            layout.append((name, f"S{max(length, 1)}"))
        elif length:
            layout.append((name, _DTYPE_OF_CODE[kind], (length,)))
        else:
            layout.append((name, _DTYPE_OF_CODE[kind]))
    dtype = np.dtype(layout)
    if dtype.itemsize != message_class.unpacker.size:
        raise ValueError(f"{message_class.msgname}: dtype of {dtype.itemsize} bytes, wire has {message_class.unpacker.size}")
    return dtype


class RowPacker:
    """Payload rows of one message class from constructor-ordered field values."""

    __slots__ = ("message_class", "msgid", "crc_extra", "size", "dtype", "_lengths")

    def __init__(self, message_class: type[mavlink2.MAVLink_message]) -> None:
        self.message_class = message_class
        self.msgid = message_class.id
        self.crc_extra = message_class.crc_extra
        self.size = message_class.unpacker.size
        self.dtype = payload_dtype(message_class)
        ordered = dict(zip(message_class.ordered_fieldnames, message_class.array_lengths))
        self._lengths = tuple(ordered[name] for name in message_class.fieldnames)   # constructor order

    def pack(self, values: Sequence, n: int) -> np.ndarray:
        """(n, size) uint8: row k is the untruncated payload of vehicle k. ``values``
        are the constructor's arguments, in its order (those left out are zero);
        each is an array of n, or one value for every row (an array field: a
        sequence of those). Floats round to float32 as struct does; integer
        values must already be integral and in range."""
        rec = np.zeros(n, self.dtype)
        for name, length, value in zip(self.message_class.fieldnames, self._lengths, values):
            if length and not isinstance(value, (bytes, np.ndarray)):
                column = rec[name]
                for i, item in enumerate(value):
                    if not _zero_bytes(item):
                        column[:, i] = item
            elif not _zero_bytes(value):
                rec[name] = value
        return rec.view(np.uint8).reshape(n, self.size)


def _zero_bytes(value) -> bool:
    """Whether a scalar packs as zero bytes, which the record already holds
    (0 and +0.0 do; -0.0 has its sign bit, NaN its own)."""
    if isinstance(value, np.ndarray):
        return False
    if isinstance(value, float):
        return value == 0.0 and math.copysign(1.0, value) > 0.0
    return value == 0


@lru_cache(maxsize=None)
def packer(message_class: type[mavlink2.MAVLink_message]) -> RowPacker:
    return RowPacker(message_class)


# ---- the CRC, across rows ---------------------------------------------------------


class _CrcTables:
    """CRC-16/MCRF4XX (init 0xFFFF, reflected polynomial 0x8408) as lookups.

    ``byte[i]``: the classic table, one byte per step. ``word[s ^ w]``: the
    register after the two bytes of little-endian word w from register s. A
    zero byte maps the register by Z(s) = (s >> 8) ^ byte[s & 0xFF], linear and
    invertible; ``undo_lo[m][s & 0xFF] ^ undo_hi[m][s >> 8]`` is Z^-m(s).
    """

    def __init__(self) -> None:
        table = np.zeros(256, np.uint32)
        for i in range(256):
            c = i
            for _ in range(8):
                c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
            table[i] = c
        s = np.arange(1 << 16, dtype=np.uint32)
        zero = (s >> 8) ^ table[s & 0xFF]
        self.byte = table.astype(np.uint16)
        self.word = ((zero >> 8) ^ table[zero & 0xFF]).astype(np.uint16)
        inverse = np.empty(1 << 16, np.uint16)
        inverse[zero] = s
        lo = np.empty((256, 256), np.uint16)
        hi = np.empty((256, 256), np.uint16)
        lo[0] = np.arange(256)
        hi[0] = np.arange(256) << 8
        for m in range(1, 256):
            lo[m] = inverse[lo[m - 1]]
            hi[m] = inverse[hi[m - 1]]
        self.undo_lo, self.undo_hi = lo, hi
        self.before_pad = int(inverse[0xFFFF])    # a zero byte from here leaves the initial 0xFFFF


@lru_cache(maxsize=1)
def _crc() -> _CrcTables:
    return _CrcTables()


def frame_rows(packer: RowPacker, payloads: np.ndarray, seq, sysid, compid) -> tuple[np.ndarray, np.ndarray]:
    """The MAVLink 2 frames of ``payloads`` ((n, size) uint8 rows from
    ``packer.pack``): an (n, 12 + size) uint8 matrix whose row k holds vehicle
    k's frame in its first ``lengths[k]`` bytes, and ``lengths``. ``seq``,
    ``sysid``, ``compid``: an array of n or one value for all."""
    n, size = payloads.shape
    if size != packer.size:
        raise ValueError(f"{packer.message_class.msgname} payloads have {packer.size} bytes, got rows of {size}")
    t = _crc()
    # truncation: the payload up to its last non-zero byte, at least one byte
    nonzero = payloads != 0
    plen = np.where(nonzero.any(axis=1), size - np.argmax(nonzero[:, ::-1], axis=1), 1)
    frames = np.zeros((n, FRAME_OVERHEAD + size), np.uint8)
    frames[:, 0] = MAGIC_V2
    frames[:, 1] = plen
    frames[:, 4] = seq
    frames[:, 5] = sysid
    frames[:, 6] = compid
    msgid = packer.msgid
    frames[:, 7] = msgid & 0xFF
    frames[:, 8] = (msgid >> 8) & 0xFF
    frames[:, 9] = msgid >> 16
    frames[:, HEADER_LEN:HEADER_LEN + size] = payloads
    # the CRC's input: header after the magic, then the whole payload; an even
    # number of bytes (a leading zero byte, started from the register that
    # returns to 0xFFFF after it, when the count is odd)
    count = HEADER_LEN - 1 + size
    pad = count & 1
    data = np.empty((n, count + pad), np.uint8)
    data[:, pad:] = frames[:, 1:HEADER_LEN + size]
    if pad:
        data[:, 0] = 0
    words = data.view("<u2")
    word = t.word
    register = np.full(n, t.before_pad if pad else 0xFFFF, np.uint16)
    for i in range(words.shape[1]):
        register = word[register ^ words[:, i]]
    cut = size - plen                                      # zero bytes truncation removed
    register = t.undo_lo[cut, register & 0xFF] ^ t.undo_hi[cut, register >> 8]
    register = (register >> 8) ^ t.byte[(register ^ packer.crc_extra) & 0xFF]
    rows = np.arange(n)
    frames[rows, HEADER_LEN + plen] = register & 0xFF
    frames[rows, HEADER_LEN + 1 + plen] = register >> 8
    return frames, plen + FRAME_OVERHEAD


def concatenate_rows(frames: Sequence[np.ndarray], lengths: Sequence[np.ndarray]) -> tuple[bytes, np.ndarray]:
    """Each vehicle's frames of several messages, back to back: one bytes object
    and the end offset of each vehicle's part in it (vehicle k is
    ``data[ends[k-1]:ends[k]]``), frames in the order given."""
    if len(frames) == 1:
        matrix = frames[0]
        valid = np.arange(matrix.shape[1]) < lengths[0][:, None]
        total = lengths[0]
    else:
        matrix = np.concatenate(frames, axis=1)
        valid = np.concatenate([np.arange(f.shape[1]) < n[:, None] for f, n in zip(frames, lengths)], axis=1)
        total = np.sum(lengths, axis=0)
    return matrix[valid].tobytes(), np.cumsum(total)
