"""MAVLink 2 telemetry out: every message the vehicle sends, to a UDP ground station and a .tlog.

What it does
    ``MavlinkOut`` encodes each message **once** with pymavlink (MAVLink 2, ``common`` dialect) and hands
    the very same bytes to (a) a plain non-blocking UDP socket (``sendto`` to the ``udpout:HOST:PORT``
    destination, QGroundControl's ``udpout:127.0.0.1:14550`` by default) and (b) an optional telemetry
    log in pymavlink's ``.tlog`` format: each message is preceded by an 8-byte big-endian unsigned
    timestamp in microseconds. ``mavutil.mavlink_connection("x.tlog")``, ``mavlogdump.py`` and
    MAVExplorer read it back, with ``msg._timestamp == t_us * 1e-6``.

Conventions (DESIGN.md section 2)
    * Time is the **simulation** time ``t_us`` (integer µs, int64, >= 0) given by the caller; no wall clock
      is read anywhere, so the same calls give a byte-identical tlog (sequence numbers start at 0 in
      every instance). The tlog stamp is ``t_us`` itself, so log tools show dates near 1970-01-01:
      that is sim time, not a bug. ``time_boot_ms`` is ``t_us // 1000`` (wrapping at 2**32 ms as the
      uint32 field does). pymavlink's tlog reader takes the low 2 bits of the stamp as a "link" number
      (MAVProxy's convention); ``t_us`` is written unmodified, so on a 50 Hz grid (multiples of 20 000 µs)
      that is always link 0.
    * Attitude is ``q_nb`` (Hamilton, ``[w, x, y, z]``, rotates body FRD vectors into NED), which is
      exactly MAVLink's ATTITUDE_QUATERNION ``q1..q4``; body rates ``p, q, r`` in rad/s about FRD axes;
      ATTITUDE roll/pitch/yaw are ZYX Euler angles in rad (MAVLink wants yaw in [-pi, pi]; wrapping is
      the caller's job: this module sends what it is given). Floats travel as float32.
    * HEARTBEAT: ``MAV_AUTOPILOT_GENERIC``, the vehicle's real ``MAV_TYPE`` (fixed wing by default),
      ``MAV_STATE_ACTIVE``, ``base_mode`` = ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`` only and ``custom_mode`` 0
      (``HEARTBEAT_BASE_MODE`` / ``HEARTBEAT_CUSTOM_MODE``). The firmware has one mode: it estimates and
      commands no actuators, so no armed, stabilise, guided or auto flag applies. With a custom mode,
      pymavlink and MAVProxy name it from ArduPilot's table for the ``MAV_TYPE``: custom mode 0 reads
      "MANUAL" for a fixed wing (the aircraft is flown from outside the firmware, as in ArduPlane's MANUAL)
      and "STABILIZE" for a multirotor; without the flag they print ``Mode(0x00000000)``.
    * "Nothing listening there is fine": any ``OSError`` from ``sendto`` (ICMP port unreachable surfacing
      as ``ConnectionRefusedError``, a full send buffer as ``BlockingIOError``, no route, ...) is counted
      in ``stats["send_errors"]`` (the last one kept in ``last_send_error``) and never raised. A float
      beyond float32's range is sent as ±inf instead of raising (a diverged filter must not kill the run).
    * Errors in user input (a bad ``--mavlink-out`` URL, an unresolvable host name) raise
      ``MavlinkUrlError``: a ``ValueError`` whose message is one clear line for the CLI to print.
    * ``send(t_us, msg)`` sends any pymavlink message object (the telemetry table and the ground-station
      answers use it); ``recv_datagrams(n)`` reads at most ``n`` waiting datagrams from the same socket,
      non-blocking (a ground station answers to the address our datagrams come from, as pymavlink's
      ``udpin`` and QGroundControl do). Inbound decoding is ``links/mavlink_in.py``.
    * Signing (optional, ``signing_key`` = 32 bytes, see ``load_signing_key``): every outgoing frame is
      signed (link id 0). The signature block's timestamp must be near the peer's clock (a peer drops a
      new stream more than one minute behind its own signing time), so its **initial value is taken from
      the host clock** (10 µs units since 2015-01-01, as ``mavutil.setup_signing`` does) and then counts
      up by one per frame, or jumps forward to a newer timestamp received from the peer. That 13-byte
      block is therefore the one host-derived part of a signed frame: with signing on, the tlog is not
      byte-identical between runs (payloads are); without signing (the default), it is.

Imports
    ``links`` may import only the standard library, numpy and pymavlink: never ``estimator``,
    ``firmware_sim``, ``hil`` or ``tools``. This module needs only the stdlib and pymavlink.

Cost (2 vCPU Xeon, shared and noisy): ~8-10 µs per message for pymavlink's encode (1.5 µs message
object + ~6 µs ``pack`` with fastcrc), ~3-4 µs for a loopback ``sendto``, ~1 µs for the buffered tlog
write: ~12-15 µs per message in all (signing adds one SHA-256 of the frame, a few µs). The default
stream table (firmware_sim/telemetry.py) is ~163 messages per simulated second, ~2.5 ms of encoding
and sending; with the estimate reads and conversions, the telemetry task measured ~11 ms of CPU per
simulated second on this shared host (~7 ms for the former three-message table).
"""

from __future__ import annotations

import hashlib
import math
import operator
import re
import socket
import struct
import time
from pathlib import Path

# Dialect choice. We import the generated MAVLink 2 module directly instead of setting MAVLINK20=1 and
# using ``mavutil.mavlink``: mavutil chooses v1 or v2 from that environment variable once, when it is
# first imported (and flips it again whenever it auto-detects a v2 stream, e.g. when reading a tlog),
# so the env-var route depends on import order and on global state other code mutates.
# ``pymavlink.dialects.v20.common`` is always MAVLink 2 (WIRE_PROTOCOL_VERSION "2.0"), whoever imported
# what first. ``common`` holds every message this bench sends, and its CRC-extras are the same in every
# dialect that includes it, so readers using mavutil's default ``ardupilotmega`` decode our bytes.
from pymavlink.dialects.v20 import common as mavlink2

from .atomic_file import AtomicFile
from .mavlink_fast import FrameEncoder

__all__ = [
    "MAV_TYPE_FIXED_WING",
    "MAV_TYPE_QUADROTOR",
    "DEFAULT_URL",
    "HEARTBEAT_BASE_MODE",
    "HEARTBEAT_CUSTOM_MODE",
    "MavlinkKeyError",
    "MavlinkUrlError",
    "MavlinkOut",
    "load_signing_key",
    "mavlink2",
    "parse_mavlink_url",
]

MAV_TYPE_FIXED_WING: int = mavlink2.MAV_TYPE_FIXED_WING  # 1
MAV_TYPE_QUADROTOR: int = mavlink2.MAV_TYPE_QUADROTOR  # 2
DEFAULT_URL = "udpout:127.0.0.1:14550"  # QGroundControl listens here
HEARTBEAT_BASE_MODE: int = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED   # not armed: no actuator is commanded
HEARTBEAT_CUSTOM_MODE: int = 0                                            # the one mode: estimate only

_SCHEME = "udpout:"
_EXPECTED = "expected udpout:HOST:PORT"
_LABEL = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?\Z")
_PORT = re.compile(r"[0-9]{1,5}\Z")
_IPV4_LIKE = re.compile(r"[0-9.]+\Z")

_TLOG_STAMP = struct.Struct(">Q")  # pymavlink tlog: big-endian uint64 µs before every message
_U32 = 0xFFFFFFFF
_F32_MAX = 3.4028234663852886e38

# Message classes bound once (attribute lookups off the hot path).
_Heartbeat = mavlink2.MAVLink_heartbeat_message
_Attitude = mavlink2.MAVLink_attitude_message
_AttitudeQuaternion = mavlink2.MAVLink_attitude_quaternion_message
_ENC_ATTITUDE = FrameEncoder(_Attitude)
_ENC_ATTITUDE_QUATERNION = FrameEncoder(_AttitudeQuaternion)


SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z, the MAVLink 2 signing epoch
MAX_DATAGRAM = 2048                   # > 280 B (the largest MAVLink 2 frame); several frames may share one
BATCH_BYTES = 1400                    # a batched datagram stays under a 1500-byte Ethernet MTU


class MavlinkUrlError(ValueError):
    """A bad ``--mavlink-out`` value; ``str(exc)`` is one human-readable line (no traceback needed)."""


class MavlinkKeyError(ValueError):
    """A bad ``--mavlink-key`` file; ``str(exc)`` is one human-readable line."""


KEY_FILE_MAX_BYTES = 4096


def load_signing_key(path: str | Path) -> bytes:
    """Read a MAVLink 2 signing key file and return the 32-byte secret key.

    The file's first non-blank line is either exactly 64 hex digits (the raw key) or a passphrase, whose
    SHA-256 is the key (MAVProxy's ``signing setup PASSPHRASE`` convention, so a MAVProxy user types the
    same passphrase). Surrounding whitespace is ignored. Errors raise ``MavlinkKeyError`` (one line).
    """
    shown = repr(str(path))
    try:
        with open(path, "rb") as fh:                 # bounded: /dev/zero or a huge file is not a key file
            raw = fh.read(KEY_FILE_MAX_BYTES + 1)
        if len(raw) > KEY_FILE_MAX_BYTES:
            raise MavlinkKeyError(f"bad --mavlink-key {shown}: larger than {KEY_FILE_MAX_BYTES} bytes, "
                                  "not a key file (expected 64 hex digits or a passphrase)")
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise MavlinkKeyError(f"bad --mavlink-key {shown}: not a UTF-8 text file") from None
    except OSError as exc:
        raise MavlinkKeyError(f"bad --mavlink-key {shown}: cannot read it ({exc.strerror or exc})") from None
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if not lines:
        raise MavlinkKeyError(f"bad --mavlink-key {shown}: the file is empty (expected 64 hex digits or a passphrase)")
    key_text = lines[0]
    if re.fullmatch(r"[0-9A-Fa-f]{64}", key_text):
        return bytes.fromhex(key_text)
    return hashlib.sha256(key_text.encode("utf-8")).digest()


def host_signing_timestamp() -> int:
    """Now, in MAVLink 2 signing units (10 µs since 2015-01-01 UTC): the one host-clock read (see above)."""
    return int(max(time.time() - SIGNING_EPOCH_UNIX_S, 0.0) * 100_000)


def _bad(url: object, reason: str = _EXPECTED) -> MavlinkUrlError:
    shown = repr(url) if isinstance(url, str) else f"{url!r} (not a string)"
    return MavlinkUrlError(f"bad --mavlink-out {shown}: {reason}")


def _valid_ipv4(host: str) -> bool:
    parts = host.split(".")
    if len(parts) != 4:
        return False
    for part in parts:
        # 1-3 digits, no leading zeros (inet_aton would read "010" as octal 8), value 0..255
        if not part or len(part) > 3 or (len(part) > 1 and part[0] == "0") or int(part) > 255:
            return False
    return True


def _valid_hostname(host: str) -> bool:
    if len(host) > 253:
        return False
    labels = host.split(".")
    if not all(_LABEL.match(label) for label in labels):
        return False
    # An all-numeric last label is not a name (RFC 3696 section 2); "12345" or "1.2.3" would otherwise be
    # taken by inet_aton as an odd IPv4 address.
    return not labels[-1].isdigit()


def parse_mavlink_url(url: str) -> tuple[str, int]:
    """Parse ``"udpout:HOST:PORT"`` into ``(host, port)``.

    HOST is an IPv4 address in dotted-quad form or a host name (RFC 1123 labels); PORT is 1..65535.
    Surrounding whitespace is ignored. Anything else raises ``MavlinkUrlError`` with one clear line,
    e.g. ``bad --mavlink-out 'foo': expected udpout:HOST:PORT``. Names are not resolved here
    (``MavlinkOut`` resolves once, at construction).
    """
    if not isinstance(url, str):
        raise _bad(url)
    text = url.strip()
    if not text.startswith(_SCHEME):
        scheme, sep, _ = text.partition(":")
        if sep and scheme and scheme.isalpha() and scheme != "udpout":
            raise _bad(url, f"scheme {scheme + ':'!r} is not supported; {_EXPECTED}")
        raise _bad(url)
    host, sep, port_text = text[len(_SCHEME):].rpartition(":")
    if not sep or not host:
        raise _bad(url)
    if ":" in host or host.startswith("["):
        raise _bad(url, f"host {host!r} is not a host name or IPv4 address (no IPv6); {_EXPECTED}")
    if not _PORT.match(port_text) or not 1 <= int(port_text) <= 65535:
        raise _bad(url, f"port {port_text!r} is not a number in 1-65535; {_EXPECTED}")
    if _IPV4_LIKE.match(host):
        if not _valid_ipv4(host):
            raise _bad(url, f"host {host!r} is not a valid IPv4 address; {_EXPECTED}")
    elif not _valid_hostname(host):
        raise _bad(url, f"host {host!r} is not a host name or IPv4 address; {_EXPECTED}")
    return host, int(port_text)


def _f32_saturate(value: float) -> float:
    """What a C ``(float)`` cast does to a finite double beyond float32's range: ±inf."""
    value = float(value)
    if math.isfinite(value) and abs(value) > _F32_MAX:
        return math.copysign(math.inf, value)
    return value


class MavlinkOut:
    """MAVLink 2 telemetry sink: one encode per message, the same bytes to UDP and to a .tlog.

    ``url``: ``"udpout:HOST:PORT"`` (default QGroundControl's ``udpout:127.0.0.1:14550``) or ``None`` for no
    network output. ``tlog_path``: file to (over)write in tlog format, or ``None``. ``system_id`` /
    ``component_id``: MAVLink source ids (1 / 1 = the vehicle's autopilot). ``mav_type``: a real
    ``MAV_TYPE`` for HEARTBEAT. Every send method takes the simulation time ``t_us`` (int µs, >= 0).

    ``stats`` (a dict updated in place):
      ``encoded``      messages encoded (one per call),
      ``sent``         datagrams accepted by ``sendto``, ``bytes`` their total size,
      ``send_errors``  ``sendto`` calls that raised ``OSError`` (counted, never raised),
      ``logged``       messages written to the tlog, ``tlog_bytes`` bytes written (stamps included).

    Use as a context manager or call ``close()`` (idempotent); sending after ``close()`` raises
    ``RuntimeError``.
    """

    def __init__(
        self,
        url: str | None = DEFAULT_URL,
        tlog_path: str | Path | None = None,
        system_id: int = 1,
        component_id: int = 1,
        mav_type: int = MAV_TYPE_FIXED_WING,
        signing_key: bytes | None = None,
    ) -> None:
        for name, value, low in (("system_id", system_id, 1), ("component_id", component_id, 1),
                                 ("mav_type", mav_type, 0)):
            if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= 255:
                raise ValueError(f"{name} must be an int in {low}..255, got {value!r}")
        if signing_key is not None and (not isinstance(signing_key, bytes) or len(signing_key) != 32):
            raise ValueError("signing_key must be 32 bytes")
        self.url = url
        self.tlog_path = Path(tlog_path) if tlog_path is not None else None
        self.system_id = system_id
        self.component_id = component_id
        self.mav_type = mav_type
        self.stats: dict[str, int] = {
            "encoded": 0, "sent": 0, "bytes": 0, "datagrams": 0, "send_errors": 0, "logged": 0, "tlog_bytes": 0,
            "recv_datagrams": 0, "recv_bytes": 0, "recv_errors": 0,
        }
        self.last_send_error: str | None = None
        self._closed = False
        self._batch: list[bytes] | None = None    # frames held for one datagram (begin_batch / end_batch)
        self._sock: socket.socket | None = None
        self._tlog = None
        self._tlog_file: AtomicFile | None = None
        self._addr: tuple[str, int] | None = None

        # Validate and resolve first (no resources held yet), so a bad URL leaks nothing.
        if url is not None:
            host, port = parse_mavlink_url(url)
            try:
                infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
            except (socket.gaierror, UnicodeError) as exc:
                raise _bad(url, f"cannot resolve host {host!r} ({exc})") from None
            # Resolve once: sendto() with a host *name* would run the resolver on every datagram.
            self._addr = infos[0][4][:2]

        # The pymavlink encoder: no file (we write the packed bytes ourselves), seq starts at 0.
        self._mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.signing = signing_key is not None
        if signing_key is not None:
            sig = self._mav.signing
            sig.secret_key = signing_key
            sig.link_id = 0
            sig.sign_outgoing = True
            sig.timestamp = host_signing_timestamp()

        if self.tlog_path is not None:
            # written under a temporary name, renamed to tlog_path by close(): never a half-written tlog
            self._tlog_file = AtomicFile(self.tlog_path, "wb")
            self._tlog = self._tlog_file.file
        if self._addr is not None:
            try:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setblocking(False)
            except OSError:
                self.close()
                raise
            self._sock = sock

    # ------------------------------------------------------------------ messages
    def heartbeat(self, t_us: int) -> None:
        """HEARTBEAT: MAV_AUTOPILOT_GENERIC, the configured MAV_TYPE, the one custom mode, MAV_STATE_ACTIVE."""
        msg = _Heartbeat(self.mav_type, mavlink2.MAV_AUTOPILOT_GENERIC, HEARTBEAT_BASE_MODE, HEARTBEAT_CUSTOM_MODE,
                         mavlink2.MAV_STATE_ACTIVE, 3)
        self._emit(t_us, msg)

    def attitude(self, t_us: int, roll_rad, pitch_rad, yaw_rad, p_rps, q_rps, r_rps) -> None:
        """ATTITUDE: ZYX Euler angles (rad) and FRD body rates (rad/s); time_boot_ms = t_us // 1000."""
        t_us = operator.index(t_us)
        t_ms = (t_us // 1000) & _U32
        self.send_fields(t_us, _ENC_ATTITUDE, (t_ms, roll_rad, pitch_rad, yaw_rad, p_rps, q_rps, r_rps),
                         lambda: _Attitude(t_ms, roll_rad, pitch_rad, yaw_rad, p_rps, q_rps, r_rps))

    def attitude_quaternion(self, t_us: int, q_wxyz, p_rps, q_rps, r_rps) -> None:
        """ATTITUDE_QUATERNION: q_nb as [w, x, y, z] (Hamilton, body FRD -> NED) and FRD rates (rad/s)."""
        t_us = operator.index(t_us)
        w, x, y, z = q_wxyz
        t_ms = (t_us // 1000) & _U32
        self.send_fields(t_us, _ENC_ATTITUDE_QUATERNION, (t_ms, w, x, y, z, p_rps, q_rps, r_rps, 0.0, 0.0, 0.0, 0.0),
                         lambda: _AttitudeQuaternion(t_ms, w, x, y, z, p_rps, q_rps, r_rps))

    def send(self, t_us: int, msg) -> None:
        """Encode and send any pymavlink message object (``common`` or a dialect including it)."""
        self._emit(t_us, msg)

    def send_fields(self, t_us: int, enc: FrameEncoder, values: tuple, make_msg) -> None:
        """Send one message from flat wire-order ``values`` with the fast encoder (links/mavlink_fast.py).

        The bytes equal pymavlink's. ``make_msg()`` builds the pymavlink message instead when the
        frame must be signed or a float overflows float32 (pymavlink's path saturates it).
        """
        mav = self._mav
        if not mav.signing.sign_outgoing:
            if self._closed:
                raise RuntimeError("MavlinkOut is closed")
            t_us = operator.index(t_us)
            if t_us < 0:
                raise ValueError(f"t_us must be >= 0 (simulation time in µs), got {t_us}")
            buf = enc.pack(mav.seq, mav.srcSystem, mav.srcComponent, values)
            if buf is not None:
                self._out(t_us, buf)
                return
        self._emit(t_us, make_msg())

    @property
    def mav(self):
        """The pymavlink ``MAVLink`` encoder (its ``signing`` state is shared with the inbound decoder)."""
        return self._mav

    def recv_datagrams(self, max_n: int) -> list[bytes]:
        """Up to ``max_n`` datagrams waiting on the socket, without blocking (bounded work per call).

        Errors (an ICMP port unreachable reported on the next call, ...) are counted in
        ``stats["recv_errors"]`` and end the call; nothing is raised. No socket: always ``[]``.
        """
        sock = self._sock
        out: list[bytes] = []
        if sock is None:
            return out
        stats = self.stats
        for _ in range(max_n):
            try:
                data, _addr = sock.recvfrom(MAX_DATAGRAM)
            except BlockingIOError:
                break
            except OSError:  # ConnectionRefusedError after sending to a closed port, ...
                stats["recv_errors"] += 1
                break
            stats["recv_datagrams"] += 1
            stats["recv_bytes"] += len(data)
            out.append(data)
        return out

    # ------------------------------------------------------------------ plumbing
    def _emit(self, t_us: int, msg) -> None:
        if self._closed:
            raise RuntimeError("MavlinkOut is closed")
        t_us = operator.index(t_us)
        if t_us < 0:
            raise ValueError(f"t_us must be >= 0 (simulation time in µs), got {t_us}")
        mav = self._mav
        try:
            buf = msg.pack(mav)
        except OverflowError:
            # A finite value beyond float32's range: send it as ±inf, as a C float cast would.
            for name, ftype in zip(msg.fieldnames, msg.fieldtypes, strict=True):
                if ftype == "float":
                    value = getattr(msg, name)
                    if isinstance(value, (list, tuple)):
                        setattr(msg, name, [_f32_saturate(v) for v in value])
                    else:
                        setattr(msg, name, _f32_saturate(value))
            buf = msg.pack(mav)
        self._out(t_us, buf)

    def _out(self, t_us: int, buf: bytes) -> None:
        """A packed frame: advance the sequence number, send it and log it."""
        mav = self._mav
        mav.seq = (mav.seq + 1) & 0xFF
        stats = self.stats
        stats["encoded"] += 1
        sock = self._sock
        if sock is not None:
            if self._batch is not None:
                self._batch.append(buf)
            else:
                self._sendto(buf, 1)
        tlog = self._tlog
        if tlog is not None:
            record = _TLOG_STAMP.pack(t_us) + buf
            tlog.write(record)
            stats["logged"] += 1
            stats["tlog_bytes"] += len(record)

    def _sendto(self, data: bytes, n_msgs: int) -> None:
        stats = self.stats
        try:
            n = self._sock.sendto(data, self._addr)
        except OSError as exc:  # ConnectionRefusedError, BlockingIOError, ENETUNREACH, ...
            stats["send_errors"] += n_msgs
            self.last_send_error = f"{type(exc).__name__}: {exc}"
        else:
            stats["sent"] += n_msgs
            stats["bytes"] += n
            stats["datagrams"] += 1

    def begin_batch(self) -> None:
        """Collect the frames sent until ``end_batch`` into as few UDP datagrams as fit ``BATCH_BYTES``.

        Several MAVLink frames per datagram is ordinary MAVLink over UDP (ArduPilot's UDP driver sends
        what its buffer holds; pymavlink, MAVProxy and QGroundControl parse every frame of a datagram).
        The tlog still gets one record per message, at once.
        """
        if self._batch is None:
            self._batch = []

    def end_batch(self) -> None:
        frames, self._batch = self._batch, None
        if not frames or self._sock is None:
            return
        chunk: list[bytes] = []
        size = 0
        for f in frames:
            if chunk and size + len(f) > BATCH_BYTES:
                self._sendto(b"".join(chunk), len(chunk))
                chunk, size = [], 0
            chunk.append(f)
            size += len(f)
        self._sendto(chunk[0] if len(chunk) == 1 else b"".join(chunk), len(chunk))

    def flush(self) -> None:
        """Push buffered tlog bytes to the OS (UDP is unbuffered)."""
        if self._tlog is not None:
            self._tlog.flush()

    def close(self) -> None:
        """Close the tlog (flushing it and renaming it into place) and the socket. Safe to call more than once."""
        self._closed = True
        self._tlog = None
        tlog, self._tlog_file = self._tlog_file, None
        sock, self._sock = self._sock, None
        try:
            if tlog is not None:
                tlog.commit()
        finally:
            if sock is not None:
                sock.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> MavlinkOut:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"MavlinkOut(url={self.url!r}, tlog_path={self.tlog_path!r}, {state}, stats={self.stats})"
