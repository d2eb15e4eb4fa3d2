"""HIL link: every sensor over MAVLink 2 ``HIL_SENSOR`` and ``HIL_GPS``, PX4 SITL style, in simulation time.

Same interface as ``DirectLink`` / ``DroneCanLink``: ``send(t_send_us, msg)`` takes an ``ImuSample``,
``MagSample``, ``BaroSample`` or ``GnssFix`` at the time it leaves the simulator; ``receive(t_now_us)``
returns the samples decoded by then, in arrival order. ``port("imu")`` and ``port("sensors")`` (mag, baro,
GNSS) split the stream for the firmware's two tasks.

Encoding (pymavlink, ``common`` dialect, MAVLink 2, source system 1 / component ``SIM_COMPONENT_ID``)
    * ``HIL_SENSOR`` carries one IMU sample and, when one was sampled at the same time, the magnetometer
      and barometer samples. ``time_usec`` is the **sample time** (``msg.t_us``, so a timestamp fault
      travels with it); ``fields_updated`` says what is new: bits 0-5 accel and gyro, 6-8 mag, 9
      ``abs_pressure`` and 12 ``temperature``. A mag or baro sample whose time matches no IMU sample goes in
      a ``HIL_SENSOR`` of its own with only its bits set. Units as the message defines them: m/s², rad/s,
      gauss, hPa (pressure travels as float32 hPa: ~6 mPa resolution), °C; body FRD.
    * ``HIL_GPS`` per fix, ``time_usec`` = the fix's sample time: lat/lon in 1e-7°, ``alt`` in mm (we carry
      the ellipsoid height; the plant has no geoid), ``eph``/``epv`` read as accuracies in cm (as PX4's
      simulator interface reads them; 65535 = unknown), velocities in cm/s, ``cog`` in cdeg. HIL_GPS has no
      speed accuracy: the receiver side uses ``gnss_speed_acc_mps`` (the receiver's nominal figure).
    * A finite float beyond float32's range travels as ±inf (C-cast semantics), NaN as NaN: a faulty sensor
      must reach the firmware, not crash the encoder.

Channel
    Each encoded message goes through a seeded ``links.channel.Channel`` (latency, jitter, loss, bit errors,
    reordering, bandwidth). Default: none of them (PX4's SITL link is a loopback TCP socket). Bit errors are
    caught by the MAVLink CRC (X.25 with CRC-extra).

Decoding
    One pymavlink ``MAVLink`` parser instance (``robust_parsing``), fed the bytes of every message in
    arrival order as one **byte stream** (as a serial HIL link would be): a frame with a bad CRC, length or
    prefix comes back as ``MAVLink_bad_data`` and is counted in ``rejected``; a corrupted length byte can
    also swallow the next frame until the parser resynchronises, which is what a real stream does.

Time order
    Messages are transmitted through the channel in order of send time (FIFO and bandwidth need that),
    so ``send`` only queues: frames are built and transmitted by ``flush(t)`` (the composer calls it after
    sending a block of samples up to ``t``) or when ``receive`` reaches their send time. The composer sends
    a whole block of samples ahead of the ticks, so every sample of a tick is queued before it is flushed.
    Everything runs on the simulation clock: same seed, same calls, same bytes and arrivals.

``stats`` (report.json ``links``): ``sent`` messages, ``delivered`` messages decoded, ``dropped`` (channel
loss), ``corrupted`` (frames with flipped bits), ``rejected`` (parser bad data, frames of other types, and
HIL_SENSOR / HIL_GPS frames with a good CRC but a payload length beyond the message or an unknown incompat
flag: pymavlink would accept those, ``links.mavlink_frame``; and a ``time_usec`` beyond int64 µs, which no
sample time can be; ``summary()["refused"]`` counts them by rule),
``retransmitted`` (0: no retransmission on this link), ``late`` (arrived after ``deadline_us``); ``samples``
counts samples per kind.

Imports: stdlib, numpy, pymavlink and ``links`` only.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from .channel import Channel, ChannelConfig
from .mavlink_fast import FrameEncoder, x25_crc
from .mavlink_frame import BAD_INCOMPAT, BAD_LENGTH, frame_error
from .messages import BaroSample, GnssFix, ImuSample, MagSample
from .ports import SharedLink

__all__ = ["HilLink", "SIM_SYSTEM_ID", "SIM_COMPONENT_ID", "IMU_BITS", "MAG_BITS", "BARO_BITS", "TEMP_BIT"]

SIM_SYSTEM_ID = 1
SIM_COMPONENT_ID = 51            # an arbitrary non-autopilot component id for the simulator side
IMU_BITS = 0x3F                  # HIL_SENSOR_UPDATED_{X,Y,Z}ACC | {X,Y,Z}GYRO
MAG_BITS = 0x1C0                 # HIL_SENSOR_UPDATED_{X,Y,Z}MAG
BARO_BITS = mavlink2.HIL_SENSOR_UPDATED_ABS_PRESSURE
TEMP_BIT = mavlink2.HIL_SENSOR_UPDATED_TEMPERATURE
_KINDS = ("imu", "mag", "baro", "gnss")
_ORDER = {ImuSample: 0, MagSample: 1, BaroSample: 2, GnssFix: 3}
_NAN = float("nan")
_F32_MAX = 3.4028234663852886e38
_NEVER = 1 << 62
_T_MAX = (1 << 63) - 1           # time_usec is uint64 on the wire; our times are int64 µs
BAD_TIME = "bad_time"
_STAT_KEYS = ("sent", "delivered", "dropped", "corrupted", "rejected", "retransmitted", "late")
_HIL_SENSOR_ID = mavlink2.MAVLINK_MSG_ID_HIL_SENSOR
_HIL_GPS_ID = mavlink2.MAVLINK_MSG_ID_HIL_GPS
_SensorMsg = mavlink2.MAVLink_hil_sensor_message
_GpsMsg = mavlink2.MAVLink_hil_gps_message
_ENC = {_HIL_SENSOR_ID: FrameEncoder(_SensorMsg), _HIL_GPS_ID: FrameEncoder(_GpsMsg)}
# fast decode: (payload Struct, its size, CRC extra) of the two message types this link reads
_DEC = {c.id: (c.unpacker, c.unpacker.size, c.crc_extra) for c in (_SensorMsg, _GpsMsg)}


def _first(e):
    return e[0]


def _floats3(v) -> list[float]:
    """A 3-vector as Python floats (``tolist`` for float64 arrays: one C call, not three conversions)."""
    if type(v) is np.ndarray and v.dtype == np.float64:
        return v.tolist()
    return [float(x) for x in v]


def _sat(x: float) -> float:
    x = float(x)
    if math.isfinite(x) and abs(x) > _F32_MAX:
        return math.copysign(math.inf, x)
    return x


def _clip_int(x: float, lo: int, hi: int, bad: int) -> int:
    return min(max(int(round(x)), lo), hi) if math.isfinite(x) else bad


class HilLink(SharedLink):
    def __init__(self, name: str = "hil", rng: np.random.Generator | None = None, *,
                 channel: ChannelConfig | None = None, gnss_speed_acc_mps: float = 0.3,
                 deadline_us: int | None = None, system_id: int = SIM_SYSTEM_ID,
                 component_id: int = SIM_COMPONENT_ID):
        if not (gnss_speed_acc_mps >= 0.0 and math.isfinite(gnss_speed_acc_mps)):
            raise ValueError(f"link {name}: gnss_speed_acc_mps must be finite and >= 0")
        self.name = name
        self.channel = Channel(channel if channel is not None else ChannelConfig(),
                               rng if rng is not None else np.random.default_rng(0))
        self.gnss_speed_acc_mps = float(gnss_speed_acc_mps)
        self.deadline_us = deadline_us
        self._enc = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._dec = mavlink2.MAVLink(None)
        self._dec.robust_parsing = True
        self._pending: list = []          # (t_send, order, seq, msg): waiting for the clock
        self._arrivals: list = []         # (t_arrival, seq, bytes, t_send)
        self._rx_imu: list = []           # (order, sample, t_arrival) decoded, not yet taken, per port
        self._rx_other: list = []
        self._rx_n = 0
        self.last_arrival_us: list[int] = []
        self._seq = 0
        self._next_send = _NEVER
        self._last_temp_c = _NAN
        self.stats = dict.fromkeys(_STAT_KEYS, 0)
        self.samples = {k: {"sent": 0, "delivered": 0} for k in _KINDS}
        self.messages = {"HIL_SENSOR": 0, "HIL_GPS": 0}
        self.bytes_sent = 0
        self.on_other = None              # callable(msg) -> bool: takes a valid frame of another type (hil_tcp)
        # good CRC, broken frame rule, or a time beyond int64 µs (counted in ``rejected`` too)
        self.refused = {BAD_LENGTH: 0, BAD_INCOMPAT: 0, BAD_TIME: 0}

    # ---------------- interface ----------------
    def send(self, t_send_us: int, msg) -> None:
        order = _ORDER.get(type(msg))
        if order is None:
            raise TypeError(f"link {self.name}: cannot carry {type(msg).__name__}")
        t = int(t_send_us)
        self._seq += 1
        heapq.heappush(self._pending, (t, order, self._seq, msg))
        if t < self._next_send:
            self._next_send = t
        self.samples[_KINDS[order]]["sent"] += 1

    def receive(self, t_now_us: int) -> list:
        """Every sample decoded by ``t_now_us``, all kinds, in arrival order."""
        self._advance(int(t_now_us))
        ready = sorted(self._rx_imu + self._rx_other, key=_first)
        self._rx_imu, self._rx_other = [], []
        self.last_arrival_us = [e[2] for e in ready]
        return [e[1] for e in ready]

    def feed(self, t_arrival_us: int, data: bytes) -> None:
        """Raw bytes received at ``t_arrival_us`` (from an external simulator, or a test); parsed in arrival
        order by the next ``receive`` at or after that time, like the link's own frames."""
        self._seq += 1
        heapq.heappush(self._arrivals, (int(t_arrival_us), self._seq, bytes(data)))

    def flush(self, t_until_us: int) -> None:
        """Encode and transmit every queued sample sent up to ``t_until_us`` (``receive`` does it too)."""
        if int(t_until_us) >= self._next_send:
            self._flush(int(t_until_us))

    def pending(self) -> int:
        return len(self._pending) + len(self._arrivals)

    def summary(self) -> dict:
        return {"stats": dict(self.stats), "samples": {k: dict(v) for k, v in self.samples.items()},
                "messages": dict(self.messages), "bytes": self.bytes_sent,
                "parser_errors": self._dec.total_receive_errors, "refused": dict(self.refused),
                "channel": dict(self.channel.stats)}

    # ---------------- sending side ----------------
    def _flush(self, t_now: int) -> None:
        """Build and transmit every frame whose send time has come, in send-time order."""
        p = self._pending
        while p and p[0][0] <= t_now:
            t = p[0][0]
            group = []
            while p and p[0][0] == t:
                group.append(heapq.heappop(p)[3])
            self._frames_at(t, group)
        self._next_send = p[0][0] if p else _NEVER

    def _frames_at(self, t: int, group: list) -> None:
        imu = None
        rest = []
        for m in group:
            if imu is None and type(m) is ImuSample:
                imu = m
            else:
                rest.append(m)
        if imu is not None:
            mag = baro = None
            extra = []
            for m in rest:
                k = type(m)
                if k is MagSample and mag is None and m.t_us == imu.t_us:
                    mag = m
                elif k is BaroSample and baro is None and m.t_us == imu.t_us:
                    baro = m
                else:
                    extra.append(m)
            self._transmit(t, self._pack_sensor(imu.t_us, imu, mag, baro))
            rest = extra
        for m in rest:
            k = type(m)
            if k is GnssFix:
                self._transmit(t, self._pack_gps(m))
            elif k is MagSample:
                self._transmit(t, self._pack_sensor(m.t_us, None, m, None))
            elif k is BaroSample:
                self._transmit(t, self._pack_sensor(m.t_us, None, None, m))
            else:                                    # a second IMU sample with the same send time
                self._transmit(t, self._pack_sensor(m.t_us, m, None, None))

    def _pack(self, msg_id: int, values: tuple, make_msg) -> bytes:
        """One frame from wire-order ``values`` (links/mavlink_fast.py: pymavlink's bytes); a finite float
        beyond float32 goes through pymavlink's message object instead, sent as ±inf."""
        enc = self._enc
        buf = _ENC[msg_id].pack(enc.seq, enc.srcSystem, enc.srcComponent, values)
        if buf is None:
            msg = make_msg()
            for name, ftype in zip(msg.fieldnames, msg.fieldtypes, strict=True):
                if ftype == "float":
                    setattr(msg, name, _sat(getattr(msg, name)))
            buf = msg.pack(enc)
        enc.seq = (enc.seq + 1) & 0xFF
        return buf

    def _pack_sensor(self, t_us: int, imu, mag, baro) -> bytes:
        bits = 0
        if imu is not None:
            ax, ay, az = _floats3(imu.accel_b_mps2)
            gx, gy, gz = _floats3(imu.gyro_b_rps)
            bits |= IMU_BITS
        else:
            ax = ay = az = gx = gy = gz = 0.0
        if mag is not None:
            mx, my, mz = (float(v) for v in mag.m_b_gauss)
            bits |= MAG_BITS
        else:
            mx = my = mz = 0.0
        tc = 0.0
        if baro is not None:
            p_hpa = float(baro.pressure_pa) * 0.01
            bits |= BARO_BITS
            t_c = float(baro.temperature_c)
            if math.isfinite(t_c):
                tc = t_c
                bits |= TEMP_BIT
        else:
            p_hpa = 0.0
        self.messages["HIL_SENSOR"] += 1
        vals = (max(int(t_us), 0), ax, ay, az, gx, gy, gz, mx, my, mz, p_hpa, 0.0, 0.0, tc, bits, 0)
        return self._pack(_HIL_SENSOR_ID, vals, lambda: _SensorMsg(*vals))

    def _pack_gps(self, f: GnssFix) -> bytes:
        t = max(int(f.t_us), 0)
        ok = math.isfinite(f.lat_deg) and math.isfinite(f.lon_deg) and math.isfinite(f.alt_m)
        fix_type = min(max(int(f.fix_type), 0), 255) if ok else 0
        lat = _clip_int(f.lat_deg * 1e7, -900_000_000, 900_000_000, 0) if ok else 0
        lon = _clip_int(f.lon_deg * 1e7, -1_800_000_000, 1_800_000_000, 0) if ok else 0
        alt = _clip_int(f.alt_m * 1000.0, -(2**31), 2**31 - 1, 0) if ok else 0
        eph = _clip_int(f.h_acc_m * 100.0, 0, 65534, 65535)
        epv = _clip_int(f.v_acc_m * 100.0, 0, 65534, 65535)
        vn, ve, vd = (float(x) for x in f.v_ned_mps)
        cvn = _clip_int(vn * 100.0, -32767, 32767, 0)
        cve = _clip_int(ve * 100.0, -32767, 32767, 0)
        cvd = _clip_int(vd * 100.0, -32767, 32767, 0)
        speed = math.hypot(vn, ve)
        vel = _clip_int(speed * 100.0, 0, 65534, 65535)
        cog = _clip_int(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0, 0, 35999, 65535) \
            if math.isfinite(speed) and speed > 0.0 else 65535
        sats = min(max(int(f.num_sats), 0), 254)
        self.messages["HIL_GPS"] += 1
        # wire order: time_usec lat lon alt eph epv vel vn ve vd cog fix_type satellites_visible id yaw
        return self._pack(_HIL_GPS_ID, (t, lat, lon, alt, eph, epv, vel, cvn, cve, cvd, cog, fix_type, sats, 0, 0),
                          lambda: _GpsMsg(t, fix_type, lat, lon, alt, eph, epv, vel, cvn, cve, cvd, cog, sats, 0, 0))

    def _transmit(self, t: int, buf: bytes) -> None:
        st = self.stats
        st["sent"] += 1
        self.bytes_sent += len(buf)
        tr = self.channel.transmit(t, buf)
        if tr.lost:
            st["dropped"] += 1
            return
        if tr.flipped_bits:
            st["corrupted"] += 1
        self._seq += 1
        t_arr = tr.t_arrival_us
        if self.deadline_us is not None and t_arr - t > self.deadline_us:
            st["late"] += 1
        heapq.heappush(self._arrivals, (t_arr, self._seq, tr.data))

    # ---------------- receiving side ----------------
    def _advance(self, t_now: int) -> None:
        if t_now >= self._next_send:
            self._flush(t_now)
        arr = self._arrivals
        if not arr or arr[0][0] > t_now:
            return
        dec = self._dec
        parse = dec.parse_char
        on_message = self._on_message
        on_sensor, on_gps = self._on_sensor, self._on_gps
        while arr and arr[0][0] <= t_now:
            t_arr, _seq, data = heapq.heappop(arr)
            n = len(data)
            if not dec.buf and n >= 12 and data[0] == 0xFD and data[2] == 0 and n == data[1] + 12:
                # Fast path, same result: the parser holds nothing and this message is exactly one unsigned
                # MAVLink 2 frame by its own header, so parse_char would cut out these very bytes and call
                # decode (CRC with CRC-extra, zero-padded unpack) on them. For HIL_SENSOR / HIL_GPS with a
                # good CRC that is done here, in wire order; anything else goes through pymavlink's decode.
                dec.total_bytes_received += n
                mid = data[7] | (data[8] << 8) | (data[9] << 16)
                spec = _DEC.get(mid)
                if spec is not None and (data[-2] | (data[-1] << 8)) == x25_crc(data[1:-2], spec[2]):
                    st, size, _ = spec
                    if not 1 <= data[1] <= size:       # a length pymavlink would pad or cut: refused
                        self._refuse(BAD_LENGTH)
                        continue
                    payload = data[10:-2]
                    if len(payload) < size:
                        payload = payload + bytes(size - len(payload))
                    dec.total_packets_received += 1
                    vals = st.unpack(payload)
                    if mid == _HIL_SENSOR_ID:
                        on_sensor(vals, t_arr)
                    else:
                        on_gps(vals, t_arr)
                    continue
                try:
                    m = dec.decode(bytearray(data))
                except mavlink2.MAVError:
                    dec.total_receive_errors += 1
                    self.stats["rejected"] += 1
                    continue
                dec.total_packets_received += 1
                on_message(m, t_arr)
                continue
            # parse_buffer's loop, minus its last empty call when the parser has nothing left buffered
            m = parse(data)
            while m is not None:
                on_message(m, t_arr)
                if not dec.buf:
                    break
                m = parse(b"")

    def _on_message(self, m, t_arr: int) -> None:
        """A message from pymavlink's parser: HIL_SENSOR / HIL_GPS go on as wire-order field tuples."""
        mid = m.get_msgId()
        if mid in _DEC:
            rule = frame_error(m.get_msgbuf())
            if rule is not None:
                self._refuse(rule)
                return
        if mid == _HIL_SENSOR_ID:
            self._on_sensor(tuple(getattr(m, k) for k in _SensorMsg.ordered_fieldnames), t_arr)
        elif mid == _HIL_GPS_ID:
            self._on_gps(tuple(getattr(m, k) for k in _GpsMsg.ordered_fieldnames), t_arr)
        else:            # MAVLink_bad_data, or a valid frame of another type: not ours to use
            if self.on_other is not None and self.on_other(m):
                return
            self.stats["rejected"] += 1

    def _refuse(self, rule: str) -> None:
        """A HIL_SENSOR / HIL_GPS frame with a good CRC that breaks a frame rule (``links.mavlink_frame``)."""
        self.stats["rejected"] += 1
        self.refused[rule] += 1

    def _on_sensor(self, v: tuple, t_arr: int) -> None:
        """HIL_SENSOR fields in wire order: time_usec, acc xyz, gyro xyz, mag xyz, abs_pressure,
        diff_pressure, pressure_alt, temperature, fields_updated, id."""
        t = v[0]
        if t > _T_MAX:
            self._refuse(BAD_TIME)
            return
        self.stats["delivered"] += 1
        bits = v[14]
        self._rx_n += 1
        n = self._rx_n
        if bits & TEMP_BIT:
            self._last_temp_c = v[13]
        samples = self.samples
        if bits & IMU_BITS == IMU_BITS:
            self._rx_imu.append((n, ImuSample(t, np.array(v[4:7]), np.array(v[1:4]), True), t_arr))
            samples["imu"]["delivered"] += 1
        other = self._rx_other
        if bits & MAG_BITS == MAG_BITS:
            other.append((n, MagSample(t, np.array(v[7:10]), True), t_arr))
            samples["mag"]["delivered"] += 1
        if bits & BARO_BITS:
            other.append((n, BaroSample(t, v[10] * 100.0, self._last_temp_c, True), t_arr))
            samples["baro"]["delivered"] += 1

    def _on_gps(self, v: tuple, t_arr: int) -> None:
        """HIL_GPS fields in wire order: time_usec, lat, lon, alt, eph, epv, vel, vn, ve, vd, cog, fix_type,
        satellites_visible, id, yaw."""
        if v[0] > _T_MAX:
            self._refuse(BAD_TIME)
            return
        self.stats["delivered"] += 1
        self._rx_n += 1
        h = v[4] * 0.01 if v[4] != 65535 else _NAN
        vv = v[5] * 0.01 if v[5] != 65535 else _NAN
        fix = GnssFix(v[0], v[1] * 1e-7, v[2] * 1e-7, v[3] * 1e-3, np.array((v[7] * 0.01, v[8] * 0.01, v[9] * 0.01)),
                      v[11], v[12], h, vv, self.gnss_speed_acc_mps, True)
        self._rx_other.append((self._rx_n, fix, t_arr))
        self.samples["gnss"]["delivered"] += 1

    def _take(self, t_now_us: int, imu: bool) -> tuple[list, list]:
        self._advance(int(t_now_us))
        if imu:
            mine = self._rx_imu
            if not mine:
                return [], []
            self._rx_imu = []
        else:
            mine = self._rx_other
            if not mine:
                return [], []
            self._rx_other = []
        if len(mine) == 1:
            e = mine[0]
            return [e[1]], [e[2]]
        return [e[1] for e in mine], [e[2] for e in mine]
