"""Built-in scenarios load, list, and do what they claim end to end."""

from __future__ import annotations

import json

import pytest

from hil.scenario import list_scenarios, load_scenario
from tests.conftest import kfsitl


def test_every_builtin_scenario_loads_and_is_listed():
    names = [n for n, _ in list_scenarios()]
    assert {"cruise", "gps_outage", "mag_disturbance", "turns", "windy", "aggressive", "hover_box",
            "static"} <= set(names)
    for n in names:
        sc = load_scenario(n)
        assert sc["name"] == n and sc["duration_s"] > 0


@pytest.mark.parametrize("name", ["gps_outage", "mag_disturbance"])
def test_fault_scenarios_are_survived_and_counted(tmp_path, name):
    out = tmp_path / name
    r = kfsitl("run", "--scenario", name, "--out", str(out), "--mavlink-out", "none", "--quiet")
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "report.json").read_text())
    fus = rep["fusion"]
    if name == "gps_outage":
        # 20 s without a fix at 5 Hz: 100 fixes never reach the filter; it recovers after
        assert fus["gnss_pos"]["fused"] == 298 - 100 and fus["gnss_pos"]["rejected"] == 0
        assert rep["position_rmse_m"]["horizontal"] < 5.0
        # the horizontal-position flag drops during the outage and returns with the fix
        tr = [(e["t_us"], "pos_horiz_abs" in e["flags"]) for e in rep["health"]["transitions"]]
        lost = [t for t, ok in tr if not ok and t > 20e6]
        assert lost and 25e6 < lost[0] < 27.5e6
        back = [t for t, ok in tr if ok and t > lost[0]]     # (other flags, e.g. gnss_timeout, change too)
        assert back and 45e6 <= back[0] < 47e6
        assert "pos_horiz_abs" in rep["health"]["flags"]
        # no fix for 20 s: the GNSS input timed out once, 1 s after the last fix, and is back
        gnss = rep["health"]["sensors"]["gnss"]
        assert gnss["timeouts"] == 1 and gnss["stale_events"] == 0 and "gnss_timeout" not in rep["health"]["flags"]
    else:
        # every magnetometer sample of the 10 s window at 50 Hz is gated, none outside it: in 3-D for
        # 5 s, then (aiding control, estimator/eskf/aid_control.py) as a heading, until the 3-D field
        # passes again when the disturbance ends
        assert fus["mag"]["rejected"] + fus["heading"]["rejected"] == 500 and fus["heading"]["fused"] == 0
        c = rep["health"]["counters"]
        assert c["mag_heading_fallbacks"] == 1 and c["mag_3d_resumed"] == 1 and c["mag_faults"] == 0
    assert rep["attitude_rmse_deg"]["roll"] < 1.0 and rep["attitude_rmse_deg"]["yaw"] < 2.0


def test_windy_crosswind_makes_course_differ_from_heading(tmp_path):
    import numpy as np

    sc = load_scenario("windy")
    assert np.hypot(sc["wind"]["north_mps"], sc["wind"]["east_mps"]) >= 8.0
    out = tmp_path / "windy"
    r = kfsitl("run", "--scenario", "windy", "--out", str(out), "--mavlink-out", "none", "--quiet")
    assert r.returncode == 0, r.stderr
    tr = np.genfromtxt(out / "truth.csv", delimiter=",", skip_header=1)
    t, yaw = tr[:, 0] * 1e-6, tr[:, 3]
    course = np.degrees(np.arctan2(tr[:, 12], tr[:, 11]))
    drift = (course - yaw + 180.0) % 360.0 - 180.0
    for a, b in ((40.0, 55.0), (95.0, 110.0)):          # southbound, then northbound crosswind legs
        leg = (t > a) & (t < b)
        assert abs(drift[leg].mean()) >= 5.0, (a, b, drift[leg].mean())
    rep = json.loads((out / "report.json").read_text())
    assert rep["attitude_rmse_deg"]["roll"] < 1.0 and rep["position_rmse_m"]["horizontal"] < 5.0


def test_kfsitl_scenarios_lists_every_scenario_on_one_line():
    r = kfsitl("scenarios")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == [n for n, _ in list_scenarios()]
    assert all("(invalid" not in ln and len(ln.split()) > 2 for ln in lines)


_F450 = """name = "x"
vehicle = "F450"
duration_s = 10.0
[home]
lat_deg = 47.0
lon_deg = 8.0
alt_m = 400.0
[initial]
alt_agl_m = 10.0
"""


@pytest.mark.parametrize("extra, needle", [
    ("[[manoeuvre]]\nt_s = 1.0\nbank_deg = 30.0\n",
     "'manoeuvre[0].bank_deg' does not apply to vehicle F450 (allowed: t_s, north_m, east_m"),
    ("[[manoeuvre]]\nt_s = 1.0\nyaw_rate_dps = 90.0\n",
     "'manoeuvre[0].yaw_rate_dps' = 90.0 is out of range [-40.0, 40.0]"),
    ("[[manoeuvre]]\nnorth_m = 5.0\n", "missing required key 'manoeuvre[0].t_s'"),
])
def test_vehicle_specific_keys_are_checked(tmp_path, extra, needle):
    from hil.scenario import ScenarioError

    f = tmp_path / "bad.toml"
    f.write_text(_F450 + extra)
    with pytest.raises(ScenarioError) as e:
        load_scenario(str(f))
    assert str(f) in str(e.value) and needle in str(e.value)
    r = kfsitl("run", "--scenario", str(f), "--mavlink-out", "none")
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("kfsitl: error: ")
    assert "Traceback" not in r.stderr and needle in r.stderr


def test_fixed_wing_and_static_ranges(tmp_path):
    from hil.scenario import ScenarioError

    c172 = _F450.replace('"F450"', '"c172x"')
    f = tmp_path / "slow.toml"
    f.write_text(c172.replace("alt_agl_m = 10.0", "alt_agl_m = 300.0\nspeed_kts = 0.0"))
    with pytest.raises(ScenarioError,
                       match=r"'initial.speed_kts' = 0.0 is out of range \[40.0, 200.0\] for vehicle c172x"):
        load_scenario(str(f))
    f.write_text(_F450.replace('"F450"', '"static"').replace("alt_agl_m = 10.0", "alt_agl_m = 0.0")
                 + "[[manoeuvre]]\nt_s = 1.0\nheading_deg = 10.0\n")
    with pytest.raises(ScenarioError, match="a static scenario has no manoeuvres"):
        load_scenario(str(f))


@pytest.mark.parametrize("name", ["hover_box", "static"])
def test_non_fixed_wing_scenarios_run_through_the_pipeline(tmp_path, name):
    """The unchanged estimator pipeline on the F450 and on the static plant: a sane estimate."""
    out = tmp_path / name
    r = kfsitl("run", "--scenario", name, "--duration", "20", "--out", str(out), "--mavlink-out", "none",
               "--quiet")
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    rep = json.loads((out / "report.json").read_text())
    a, p = rep["attitude_rmse_deg"], rep["position_rmse_m"]
    print(f"\n{name}: attitude RMSE {a}, position RMSE {p}")
    assert a["roll"] < 2.0 and p["horizontal"] < 3.0 and p["down"] < 4.0
    if name == "hover_box":
        assert a["pitch"] < 2.0 and a["yaw"] < 3.0
    else:
        # at rest, tilt and accelerometer bias are not separable (20 mg ≈ 1.1°) and yaw rests on the
        # magnetometer alone: looser, but still bounded
        assert a["pitch"] < 4.0 and a["yaw"] < 8.0
