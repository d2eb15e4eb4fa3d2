"""DroneCAN (UAVCAN v0) codec of our own: payloads, transfers and frames, bit-identical to the ``dronecan`` package.

Why our own: ``dronecan`` builds a bit string per field and costs ~0.2 ms per RawIMU encode+decode on an idle
machine here (~1.2 ms when it is shared and busy); this module packs with ``struct`` and ``binascii.crc_hqx``
(C) and costs ~1/50 of that, measured side by side in one process (``KFSITL_BENCH=1 pytest
tests/test_dronecan.py -k cost -s``). It depends on the standard library only; ``dronecan`` is the reference the
tests compare with frame by frame.

Messages (DSDL field names kept; all floats are Python floats, arrays are tuples):

===========================================  =====  =====================  ========================================
type                                         id     signature              timestamp
===========================================  =====  =====================  ========================================
uavcan.equipment.ahrs.RawIMU                 1003   0x8280632C40E574B5     ``timestamp`` (µs, uint56)
uavcan.equipment.ahrs.MagneticFieldStrength2 1002   0xB6AC0C442430297E     none
uavcan.equipment.air_data.StaticPressure     1028   0xCDC7C43412BDC89A     none
uavcan.equipment.air_data.StaticTemperature  1029   0x49272A6477D96271     none
uavcan.equipment.gnss.Fix2                   1063   0xCA41E7000F37435F     ``timestamp`` and ``gnss_timestamp``
uavcan.protocol.NodeStatus                   341    0x0F0868D0C1A7C6F1     (``uptime_sec``)
===========================================  =====  =====================  ========================================

Serialisation rules (UAVCAN v0, as ``dronecan`` implements them):

* Fields are concatenated as a bit stream filled from the most significant bit of each byte. A field of ``n``
  bits is written as its little-endian bytes (8 bits each), then its top ``n mod 8`` bits.
* Casts: every field here is *saturated* (values beyond the type's range clamp to it: a float16 > 65504 becomes
  65504, +inf included; an int37 clamps to ±2^36), except ``uavcan.Timestamp.usec``, which is *truncated*
  (``usec mod 2^56``). NaN passes through (float16 NaN is 0x7FFF).
* float16 is converted exactly as libuavcan / ``dronecan`` do: round to float32 first, then keep bits from
  bit 12 up and round half away from zero (not IEEE round-half-even; the two differ on exact ties).
* Dynamic arrays carry a length prefix (ceil(log2(max+1)) bits) except as the last field of a message whose
  element is at least 8 bits long ("tail array optimisation"): ``RawIMU.covariance``,
  ``MagneticFieldStrength2.magnetic_field_covariance`` and ``Fix2.ecef_position_velocity``.
* A payload of at most 7 bytes is one frame. A longer one is prefixed with the transfer CRC (CRC-16-CCITT,
  poly 0x1021, no reflection, seeded with CRC-16 of the 64-bit data type signature (little-endian) from
  0xFFFF, then the payload; sent low byte first) and split into 7-byte chunks. Every frame ends with a tail
  byte: start of transfer (0x80), end of transfer (0x40), toggle (0x20, 0 in the first frame, alternating),
  transfer ID (5 bits).
* CAN identifier (29 bits, message frames): ``priority << 24 | data_type_id << 8 | source_node_id``
  (service and anonymous frames are not produced, and counted as unsupported when received).

Reception (:class:`TransferReceiver`) follows libcanard's rules with explicit counters, and never raises:

* one session per (data type, source node); a transfer starts with a start-of-transfer frame whose toggle is 0;
* ``crc``: the transfer CRC of a multi-frame transfer does not match;
* ``toggle``: a frame's toggle is not the expected one (a wrong toggle, or a single missing frame inside a
  transfer: the receiver cannot tell them apart); the transfer is abandoned;
* ``missing``: a transfer's first frame was missed (a continuation frame without a transfer in progress,
  counted once per transfer), its last frame was missed (a new start arrives first), or a continuation carries
  another transfer ID; the transfer is abandoned;
* ``duplicate``: a frame identical to the previous one of the transfer (CAN's rare double reception), which is
  ignored while the transfer goes on; or a start frame repeating the transfer ID just completed within the
  transfer-ID timeout, which is ignored;
* ``malformed``: an identifier beyond 29 bits, an empty frame, a multi-frame start too short to hold the CRC,
  a transfer longer than the type allows, or a payload that does not decode; ``unknown``: a data type this
  codec does not know; ``unsupported``: service or anonymous frames;
* payload decoders return None on any inconsistency (bad length, array length beyond its maximum).

A single-frame transfer has no transfer CRC: on a real bus only CAN's CRC-15 protects it (modelled in
``links.can_bus`` as "every bit error is detected").
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

__all__ = [
    "RawIMU", "MagneticFieldStrength2", "StaticPressure", "StaticTemperature", "Fix2", "ECEFPositionVelocity",
    "NodeStatus", "DataType", "TYPES", "TYPES_BY_CLASS", "encode_payload", "decode_payload", "encode_transfer",
    "make_can_id", "parse_can_id", "TransferReceiver", "f16_bits", "transfer_crc", "RX_ERRORS",
    "RAW_IMU_ID", "MAG2_ID", "STATIC_PRESSURE_ID", "STATIC_TEMPERATURE_ID", "FIX2_ID", "NODE_STATUS_ID",
]

RAW_IMU_ID = 1003
MAG2_ID = 1002
STATIC_PRESSURE_ID = 1028
STATIC_TEMPERATURE_ID = 1029
FIX2_ID = 1063
NODE_STATUS_ID = 341

_MASK56 = (1 << 56) - 1
_F16_MAX = 65504.0
_F32_MAX = 3.40282346638528859812e+38

_pack_f = struct.Struct("<f").pack
_unpack_I = struct.Struct("<I").unpack
_pack_I = struct.Struct("<I").pack
_unpack_f = struct.Struct("<f").unpack
_MAGIC = 2.0 ** -112


# ---------------- scalar conversions ----------------
def _f16_from_u32(u: int) -> int:
    """libuavcan's float32 → float16 on the float32 bit pattern ``u``."""
    s = (u >> 16) & 0x8000
    u &= 0x7FFFFFFF
    if u >= 0x7F800000:                               # inf or NaN
        return s | (0x7FFF if u > 0x7F800000 else 0x7C00)
    u &= 0xFFFFF000
    if u >= 0x38800000:                               # the product by 2^-112 stays a normal float32: exact
        u -= 0x38000000
    else:                                             # float32 subnormal: the multiplication rounds
        u = _unpack_I(_pack_f(_unpack_f(_pack_I(u))[0] * _MAGIC))[0]
    u += 0x1000
    if u > 0x0F800000:
        u = 0x0F800000
    return s | ((u >> 13) & 0xFFFF)


def _f16_slow(x: float) -> int:
    if x == 0.0:
        return 0x8000 if _pack_f(x)[3] & 0x80 else 0
    if x > _F16_MAX:
        x = _F16_MAX
    elif x < -_F16_MAX:
        x = -_F16_MAX
    return _f16_from_u32(_unpack_I(_pack_f(x))[0])


def f16_bits(x: float) -> int:
    """Saturated float16 bits of ``x``, bit-identical to ``dronecan``."""
    return _f16_slow(x)


# Fast path for sequences: pack to float32 and then to IEEE half (both in C). IEEE round-half-even equals
# libuavcan's rounding except on exact ties (low 13 bits of the float32 = 0x1000, so its low byte is 0), for
# float16 subnormals (|x| < 2^-14), beyond 65504, inf and NaN: a flag on the float32's low and top bytes sends
# those (and zeros) to the exact slow path.
_EXP_FLAG = bytes(1 if ((v & 0x7F) <= 0x38 or (v & 0x7F) >= 0x47) else 0 for v in range(256))
_PF = [struct.Struct(f"<{n}f") for n in range(37)]
_PE = [struct.Struct(f"<{n}e") for n in range(37)]
_UH = [struct.Struct(f"<{n}H") for n in range(37)]
_UI = [struct.Struct(f"<{n}I") for n in range(37)]


def _f16_list(values) -> tuple:
    n = len(values)
    if n == 0:
        return ()
    try:
        b = _PF[n].pack(*values)
    except (OverflowError, struct.error):
        return tuple(_f16_slow(float(v)) for v in values)
    f = _PF[n].unpack(b)
    if 0 in b[0::4] or 1 in b[3::4].translate(_EXP_FLAG):
        # saturating after the float32 rounding is the same as before it (rounding is monotonic, 65504 exact)
        return tuple(_f16_slow(v) for v in f)
    return _UH[n].unpack(_PE[n].pack(*f))


def _f32(x: float) -> float:
    """Saturated float32 cast (the value packs with struct 'f')."""
    if x > _F32_MAX:
        return _F32_MAX
    if x < -_F32_MAX:
        return -_F32_MAX
    return x


def _sat_u(v: int, bits: int) -> int:
    v = int(v)
    hi = (1 << bits) - 1
    return 0 if v < 0 else (hi if v > hi else v)


def _sat_s(v: int, bits: int) -> int:
    """Saturated signed value, returned as its two's complement bit pattern."""
    v = int(v)
    hi = (1 << (bits - 1)) - 1
    if v > hi:
        v = hi
    elif v < -hi - 1:
        v = -hi - 1
    return v & ((1 << bits) - 1)


def _signed(u: int, bits: int) -> int:
    return u - (1 << bits) if u >> (bits - 1) else u


def _pack_bits(fields) -> bytes:
    """Pack ``(unsigned value, nbits)`` fields in UAVCAN v0 bit order; the total must be whole bytes."""
    acc = 0
    nb = 0
    for v, n in fields:
        k = n >> 3
        for i in range(k):
            acc = (acc << 8) | ((v >> (8 * i)) & 0xFF)
        r = n & 7
        if r:
            acc = (acc << r) | ((v >> (8 * k)) & ((1 << r) - 1))
        nb += n
    return acc.to_bytes(nb >> 3, "big")


def _unpack_bits(data: bytes, widths) -> list[int]:
    """Inverse of :func:`_pack_bits` (``data`` holds exactly the fields)."""
    total = 8 * len(data)
    acc = int.from_bytes(data, "big")
    pos = total
    out = []
    for n in widths:
        v = 0
        k = n >> 3
        for i in range(k):
            pos -= 8
            v |= ((acc >> pos) & 0xFF) << (8 * i)
        r = n & 7
        if r:
            pos -= r
            v |= ((acc >> pos) & ((1 << r) - 1)) << (8 * k)
        out.append(v)
    return out


def _ts(v) -> int:
    return int(v) & _MASK56


# ---------------- messages ----------------
@dataclass(slots=True)
class RawIMU:
    timestamp: int = 0                     # µs (uavcan.Timestamp.usec), 0 = unknown
    integration_interval: float = 0.0      # s
    rate_gyro_latest: tuple = (0.0, 0.0, 0.0)          # float16, rad/s
    rate_gyro_integral: tuple = (0.0, 0.0, 0.0)        # float32, rad
    accelerometer_latest: tuple = (0.0, 0.0, 0.0)      # float16, m/s²
    accelerometer_integral: tuple = (0.0, 0.0, 0.0)    # float32, m/s
    covariance: tuple = ()                             # float16[<=36]


@dataclass(slots=True)
class MagneticFieldStrength2:
    sensor_id: int = 0
    magnetic_field_ga: tuple = (0.0, 0.0, 0.0)         # float16, gauss
    magnetic_field_covariance: tuple = ()              # float16[<=9]


@dataclass(slots=True)
class StaticPressure:
    static_pressure: float = 0.0           # float32, Pa
    static_pressure_variance: float = 0.0  # float16, Pa²


@dataclass(slots=True)
class StaticTemperature:
    static_temperature: float = 0.0            # float16, K
    static_temperature_variance: float = 0.0   # float16, K²


@dataclass(slots=True)
class ECEFPositionVelocity:
    velocity_xyz: tuple = (0.0, 0.0, 0.0)      # float32, m/s
    position_xyz_mm: tuple = (0, 0, 0)         # int36
    covariance: tuple = ()                     # float16[<=36]


@dataclass(slots=True)
class Fix2:
    timestamp: int = 0                 # µs, sample time on a time-synchronised bus
    gnss_timestamp: int = 0
    gnss_time_standard: int = 0        # uint3: 0 none, 1 TAI, 2 UTC, 3 GPS
    num_leap_seconds: int = 0
    longitude_deg_1e8: int = 0         # int37
    latitude_deg_1e8: int = 0          # int37
    height_ellipsoid_mm: int = 0       # int27
    height_msl_mm: int = 0             # int27
    ned_velocity: tuple = (0.0, 0.0, 0.0)    # float32, m/s
    sats_used: int = 0                 # uint6
    status: int = 0                    # uint2: 0 no fix, 1 time only, 2 2-D, 3 3-D
    mode: int = 0                      # uint4: 0 single, 1 DGPS, 2 RTK, 3 PPP
    sub_mode: int = 0                  # uint6
    covariance: tuple = ()             # float16[<=36]
    pdop: float = 0.0                  # float16
    ecef_position_velocity: tuple = ()  # ECEFPositionVelocity[<=1]


@dataclass(slots=True)
class NodeStatus:
    uptime_sec: int = 0                # uint32
    health: int = 0                    # uint2: 0 ok, 1 warning, 2 error, 3 critical
    mode: int = 0                      # uint3: 0 operational, 1 initialisation, 2 maintenance, 3 update, 7 offline
    sub_mode: int = 0                  # uint3
    vendor_specific_status_code: int = 0   # uint16


# ---------------- payload encoders / decoders ----------------
_S_IMU = struct.Struct("<IHBf3H3f3H3f")           # 47 bytes
_S_IMU_D = struct.Struct("<IHBf3e3f3e3f")
_S_MAG = struct.Struct("<B3H")
_S_MAG_D = struct.Struct("<B3e")
_S_SP = struct.Struct("<fH")
_S_SP_D = struct.Struct("<fe")
_S_ST = struct.Struct("<HH")
_S_ST_D = struct.Struct("<ee")
_S_NS = struct.Struct("<IBH")
_S_TS2 = struct.Struct("<IHBIHB")
_S_3F = struct.Struct("<3f")


def _tail_f16(vals, max_n: int) -> bytes:
    n = len(vals)
    if n > max_n:
        vals = vals[:max_n]
        n = max_n
    return _UH[n].pack(*_f16_list(vals)) if n else b""


def encode_raw_imu(m: RawIMU) -> bytes:
    t = int(m.timestamp) & _MASK56
    g, a = m.rate_gyro_latest, m.accelerometer_latest
    h = _f16_list((g[0], g[1], g[2], a[0], a[1], a[2]))
    gi, ai = m.rate_gyro_integral, m.accelerometer_integral
    f = _f32
    body = _S_IMU.pack(t & 0xFFFFFFFF, (t >> 32) & 0xFFFF, t >> 48, f(m.integration_interval),
                       h[0], h[1], h[2], f(gi[0]), f(gi[1]), f(gi[2]), h[3], h[4], h[5], f(ai[0]), f(ai[1]), f(ai[2]))
    return body + _tail_f16(m.covariance, 36) if m.covariance else body


def decode_raw_imu(p: bytes) -> RawIMU | None:
    n = len(p) - 47
    if n < 0 or n & 1 or n > 72:
        return None
    v = _S_IMU_D.unpack_from(p)
    cov = _PE[n >> 1].unpack_from(p, 47) if n else ()
    return RawIMU(v[0] | (v[1] << 32) | (v[2] << 48), v[3], v[4:7], v[7:10], v[10:13], v[13:16], cov)


def encode_mag2(m: MagneticFieldStrength2) -> bytes:
    b = m.magnetic_field_ga
    h = _f16_list((b[0], b[1], b[2]))
    body = _S_MAG.pack(_sat_u(m.sensor_id, 8), h[0], h[1], h[2])
    return body + _tail_f16(m.magnetic_field_covariance, 9) if m.magnetic_field_covariance else body


def decode_mag2(p: bytes) -> MagneticFieldStrength2 | None:
    n = len(p) - 7
    if n < 0 or n & 1 or n > 18:
        return None
    v = _S_MAG_D.unpack_from(p)
    cov = _PE[n >> 1].unpack_from(p, 7) if n else ()
    return MagneticFieldStrength2(v[0], v[1:4], cov)


def encode_static_pressure(m: StaticPressure) -> bytes:
    return _S_SP.pack(_f32(m.static_pressure), f16_bits(m.static_pressure_variance))


def decode_static_pressure(p: bytes) -> StaticPressure | None:
    if len(p) != 6:
        return None
    v = _S_SP_D.unpack(p)
    return StaticPressure(v[0], v[1])


def encode_static_temperature(m: StaticTemperature) -> bytes:
    h = _f16_list((m.static_temperature, m.static_temperature_variance))
    return _S_ST.pack(h[0], h[1])


def decode_static_temperature(p: bytes) -> StaticTemperature | None:
    if len(p) != 4:
        return None
    v = _S_ST_D.unpack(p)
    return StaticTemperature(v[0], v[1])


def encode_node_status(m: NodeStatus) -> bytes:
    b = (_sat_u(m.health, 2) << 6) | (_sat_u(m.mode, 3) << 3) | _sat_u(m.sub_mode, 3)
    return _S_NS.pack(_sat_u(m.uptime_sec, 32), b, _sat_u(m.vendor_specific_status_code, 16))


def decode_node_status(p: bytes) -> NodeStatus | None:
    if len(p) != 7:
        return None
    up, b, vs = _S_NS.unpack(p)
    return NodeStatus(up, b >> 6, (b >> 3) & 7, b & 7, vs)


def encode_fix2(m: Fix2) -> bytes:
    t, g = _ts(m.timestamp), _ts(m.gnss_timestamp)
    out = [_S_TS2.pack(t & 0xFFFFFFFF, (t >> 32) & 0xFFFF, t >> 48, g & 0xFFFFFFFF, (g >> 32) & 0xFFFF, g >> 48),
           bytes((_sat_u(m.gnss_time_standard, 3) << 5, 0, _sat_u(m.num_leap_seconds, 8))),
           _pack_bits(((_sat_s(m.longitude_deg_1e8, 37), 37), (_sat_s(m.latitude_deg_1e8, 37), 37),
                       (_sat_s(m.height_ellipsoid_mm, 27), 27), (_sat_s(m.height_msl_mm, 27), 27)))]
    v = m.ned_velocity
    out.append(_S_3F.pack(_f32(v[0]), _f32(v[1]), _f32(v[2])))
    out.append(bytes(((_sat_u(m.sats_used, 6) << 2) | _sat_u(m.status, 2),)))
    cov = tuple(m.covariance)[:36]
    sub = _sat_u(m.sub_mode, 6)
    out.append(bytes(((_sat_u(m.mode, 4) << 4) | (sub >> 2), ((sub & 3) << 6) | len(cov))))
    if cov:
        out.append(_UH[len(cov)].pack(*_f16_list(cov)))
    out.append(struct.pack("<H", f16_bits(m.pdop)))
    for e in tuple(m.ecef_position_velocity)[:1]:     # tail array: no length prefix
        ev = e.velocity_xyz
        out.append(_S_3F.pack(_f32(ev[0]), _f32(ev[1]), _f32(ev[2])))
        ecov = tuple(e.covariance)[:36]
        pp = e.position_xyz_mm
        out.append(_pack_bits(((_sat_s(pp[0], 36), 36), (_sat_s(pp[1], 36), 36), (_sat_s(pp[2], 36), 36),
                               (0, 6), (len(ecov), 6))))
        if ecov:
            out.append(_UH[len(ecov)].pack(*_f16_list(ecov)))
    return b"".join(out)


def decode_fix2(p: bytes) -> Fix2 | None:
    if len(p) < 50:
        return None
    t0, t1, t2, g0, g1, g2 = _S_TS2.unpack_from(p)
    lon, lat, hel, hmsl = _unpack_bits(p[17:33], (37, 37, 27, 27))
    vel = _S_3F.unpack_from(p, 33)
    ss = p[45]
    b0, b1 = p[46], p[47]
    ncov = b1 & 0x3F
    if ncov > 36:
        return None
    off = 48 + 2 * ncov
    if len(p) < off + 2:
        return None
    cov = _PE[ncov].unpack_from(p, 48) if ncov else ()
    (pdop,) = _PE[1].unpack_from(p, off)
    off += 2
    ecef: tuple = ()
    rest = len(p) - off
    if rest:
        if rest < 27:
            return None
        ev = _S_3F.unpack_from(p, off)
        x, y, z, _void, m = _unpack_bits(p[off + 12:off + 27], (36, 36, 36, 6, 6))
        if m > 36 or rest != 27 + 2 * m:
            return None
        ecov = _PE[m].unpack_from(p, off + 27) if m else ()
        ecef = (ECEFPositionVelocity(ev, (_signed(x, 36), _signed(y, 36), _signed(z, 36)), ecov),)
    return Fix2(t0 | (t1 << 32) | (t2 << 48), g0 | (g1 << 32) | (g2 << 48), p[14] >> 5, p[16],
                _signed(lon, 37), _signed(lat, 37), _signed(hel, 27), _signed(hmsl, 27), vel,
                ss >> 2, ss & 3, b0 >> 4, ((b0 & 0xF) << 2) | (b1 >> 6), cov, pdop, ecef)


# ---------------- registry ----------------
@dataclass(frozen=True, slots=True)
class DataType:
    name: str
    dtid: int
    signature: int
    base_crc: int
    cls: type
    encode: object
    decode: object
    max_payload: int


def _base_crc(signature: int) -> int:
    return binascii.crc_hqx(signature.to_bytes(8, "little"), 0xFFFF)


def _dt(name, dtid, sig, cls, enc, dec, max_payload):
    return DataType(name, dtid, sig, _base_crc(sig), cls, enc, dec, max_payload)


TYPES: dict[int, DataType] = {d.dtid: d for d in (
    _dt("uavcan.equipment.ahrs.RawIMU", RAW_IMU_ID, 0x8280632C40E574B5, RawIMU, encode_raw_imu, decode_raw_imu, 119),
    _dt("uavcan.equipment.ahrs.MagneticFieldStrength2", MAG2_ID, 0xB6AC0C442430297E, MagneticFieldStrength2,
        encode_mag2, decode_mag2, 25),
    _dt("uavcan.equipment.air_data.StaticPressure", STATIC_PRESSURE_ID, 0xCDC7C43412BDC89A, StaticPressure,
        encode_static_pressure, decode_static_pressure, 6),
    _dt("uavcan.equipment.air_data.StaticTemperature", STATIC_TEMPERATURE_ID, 0x49272A6477D96271, StaticTemperature,
        encode_static_temperature, decode_static_temperature, 4),
    _dt("uavcan.equipment.gnss.Fix2", FIX2_ID, 0xCA41E7000F37435F, Fix2, encode_fix2, decode_fix2, 221),
    _dt("uavcan.protocol.NodeStatus", NODE_STATUS_ID, 0x0F0868D0C1A7C6F1, NodeStatus, encode_node_status,
        decode_node_status, 7),
)}
TYPES_BY_CLASS: dict[type, DataType] = {d.cls: d for d in TYPES.values()}


def encode_payload(msg) -> tuple[int, bytes]:
    """(data type id, payload bytes) of one message object."""
    dt = TYPES_BY_CLASS[type(msg)]
    return dt.dtid, dt.encode(msg)


def decode_payload(dtid: int, payload: bytes):
    """The message object, or None if the type is unknown or the payload does not decode. Never raises."""
    dt = TYPES.get(dtid)
    if dt is None:
        return None
    try:
        return dt.decode(payload)
    except (struct.error, ValueError, IndexError):    # defensive: the decoders check lengths first
        return None


# ---------------- transfers and frames ----------------
def make_can_id(priority: int, dtid: int, source_node_id: int) -> int:
    if not (0 <= priority <= 31 and 0 <= dtid <= 0xFFFF and 1 <= source_node_id <= 127):
        raise ValueError(f"DroneCAN: bad CAN id fields priority={priority} dtid={dtid} node={source_node_id}")
    return (priority << 24) | (dtid << 8) | source_node_id


def parse_can_id(can_id: int) -> tuple[int, int, int, bool]:
    """(priority, data type id, source node id, service frame) of a 29-bit identifier."""
    return (can_id >> 24) & 0x1F, (can_id >> 8) & 0xFFFF, can_id & 0x7F, bool(can_id & 0x80)


def transfer_crc(payload: bytes, base_crc: int) -> int:
    return binascii.crc_hqx(payload, base_crc)


_TAIL = [bytes((i,)) for i in range(256)]
_TAILS_CACHE: dict[tuple[int, int], list[bytes]] = {}


def _tails(nframes: int, tid: int) -> list[bytes]:
    key = (nframes, tid)
    t = _TAILS_CACHE.get(key)
    if t is None:
        t = [_TAIL[(0x80 if i == 0 else 0) | (0x40 if i == nframes - 1 else 0) | (0x20 if i & 1 else 0) | tid]
             for i in range(nframes)]
        _TAILS_CACHE[key] = t
    return t


def encode_transfer(payload: bytes, base_crc: int, transfer_id: int) -> list[bytes]:
    """The data bytes of each CAN frame of one transfer (tail byte included)."""
    tid = transfer_id & 0x1F
    if len(payload) <= 7:
        return [payload + _TAIL[0xC0 | tid]]
    crc = binascii.crc_hqx(payload, base_crc)
    buf = bytes((crc & 0xFF, crc >> 8)) + payload
    n = (len(buf) + 6) // 7
    tails = _tails(n, tid)
    return [buf[7 * i:7 * i + 7] + tails[i] for i in range(n)]


def encode_frames(msg, source_node_id: int, transfer_id: int, priority: int) -> list[tuple[int, bytes]]:
    """``(can_id, data)`` frames of one message object."""
    dt = TYPES_BY_CLASS[type(msg)]
    can_id = make_can_id(priority, dt.dtid, source_node_id)
    return [(can_id, d) for d in encode_transfer(dt.encode(msg), dt.base_crc, transfer_id)]


RX_ERRORS = ("crc", "toggle", "missing", "duplicate", "malformed", "unknown", "unsupported")


class _Session:
    __slots__ = ("active", "tid", "toggle", "buf", "crc", "last", "t_start", "done_tid", "t_done", "skip_tid",
                 "prio", "dt", "size")

    def __init__(self):
        self.active = False
        self.tid = -1
        self.toggle = 0
        self.buf: list = []
        self.crc = 0
        self.last = b""
        self.t_start = 0
        self.done_tid = -1
        self.t_done = 0
        self.skip_tid = -1
        self.prio = 0
        self.dt = None
        self.size = 0


class TransferReceiver:
    """Reassembles transfers from frames (see the module docstring for the rules and counters).

    ``feed(t_us, can_id, data)`` returns ``(dtid, source_node_id, priority, payload)`` when a transfer
    completes, else None. ``errors`` counts every rejection by kind; ``rejected`` is their sum. It never raises
    on any frame content (a ``can_id`` beyond 29 bits is ``malformed``, not masked). ``tid_timeout_us`` bounds
    how long a completed transfer ID blocks a repeat, and how long a transfer may stay incomplete (libcanard
    uses 2 s)."""

    def __init__(self, tid_timeout_us: int = 2_000_000, types: dict | None = None):
        self.tid_timeout_us = int(tid_timeout_us)
        self.types = TYPES if types is None else types
        self._sessions: dict[int, _Session] = {}
        self.errors = dict.fromkeys(RX_ERRORS, 0)
        self.rejected = 0
        self.frames = 0
        self.transfers = 0

    def _err(self, kind: str) -> None:
        self.errors[kind] += 1
        self.rejected += 1

    def _abort(self, s: _Session, kind: str, tid: int) -> None:
        self.errors[kind] += 1
        self.rejected += 1
        s.active = False
        s.buf = []
        s.skip_tid = tid

    def feed(self, t_us: int, can_id: int, data: bytes):
        self.frames += 1
        n = len(data)
        if 0 < n <= 8:
            tail = data[-1]
            s = self._sessions.get(can_id & 0xFFFFFF)
            # fast path: the expected continuation frame of a transfer in progress
            if (s is not None and s.active and not tail & 0x80 and (tail & 0x3F) == (s.toggle | s.tid)
                    and t_us - s.t_start <= self.tid_timeout_us and not can_id & 0xE0000000):
                s.size += n - 1
                dt = s.dt
                if s.size <= dt.max_payload:
                    s.buf.append(data[:-1])
                    s.last = data
                    s.toggle ^= 0x20
                    if not tail & 0x40:
                        return None
                    payload = b"".join(s.buf)
                    s.active = False
                    s.buf = []
                    if binascii.crc_hqx(payload, dt.base_crc) != s.crc:
                        self._abort(s, "crc", s.tid)
                        return None
                    s.done_tid = s.tid
                    s.t_done = t_us
                    self.transfers += 1
                    return dt.dtid, can_id & 0x7F, s.prio, payload
        return self._feed(t_us, can_id, data)

    def _feed(self, t_us: int, can_id: int, data: bytes):
        n = len(data)
        if n == 0 or n > 8:
            self._err("malformed")
            return None
        if can_id >> 29:                          # not a 29-bit identifier (SocketCAN's RTR/ERR flag bits)
            self._err("malformed")
            return None
        if can_id & 0x80 or not (can_id & 0x7F):
            self._err("unsupported")
            return None
        tail = data[-1]
        tid = tail & 0x1F
        key = can_id & 0xFFFFFF
        s = self._sessions.get(key)
        if s is None:
            dt = self.types.get(key >> 8)
            if dt is None:
                self._err("unknown")
                return None
            s = self._sessions[key] = _Session()
            s.dt = dt
        dt = s.dt
        if tail & 0x80:                                          # start of transfer
            if s.active:
                if data == s.last and tid == s.tid:              # the start frame again
                    self._err("duplicate")
                    return None
                self._err("missing")                             # the previous transfer lost its end
                s.active = False
                s.buf = []
            if tail & 0x20:
                self._abort(s, "toggle", tid)
                return None
            if tid == s.done_tid and t_us - s.t_done < self.tid_timeout_us:
                self._err("duplicate")                           # a transfer repeated
                s.skip_tid = tid
                return None
            s.skip_tid = -1
            if tail & 0x40:                                      # single frame
                s.done_tid = tid
                s.t_done = t_us
                self.transfers += 1
                return dt.dtid, can_id & 0x7F, can_id >> 24, data[:-1]
            if n < 3:
                self._abort(s, "malformed", tid)
                return None
            s.active = True
            s.tid = tid
            s.toggle = 0x20
            s.crc = data[0] | (data[1] << 8)
            s.buf = [data[2:-1]]
            s.size = n - 3
            s.last = data
            s.t_start = t_us
            s.prio = can_id >> 24
            return None
        # continuation frame
        if not s.active or t_us - s.t_start > self.tid_timeout_us:
            if s.active:                                         # stale: its end never came
                s.active = False
                s.buf = []
                self._err("missing")
                s.skip_tid = tid
                return None
            if tid == s.skip_tid:
                return None                                      # rest of a transfer already counted
            if tid == s.done_tid and data == s.last:
                self._err("duplicate")                           # the last frame again
                return None
            self._err("missing")                                 # its start was missed
            s.skip_tid = tid
            return None
        if tid != s.tid:
            self._abort(s, "missing", tid)
            return None
        if (tail & 0x20) != s.toggle:
            if data == s.last:
                self._err("duplicate")
                return None
            self._abort(s, "toggle", tid)
            return None
        s.size += n - 1
        if s.size > dt.max_payload:
            self._abort(s, "malformed", tid)
            return None
        s.buf.append(data[:-1])
        s.last = data
        s.toggle ^= 0x20
        if not tail & 0x40:
            return None
        payload = b"".join(s.buf)
        s.active = False
        s.buf = []
        if binascii.crc_hqx(payload, dt.base_crc) != s.crc:
            self._abort(s, "crc", tid)
            return None
        s.done_tid = tid
        s.t_done = t_us
        self.transfers += 1
        return dt.dtid, can_id & 0x7F, s.prio, payload
