"""Replay of the shared real and SITL PX4 logs through the firmware (issue 14), scored against each log's
reference: attitude_estimator_q (the 2016 hand-moved board), EKF2 (the static CubeOrange), ground truth
(the two SITL logs, with EKF2 scored beside ours). Logs in ../shared/data/ulog/; each test skips with the
reason when its log is absent.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.estimator_task import FILTERS
from replay.run import ReplayOptions, replay
from replay.ulog_reader import read_log

ULOG = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "ulog"
AUAV = ULOG / "pyulog_sample_auavx21_2016.ulg"
CUBE = ULOG / "pyulog_sample_log_small_cubeorange.ulg"
SITL_GT = (ULOG / "sitl_6ba1abc7_with_groundtruth.ulg", ULOG / "sitl_pyulog_tagged_with_groundtruth.ulg")
TAKEOFF = ULOG / "sitl_pyulog_px4_events_takeoff.ulg"
_cache: dict = {}


def _log(path: Path):
    if not path.is_file():
        pytest.skip(f"shared PX4 log not present: {path}")
    if path not in _cache:
        _cache[path] = read_log(path)
    return _cache[path]


@pytest.mark.parametrize("flt", ["eskf", "mekf"])
def test_auavx21_hand_moved_board_against_attitude_estimator_q(flt):
    """No GNSS, no baro: the ESKF aligns from accel + mag and holds a constant-position pseudo-measurement;
    the MEKF gets a zero-velocity fix. Roll and pitch within 1.5° RMS of the onboard q estimator."""
    log = _log(AUAV)
    assert not log.has_fix and log.imu.source == "sensor_combined" and 240 < log.imu.rate_hz() < 256
    c = replay(log, ReplayOptions(filter=flt)).compare
    assert c["reference"] == "attitude_estimator_q"
    assert c["samples"] > 6000                      # 64 s of 10 ms rows after the 5 s window
    assert c["roll_rms_deg"] <= 1.5 and c["pitch_rms_deg"] <= 1.5, c
    assert "no GNSS fix: position not scored" in c["notes"]
    assert "position_horizontal_rms_m" not in c
    assert c["no_gnss_aid"]["pseudo_measurements"] > 300
    if flt == "eskf":
        assert c["no_gnss_aid"]["aligned_without_gnss"]
    # the hand motion (up to 3.3 rad/s) is in the log's first 6 s: score it too (measured: ESKF 0.59 / 0.85,
    # MEKF 0.09 / 0.13)
    m = replay(log, ReplayOptions(filter=flt, convergence_s=2.0)).compare
    assert m["roll_rms_deg"] <= 1.5 and m["pitch_rms_deg"] <= 1.5, m


ESKF15_CUBE = pytest.mark.xfail(strict=True, reason=(
    "open: eskf15 pitch RMS 0.58 deg against EKF2 (threshold 0.5). Cause: the board's field moves by "
    "0.005-0.008 gauss while it sits still, and our filters fuse it in 3-D, so it tilts them (y gyro bias "
    "walks to -0.0013 rad/s); EKF2 (EKF2_MAG_TYPE 0) fuses only a heading on the ground. With the mag "
    "frozen at its mean the ESKF gives 0.05/0.04 deg and the mean gyro as its bias. Fix: map "
    "EKF2_MAG_TYPE to a heading-only mode (the ESKF has one, mag_mode 1; InEKF/UKF-M have none)"))


@pytest.mark.parametrize("flt", [pytest.param(f, marks=ESKF15_CUBE) if f == "eskf15" else f for f in sorted(FILTERS)])
def test_cubeorange_static_every_filter_against_ekf2_with_gyro_bias(flt):
    """Static on the ground: roll/pitch within 0.5° of EKF2, and the static roll gyro bias (the mean gyro of a
    board at rest, 0.0045 rad/s; EKF2's own estimate is 0.0046) recovered within 0.001 rad/s. The pitch
    axis' 0.0003 rad/s is not asserted: the disturbed field moves the 3-D-mag filters' y bias by up to
    0.0018 rad/s in this 6.5 s log (see ESKF15_CUBE)."""
    log = _log(CUBE)
    c = replay(log, ReplayOptions(filter=flt)).compare
    assert c["reference"] == "ekf2" and c["samples"] >= 140
    assert c["roll_rms_deg"] <= 0.5 and c["pitch_rms_deg"] <= 0.5, c
    mean_gyro = log.imu.cols["gyro_rps"].mean(axis=0)
    assert abs(mean_gyro[0] - 0.0045) < 0.0005            # the log's static bias, independent of the filter
    b = np.array(c["gyro_bias_rps"])
    assert abs(b[0] - mean_gyro[0]) < 0.001, (b, mean_gyro)
    # EKF2 never used this receiver (eph 3.3 m, speed accuracy 0.5–0.7 m/s: its checks failed)
    assert c["gnss_checks"]["applied"] and c["gnss_checks"]["used"] == 0
    # every aid is fused (the UKF-M once rejected all: a singular P from the no-GNSS alignment), and its
    # innovations recorded
    for kind, v in c["sensors"].items():
        assert v["fused"] > 0.9 * (v["fused"] + v["rejected"]) and v["recorded"] == v["fused"], (kind, v)


@pytest.mark.parametrize("path", SITL_GT, ids=lambda p: p.stem)
@pytest.mark.parametrize("flt", sorted(FILTERS))
def test_sitl_logs_against_ground_truth_with_ekf2_beside(path, flt):
    log = _log(path)
    c = replay(log, ReplayOptions(filter=flt)).compare
    assert c["reference"] == "groundtruth"
    assert c["roll_rms_deg"] <= 0.5 and c["pitch_rms_deg"] <= 0.5, c
    e = c["ekf2_vs_reference"]
    assert e["samples"] > 100 and all(math.isfinite(e[k]) for k in ("roll_rms_deg", "pitch_rms_deg", "yaw_rms_deg"))
    if flt != "mekf":                                   # GNSS used: position against the ground truth
        assert c["position_horizontal_rms_m"] < 0.5


@pytest.mark.parametrize("flt", sorted(FILTERS))
def test_takeoff_log_completes_for_every_filter(flt):
    log = _log(TAKEOFF)
    r = replay(log, ReplayOptions(filter=flt))
    ok = np.all(np.isfinite(r.est["q"]), axis=1)
    assert ok.sum() > 0.9 * len(ok)
    assert np.all(np.isfinite(r.est["q"][np.flatnonzero(ok)[0]:]))     # finite from alignment to the end
    assert r.fw_report["numeric"]["nonfinite_checks"] == 0
    c = r.compare
    assert c["samples"] > 2000 and math.isfinite(c["roll_rms_deg"])


def test_gnss_delay_parameter_changes_the_gnss_innovations():
    """The takeoff log climbs to ~2 m: stamping its fixes with another delay than EKF2_GPS_DELAY (110 ms)
    moves their vertical velocity against the IMU and changes the innovation RMS (measured: 0.228, 0.224,
    0.245 m/s for 0, 110, 400 ms); the log's own delay gives the smallest."""
    log = _log(TAKEOFF)
    assert log.params["EKF2_GPS_DELAY"] == pytest.approx(110.0)
    rms = {}
    for delay_ms in (0.0, 110.0, 400.0):
        c = replay(log, ReplayOptions(filter="eskf", ekf2_overrides={"EKF2_GPS_DELAY": delay_ms})).compare
        assert c["inputs"]["params"]["gnss_delay_us"]["value"] == int(delay_ms * 1000)
        rms[delay_ms] = c["sensors"]["gnss_vel"]["innovation_rms"][2]
    assert rms[400.0] > 1.05 * rms[110.0] and rms[0.0] > rms[110.0], rms


def test_cli_writes_the_run_columns_and_strict_json(tmp_path, capsys):
    from tools.cli import main

    _log(CUBE)
    out = tmp_path / "out"
    assert main(["replay", str(CUBE), "--out", str(out), "--quiet"]) == 0
    for name in ("compare.json", "estimate.csv", "reference.csv", "attitude.png", "telemetry.tlog"):
        assert (out / name).is_file(), name
    c = json.loads((out / "compare.json").read_text())
    assert all(isinstance(c[k], float) for k in ("roll_rms_deg", "pitch_rms_deg", "yaw_rms_deg"))
    assert isinstance(c["samples"], int) and c["window_s"][0] == 5.0 and 190 < c["imu_rate_hz"] < 210
    assert c["inputs"]["params"]["gnss_delay_us"] == {"value": 110000, "from": ["EKF2_GPS_DELAY"], "source": "log"}
    head = (out / "estimate.csv").read_text().splitlines()[0]
    assert head.startswith("t_us,roll_deg,pitch_deg,yaw_deg,qw,qx,qy,qz,pn_m") and head.endswith("sigma_pd_m")
    assert (out / "reference.csv").read_text().splitlines()[0].endswith("vd_mps")


def test_cli_filter_all_writes_one_compare_per_filter_and_the_table(tmp_path):
    from tools.cli import main

    _log(CUBE)
    out = tmp_path / "all"
    assert main(["replay", str(CUBE), "--filter", "all", "--out", str(out), "--quiet"]) == 0
    rows = [ln for ln in (out / "compare.md").read_text().splitlines() if ln.startswith("| ") and "---" not in ln]
    from firmware_sim.estimator_task import FILTER_ALIASES

    ran = sorted(set(FILTERS) - set(FILTER_ALIASES))          # an alias (ukfm = ukf) is not replayed twice
    assert [r.split("|")[1].strip() for r in rows[1:]] == ran and "ukfm" not in ran and "ukf" in ran
    for f in ran:
        c = json.loads((out / f / "compare.json").read_text())
        assert c["filter"] == f and c["reference"] == "ekf2" and isinstance(c["roll_rms_deg"], float)


def test_from_to_window_and_convergence(tmp_path):
    log = _log(TAKEOFF)
    r = replay(log, ReplayOptions(filter="eskf", from_s=5.0, to_s=20.0, convergence_s=8.0))
    t0 = log.imu.t_us[0] - r.compare["inputs"]["time_origin_us"]
    assert abs((r.t_us[0] - t0) * 1e-6 - 5.0) < 0.011 and abs((r.t_us[-1] - t0) * 1e-6 - 20.0) < 0.011
    assert r.compare["window_s"][0] == 8.0 and 1100 <= r.compare["samples"] <= 1201
    with pytest.raises(ValueError, match="--from"):
        replay(log, ReplayOptions(filter="eskf", from_s=40.0))


def test_vehicle_imu_delta_angles_at_the_imu_rate_are_preferred(tmp_path):
    """The shared logs record vehicle_imu at 2 Hz only (so sensor_combined is used). A copy of the CubeOrange
    log whose vehicle_imu carries every sample as delta angle / velocity over ``delta_*_dt`` (µs), written
    with pyulog's own writer, must be read from vehicle_imu and replay to the same attitude."""
    import contextlib
    import io

    from pyulog import ULog

    _log(CUBE)
    with contextlib.redirect_stdout(io.StringIO()):
        u = ULog(str(CUBE))
    sc = u.get_dataset("sensor_combined").data
    vi = next(d for d in u.data_list if d.name == "vehicle_imu" and d.multi_id == 0)
    dt_us = np.asarray(sc["gyro_integral_dt"], np.uint32)
    new = {k: np.zeros(len(dt_us), v.dtype) for k, v in vi.data.items()}
    new["timestamp"] = (sc["timestamp"] + 500).astype(np.uint64)      # published 0.5 ms after the sample
    new["timestamp_sample"] = sc["timestamp"].astype(np.uint64)
    for i in range(3):
        new[f"delta_angle[{i}]"] = (sc[f"gyro_rad[{i}]"] * dt_us * 1e-6).astype(np.float32)
        new[f"delta_velocity[{i}]"] = (sc[f"accelerometer_m_s2[{i}]"] * dt_us * 1e-6).astype(np.float32)
    new["delta_angle_dt"] = new["delta_velocity_dt"] = dt_us.astype(vi.data["delta_angle_dt"].dtype)
    vi.data = new
    path = tmp_path / "dense_vehicle_imu.ulg"
    u.write_ulog(str(path))
    log = read_log(path)
    assert log.imu.source == "vehicle_imu" and len(log.imu) == len(dt_us)
    g = np.column_stack([sc[f"gyro_rad[{i}]"] for i in range(3)])
    assert np.allclose(log.imu.cols["gyro_rps"], g, atol=1e-6)
    a = replay(log, ReplayOptions(filter="eskf")).compare
    b = replay(_log(CUBE), ReplayOptions(filter="eskf")).compare
    assert a["imu_source"] == "vehicle_imu" and b["imu_source"] == "sensor_combined"
    assert abs(a["roll_rms_deg"] - b["roll_rms_deg"]) < 0.02 and abs(a["pitch_rms_deg"] - b["pitch_rms_deg"]) < 0.02


def test_replay_is_deterministic():
    log = _log(CUBE)
    a, b = (replay(log, ReplayOptions(filter="eskf")) for _ in range(2))
    assert np.array_equal(a.est["q"], b.est["q"], equal_nan=True)
    assert np.array_equal(a.est["p"], b.est["p"], equal_nan=True)
