"""``kfsitl bench links``: per-message encode+decode cost of our codecs next to their reference libraries.

Cases (each one encode and one decode of the same message, µs per message, median of repeats):

* DroneCAN ``RawIMU``, ``MagneticFieldStrength2``, ``StaticPressure``, ``Fix2``: our codec
  (``links.dronecan_codec``: payload → frames with tail bytes and transfer CRC → ``TransferReceiver`` →
  payload → message) against the ``dronecan`` package (message object → ``Transfer.to_frames`` →
  ``Transfer.from_frames``). Before timing, each case checks that both sides give the same frames.
* MAVLink ``HIL_SENSOR`` (IMU + mag): our HIL path (``links.mavlink_hil.HilLink``: refilled message object,
  pymavlink pack, channel, pymavlink decode, IMU and mag sample objects) against raw pymavlink (new message
  object, ``pack``, ``parse_buffer``).
* MAVLink ``ATTITUDE``: our telemetry encoder (``links.mavlink_out.MavlinkOut``, no socket, tlog to the null
  device) plus a parser, against raw pymavlink.
* zenoh ``STATE`` payload: ``links.zenoh_link.PayloadCodec`` pack + checked decode against a bare
  ``struct`` pack/unpack of the same layout (the floor: no header checks, no objects).

The JSON has the kernel benchmark's shape, ``{"cases": [{name, mode, states, us_per_step, baseline,
baseline_us, ratio}]}`` (``ratio`` = baseline / ours; ``states`` is null here), plus ``wire_bytes`` per case.
Shared, noisy host: read the ratios, not the absolute figures.
"""

from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path

import numpy as np

from links.atomic_file import write_text as atomic_text


def _median_us(fn, n: int, repeats: int = 5) -> float:
    fn(0)
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        out.append((time.perf_counter() - t0) / n * 1e6)
    return float(np.median(out))


def _case(name: str, ours_us: float, baseline: str, base_us: float, wire_bytes: int) -> dict:
    return {"name": name, "mode": "encode+decode", "states": None, "us_per_step": ours_us, "baseline": baseline,
            "baseline_us": base_us, "ratio": base_us / ours_us if ours_us > 0 else None, "wire_bytes": wire_bytes}


# ---------------- DroneCAN ----------------
def _dronecan_cases(n: int, n_ref: int) -> list[dict]:
    import dronecan
    from dronecan.transport import Frame, Transfer

    from links import dronecan_codec as dc

    ts = dronecan.TYPENAMES["uavcan.Timestamp"]
    eq = dronecan.uavcan.equipment
    rng = np.random.default_rng(7)
    g = rng.normal(size=3).tolist()
    a = rng.normal(size=3).tolist()
    samples = {
        "RawIMU": (dc.RawIMU(123_456, 0.001, tuple(g), tuple(x * 1e-3 for x in g), tuple(a),
                             tuple(x * 1e-3 for x in a)),
                   lambda m: eq.ahrs.RawIMU(timestamp=ts(usec=m.timestamp), integration_interval=m.integration_interval,
                                            rate_gyro_latest=list(m.rate_gyro_latest),
                                            rate_gyro_integral=list(m.rate_gyro_integral),
                                            accelerometer_latest=list(m.accelerometer_latest),
                                            accelerometer_integral=list(m.accelerometer_integral))),
        "MagneticFieldStrength2": (dc.MagneticFieldStrength2(0, (0.21, -0.02, 0.43)),
                                   lambda m: eq.ahrs.MagneticFieldStrength2(sensor_id=m.sensor_id,
                                                                            magnetic_field_ga=list(m.magnetic_field_ga))),
        "StaticPressure": (dc.StaticPressure(97_012.5, 0.0),
                           lambda m: eq.air_data.StaticPressure(static_pressure=m.static_pressure,
                                                                static_pressure_variance=m.static_pressure_variance)),
        "Fix2": (dc.Fix2(timestamp=1_000_000, longitude_deg_1e8=823_456_789, latitude_deg_1e8=4_712_345_678,
                         height_ellipsoid_mm=450_123, height_msl_mm=450_123, ned_velocity=(51.2, -3.1, 0.4),
                         sats_used=14, status=3, mode=0, sub_mode=0, covariance=(1.0, 1.0, 4.0, 0.0025, 0.0025, 0.0025),
                         pdop=0.0),
                 lambda m: eq.gnss.Fix2(timestamp=ts(usec=m.timestamp), gnss_timestamp=ts(usec=m.gnss_timestamp),
                                        gnss_time_standard=m.gnss_time_standard, num_leap_seconds=m.num_leap_seconds,
                                        longitude_deg_1e8=m.longitude_deg_1e8, latitude_deg_1e8=m.latitude_deg_1e8,
                                        height_ellipsoid_mm=m.height_ellipsoid_mm, height_msl_mm=m.height_msl_mm,
                                        ned_velocity=list(m.ned_velocity), sats_used=m.sats_used, status=m.status,
                                        mode=m.mode, sub_mode=m.sub_mode, covariance=list(m.covariance),
                                        pdop=m.pdop)),
    }
    out = []
    src, prio = 20, 8
    for name, (msg, to_ref) in samples.items():
        dt = dc.TYPES_BY_CLASS[type(msg)]
        rx = dc.TransferReceiver()
        frames32 = [dc.encode_frames(msg, src, i & 31, prio) for i in range(32)]
        ref32 = [[(f.message_id, bytes(f.bytes)) for f in
                  Transfer(transfer_id=i & 31, source_node_id=src, payload=to_ref(msg), transfer_priority=prio)
                  .to_frames()] for i in range(32)]
        if frames32 != ref32:
            raise RuntimeError(f"bench links: our {name} frames differ from dronecan's")
        t_feed = [0]             # transfer counter; the receive time advances 1 µs per transfer

        def ours(_i, msg=msg, dt=dt, rx=rx, t_feed=t_feed):
            # a running transfer id: the receiver (rightly) rejects a transfer id that is not the next one
            res = None
            t_feed[0] += 1
            for cid, d in dc.encode_frames(msg, src, t_feed[0] & 31, prio):
                res = rx.feed(t_feed[0], cid, d)
            return dt.decode(res[3])

        def ref(i, msg=msg, to_ref=to_ref):
            fr = Transfer(transfer_id=i & 31, source_node_id=src, payload=to_ref(msg),
                          transfer_priority=prio).to_frames()
            t = Transfer()
            t.from_frames([Frame(f.message_id, f.bytes) for f in fr])
            return t.payload

        if ours(5) is None or ref(5) is None:
            raise RuntimeError(f"bench links: {name} does not round-trip")
        wire = sum(len(d) for _cid, d in frames32[0])
        nf = len(frames32[0])
        label = f"dronecan {name} ({nf} frame{'s' if nf > 1 else ''})"
        out.append(_case(label, _median_us(ours, n), "dronecan package", _median_us(ref, n_ref), wire))
    return out


# ---------------- MAVLink ----------------
def _mavlink_cases(n: int) -> list[dict]:
    from pymavlink.dialects.v20 import common as mavlink2

    from links.mavlink_hil import HilLink
    from links.mavlink_out import MavlinkOut
    from links.messages import ImuSample, MagSample

    out = []
    # HIL_SENSOR: one IMU + mag sample per message through our link (no channel impairments)
    link = HilLink()
    port = link.port("imu")
    others = link.port("sensors")
    gyro = np.array([0.01, -0.02, 0.03])
    accel = np.array([0.1, 0.05, -9.8])
    mag = np.array([0.21, -0.02, 0.43])

    def ours_hil(i):
        t = (i + 1) * 1000
        link.send(t, ImuSample(t, gyro, accel))
        link.send(t, MagSample(t, mag))
        link.flush(t)
        others.receive(t)                          # ours also builds the MagSample the firmware wants
        return port.receive(t)

    enc = mavlink2.MAVLink(None, srcSystem=1, srcComponent=51)
    dec = mavlink2.MAVLink(None)

    def raw_hil(i):
        m = mavlink2.MAVLink_hil_sensor_message((i + 1) * 1000, *accel.tolist(), *gyro.tolist(), *mag.tolist(),
                                                0.0, 0.0, 0.0, 0.0, 0x1FF, 0)
        return dec.parse_buffer(m.pack(enc))

    if not ours_hil(0) or not raw_hil(0):
        raise RuntimeError("bench links: HIL_SENSOR does not round-trip")
    wire = len(mavlink2.MAVLink_hil_sensor_message(1, *([0.1] * 13), 0x1FF, 0).pack(enc))
    out.append(_case("mavlink HIL_SENSOR (ours: HilLink)", _median_us(ours_hil, n), "pymavlink pack+parse_buffer",
                     _median_us(raw_hil, n), wire))

    # ATTITUDE: our telemetry encoder (no socket; its tlog goes to the null device) + a parser fed the frames
    # it wrote to a real tlog once (8-byte stamp, then a MAVLink 2 frame of 12 + payload-length bytes)
    import os
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        with MavlinkOut(None, Path(d) / "a.tlog") as mo:
            for i in range(32):
                mo.attitude(i * 20_000, 0.1, -0.05, 1.2, 0.01, 0.02, -0.03)
        raw = (Path(d) / "a.tlog").read_bytes()
    frames = []
    k = 0
    while k < len(raw):
        n_frame = 12 + raw[k + 9]
        frames.append(raw[k + 8:k + 8 + n_frame])
        k += 8 + n_frame
    mo = MavlinkOut(None, os.devnull)
    mo_dec = mavlink2.MAVLink(None)

    def ours_att(i):
        mo.attitude(i * 20_000, 0.1, -0.05, 1.2, 0.01, 0.02, -0.03)
        return mo_dec.parse_buffer(frames[i & 31])

    def raw_att(i):
        m = mavlink2.MAVLink_attitude_message(i * 20, 0.1, -0.05, 1.2, 0.01, 0.02, -0.03)
        return dec.parse_buffer(m.pack(enc))

    if len(frames) != 32 or not ours_att(0) or not raw_att(0):
        raise RuntimeError("bench links: ATTITUDE does not round-trip")
    out.append(_case("mavlink ATTITUDE (ours: MavlinkOut)", _median_us(ours_att, n), "pymavlink pack+parse_buffer",
                     _median_us(raw_att, n), len(frames[0])))
    mo.close()
    return out


# ---------------- zenoh payload ----------------
def _zenoh_cases(n: int) -> list[dict]:
    from links.zenoh_link import PayloadCodec

    codec = PayloadCodec()
    q = (0.9, 0.1, -0.2, 0.37)
    v = (51.0, -3.0, 0.4)
    p = (1234.5, -321.0, -300.0)
    se = (0.002, 0.002, 0.005)
    sp = (1.5, 1.5, 2.0)
    origin = (47.1, 8.2, 450.0)

    def ours(i):
        return codec.decode(codec.pack_state(i, 3, q, v, p, se, sp, origin))

    raw = struct.Struct("<2sBBIqQ4d3d3d3f3f3d")

    def floor(i):
        return raw.unpack(raw.pack(b"KF", 1, 1, i, i, 3, *q, *v, *p, *se, *sp, *origin))

    m = ours(1)
    if m is None or not math.isclose(m.p_ned_m[0], p[0]):
        raise RuntimeError("bench links: zenoh STATE does not round-trip")
    return [_case("zenoh STATE payload (ours: PayloadCodec)", _median_us(ours, n), "bare struct pack+unpack",
                  _median_us(floor, n), raw.size)]


def bench_links(quick: bool = False, progress=lambda n_done: None) -> list[dict]:
    """The cases; ``progress(n_done)`` is told the number of link families (DroneCAN, MAVLink, zenoh) measured."""
    n = 300 if quick else 5000
    n_ref = 50 if quick else 500
    cases = []
    for i, family in enumerate((lambda: _dronecan_cases(n, n_ref), lambda: _mavlink_cases(n),
                                lambda: _zenoh_cases(n))):
        cases += family()
        progress(i + 1)
    return cases


def print_table(cases: list[dict]) -> None:
    print(f"{'case':44s} {'bytes':>5s} {'µs/msg':>8s} {'baseline µs':>12s} {'ratio':>7s}  baseline")
    for c in cases:
        r = f"{c['ratio']:.1f}×" if c["ratio"] else "-"
        print(f"{c['name']:44s} {c['wire_bytes']:5d} {c['us_per_step']:8.2f} {c['baseline_us']:12.2f} {r:>7s}  "
              f"{c['baseline']}")


def run_bench_links(json_path: str | None, quick: bool = False) -> int:
    from tools.progress import ProgressBar, bar_enabled

    with ProgressBar("bench links", 3, enabled=bar_enabled(False), unit="link families", rtf=False) as bar:
        bar.update(0)
        cases = bench_links(quick=quick, progress=bar.update)
    print_table(cases)
    if json_path:
        atomic_text(json_path, json.dumps({"cases": cases}, indent=2) + "\n")
    return 0
