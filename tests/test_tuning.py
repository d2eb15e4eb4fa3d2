"""The firmware's parameters are the firmware's (issue 13): derived from the declared parts, overridden by the
scenario's [firmware] table, RunConfig.firmware_overrides, --params and the ground station, each with its origin."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from estimator.eskf.filter import DEG, EskfConfig
from firmware_sim import tuning
from firmware_sim.drivers import altitude_from_pressure
from firmware_sim.firmware import Firmware, FirmwareConfig
from firmware_sim.mav_params import f32
from hil.run import RunConfig, _tuning_layers, world_field_ned_gauss
from hil.scenario import ScenarioError, load_scenario
from hil.sensors import load_profile
from links.messages import GnssFix
from tests.conftest import ROOT, kfsitl

CRUISE = ROOT / "hil" / "scenarios" / "cruise.toml"
HOME = (47.397742, 8.545594, 488.0)


def _bits(v):
    """Exact bits of a config value (floats by their hex, tuples/dicts element-wise)."""
    if isinstance(v, (float, np.floating)):
        return float(v).hex()
    if isinstance(v, (tuple, list)):
        return tuple(_bits(x) for x in v)
    if isinstance(v, dict):
        return {k: _bits(x) for k, x in v.items()}
    return v


# ---- the datasheet derivation --------------------------------------------------------------------------

def test_the_default_profile_gives_eskf_configs_values_bit_for_bit():
    """With no override the firmware's configuration is exactly what it was (EskfConfig's defaults, the
    150 ms horizon of a 120 ms receiver, the 0.8 Gauss-Markov share): the byte identity of every run rests on it."""
    m_ned = tuple(float(x) for x in world_field_ned_gauss(*HOME))
    t = tuning.resolve(load_profile("default"), (), HOME[2])
    got, want = t.eskf_config(m_ned), EskfConfig(mag_ned_gauss=m_ned, delay_us=150_000)
    for f in dataclasses.fields(EskfConfig):
        assert _bits(getattr(got, f.name)) == _bits(getattr(want, f.name)), f.name
    assert t.values["gnss_gm_fraction"].hex() == (0.8).hex()
    assert t.delay_us == 150_000 and t.fix_offset_us() == 0
    for key in ("gyro_noise_rps_rthz", "accel_noise_mps2_rthz", "mag_noise_gauss", "baro_noise_m", "gnss_delay_ms",
                "gnss_gm_fraction", "gnss_gm_tau_s"):
        assert t.origins[key] == "datasheet", key
    for key in ("gyro_bias_rw_rps_rts", "gnss_pos_gate_sigma", "gap_accel_sigma_mps2", "gnss_reset_timeout_s"):
        assert t.origins[key] == "default", key
    # the literal figures of issue 5, converted independently
    assert got.gyro_noise == 0.0028 * DEG and got.accel_noise == 70e-6 * 9.80665


def test_datasheet_profiles_are_tuned_to_their_own_parts():
    px = tuning.resolve(load_profile("pixhawk6x_like"), (), HOME[2], 0.5).values
    imu = load_profile("pixhawk6x_like")["imu"]
    # white noise density of the datasheet figure and of the LSB's quantisation (σ_q = LSB/√12 at 1 kHz)
    q = imu["gyro_lsb_dps"] / math.sqrt(12.0) / math.sqrt(1000.0)
    assert px["gyro_noise_rps_rthz"] == pytest.approx(math.hypot(0.0028, q) * math.pi / 180.0, rel=1e-12)
    # RM3100 noise, its LSB and the declared 0.5 % soft-iron residual of the installation on a 0.5 G field
    assert px["mag_noise_gauss"] == pytest.approx(math.sqrt(0.00015 ** 2 + 0.000133333 ** 2 / 12.0 + 0.0025 ** 2),
                                                  rel=1e-12)
    # MS5611: 1.2 Pa noise and a 1 Pa LSB through the ISA slope at 488 m, checked by a central difference
    h = altitude_from_pressure
    from hil.isa import pressure_from_altitude

    p = pressure_from_altitude(HOME[2])
    slope = abs(h(p + 0.5) - h(p - 0.5))
    assert px["baro_noise_m"] == pytest.approx(math.hypot(1.2, 1.0 / math.sqrt(12.0)) * slope, rel=1e-5)
    rtk = tuning.resolve(load_profile("rtk_bmi088"), (), HOME[2])
    assert rtk.values["gnss_gm_fraction"] == 0.5 and rtk.values["gnss_gm_tau_s"] == 30.0
    assert rtk.gm_sigmas_m() == pytest.approx((math.sqrt(0.5) * 0.017, math.sqrt(0.5) * 0.030))
    assert rtk.values["accel_noise_mps2_rthz"] > 175e-6 * 9.80665       # + the 24 g range's LSB


def test_overrides_apply_in_order_and_keep_their_origin():
    prof = load_profile("default")
    base = tuning.resolve(prof, (), HOME[2])
    t = tuning.resolve(prof, (("scenario", {"gnss_delay_ms": 60, "gyro_noise_scale": 2.0}),
                              ("override", {"gyro_noise_scale": 3.0, "accel_noise_mps2_rthz": 0.002,
                                            "mag_gate_sigma": 4})), HOME[2])
    assert t.values["gnss_delay_ms"] == 60.0 and t.origins["gnss_delay_ms"] == "scenario"
    assert t.fix_offset_us() == 60_000 and t.delay_us == 150_000
    # the last scale wins and multiplies the density in effect; the density takes the later origin
    assert t.values["gyro_noise_rps_rthz"] == base.values["gyro_noise_rps_rthz"] * 3.0
    assert t.origins["gyro_noise_rps_rthz"] == "override" and t.origins["gyro_noise_scale"] == "override"
    assert t.values["accel_noise_mps2_rthz"] == 0.002 and t.origins["accel_noise_mps2_rthz"] == "override"
    cfg = t.eskf_config((0.2, 0.0, 0.4))
    assert cfg.gates_sigma["mag"] == 4.0 and cfg.gates_sigma["gnss_pos"] == 5.0
    assert tuning.resolve(prof, (("scenario", {"gnss_delay_ms": 300}),), HOME[2]).delay_us == 330_000


def test_run_config_overrides_are_validated_and_come_after_the_scenario():
    sc = load_scenario("cruise")
    sc = {**sc, "firmware": {"gnss_delay_ms": 80}}
    layers = _tuning_layers(RunConfig(scenario=sc, firmware_overrides={"accel_noise_scale": 1.5}))
    assert layers == (("scenario", {"gnss_delay_ms": 80}), ("override", {"accel_noise_scale": 1.5}))
    for bad, what in (({"no_such": 1}, "unknown key 'firmware.no_such'"),
                      ({"gyro_noise_scale": "2"}, "must be a number"),
                      ({"gnss_delay_ms": 501}, "out of range")):
        with pytest.raises(ScenarioError, match=what):
            _tuning_layers(RunConfig(scenario=sc, firmware_overrides=bad))


# ---- bad [firmware] tables: one line, exit 2 -----------------------------------------------------------

@pytest.mark.parametrize("table, what", [
    ("bogus_key = 1", "unknown key 'firmware.bogus_key'"),
    ('gnss_delay_ms = "60"', "'firmware.gnss_delay_ms' must be a number"),
    ("gnss_delay_ms = true", "'firmware.gnss_delay_ms' must be a number"),
    ("gnss_delay_ms = -1", "'firmware.gnss_delay_ms' = -1 is out of range [0.0, 500.0]"),
    ("gyro_noise_scale = 0", "'firmware.gyro_noise_scale' = 0 is out of range"),
    ("gnss_gm_fraction = 1.0", "'firmware.gnss_gm_fraction' = 1.0 is out of range"),
])
def test_a_bad_firmware_table_is_one_error_line_and_exit_2(tmp_path, table, what):
    p = tmp_path / "bad.toml"
    p.write_text(CRUISE.read_text() + f"\n[firmware]\n{table}\n")
    r = kfsitl("run", "--scenario", str(p), "--duration", "1", "--mavlink-out", "none", "--out", str(tmp_path / "o"),
               timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("kfsitl: error: ") and what in lines[0], r.stderr


# ---- params file and ground station: origins, live effect ----------------------------------------------

class _Port:
    def __init__(self):
        self._q, self.last_arrival_us = [], []

    def send(self, t_us, msg):
        self._q.append((t_us, msg))

    def receive(self, t_now_us):
        out = [(t, m) for t, m in self._q if t <= t_now_us]
        self._q = [(t, m) for t, m in self._q if t > t_now_us]
        self.last_arrival_us = [t for t, _ in out]
        return [m for _, m in out]


def test_params_file_and_ground_station_set_the_origin_and_act_live():
    imu, port = _Port(), _Port()
    cfg = FirmwareConfig(home=HOME, mag_ned_gauss=(0.216, 0.0176, 0.424), sensor_profile=load_profile("default"),
                         tuning_layers=(("scenario", {"baro_gate_sigma": 6.0}),),
                         params={"EKF_MAG_NOISE": 0.01, "EKF_GYR_B_RW": 2e-5})
    fw = Firmware(cfg, imu, port)
    seen = []
    fw.est.on_gnss = seen.append           # what the estimator is handed (after the firmware's GNSS stamping)
    fix = GnssFix(1_000_000, HOME[0], HOME[1], HOME[2], np.zeros(3), 3, 12, 1.0, 2.0, 0.05)
    port.send(1_120_000, fix)
    fw.sensor_drv.service(1_120_000)
    assert seen[-1].t_us == 1_000_000                  # delay as declared: the stamp as is

    set_msg = mavlink2.MAVLink_param_set_message(1, 1, b"EKF_GPS_DELAY", 60.0, mavlink2.MAV_PARAM_TYPE_REAL32)
    fw.gcs.handle(set_msg, 2_000_000)
    port.send(2_120_000, dataclasses.replace(fix, t_us=2_000_000))
    fw.sensor_drv.service(2_120_000)
    assert seen[-1].t_us == 2_060_000                  # fused at output time − 60 ms: 60 ms late
    fw.gcs.handle(mavlink2.MAVLink_param_set_message(1, 1, b"EKF_BARO_NOISE", 0.5, 9), 2_100_000)
    assert fw.est.baro_var == 0.25 and fw.est.mag_var == f32(0.01) ** 2
    fw.close()

    p = fw.report()["firmware_params"]
    assert p["gnss_delay_ms"] == {"value": 60.0, "unit": "ms", "origin": "ground station"}
    assert p["baro_noise_m"]["origin"] == "ground station" and p["baro_noise_m"]["value"] == 0.5
    assert p["mag_noise_gauss"] == {"value": f32(0.01), "unit": "gauss", "origin": "params file"}
    assert p["gyro_bias_rw_rps_rts"]["origin"] == "params file"
    assert p["baro_gate_sigma"] == {"value": 6.0, "unit": "σ", "origin": "scenario"}
    assert p["gyro_noise_rps_rthz"]["origin"] == "datasheet" and p["gnss_pos_gate_sigma"]["origin"] == "default"
    assert p["fusion_delay_ms"]["value"] == 150.0
    assert set(p) == set(tuning.BY_KEY) | set(tuning.DERIVED)
    assert {o["origin"] for o in p.values()} <= set(tuning.ORIGINS)


# ---- the mistuned scenario (the check) ---------------------------------------------------------

def _run(tmp_path: Path, name: str, extra: str = "") -> dict:
    p = tmp_path / f"{name}.toml"
    p.write_text(CRUISE.read_text() + extra)
    out = tmp_path / name
    r = kfsitl("run", "--scenario", str(p), "--mavlink-out", "none", "--quiet", "--out", str(out))
    assert r.returncode == 0, r.stderr
    return json.loads((out / "report.json").read_text())


def test_a_60_ms_gnss_delay_against_the_receivers_120_ms_is_worse(tmp_path):
    matched = _run(tmp_path, "matched")
    mistuned = _run(tmp_path, "mistuned", "\n[firmware]\ngnss_delay_ms = 60\n")
    assert matched["firmware_params"]["gnss_delay_ms"] == {"value": 120.0, "unit": "ms", "origin": "datasheet"}
    assert mistuned["firmware_params"]["gnss_delay_ms"] == {"value": 60.0, "unit": "ms", "origin": "scenario"}
    h_ok, h_bad = (r["position_rmse_m"]["horizontal"] for r in (matched, mistuned))
    assert h_bad >= 1.1 * h_ok, (h_ok, h_bad)
    assert mistuned["nis"]["gnss_pos"]["mean"] > matched["nis"]["gnss_pos"]["mean"]
    assert mistuned["nis"]["gnss_vel"]["mean"] > matched["nis"]["gnss_vel"]["mean"]


def test_the_readme_maps_every_tunable_to_its_mavlink_and_px4_names():
    text = (ROOT / "README.md").read_text()
    rows = {}
    for line in text.splitlines():
        if line.startswith("| `") and line.count("|") == 5:
            cells = [c.strip() for c in line.split("|")[1:-1]]
            rows[cells[0].strip("`")] = cells
    for t in tuning.TUNABLES:
        assert t.key in rows, t.key
        _, mav, px4, _ = rows[t.key]
        assert (mav.startswith(f"`{t.mav}`") if t.mav else mav.startswith("–")), (t.key, mav)
        assert (px4.startswith(f"`{t.px4}`") if t.px4 else px4.startswith("–")), (t.key, px4)
