"""Accuracy of the estimators on the default scenario with the default sensor profile.

Seeds 1-30, RMSE after ``convergence_s`` (issue 3's table), ANEES over the 10 Hz epochs after it (issue 4).
The ESKF and the InEKF fly the same 30 flights as one campaign (tools/campaign.py, a local Dask cluster):
each seed's plant runs once and both filters see its recorded sensor stream. The RTS test needs each run's
filter history, so it runs its 10 seeds in this process (tools/seeds.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from tools.seeds import run_seeds


@pytest.fixture(scope="module")
def cruise30(tmp_path_factory) -> dict:
    """campaign.json's groups of cruise × (eskf, inekf) × seeds 1-30, by filter."""
    from tools.campaign import run_campaign
    from tools.campaign_spec import spec_from_flags

    out = tmp_path_factory.mktemp("accuracy-campaign")
    doc = run_campaign(spec_from_flags("cruise", "eskf,inekf", "1-30", None), out, quiet=True)
    assert doc["failed"] == 0, doc["failures"]
    return {g["filter"]: g for g in doc["groups"]}


@pytest.fixture(scope="module")
def eskf30(cruise30) -> dict:
    return cruise30["eskf"]["rmse"]


@pytest.fixture(scope="module")
def eskf10_smoothed_rows():
    return run_seeds("cruise", "eskf", range(1, 11), smooth_seeds=range(1, 11))


@pytest.mark.timeout(1800)
def test_eskf_accuracy_targets_over_30_seeds(eskf30):
    s = eskf30
    print("ESKF over 30 seeds:", s)
    assert s["roll"]["median"] <= 0.3 and s["pitch"]["median"] <= 0.3
    assert s["roll"]["p90"] <= 0.4 and s["pitch"]["p90"] <= 0.4
    assert s["yaw"]["median"] <= 0.5 and s["yaw"]["p90"] <= 1.0
    assert s["horizontal"]["median"] <= 1.5 and s["horizontal"]["p90"] <= 2.0


@pytest.mark.timeout(1800)
def test_float32_600s_is_healthy_and_matches_float64(tmp_path):
    from hil.run import RunConfig, run
    from hil.scenario import load_scenario
    from tools.report import metrics

    sc = load_scenario("cruise")
    out = {}
    for dt in ("float64", "float32"):
        res = run(RunConfig(scenario=sc, dtype=dt, seed=1, duration_s=600.0, mavlink_out=None, quiet=True))
        out[dt] = (metrics(res, 5.0), res)
    m32, r32 = out["float32"]
    m64, _ = out["float64"]
    num = r32.numeric
    assert num["checks"] >= 590 and num["nonfinite_checks"] == 0
    assert num["min_eig_P"] > 0.0                       # positive definite at every 1 Hz check
    assert num["max_q_norm_err"] < 1e-5
    assert np.all(np.isfinite(r32.estimate["q"][r32.valid]))
    assert np.abs(r32.truth["p"][-1, :2]).max() > 20_000      # really far from home
    for ax in ("roll", "pitch", "yaw"):
        assert m32["attitude_rmse_deg"][ax] <= 1.10 * m64["attitude_rmse_deg"][ax] + 1e-3, ax
    assert m32["position_rmse_m"]["horizontal"] <= 1.10 * m64["position_rmse_m"]["horizontal"]


@pytest.mark.timeout(1800)
def test_inekf_within_5_percent_of_eskf_over_30_seeds(cruise30, eskf30):
    inekf = cruise30["inekf"]["rmse"]
    print("InEKF over 30 seeds:", inekf)
    for ax in ("roll", "pitch", "yaw"):
        assert inekf[ax]["median"] <= 1.05 * eskf30[ax]["median"], ax


@pytest.mark.timeout(1800)
def test_eskf_anees_inside_95_percent_bounds_over_30_seeds(cruise30):
    """Issue 4: ANEES of the default ESKF, 30 seeds, 10 Hz epochs in 5–60 s, per subset.

    The horizon state and its covariance are compared with the truth at the horizon time
    (tools/nees.py); the bounds are two-sided 95 % χ² for N = 30.
    """
    a = cruise30["eskf"]["anees"]
    print("ESKF ANEES over 30 seeds:", a)
    expect = {"9dof": (9, 7.55, 10.58), "core15": (15, 13.10, 17.02), "full": (22, 19.69, 24.44)}
    for subset, (dof, lo, hi) in expect.items():
        r = a[subset]
        assert r["dof"] == dof and r["runs"] == 30
        assert (r["lower"], r["upper"]) == pytest.approx((lo, hi), abs=0.006)
        assert lo <= r["value"] <= hi, (subset, r)
        assert r["epochs_inside"] >= 0.80, (subset, r)


def test_rts_smoothed_rmse_below_filtered_median_over_10_seeds(eskf10_smoothed_rows):
    """Issue 4: the manifold RTS over a replay of each run's inputs beats the filter (seeds 1–10)."""
    rows = [r for r in eskf10_smoothed_rows if "smoothed" in r]
    assert len(rows) == 10

    def med(get):
        return float(np.median([get(r) for r in rows]))
    for ax in ("roll", "pitch", "yaw"):
        f = med(lambda r, ax=ax: r["attitude_rmse_deg"][ax])
        s = med(lambda r, ax=ax: r["smoothed"]["attitude_rmse_deg"][ax])
        print(f"{ax}: filtered {f:.3f}°, smoothed {s:.3f}°")
        assert s < f, ax
    for ax in ("horizontal", "down"):
        f = med(lambda r, ax=ax: r["position_rmse_m"][ax])
        s = med(lambda r, ax=ax: r["smoothed"]["position_rmse_m"][ax])
        print(f"{ax}: filtered {f:.3f} m, smoothed {s:.3f} m")
        assert s < f, ax
