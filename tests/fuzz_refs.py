"""Independent references and mutators for the decoder fuzz tests (tests/test_fuzz_decoders.py; not a test).

The references re-derive, from the protocol definitions alone, whether a frame is valid; they share no code
with the decoders under test (``links/``):

* MAVLink: framing by the header, CRC-16/MCRF4XX (X.25) computed here by a plain table (not ``binascii``, not
  pymavlink's ``x25crc``), the CRC extra and the maximum payload length taken from the dialect's message
  table (data, not decoding code), and the MAVLink 2 rules "payload length 1..max" and "an unknown
  incompat flag means drop the frame".
* DroneCAN: a transfer reassembled here from the tail bytes, its CRC checked with the ``dronecan`` package's
  own ``crc16_from_bytes`` seeded with its own signature CRC.

Mutations are built so the test knows what each one did (``kind``), and the reference, not the mutation
kind, decides validity: a mutation that happens to yield another valid frame is accounted for honestly.
"""

from __future__ import annotations

import random
import re

from pymavlink.dialects.v20 import common as mavlink2

# ------------------------------------------------------------------------ MAVLink reference

def _x25_table() -> list[int]:
    table = []
    for b in range(256):
        crc = b
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        table.append(crc)
    return table


_X25 = _x25_table()
_MAGIC = re.compile(b"[\xfd\xfe]")
# msgid -> (crc_extra, max payload length = the full wire size incl. extensions)
MAV_TABLE = {mid: (cls.crc_extra, cls.unpacker.size) for mid, cls in mavlink2.mavlink_map.items()}


def x25(data: bytes, extra: int) -> int:
    """CRC-16/MCRF4XX (poly 0x1021 reflected = 0x8408, init 0xFFFF, no final xor) of data + extra byte."""
    crc = 0xFFFF
    t = _X25
    for b in data:
        crc = (crc >> 8) ^ t[(crc ^ b) & 0xFF]
    return (crc >> 8) ^ t[(crc ^ extra) & 0xFF]


def mav_frame_size(buf: bytes, i: int) -> int | None:
    """Size of the frame that starts at ``buf[i]`` by its header, or None (no magic / header cut)."""
    if buf[i] == 0xFD and i + 3 <= len(buf):
        return 12 + buf[i + 1] + (13 if buf[i + 2] & 1 else 0)
    if buf[i] == 0xFE and i + 2 <= len(buf):
        return 8 + buf[i + 1]
    return None


def mav_frame_valid(frame: bytes) -> bool:
    """Is ``frame`` (exactly one frame's bytes) a valid frame of a known message?"""
    if len(frame) < 8:
        return False
    if frame[0] == 0xFD:
        if len(frame) < 12:
            return False
        n, incompat = frame[1], frame[2]
        if incompat & ~1:
            return False
        if len(frame) != 12 + n + (13 if incompat & 1 else 0):
            return False
        mid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        head = 10
    elif frame[0] == 0xFE:
        n = frame[1]
        if len(frame) != 8 + n:
            return False
        mid = frame[5]
        head = 6
    else:
        return False
    spec = MAV_TABLE.get(mid)
    if spec is None or not 1 <= n <= spec[1]:
        return False
    crc = frame[head + n] | (frame[head + n + 1] << 8)
    return crc == x25(frame[1:head + n], spec[0])


def mav_valid_frames_by_header(buf: bytes) -> list[bytes]:
    """Valid frames of a datagram cut by their headers (what a datagram decoder may deliver, at most)."""
    out, i, n = [], 0, len(buf)
    while i < n:
        m = _MAGIC.search(buf, i)          # the next magic byte (speed only: the others cannot start a frame)
        if m is None:
            break
        i = m.start()
        size = mav_frame_size(buf, i)
        if size is None or i + size > len(buf):
            i += 1
            continue
        if mav_frame_valid(buf[i:i + size]):
            out.append(buf[i:i + size])
            i += size
        else:
            i += 1
    return out


def mav_valid_frames_stream(buf: bytes) -> list[bytes]:
    """Valid frames of a byte stream found by resynchronising one byte at a time after a bad one."""
    return mav_valid_frames_by_header(buf)


def mav_with_crc(frame: bytearray) -> bytes:
    """``frame`` (unsigned v2 or v1) with its CRC recomputed for the message id and length in its header."""
    v2 = frame[0] == 0xFD
    head = 10 if v2 else 6
    mid = (frame[7] | (frame[8] << 8) | (frame[9] << 16)) if v2 else frame[5]
    extra = MAV_TABLE.get(mid, (0, 0))[0]
    n = frame[1]
    sig = bytes(frame[head + n + 2:head + n + 15]).ljust(13, b"\x00") if v2 and frame[2] & 1 else b""
    body = bytes(frame[:head + n]).ljust(head + n, b"\x00")    # the frame as long as its header says
    crc = x25(body[1:], extra)
    return body + bytes((crc & 0xFF, crc >> 8)) + sig


def mutate_bytes(rng: random.Random, frame: bytes, kinds: tuple[str, ...]) -> tuple[bytes, str]:
    """One mutation of ``frame`` (any protocol): ``(bytes, kind)``. Generic kinds; the MAVLink-aware ones
    (``len``, ``msgid``, ``crc``, ``recrc``) live in ``mutate_mavlink``."""
    kind = rng.choice(kinds)
    b = bytearray(frame)
    if kind == "flip":                   # 1 to 3 bit flips anywhere but the magic byte
        for _ in range(rng.randint(1, 3)):
            k = rng.randrange(8, 8 * len(b)) if len(b) > 1 else 0
            b[k // 8] ^= 1 << (k % 8)
    elif kind == "trunc":
        del b[rng.randrange(0, len(b)):]
    elif kind == "extend":
        b += bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 20)))
    elif kind == "random":
        b = bytearray(rng.getrandbits(8) for _ in range(rng.randint(0, 300)))
        if b and rng.random() < 0.6:
            b[0] = rng.choice((0xFD, 0xFE))
    elif kind == "byte":
        i = rng.randrange(len(b))
        b[i] = rng.getrandbits(8)
    return bytes(b), kind


def mutate_mavlink(rng: random.Random, frame: bytes) -> tuple[bytes, str]:
    kind = rng.choice(("flip", "trunc", "extend", "random", "byte", "len", "msgid", "crc", "recrc_len",
                       "recrc_msgid", "incompat", "fields"))
    if kind in ("flip", "trunc", "extend", "random", "byte"):
        return mutate_bytes(rng, frame, (kind,))
    b = bytearray(frame)
    v2 = b[0] == 0xFD
    head = 10 if v2 else 6
    if kind == "len":                    # length byte changed, frame bytes kept
        b[1] = rng.getrandbits(8)
    elif kind == "msgid":                # another id, CRC kept (invalid unless the CRC collides)
        b[7 if v2 else 5] = rng.getrandbits(8)
    elif kind == "crc":
        b[head + b[1] + rng.randrange(2)] ^= rng.randrange(1, 256)
    elif kind == "recrc_len":            # payload cut or padded beyond the message's length, CRC made right
        n = b[1]
        new_n = rng.choice((0, max(n - 1, 0), n + 1, 255, rng.randrange(256)))
        payload = bytes(b[head:head + n])[:new_n].ljust(new_n, bytes([rng.getrandbits(8)]))
        b = b[:head] + bytearray(payload) + bytearray(2)
        b[1] = new_n
        return mav_with_crc(b), kind
    elif kind == "recrc_msgid":          # a valid frame of another message (wrong field types for it)
        mid = rng.choice(list(MAV_TABLE)) if rng.random() < 0.8 else rng.randrange(1 << (24 if v2 else 8))
        if v2:
            b[7], b[8], b[9] = mid & 0xFF, (mid >> 8) & 0xFF, mid >> 16
        else:
            b[5] = mid & 0xFF
        return mav_with_crc(b), kind
    elif kind == "incompat" and v2:      # an incompat flag we do not know (CRC made right)
        b[2] |= 1 << rng.randrange(1, 8)
        return mav_with_crc(b), kind
    elif kind == "fields":               # random payload bytes (NaN, huge ints, bad strings), CRC made right
        n = b[1]
        b[head:head + n] = bytes(rng.getrandbits(8) for _ in range(n))
        if rng.random() < 0.3 and n >= 4:
            i = rng.randrange(0, n - 3)
            b[i + head:i + head + 4] = rng.choice((b"\x00\x00\xc0\x7f", b"\x00\x00\x80\x7f", b"\x00\x00\x80\xff"))
        return mav_with_crc(b), kind
    return bytes(b), kind


# ------------------------------------------------------------------------ DroneCAN reference

def dronecan_reference(frames: list[tuple[int, bytes]], types: dict) -> tuple[int, int, bytes] | None:
    """``(dtid, source node, payload)`` if ``frames`` (one session, in order) form exactly one valid
    message transfer, else None. ``types``: dtid -> (dronecan signature CRC seed, max payload length)."""
    from dronecan.dsdl.common import crc16_from_bytes

    if not frames:
        return None
    # one session: data type, service flag and source node (libcanard's transfer descriptor; the priority
    # is not part of it, and not covered by the CRC); a 29-bit identifier
    if any(c >> 29 for c, _ in frames) or len({c & 0xFFFFFF for c, _ in frames}) != 1:
        return None
    cid = frames[0][0]
    if cid & 0x80 or not cid & 0x7F:
        return None
    dtid = (cid >> 8) & 0xFFFF
    spec = types.get(dtid)
    if spec is None:
        return None
    seed, max_payload = spec
    chunks, tid = [], None
    for k, (_cid, d) in enumerate(frames):
        if not 1 <= len(d) <= 8:
            return None
        tail = d[-1]
        sot, eot, tog = bool(tail & 0x80), bool(tail & 0x40), (tail >> 5) & 1
        if sot != (k == 0) or eot != (k == len(frames) - 1) or tog != (k & 1):
            return None
        if tid is None:
            tid = tail & 0x1F
        elif tail & 0x1F != tid:
            return None
        chunks.append(d[:-1])
    data = b"".join(chunks)
    if len(frames) == 1:
        return dtid, cid & 0x7F, data
    if len(data) < 2:
        return None
    payload = data[2:]
    if len(payload) > max_payload:
        return None
    if crc16_from_bytes(payload, initial=seed) != (data[0] | (data[1] << 8)):
        return None
    return dtid, cid & 0x7F, payload
