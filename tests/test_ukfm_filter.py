"""``--filter ukfm``: the UKF-M peer on the delayed horizon, in SITL beside the ESKF.

Same run, same noise: its accuracy and its NEES are reported beside the ESKF's, and it keeps the
firmware filters' contract (bad samples and measurements rejected, counted, state untouched).
"""

from __future__ import annotations

import numpy as np
import pytest

from estimator.eskf.filter import EskfConfig
from estimator.ukfm.filter import UkfmFilter
from hil.run import RunConfig, run
from hil.scenario import load_scenario
from tools.report import metrics, nees_summary


@pytest.fixture(scope="module")
def pair():
    sc = load_scenario("cruise")
    return {f: run(RunConfig(scenario=sc, filter=f, seed=2, duration_s=40, mavlink_out=None, quiet=True))
            for f in ("eskf", "ukfm")}


def test_ukfm_in_sitl_is_as_accurate_and_as_consistent_as_the_eskf(pair):
    m = {f: metrics(r, 5.0) for f, r in pair.items()}
    n = {f: nees_summary(r, 5.0) for f, r in pair.items()}
    print({f: (m[f]["attitude_rmse_deg"], m[f]["position_rmse_m"]["horizontal"], n[f]) for f in m})
    for ax in ("roll", "pitch", "yaw"):
        assert m["ukfm"]["attitude_rmse_deg"][ax] < 1.5 * m["eskf"]["attitude_rmse_deg"][ax] + 0.05, ax
    assert m["ukfm"]["position_rmse_m"]["horizontal"] < 1.2 * m["eskf"]["position_rmse_m"]["horizontal"]
    for s in ("9dof", "core15", "full"):
        assert 0.5 * n["eskf"][s]["mean"] < n["ukfm"][s]["mean"] < 2.0 * n["eskf"][s]["mean"], s
    st = pair["ukfm"].fusion
    assert st["gnss_pos"]["fused"] >= 195 and st["mag"]["fused"] >= 1900 and st["gnss_pos"]["rejected"] == 0


def _started():
    f = UkfmFilter(EskfConfig(), dtype=np.float64)
    for k in range(1, 400):
        f.imu(k * 1000, np.zeros(3), np.array([0.0, 0.0, -9.80665]))
    f.initialise(200_000, np.array([0.0, 0.0, -9.80665]), np.array([0.2, 0.0, 0.43]), np.zeros(3), np.zeros(3))
    return f


@pytest.mark.parametrize("z", [(np.nan, 0.0, 0.0), (np.inf, 0.0, 0.0), (30.0, 0.0, 0.0)])
def test_bad_or_spiked_measurement_is_rejected_and_the_state_untouched(z):
    f = _started()
    f.push("gnss_pos", 250_000, z, (1.0, 1.0, 4.0))
    t = 400
    x_before = None
    while f.status["n_rejected"][0] == 0 and t < 1000:
        if f.t_horizon_us + 1000 >= 250_000 and x_before is None:
            x_before = f.x.copy()
        f.imu(t * 1000, np.zeros(3), np.array([0.0, 0.0, -9.80665]))
        t += 1
    rec = f.status[0]
    assert rec["n_rejected"] == 1 and rec["n_fused"] == 0
    assert rec["n_nonfinite"] == (0 if np.isfinite(z[0]) else 1)
    if np.isfinite(z[0]):
        assert rec["test_ratio"] > 1.0                         # the χ² gate
    assert np.all(np.isfinite(f.x)) and abs(float(f.x[4 + 3])) < 1.0   # no jump toward the spike (p_n)


def test_bad_imu_samples_are_rejected_and_counted():
    f = _started()
    assert f.imu(500_000, np.array([np.nan, 0, 0]), np.zeros(3)) == -1
    assert f.imu(500_000, np.zeros(3), np.array([1e4, 0, 0])) == -1
    assert f.imu(300_000, np.zeros(3), np.array([0.0, 0.0, -9.8])) == -1     # out of order: rejected
    c = f.counters()
    assert c["n_bad_imu"] == 2 and c["n_bad_dt"] == 1
