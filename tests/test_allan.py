"""Allan deviation of the IMU model alone: 2 simulated hours at the profile's 1 kHz on a static truth
(no JSBSim), computed with allantools (hil/allan.py). The noise density must match the profile within
10 % and the bias instability (B = σ_min / 0.664) within 30 %, on every axis.

The default profile has no bias instability (only white noise and a bias random walk, issue 5), so
its Allan minimum is the white/random-walk valley, σ²_min = 2 N K / √3, checked instead.
"""

from __future__ import annotations

import math

import pytest

from hil.allan import characterise
from hil.sensors import DEG, FLICKER_ADEV, G0, load_profile

pytest.importorskip("allantools", reason="allantools (dev extra) computes the Allan deviations")

DURATION_S = 7200.0


@pytest.fixture(scope="module", params=["default", "pixhawk6x_like", "rtk_bmi088"])
def allan(request):
    cfg = load_profile(request.param)["imu"]
    return request.param, cfg, characterise(cfg, seed=1, duration_s=DURATION_S)


def test_noise_density_matches_the_profile_within_10_percent(allan):
    name, _, res = allan
    for sensor in ("gyro", "accel"):
        for row in res[sensor]:
            assert row["N"] == pytest.approx(row["N_profile"], rel=0.10), (name, sensor, row["axis"])


def test_bias_instability_matches_the_profile_within_30_percent(allan):
    name, cfg, res = allan
    for sensor in ("gyro", "accel"):
        for row in res[sensor]:
            if row["B_profile"] > 0.0:
                assert row["B"] == pytest.approx(row["B_profile"], rel=0.30), (name, sensor, row["axis"])
            else:
                # white + random walk only: the valley floor sqrt(2 N K / √3), in the B read-out's units
                if sensor == "gyro":
                    n, k, unit = cfg["gyro_noise_dps_rthz"] * DEG, cfg["gyro_bias_rw_dps_rts"] * DEG, 3600 / DEG
                else:
                    n, k, unit = cfg["accel_noise_ug_rthz"] * 1e-6 * G0, cfg["accel_bias_rw_mps2_rts"], 1e6 / G0
                floor = math.sqrt(2.0 * n * k / math.sqrt(3.0))
                assert row["B"] == pytest.approx(floor / FLICKER_ADEV * unit, rel=0.20), (name, sensor, row["axis"])
                assert row["tau_min_s"] == pytest.approx(math.sqrt(3.0) * n / k, rel=0.5)


def test_kfsitl_allan_cli_reports_against_the_profile(tmp_path):
    """`kfsitl allan` on a short record (3 min): the white-noise density is already within 10 %."""
    import json

    from tests.conftest import kfsitl

    out = tmp_path / "allan.json"
    r = kfsitl("allan", "--profile", "pixhawk6x_like", "--hours", "0.05", "--json", str(out), timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert rep["profile"] == "pixhawk6x_like" and rep["hours"] == 0.05
    prof = load_profile("pixhawk6x_like")["imu"]
    for sensor, key in (("gyro", "gyro_noise_dps_rthz"), ("accel", "accel_noise_ug_rthz")):
        assert [a["axis"] for a in rep[sensor]] == ["x", "y", "z"]
        for a in rep[sensor]:
            assert a["N_profile"] == prof[key] and abs(a["N"] / a["N_profile"] - 1.0) < 0.10
            assert len(a["taus_s"]) == len(a["adev"]) > 5 and a["B"] > 0
    assert "gyro" in r.stdout and "B profile" in r.stdout
    assert "off*" not in r.stdout and "does not model" not in r.stdout and rep["notes"] == []  # B is modelled


def test_kfsitl_allan_says_what_an_off_profile_term_means(capsys):
    """A profile B of 0 beside a measured B says the term is not modelled and what the measured figure is
    instead: the floor of the white-noise/random-walk valley, with the B it predicts (issue 12 item 7)."""
    from tools.allan_cli import allan_report, print_report

    rep = allan_report("default", 0.04)
    print_report(rep)
    out = capsys.readouterr().out
    rows = [ln.split() for ln in out.splitlines() if ln.startswith(("gyro ", "accel "))]
    assert len(rows) == 6
    for cells in rows:
        assert cells[7:9] == ["off*", "n/a"], cells      # B profile, ΔB (after N, N profile, ΔN "+x %", B)
    assert "(off)" not in out
    notes = [ln for ln in out.splitlines() if ln.startswith("* ")]
    assert len(notes) == 2 and notes == rep["notes"]
    cfg = load_profile("default")["imu"]
    for note, sensor in zip(notes, ("gyro", "accel"), strict=True):
        assert note.startswith(f"* {sensor} B profile off: this profile does not model bias instability")
        if sensor == "gyro":
            n, k, unit = cfg["gyro_noise_dps_rthz"] * DEG, cfg["gyro_bias_rw_dps_rts"] * DEG, 3600 / DEG
        else:
            n, k, unit = cfg["accel_noise_ug_rthz"] * 1e-6 * G0, cfg["accel_bias_rw_mps2_rts"], 1e6 / G0
        floor_b = math.sqrt(2.0 * n * k / math.sqrt(3.0)) / FLICKER_ADEV * unit
        assert f"predict {floor_b:.3g} " in note, note
        measured = [a["B"] for a in rep[sensor]]
        assert sum(measured) / 3 == pytest.approx(floor_b, rel=0.30), (sensor, measured, floor_b)


@pytest.mark.parametrize("args, needle", [
    (["--hours", "0"], "--hours: must be > 0 and <= 24 h"),
    (["--hours", "x"], "--hours: expected a number of hours"),
    (["--hours", "0.01"], "at least 120 s"),
    (["--profile", "nope", "--hours", "0.05"], "unknown sensor profile 'nope'"),
    (["--json", "/nonexistent-dir/a.json", "--hours", "0.05"], "cannot write --json '/nonexistent-dir/a.json'"),
])
def test_kfsitl_allan_bad_input_is_one_line(args, needle):
    from tests.conftest import kfsitl

    r = kfsitl("allan", *args, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert needle in last and ": error: " in last
