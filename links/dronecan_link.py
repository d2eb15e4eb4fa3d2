"""DroneCAN link: sensor messages over a simulated classic CAN bus, same interface as ``DirectLink``.

``send(t_send_us, msg)`` encodes an :class:`~links.messages.ImuSample`, ``MagSample``, ``BaroSample`` or
``GnssFix`` into DroneCAN transfers (our codec, ``links.dronecan_codec``), queues their frames at the sending
node of a :class:`~links.can_bus.CanBus`; ``receive(t_now_us)`` runs the bus to ``t_now_us``, reassembles and
decodes what arrived and returns the message objects whose arrival time has come, in arrival order
(their arrival times are left in ``last_arrival_us`` for latency profiling).
Everything runs on the simulation clock; no ``dronecan`` node, no thread, no wall clock. Sends may come ahead
of time and in any order (``hil/run.py`` sends a block of samples sensor by sensor): the bus decides
arbitration and queue overflow only when ``receive`` moves time past them, so by ``receive(t)`` every message
with a send time before ``t`` must have been sent.

Mapping (sensor message → DSDL):

* ``ImuSample`` → ``uavcan.equipment.ahrs.RawIMU``: ``timestamp = t_us`` (sample time), ``integration_interval``
  = ``imu_interval_us``, ``*_latest`` = the sample (float16), ``*_integral`` = sample × interval (float32),
  empty covariance (7 frames). Decoded: ``integral / interval`` (float32 precision) when the interval is > 0,
  else the float16 ``*_latest`` (``imu_decode="latest"`` forces the float16 values). ``stamped = True``.
* ``MagSample`` → ``ahrs.MagneticFieldStrength2`` (float16 gauss, 1 frame). No timestamp on the wire: decoded
  with ``stamped = False`` and ``t_us`` = arrival time; the driver restamps it (arrival − nominal latency).
* ``BaroSample`` → ``air_data.StaticPressure`` (Pa, float32) and ``air_data.StaticTemperature`` (K, float16),
  one frame each (the pressure, with the lower data type id, also wins arbitration). As in ArduPilot's
  ``AP_Baro_DroneCAN``, a ``BaroSample`` is produced when a pressure arrives, with the last temperature
  received (so one sample old; NaN before the first), ``stamped = False``.
* ``GnssFix`` → ``gnss.Fix2``: ``timestamp = t_us`` (the sample time, as on a GlobalTimeSync'd bus),
  ``gnss_timestamp`` = 0 (unknown), lat/lon ×1e8, ``height_ellipsoid_mm`` = ``height_msl_mm`` = alt (no geoid
  model here), ``sats_used``, status/mode from ``fix_type`` (0,1 → no fix; 2 → 2-D; 3 → 3-D single; 4 → DGPS;
  5 → RTK float; 6 → RTK fixed), covariance of 6 (ArduPilot's convention: h², h², v², s², s², s²), ``pdop`` 0
  (not modelled): 10 frames. A non-finite position is sent as "no fix". Decoded ``stamped = True`` (unless the
  timestamp is 0 = unknown).
* ``protocol.NodeStatus`` is broadcast at 1 Hz (``node_status_period_us``) by every node that has sent something;
  the receiving side keeps ``nodes[node_id] = (t_us, NodeStatus)`` and does not return it.
* A decoded RawIMU or Fix2 whose timestamp is 0 ("unknown" in DSDL) gets ``stamped = False``.

Channel (``links.channel``), as it applies to CAN:

* ``ber``: bit errors on the wire: the bus counts an error frame and retransmits (``corrupted``,
  ``retransmitted``); the decoder never sees a corrupted frame (CRC-15 catches it).
* ``loss`` / bursts: frames missed by the receiving controller (RX FIFO overrun, EMI): per frame, so a
  7-frame transfer is lost with 1-(1-p)^7, and the decoder counts the broken transfers (``rejected``).
* ``latency_us`` + jitter, reordering: the receiving driver's delay, per delivered message.
* ``bandwidth_bps`` must be 0: the bus bitrate is the bandwidth.

Statistics: ``stats`` has DirectLink's keys: ``sent``; ``delivered``; ``dropped`` (never delivered and no longer
in flight: TX queue overflow, TX timeout, lost or rejected frames); ``corrupted`` (frames hit by bit errors);
``rejected`` (transfers and frames rejected by the decoder, ``rx.errors`` has the reasons); ``retransmitted``;
``late`` (delivered more than ``deadline_us`` after being sent). ``port(kind)`` views have the same keys for
one message kind; ``bus.summary()`` has the bus counters and load.

Ports: ``link.port("mag")`` is a link object of its own (``send``/``receive``/``stats``/``name``) for one kind of
message on the shared bus, so each firmware driver can poll its own sensor (``hil/run.py`` keeps one link per
sensor). Calling both ``link.receive`` and port ``receive`` would split the messages between them.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from links import dronecan_codec as dc
from links.can_bus import CanBus, to_can_message
from links.channel import Channel, ChannelConfig
from links.messages import BaroSample, GnssFix, ImuSample, MagSample

__all__ = ["DroneCanLink", "KINDS", "DEFAULT_NODES", "DEFAULT_PRIORITIES"]

KINDS = ("imu", "mag", "baro", "gnss")
_KIND_OF = {ImuSample: "imu", MagSample: "mag", BaroSample: "baro", GnssFix: "gnss"}
DEFAULT_NODES = {"imu": 20, "mag": 21, "baro": 21, "gnss": 21}      # an IMU node and a GNSS/compass/baro module
# UAVCAN v0 priorities: 0 highest, 8 high, 16 medium (default), 24 low, 31 lowest
DEFAULT_PRIORITIES = {dc.RAW_IMU_ID: 8, dc.MAG2_ID: 16, dc.STATIC_PRESSURE_ID: 16, dc.STATIC_TEMPERATURE_ID: 16,
                      dc.FIX2_ID: 16, dc.NODE_STATUS_ID: 24}
_STAT_KEYS = ("sent", "delivered", "dropped", "corrupted", "rejected", "retransmitted", "late")
_KELVIN = 273.15
_NAN = float("nan")
_NEVER = 1 << 62
_EMPTY: list = []     # returned (never mutated) by the receives that find nothing
_FIX_STATUS = {0: (0, 0, 0), 1: (0, 0, 0), 2: (2, 0, 0), 3: (3, 0, 0), 4: (3, 1, 0), 5: (3, 2, 0), 6: (3, 2, 1)}


class _Ticket:
    """Book-keeping of one sent message (simulation metadata; never part of what is decoded)."""

    __slots__ = ("kind", "t_send_us", "decoded")

    def __init__(self, kind, t_send_us):
        self.kind = kind
        self.t_send_us = t_send_us
        self.decoded = False


class _Port:
    def __init__(self, link: DroneCanLink, kind: str):
        self._link = link
        self.kind = kind
        self.name = f"{link.name}.{kind}"
        self.stats = link.kind_stats[kind]

    def send(self, t_send_us: int, msg) -> None:
        if _KIND_OF.get(type(msg)) != self.kind:
            raise TypeError(f"link {self.name}: carries {self.kind} messages, got {type(msg).__name__}")
        self._link.send(t_send_us, msg)

    def receive(self, t_now_us: int) -> list:
        return self._link._receive(t_now_us, (self.kind,))

    def pending(self) -> int:
        return self._link._pending(self.kind)


class DroneCanLink:
    def __init__(self, name: str = "dronecan", rng: np.random.Generator | None = None, *,
                 channel: ChannelConfig | None = None, bitrate: int = 1_000_000, stuffing: str = "exact",
                 tx_queue_frames: int = 64, tx_timeout_us: int | None = None, nodes: dict | None = None,
                 priorities: dict | None = None, imu_interval_us: int = 1000, imu_decode: str = "integral",
                 node_status_period_us: int = 1_000_000, tid_timeout_us: int = 2_000_000,
                 deadline_us: int | dict | None = None, mag_sensor_id: int = 0, mirror=None):
        cfg = channel if channel is not None else ChannelConfig()
        if cfg.bandwidth_bps:
            raise ValueError(f"link {name}: a CAN link's bandwidth is the bus bitrate; leave bandwidth_bps at 0")
        if imu_decode not in ("integral", "latest"):
            raise ValueError(f"link {name}: imu_decode must be 'integral' or 'latest'")
        if imu_interval_us <= 0:
            raise ValueError(f"link {name}: imu_interval_us must be > 0")
        self.name = name
        self.channel = Channel(cfg, rng if rng is not None else np.random.default_rng(0))
        self._frame_loss = cfg.loss > 0.0 or cfg.bursty
        self.bus = CanBus(bitrate=bitrate, stuffing=stuffing, tx_queue_frames=tx_queue_frames,
                          tx_timeout_us=tx_timeout_us, channel=self.channel if cfg.ber > 0.0 else None,
                          name=name, on_drop=self._on_drop, on_error=self._on_error)
        self.nodes_of = {**DEFAULT_NODES, **(nodes or {})}
        for k, nid in self.nodes_of.items():
            if k not in KINDS or not (1 <= int(nid) <= 127):
                raise ValueError(f"link {name}: nodes maps {', '.join(KINDS)} to node ids 1..127, got {k}={nid}")
        self.priorities = {**DEFAULT_PRIORITIES, **(priorities or {})}
        self.imu_interval_us = int(imu_interval_us)
        self._imu_dt = self.imu_interval_us * 1e-6
        self._imu_integral = imu_decode == "integral"
        self.node_status_period_us = int(node_status_period_us)
        if isinstance(deadline_us, dict):
            self.deadline_us = {k: deadline_us.get(k) for k in KINDS}
        else:
            self.deadline_us = dict.fromkeys(KINDS, deadline_us)
        self.mag_sensor_id = int(mag_sensor_id)
        self.mirror = mirror
        self.rx = dc.TransferReceiver(tid_timeout_us=tid_timeout_us)
        self.stats = dict.fromkeys(_STAT_KEYS, 0)
        self.kind_stats = {k: dict.fromkeys(_STAT_KEYS, 0) for k in KINDS}
        self.nodes: dict[int, tuple[int, dc.NodeStatus]] = {}
        self._heaps: dict[str, list] = {k: [] for k in KINDS}
        self._seq = 0
        self._tids: dict[int, int] = {}
        self._status_next: dict[int, int] = {}
        self._last_temp_c = {}
        self._can_ids = {}
        self._next_arrival = _NEVER           # earliest arrival waiting in any delivery heap
        self.last_arrival_us: list[int] = []  # arrival times of the last receive(), same order
        self._status_due = _NEVER             # earliest NodeStatus broadcast due
        # a receive before _quiet_until finds nothing (no frame due on the bus, no arrival, no NodeStatus due):
        # it only moves the bus clock, lazily (_clock_us, applied before the bus is next used or read)
        self._quiet_until = 0
        self._clock_us = -1
        b = dc.TYPES
        self._dt_imu, self._dt_mag, self._dt_sp, self._dt_st, self._dt_fix, self._dt_ns = (
            b[dc.RAW_IMU_ID], b[dc.MAG2_ID], b[dc.STATIC_PRESSURE_ID], b[dc.STATIC_TEMPERATURE_ID], b[dc.FIX2_ID],
            b[dc.NODE_STATUS_ID])

    # ---------------- interface ----------------
    def port(self, kind: str) -> _Port:
        if kind not in KINDS:
            raise ValueError(f"link {self.name}: no port {kind!r}; kinds are {', '.join(KINDS)}")
        return _Port(self, kind)

    def send(self, t_send_us: int, msg) -> None:
        kind = _KIND_OF.get(type(msg))
        if kind is None:
            raise TypeError(f"link {self.name}: cannot carry {type(msg).__name__}")
        t = int(t_send_us)
        node = self.nodes_of[kind]
        if self.node_status_period_us > 0 and (t >= self._status_due or node not in self._status_next):
            self._status_until(t, node)
        ticket = _Ticket(kind, t)
        self.stats["sent"] += 1
        self.kind_stats[kind]["sent"] += 1
        if kind == "imu":
            transfers = ((self._dt_imu, self._encode_imu(msg)),)
        elif kind == "mag":
            transfers = ((self._dt_mag, self._encode_mag(msg)),)
        elif kind == "baro":
            # the pressure transfer makes the BaroSample (and decides the message's fate); the temperature only
            # updates the receiver's last temperature, as ArduPilot's AP_Baro_DroneCAN does
            transfers = ((self._dt_sp, dc.encode_static_pressure(dc.StaticPressure(float(msg.pressure_pa), 0.0))),
                         (self._dt_st, dc.encode_static_temperature(
                             dc.StaticTemperature(float(msg.temperature_c) + _KELVIN, 0.0))))
        else:
            transfers = ((self._dt_fix, self._encode_fix(msg)),)
        for i, (dt, payload) in enumerate(transfers):
            self._enqueue(t, node, dt, payload, (ticket, i == 0))

    def receive(self, t_now_us: int) -> list:
        if t_now_us < self._quiet_until:      # _receive's quiet path, without the call (the 1 kHz poll)
            self._clock_us = int(t_now_us)
            self.last_arrival_us = _EMPTY
            return _EMPTY
        return self._receive(t_now_us, KINDS)

    def pending(self) -> int:
        return sum(self._pending(k) for k in KINDS)

    def summary(self) -> dict:
        """Everything worth a report: link stats, per kind, decoder errors, bus counters and load."""
        self._sync_bus_clock()
        return {"stats": dict(self.stats), "kinds": {k: dict(v) for k, v in self.kind_stats.items()},
                "rx_errors": dict(self.rx.errors), "bus": self.bus.summary(), "channel": dict(self.channel.stats)}

    # ---------------- encoding ----------------
    def _encode_imu(self, m: ImuSample) -> bytes:
        g = _floats(m.gyro_b_rps)
        a = _floats(m.accel_b_mps2)
        dt = self._imu_dt
        return dc.encode_raw_imu(dc.RawIMU(m.t_us, dt, g, (g[0] * dt, g[1] * dt, g[2] * dt), a,
                                           (a[0] * dt, a[1] * dt, a[2] * dt)))

    def _encode_mag(self, m: MagSample) -> bytes:
        return dc.encode_mag2(dc.MagneticFieldStrength2(self.mag_sensor_id, _floats(m.m_b_gauss)))

    def _encode_fix(self, m: GnssFix) -> bytes:
        status, mode, sub = _FIX_STATUS.get(int(m.fix_type), (3, 0, 0) if m.fix_type > 6 else (0, 0, 0))
        if not (math.isfinite(m.lat_deg) and math.isfinite(m.lon_deg) and math.isfinite(m.alt_m)):
            status, mode, sub = 0, 0, 0           # a position that cannot be encoded is no fix
        h2 = _sq16(m.h_acc_m)
        v2 = _sq16(m.v_acc_m)
        s2 = _sq16(m.s_acc_mps)
        alt_mm = _round_int(m.alt_m * 1000.0)
        return dc.encode_fix2(dc.Fix2(
            timestamp=m.t_us, longitude_deg_1e8=_round_int(m.lon_deg * 1e8),
            latitude_deg_1e8=_round_int(m.lat_deg * 1e8), height_ellipsoid_mm=alt_mm, height_msl_mm=alt_mm,
            ned_velocity=_floats(m.v_ned_mps), sats_used=int(m.num_sats), status=status,
            mode=mode, sub_mode=sub, covariance=(h2, h2, v2, s2, s2, s2), pdop=0.0))

    def _enqueue(self, t: int, node: int, dt, payload: bytes, tag) -> None:
        key = (dt.dtid << 8) | node
        tid = self._tids.get(key, 0)
        self._tids[key] = (tid + 1) & 0x1F
        can_id = self._can_ids.get(key)
        if can_id is None:
            can_id = self._can_ids[key] = dc.make_can_id(self.priorities[dt.dtid], dt.dtid, node)
        frames = [(can_id, d) for d in dc.encode_transfer(payload, dt.base_crc, tid)]
        if self._clock_us >= 0:
            self._sync_bus_clock()
        self.bus.enqueue(t, node, frames, tag)
        if t < self._quiet_until:             # the next receive at or after t has work
            self._quiet_until = t

    def _sync_bus_clock(self) -> None:
        """Apply the clock moves of the receives that found nothing to do (``_receive``'s quiet path)."""
        if self._clock_us >= 0:
            self.bus.move_clock(self._clock_us)
            self._clock_us = -1

    def _status_until(self, t: int, new_node: int | None = None) -> None:
        period = self.node_status_period_us
        nxt = self._status_next
        if new_node is not None and new_node not in nxt:
            nxt[new_node] = t
        if not nxt:
            return
        for node, tn in nxt.items():
            if tn > t:
                continue
            if tn + period <= t:                  # a long silence: restart the 1 Hz grid
                tn = t - (t - tn) % period
            while tn <= t:
                self._enqueue(tn, node, self._dt_ns,
                              dc.encode_node_status(dc.NodeStatus(uptime_sec=tn // 1_000_000)), None)
                tn += period
            nxt[node] = tn
        self._status_due = min(nxt.values())

    # ---------------- bus callbacks and accounting ----------------
    def _on_drop(self, tag, _reason) -> None:
        if tag is not None and tag[1]:
            self._done(tag[0])

    def _on_error(self, tag) -> None:
        self.stats["corrupted"] += 1
        self.stats["retransmitted"] += 1
        if tag is not None:
            ks = self.kind_stats[tag[0].kind]
            ks["corrupted"] += 1
            ks["retransmitted"] += 1

    def _done(self, ticket: _Ticket) -> None:
        if not ticket.decoded:
            self.stats["dropped"] += 1
            self.kind_stats[ticket.kind]["dropped"] += 1

    def _reject(self, tag, n: int) -> None:
        self.stats["rejected"] += n
        if tag is not None:
            self.kind_stats[tag[0].kind]["rejected"] += n

    # ---------------- reception ----------------
    def _receive(self, t_now_us: int, kinds) -> list:
        t_now = int(t_now_us)
        if t_now < self._quiet_until:         # the usual 1 kHz poll: nothing can have happened by now
            self._clock_us = t_now
            self.last_arrival_us = _EMPTY
            return _EMPTY
        self._sync_bus_clock()
        if t_now >= self._status_due:
            self._status_until(t_now)
        frames = self.bus.advance(t_now)
        if frames:
            on_frame = self._on_frame
            for frame in frames:
                on_frame(frame)
        if t_now < self._next_arrival:
            self._quiet_until = min(self._next_arrival, self._status_due, self.bus.next_event_us())
            self.last_arrival_us = []
            return []
        out = []
        for k in kinds:
            h = self._heaps[k]
            if h and h[0][0] <= t_now:
                ks = self.kind_stats[k]
                n0 = len(out)
                while h and h[0][0] <= t_now:
                    out.append(heapq.heappop(h))
                ks["delivered"] += len(out) - n0
        self._next_arrival = min((h[0][0] for h in self._heaps.values() if h), default=_NEVER)
        self._quiet_until = min(self._next_arrival, self._status_due, self.bus.next_event_us())
        if not out:
            self.last_arrival_us = []
            return out
        self.stats["delivered"] += len(out)
        if len(kinds) > 1:
            out.sort()
        self.last_arrival_us = [e[0] for e in out]
        return [e[2] for e in out]

    def _pending(self, kind: str) -> int:
        ks = self.kind_stats[kind]
        return ks["sent"] - ks["delivered"] - ks["dropped"]

    def _on_frame(self, frame) -> None:
        t_end, can_id, data, tag, last = frame
        if self.mirror is not None:
            self.mirror.send(to_can_message(can_id, data, t_end))
        if self._frame_loss and self.channel.lost():
            if last and tag is not None and tag[1]:
                self._done(tag[0])
            return
        rx = self.rx
        r0 = rx.rejected
        res = rx.feed(t_end, can_id, data)
        if rx.rejected != r0:
            self._reject(tag, rx.rejected - r0)
        if res is not None:
            self._on_transfer(t_end, res, tag)
        if last and tag is not None and tag[1]:
            self._done(tag[0])

    def _on_transfer(self, t_end: int, res, tag) -> None:
        dtid, src, _prio, payload = res
        if dtid == dc.RAW_IMU_ID:
            r = dc.decode_raw_imu(payload)
            if r is None:
                return self._malformed(tag)
            dt = r.integration_interval
            if self._imu_integral and dt > 0.0 and math.isfinite(dt):
                g = np.array(r.rate_gyro_integral) / dt
                a = np.array(r.accelerometer_integral) / dt
            else:
                g = np.array(r.rate_gyro_latest)
                a = np.array(r.accelerometer_latest)
            ts = r.timestamp
            msg = ImuSample(ts if ts else t_end, g, a, ts != 0)
            kind = "imu"
        elif dtid == dc.MAG2_ID:
            r = dc.decode_mag2(payload)
            if r is None:
                return self._malformed(tag)
            msg = MagSample(t_end, np.array(r.magnetic_field_ga), False)
            kind = "mag"
        elif dtid == dc.STATIC_TEMPERATURE_ID:
            r = dc.decode_static_temperature(payload)
            if r is None:
                return self._malformed(tag)
            self._last_temp_c[src] = r.static_temperature - _KELVIN
            return None
        elif dtid == dc.STATIC_PRESSURE_ID:
            r = dc.decode_static_pressure(payload)
            if r is None:
                return self._malformed(tag)
            msg = BaroSample(t_end, r.static_pressure, self._last_temp_c.get(src, _NAN), False)
            kind = "baro"
        elif dtid == dc.FIX2_ID:
            r = dc.decode_fix2(payload)
            if r is None:
                return self._malformed(tag)
            msg = _gnss_from_fix2(r, t_end)
            kind = "gnss"
        elif dtid == dc.NODE_STATUS_ID:
            r = dc.decode_node_status(payload)
            if r is None:
                return self._malformed(tag)
            self.nodes[src] = (t_end, r)
            return None
        else:
            return None
        t_arr, _back = self.channel.arrival_us(t_end)
        if tag is not None:
            ticket = tag[0]
            ticket.decoded = True
            dl = self.deadline_us[kind]
            if dl is not None and t_arr - ticket.t_send_us > dl:
                self.stats["late"] += 1
                self.kind_stats[kind]["late"] += 1
        self._seq += 1
        heapq.heappush(self._heaps[kind], (t_arr, self._seq, msg))
        if t_arr < self._next_arrival:
            self._next_arrival = t_arr
        return None

    def _malformed(self, tag) -> None:
        self.rx.errors["malformed"] += 1              # a transfer that passed its CRC but does not decode
        self.rx.rejected += 1
        self._reject(tag, 1)


def _floats(v) -> list:
    return v.tolist() if type(v) is np.ndarray else [float(x) for x in v]


def _round_int(x: float) -> int:
    return int(round(x)) if math.isfinite(x) else 0


def _sq16(x: float) -> float:
    """Variance of an accuracy, kept inside float16's range (saturation would make it 65504 anyway)."""
    x = float(x)
    return min(x * x, 65504.0) if math.isfinite(x) else 65504.0


_STATUS_TO_FIX = {0: 0, 1: 0, 2: 2}


def _gnss_from_fix2(r: dc.Fix2, t_end: int) -> GnssFix:
    if r.status == 3:
        fix = 3 if r.mode == 0 else (4 if r.mode == 1 else ((6 if r.sub_mode == 1 else 5) if r.mode == 2 else 3))
    else:
        fix = _STATUS_TO_FIX.get(r.status, 0)
    c = r.covariance
    if len(c) >= 6:
        h = math.sqrt(c[0]) if c[0] >= 0 else _NAN
        v = math.sqrt(c[2]) if c[2] >= 0 else _NAN
        s3 = (c[3] + c[4] + c[5]) / 3.0
        s = math.sqrt(s3) if s3 >= 0 else _NAN
    else:
        h = v = s = _NAN
    ts = r.timestamp
    return GnssFix(ts if ts else t_end, r.latitude_deg_1e8 * 1e-8, r.longitude_deg_1e8 * 1e-8,
                   r.height_ellipsoid_mm * 1e-3, np.array(r.ned_velocity), fix, r.sats_used, h, v, s, ts != 0)
