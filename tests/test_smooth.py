"""``kfsitl run --smooth``: smoothed.csv has estimate.csv's rows and columns, report.json gains the
smoothed RMSE, and the replay reproduces the online filter. The 10-seed RMSE verdict is in
tests/test_accuracy.py (it reuses those runs)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hil.run import RunConfig, run
from hil.scenario import load_scenario
from tools.cli import main
from tools.smooth import replay_history


def test_smooth_writes_smoothed_csv_like_estimate_csv(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["run", "--duration", "20", "--smooth", "--out", str(out), "--mavlink-out", "none",
                 "--zenoh", "none"]) == 0
    printed = capsys.readouterr().out
    assert "smoothed (RTS)" in printed
    est = (out / "estimate.csv").read_text().splitlines()
    sm = (out / "smoothed.csv").read_text().splitlines()
    assert sm[0] == est[0] and len(sm) == len(est)
    assert [r.split(",")[0] for r in sm] == [r.split(",")[0] for r in est]       # same t_us rows
    rep = json.loads((out / "report.json").read_text())
    # (20 s is too short for the verdict: tilt and accelerometer bias separate only over the
    # 60 s flight; tests/test_accuracy.py compares over 10 full runs)
    for k in ("roll", "pitch", "yaw"):
        assert 0.0 < rep["smoothed_attitude_rmse_deg"][k] < 1.0
    assert 0.0 < rep["smoothed_position_rmse_m"]["horizontal"] < 5.0
    assert rep["smoothed_epochs"] >= 100 * 19


def test_replay_reproduces_the_online_filter():
    """The replay's filtered biases agree with the online filter's within a fraction of their σ.

    (The replay predicts each 10 ms epoch with the mean IMU sample; the online filter integrates
    every sample. The slowly varying blocks are compared at the nearest epoch.)
    """
    res = run(RunConfig(scenario=load_scenario("cruise"), seed=4, duration_s=20, mavlink_out=None, quiet=True,
                        smooth=True))
    hist = replay_history(res.raw["input_log"], "eskf", res.raw["filter_cfg"], res.raw["filter_prm"])
    log = res.raw["state_log"]
    L = hist.layout
    t_k = hist.t_us[:hist.n]
    slow = np.concatenate([np.arange(L.ndx)[L.dx[b]] for b in ("gyro_bias", "accel_bias", "mag_bias",
                                                                 "baro_bias", "gnss_bias")])
    from estimator.smoothing.consistency import error_state
    checked = 0
    for j in range(log["t_us"].size):
        th = log["t_horizon_us"][j]
        k = int(np.argmin(np.abs(t_k - th)))
        if abs(int(t_k[k]) - int(th)) > 10_000 or th < 3e6:
            continue
        e = error_state(L, hist.x_f[k][None], log["x"][j][None])[0][slow]
        sig = np.sqrt(np.diag(log["P"][j]))[slow]
        assert np.all(np.abs(e) < 0.3 * sig), (th, np.abs(e) / sig)
        checked += 1
    assert checked >= 100


@pytest.mark.parametrize("args, needle", [
    (["--filter", "mekf"], "--smooth needs --filter eskf or eskf15"),
    (["--duration", "400"], "runs up to 300 s"),
])
def test_smooth_bad_combinations_exit_2(tmp_path, capsys, args, needle):
    rc = main(["run", "--smooth", "--mavlink-out", "none", "--zenoh", "none", "--out", str(tmp_path / "o"), *args])
    assert rc == 2 and needle in capsys.readouterr().err
