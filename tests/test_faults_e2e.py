"""Faults from a scenario file reach the estimator and are gated, rejected and counted, end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from tests.conftest import kfsitl

CRUISE = Path(__file__).resolve().parents[1] / "hil" / "scenarios" / "cruise.toml"
FAULTS = """
[[fault]]
kind = "spike"
sensor = "gnss"
t_start_s = 12.0
t_end_s = 13.0
pos_ned_m = [60.0, 0.0, 0.0]

[[fault]]
kind = "nan_burst"
sensor = "imu"
t_start_s = 14.0
t_end_s = 14.1

[[fault]]
kind = "nan_burst"
sensor = "mag"
t_start_s = 15.0
t_end_s = 15.2
"""


def test_spike_nan_faults_are_gated_rejected_and_counted(tmp_path):
    sc = tmp_path / "cruise_faults.toml"
    sc.write_text(CRUISE.read_text().replace('name = "cruise"', 'name = "cruise_faults"') + FAULTS)
    out = tmp_path / "out"
    r = kfsitl("run", "--scenario", str(sc), "--duration", "20", "--out", str(out), "--mavlink-out", "none",
               "--quiet")
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "report.json").read_text())
    fus = rep["fusion"]
    assert fus["gnss_pos"]["rejected"] == 5            # the 5 spiked fixes at 5 Hz, χ²-gated
    assert fus["gnss_vel"]["rejected"] == 0
    # 0.2 s of NaN at 50 Hz: rejected by the input check, before the filter (firmware_sim/data_validator.py)
    assert rep["health"]["sensors"]["mag"]["nonfinite"] == 10 and fus["mag"]["nonfinite"] == 0
    assert rep["counters"]["imu_rejected_by_task"] == 100   # 0.1 s of NaN IMU at 1 kHz
    assert rep["attitude_rmse_deg"]["roll"] < 1.0 and rep["position_rmse_m"]["horizontal"] < 5.0
    assert rep["numeric"]["nonfinite_checks"] == 0
    # the NaN bursts raise the numeric-fault counter; the spikes are GNSS glitches
    assert rep["health"]["counters"]["numeric_faults"] == 100 + 10
    assert rep["health"]["counters"]["gnss_glitches"] == 5


def test_bad_fault_table_is_a_clear_error(tmp_path):
    sc = tmp_path / "bad_fault.toml"
    sc.write_text(CRUISE.read_text() + '\n[[fault]]\nkind = "explode"\nt_start_s = 1.0\nt_end_s = 2.0\n')
    r = kfsitl("run", "--scenario", str(sc), "--duration", "2", "--mavlink-out", "none")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "bad_fault.toml" in r.stderr and "kind" in r.stderr


STRAIGHT = """
name = "{name}"
description = "c172x straight and level at 100 kt, no manoeuvres"
vehicle = "c172x"
duration_s = 20.0
seed = 1
convergence_s = 5.0

[home]
lat_deg = 47.397742
lon_deg = 8.545594
alt_m = 488.0

[initial]
alt_agl_m = 300.0
speed_kts = 100.0
heading_deg = 0.0
"""
FROZEN_MAG = """
[[fault]]
kind = "frozen"
sensor = "mag"
t_start_s = 8.0
t_end_s = 12.0
"""


def _straight_run(tmp_path, name: str, faults: str = ""):
    sc = tmp_path / f"{name}.toml"
    sc.write_text(STRAIGHT.format(name=name) + faults)
    out = tmp_path / name
    r = kfsitl("run", "--scenario", str(sc), "--out", str(out), "--mavlink-out", "none", "--quiet")
    assert r.returncode == 0, r.stderr
    est = np.genfromtxt(out / "estimate.csv", delimiter=",", names=True)
    tru = np.genfromtxt(out / "truth.csv", delimiter=",", names=True)
    assert np.array_equal(est["t_us"], tru["t_us"])
    yaw_err_deg = (est["yaw_deg"] - tru["yaw_deg"] + 180.0) % 360.0 - 180.0
    return est["t_us"], yaw_err_deg, est["sigma_yaw_deg"], json.loads((out / "report.json").read_text())


def test_frozen_magnetometer_is_stale_within_1s_not_fused_and_leaves_yaw_alone(tmp_path):
    """Issue 12 item 10. A stuck magnetometer repeats one noisy sample (here 10 mG off the live field,
    a 2σ draw of its 5 mG noise) with fresh reception stamps. Fused 200 times as independent, it was a
    constant error that the filter explained along straight flight's unobservable directions (yaw vs
    hard iron, tilt vs accelerometer bias): yaw error −4.8° → −20°, and no innovation failed the gate.

    Bound: straight flight does not observe yaw apart from the hard iron, so the yaw of the no-fault
    run wanders with the magnetometer noise it fuses (σ_yaw 3.5° → 1.8°). Without the frozen samples
    the faulted run is another estimate of the same quantity from fewer samples: at every time from
    the fault's start on, the two may differ by no more than the 1-σ of their difference,
    √(σ0² + σ1²) from each filter's own covariance (fixed: ≤ 0.87 of it; unfixed: 5.3×, 18°), and
    the yaw error stays inside the no-fault run's own excursion (5.8°; unfixed: 20.6°).
    """
    t, err0, sig0, rep0 = _straight_run(tmp_path, "straight")
    t1, err1, sig1, rep1 = _straight_run(tmp_path, "frozen_mag", FROZEN_MAG)
    assert np.array_equal(t, t1)
    w = t >= 8_000_000
    assert np.all(np.abs(err1[w] - err0[w]) <= np.hypot(sig0[w], sig1[w]))
    assert np.max(np.abs(err1[w])) < 6.0
    # detection: stale within 1 s of the fault's start, cleared by the first live sample after it
    mag = rep1["health"]["sensors"]["mag"]
    assert [e["stale"] for e in mag["transitions"]] == [True, False]
    t_stale, t_fresh = (e["t_us"] for e in mag["transitions"])
    assert 8_000_000 < t_stale <= 9_000_000 and 12_000_000 <= t_fresh < 12_100_000
    flags = [(tr["t_us"], "mag_stale" in tr["flags"]) for tr in rep1["health"]["transitions"]]
    raised = [tt for tt, on in flags if on]
    assert raised and 8_000_000 < raised[0] <= 9_000_000
    assert not flags[-1][1]                                     # and lowered after the window
    # not one frozen sample fused: the 4 s at 50 Hz are exactly the mag fusions missing
    assert mag["not_fused"] == 200 and mag["stale_events"] == 1
    assert rep0["fusion"]["mag"]["fused"] - rep1["fusion"]["mag"]["fused"] == 200
    assert rep0["health"]["sensors"]["mag"]["not_fused"] == 0
    for sensor in ("baro", "gnss"):
        assert rep1["health"]["sensors"][sensor]["stale_events"] == 0
    # the ground station hears it: one STATUSTEXT each way, and SYS_STATUS drops the mag's health bit
    texts = [(e["t_us"], e["text"]) for e in rep1["telemetry"]["gcs"]["statustext"] if e["text"].startswith("mag:")]
    assert [x for _, x in texts] == ["mag: stale (stuck value), not fused", "mag: fresh again, fused"]
    assert t_stale <= texts[0][0] <= t_stale + 100_000 and t_fresh <= texts[1][0] <= t_fresh + 100_000
    mag_bit = mavutil.mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    log = mavutil.mavlink_connection(str(tmp_path / "frozen_mag" / "telemetry.tlog"))
    healthy = []
    while (m := log.recv_match(type="SYS_STATUS")) is not None:
        healthy.append((round(m._timestamp * 1e6), bool(m.onboard_control_sensors_health & mag_bit)))
    t_lowered = next(tt for tt, on in flags if tt > raised[0] and not on)      # the health flag's own window
    assert len(healthy) >= 15 and all(ok == (not raised[0] <= tt < t_lowered) for tt, ok in healthy)
    assert sum(not ok for _, ok in healthy) >= 3


FROZEN_BARO_GNSS = """
[[fault]]
kind = "dropout"
sensor = "mag"
t_start_s = 5.0
t_end_s = 7.0

[[fault]]
kind = "frozen"
sensor = "baro"
t_start_s = 8.0
t_end_s = 12.0

[[fault]]
kind = "frozen"
sensor = "gnss"
t_start_s = 14.0
t_end_s = 17.0
"""


def test_frozen_baro_and_gnss_are_stale_within_1s_and_not_fused_and_a_silent_mag_times_out(tmp_path):
    """The same validator guards the baro and GNSS. A frozen GNSS fix (position held while the aircraft
    flies on at 51 m/s) used to be fused for its velocity and χ²-rejected for its position, 15
    "glitches"; now it is stale, not fused, and the horizontal-position flag drops 1 s after the last
    fresh fix. The baro, a scalar whose float32 pressure repeats by chance now and then, fuses repeats
    until it is stale (0.5 s), and none after. A magnetometer that stops sending for 2 s times out
    after 1 s of silence."""
    _, _, _, rep = _straight_run(tmp_path, "frozen_baro_gnss", FROZEN_BARO_GNSS)
    assert rep["fusion"]["gnss_pos"]["rejected"] == 0 and rep["health"]["counters"]["gnss_glitches"] == 0
    sensors = rep["health"]["sensors"]
    baro, gnss = sensors["baro"], sensors["gnss"]
    (tb_stale, tb_fresh), (tg_stale, tg_fresh) = ([e["t_us"] for e in s["transitions"]] for s in (baro, gnss))
    assert [e["stale"] for e in baro["transitions"]] == [e["stale"] for e in gnss["transitions"]] == [True, False]
    assert 8_000_000 < tb_stale <= 9_000_000 and 12_000_000 <= tb_fresh < 12_100_000
    assert 14_000_000 < tg_stale <= 15_000_000 and 17_000_000 <= tg_fresh < 17_300_000
    assert gnss["not_fused"] == 15                                                   # 3 s at 5 Hz
    assert baro["not_fused"] == (tb_fresh - tb_stale) // 20_000                      # from stale on, at 50 Hz
    assert sensors["mag"]["stale_events"] == 0 and sensors["mag"]["not_fused"] == 0
    assert sensors["mag"]["timeouts"] == 1 and baro["timeouts"] == gnss["timeouts"] == 0
    silent = [t["t_us"] for t in rep["health"]["transitions"] if "mag_timeout" in t["flags"]]
    assert silent and 6_000_000 <= silent[0] <= 6_100_000        # last sample at 4.98 s, + 1 s, 10 Hz checks
    back = [t["t_us"] for t in rep["health"]["transitions"]
            if t["t_us"] > silent[0] and "mag_timeout" not in t["flags"]]
    assert back and 7_000_000 <= back[0] <= 7_100_000
    on = {name: [t["t_us"] for t in rep["health"]["transitions"] if name in t["flags"]]
          for name in ("baro_stale", "gnss_stale")}
    assert on["baro_stale"][0] <= 9_000_000 and on["gnss_stale"][0] <= 15_000_000
    assert "baro_stale" not in rep["health"]["flags"] and "gnss_stale" not in rep["health"]["flags"]
    lost = [t["t_us"] for t in rep["health"]["transitions"] if "pos_horiz_abs" not in t["flags"]
            and t["t_us"] > 14_000_000]
    assert lost and lost[0] <= 14_000_000 + 1_500_000      # no fresh fix: horizontal position unaided
