"""The fault table of issue 17: each row a short run through the CLI, asserting the row's pass criterion.

Every run is the default cruise (c172x, 300 m AGL, 100 kt, a 30° bank turn from t = 2 s; seed 1) or the
``turns`` scenario, cut to a short duration, with ``--mavlink-out none``; each run is a module-scoped
fixture shared by the tests that read it. The measured figures are in RELIABILITY.md ("Fault table").
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import kfsitl

SCENARIOS = Path(__file__).resolve().parents[1] / "hil" / "scenarios"


def _fault(kind: str, sensor: str, t0: float, t1: float, **keys) -> str:
    lines = ["", "[[fault]]", f'kind = "{kind}"', f'sensor = "{sensor}"', f"t_start_s = {t0}", f"t_end_s = {t1}"]
    for k, v in keys.items():
        lines.append(f"{k} = {json.dumps(v)}")
    return "\n".join(lines) + "\n"


def _run(tmp: Path, name: str, faults: str, duration: float, base: str = "cruise", extra: str = "",
         args: tuple = ()) -> tuple[Path, dict]:
    """Run scenario ``base`` renamed ``name`` with ``faults`` (TOML) appended; (output dir, report)."""
    text = (SCENARIOS / f"{base}.toml").read_text()
    text = text.replace(f'name = "{base}"', f'name = "{name}"', 1)
    sc = tmp / f"{name}.toml"
    sc.write_text(text + extra + faults)
    out = tmp / name
    r = kfsitl("run", "--scenario", str(sc), "--duration", str(duration), "--out", str(out), "--mavlink-out", "none",
               "--quiet", *args)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    return out, json.loads((out / "report.json").read_text())


def _csv(path: Path) -> np.ndarray:
    return np.genfromtxt(path, delimiter=",", names=True)


# --------------------------------------------------------------------------------------------------
# Row: NaN/Inf bursts on every sensor → rejected and counted; the state bit-identical to dropping them
# --------------------------------------------------------------------------------------------------
# (sensor, window s, nan_burst keys): every sensor, NaN and ±Inf, the IMU's channels one at a time and both
NONFINITE = (
    ("imu", (6.0, 6.1), {"channel": "gyro"}),
    ("imu", (6.5, 6.55), {"channel": "accel", "value": "inf"}),
    ("imu", (7.0, 7.02), {"value": "-inf"}),
    ("mag", (8.0, 8.5), {}),
    ("mag", (9.0, 9.2), {"value": "inf"}),
    ("baro", (10.0, 10.5), {}),
    ("baro", (11.0, 11.2), {"value": "-inf"}),
    ("gnss", (12.0, 13.0), {}),
    ("gnss", (14.0, 14.4), {"value": "inf"}),
)
NONFINITE_S = 18.0


@pytest.fixture(scope="module")
def nonfinite_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nonfinite")
    bursts = "".join(_fault("nan_burst", s, *w, **k) for s, w, k in NONFINITE)
    drops = "".join(_fault("dropout", s, *w) for s, w, _k in NONFINITE)
    return _run(tmp, "nan_bursts", bursts, NONFINITE_S), _run(tmp, "dropped", drops, NONFINITE_S)


def test_nonfinite_bursts_leave_the_state_bit_identical_to_dropping_those_samples(nonfinite_runs):
    (burst_dir, _), (drop_dir, _) = nonfinite_runs
    for name in ("estimate.csv", "truth.csv"):
        assert (burst_dir / name).read_bytes() == (drop_dir / name).read_bytes(), name


def test_nonfinite_bursts_are_rejected_and_counted(nonfinite_runs):
    """Counts from the windows: IMU 1 kHz, mag and baro 50 Hz, GNSS 5 Hz. A non-finite GNSS position cannot
    travel (Fix2 and HIL_GPS carry integers): the node sends "no fix", which the driver rejects and counts."""
    (_, rep), (_, rep_drop) = nonfinite_runs
    n = {s: 0 for s in ("imu", "mag", "baro", "gnss")}
    rate = {"imu": 1000, "mag": 50, "baro": 50, "gnss": 5}
    for s, (t0, t1), _k in NONFINITE:
        n[s] += round((t1 - t0) * rate[s])
    assert rep["counters"]["imu_rejected_by_task"] == rep["counters"]["n_bad_imu"] == n["imu"] == 170
    sensors = rep["health"]["sensors"]
    # an Inf magnetometer value travels as the float16 saturation, 65504 G: out of range
    assert sensors["mag"]["nonfinite"] == 25 and sensors["mag"]["out_of_range"] == 10
    assert sensors["baro"]["nonfinite"] == n["baro"] and sensors["baro"]["out_of_range"] == 0
    assert n["mag"] == 35 and n["baro"] == 35 and n["gnss"] == 7
    assert rep["counters"]["gnss_no_fix_by_driver"] == n["gnss"] and rep_drop["counters"]["gnss_no_fix_by_driver"] == 0
    assert rep["health"]["counters"]["numeric_faults"] == n["imu"] + n["mag"] + n["baro"]
    # rejected before the filter: nothing non-finite reached a fusion, and the checks saw exactly the
    # samples of the run that dropped them
    assert all(f["nonfinite"] == 0 for f in rep["fusion"].values())
    assert rep["fusion"] == rep_drop["fusion"]
    for s in ("mag", "baro", "gnss"):
        a, b = dict(sensors[s]), dict(rep_drop["health"]["sensors"][s])
        for k in ("nonfinite", "out_of_range"):
            a.pop(k)
            b.pop(k)
        assert a == b, s
    assert rep["numeric"]["nonfinite_checks"] == 0
    assert any("nonfinite_input" in t["flags"] for t in rep["health"]["transitions"])


# --------------------------------------------------------------------------------------------------
# Row: GNSS glitch (a 50 m jump) → rejected by the gate; no reset storm
# --------------------------------------------------------------------------------------------------
# 2 s of fixes displaced 50 m horizontally (30 m north, 40 m east): shorter than the GNSS reset timeout
# (gnss_reset_timeout_s = 5 s, estimator/eskf/aid_control.py), so every glitched fix must be gated and none
# may reset the position
GLITCH = (10.0, 12.0)
GLITCH_MAX_ERR_M = 5.0       # a tenth of the jump (the clean cruise's horizontal error stays under 2.5 m)


@pytest.fixture(scope="module")
def glitch_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("glitch")
    return _run(tmp, "gnss_glitch", _fault("spike", "gnss", *GLITCH, pos_ned_m=[30.0, 40.0, 0.0]), 20.0)


def _horizontal_error_m(out: Path):
    est, tru = _csv(out / "estimate.csv"), _csv(out / "truth.csv")
    assert np.array_equal(est["t_us"], tru["t_us"])
    e = np.hypot(est["pn_m"] - tru["pn_m"], est["pe_m"] - tru["pe_m"])
    return est["t_us"], e, est


def test_gnss_glitch_is_gated_without_a_reset(glitch_run):
    out, rep = glitch_run
    n_glitched = round((GLITCH[1] - GLITCH[0]) * 5)                  # 5 Hz fixes
    assert rep["fusion"]["gnss_pos"]["rejected"] == n_glitched == 10
    assert rep["health"]["counters"]["gnss_glitches"] == n_glitched
    assert rep["health"]["counters"]["gnss_pos_resets"] == 0 and rep["counters"]["n_pos_reset"] == 0
    assert rep["health"]["counters"]["gnss_vel_resets"] == 0
    glitch_flag = [t["t_us"] for t in rep["health"]["transitions"] if "gps_glitch" in t["flags"]]
    assert glitch_flag and GLITCH[0] * 1e6 <= glitch_flag[0] <= GLITCH[0] * 1e6 + 500_000
    assert "gps_glitch" not in rep["health"]["flags"]                # cleared after the glitch
    t, e, _ = _horizontal_error_m(out)
    w = t >= 5_000_000
    # the filter coasted on the IMU and the GNSS velocity: it never followed the 50 m jump
    assert np.max(e[w]) < GLITCH_MAX_ERR_M


# --------------------------------------------------------------------------------------------------
# Row: frozen (stuck) sensor, each kind → detected as stale within 1 s; health flag
# --------------------------------------------------------------------------------------------------
FROZEN = {"imu": (5.0, 7.0), "mag": (8.0, 10.0), "baro": (11.0, 13.0), "gnss": (14.0, 16.0)}


@pytest.fixture(scope="module")
def frozen_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("frozen")
    return _run(tmp, "frozen_each", "".join(_fault("frozen", s, *w) for s, w in FROZEN.items()), 18.0)


@pytest.mark.parametrize("sensor", list(FROZEN))
def test_frozen_sensor_is_stale_within_1s_flagged_and_cleared(frozen_run, sensor):
    """The input check (firmware_sim/data_validator.py) flags a value repeated bit for bit for 0.5 s (and
    at least 3 times); the health monitor (10 Hz) raises ``<sensor>_stale`` and lowers it on the first
    fresh sample. The IMU is flagged only (still propagated: the filter's one process input)."""
    _, rep = frozen_run
    t0, t1 = (round(x * 1e6) for x in FROZEN[sensor])
    v = rep["health"]["sensors"][sensor]
    assert [e["stale"] for e in v["transitions"]] == [True, False] and v["stale_events"] == 1
    t_stale, t_fresh = (e["t_us"] for e in v["transitions"])
    assert t0 < t_stale <= t0 + 1_000_000                              # detected within 1 s
    assert t1 <= t_fresh <= t1 + 300_000                                # fresh again with the first live sample
    flag = f"{sensor}_stale"
    on = [t["t_us"] for t in rep["health"]["transitions"] if flag in t["flags"]]
    assert on and t0 < on[0] <= t0 + 1_000_000 and on[-1] < t1 + 400_000
    assert flag not in rep["health"]["flags"]
    others = [s for s in FROZEN if s != sensor]
    for s in others:                                                     # each flag only in its own window
        ws, we = (round(x * 1e6) for x in FROZEN[s])
        assert not any(ws + 400_000 < t["t_us"] < we and flag in t["flags"] for t in rep["health"]["transitions"])
    texts = [e["text"] for e in rep["telemetry"]["gcs"]["statustext"] if e["text"].startswith(f"{sensor}:")]
    assert len(texts) == 2 and "stale" in texts[0] and "fresh" in texts[1]


# --------------------------------------------------------------------------------------------------
# Row: GNSS outage of 30 s in a turn → error within the filter's own 3σ; back under 2× pre-outage RMS
# within 5 s of the return; at most one position reset
# --------------------------------------------------------------------------------------------------
# the turns scenario turns from heading 120° to 330° (30° bank) from t = 25 s: the outage covers that turn
OUTAGE = (25.0, 55.0)
OUTAGE_END_S = 65.0


@pytest.fixture(scope="module")
def outage_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("outage")
    return _run(tmp, "outage_in_turn", _fault("gnss_outage", "gnss", *OUTAGE), OUTAGE_END_S, base="turns")


def test_gnss_outage_of_30s_in_a_turn(outage_run):
    out, rep = outage_run
    t_us, e, est = _horizontal_error_m(out)
    tru = _csv(out / "truth.csv")
    t = t_us / 1e6
    o0, o1 = OUTAGE
    pre, dark, post = (t >= 10.0) & (t < o0), (t >= o0) & (t < o1), t >= o1
    # it is a turn: more than 90° of heading change at more than 25° of bank while the fix is out
    yaw = np.unwrap(np.radians(tru["yaw_deg"][dark]))
    assert np.degrees(np.ptp(yaw)) > 90.0 and np.max(np.abs(tru["roll_deg"][dark])) > 25.0
    # within the filter's own 3σ, per axis and horizontally, at every row of the outage
    en, ee = est["pn_m"] - tru["pn_m"], est["pe_m"] - tru["pe_m"]
    sn, se = est["sigma_pn_m"], est["sigma_pe_m"]
    assert np.all(np.abs(en[dark]) <= 3.0 * sn[dark]) and np.all(np.abs(ee[dark]) <= 3.0 * se[dark])
    assert np.all(e[dark] <= 3.0 * np.hypot(sn[dark], se[dark]))
    assert np.hypot(sn, se)[dark][-1] > 1.5 * np.hypot(sn, se)[pre][-1]       # and it knows it is unaided
    # after the return: under 2× the pre-outage RMS within 5 s, and it stays there
    rms_pre = float(np.sqrt(np.mean(e[pre] ** 2)))
    above = post & (e >= 2.0 * rms_pre)
    t_back = float(t[above].max()) - o1 if above.any() else 0.0
    assert t_back <= 5.0
    assert rep["counters"]["n_pos_reset"] <= 1 and rep["health"]["counters"]["gnss_pos_resets"] <= 1
    assert rep["numeric"]["nonfinite_checks"] == 0 and not np.isnan(e[t >= 5.0]).any()


# --------------------------------------------------------------------------------------------------
# Row: timestamp jumps, forward and backward → handled and counted; no state corruption
# --------------------------------------------------------------------------------------------------
# On the HIL link every sensor's message carries its sample time (DroneCAN's mag and baro do not: the
# driver stamps them at reception, so a timestamp fault cannot reach them there). The IMU is the filter's
# clock: its jumps are short; the aiding sensors' are ±300 ms, past both the delayed horizon and the
# "from the future" tolerance (firmware_sim/estimator_task.py FUTURE_TOL_US = 100 ms).
TSJ = (("imu", 6.0, 6.1, 20.0), ("imu", 7.0, 7.1, -20.0), ("mag", 8.0, 8.2, 300.0), ("mag", 9.0, 9.2, -300.0),
       ("baro", 10.0, 10.2, 300.0), ("baro", 11.0, 11.2, -300.0), ("gnss", 12.0, 13.0, 300.0),
       ("gnss", 14.0, 15.0, -300.0))
TSJ_RMSE_FACTOR = 1.3        # every RMSE of the faulted run within 30 % of the clean run's (measured: ≤ 1.19×)


@pytest.fixture(scope="module")
def timestamp_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("timestamps")
    jumps = "".join(_fault("timestamp_jump", s, a, b, offset_ms=o) for s, a, b, o in TSJ)
    hil = ("--links", "hil")
    return _run(tmp, "timestamp_jumps", jumps, 20.0, args=hil), _run(tmp, "clean_hil", "", 20.0, args=hil)


def test_timestamp_jumps_are_handled_and_counted(timestamp_runs):
    (_, rep), _clean = timestamp_runs
    c = rep["counters"]
    # IMU: after the +20 ms window, 20 samples are stamped before the last one; in the −20 ms window, 20
    # more: dropped and counted (dt ≤ 0), the filter's time stays monotonic
    assert c["imu_rejected_by_task"] == 40 and c["n_bad_dt"] >= 40
    # forward jumps of the aiding sensors: from the future, rejected before any other check
    assert (c["mag_future_by_task"], c["baro_future_by_task"], c["gnss_future_by_task"]) == (10, 10, 5)
    # backward jumps: older than the delayed horizon, late (10 + 10 + 5), never fused at the wrong time
    assert c["n_meas_late"] >= 25
    assert rep["fusion"]["gnss_pos"]["rejected"] == 0 and rep["health"]["counters"]["gnss_glitches"] == 0


def test_timestamp_jumps_leave_no_state_corruption(timestamp_runs):
    (out, rep), (_, clean) = timestamp_runs
    est = _csv(out / "estimate.csv")
    assert not np.isnan(est["qw"][est["t_us"] >= 1_000_000]).any()
    q = np.stack([est[k] for k in ("qw", "qx", "qy", "qz")], axis=1)[est["t_us"] >= 1_000_000]
    assert np.max(np.abs(np.linalg.norm(q, axis=1) - 1.0)) < 1e-5
    assert rep["numeric"]["nonfinite_checks"] == 0 and rep["numeric"]["min_eig_P"] > 0.0
    for group in ("attitude_rmse_deg", "position_rmse_m", "velocity_rmse_mps"):
        for axis, v in rep[group].items():
            assert v <= TSJ_RMSE_FACTOR * clean[group][axis], (group, axis, v, clean[group][axis])
    assert rep["counters"]["n_pos_reset"] == rep["counters"]["n_vel_reset"] == 0


# --------------------------------------------------------------------------------------------------
# Row: IMU clipping in vibration → flagged, counted; no NaN
# --------------------------------------------------------------------------------------------------
# 150 Hz vibration added before the range clip of the default profile (±16 g, ±2000 °/s): 20 g on the
# accelerometer for 0.5 s, 2500 °/s on the gyro for 0.2 s, three axes 120° apart (so at every sample at
# least one axis is beyond its full scale)
VIB_ACCEL = (8.0, 8.5)
VIB_GYRO = (10.0, 10.2)


@pytest.fixture(scope="module")
def vibration_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("vibration")
    faults = (_fault("vibration", "imu", *VIB_ACCEL, accel_amplitude_g=20.0, freq_hz=150.0)
              + _fault("vibration", "imu", *VIB_GYRO, gyro_amplitude_dps=2500.0, freq_hz=150.0))
    return _run(tmp, "vibration_clip", faults, 20.0)


def test_imu_clipping_in_vibration_is_flagged_and_counted_without_nan(vibration_run):
    out, rep = vibration_run
    c, h = rep["counters"], rep["health"]
    assert c["accel_clipped_by_task"] == h["counters"]["accel_clipped"] == 500      # every sample of 0.5 s
    assert c["gyro_clipped_by_task"] == h["counters"]["gyro_clipped"] == 200
    for flag, (t0, t1) in (("accel_error", VIB_ACCEL), ("gyro_clipping", VIB_GYRO)):
        on = [t["t_us"] for t in h["transitions"] if flag in t["flags"]]
        assert on and t0 * 1e6 <= on[0] <= t0 * 1e6 + 100_000, flag          # raised at the next 10 Hz check
        off = [t["t_us"] for t in h["transitions"] if t["t_us"] > on[0] and flag not in t["flags"]]
        assert off and t1 * 1e6 <= off[0] <= t1 * 1e6 + 200_000, flag        # and lowered after the window
    assert flag not in h["flags"] and "accel_error" not in h["flags"]
    est = _csv(out / "estimate.csv")
    w = est["t_us"] >= 1_000_000
    for k in ("qw", "qx", "qy", "qz", "pn_m", "pe_m", "pd_m", "vn_mps", "ve_mps", "vd_mps", "sigma_pn_m"):
        assert np.all(np.isfinite(est[k][w])), k
    assert rep["numeric"]["nonfinite_checks"] == 0 and rep["numeric"]["min_eig_P"] > 0.0
    assert c["n_bad_imu"] == 0                                   # clipped samples are at, not beyond, the limit


# --------------------------------------------------------------------------------------------------
# Row: 50 % link loss in bursts, corrupted and reordered frames (HIL and DroneCAN) → counted; degrades
# gracefully; no exception
# --------------------------------------------------------------------------------------------------
# Gilbert-Elliott bursts with enter = exit: half the time in the Bad state (loses everything), mean burst
# 1/exit messages (HIL: 20 messages, 20 ms of 1 kHz HIL_SENSOR) or frames (CAN: 10 frames); bit errors
# (HIL: the MAVLink CRC rejects the frame; CAN: CRC-15, an error frame and a retransmission) and 2-5 %
# of the messages held back 5 ms (overtaken: reordered)
LOSSY = {
    "hil": '\n[links]\nmapping = "hil"\n\n[links.hil]\nlatency_us = 300\njitter = "uniform"\njitter_us = 200\n'
           "burst_enter = 0.05\nburst_exit = 0.05\nber = 1e-5\nreorder = 0.02\nreorder_delay_us = 5000\n",
    "can": "\n[links.can]\nburst_enter = 0.1\nburst_exit = 0.1\nber = 1e-5\nreorder = 0.05\nreorder_delay_us = 5000\n",
}
# graceful: bounds on every axis's RMSE over the scored run (clean cruise, 30 s: position ≤ 2.2 m (down;
# horizontal 1.95 m), attitude ≤ 0.36°, velocity ≤ 0.022 m/s)
LOSSY_MAX_RMSE = {"position_rmse_m": 3.5, "attitude_rmse_deg": 2.0, "velocity_rmse_mps": 0.25}


@pytest.fixture(scope="module", params=list(LOSSY))
def lossy_run(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(f"lossy_{request.param}")
    return request.param, _run(tmp, f"lossy_{request.param}", "", 30.0, extra=LOSSY[request.param])


def test_lossy_link_is_counted_and_degrades_gracefully(lossy_run):
    link, (out, rep) = lossy_run
    L = rep["links"]
    if link == "hil":
        st, ch = L["hil"], L["hil_link"]["channel"]
        assert 0.4 < st["dropped"] / st["sent"] < 0.6 and ch["lost_burst"] == st["dropped"]
        assert st["corrupted"] > 0 and st["rejected"] >= st["corrupted"]            # the CRC caught every hit
        assert ch["reordered"] > 0
        # reordered IMU samples arrive after a newer one: dropped by the filter (dt ≤ 0) and counted
        assert rep["counters"]["imu_rejected_by_task"] > 0 and rep["counters"]["n_bad_dt"] > 0
        assert L["hil_link"]["samples"]["imu"]["delivered"] == rep["counters"]["n_imu"] + \
            rep["counters"]["imu_rejected_by_task"]
    else:
        st, bus = L["can"], L["can_bus"]
        assert 0.4 < bus["channel"]["lost_burst"] / bus["bus"]["frames"] < 0.6
        assert st["dropped"] > 0.4 * st["sent"] and bus["rx_errors"]["missing"] > 0      # broken transfers
        assert bus["channel"]["frames_hit"] > 0 and st["retransmitted"] == bus["channel"]["frames_hit"]
        assert bus["channel"]["reordered"] > 0
        assert rep["counters"]["n_imu"] == 30_000                                   # the IMU is not on the bus
    # still converged and aided at the end, within the stated bounds, nothing non-finite
    for group, bound in LOSSY_MAX_RMSE.items():
        assert max(rep[group].values()) < bound, (group, rep[group])
    assert {"attitude", "velocity_horiz", "pos_horiz_abs"} <= set(rep["health"]["flags"])
    assert rep["numeric"]["nonfinite_checks"] == 0
    assert all(f["fused"] > 0.15 * 30 * rate for f, rate in zip(
        (rep["fusion"][k] for k in ("gnss_pos", "baro", "mag")), (5, 50, 50), strict=True))


# --------------------------------------------------------------------------------------------------
# The pieces behind the rows, one by one
# --------------------------------------------------------------------------------------------------
def test_a_pressure_that_is_not_positive_gives_a_nan_altitude_not_a_complex_number():
    from firmware_sim.drivers import altitude_from_pressure

    for p in (-1.0, 0.0, -np.inf, np.nan):
        assert np.isnan(altitude_from_pressure(p)), p
    assert altitude_from_pressure(np.inf) == -np.inf
    assert abs(altitude_from_pressure(101325.0)) < 1e-9


def test_a_fix_with_a_nonfinite_velocity_or_accuracy_still_encodes_gps_raw_int():
    from firmware_sim.telemetry import _cm_u16, _mm_u32

    assert _cm_u16(np.nan) == 0xFFFF and _cm_u16(51.44) == 5144 and _cm_u16(1e9) == 0xFFFE
    # unknown (NaN) or not a length: UINT32_MAX, the largest uncertainty, never 0 (which would claim a perfect fix)
    assert _mm_u32(np.nan) == 2**32 - 1 and _mm_u32(np.inf) == 2**32 - 1 and _mm_u32(-1.0) == 2**32 - 1
    assert _mm_u32(2.5) == 2500 and _mm_u32(1e12) == 2**32 - 1
