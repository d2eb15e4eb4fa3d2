"""MAVLink frame rules pymavlink's decoder does not enforce: the payload length and the incompat flags.

pymavlink's ``MAVLink.decode`` zero-pads a short payload (MAVLink 2 truncation) and silently drops the bytes
of one longer than the message's wire size, and it ignores ``incompat_flags`` bits other than "signed". The
protocol says otherwise, and these are frames a receiver must refuse (the C library's
``MAVLINK_CHECK_MESSAGE_LENGTH`` does the first check):

* the payload length of a known message is ``1 .. wire size`` (the full size, extensions included; MAVLink 2
  truncation never removes the first byte, and MAVLink 1 frames carry no more than the base fields);
* a MAVLink 2 frame with an incompat flag the receiver does not understand (any bit but 0x01, "signed")
  "must be dropped" (MAVLink 2 serialisation spec).

``frame_error(frame)`` names the rule a frame (one frame's bytes, framed by its header) breaks, or returns
None; it never raises. Unknown message ids are not judged here (the caller counts them as unknown).

Imports: pymavlink only (``links`` layer contract).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

__all__ = ["BAD_INCOMPAT", "BAD_LENGTH", "MAX_PAYLOAD", "frame_error"]

BAD_LENGTH = "bad_length"
BAD_INCOMPAT = "bad_incompat"
# message id -> the largest payload length its frames may declare (the wire size with extensions)
MAX_PAYLOAD: dict[int, int] = {mid: cls.unpacker.size for mid, cls in mavlink2.mavlink_map.items()}
_KNOWN_INCOMPAT = mavlink2.MAVLINK_IFLAG_SIGNED


def frame_error(frame) -> str | None:
    """``BAD_LENGTH``, ``BAD_INCOMPAT`` or None for one frame (``0xFD``/``0xFE`` first, header complete)."""
    if len(frame) < 6:
        return BAD_LENGTH
    if frame[0] == 0xFD:
        if frame[2] & ~_KNOWN_INCOMPAT:
            return BAD_INCOMPAT
        if len(frame) < 10:
            return BAD_LENGTH
        mid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    else:
        mid = frame[5]
    size = MAX_PAYLOAD.get(mid)
    if size is not None and not 1 <= frame[1] <= size:
        return BAD_LENGTH
    return None
