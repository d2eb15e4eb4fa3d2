"""A fast MAVLink 2 frame encoder for the telemetry streams, byte-identical to pymavlink's.

pymavlink builds a message object and packs it through a header object and a CRC object:
~10–14 µs per message here, ~60 % of the telemetry task. ``FrameEncoder`` packs the same frame
from flat field values in one ``struct`` call: the payload layout (``unpacker.format``), the
message id and the CRC extra are taken from pymavlink's own message class, so the wire format
cannot drift from the reference; tests/test_mavlink_fast.py checks the bytes against
``msg.pack(mav)`` for random values of every message the stream table sends.

Frame (MAVLink 2, unsigned)::

    0xFD len incompat=0 compat=0 seq sysid compid msgid[3, LE] payload[len] crc[2, LE]

* ``payload`` is the packed fields in wire order (pymavlink's ``ordered_fieldnames``, arrays
  flattened) with trailing zero bytes removed (MAVLink 2 truncation, at least one byte kept);
* ``crc`` is CRC-16/MCRF4XX (X.25: poly 0x1021 reflected, init 0xFFFF) over bytes 1.. of the
  header, the payload and the CRC-extra byte. It is computed with ``binascii.crc_hqx`` (the
  unreflected CRC-CCITT in C) on bit-reversed bytes, then bit-reversed: for any CRC,
  reflect(CRC_unreflected(reflect_bytes(data), reflect(init))) = CRC_reflected(data, init).

``pack`` returns ``None`` when a float does not fit float32 (struct raises OverflowError), so the
caller can take pymavlink's path, which saturates it to ±inf. Signing is not done here: with a
signing key the caller uses pymavlink (``mav.signing.sign_outgoing``).
"""

from __future__ import annotations

import binascii
import struct

_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
_crc_hqx = binascii.crc_hqx
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_MAGIC_V2 = 0xFD


def x25_crc(data: bytes, crc_extra: int | None = None) -> int:
    """CRC-16/MCRF4XX of ``data`` (then of the CRC-extra byte, when given), as MAVLink computes it."""
    c = binascii.crc_hqx(bytes(data).translate(_REV8), 0xFFFF)
    if crc_extra is not None:                       # crc_hqx continues from a running value
        c = binascii.crc_hqx(_REV8[crc_extra:crc_extra + 1], c)
    return (_REV8[c & 0xFF] << 8) | _REV8[c >> 8]


class FrameEncoder:
    """Packs one pymavlink message class from flat wire-order values (see the module docstring)."""

    __slots__ = ("msg_id", "crc_extra", "_st", "name", "_mid", "_extra_rev")

    def __init__(self, cls):
        self.msg_id = int(cls.id)
        self.crc_extra = int(cls.crc_extra)
        self.name = cls.msgname
        self._st = cls.unpacker            # struct.Struct of the payload in wire order
        self._mid = (self.msg_id & 0xFFFF, self.msg_id >> 16)
        self._extra_rev = _REV8[self.crc_extra:self.crc_extra + 1]    # x25_crc's last byte, bit-reversed

    @staticmethod
    def wire_values(cls, **fields) -> tuple:
        """Flat wire-order values from named fields (for tests and cold paths; hot callers pass them flat)."""
        out: list = []
        for name, n_array in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True):
            if n_array:
                out.extend(fields[name])
            else:
                out.append(fields[name])
        return tuple(out)

    def pack(self, seq: int, sysid: int, compid: int, values) -> bytes | None:
        """The frame for ``values`` (wire order, arrays flattened); None if a float overflows float32."""
        try:
            payload = self._st.pack(*values)
        except OverflowError:
            return None
        payload = payload.rstrip(b"\x00") or b"\x00"
        head = _HEADER.pack(_MAGIC_V2, len(payload), 0, 0, seq, sysid, compid, *self._mid)
        # x25_crc(head[1:] + payload, crc_extra), inlined (this runs for every streamed message)
        c = _crc_hqx(self._extra_rev, _crc_hqx((head[1:] + payload).translate(_REV8), 0xFFFF))
        return head + payload + _CRC.pack((_REV8[c & 0xFF] << 8) | _REV8[c >> 8])
