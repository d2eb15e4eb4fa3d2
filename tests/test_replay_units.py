"""Replay pieces without a log file: delivery of log samples on the 1 kHz ticks, the EKF2 parameter mapping,
EKF2's GNSS checks, the scoring's wrap and interpolation, and the firmware's no-GNSS alignment from
hand-made messages (a static vehicle with no GNSS: the ESKF never aligned before the aid existed).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from firmware_sim.firmware import Firmware, FirmwareConfig
from replay.compare import on_rows, score
from replay.gnss_checks import gnss_use_mask
from replay.params_map import map_params
from replay.ports import LogPort, _due, imu_port, sensor_port
from replay.ulog_reader import LogData, Series


def _series(t, **cols):
    return Series(np.asarray(t, np.int64), {k: np.asarray(v, float) for k, v in cols.items()})


def _log(imu_t, gnss_t=(), fix=3, eph=1.0, sacc=0.2, nsats=10, params=None):
    n = len(imu_t)
    g = len(gnss_t)
    gnss = Series(np.asarray(gnss_t, np.int64), {
        "lat_deg": np.full(g, 47.0), "lon_deg": np.full(g, 8.0), "alt_m": np.full(g, 500.0),
        "alt_msl_m": np.full(g, 450.0), "v_ned_mps": np.zeros((g, 3)), "fix_type": np.full(g, fix),
        "num_sats": np.full(g, nsats), "h_acc_m": np.full(g, eph), "v_acc_m": np.full(g, 2.0),
        "s_acc_mps": np.full(g, sacc)})
    imu = _series(imu_t, gyro_rps=np.zeros((n, 3)), accel_mps2=np.tile([0.0, 0.0, -9.8], (n, 1)), dt_s=np.zeros(n))
    empty = _series([], m_gauss=np.zeros((0, 3)))
    baro = _series([], pressure_pa=[], temperature_c=[])
    return LogData("x.ulg", imu, empty, baro, gnss, {}, {}, "ekf2", params or {})


def test_samples_are_delivered_at_the_first_tick_at_or_after_their_time_and_keep_it():
    t0 = 5_000_000
    log = _log([t0 + 1_000, t0 + 4_900, t0 + 9_000, t0 + 9_001])
    port = imu_port(log, t0, 10_000_000)
    assert _due(np.int64(4_000)) == 4_000 and _due(np.int64(4_001)) == 5_000
    assert [m.t_us for m in port.receive(1_000)] == [1_000]
    assert port.receive(4_000) == [] and port.last_arrival_us == []
    got = port.receive(5_000)
    assert [m.t_us for m in got] == [4_900] and port.last_arrival_us == [4_900]
    assert [m.t_us for m in port.receive(10_000)] == [9_000, 9_001]      # two in one tick, each its own time


def test_gnss_fix_is_stamped_arrival_minus_the_delay_and_floored():
    t0 = 0
    log = _log([1_000], gnss_t=[500_000], eph=0.1, sacc=0.05)
    port = sensor_port(log, t0, 10_000_000, gnss_delay_us=110_000, pos_floor_m=0.5, vel_floor_mps=0.3)
    assert port.receive(499_000) == []
    (fix,) = port.receive(500_000)
    assert fix.t_us == 390_000 and port.last_arrival_us == [500_000]
    assert fix.h_acc_m == 0.5 and fix.s_acc_mps == 0.3


def test_log_parameters_are_mapped_with_their_origin():
    m = map_params({"EKF2_GPS_DELAY": 200.0, "EKF2_GPS_POS_X": 0.3, "EKF2_IMU_POS_X": 0.1, "EKF2_GYR_NOISE": 0.015},
                   {"EKF2_GPS_DELAY": 50.0})
    assert m.gnss_delay_us == 50_000 and m.origin["gnss_delay_us"]["source"] == "--params"
    assert m.lever_arm_b_m == pytest.approx((0.2, 0.0, 0.0)) and m.origin["lever_arm_b_m"]["source"] == "default+log"
    assert m.origin["mag_noise_gauss"]["source"] == "default"
    assert "EKF2_GYR_NOISE" in m.unmapped and "EKF2_ACC_NOISE" not in m.unmapped


def test_gnss_checks_need_the_healthy_time_and_each_fix_passing():
    t = np.arange(0, 20_000_000, 200_000)
    params = {"EKF2_GPS_CHECK": 1 | 4 | 16, "EKF2_REQ_EPH": 3.0, "EKF2_REQ_SACC": 0.5, "EKF2_REQ_NSATS": 6,
              "EKF2_REQ_GPS_H": 10.0}
    use, rep = gnss_use_mask(_log([0], gnss_t=t, eph=2.0).gnss, params)
    assert not use[t < 10_000_000].any() and use[t >= 10_000_000].all()
    use, rep = gnss_use_mask(_log([0], gnss_t=t, eph=3.5).gnss, params)
    assert not use.any() and rep["failed"]["eph"] == len(t)
    use, rep = gnss_use_mask(_log([0], gnss_t=t, eph=3.5).gnss, {})     # no EKF2 parameters: every 3-D fix
    assert use.all() and not rep["applied"]


def test_scoring_wraps_yaw_and_interpolates_the_reference():
    t = np.array([0, 10_000, 20_000], np.int64)
    q_ref = Rotation.from_euler("ZYX", [[179.0, 0, 0], [-179.0, 0, 0]], degrees=True).as_quat()[:, [3, 0, 1, 2]]
    on = on_rows(np.array([5_000], np.int64), np.array([0, 10_000], np.int64), q_ref, quaternion=True)
    yaw = Rotation.from_quat(on[:, [1, 2, 3, 0]]).as_euler("ZYX", degrees=True)[0, 0]
    assert abs(abs(yaw) - 180.0) < 1e-6                       # through ±180°, not through 0°
    est = Rotation.from_euler("ZYX", [[-179.5, 0, 1.0]] * 3, degrees=True).as_quat()[:, [3, 0, 1, 2]]
    ref = Rotation.from_euler("ZYX", [[179.5, 0, 0.0]] * 3, degrees=True).as_quat()[:, [3, 0, 1, 2]]
    c = score(t, {"q": est}, {"q": ref}, t_start_us=10_000)
    assert c["samples"] == 2 and c["yaw_rms_deg"] == pytest.approx(1.0, abs=1e-6)
    assert c["roll_rms_deg"] == pytest.approx(1.0, abs=1e-6)


class _Port:
    def __init__(self):
        self.q, self.last_arrival_us = [], []

    def receive(self, t_us):
        out = [m for m in self.q if m.t_us <= t_us]
        self.q = [m for m in self.q if m.t_us > t_us]
        self.last_arrival_us = [m.t_us for m in out]
        return out


@pytest.mark.parametrize("flt", ["eskf", "inekf"])
def test_no_gnss_alignment_and_fake_position_from_hand_made_messages(flt):
    """At rest, tilted, no GNSS at all: the filter aligns from accel + mag after the 1 s wait and its
    attitude holds; position stays near the alignment point."""
    from links.messages import ImuSample, MagSample

    m_ned = (0.216, 0.0176, 0.424)
    r_nb = Rotation.from_euler("ZYX", [40.0, -3.0, 5.0], degrees=True)
    acc_b, mag_b = r_nb.inv().apply([0.0, 0.0, -9.80665]), r_nb.inv().apply(m_ned)
    imu, sens = _Port(), _Port()
    fw = Firmware(FirmwareConfig(home=(0.0, 0.0, 0.0), mag_ned_gauss=m_ned, filter=flt, no_gnss_aid=True), imu, sens)
    rng = np.random.default_rng(3)
    fw.start(4_000)
    for t in range(4_000, 20_000_001, 4_000):                 # 250 Hz, variable mag rate
        imu.q.append(ImuSample(t, rng.normal(0, 0.002, 3), acc_b + rng.normal(0, 0.02, 3)))
        if t % 20_000 == 0:
            sens.q.append(MagSample(t, mag_b + rng.normal(0, 0.002, 3)))
        fw.tick(t)
        fw.tick(t + 1_000)
    assert fw.initialised
    aid = fw.est.no_gnss_aid.report()
    assert aid["aligned_without_gnss"] and aid["pseudo_measurements"] > 80
    e = Rotation.from_quat(np.array(fw.snapshot()[0:4])[[1, 2, 3, 0]]).as_euler("ZYX", degrees=True)
    assert abs(e[2] - 5.0) < 0.3 and abs(e[1] + 3.0) < 0.3 and abs((e[0] - 40.0 + 180) % 360 - 180) < 2.0
    assert np.linalg.norm(fw.snapshot()[7:10]) < 0.5


def test_without_the_aid_the_eskf_never_aligns_without_gnss():
    """The firmware's default (a simulated run): no fix, no alignment, as before the aid existed."""
    from links.messages import ImuSample, MagSample

    imu, sens = _Port(), _Port()
    fw = Firmware(FirmwareConfig(home=(0.0, 0.0, 0.0), mag_ned_gauss=(0.2, 0.0, 0.4)), imu, sens)
    fw.start(4_000)
    for t in range(4_000, 3_000_001, 4_000):
        imu.q.append(ImuSample(t, np.zeros(3), np.array([0.0, 0.0, -9.80665])))
        if t % 20_000 == 0:
            sens.q.append(MagSample(t, np.array([0.2, 0.001 * (t % 3), 0.4])))
        fw.tick(t)
    assert not fw.initialised


def test_log_port_skip_before():
    p = LogPort(np.array([1_000, 2_000, 3_000]), np.array([900, 1_900, 2_900]), ["a", "b", "c"])
    p.skip_before(2_000)
    assert p.receive(3_000) == ["b", "c"]
