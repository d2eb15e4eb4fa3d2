"""MAVLink inbound: split datagrams into frames, decode them with pymavlink, check signatures, count.

What it does
    ``MavlinkIn(out)`` reads the datagrams waiting on ``MavlinkOut``'s UDP socket (the one a ground
    station answers to) with a bound on the work per call, cuts each datagram into MAVLink frames by
    their headers (a UDP datagram normally holds whole frames; a partial frame is dropped, never carried
    over into the next datagram), and decodes each frame with pymavlink's ``MAVLink.decode``, which checks
    the CRC (with the message's CRC extra) and, when signing is on, the signature (checked before the
    stream's timestamp is recorded, unlike pymavlink's own check: see ``_SigningDecoder``). The decoder's
    ``signing`` state is the encoder's own object, so the link's signing timestamp moves forward with the
    newest valid timestamp received, as the MAVLink 2 signing spec asks.

Counting (``stats``, a dict updated in place; nothing here ever raises on bad input)
    ``frames``            frames found,
    ``accepted``          frames decoded and returned,
    ``bad_crc``           CRC mismatch (a corrupt frame, or a message whose CRC extra we do not know),
    ``malformed``         length or prefix errors, bytes between frames that are not a frame,
    ``bad_length``        a known message whose declared payload length is 0 or beyond its wire size
                          (pymavlink would pad or cut it; ``links.mavlink_frame``),
    ``bad_incompat``      a MAVLink 2 frame with an incompat flag we do not know (the spec: drop it),
    ``unknown``           a valid frame of a message id outside the ``common`` dialect (not returned),
    ``rejected_unsigned`` signing on, the frame carries no signature (MAVLink 1 frames included),
    ``rejected_bad_signature`` signing on, the signature is wrong (other key) or its timestamp is stale or
                          replayed,
    ``signed_accepted``   signing on, signature valid,
    ``dropped_overload``  frames of datagrams already read that were not decoded because the poll had
                          reached ``max_frames_per_poll`` (a flood); datagrams not read wait in the socket
                          buffer for the next poll (the kernel drops what overflows it),
    ``polls_capped``      polls that reached the cap, ``max_frames_in_poll`` the most frames one poll decoded.

Input from an external peer makes a run non-deterministic by nature (what arrives, and when, depends on
the peer and the host); lockstep runs without a peer receive nothing and stay byte-identical.

Imports: the standard library and pymavlink only (``links`` layer contract).
"""

from __future__ import annotations

import hashlib

from pymavlink.dialects.v20 import common as mavlink2

from .mavlink_frame import frame_error

__all__ = ["MAX_DATAGRAMS_PER_POLL", "MAX_FRAMES_PER_POLL", "MavlinkIn", "split_frames"]

# Work per poll (the GCS inbound task runs at 50 Hz inside the 1 kHz frame): decoding and answering one
# message costs ~30-100 µs of CPU on a busy host, so 4 frames per poll (200 messages/s, far above what a
# ground station sends) keep a 10^4 messages/s flood at ~0.3 ms per poll (p99 0.6 ms; RELIABILITY.md);
# the rest waits in the socket buffer or is dropped, counted.
MAX_DATAGRAMS_PER_POLL = 8
MAX_FRAMES_PER_POLL = 4
_V1 = 0xFE
_V2 = 0xFD
_IFLAG_SIGNED = 0x01
_SIG_LEN = 13
_NEW_STREAM_WINDOW = 6_000_000          # one minute in signing units (10 µs)


def split_frames(data: bytes) -> tuple[list[bytes], int]:
    """Cut a datagram into MAVLink frames by their headers; return ``(frames, junk_runs)``.

    ``junk_runs`` counts the runs of bytes that are not a frame start, and a truncated frame at the
    end (each run counts once). A frame's length comes from its header: MAVLink 2 is
    ``10 + len + 2`` (+ 13 when incompat flag bit 0, "signed", is set); MAVLink 1 is ``6 + len + 2``.
    """
    frames: list[bytes] = []
    junk = 0
    in_junk = False
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == _V2 and i + 3 <= n:
            size = 12 + data[i + 1] + (_SIG_LEN if data[i + 2] & _IFLAG_SIGNED else 0)
        elif magic == _V1 and i + 2 <= n:
            size = 8 + data[i + 1]
        else:
            if magic not in (_V1, _V2) and not in_junk:
                junk += 1
                in_junk = True
            elif magic in (_V1, _V2):  # a header cut short at the very end
                junk += 1
                break
            i += 1
            continue
        if i + size > n:
            junk += 1                   # truncated: dropped, not carried into the next datagram
            break
        frames.append(data[i:i + size])
        in_junk = False
        i += size
    return frames, junk


class _SigningDecoder(mavlink2.MAVLink):
    """pymavlink's decoder with the signature checked **before** the stream's timestamp is recorded.

    pymavlink 2.4's ``check_signature`` stores the frame's timestamp as the stream's newest *before* it
    compares the signature, so one forged frame (any key, or none) carrying a high timestamp for a
    ground station's (link id, system, component) makes every genuine frame of that station "old" and
    rejected from then on, and forged frames add streams without bound: a lock-out and a memory leak by
    unauthenticated input (found by tests/test_fuzz_decoders.py). Here a frame must be signed with the key
    first; only then is its timestamp judged (newer than the stream's last, or, for a new stream, at most
    one minute behind our own signing time: the MAVLink 2 signing rules) and recorded."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        sig = self.signing
        if hashlib.sha256(sig.secret_key + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
            return False
        timestamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = sig.stream_timestamps.get(stream)
        if last is not None:
            if timestamp <= last:
                return False                     # replayed or reordered
        elif timestamp + _NEW_STREAM_WINDOW < sig.timestamp:
            return False                         # a new stream from more than a minute ago
        sig.stream_timestamps[stream] = timestamp
        sig.timestamp = max(sig.timestamp, timestamp)
        return True


class MavlinkIn:
    """Inbound side of one MAVLink link; see the module docstring for the counters."""

    def __init__(self, out, max_datagrams_per_poll: int = MAX_DATAGRAMS_PER_POLL,
                 max_frames_per_poll: int = MAX_FRAMES_PER_POLL):
        self.out = out
        self.max_datagrams = int(max_datagrams_per_poll)
        self.max_frames = int(max_frames_per_poll)
        self.signing = bool(getattr(out, "signing", False))
        # its own decoder (no partial-frame state shared with anyone), sharing the encoder's signing state
        self._dec = _SigningDecoder(None, srcSystem=out.system_id, srcComponent=out.component_id)
        self._dec.signing = out.mav.signing
        self.stats: dict[str, int] = {
            "frames": 0, "accepted": 0, "bad_crc": 0, "malformed": 0, "unknown": 0, "bad_length": 0,
            "bad_incompat": 0,
            "rejected_unsigned": 0, "rejected_bad_signature": 0, "signed_accepted": 0,
            "dropped_overload": 0, "polls_capped": 0, "max_frames_in_poll": 0,
        }

    def poll(self) -> list:
        """Decode what is waiting into pymavlink messages, with bounded work: at most ``max_datagrams``
        datagrams read and ``max_frames`` frames decoded (frames beyond that in the datagrams read are
        dropped and counted in ``dropped_overload``; unread datagrams wait in the socket's buffer)."""
        msgs: list = []
        stats = self.stats
        left = self.max_frames
        for data in self.out.recv_datagrams(self.max_datagrams):
            before = stats["frames"]
            msgs.extend(self.decode_datagram(data, left))
            left -= stats["frames"] - before
        used = self.max_frames - left
        if left <= 0:
            stats["polls_capped"] += 1
        if used > stats["max_frames_in_poll"]:
            stats["max_frames_in_poll"] = used
        return msgs

    def decode_datagram(self, data: bytes, max_frames: int | None = None) -> list:
        """Frames of one datagram that pass the CRC (and the signature when signing is on); with
        ``max_frames``, only that many are looked at and the rest counted in ``dropped_overload``."""
        stats = self.stats
        frames, junk = split_frames(bytes(data))
        stats["malformed"] += junk
        if max_frames is not None and len(frames) > max_frames:
            stats["dropped_overload"] += len(frames) - max(max_frames, 0)
            frames = frames[:max(max_frames, 0)]
        out = []
        for frame in frames:
            stats["frames"] += 1
            signed = frame[0] == _V2 and bool(frame[2] & _IFLAG_SIGNED)
            rule = frame_error(frame)
            if rule is not None:
                stats[rule] += 1
                continue
            try:
                msg = self._dec.decode(bytearray(frame))
            except mavlink2.MAVError as exc:
                reason = str(exc)
                if "signature" in reason:
                    stats["rejected_bad_signature" if signed else "rejected_unsigned"] += 1
                elif "CRC" in reason:
                    stats["bad_crc"] += 1
                else:
                    stats["malformed"] += 1
                continue
            except Exception:  # noqa: BLE001 - pymavlink raises struct/Index errors on odd payloads
                stats["malformed"] += 1
                continue
            if isinstance(msg, mavlink2.MAVLink_unknown):
                stats["unknown"] += 1
                continue
            if self.signing:
                stats["signed_accepted"] += 1
            stats["accepted"] += 1
            out.append(msg)
        return out
