"""Contracts of ``kfsitl run``: files, keys, columns, accuracy on a 10 s slice, bad input."""

from __future__ import annotations

import csv
import json
import math

import pytest

from tests.conftest import kfsitl

REPORT_KEYS = {"scenario", "filter", "dtype", "seed", "duration_s", "realtime_factor", "startup_s", "wall_s",
               "attitude_rmse_deg", "position_rmse_m", "velocity_rmse_mps", "timing_us", "convergence_s"}
TRUTH_COLS = ["t_us", "roll_deg", "pitch_deg", "yaw_deg", "qw", "qx", "qy", "qz",
              "pn_m", "pe_m", "pd_m", "vn_mps", "ve_mps", "vd_mps"]
SIGMA_COLS = ["sigma_roll_deg", "sigma_pitch_deg", "sigma_yaw_deg", "sigma_pn_m", "sigma_pe_m", "sigma_pd_m"]


def test_report_json_is_strict_and_complete(slice10):
    text = (slice10 / "report.json").read_text()
    rep = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert REPORT_KEYS <= rep.keys()
    assert rep["scenario"] == "cruise" and rep["filter"] == "eskf" and rep["dtype"] == "float64"
    assert rep["seed"] == 1 and rep["duration_s"] == pytest.approx(10.0)
    assert set(rep["attitude_rmse_deg"]) == {"roll", "pitch", "yaw"}
    assert set(rep["position_rmse_m"]) == {"north", "east", "down", "horizontal"}
    assert set(rep["velocity_rmse_mps"]) == {"north", "east", "down"}
    p = rep["position_rmse_m"]
    assert p["horizontal"] == pytest.approx(math.hypot(p["north"], p["east"]), rel=1e-9)
    assert rep["realtime_factor"] > 1.0
    assert rep["startup_s"] > 0 and rep["wall_s"] >= rep["startup_s"]
    for task in ("estimator", "telemetry"):
        assert {"p50", "p99", "max"} <= rep["timing_us"][task].keys()
        assert 0 < rep["timing_us"][task]["p50"] <= rep["timing_us"][task]["p99"] <= rep["timing_us"][task]["max"]


def test_estimate_tracks_truth_on_10s_slice(slice10):
    rep = json.loads((slice10 / "report.json").read_text())
    a = rep["attitude_rmse_deg"]
    assert a["roll"] < 2.0 and a["pitch"] < 2.0
    assert a["yaw"] < 5.0
    assert rep["position_rmse_m"]["horizontal"] < 10.0


def _read(path):
    with path.open() as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def test_csv_columns_and_shared_time_grid(slice10):
    th, trows = _read(slice10 / "truth.csv")
    eh, erows = _read(slice10 / "estimate.csv")
    assert th == TRUTH_COLS
    assert eh == TRUTH_COLS + SIGMA_COLS
    assert len(trows) == len(erows) == 1000            # every 10 ms over 10 s
    t_truth = [int(r[0]) for r in trows]
    assert t_truth == [int(r[0]) for r in erows]
    assert all(b - a == 10_000 for a, b in zip(t_truth, t_truth[1:], strict=False))
    # before alignment the estimate is empty; after it every field is filled
    filled = [r for r in erows if r[1] != ""]
    assert 0 < len(filled) < len(erows)
    assert all(all(c != "" for c in r) for r in filled)
    assert all(all(c == "" for c in r[1:]) for r in erows[: len(erows) - len(filled)])
    # quaternions are unit, sigmas positive
    for r in filled[::50]:
        q = [float(c) for c in r[4:8]]
        assert abs(math.sqrt(sum(c * c for c in q)) - 1) < 1e-6
        assert all(float(c) > 0 for c in r[14:20])


def test_tlog_is_readable_and_stamped_with_sim_time(slice10):
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(slice10 / "telemetry.tlog"))
    kinds, att = {}, []
    while True:
        m = mlog.recv_match()
        if m is None:
            break
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
        if m.get_type() == "ATTITUDE":
            att.append((m._timestamp, m.time_boot_ms))
    assert kinds.get("HEARTBEAT", 0) == 10
    assert 400 <= kinds.get("ATTITUDE", 0) <= 500          # 50 Hz after alignment
    assert kinds.get("ATTITUDE_QUATERNION") == kinds.get("ATTITUDE")
    for ts, tb in att:
        assert 0 < ts <= 10.0                                # sim time, not 1.7e9 wall time
        assert abs(ts * 1000 - tb) <= 1.0                    # estimate time = send time here


def _bad_profile_scenario(tmp_path):
    """cruise.toml with an unknown sensor profile."""
    from tests.conftest import ROOT

    text = (ROOT / "hil" / "scenarios" / "cruise.toml").read_text()
    assert 'sensor_profile = "default"' in text
    path = tmp_path / "badprof.toml"
    path.write_text(text.replace('sensor_profile = "default"', 'sensor_profile = "no_such_profile"'))
    return path


# {tmp} is the test's tmp_path, {badprof} a scenario file naming an unknown sensor profile; no case may
# leave {tmp}/out behind (input is checked before the out folder is created)
@pytest.mark.parametrize("args, needle", [
    (["run", "--scenario", "no_such_scenario"], "unknown scenario"),
    (["run", "--filter", "kalman9000"], "invalid choice"),
    (["run", "--duration", "-3"], "--duration"),
    (["run", "--duration", "abc"], "--duration"),
    (["run", "--seed", "x"], "--seed"),
    (["run", "--dtype", "float16"], "invalid choice"),
    (["run", "--mavlink-out", "tcp:nowhere"], "mavlink-out"),
    (["run", "--out", "/proc/kfsitl-cannot-write"], "cannot write"),
    (["run", "--scenario", "/nonexistent/file.toml"], "not found"),
    (["run", "--scenario", "{badprof}", "--out", "{tmp}/out"], "unknown sensor profile 'no_such_profile' (known: "),
    (["profile", "--scenario", "{badprof}", "--out", "{tmp}/out"], "unknown sensor profile 'no_such_profile'"),
    (["run", "--mavlink-out", "udpout:nohost.invalid:14550", "--out", "{tmp}/out"], "cannot resolve host"),
    (["run", "--scenario", "no_such_scenario", "--out", "{tmp}/out"], "unknown scenario"),
    (["bench", "kernels", "--json", "/nonexistent/x.json"], "--json"),
    (["bench", "sitl", "--quick", "--json", "{tmp}"], "directory"),
    (["allan", "--hours", "0.1", "--json", "/nonexistent/x.json"], "--json"),
])
def test_bad_input_exits_2_with_one_clear_line(args, needle, tmp_path):
    subst = {"{tmp}": str(tmp_path), "{badprof}": str(_bad_profile_scenario(tmp_path))}
    for k, v in subst.items():
        args = [a.replace(k, v) for a in args]
    r = kfsitl(*args, timeout=120)        # a bad output path fails before the work: well within this
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error" in ln]
    assert len(errors) == 1 and needle in errors[0], r.stderr
    assert len(lines) == 1 and lines[0].startswith("kfsitl: error: "), r.stderr     # argparse's errors too
    assert not (tmp_path / "out").exists()


def test_bad_scenario_toml_names_file_and_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nvehicle = "c172x"\nduration_s = 5\nbogus_key = 1\n'
                   '[home]\nlat_deg = 1\nlon_deg = 2\nalt_m = 0\n[initial]\nalt_agl_m = 100\n'
                   'speed_kts = 100\nheading_deg = 0\n')
    r = kfsitl("run", "--scenario", str(bad), timeout=120)
    assert r.returncode == 2 and "bad.toml" in r.stderr and "bogus_key" in r.stderr
    bad.write_text(bad.read_text().replace("bogus_key = 1\n", "").replace("duration_s = 5", "duration_s = -5"))
    r = kfsitl("run", "--scenario", str(bad), timeout=120)
    assert r.returncode == 2 and "duration_s" in r.stderr and "range" in r.stderr
    bad.write_text("this is = = not toml")
    r = kfsitl("run", "--scenario", str(bad), timeout=120)
    assert r.returncode == 2 and "bad TOML" in r.stderr and "Traceback" not in r.stderr


def test_help_describes_every_option():
    r = kfsitl("--help", timeout=60)
    assert r.returncode == 0 and "run" in r.stdout
    r = kfsitl("run", "--help", timeout=60)
    assert r.returncode == 0
    for opt in ("--scenario", "--filter", "--duration", "--seed", "--out", "--dtype", "--realtime",
                "--mavlink-out", "--quiet", "--record-sensors", "--sensors"):
        assert opt in r.stdout


def test_scenarios_lists_cruise():
    r = kfsitl("scenarios", timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("cruise") or "\ncruise" in r.stdout
