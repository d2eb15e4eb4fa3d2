"""Hostile input on every port (issue 17): every decoder fed 10^5 random and mutated frames, no sockets.

Decoders: the GCS inbound MAVLink decoder (``links.mavlink_in.MavlinkIn.decode_datagram``) and what the
ground-station handler (``firmware_sim.gcs.Gcs.handle``) does with whatever it delivers; the HIL_SENSOR /
HIL_GPS decoder of ``links.mavlink_hil.HilLink`` (``feed`` + ``receive``, the byte stream of the HIL and
``--px4-sim`` links, HIL_STATE_QUATERNION ground truth through ``links.hil_tcp.truth_from_state_quaternion``);
the DroneCAN transfer receiver and payload decoders (``links.dronecan_codec``); the zenoh payload decoder
(``links.zenoh_link.PayloadCodec.decode``, used by ``ZenohSensorLink`` and ``ZenohSensorSource``).

Per decoder: a plain seeded loop of 10^5 frames (random bytes and valid frames with one mutation each:
bit flips, truncation, extension, a CRC or length byte changed, another message id, unknown flags, random
field values with the CRC made right), then hypothesis (bounded, derandomized) for the same properties.
Asserted: nothing raises; what is delivered is exactly what the independent reference (tests/fuzz_refs.py:
our own table CRC, the ``dronecan`` package's CRC) says is valid, so no frame with a wrong CRC or length
gets through; the reject counters grow by what was refused. ``KFSITL_FUZZ_REPORT=FILE`` writes the counts
(the RELIABILITY.md "Hostile input" table) as JSON.
"""

from __future__ import annotations

import json
import math
import os
import random
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from estimator.core.params import new_params
from firmware_sim.gcs import Gcs
from firmware_sim.mav_params import SPECS, ParamTable
from links import dronecan_codec as dc
from links.hil_tcp import truth_from_state_quaternion
from links.mavlink_hil import HilLink
from links.mavlink_in import MavlinkIn
from links.mavlink_out import MavlinkOut
from links.messages import BaroSample, GnssFix, ImuSample, MagSample
from links.zenoh_link import PayloadCodec
from tests import fuzz_refs as ref

N_BULK = int(os.environ.get("KFSITL_FUZZ_N", "100000"))
HYP = settings(max_examples=300, derandomize=True, deadline=None, database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
REPORT: dict[str, dict] = {}


def _record(name: str, **counts) -> None:
    REPORT[name] = counts
    path = os.environ.get("KFSITL_FUZZ_REPORT")
    if path:
        old = json.loads(open(path).read()) if os.path.exists(path) else {}
        old[name] = counts
        with open(path, "w") as f:
            json.dump(old, f, indent=1, sort_keys=True)


# ------------------------------------------------------------------------ MAVLink inbound (GCS)

def _gcs_corpus(rng: random.Random) -> list[bytes]:
    """Valid frames of every message the GCS handler answers, random fields, v2 (and some v1, signed)."""
    f = rng.random
    msgs = [
        mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
        mavlink2.MAVLink_param_request_list_message(1, 1),
        mavlink2.MAVLink_param_request_read_message(1, 1, b"EKF_GPS_P_GATE", -1),
        mavlink2.MAVLink_param_request_read_message(0, 0, b"", rng.randrange(-2, 40)),
        mavlink2.MAVLink_param_set_message(1, 1, b"EKF_GPS_P_GATE", f() * 200 - 50, 9),
        mavlink2.MAVLink_param_set_message(1, 0, b"EKF_MAG_GATE", float("nan"), rng.randrange(0, 12)),
        mavlink2.MAVLink_command_long_message(1, 1, rng.choice((511, 512, 520, 22, 400)), 0,
                                              f() * 300, f() * 1e6 - 1, 0, 0, 0, 0, 0),
        mavlink2.MAVLink_command_int_message(0, 0, 0, 511, 0, 0, 33, 20000, 0, 0, 0, 0, 0),
        mavlink2.MAVLink_timesync_message(0, rng.getrandbits(62)),
        mavlink2.MAVLink_mission_request_list_message(1, 1, 0),
        mavlink2.MAVLink_file_transfer_protocol_message(0, 1, 1, [rng.getrandbits(8) for _ in range(251)]),
    ]
    enc = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    out = [m.pack(enc) for m in msgs]
    enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.timestamp = bytes(32), True, 1
    out.append(msgs[0].pack(enc))                                # a signed frame (signing off here: accepted)
    v1 = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    out.append(bytes(mavlink2.MAVLink_param_request_list_message(1, 1).pack(v1, force_mavlink1=True)))
    return [bytes(x) for x in out]


_EST = None


def _gcs(tmp_path=None) -> Gcs:
    """The real handler with a real stream table (commands reach TelemetryTask), no socket."""
    global _EST
    from estimator.eskf.filter import EskfConfig
    from firmware_sim.estimator_task import EstimatorTask
    from firmware_sim.telemetry import TelemetryTask

    if _EST is None:
        _EST = EstimatorTask("eskf", np.float64, EskfConfig())     # real, not aligned (shared: read only here)
    out = MavlinkOut(None)
    prm = new_params(np.float64)
    return Gcs(out, MavlinkIn(out), TelemetryTask(_EST, out), ParamTable(prm, SPECS))


def _rejects(s: dict) -> int:
    return (s["bad_crc"] + s["malformed"] + s["unknown"] + s["rejected_unsigned"] + s["rejected_bad_signature"]
            + s["bad_length"] + s["bad_incompat"])


def _check_datagram(gcs: Gcs, data: bytes) -> tuple[int, int]:
    """Decode one datagram; assert it delivered exactly the valid frames; hand them to the handler."""
    inp = gcs.inp
    before = _rejects(inp.stats)
    got = inp.decode_datagram(data)
    expect = ref.mav_valid_frames_by_header(data)
    got_bytes = [bytes(m.get_msgbuf()) for m in got]
    assert all(g in expect for g in got_bytes), (data.hex(), got_bytes)
    if len(expect) == 1 and expect[0] == data:
        assert got_bytes == expect, data.hex()                 # a datagram that is one valid frame gets through
    for m in got:
        gcs.handle(m, 1_000_000)                               # must not raise, whatever the fields hold
    return len(got), _rejects(inp.stats) - before


def test_gcs_inbound_bulk_random_and_mutated_frames():
    rng = random.Random(1717)
    corpus = _gcs_corpus(rng)
    gcs = _gcs()
    t0 = time.process_time()
    kinds: dict[str, int] = {}
    delivered = invalid = rejected = 0
    for k in range(N_BULK):
        if k % 2000 == 0:
            corpus = _gcs_corpus(rng)
        frame = rng.choice(corpus)
        data, kind = ref.mutate_mavlink(rng, frame)
        kinds[kind] = kinds.get(kind, 0) + 1
        n_ok, n_rej = _check_datagram(gcs, data)
        delivered += n_ok
        rejected += n_rej
        if not ref.mav_valid_frames_by_header(data):
            invalid += 1
            assert n_rej >= 1 or not data, data.hex()           # a refused datagram is counted
    cpu = time.process_time() - t0
    s = gcs.inp.stats
    assert s["accepted"] == delivered and delivered > 0.1 * N_BULK and invalid > 0.5 * N_BULK
    _record("mavlink_gcs_inbound", frames=N_BULK, delivered=delivered, invalid=invalid, rejected=rejected,
            counters={k: v for k, v in s.items()}, handler=dict(gcs.stats), cpu_s=round(cpu, 2), kinds=kinds)
    gcs.out.close()


@HYP
@given(st.binary(min_size=0, max_size=400))
def test_gcs_inbound_hypothesis_random_datagrams(data):
    gcs = _gcs()
    _check_datagram(gcs, data)
    gcs.out.close()


@HYP
@given(st.integers(0, 12), st.lists(st.tuples(st.integers(0, 300), st.integers(0, 255)), max_size=4),
       st.integers(0, 2**32 - 1))
def test_gcs_inbound_hypothesis_mutations(which, edits, seed):
    rng = random.Random(seed)
    frame = bytearray(_gcs_corpus(rng)[which])
    for pos, val in edits:
        if pos < len(frame):
            frame[pos] = val
    data, _ = ref.mutate_mavlink(rng, bytes(frame))
    gcs = _gcs()
    _check_datagram(gcs, data)
    gcs.out.close()


# ------------------------------------------------------------------------ HIL_SENSOR / HIL_GPS byte stream

_RESYNC = bytes(300)   # zeros: completes any partial frame (<= 280 bytes) and is no frame itself


def _hil_corpus(rng: random.Random) -> list[bytes]:
    link = HilLink(rng=np.random.default_rng(rng.getrandbits(32)))
    f = rng.random
    t = rng.randrange(1, 10**9)
    link.send(t, ImuSample(t, np.array([f(), f(), 9.8]), np.array([f(), -f(), f()]), True))
    link.send(t, MagSample(t, np.array([0.2, f(), 0.4]), True))
    link.send(t, BaroSample(t, 101325.0 * f(), 15.0, True))
    link.send(t + 1, GnssFix(t + 1, 47.0 + f(), 8.0 + f(), 400 * f(), np.array([f(), f(), 0.0]), 3, 12, 1.0, 2.0,
                             0.3, True))
    link.send(t + 2, ImuSample(t + 2, np.array([np.nan, np.inf, 1e39]), np.array([0.0, 0.0, 0.0]), True))
    link.flush(t + 2)
    frames = [e[2] for e in sorted(link._arrivals)]
    st_ = mavlink2.MAVLink_hil_state_quaternion_message(t, [1, 0, 0, 0], f(), 0, 0, 470000000, 80000000, 400000,
                                                        1, 2, 3, 0, 0, 0, 0, 0)
    frames.append(bytes(st_.pack(mavlink2.MAVLink(None, 1, 51))))
    return frames


class _Truth:
    def __init__(self):
        self.ok = self.bad = 0

    def __call__(self, m) -> bool:
        if m.get_msgId() != mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
            return False
        rec = truth_from_state_quaternion(m)
        if rec is None:
            self.bad += 1
        else:
            assert np.all(np.isfinite(rec.q_nb)) and abs(float(rec.q_nb @ rec.q_nb) - 1.0) < 1e-9
            self.ok += 1
        return True


_HIL_IDS = (mavlink2.MAVLINK_MSG_ID_HIL_SENSOR, mavlink2.MAVLINK_MSG_ID_HIL_GPS)


def _hil_time_ok(frame: bytes) -> bool:
    """A HIL_SENSOR / HIL_GPS frame whose time_usec (first 8 payload bytes, zero-padded) is an int64 time."""
    v2 = frame[0] == 0xFD
    mid = (frame[7] | (frame[8] << 8) | (frame[9] << 16)) if v2 else frame[5]
    if mid not in _HIL_IDS:
        return False
    head = 10 if v2 else 6
    payload = frame[head:head + frame[1]].ljust(8, b"\x00")
    return int.from_bytes(payload[:8], "little") < 2**63


def _hil_feed(link: HilLink, t_us: int, data: bytes) -> tuple[int, int]:
    """Feed one case (then the resync zeros); return (delivered messages, expected valid HIL messages)."""
    st0 = link.stats["delivered"]
    link.feed(t_us, data + _RESYNC)
    out = link.receive(t_us)
    got = link.stats["delivered"] - st0
    valid = ref.mav_valid_frames_stream(data + _RESYNC)
    want = sum(1 for fr in valid if _hil_time_ok(fr))
    assert got == want, (data.hex(), got, want)
    for s in out:
        assert isinstance(s.t_us, int) and 0 <= s.t_us < 2**63
    return got, want


def test_hil_stream_bulk_random_and_mutated_frames():
    rng = random.Random(4242)
    link = HilLink()
    truth = _Truth()
    link.on_other = truth
    corpus = _hil_corpus(rng)
    t0 = time.process_time()
    delivered = invalid = 0
    rej0 = link.stats["rejected"]
    for k in range(N_BULK):
        if k % 2000 == 0:
            corpus = _hil_corpus(rng)
        data, _kind = ref.mutate_mavlink(rng, rng.choice(corpus))
        got, want = _hil_feed(link, k, data)
        delivered += got
        if not ref.mav_valid_frames_stream(data):
            invalid += 1
    cpu = time.process_time() - t0
    rejected = link.stats["rejected"] - rej0
    assert delivered > 0.1 * N_BULK and invalid > 0.5 * N_BULK and rejected >= invalid
    _record("hil_sensor_gps", frames=N_BULK, delivered=delivered, invalid=invalid, rejected=rejected,
            truth_ok=truth.ok, truth_rejected=truth.bad, samples={k: v["delivered"] for k, v in link.samples.items()},
            cpu_s=round(cpu, 2))


@HYP
@given(st.binary(max_size=400), st.integers(0, 2**32 - 1))
def test_hil_stream_hypothesis(data, seed):
    rng = random.Random(seed)
    link = HilLink()
    link.on_other = _Truth()
    _hil_feed(link, 1, data)
    mutated, _ = ref.mutate_mavlink(rng, rng.choice(_hil_corpus(rng)))
    _hil_feed(link, 2, mutated)


# ------------------------------------------------------------------------ DroneCAN transfers

def _dc_types() -> dict:
    import dronecan
    return {d.dtid: (dronecan.TYPENAMES[d.name].base_crc, d.max_payload) for d in dc.TYPES.values()}


def _dc_message(rng: random.Random):
    f = rng.random
    k = rng.randrange(6)
    if k == 0:
        return dc.RawIMU(rng.getrandbits(56), 1e-3, (f(), f(), f()), (f(), f(), f()), (f(), 9.8, f()), (f(), f(), f()),
                         tuple(f() for _ in range(rng.choice((0, 1, 9, 36)))))
    if k == 1:
        cov = tuple(f() for _ in range(rng.choice((0, 9))))
        return dc.MagneticFieldStrength2(rng.randrange(256), (f(), f(), f()), cov)
    if k == 2:
        return dc.StaticPressure(101325.0 * f(), f())
    if k == 3:
        return dc.StaticTemperature(288.0 * f(), f())
    if k == 4:
        ecef = (dc.ECEFPositionVelocity((f(), f(), f()), (1, 2, 3), ()),) if f() < 0.5 else ()
        return dc.Fix2(rng.getrandbits(56), rng.getrandbits(56), 1, 18, rng.randrange(-2**36, 2**36),
                       rng.randrange(-2**36, 2**36), 100, 50, (f(), f(), f()), 12, 3, 0, 0,
                       tuple(f() for _ in range(rng.choice((0, 6, 9)))), 1.5, ecef)
    return dc.NodeStatus(rng.getrandbits(32), 0, 0, 0, 0)


def _dc_mutate(rng: random.Random, frames: list[tuple[int, bytes]]) -> tuple[list[tuple[int, bytes]], str]:
    frames = list(frames)
    kind = rng.choice(("none", "flip", "trunc", "extend", "byte", "drop", "dup", "swap", "tail", "canid", "random",
                       "crc", "recrc_len"))
    i = rng.randrange(len(frames))
    cid, d = frames[i]
    if kind in ("flip", "trunc", "extend", "byte"):
        d2, _ = ref.mutate_bytes(rng, d, (kind,))
        frames[i] = (cid, d2)
    elif kind == "drop" and len(frames) > 1:
        del frames[i]
    elif kind == "dup":
        frames.insert(i, frames[i])
    elif kind == "swap" and len(frames) > 1:
        j = rng.randrange(len(frames))
        frames[i], frames[j] = frames[j], frames[i]
    elif kind == "tail":
        frames[i] = (cid, d[:-1] + bytes([d[-1] ^ (1 << rng.randrange(8))]))
    elif kind == "canid":
        frames[i] = (cid ^ (1 << rng.randrange(32)), d)
    elif kind == "random":
        frames = [(rng.getrandbits(32), bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 10))))
                  for _ in range(rng.randrange(1, 8))]
    elif kind == "crc" and len(frames) > 1:
        c0 = frames[0][1]
        frames[0] = (frames[0][0], bytes([c0[0] ^ rng.randrange(1, 256)]) + c0[1:])
    elif kind == "recrc_len":           # a payload of the wrong length with a right transfer CRC
        dt = dc.TYPES[(cid >> 8) & 0xFFFF]
        payload = bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, dt.max_payload + 20)))
        frames = [(cid, x) for x in dc.encode_transfer(payload, dt.base_crc, rng.randrange(32))]
    return frames, kind


def _dedup(frames):
    """Consecutive identical frames once (CAN's double reception, which a receiver must tolerate)."""
    return [fr for k, fr in enumerate(frames) if k == 0 or fr != frames[k - 1]]


def _dc_case(rx: dc.TransferReceiver, types: dict, frames, t_us: int) -> tuple[int, int, int]:
    """Feed one transfer's frames to a fresh-session receiver; assert it delivers what the reference does.
    Returns (transfers delivered, rejections counted, payloads decoded)."""
    rej0 = rx.rejected
    got = []
    decoded = 0
    for k, (cid, d) in enumerate(frames):
        r = rx.feed(t_us + k, cid, d)
        if r is not None:
            got.append(r)
            msg = dc.decode_payload(r[0], r[3])               # never raises; None = refused by length rules
            if msg is not None:
                decoded += 1
                dt = dc.TYPES[r[0]]
                assert dt.decode(dt.encode(msg)) is not None
    want = ref.dronecan_reference(frames, types)
    if want is None:
        # a repeated frame, or a new start inside the list, may still complete one valid transfer in it
        d = _dedup(frames)
        for g in got:
            assert any(ref.dronecan_reference(d[a:b], types) == (g[0], g[1], g[3])
                       for a in range(len(d)) for b in range(a + 1, len(d) + 1)), (frames, got)
    else:
        assert [(g[0], g[1], g[3]) for g in got] == [want], (frames, got)
    return len(got), rx.rejected - rej0, decoded


def test_dronecan_bulk_random_and_mutated_transfers():
    rng = random.Random(1003)
    types = _dc_types()
    t0 = time.process_time()
    delivered = invalid = rejected = decoded = 0
    rx_total = dict.fromkeys(dc.RX_ERRORS, 0)
    for k in range(N_BULK):
        m = _dc_message(rng)
        frames = dc.encode_frames(m, rng.randrange(1, 128), rng.randrange(32), rng.randrange(32))
        frames, _kind = _dc_mutate(rng, frames)
        rx = dc.TransferReceiver()                             # one case, one receiver: sessions start clean
        got, rej, ndec = _dc_case(rx, types, frames, 10 * k)
        delivered += got
        rejected += rej
        decoded += ndec
        if ref.dronecan_reference(frames, types) is None:
            invalid += 1
        for e, v in rx.errors.items():
            rx_total[e] += v
    cpu = time.process_time() - t0
    assert delivered > 0.2 * N_BULK and invalid > 0.3 * N_BULK and rejected >= 0.9 * invalid
    _record("dronecan", transfers=N_BULK, delivered=delivered, invalid=invalid, rejected=rejected,
            rx_errors=rx_total, cpu_s=round(cpu, 2), decoded=decoded)


@HYP
@given(st.integers(0, 2**32 - 1))
def test_dronecan_hypothesis_against_dronecan_decoder(seed):
    """Mutated transfers: what our receiver and payload decoder deliver, dronecan's decoder decodes the same."""
    import dronecan
    from dronecan.transport import Frame, Transfer

    rng = random.Random(seed)
    types = _dc_types()
    frames = dc.encode_frames(_dc_message(rng), rng.randrange(1, 128), rng.randrange(32), rng.randrange(32))
    frames, _ = _dc_mutate(rng, frames)
    rx = dc.TransferReceiver()
    _dc_case(rx, types, frames, 0)
    want = ref.dronecan_reference(frames, types)
    if want is None:
        return
    ours = dc.decode_payload(want[0], want[2])
    t = Transfer()
    try:
        t.from_frames([Frame(cid, bytearray(d)) for cid, d in frames])
        theirs = t.payload
    except Exception:  # noqa: BLE001 - the reference refuses (its exceptions are its way of saying no)
        theirs = None
    if ours is not None:
        assert theirs is not None, (frames, ours)
        assert dronecan.get_dronecan_data_type(theirs).full_name == dc.TYPES[want[0]].name


# ------------------------------------------------------------------------ zenoh payloads

def _zenoh_corpus(rng: random.Random) -> list[bytes]:
    c = PayloadCodec()
    f = rng.random
    t = rng.randrange(-2**40, 2**40)
    return [c.pack_sample(ImuSample(t, np.array([f(), f(), f()]), np.array([f(), np.nan, 9.8]), True)),
            c.pack_sample(MagSample(t, np.array([0.2, f(), np.inf]), True)),
            c.pack_sample(BaroSample(t, 101325.0 * f(), 15.0, True)),
            c.pack_sample(GnssFix(t, 47.0, 8.0, 400.0, np.array([f(), f(), 0.0]), 3, 12, 1.0, 2.0, 0.3, True)),
            c.pack_state(t, 3, [1, 0, 0, 0], [0, 0, 0], [f(), 0, 0], [0.1] * 3, [1.0] * 3, [47, 8, 400])]


def _zenoh_valid(data: bytes) -> bool:
    sizes = {1: 152, 2: 40, 3: 28, 4: 24, 5: 68}
    return len(data) >= 8 and data[:2] == b"KF" and data[2] == 1 and sizes.get(data[3]) == len(data)


def test_zenoh_payload_bulk_random_and_mutated():
    rng = random.Random(5)
    codec = PayloadCodec()
    corpus = _zenoh_corpus(rng)
    t0 = time.process_time()
    delivered = invalid = 0
    for k in range(N_BULK):
        if k % 2000 == 0:
            corpus = _zenoh_corpus(rng)
        data, _ = ref.mutate_bytes(rng, rng.choice(corpus), ("flip", "trunc", "extend", "random", "byte"))
        if rng.random() < 0.1 and len(data) >= 4:               # a valid header on random bytes
            data = b"KF\x01" + bytes([rng.randrange(0, 7)]) + data[4:]
        e0 = sum(codec.errors.values())
        msg = codec.decode(data)
        if _zenoh_valid(data):
            assert msg is not None
            delivered += 1
        else:
            invalid += 1
            assert msg is None and sum(codec.errors.values()) == e0 + 1, data.hex()
    cpu = time.process_time() - t0
    assert sum(codec.errors.values()) == invalid
    _record("zenoh_payload", frames=N_BULK, delivered=delivered, invalid=invalid, rejected=invalid,
            errors=dict(codec.errors), cpu_s=round(cpu, 2))


@HYP
@given(st.binary(max_size=200))
def test_zenoh_payload_hypothesis(data):
    codec = PayloadCodec()
    msg = codec.decode(data)
    assert (msg is not None) == _zenoh_valid(data)
    if msg is not None and not math.isnan(float(msg.t_us)):
        assert isinstance(msg.t_us, int)


@pytest.fixture(autouse=True, scope="module")
def _print_report():
    yield
    if os.environ.get("KFSITL_FUZZ_REPORT") is None and REPORT:
        print(json.dumps(REPORT, indent=1, sort_keys=True))


# ------------------------------------------------------------------------ MAVLink 2 signing on the GCS link

SIGN_KEY = bytes(range(32))
N_SIGNED = max(N_BULK // 5, 1000)


def test_signed_link_accepts_only_fresh_frames_signed_with_the_key():
    """Signing on: 2x10^4 frames, each one of: a fresh frame signed with the key (accepted once), then the
    same bytes again (replay: same link id and timestamp), the frame with one byte changed anywhere
    (header, payload, CRC, link id, timestamp, signature), signed with another key, unsigned, MAVLink 1,
    an older timestamp on the same stream, or another link id reusing an old timestamp beyond the
    one-minute window. Only the fresh frames get through; every other one is counted as a rejection."""
    rng = random.Random(77)
    out = MavlinkOut(None, signing_key=SIGN_KEY)
    inp = MavlinkIn(out)
    now = out.mav.signing.timestamp
    enc = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.timestamp = SIGN_KEY, True, now + 1
    other = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    other.signing.secret_key, other.signing.sign_outgoing, other.signing.timestamp = bytes(32), True, now + 1
    plain = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    msgs = [mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), mavlink2.MAVLink_timesync_message(0, 5),
            mavlink2.MAVLink_param_set_message(1, 1, b"EKF_GPS_P_GATE", 7.0, 9)]
    kinds: dict[str, int] = {}
    fresh = 0
    old_frames: list[bytes] = []
    t0 = time.process_time()
    for _ in range(N_SIGNED):
        m = rng.choice(msgs)
        kind = rng.choice(("fresh", "replay", "byte", "wrong_key", "unsigned", "v1", "old_ts", "link_id"))
        kinds[kind] = kinds.get(kind, 0) + 1
        if kind in ("fresh", "replay", "byte", "link_id"):
            frame = bytes(m.pack(enc))
            if kind == "fresh" or kind == "replay":
                got = inp.decode_datagram(frame)
                assert [bytes(x.get_msgbuf()) for x in got] == [frame]
                fresh += 1
                old_frames.append(frame)
                if kind == "fresh":
                    continue
                data = frame                                           # the same frame again
            elif kind == "byte":
                b = bytearray(frame)
                i = rng.randrange(1, len(b))
                b[i] ^= rng.randrange(1, 256)
                data = bytes(b)
            else:                                                      # link id changed, signature kept
                b = bytearray(frame)
                b[-13] ^= rng.randrange(1, 256)
                data = bytes(b)
        elif kind == "wrong_key":
            data = bytes(m.pack(other))
        elif kind == "unsigned":
            data = bytes(m.pack(plain))
        elif kind == "v1":
            data = bytes(m.pack(plain, force_mavlink1=True))
        else:                                                          # an earlier frame of this stream
            data = rng.choice(old_frames) if old_frames else bytes(m.pack(plain))
        before = _rejects(inp.stats)
        assert inp.decode_datagram(data) == [], (kind, data.hex())
        assert _rejects(inp.stats) >= before + 1, kind           # counted (a cut frame may count twice)
    cpu = time.process_time() - t0
    s = inp.stats
    assert s["accepted"] == s["signed_accepted"] == fresh
    assert s["rejected_unsigned"] >= kinds["unsigned"] + kinds["v1"] and s["rejected_bad_signature"] > 0
    _record("mavlink_signed_gcs", frames=N_SIGNED, delivered=fresh, rejected=N_SIGNED - fresh, kinds=kinds,
            counters=dict(s), cpu_s=round(cpu, 2))
    out.close()


def test_a_forged_frame_cannot_lock_a_signed_ground_station_out():
    """One frame signed with another key (or with its timestamp bytes raised after signing) carrying a
    timestamp far ahead for the station's stream (link 0, system 255, component 190) must change nothing:
    the station's next genuine frame is accepted, and forged frames add no stream."""
    out = MavlinkOut(None, signing_key=SIGN_KEY)
    inp = MavlinkIn(out)
    now = out.mav.signing.timestamp
    hb = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)

    def signed(key, ts):
        enc = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.timestamp = key, True, ts
        return bytes(hb.pack(enc))

    assert len(inp.decode_datagram(signed(SIGN_KEY, now + 10))) == 1
    assert inp.decode_datagram(signed(bytes(32), now + 10**9)) == []               # another key, far ahead
    raised = bytearray(signed(SIGN_KEY, now + 20))
    raised[-12:-6] = (now + 10**9).to_bytes(6, "little")                           # timestamp raised after signing
    assert inp.decode_datagram(bytes(raised)) == []
    for k in range(1000):                                                          # forged frames, many streams
        enc = mavlink2.MAVLink(None, srcSystem=k % 250 + 1, srcComponent=k // 250 + 1)
        enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.timestamp = bytes(32), True, now + k
        assert inp.decode_datagram(bytes(hb.pack(enc))) == []
    assert len(inp.decode_datagram(signed(SIGN_KEY, now + 30))) == 1                # the station still gets in
    assert len(out.mav.signing.stream_timestamps) == 1
    assert inp.stats["rejected_bad_signature"] == 1002 and inp.stats["signed_accepted"] == 2
    out.close()


# ------------------------------------------------------------------------ key files (user input)

@settings(max_examples=200, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=5000))
def test_any_key_file_gives_a_key_or_one_line_error(tmp_path, data):
    from links.mavlink_out import MavlinkKeyError, load_signing_key

    path = tmp_path / "k"
    path.write_bytes(data)
    try:
        key = load_signing_key(path)
    except MavlinkKeyError as exc:
        assert "\n" not in str(exc) and "--mavlink-key" in str(exc)
    else:
        assert isinstance(key, bytes) and len(key) == 32


def test_endless_or_huge_key_file_is_refused_not_read(tmp_path):
    from links.mavlink_out import MavlinkKeyError, load_signing_key

    (tmp_path / "big").write_bytes(b"a" * 100_000)
    for p in ("/dev/zero", tmp_path / "big"):
        with pytest.raises(MavlinkKeyError, match="not a key file"):
            load_signing_key(p)
