"""report.json's consistency fields of a single run: ``nees`` per subset and ``nis`` per sensor.

The 30-seed ANEES verdict is in tests/test_accuracy.py (it reuses those runs). Here: the
contract, and that the truth the NEES is computed against is the truth the filter estimates
(a wrong sign or frame in any block would make that block's NEES explode).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from estimator.smoothing.consistency import chi2_bounds
from hil.run import RunConfig, run
from hil.scenario import load_scenario
from tools.cli import main
from tools.nees import nees_per_epoch, true_nominal


@pytest.fixture(scope="module")
def res():
    return run(RunConfig(scenario=load_scenario("cruise"), seed=3, duration_s=40, mavlink_out=None, quiet=True))


def test_report_has_nees_and_nis_with_bounds(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["run", "--duration", "20", "--out", str(out), "--mavlink-out", "none", "--zenoh", "none",
                 "--quiet"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert {k: v["dof"] for k, v in rep["nees"].items()} == {"9dof": 9, "core15": 15, "full": 22}
    for v in rep["nees"].values():
        assert np.isfinite(v["mean"]) and v["epochs"] >= 140      # 10 Hz after the 5 s convergence
    assert set(rep["nis"]) == {"gnss_pos", "gnss_vel", "baro", "mag"}
    for kind, v in rep["nis"].items():
        lo, hi = chi2_bounds(v["dof"], v["count"])
        assert (v["lower"], v["upper"]) == pytest.approx((lo, hi))
        assert v["lower"] < v["dof"] < v["upper"] and v["count"] > 0
        assert 0.3 * v["dof"] < v["mean"] < 3.0 * v["dof"], kind


def test_per_block_normalised_errors_are_of_order_one(res):
    """Each error-state block, normalised by its own σ, has a mean square of order 1 (not 10⁴)."""
    from estimator.smoothing.consistency import error_state

    log, truth = res.raw["state_log"], res.raw["error_truth"]
    L = log["layout"]
    e = error_state(L, log["x"], true_nominal(log, truth))
    sel = log["t_horizon_us"] >= 5e6
    z2 = e[sel] ** 2 / np.diagonal(log["P"][sel], axis1=1, axis2=2)
    for b in L.blocks:
        if b.ndx:
            m = float(np.mean(z2[:, L.dx[b.name]]))
            assert 0.02 < m < 10.0, (b.name, m)


def test_nees_is_zero_for_the_truth_and_grows_with_an_error(res):
    log, truth = res.raw["state_log"], res.raw["error_truth"]
    xt = true_nominal(log, truth)
    perfect = {**log, "x": xt}
    n0 = nees_per_epoch(perfect, truth)
    assert np.allclose(n0["full"], 0.0, atol=1e-12)
    # a 3σ error in one position axis adds 9 to the NEES of every subset containing position
    L = log["layout"]
    off = xt.copy()
    sig = np.sqrt(log["P"][:, L.dx["pos"].start, L.dx["pos"].start])
    off[:, L.x["pos"].start] -= 3.0 * sig
    n1 = nees_per_epoch({**log, "x": off}, truth)
    P9 = log["P"][:, :9, :9]
    expect = np.array([9.0 * s * s * np.linalg.inv(p)[6, 6] for s, p in zip(sig, P9, strict=True)])
    assert np.allclose(n1["9dof"], expect, rtol=1e-9)
