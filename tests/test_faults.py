"""Faults (hil/faults.py): validation errors, and each fault appears in the sensor stream at its
scheduled time and nowhere else (a faulted run is compared with the clean run of the same seed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.faults import OUTAGE_ACC, FaultSchedule
from hil.sensors import DEG, G0
from hil.truth import quat_rotate_inv
from tests.test_sensors import make_truth, run_suite, suite

T0, T1 = 1.0, 1.6                     # the fault window [t0, t1) in s
W0, W1 = int(T0 * 1e6), int(T1 * 1e6)


@pytest.fixture(scope="module")
def truth():
    return make_truth(3.0)


@pytest.fixture(scope="module")
def clean(truth):
    return run_suite(suite(seed=11), truth)


def faulted(truth, *faults, profile="default"):
    return run_suite(suite(profile, seed=11, faults=[dict(f, t_start_s=T0, t_end_s=T1) for f in faults]), truth)


def values(msgs, sensor) -> np.ndarray:
    """(n, k) array of each message's values (IMU: gyro then accel)."""
    if sensor == "imu":
        return np.array([np.concatenate([m.gyro_b_rps, m.accel_b_mps2]) for m in msgs])
    if sensor == "mag":
        return np.array([m.m_b_gauss for m in msgs])
    if sensor == "baro":
        return np.array([[m.pressure_pa, m.temperature_c] for m in msgs])
    return np.array([[m.lat_deg, m.lon_deg, m.alt_m, *m.v_ned_mps, m.fix_type, m.num_sats, m.h_acc_m] for m in msgs])


def times(msgs) -> np.ndarray:
    return np.array([m.t_us for m in msgs])


def in_window(t):
    return (t >= W0) & (t < W1)


def split_compare(clean_msgs, fault_msgs, sensor):
    """Same sample times; returns (inside mask, clean values, faulted values) after checking the outside."""
    t = times(clean_msgs)
    assert np.array_equal(times(fault_msgs), t)
    a, b = values(clean_msgs, sensor), values(fault_msgs, sensor)
    inside = in_window(t)
    assert inside.any() and (~inside).any()
    assert np.array_equal(a[~inside], b[~inside]), f"{sensor}: changed outside the fault window"
    return inside, a, b


# --------------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fault, match", [
    ({"kind": "meteor"}, r"fault\[0\]: 'kind' = 'meteor' is not one of: dropout, frozen"),
    ({"kind": "dropout", "sensor": "lidar"}, r"'sensor' = 'lidar' is not one of: imu, mag, baro, gnss"),
    ({"kind": "dropout", "sensor": "imu", "t_start_s": 1.0, "t_end_s": 2.0, "lenght": 1},
     r"fault\[0\] \(kind 'dropout'\) on imu: unknown key 'lenght' \(allowed: kind, sensor, t_end_s, t_start_s\)"),
    ({"kind": "dropout", "sensor": "imu", "t_start_s": 1.0}, r"missing key 't_end_s'"),
    ({"kind": "dropout", "sensor": "imu", "t_start_s": 2.0, "t_end_s": 1.0},
     r"'t_end_s' = 1 must be > 't_start_s' = 2"),
    ({"kind": "dropout", "sensor": "imu", "t_start_s": -1.0, "t_end_s": 1.0},
     r"'t_start_s' = -1.0 out of range \[0, 1e"),
    ({"kind": "spike", "sensor": "imu", "t_start_s": 1, "t_end_s": 2, "gyro_dps": [1, 2, 3], "probability": 1.5},
     r"'probability' = 1.5 out of range \(0, 1\]"),
    ({"kind": "spike", "sensor": "imu", "t_start_s": 1, "t_end_s": 2}, r"needs 'gyro_dps' and/or 'accel_mps2'"),
    ({"kind": "bias_step", "sensor": "mag", "t_start_s": 1, "t_end_s": 2, "field_gauss": [1, 2]},
     r"'field_gauss' must be a list of 3 numbers, each in \[-10, 10\]"),
    ({"kind": "bias_step", "sensor": "gnss", "t_start_s": 1, "t_end_s": 2, "gyro_dps": [1, 2, 3]},
     r"unknown key 'gyro_dps'"),
    ({"kind": "gnss_outage", "sensor": "imu", "t_start_s": 1, "t_end_s": 2}, r"'sensor' = 'imu' is not one of: gnss"),
    ({"kind": "gnss_outage", "t_start_s": 1, "t_end_s": 2, "fix_type": 3},
     r"'fix_type' = 3 must be an integer in \[0, 2\]"),
    ({"kind": "mag_disturbance", "t_start_s": 1, "t_end_s": 2, "field_gauss": [0, 0, 0.1], "frame": "ecef"},
     r"'frame' = 'ecef' is not one of: body, ned"),
    ({"kind": "vibration", "t_start_s": 1, "t_end_s": 2, "accel_amplitude_g": 200}, r"'accel_amplitude_g' = 200 out of "
     r"range \[0, 100\]"),
    ({"kind": "vibration", "t_start_s": 1, "t_end_s": 2}, r"needs 'accel_amplitude_g'"),
    ({"kind": "timestamp_jump", "sensor": "baro", "t_start_s": 1, "t_end_s": 2}, r"missing key 'offset_ms'"),
    ({"kind": "spike", "sensor": "baro", "t_start_s": 1, "t_end_s": 2, "height_m": "high"}, r"'height_m' must be a "
     r"finite number"),
])
def test_bad_fault_tables_name_the_key_and_range(fault, match):
    with pytest.raises(ValueError, match=match):
        FaultSchedule.from_config([fault], seed=1)


def test_fault_list_shape_errors():
    with pytest.raises(ValueError, match=r"expected a list of fault tables"):
        FaultSchedule.from_config({"kind": "dropout"}, 1)
    with pytest.raises(ValueError, match=r"fault\[1\]: expected a table"):
        FaultSchedule.from_config([{"kind": "dropout", "sensor": "imu", "t_start_s": 0, "t_end_s": 1}, 3], 1)
    assert len(FaultSchedule.from_config(None, 1)) == 0


# --------------------------------------------------------------------------------------------------
# Each fault, at its time and nowhere else
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sensor", ["imu", "mag", "baro", "gnss"])
def test_dropout(truth, clean, sensor):
    f = faulted(truth, {"kind": "dropout", "sensor": sensor})
    t_c, t_f = times(clean[sensor]), times(f[sensor])
    assert np.array_equal(t_f, t_c[~in_window(t_c)])
    assert as_equal(values(clean[sensor], sensor)[~in_window(t_c)], values(f[sensor], sensor))
    for other in set(clean) - {sensor}:
        assert np.array_equal(values(clean[other], other), values(f[other], other))


def as_equal(a, b) -> bool:
    return np.array_equal(a, b)


@pytest.mark.parametrize("sensor", ["imu", "mag", "baro", "gnss"])
def test_frozen(truth, clean, sensor):
    inside, a, b = split_compare(clean[sensor], faulted(truth, {"kind": "frozen", "sensor": sensor})[sensor], sensor)
    first = int(np.argmax(inside))
    ncols = {"imu": 6, "mag": 3, "baro": 2, "gnss": 6}[sensor]
    assert np.array_equal(b[inside][:, :ncols], np.broadcast_to(a[first - 1, :ncols], (inside.sum(), ncols)))


@pytest.mark.parametrize("sensor, channel, cols", [("imu", "both", slice(0, 6)), ("imu", "gyro", slice(0, 3)),
                                                   ("imu", "accel", slice(3, 6)), ("mag", "both", slice(0, 3)),
                                                   ("baro", "both", slice(0, 2)), ("gnss", "both", slice(0, 6))])
def test_nan_burst(truth, clean, sensor, channel, cols):
    spec = {"kind": "nan_burst", "sensor": sensor} | ({"channel": channel} if sensor == "imu" else {})
    f = faulted(truth, spec)[sensor]
    t = times(f)
    b = values(f, sensor)
    assert np.all(np.isnan(b[in_window(t)][:, cols])) and np.all(np.isfinite(b[~in_window(t)]))
    rest = np.ones(b.shape[1], bool)
    rest[cols] = False
    assert np.all(np.isfinite(b[:, rest]))


@pytest.mark.parametrize("sensor, keys, cols, expect", [
    ("imu", {"gyro_dps": [10.0, -5.0, 1.0]}, slice(0, 3), np.array([10.0, -5.0, 1.0]) * DEG),
    ("imu", {"accel_mps2": [0.0, 0.0, 3.0]}, slice(3, 6), np.array([0.0, 0.0, 3.0])),
    ("mag", {"field_gauss": [0.1, 0.0, -0.2]}, slice(0, 3), np.array([0.1, 0.0, -0.2])),
])
@pytest.mark.parametrize("kind", ["spike", "bias_step"])
def test_additive_value_faults(truth, clean, kind, sensor, keys, cols, expect):
    f = faulted(truth, {"kind": kind, "sensor": sensor, **keys})
    inside, a, b = split_compare(clean[sensor], f[sensor], sensor)
    np.testing.assert_allclose((b - a)[inside][:, cols], np.broadcast_to(expect, (inside.sum(), 3)), atol=1e-12)


def test_spike_probability_hits_a_random_subset_of_the_window(truth, clean):
    inside, a, b = split_compare(clean["imu"], faulted(
        truth, {"kind": "spike", "sensor": "imu", "gyro_dps": [30.0, 0.0, 0.0], "probability": 0.1})["imu"], "imu")
    hit = np.abs(b[:, 0] - a[:, 0]) > 1e-9
    assert not hit[~inside].any() and 0.05 < hit[inside].mean() < 0.15


def test_baro_height_spike_and_gnss_position_step(truth, clean):
    inside, a, b = split_compare(clean["baro"], faulted(truth, {"kind": "spike", "sensor": "baro",
                                                                "height_m": 10.0})["baro"], "baro")
    dp = (b - a)[inside][:, 0]
    assert np.all((dp < -100.0) & (dp > -130.0))          # ≈ −ρ g · 10 m at ~800 m
    inside, a, b = split_compare(clean["gnss"], faulted(truth, {"kind": "bias_step", "sensor": "gnss",
                                                                "pos_ned_m": [0.0, 0.0, -5.0]})["gnss"], "gnss")
    np.testing.assert_allclose((b - a)[inside][:, 2], 5.0, atol=1e-6)


def test_gnss_outage_has_no_fix_in_its_window_only(truth, clean):
    inside, a, b = split_compare(clean["gnss"], faulted(truth, {"kind": "gnss_outage"})["gnss"], "gnss")
    assert np.all(b[inside][:, 6] == 0) and np.all(b[~inside][:, 6] == 3)
    assert np.all(b[inside][:, 7] == 0) and np.all(b[inside][:, 8] == OUTAGE_ACC)
    assert np.all(b[inside][:, 3:6] == 0.0)


@pytest.mark.parametrize("frame", ["body", "ned"])
def test_mag_disturbance(truth, clean, frame):
    d = np.array([0.05, -0.1, 0.2])
    f = faulted(truth, {"kind": "mag_disturbance", "field_gauss": d.tolist(), "frame": frame})
    inside, a, b = split_compare(clean["mag"], f["mag"], "mag")
    t = times(clean["mag"])
    expect = d if frame == "body" else quat_rotate_inv(truth.q_nb[np.searchsorted(truth.t_us, t[inside])],
                                                       np.broadcast_to(d, (inside.sum(), 3)))
    np.testing.assert_allclose((b - a)[inside], np.broadcast_to(expect, (inside.sum(), 3)), atol=1e-12)


def test_vibration_clips_the_imu_in_its_window_only(truth, clean):
    f = faulted(truth, {"kind": "vibration", "accel_amplitude_g": 20.0, "freq_hz": 137.0})
    inside, a, b = split_compare(clean["imu"], f["imu"], "imu")
    full_scale = 16.0 * G0
    clipped = np.abs(b[:, 3:6]) == full_scale
    assert clipped[inside].any(axis=1).mean() > 0.5 and not clipped[~inside].any()
    # asymmetric clipping around −1 g rectifies: the window mean of z is no longer −1 g
    assert abs(b[inside][:, 5].mean() - a[inside][:, 5].mean()) > 0.2 * G0
    assert np.array_equal(b[:, :3], a[:, :3])                 # no gyro vibration requested


@pytest.mark.parametrize("sensor", ["imu", "mag", "baro", "gnss"])
def test_timestamp_jump(truth, clean, sensor):
    s = suite(seed=11, faults=[{"kind": "timestamp_jump", "sensor": sensor, "offset_ms": -7.5, "t_start_s": T0,
                                "t_end_s": T1}])
    out = run_suite(s, truth)
    t_c, t_f = times(clean[sensor]), times(out[sensor])
    inside = in_window(t_c)
    assert np.array_equal(t_f[~inside], t_c[~inside]) and np.array_equal(t_f[inside], t_c[inside] - 7500)
    assert np.array_equal(values(clean[sensor], sensor), values(out[sensor], sensor))


def test_emit_time_keeps_the_true_sample_time(truth):
    s = suite(seed=11, faults=[{"kind": "timestamp_jump", "sensor": "imu", "offset_ms": 5.0, "t_start_s": 0.0,
                                "t_end_s": 1.0}])
    emit_us, msgs = s.imu.emit(truth[:100])
    assert np.array_equal(emit_us, truth.t_us[:100])
    assert [m.t_us for m in msgs] == (truth.t_us[:100] + 5000).tolist()


def test_faults_spanning_blocks_and_several_at_once(truth, clean):
    """Two faults on different sensors, windows crossing block boundaries: each in its place only."""
    f = faulted(truth, {"kind": "frozen", "sensor": "mag"}, {"kind": "bias_step", "sensor": "imu",
                                                              "gyro_dps": [0.0, 0.0, 2.0]})
    inside, a, b = split_compare(clean["mag"], f["mag"], "mag")
    assert np.all(b[inside] == b[inside][0])
    inside, a, b = split_compare(clean["imu"], f["imu"], "imu")
    np.testing.assert_allclose((b - a)[inside][:, 2], 2.0 * DEG, atol=1e-12)
    assert np.array_equal(values(clean["baro"], "baro"), values(f["baro"], "baro"))


def test_faults_on_a_datasheet_profile_respect_quantisation(truth):
    """Additive faults enter before quantisation: the faulted samples are still whole LSBs."""
    f = faulted(truth, {"kind": "bias_step", "sensor": "imu", "gyro_dps": [0.33, 0.0, 0.0]}, profile="pixhawk6x_like")
    g = values(f["imu"], "imu")[:, 0]
    lsb = 0.06097561 * DEG                  # ICM-42688-P: 16.4 LSB/dps
    assert np.allclose(g / lsb, np.round(g / lsb), atol=1e-6)
    assert math.isfinite(g.sum())


@pytest.mark.parametrize("sensor", ["mag", "baro", "gnss"])
def test_nan_burst_channel_is_for_the_imu_only(sensor):
    """A gyro/accel channel on a sensor without one would silently do nothing: it is rejected."""
    from hil.faults import FaultSchedule

    base = {"kind": "nan_burst", "sensor": sensor, "t_start_s": 1.0, "t_end_s": 2.0}
    assert len(FaultSchedule.from_config([base | {"channel": "both"}])) == 1
    for ch in ("gyro", "accel"):
        with pytest.raises(ValueError, match="applies to the imu only"):
            FaultSchedule.from_config([base | {"channel": ch}])
