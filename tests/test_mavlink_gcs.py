"""Ground-station side of MAVLink: stream table, handshake, parameters, signing.

* A real pymavlink ground station (tests/gcs_peer.py) in another process, on an ephemeral loopback
  port, against a real ``kfsitl run --realtime`` (JSBSim, estimator, scheduler): detection, AUTOPILOT_VERSION,
  TIMESYNC, parameter download, one set in range (applied to the tunables array: report.json and
  params.txt read it back from the array) and one out of range (old value returned), attitude equal to
  the estimator's output (estimate.csv), unsupported command, empty mission.
* Signing: the same peer against the real MavlinkOut/MavlinkIn/Gcs objects, without the key (ignored,
  counted), with a wrong key (ignored, counted) and with the key (answered).
* In-process: the stream table of a lockstep run read back from its tlog (rates, phases, payloads vs
  estimate.csv and pymap3d), interval rounding, the inbound decoder on corrupt input, the parameter
  table and files, the CLI's one-line errors.
"""

from __future__ import annotations

import csv
import json
import math
import os
import select
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from estimator.core.params import PRM, new_params
from firmware_sim.gcs import CAPABILITIES, Gcs
from firmware_sim.mav_params import (
    SPECS,
    ParamError,
    ParamFileError,
    ParamTable,
    f32,
    read_param_file,
    specs_for,
    write_param_file,
)
from firmware_sim.telemetry import SIM_EPOCH_UNIX_US, NedToGeodetic
from links.mavlink_in import MavlinkIn, split_frames
from links.mavlink_out import MavlinkKeyError, MavlinkOut, load_signing_key
from tests.conftest import kfsitl

PEER = Path(__file__).with_name("gcs_peer.py")
KEY = bytes(range(32))
WRONG = bytes(range(1, 33))


def start_peer(*args: str) -> tuple[subprocess.Popen, int]:
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    proc = subprocess.Popen([sys.executable, str(PEER), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    ready, _, _ = select.select([proc.stdout], [], [], 20.0)
    if not ready:
        proc.kill()
        pytest.fail("peer did not report its port")
    line = proc.stdout.readline().split()
    assert len(line) == 2 and line[0] == "PORT", line
    return proc, int(line[1])


def finish_peer(proc: subprocess.Popen, timeout: float = 30.0) -> dict:
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=5)
    lines = stdout.strip().splitlines()
    assert lines, f"peer printed nothing: rc={proc.returncode}\n{stderr}"
    return json.loads(lines[-1])


def read_tlog(path: Path) -> list:
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    msgs = []
    try:
        for _ in range(1_000_000):
            m = log.recv_msg()
            if m is None:
                break
            msgs.append(m)
    finally:
        log.close()
    return msgs


@pytest.fixture
def isolated_mavutil(monkeypatch):
    """Reading a MAVLink 2 log makes mavutil set MAVLINK20=1 and switch its global dialect; undo that."""
    monkeypatch.delenv("MAVLINK20", raising=False)
    monkeypatch.setattr(mavutil, "mavlink", mavutil.mavlink)
    monkeypatch.setattr(mavutil, "current_dialect", mavutil.current_dialect)
    return mavutil


def estimate_rows(path: Path) -> dict[int, dict]:
    with open(path) as fh:
        return {int(r["t_us"]): r for r in csv.DictReader(fh) if r["qw"]}


# ------------------------------------------------------------------------ full handshake, real run

@pytest.mark.timeout(200)
def test_real_ground_station_against_a_realtime_run(tmp_path):
    """The issue's peer check: detect, AUTOPILOT_VERSION, TIMESYNC, params (in and out of range), attitude.

    The peer's 60 s bound covers the run's start-up (numba may compile on a fresh clone); it stops as soon
    as it has everything, while the vehicle flies 10 s of sim time in real time."""
    proc, port = start_peer("--timeout", "60", "--set", "EKF_GPS_P_GATE=7.25", "--set", "EKF_MAG_GATE=500",
                            "--attitude", "8")
    out = tmp_path / "run"
    try:
        r = kfsitl("run", "--realtime", "--duration", "10", "--seed", "3", "--out", str(out),
                   "--mavlink-out", f"udpout:127.0.0.1:{port}", "--zenoh", "none", "--quiet", timeout=170)
    finally:
        got = finish_peer(proc, timeout=70)
    assert r.returncode == 0, r.stderr
    assert "error" not in got, got

    hb = got["heartbeat"]
    assert (hb["sys"], hb["comp"], hb["autopilot"]) == (1, 1, mavlink2.MAV_AUTOPILOT_GENERIC)
    assert hb["type"] == mavlink2.MAV_TYPE_FIXED_WING and not hb["signed"]
    assert got["ack_request_message"] == mavlink2.MAV_RESULT_ACCEPTED
    caps = got["autopilot_version"]["capabilities"]
    assert caps == CAPABILITIES and caps & mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert got["timesync"]["tc1"] > 0                          # our sim time in ns

    specs = specs_for("eskf")              # the estimator's tunables and the firmware's own (EKF_GPS_DELAY, ...)
    names = [s.name for s in specs]
    assert got["param_count"] == len(specs)
    assert sorted(got["params"]) == sorted(names)
    assert sorted(p["index"] for p in got["params"].values()) == list(range(len(specs)))
    assert all(p["type"] == mavlink2.MAV_PARAM_TYPE_REAL32 for p in got["params"].values())
    assert got["params"]["EKF_MAG_GATE"]["value"] == 5.0
    assert got["set"]["EKF_GPS_P_GATE"] == 7.25                 # applied
    assert got["set"]["EKF_MAG_GATE"] == 5.0                    # rejected: the old value comes back
    assert any("EKF_MAG_GATE" in t and "out of range" in t for t in got["statustext"]), got["statustext"]
    assert got["ack_takeoff"] == mavlink2.MAV_RESULT_UNSUPPORTED
    assert got["mission_count"] == {"count": 0, "target": 255}

    # the estimator's tunables array itself holds the new value (report.json and params.txt read it)
    rep = json.loads((out / "report.json").read_text())
    tel = rep["telemetry"]
    assert tel["params"]["EKF_GPS_P_GATE"] == 7.25 and tel["params"]["EKF_MAG_GATE"] == 5.0
    assert read_param_file(out / "params.txt", specs)["EKF_GPS_P_GATE"] == 7.25
    # ... and report.json's firmware_params says who set it (the rejected set changes nothing)
    fp = rep["firmware_params"]
    assert fp["gnss_pos_gate_sigma"] == {"value": 7.25, "unit": "σ", "origin": "ground station"}
    assert fp["mag_gate_sigma"] == {"value": 5.0, "unit": "σ", "origin": "default"}
    assert tel["gcs"]["param_sets"] == 2 and tel["gcs"]["param_sets_rejected"] == 1
    assert tel["gcs"]["timesync"] >= 1 and tel["gcs"]["commands_unsupported"] >= 1
    assert tel["inbound"]["accepted"] > 0 and tel["inbound"]["bad_crc"] == 0

    # attitude received equals the estimator's published state at that tick (estimate.csv, 9 digits)
    rows = estimate_rows(out / "estimate.csv")
    atts = got["attitude_quaternion"]
    assert len(atts) == 8
    for tb_ms, *q in atts:
        tick = (tb_ms * 1000 // 20_000 + 1) * 20_000 if (tb_ms * 1000) % 20_000 else tb_ms * 1000
        row = rows[tick]
        q_csv = [float(row[k]) for k in ("qw", "qx", "qy", "qz")]
        assert np.allclose(q, q_csv, rtol=0, atol=2e-7), (tb_ms, q, q_csv)


# ------------------------------------------------------------------------ signing

def _vehicle(port: int, key: bytes | None, tmp_path: Path, name: str):
    out = MavlinkOut(f"udpout:127.0.0.1:{port}", tlog_path=tmp_path / f"{name}.tlog", signing_key=key)
    prm = new_params(np.float64)
    prm[PRM["gate_mag"]] = 5.0
    gcs = Gcs(out, MavlinkIn(out), None, ParamTable(prm, SPECS))
    return out, gcs, prm


@pytest.mark.timeout(60)
def test_signing_rejects_peers_without_the_key_and_answers_the_one_with_it(tmp_path):
    peers = {"nokey": start_peer("--quick", "--timeout", "12"),
             "wrong": start_peer("--quick", "--timeout", "12", "--wrong-key", WRONG.hex()),
             "key": start_peer("--quick", "--timeout", "12", "--key", KEY.hex())}
    vehicles = {n: _vehicle(port, KEY, tmp_path, n) for n, (_, port) in peers.items()}
    try:
        t_us = 0
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and any(p.poll() is None for p, _ in peers.values()):
            for out, gcs, _ in vehicles.values():
                if t_us % 200_000 == 0:
                    out.heartbeat(t_us)
                gcs.poll(t_us)
            t_us += 20_000
            time.sleep(0.02)
        got = {n: finish_peer(p) for n, (p, _) in peers.items()}
    finally:
        for out, _, _ in vehicles.values():
            out.close()
    for n in peers:
        assert got[n]["heartbeat"]["signed"], n               # everything we send is signed
    assert got["key"]["ack_request_message"] == mavlink2.MAV_RESULT_ACCEPTED
    assert got["key"]["autopilot_version"]["capabilities"] == CAPABILITIES
    for n in ("nokey", "wrong"):
        assert got[n]["ack_request_message"] is None and got[n]["autopilot_version"] is None, n
    st = {n: v[1].inp.stats for n, v in vehicles.items()}
    assert st["nokey"]["rejected_unsigned"] >= 2 and st["nokey"]["accepted"] == 0
    assert st["wrong"]["rejected_bad_signature"] >= 2 and st["wrong"]["accepted"] == 0
    assert st["key"]["accepted"] >= 2 and st["key"]["signed_accepted"] == st["key"]["accepted"]
    assert st["key"]["rejected_unsigned"] == st["key"]["rejected_bad_signature"] == 0


def _signed_frame(key: bytes | None, msg, ts: int = 10**11, src=(255, 190)) -> bytes:
    enc = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    if key is not None:
        enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.timestamp = key, True, ts
    return msg.pack(enc)


def test_inbound_signature_checks_replay_and_counters():
    out = MavlinkOut(None, signing_key=KEY)
    inp = MavlinkIn(out)
    hb = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    now = out.mav.signing.timestamp
    good = _signed_frame(KEY, hb, ts=now + 100)
    assert len(inp.decode_datagram(good)) == 1
    assert inp.decode_datagram(good) == []                       # replay: same timestamp again
    assert inp.decode_datagram(_signed_frame(WRONG, hb, ts=now + 200)) == []
    assert inp.decode_datagram(_signed_frame(None, hb)) == []
    assert inp.decode_datagram(_signed_frame(KEY, hb, ts=now - 10**8)) == []   # new stream 1000 s in the past
    s = inp.stats
    assert (s["accepted"], s["signed_accepted"], s["rejected_bad_signature"], s["rejected_unsigned"]) == (1, 1, 3, 1)
    assert out.mav.signing.timestamp >= now + 100                # our send timestamp follows the newest valid one
    out.close()


def test_key_file_hex_or_passphrase_and_one_line_errors(tmp_path):
    (tmp_path / "hex").write_text(KEY.hex() + "\n")
    assert load_signing_key(tmp_path / "hex") == KEY
    (tmp_path / "pass").write_text("  correct horse \n")
    import hashlib
    assert load_signing_key(tmp_path / "pass") == hashlib.sha256(b"correct horse").digest()
    (tmp_path / "empty").write_text("\n \n")
    (tmp_path / "bin").write_bytes(b"\xff\xfe\x00")
    for name in ("empty", "bin", "missing"):
        with pytest.raises(MavlinkKeyError) as info:
            load_signing_key(tmp_path / name)
        assert "\n" not in str(info.value) and "--mavlink-key" in str(info.value)


# ------------------------------------------------------------------------ inbound decoder robustness

def test_inbound_decoder_counts_corruption_and_never_raises():
    out = MavlinkOut(None)
    inp = MavlinkIn(out)
    frame = mavlink2.MAVLink_param_request_list_message(1, 1).pack(mavlink2.MAVLink(None, 255, 190))
    two = frame + mavlink2.MAVLink_timesync_message(0, 5).pack(mavlink2.MAVLink(None, 255, 190))
    assert [m.get_type() for m in inp.decode_datagram(two)] == ["PARAM_REQUEST_LIST", "TIMESYNC"]
    assert split_frames(two)[0] == [frame, two[len(frame):]]
    flipped = bytearray(frame)
    flipped[6] ^= 0x10
    assert inp.decode_datagram(bytes(flipped)) == [] and inp.stats["bad_crc"] == 1
    assert inp.decode_datagram(frame[:-3]) == [] and inp.stats["malformed"] == 1   # truncated
    rng = np.random.default_rng(7)
    for _ in range(3000):  # random datagrams, some starting with a MAVLink magic byte
        data = bytearray(rng.integers(0, 256, rng.integers(0, 300), dtype=np.uint8).tobytes())
        if data and rng.random() < 0.5:
            data[0] = 0xFD
        inp.decode_datagram(bytes(data))
    s = inp.stats
    assert s["frames"] >= 3 and s["accepted"] >= 2
    out.close()


# ------------------------------------------------------------------------ Gcs answers, in process

class _Wire:
    """A ground station's encoder and the vehicle's tlog reader around one Gcs (no socket)."""

    def __init__(self, tmp_path: Path):
        self.path = tmp_path / "gcs.tlog"
        self.out = MavlinkOut(None, tlog_path=self.path)
        self.prm = new_params(np.float64)
        self.prm[PRM["gate_gnss_pos"]] = 5.0
        self.gcs = Gcs(self.out, MavlinkIn(self.out), None, ParamTable(self.prm, SPECS))
        self.enc = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)

    def send(self, msg, t_us: int = 1_000_000) -> None:
        for m in self.gcs.inp.decode_datagram(msg.pack(self.enc)):
            self.gcs.handle(m, t_us)

    def replies(self) -> list:
        self.out.close()
        return read_tlog(self.path)


def test_gcs_answers_commands_timesync_mission_and_param_protocol(tmp_path, isolated_mavutil):
    w = _Wire(tmp_path)
    w.send(mavlink2.MAVLink_command_long_message(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, 10))         # takeoff
    w.send(mavlink2.MAVLink_command_int_message(1, 1, 0, 183, 0, 0, 1, 1500, 0, 0, 0, 0, 0))   # do_set_servo
    w.send(mavlink2.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0))        # request AV
    w.send(mavlink2.MAVLink_command_long_message(1, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0))          # capabilities
    w.send(mavlink2.MAVLink_command_long_message(7, 1, 22, 0, 0, 0, 0, 0, 0, 0, 10))         # not for us
    w.send(mavlink2.MAVLink_timesync_message(0, 123456789), t_us=2_500_000)
    w.send(mavlink2.MAVLink_timesync_message(99, 5))                                        # an answer: ignored
    w.send(mavlink2.MAVLink_mission_request_list_message(1, 1, 0))
    w.send(mavlink2.MAVLink_param_set_message(1, 1, b"EKF_GPS_P_GATE", 12.5, 9))
    w.send(mavlink2.MAVLink_param_set_message(1, 1, b"EKF_GPS_P_GATE", float("nan"), 9))
    w.send(mavlink2.MAVLink_param_set_message(1, 1, b"EKF_GPS_P_GATE", 0.5, 9))
    w.send(mavlink2.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, 9))
    w.send(mavlink2.MAVLink_param_request_read_message(1, 1, b"EKF_GPS_P_GATE", -1))
    w.send(mavlink2.MAVLink_param_request_read_message(1, 1, b"", 99))
    assert w.prm[PRM["gate_gnss_pos"]] == 12.5
    got = w.replies()
    acks = [(m.command, m.result, m.target_system, m.target_component) for m in got if m.get_type() == "COMMAND_ACK"]
    assert acks == [(22, mavlink2.MAV_RESULT_UNSUPPORTED, 255, 190), (183, mavlink2.MAV_RESULT_UNSUPPORTED, 255, 190),
                    (512, mavlink2.MAV_RESULT_ACCEPTED, 255, 190), (520, mavlink2.MAV_RESULT_ACCEPTED, 255, 190)]
    assert [m.get_type() for m in got].count("AUTOPILOT_VERSION") == 2
    ts = [m for m in got if m.get_type() == "TIMESYNC"]
    assert [(m.tc1, m.ts1) for m in ts] == [(2_500_000_000, 123456789)]
    mc = [m for m in got if m.get_type() == "MISSION_COUNT"]
    assert [(m.count, m.target_system) for m in mc] == [(0, 255)]
    pv = [(m.param_id, m.param_value) for m in got if m.get_type() == "PARAM_VALUE"]
    assert pv == [("EKF_GPS_P_GATE", 12.5)] * 4                  # set, two rejected (old value), read
    texts = [m.text for m in got if m.get_type() == "STATUSTEXT"]
    assert len(texts) == 3 and all("EKF_GPS_P_GATE" in t and "out of range" in t for t in texts[:2])
    assert "NO_SUCH_PARAM" in texts[2] and "unknown" in texts[2]     # an unknown name: STATUSTEXT, no PARAM_VALUE
    assert w.gcs.stats["not_for_us"] == 1 and w.gcs.stats["param_unknown"] == 2
    assert w.gcs.stats["handler_errors"] == 0


def test_param_request_list_is_sent_in_bounded_batches(tmp_path, isolated_mavutil):
    w = _Wire(tmp_path)
    w.send(mavlink2.MAVLink_param_request_list_message(1, 1))
    w.gcs.poll(0)
    assert w.gcs.stats["param_values_sent"] == 8
    w.gcs.poll(20_000)
    assert w.gcs.stats["param_values_sent"] == len(SPECS)
    got = [m for m in w.replies() if m.get_type() == "PARAM_VALUE"]
    assert [m.param_index for m in got] == list(range(len(SPECS)))
    assert {m.param_count for m in got} == {len(SPECS)}
    assert all(len(m.param_id) <= 16 for m in got)


# ------------------------------------------------------------------------ stream table of a lockstep run

@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tele")
    r = kfsitl("run", "--duration", "4", "--seed", "2", "--out", str(out), "--mavlink-out", "none",
               "--zenoh", "none", "--quiet")
    assert r.returncode == 0, r.stderr
    return out


RATES = {"HEARTBEAT": 1, "ATTITUDE": 50, "ATTITUDE_QUATERNION": 50, "ODOMETRY": 25, "LOCAL_POSITION_NED": 10,
         "GLOBAL_POSITION_INT": 10, "GPS_RAW_INT": 5, "VFR_HUD": 4, "ESTIMATOR_STATUS": 2, "EKF_STATUS_REPORT": 2,
         "SYS_STATUS": 1, "SYSTEM_TIME": 1, "HOME_POSITION": 1, "EXTENDED_SYS_STATE": 1, "BATTERY_STATUS": 1}


def test_stream_table_rates_and_payloads(lockstep_run, isolated_mavutil):
    msgs = read_tlog(lockstep_run / "telemetry.tlog")
    rep = json.loads((lockstep_run / "report.json").read_text())
    t_align = min(round(m._timestamp * 1e6) for m in msgs if m.get_type() == "ATTITUDE")
    by: dict[str, list] = {}
    for m in msgs:
        by.setdefault(m.get_type(), []).append(m)
    for name, hz in RATES.items():
        stamps = np.array([round(m._timestamp * 1e6) for m in by[name]])
        gaps = np.diff(stamps)
        assert len(stamps) >= 2 and np.all(gaps == 1_000_000 // hz), name   # every period, on its grid
        assert rep["telemetry"]["streams_sent"][name] == len(stamps)
        if name not in ("HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "ESTIMATOR_STATUS", "EKF_STATUS_REPORT",
                        "GPS_RAW_INT", "EXTENDED_SYS_STATE", "BATTERY_STATUS"):
            assert stamps[0] >= t_align - 20_000, name                # estimate streams wait for alignment
    rows = estimate_rows(lockstep_run / "estimate.csv")
    # ATTITUDE vs estimate.csv at the same tick
    for m in by["ATTITUDE_QUATERNION"][::10]:
        row = rows[round(m._timestamp * 1e6)]
        assert np.allclose([m.q1, m.q2, m.q3, m.q4], [float(row[k]) for k in ("qw", "qx", "qy", "qz")], atol=2e-7)
    # LOCAL_POSITION_NED vs estimate.csv; GLOBAL_POSITION_INT vs pymap3d's conversion of the same NED
    from hil.scenario import load_scenario

    sc = load_scenario("cruise")
    home = (sc["home"]["lat_deg"], sc["home"]["lon_deg"], sc["home"]["alt_m"])
    for m in by["LOCAL_POSITION_NED"][::5]:
        row = rows[round(m._timestamp * 1e6)]
        assert np.allclose([m.x, m.y, m.z, m.vx, m.vy, m.vz],
                           [float(row[k]) for k in ("pn_m", "pe_m", "pd_m", "vn_mps", "ve_mps", "vd_mps")],
                           rtol=1e-6, atol=1e-5)
    for m in by["GLOBAL_POSITION_INT"][::5]:
        row = rows[round(m._timestamp * 1e6)]
        n, e, d = (float(row[k]) for k in ("pn_m", "pe_m", "pd_m"))
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, *home)
        assert (m.lat, m.lon, m.alt) == (round(lat * 1e7), round(lon * 1e7), round(alt * 1000))
        assert m.relative_alt == round(-d * 1000)
    for m in by["SYSTEM_TIME"]:
        assert m.time_unix_usec == SIM_EPOCH_UNIX_US + round(m._timestamp * 1e6)
    es = by["ESTIMATOR_STATUS"][-1]
    assert es.flags & mavlink2.ESTIMATOR_ATTITUDE and es.flags & mavlink2.ESTIMATOR_POS_HORIZ_ABS
    assert 0.0 <= es.pos_horiz_ratio < 1.0 and es.pos_horiz_accuracy > 0
    ekf = by["EKF_STATUS_REPORT"]
    assert ekf[0].flags & 1024 and not ekf[-1].flags & 1024      # EKF_UNINITIALIZED until aligned
    gps = by["GPS_RAW_INT"][-1]
    assert gps.fix_type == 3 and gps.satellites_visible > 4 and abs(gps.lat - home[0] * 1e7) < 1e5
    od = by["ODOMETRY"][-1]
    assert od.frame_id == mavlink2.MAV_FRAME_LOCAL_NED and od.child_frame_id == mavlink2.MAV_FRAME_BODY_FRD
    assert od.vx > 40 and all(od.pose_covariance[k] > 0 for k in (0, 6, 11, 15, 18, 20))
    assert math.isnan(od.velocity_covariance[0])
    texts = [m.text for m in by["STATUSTEXT"]]
    assert texts == ["EKF: aligned"]


def test_set_message_interval_rounds_to_whole_ticks(tmp_path, isolated_mavutil):
    from estimator.eskf.filter import EskfConfig
    from firmware_sim.estimator_task import EstimatorTask
    from firmware_sim.telemetry import TelemetryTask

    est = EstimatorTask("eskf", np.float64, EskfConfig())     # real, not aligned: attitude streams wait
    path = tmp_path / "r.tlog"
    out = MavlinkOut(None, tlog_path=path)
    tele = TelemetryTask(est, out)
    hb, st = mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME
    assert tele.set_interval(hb, 2_499, 0) and tele.interval_us(hb) == 2_000
    assert tele.set_interval(hb, 2_500, 0) and tele.interval_us(hb) == 3_000   # half a tick rounds up
    assert tele.set_interval(hb, 1, 0) and tele.interval_us(hb) == 1_000       # at least one tick
    assert tele.set_interval(st, -1, 0) and tele.interval_us(st) == -1         # off
    assert not tele.set_interval(999, 1000, 0) and not tele.set_interval(hb, -5, 0)
    assert not tele.set_interval(hb, float("nan"), 0)
    for t in range(0, 50_000, 1000):
        tele.tick(t)
    assert tele.set_interval(st, 0, 50_000) and tele.interval_us(st) == 1_000_000  # default again
    out.close()
    got = [(m.get_type(), round(m._timestamp * 1e6)) for m in read_tlog(path)]
    hbs = [t for name, t in got if name == "HEARTBEAT"]
    assert hbs == list(range(0, 50_000, 1000))
    assert not [1 for name, _ in got if name in ("SYSTEM_TIME", "ATTITUDE")]


def test_ned_to_geodetic_matches_pymap3d():
    rng = np.random.default_rng(3)
    for lat0, lon0, h0 in ((47.4, 8.5, 500.0), (-33.9, 151.2, 10.0), (78.2, 15.6, 30.0)):
        f = NedToGeodetic(lat0, lon0, h0)
        for n, e, d in rng.uniform([-5e4, -5e4, -3e3], [5e4, 5e4, 3e2], (50, 3)):
            lat, lon, h = f(n, e, d)
            ref = pymap3d.ned2geodetic(n, e, d, lat0, lon0, h0)
            assert abs(lat - ref[0]) < 1e-10 and abs(lon - ref[1]) < 1e-10 and abs(h - ref[2]) < 1e-5


# ------------------------------------------------------------------------ parameters and files

def test_param_table_applies_live_and_rejects_with_nothing_changed():
    prm = new_params(np.float32)
    prm[PRM["gate_mag"]] = 5.0
    t = ParamTable(prm, SPECS)
    assert t.set("EKF_MAG_GATE", 3.3) == f32(3.3) and prm[PRM["gate_mag"]] == np.float32(3.3)
    for bad in (0.5, 101.0, float("nan"), float("inf"), 1e300):
        with pytest.raises(ParamError) as info:
            t.set("EKF_MAG_GATE", bad)
        assert "\n" not in str(info.value)
        assert prm[PRM["gate_mag"]] == np.float32(3.3)
    with pytest.raises(ParamError):
        t.set("EKF_NOPE", 1.0)
    assert t.n_set == 1 and t.n_rejected == 6
    assert all(len(s.name) <= 16 for s in specs_for("mekf"))
    assert {s.name for s in specs_for("mekf")} > {s.name for s in SPECS}


def test_param_file_round_trip_and_errors_name_the_line(tmp_path):
    vals = {"EKF_GPS_P_GATE": f32(6.1), "EKF_GYR_NOISE": f32(4.887e-5)}
    write_param_file(tmp_path / "p.txt", vals)
    assert read_param_file(tmp_path / "p.txt", SPECS) == vals
    (tmp_path / "mp.params").write_text("EKF_MAG_GATE,4\n# comment\n\nEKF_BARO_GATE 6  # trailing\n")
    assert read_param_file(tmp_path / "mp.params", SPECS) == {"EKF_MAG_GATE": 4.0, "EKF_BARO_GATE": 6.0}
    cases = {"EKF_MAG_GATE 4\nEKF_NOPE 1\n": "line 2: unknown parameter 'EKF_NOPE'",
             "EKF_MAG_GATE 400\n": "line 1: EKF_MAG_GATE = 400 is out of range [1, 100]",
             "EKF_MAG_GATE four\n": "line 1: EKF_MAG_GATE value 'four' is not a number",
             "\n\nEKF_MAG_GATE\n": "line 3: expected",
             "EKF_MAG_GATE 4\nEKF_MAG_GATE 5\n": "line 2: EKF_MAG_GATE is set twice",
             "EKF_MAG_GATE nan\n": "out of range"}
    for text, want in cases.items():
        (tmp_path / "bad").write_text(text)
        with pytest.raises(ParamFileError) as info:
            read_param_file(tmp_path / "bad", SPECS)
        assert want in str(info.value) and "\n" not in str(info.value), (text, str(info.value))


@pytest.mark.timeout(60)
def test_cli_bad_params_or_key_file_exit_2_with_one_line(tmp_path):
    (tmp_path / "bad.params").write_text("EKF_GPS_P_GATE 7\nEKF_GPS_P_GATE x\n")
    (tmp_path / "empty.key").write_text("")
    for flag, path, want in (("--params", tmp_path / "bad.params", "line 2"),
                             ("--params", tmp_path / "missing", "cannot read"),
                             ("--mavlink-key", tmp_path / "empty.key", "empty")):
        r = kfsitl("run", "--duration", "1", flag, str(path), "--mavlink-out", "none", "--out", str(tmp_path / "o"))
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("kfsitl: error: ") and want in lines[0], r.stderr


def test_f32_is_the_wire_value():
    assert f32(0.1) == struct.unpack("<f", struct.pack("<f", 0.1))[0]
    assert math.isinf(f32(1e300))


def test_statustext_follows_health_transitions(tmp_path, isolated_mavutil):
    from firmware_sim.health import ESTIMATOR_ATTITUDE as ATT
    from firmware_sim.health import ESTIMATOR_GPS_GLITCH as GLITCH
    from firmware_sim.health import ESTIMATOR_POS_HORIZ_ABS as POS
    from firmware_sim.health import NUMERIC_NONFINITE_INPUT as NONFINITE
    from firmware_sim.health import Health

    w = _Wire(tmp_path)
    h = Health()
    w.gcs.health = h
    for t, bits in ((400_000, ATT), (600_000, ATT | POS), (26_200_000, ATT), (45_200_000, ATT | POS),
                    (50_000_000, ATT | POS | GLITCH | NONFINITE)):
        h.transitions.append((t, bits))   # what Health.evaluate appends; Gcs reads it at its next poll
        w.gcs.poll(t + 20_000)
    w.gcs.poll(60_000_000)                # no new transition: nothing sent
    got = [(round(m._timestamp * 1e6), m.severity, m.text) for m in w.replies() if m.get_type() == "STATUSTEXT"]
    assert got == [(420_000, mavlink2.MAV_SEVERITY_INFO, "EKF: aligned"),
                   (26_220_000, mavlink2.MAV_SEVERITY_WARNING, "EKF: GNSS lost"),
                   (45_220_000, mavlink2.MAV_SEVERITY_INFO, "EKF: GNSS regained"),
                   (50_020_000, mavlink2.MAV_SEVERITY_WARNING, "EKF: GNSS glitch, fix rejected"),
                   (50_020_000, mavlink2.MAV_SEVERITY_ERROR, "EKF: numeric fault nonfinite_input")]


def test_gcs_message_interval_commands_drive_the_stream_table(tmp_path, isolated_mavutil):
    from estimator.eskf.filter import EskfConfig
    from firmware_sim.estimator_task import EstimatorTask
    from firmware_sim.telemetry import TelemetryTask

    w = _Wire(tmp_path)
    est = EstimatorTask("eskf", np.float64, EskfConfig())     # real, not yet aligned
    w.gcs.tele = TelemetryTask(est, w.out)
    hb, att, st = (mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_ATTITUDE,
                   mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME)
    w.send(mavlink2.MAVLink_command_long_message(1, 1, 511, 0, hb, 100_400, 0, 0, 0, 0, 0), t_us=0)  # → 100 ms
    w.send(mavlink2.MAVLink_command_long_message(1, 1, 511, 0, st, -1, 0, 0, 0, 0, 0), t_us=0)       # off
    w.send(mavlink2.MAVLink_command_long_message(1, 1, 511, 0, 12345, 1000, 0, 0, 0, 0, 0), t_us=0)  # not ours
    w.send(mavlink2.MAVLink_command_long_message(1, 1, 510, 0, hb, 0, 0, 0, 0, 0, 0), t_us=0)        # get
    w.send(mavlink2.MAVLink_command_long_message(1, 1, 512, 0, att, 0, 0, 0, 0, 0, 0), t_us=0)       # not aligned
    w.send(mavlink2.MAVLink_command_long_message(1, 1, 512, 0, hb, 0, 0, 0, 0, 0, 0), t_us=0)        # once now
    for t in range(1000, 1_000_001, 1000):
        w.gcs.tele.tick(t)
    got = w.replies()
    acks = [(m.command, m.result) for m in got if m.get_type() == "COMMAND_ACK"]
    assert acks == [(511, mavlink2.MAV_RESULT_ACCEPTED), (511, mavlink2.MAV_RESULT_ACCEPTED),
                    (511, mavlink2.MAV_RESULT_DENIED), (510, mavlink2.MAV_RESULT_ACCEPTED),
                    (512, mavlink2.MAV_RESULT_TEMPORARILY_REJECTED), (512, mavlink2.MAV_RESULT_ACCEPTED)]
    mi = [(m.message_id, m.interval_us) for m in got if m.get_type() == "MESSAGE_INTERVAL"]
    assert mi == [(hb, 100_000)]
    hbs = [round(m._timestamp * 1e6) for m in got if m.get_type() == "HEARTBEAT"]
    assert hbs == [0] + list(range(100_000, 1_000_001, 100_000))   # the requested one, then every 100 ms
    assert not [m for m in got if m.get_type() == "SYSTEM_TIME"]


def _tlog_frames(path: Path) -> list[bytes]:
    data, i, frames = path.read_bytes(), 0, []
    while i < len(data):
        i += 8                                                   # big-endian µs stamp
        size = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        frames.append(data[i:i + size])
        i += size
    return frames


@pytest.mark.timeout(120)
def test_cli_mavlink_key_signs_every_frame_and_keeps_payloads(lockstep_run, tmp_path):
    """The same run as ``lockstep_run`` with a key: every frame signed, header and payload unchanged."""
    import hashlib

    (tmp_path / "k").write_text("kfsitl test passphrase\n")
    key = hashlib.sha256(b"kfsitl test passphrase").digest()
    r = kfsitl("run", "--duration", "4", "--seed", "2", "--out", str(tmp_path / "signed"), "--mavlink-out", "none",
               "--zenoh", "none", "--quiet", "--mavlink-key", str(tmp_path / "k"))
    assert r.returncode == 0, r.stderr
    plain = _tlog_frames(lockstep_run / "telemetry.tlog")
    signed = _tlog_frames(tmp_path / "signed" / "telemetry.tlog")
    assert len(plain) == len(signed) > 100
    for p, s in zip(plain, signed, strict=True):
        assert s[2] & 1 and not p[2] & 1                         # incompat flag "signed"
        assert s[3:-15] == p[3:-2]                               # seq, ids, message id and payload unchanged
        assert hashlib.sha256(key + s[:-6]).digest()[:6] == s[-6:]   # MAVLink 2 signature, checked by hand
    rep = json.loads((tmp_path / "signed" / "report.json").read_text())
    assert rep["telemetry"]["signing"] is True


def test_every_one_and_two_bit_flip_of_an_inbound_frame_is_rejected():
    """Exhaustive 1- and 2-bit flips (and 2,000 seeded 3-bit flips) of a PARAM_SET frame: none is accepted.

    Every byte after the magic is covered by the X.25 CRC (with the message's CRC extra), whose Hamming
    distance of 4 at these lengths catches every 1-3-bit error; flips of the length or flag byte move the
    frame boundary and are rejected as truncated or malformed. Enumerated, so the outcome is fixed."""
    out = MavlinkOut(None)
    inp = MavlinkIn(out)
    frame = mavlink2.MAVLink_param_set_message(1, 1, b"EKF_GPS_P_GATE", 7.25, 9).pack(mavlink2.MAVLink(None, 255, 190))
    assert len(inp.decode_datagram(frame)) == 1
    nbits = 8 * (len(frame) - 1)                                 # the magic byte is not CRC-covered

    def flipped(*bits):
        b = bytearray(frame)
        for k in bits:
            b[1 + k // 8] ^= 1 << (k % 8)
        return bytes(b)

    rng = np.random.default_rng(11)
    triples = [tuple(rng.choice(nbits, 3, replace=False)) for _ in range(2000)]
    variants = [(k,) for k in range(nbits)] + [(i, j) for i in range(nbits) for j in range(i)] + triples
    accepted = [v for v in variants if inp.decode_datagram(flipped(*v))]
    assert accepted == []
    s = inp.stats
    refused = s["bad_crc"] + s["malformed"] + s["unknown"] + s["bad_length"] + s["bad_incompat"]
    assert s["accepted"] == 1 and refused >= len(variants)
    out.close()


# ------------------------------------------------------------------------ what ground stations check (issue 12 item 8)

def _by_type(msgs) -> dict[str, list]:
    by: dict[str, list] = {}
    for m in msgs:
        by.setdefault(m.get_type(), []).append(m)
    return by


def test_sys_status_has_no_fence_and_consistent_sensor_bits(lockstep_run, isolated_mavutil):
    """MAVProxy says "fence breach" when the GEOFENCE health bit is clear: absent means not failed, so set."""
    by = _by_type(read_tlog(lockstep_run / "telemetry.tlog"))
    ours = (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_AHRS
            | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY)
    fence = mavlink2.MAV_SYS_STATUS_GEOFENCE
    for m in by["SYS_STATUS"]:
        assert m.onboard_control_sensors_health & fence              # MAVProxy's fence module: no breach
        assert not (m.onboard_control_sensors_present | m.onboard_control_sensors_enabled) & fence
        assert m.onboard_control_sensors_present == ours and m.onboard_control_sensors_enabled == ours
        assert m.onboard_control_sensors_health & ~(ours | fence) == 0
    from firmware_sim.battery import BatteryModel

    model = BatteryModel()
    for m in by["SYS_STATUS"]:
        st = model.state(round(m._timestamp * 1e6))
        assert (m.voltage_battery, m.current_battery, m.battery_remaining) == (
            round(st["voltage_v"] * 1000), round(st["current_a"] * 100), round(st["remaining"] * 100))
    last = by["SYS_STATUS"][-1].onboard_control_sensors_health
    assert last & mavlink2.MAV_SYS_STATUS_AHRS and last & mavlink2.MAV_SYS_STATUS_SENSOR_GPS   # aligned, fused
    assert not by["SYS_STATUS"][0].onboard_control_sensors_health & mavlink2.MAV_SYS_STATUS_AHRS  # before alignment


def test_heartbeat_mode_reads_as_a_named_mode(lockstep_run, isolated_mavutil):
    hbs = _by_type(read_tlog(lockstep_run / "telemetry.tlog"))["HEARTBEAT"]
    for m in hbs:
        assert m.base_mode == mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and m.custom_mode == 0
        assert not m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED          # no actuator is commanded
        assert mavutil.mode_string_v10(m) == "MANUAL"                         # what MAVProxy prints (fixed wing)


def test_gps_raw_int_accuracies_come_from_the_fix(lockstep_run, isolated_mavutil):
    by = _by_type(read_tlog(lockstep_run / "telemetry.tlog"))
    for m in by["GPS_RAW_INT"]:
        assert m.eph != 65535 and m.epv != 65535
        assert m.h_acc > 0 and m.v_acc > 0 and m.vel_acc > 0
        assert m.eph == round(m.h_acc / 10) and m.epv == round(m.v_acc / 10)     # cm from mm
    # VFR_HUD throttle stays 0: the firmware commands no actuators (documented)
    assert {m.throttle for m in by["VFR_HUD"]} == {0}


def test_extended_sys_state_and_battery_status_streams(lockstep_run, isolated_mavutil):
    from firmware_sim.battery import BatteryModel

    by = _by_type(read_tlog(lockstep_run / "telemetry.tlog"))
    t_align = min(round(m._timestamp * 1e6) for m in by["ATTITUDE"])
    states = [(round(m._timestamp * 1e6), m.landed_state, m.vtol_state) for m in by["EXTENDED_SYS_STATE"]]
    assert states and all(v == mavlink2.MAV_VTOL_STATE_UNDEFINED for _, _, v in states)
    for t, landed, _ in states:      # cruise at 300 m AGL and 100 kt: in the air once there is an estimate
        want = mavlink2.MAV_LANDED_STATE_UNDEFINED if t < t_align else mavlink2.MAV_LANDED_STATE_IN_AIR
        assert landed == want, (t, landed)
    assert states[-1][1] == mavlink2.MAV_LANDED_STATE_IN_AIR
    model = BatteryModel()
    for m in by["BATTERY_STATUS"]:
        want = model.battery_status(round(m._timestamp * 1e6))
        assert m.to_dict() == {**want.to_dict(), "voltages": list(want.voltages),
                               "voltages_ext": list(want.voltages_ext)}
        assert m.battery_remaining == 100 and m.current_battery == 800 and m.voltages[4] == 65535


def _short_run_messages(tmp_path: Path, scenario: str, duration_s: str) -> dict[str, list]:
    """A quiet lockstep run of ``scenario``; its tlog's messages by type."""
    out = tmp_path / scenario
    r = kfsitl("run", "--scenario", scenario, "--duration", duration_s, "--out", str(out), "--mavlink-out", "none",
               "--zenoh", "none", "--quiet")
    assert r.returncode == 0, r.stderr
    return _by_type(read_tlog(out / "telemetry.tlog"))


@pytest.mark.timeout(120)
def test_static_vehicle_reads_on_ground(tmp_path, isolated_mavutil):
    by = _short_run_messages(tmp_path, "static", "4")
    assert by["EXTENDED_SYS_STATE"][-1].landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND


@pytest.mark.timeout(180)
def test_multirotor_announces_itself_as_a_quadrotor(tmp_path, isolated_mavutil):
    """The F450 is a quadrotor on the wire (HEARTBEAT type, so ground stations pick multirotor modes)."""
    hbs = _short_run_messages(tmp_path, "hover_box", "3")["HEARTBEAT"]
    assert hbs and {m.type for m in hbs} == {mavlink2.MAV_TYPE_QUADROTOR}
    assert mavutil.mode_string_v10(hbs[-1]) == "STABILIZE"


def _ftp(seq: int, session: int, opcode: int, data: bytes = b"", offset: int = 0):
    hdr = struct.pack("<HBBBBBBI", seq, session, opcode, len(data), 0, 0, 0, offset) + data
    return mavlink2.MAVLink_file_transfer_protocol_message(0, 1, 1, list(hdr.ljust(251, b"\0")))


def test_ftp_requests_get_an_immediate_nak(tmp_path, isolated_mavutil):
    """MAVProxy's param download opens @PARAM/param.pck by MAVFTP; a Nak makes it fall back at once."""
    w = _Wire(tmp_path)
    w.send(_ftp(7, 3, 4, b"@PARAM/param.pck\0"))        # OpenFileRO
    w.send(_ftp(8, 3, 3, b"/\0"))                       # ListDirectory
    w.send(_ftp(9, 3, 15, offset=239))                  # BurstReadFile: no session
    w.send(_ftp(10, 3, 6, b"x\0"))                      # CreateFile: not supported
    w.send(_ftp(11, 3, 2))                              # ResetSessions: Ack
    w.send(_ftp(12, 3, 129, b"\x0a"))                   # a Nak (a reply): not answered
    w.send(_ftp(13, 3, 50))                             # unknown opcode
    replies = [m for m in w.replies() if m.get_type() == "FILE_TRANSFER_PROTOCOL"]
    got = []
    for m in replies:
        assert (m.target_system, m.target_component, len(m.payload)) == (255, 190, 251)
        seq, session, opcode, size, req, _burst, _pad, offset = struct.unpack("<HBBBBBBI", bytes(m.payload[:12]))
        got.append((seq, session, opcode, req, size, bytes(m.payload[12:12 + size]), offset))
    assert got == [(8, 3, 129, 4, 1, b"\x0a", 0), (9, 3, 129, 3, 1, b"\x0a", 0), (10, 3, 129, 15, 1, b"\x04", 239),
                   (11, 3, 129, 6, 1, b"\x07", 0), (12, 3, 128, 2, 0, b"", 0), (14, 3, 129, 50, 1, b"\x07", 0)]
    assert w.gcs.stats["ftp_requests"] == 6 and w.gcs.stats["handler_errors"] == 0


def test_request_message_245_is_answered(tmp_path, isolated_mavutil):
    from estimator.eskf.filter import EskfConfig
    from firmware_sim.estimator_task import EstimatorTask
    from firmware_sim.telemetry import TelemetryTask

    w = _Wire(tmp_path)
    w.gcs.tele = TelemetryTask(EstimatorTask("eskf", np.float64, EskfConfig()), w.out)   # not aligned yet
    for mid in (mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS):
        w.send(mavlink2.MAVLink_command_long_message(1, 1, 512, 0, mid, 0, 0, 0, 0, 0, 0), t_us=0)
    got = w.replies()
    assert [(m.command, m.result) for m in got if m.get_type() == "COMMAND_ACK"] == [
        (512, mavlink2.MAV_RESULT_ACCEPTED)] * 2
    ess = [m for m in got if m.get_type() == "EXTENDED_SYS_STATE"]
    assert [m.landed_state for m in ess] == [mavlink2.MAV_LANDED_STATE_UNDEFINED]     # no estimate yet
    assert [m.get_type() for m in got].count("BATTERY_STATUS") == 1
