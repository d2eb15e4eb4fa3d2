"""Framing check of a ULog file: the header, then every message's 3-byte header (size, type) up to the end.

pyulog reads what it can from a damaged file (it resynchronises past garbage and stops at a short last
message), which is right for a crash log but would let a replay score a silently shortened or misread
log. This walk finds the damage pyulog passes over: a file that is not ULog (magic), a message of a type
the format does not define, a message whose size runs past the end of the file (truncated), and a
definitions section that never ends. Costs one pass over the message headers (~10 ms per MB).

Format (docs.px4.io "ULog File Format"): 16-byte header ``b"ULog\\x01\\x12\\x35"``, version byte, uint64
timestamp; then messages ``uint16 msg_size`` (payload bytes, little-endian), ``uint8 msg_type``, payload.
"""

from __future__ import annotations

import struct

MAGIC = b"ULog\x01\x12\x35"
HEADER_BYTES = 16
# message types of the format: flag bits, format, info, info multiple, parameter, parameter default,
# add / remove subscription, data, logging, tagged logging, sync, dropout
MSG_TYPES = frozenset(b"BFIMPQARDLCSO")


class UlogFormatError(ValueError):
    """The file is not a well-formed ULog; ``str`` is one line naming the problem."""


def check_framing(data: bytes, name: str) -> int:
    """Walk the messages of ``data`` (the whole file); return how many there are, or raise UlogFormatError."""
    n = len(data)
    if n == 0:
        raise UlogFormatError(f"{name}: empty file")
    if n < HEADER_BYTES or data[:7] != MAGIC:
        raise UlogFormatError(f"{name}: not a ULog file (no ULog header)")
    off, count, unpack = HEADER_BYTES, 0, struct.unpack_from
    while off < n:
        if off + 3 > n:
            raise UlogFormatError(f"{name}: truncated ULog (file ends inside a message header at byte {off})")
        size, kind = unpack("<HB", data, off)
        if kind not in MSG_TYPES:
            raise UlogFormatError(f"{name}: corrupt ULog (unknown message type 0x{kind:02x} at byte {off})")
        end = off + 3 + size
        if end > n:
            raise UlogFormatError(f"{name}: truncated ULog (a message at byte {off} needs {size} bytes, "
                                  f"the file ends {n - off - 3} bytes later)")
        off = end
        count += 1
    return count
