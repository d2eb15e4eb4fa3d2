"""Sensor models (hil/sensors.py) and profiles (hil/profiles): determinism, stream independence,
each model's error terms, profile validation and datasheet citations. No JSBSim: the truth is a
synthetic, kinematically consistent flight built here (also used by test_faults.py)."""

from __future__ import annotations

import math
import re
import tomllib

import numpy as np
import pymap3d
import pytest

from hil.isa import pressure_from_altitude
from hil.sensors import (
    DEG,
    G0,
    PARTS_DIR,
    PROFILE_DIR,
    BaroModel,
    GnssModel,
    ImuModel,
    MagModel,
    SensorSuite,
    flicker_pole_sigma,
    flicker_poles,
    gauss_markov_avar,
    known_profiles,
    load_profile,
    resolve_profile,
)
from hil.streams import rng_stream
from hil.truth import (
    TruthBlock,
    derive_rate_and_specific_force,
    quat_from_euler_zyx,
    quat_make_continuous,
    quat_rotate_inv,
)

HOME = (47.397742, 8.545594, 488.0)
M_NED = np.array([0.2157, 0.0072, 0.4310])     # about the WMM field at HOME (gauss)


# --------------------------------------------------------------------------------------------------
# Synthetic truth and stream helpers (shared with test_faults.py)
# --------------------------------------------------------------------------------------------------


def make_truth(duration_s: float = 3.0, dt_us: int = 1000) -> TruthBlock:
    """Flight at ~50 m/s, 300 m above home, slow yaw and gentle roll, at 1 kHz (hil.truth kinematics)."""
    n = int(round(duration_s * 1e6 / dt_us))
    t_us = dt_us * np.arange(1, n + 1, dtype=np.int64)
    t = t_us * 1e-6
    q = quat_make_continuous(quat_from_euler_zyx(0.1 * np.sin(0.7 * t), 0.05 + 0.02 * np.cos(0.3 * t), 0.3 + 0.15 * t))
    v = np.column_stack([40.0 + 2.0 * np.sin(0.2 * t), np.full(n, 30.0), -np.cos(0.5 * t)])
    p = np.column_stack([40.0 * t, 30.0 * t, -300.0 + 2.0 * np.sin(0.5 * t)])
    omega, f = derive_rate_and_specific_force(t_us, q, v, 0, quat_from_euler_zyx(0.0, 0.07, 0.3),
                                              np.array([40.0, 30.0, -1.0]))
    lat, lon, alt = pymap3d.ned2geodetic(p[:, 0], p[:, 1], p[:, 2], *HOME)
    return TruthBlock(t_us, q, v, p, omega, f, np.asarray(lat), np.asarray(lon), np.asarray(alt))


def blocks(truth: TruthBlock, size: int) -> list[TruthBlock]:
    n = len(truth)
    return [truth[i:min(i + size, n)] for i in range(0, n, size)]


def run_suite(suite: SensorSuite, truth: TruthBlock, block: int = 100) -> dict:
    """All messages of a run, per sensor."""
    out = {k: [] for k in ("imu", "mag", "baro", "gnss")}
    for tb in blocks(truth, block):
        for k, model in suite.models().items():
            out[k].extend(model.emit(tb)[1])
    return out


def as_bytes(msgs) -> bytes:
    """Every field of every message, as bytes (arrays as float64)."""
    parts = []
    for m in msgs:
        for name in m.__slots__:
            v = getattr(m, name)
            parts.append(np.asarray(v, dtype=np.float64 if not isinstance(v, (bool, int)) else np.int64).tobytes())
    return b"".join(parts)


def suite(profile="default", seed=1, faults=None, **over) -> SensorSuite:
    prof = load_profile(profile) if isinstance(profile, str) else profile
    for k, v in over.items():
        sec, key = k.split("__")
        prof[sec][key] = v
    return SensorSuite.from_profile(prof, seed, HOME, M_NED, faults=faults)


@pytest.fixture(scope="module")
def truth() -> TruthBlock:
    return make_truth(3.0)


# --------------------------------------------------------------------------------------------------
# Profiles
# --------------------------------------------------------------------------------------------------


def test_default_profile_keeps_issue_5_figures():
    p = load_profile("default")
    imu, gnss, baro, mag = p["imu"], p["gnss"], p["baro"], p["mag"]
    assert imu["gyro_noise_dps_rthz"] == 0.0028 and imu["gyro_turn_on_bias_dps"] == 0.1
    assert imu["gyro_bias_rw_dps_rts"] > 0.0
    assert imu["accel_noise_ug_rthz"] == 70.0 and imu["accel_turn_on_bias_mg"] == 20.0
    assert (gnss["rate_hz"], gnss["latency_ms"], gnss["pos_sigma_h_m"], gnss["pos_sigma_v_m"]) == (5, 120, 1.0, 2.0)
    assert (gnss["gm_variance_fraction"], gnss["gm_tau_s"], gnss["vel_sigma_mps"]) == (0.8, 60.0, 0.05)
    assert (baro["rate_hz"], baro["noise_m"]) == (50, 0.1) and baro["drift_rw_m_rts"] > 0.0
    assert (mag["rate_hz"], mag["noise_gauss"], mag["hard_iron_gauss"]) == (50, 0.005, 0.020)
    # nothing the ESKF does not estimate
    for k in ("gyro_scale_sigma", "gyro_cross_axis_sigma", "gyro_lsb_dps", "gyro_bias_instability_dph",
              "accel_scale_sigma", "accel_cross_axis_sigma", "accel_lsb_mg", "accel_bias_instability_ug"):
        assert imu[k] == 0.0, k
    assert mag["soft_iron_sigma"] == 0.0 and baro["noise_pa"] == 0.0 and baro["offset_sigma_pa"] == 0.0


def test_every_profile_loads_and_builds():
    names = known_profiles()
    assert {"default", "pixhawk6x_like", "rtk_bmi088"} <= set(names)
    for name in names:
        p = load_profile(name)
        s = SensorSuite.from_profile(p, 1, HOME, M_NED)
        assert s.gnss.latency_us == int(round(p["gnss"]["latency_ms"] * 1000))
        assert 0.0 <= p["gnss"]["gm_variance_fraction"] <= 1.0          # read by hil/run.py


def test_datasheet_parts_cover_the_issue_and_cite_every_figure():
    parts = {f.stem for f in PARTS_DIR.glob("*.toml")}
    assert {"icm42688p", "bmi088", "rm3100", "ist8310", "ms5611", "bmp388", "neo_m9n", "zed_f9p"} <= parts
    cite = re.compile(r"(Table|§|page|ASSUMED|MODE|table|Accuracy|Resolution|Response time)")
    for f in sorted(PARTS_DIR.glob("*.toml")):
        text = f.read_text()
        data = tomllib.loads(text)
        assert data.get("datasheet"), f"{f.name}: no datasheet document named"
        (section,) = [k for k in data if isinstance(data[k], dict)]
        for line in text.splitlines():
            m = re.match(r"\s*(\w+)\s*=", line)
            if m and m.group(1) in data[section]:
                assert "#" in line and cite.search(line.split("#", 1)[1]), f"{f.name}: {line.strip()!r} cites nothing"


def test_part_sections_and_overrides():
    p = load_profile("pixhawk6x_like")
    assert p["imu"]["part"] == "icm42688p" and p["imu"]["gyro_noise_dps_rthz"] == 0.0028
    raw = {"imu": {"part": "bmi088", "rate_hz": 500}, "mag": {"part": "rm3100"}, "baro": {"part": "ms5611"},
           "gnss": {"part": "zed_f9p", "rate_hz": 5}}
    r = resolve_profile(raw)
    assert r["imu"]["rate_hz"] == 500 and r["imu"]["gyro_noise_dps_rthz"] == 0.014
    assert r["gnss"]["rate_hz"] == 5 and r["gnss"]["fix_type"] == 6
    assert resolve_profile(r) == r                                       # idempotent


@pytest.mark.parametrize("mutate, match", [
    (lambda p: p["imu"].update(gyro_noise=1.0), r"\[imu\]: unknown key 'gyro_noise'"),
    (lambda p: p["imu"].update(gyro_noise_dps_rthz=-1.0), r"'gyro_noise_dps_rthz' = -1.0 must be a number in \[0, 1\]"),
    (lambda p: p["mag"].update(rate_hz=3000), r"\[mag\]: 'rate_hz' = 3000 must be a number in \[1, 1000\]"),
    (lambda p: p["baro"].update(rate_hz=30), r"\[baro\]: 'rate_hz' = 30 must give a whole number of µs"),
    (lambda p: p["gnss"].pop("vel_sigma_mps"), r"\[gnss\]: missing key 'vel_sigma_mps'"),
    (lambda p: p["gnss"].update(fix_type=3.5), r"'fix_type' = 3.5 must be an integer in \[3, 6\]"),
    (lambda p: p["imu"].update(part="nope"), r"'part' = 'nope' is not a known imu part \(known: bmi088, icm42688p\)"),
    (lambda p: p.update(lidar={}), r"unknown key 'lidar'"),
    (lambda p: p.pop("mag"), r"\[mag\]: missing section"),
])
def test_profile_errors_name_the_key_and_range(mutate, match):
    raw = tomllib.loads((PROFILE_DIR / "default.toml").read_text())
    mutate(raw)
    with pytest.raises(ValueError, match=match):
        resolve_profile(raw, source="default.toml")


def test_unknown_profile_lists_the_known_ones(tmp_path):
    with pytest.raises(ValueError, match=r"unknown sensor profile 'nope' \(known: default, pixhawk6x_like"):
        load_profile("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text("[imu\n")
    with pytest.raises(ValueError, match="bad TOML"):
        load_profile(str(bad))


# --------------------------------------------------------------------------------------------------
# Determinism and independent streams
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("profile", ["default", "pixhawk6x_like", "rtk_bmi088"])
def test_same_seed_same_bytes_different_seed_different_noise(truth, profile):
    a = run_suite(suite(profile, seed=7), truth)
    b = run_suite(suite(profile, seed=7), truth)
    c = run_suite(suite(profile, seed=8), truth)
    for k in a:
        assert len(a[k]) > 0
        assert as_bytes(a[k]) == as_bytes(b[k]), k
        assert as_bytes(a[k]) != as_bytes(c[k]), k


@pytest.mark.parametrize("profile", ["default", "pixhawk6x_like"])
def test_noise_does_not_depend_on_block_size(truth, profile):
    ref = run_suite(suite(profile), truth, block=100)
    for size in (37, 250, 1000):
        other = run_suite(suite(profile), truth, block=size)
        for k in ref:
            assert as_bytes(ref[k]) == as_bytes(other[k]), (k, size)


@pytest.mark.parametrize("changed, key, value", [
    ("mag", "rate_hz", 100), ("imu", "rate_hz", 500), ("gnss", "rate_hz", 10), ("baro", "rate_hz", 25),
    ("imu", "gyro_bias_instability_dph", 5.0),
])
def test_changing_one_sensor_leaves_the_others_noise_unchanged(truth, changed, key, value):
    ref = run_suite(suite(), truth)
    other = run_suite(suite(**{f"{changed}__{key}": value}), truth)
    for k in ref:
        if k == changed:
            assert as_bytes(ref[k]) != as_bytes(other[k])
        else:
            assert as_bytes(ref[k]) == as_bytes(other[k]), f"{k} changed when {changed}.{key} did"


def test_changing_a_noise_term_leaves_the_other_terms_unchanged(truth):
    """The IMU's white noise has its own stream: adding bias instability moves only the bias."""
    t = truth[:2000]
    a = suite().imu.process_arrays(t)
    b = suite(imu__gyro_bias_instability_dph=5.0).imu.process_arrays(t)
    d = b.gyro_b_rps - a.gyro_b_rps                      # the added flicker bias alone: smooth, small
    white = 0.0028 * DEG * math.sqrt(1000.0)
    assert 0.0 < np.abs(d).max() < 10 * 5.0 * DEG / 3600 and np.abs(np.diff(d, axis=0)).max() < 0.02 * white


def test_rng_stream_is_a_seedsequence_child():
    a = rng_stream(3, "imu/white").standard_normal(4)
    assert np.array_equal(a, rng_stream(3, "imu/white").standard_normal(4))
    assert not np.array_equal(a, rng_stream(3, "imu/rw").standard_normal(4))
    assert not np.array_equal(a, rng_stream(4, "imu/white").standard_normal(4))


# --------------------------------------------------------------------------------------------------
# IMU
# --------------------------------------------------------------------------------------------------


def _quiet_imu(**over) -> dict:
    cfg = dict(load_profile("default")["imu"])
    cfg.update(gyro_noise_dps_rthz=0.0, accel_noise_ug_rthz=0.0, gyro_turn_on_bias_dps=0.0, accel_turn_on_bias_mg=0.0,
               gyro_bias_rw_dps_rts=0.0, accel_bias_rw_mps2_rts=0.0)
    cfg.update(over)
    return cfg


def test_imu_without_errors_reproduces_the_truth_exactly(truth):
    a = ImuModel(_quiet_imu(), 1).process_arrays(truth)
    assert np.array_equal(a.t_us, truth.t_us)
    assert np.array_equal(a.gyro_b_rps, truth.omega_b_rps) and np.array_equal(a.accel_b_mps2, truth.f_b_mps2)


def test_imu_lower_rate_reports_the_interval_mean(truth):
    a = ImuModel(_quiet_imu(rate_hz=200), 1).process_arrays(truth)
    assert np.array_equal(a.t_us, truth.t_us[4::5])
    np.testing.assert_allclose(a.gyro_b_rps, truth.omega_b_rps.reshape(-1, 5, 3).mean(axis=1), rtol=0, atol=1e-15)


def test_imu_scale_misalignment_quantisation_and_clipping(truth):
    m = ImuModel(_quiet_imu(gyro_scale_sigma=0.01, gyro_cross_axis_sigma=0.01, accel_scale_sigma=0.01,
                            accel_cross_axis_sigma=0.005), 3)
    a = m.process_arrays(truth)
    np.testing.assert_allclose(a.gyro_b_rps, truth.omega_b_rps @ m.M[0].T, atol=1e-15)
    np.testing.assert_allclose(a.accel_b_mps2, truth.f_b_mps2 @ m.M[1].T, atol=1e-13)
    assert not np.allclose(m.M[0], np.eye(3)) and np.abs(m.M[0] - np.eye(3)).max() < 0.05
    # quantisation: every output a whole number of LSBs
    q = ImuModel(_quiet_imu(gyro_lsb_dps=1 / 16.4, accel_lsb_mg=1 / 2.048), 1).process_arrays(truth)
    lsb_g = DEG / 16.4
    np.testing.assert_allclose(q.gyro_b_rps / lsb_g, np.round(q.gyro_b_rps / lsb_g), atol=1e-9)
    assert np.abs(q.gyro_b_rps - truth.omega_b_rps).max() <= lsb_g / 2 + 1e-15
    # clipping at full scale (±1 g accel range against a −1 g z specific force)
    c = ImuModel(_quiet_imu(accel_range_g=0.5), 1).process_arrays(truth)
    assert np.all(c.accel_b_mps2[:, 2] == -0.5 * G0)


def test_imu_turn_on_bias_spread_across_seeds():
    cfg = load_profile("default")["imu"]
    bg = np.array([ImuModel(cfg, s).b_g0 for s in range(300)]) / DEG
    ba = np.array([ImuModel(cfg, s).b_a0 for s in range(300)]) / (1e-3 * G0)
    assert bg.std() == pytest.approx(0.1, rel=0.1) and abs(bg.mean()) < 0.02
    assert ba.std() == pytest.approx(20.0, rel=0.1) and abs(ba.mean()) < 4.0


def test_flicker_gauss_markov_sum_is_flat_in_its_band():
    poles = flicker_poles(0.3, 3000.0)
    s = flicker_pole_sigma(1.0, poles)
    tau = np.logspace(np.log10(1.0), np.log10(1500.0), 40)
    adev = np.sqrt(sum(gauss_markov_avar(tau, p, s * s) for p in poles))
    assert adev.min() > 0.664 * 0.95 and adev.max() < 0.664 * 1.05


# --------------------------------------------------------------------------------------------------
# Magnetometer, barometer, GNSS
# --------------------------------------------------------------------------------------------------


def test_mag_is_the_world_field_in_body_axes_plus_hard_iron(truth):
    cfg = dict(load_profile("default")["mag"], noise_gauss=0.0)
    m = MagModel(cfg, 5, M_NED)
    msgs = m.emit(truth)[1]
    sel = truth.t_us % 20_000 == 0
    assert [s.t_us for s in msgs] == truth.t_us[sel].tolist()
    expect = quat_rotate_inv(truth.q_nb[sel], np.broadcast_to(M_NED, (sel.sum(), 3))) + m.hard_iron
    np.testing.assert_allclose(np.array([s.m_b_gauss for s in msgs]), expect, atol=1e-15)
    hi = np.array([MagModel(cfg, s, M_NED).hard_iron for s in range(300)])
    assert hi.std() == pytest.approx(0.020, rel=0.1)


def test_mag_soft_iron_is_symmetric_and_noise_has_its_sigma(truth):
    p = load_profile("pixhawk6x_like")["mag"]
    m = MagModel(p, 2, M_NED)
    assert np.allclose(m.soft_iron, m.soft_iron.T) and not np.allclose(m.soft_iron, np.eye(3))
    a = MagModel(dict(load_profile("default")["mag"], rate_hz=1000), 2, M_NED)
    b = MagModel(dict(load_profile("default")["mag"], rate_hz=1000, noise_gauss=0.0), 2, M_NED)
    d = np.array([s.m_b_gauss for s in a.emit(truth)[1]]) - np.array([s.m_b_gauss for s in b.emit(truth)[1]])
    assert d.std() == pytest.approx(0.005, rel=0.05)


def test_baro_is_isa_pressure_of_the_true_altitude(truth):
    cfg = dict(load_profile("default")["baro"], noise_m=0.0, drift_rw_m_rts=0.0)
    msgs = BaroModel(cfg, 1, HOME[2]).emit(truth)[1]
    sel = truth.t_us % 20_000 == 0
    np.testing.assert_allclose([s.pressure_pa for s in msgs], pressure_from_altitude(HOME[2] - truth.p_ned_m[sel, 2]),
                               rtol=1e-13)
    # drift: a random walk of the configured density
    cfg = dict(load_profile("default")["baro"], noise_m=0.0, drift_rw_m_rts=0.1, rate_hz=1000)
    ends = []
    for s in range(200):
        b = BaroModel(cfg, s, HOME[2])
        b.emit(truth[:1000])
        ends.append(b.drift_m)
    assert np.std(ends) == pytest.approx(0.1 * math.sqrt(1.0), rel=0.15)


def test_baro_datasheet_quantisation_and_offset(truth):
    p = load_profile("pixhawk6x_like")["baro"]
    msgs = BaroModel(p, 1, HOME[2]).emit(truth)[1]
    pa = np.array([s.pressure_pa for s in msgs])
    assert np.array_equal(pa, np.round(pa))                              # MS5611: 1 Pa steps
    offs = [BaroModel(p, s, HOME[2]).offset_pa for s in range(300)]
    assert np.std(offs) == pytest.approx(150.0, rel=0.12)


def test_gnss_geodetic_conversion_is_pymap3d_exactly():
    g = GnssModel(load_profile("default")["gnss"], 1, HOME)
    p = np.array([[120.5, -33.25, -301.0], [-5000.0, 2500.0, 40.0]])
    lat, lon, alt = g.ned_to_geodetic(p)
    ref = pymap3d.ned2geodetic(p[:, 0], p[:, 1], p[:, 2], *HOME)
    for a, r in zip((lat, lon, alt), ref, strict=True):
        assert np.array_equal(a, np.asarray(r))


def test_gnss_fix_errors_round_trip_and_statistics():
    cfg = load_profile("default")["gnss"]
    tr = make_truth(1200.0, dt_us=100_000)            # truth at 10 Hz for 20 min: 6000 fixes at 5 Hz
    g = GnssModel(cfg, 4, HOME)
    fixes = g.emit(tr)[1]
    sel = tr.t_us % 200_000 == 0
    assert len(fixes) == sel.sum() and all(f.fix_type == 3 and f.num_sats == 14 for f in fixes)
    ned = np.array(pymap3d.geodetic2ned([f.lat_deg for f in fixes], [f.lon_deg for f in fixes],
                                        [f.alt_m for f in fixes], *HOME)).T
    err = ned - tr.p_ned_m[sel]
    assert err[:, :2].std() == pytest.approx(1.0, rel=0.25) and err[:, 2].std() == pytest.approx(2.0, rel=0.25)
    # only the white 20 % of the variance (and a little GM drive) changes from one fix to the next
    phi = math.exp(-0.2 / 60.0)
    step = np.diff(err, axis=0).std(axis=0) / math.sqrt(2.0)
    np.testing.assert_allclose(step, np.sqrt(0.2 + 0.8 * (1 - phi)) * np.array([1.0, 1.0, 2.0]), rtol=0.05)
    v_err = np.array([f.v_ned_mps for f in fixes]) - tr.v_ned_mps[sel]
    assert v_err.std() == pytest.approx(0.05, rel=0.05)
    assert g.latency_us == 120_000 and fixes[0].h_acc_m == 1.0 and fixes[0].v_acc_m == 2.0


def test_gnss_datasheet_profiles_rate_fix_type_and_satellites(truth):
    f9p = GnssModel(load_profile("rtk_bmi088")["gnss"], 1, HOME).emit(truth)[1]
    assert len(f9p) == 30 and {f.fix_type for f in f9p} == {6}
    tr = make_truth(600.0, dt_us=100_000)
    sats = np.array([f.num_sats for f in GnssModel(load_profile("pixhawk6x_like")["gnss"], 1, HOME).emit(tr)[1]])
    assert 15 <= sats.mean() <= 25 and sats.std() > 0.5 and np.all(np.abs(np.diff(sats)) <= 1)
