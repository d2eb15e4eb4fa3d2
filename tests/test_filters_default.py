"""Every filter on the full default scenario (cruise, 60 s, seed 1), and the aiding control end to end.

eskf15 (no hard-iron or GNSS Gauss-Markov states) diverged here before (horizontal RMSE 250 m, issue
12): its divergence starts at ~25 s and its RMSE passes 10 m at ~33 s, so the full 60 s is flown.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.run import RunConfig, run
from hil.scenario import load_scenario
from tools.report import build_report

FILTERS = ("eskf", "eskf15", "iekf", "inekf", "mekf", "ukfm")


def _run(filter_name: str, scenario: dict, duration_s: float):
    res = run(RunConfig(scenario=scenario, filter=filter_name, seed=1, duration_s=duration_s, mavlink_out=None,
                        quiet=True))
    return res, build_report(res)


@pytest.mark.timeout(1800)
@pytest.mark.parametrize("filter_name", FILTERS)
def test_default_scenario_every_filter_finite_and_within_10_m(filter_name, capsys, tmp_path):
    from tools.run_cli import print_summary

    res, rep = _run(filter_name, load_scenario("cruise"), 60.0)
    v = res.valid
    assert v.sum() > 5000
    assert np.all(np.isfinite(res.estimate["q"][v]))
    assert np.all(np.isfinite(res.estimate["sigma_euler_deg"][v]))
    if filter_name != "mekf":                      # the AHRS estimates no position
        assert np.all(np.isfinite(res.estimate["p"][v])) and np.all(np.isfinite(res.estimate["v"][v]))
        assert rep["position_rmse_m"]["horizontal"] <= 10.0, rep["position_rmse_m"]
    if filter_name == "eskf15":
        # it stays honest about its model: the hard iron it cannot estimate makes it overconfident,
        # and the console says so in a warning line
        assert rep["nees"]["core15"]["mean"] > 10 * 15
        print_summary(rep, tmp_path)
        lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("  warning: ")]
        assert any("NEES" in ln for ln in lines), lines
    if filter_name in ("eskf", "iekf", "inekf"):
        assert rep["warnings"] == []
    counters = rep["health"]["counters"]
    assert counters["gnss_pos_resets"] == 0 and counters["mag_faults"] == 0


@pytest.mark.timeout(900)
def test_persistent_gnss_offset_is_rejected_then_reset_to_with_event_and_statustext(tmp_path):
    """A 200 m GNSS position step from 10 s to 25 s: rejected, reset to after 5 s (EKF2 accepts a
    glitch that persists), and reset back after 5 s once it ends; each reset counted, logged as a
    health event and sent as STATUSTEXT, and the console warns."""
    from pathlib import Path

    import hil

    text = (Path(hil.__file__).parent / "scenarios" / "cruise.toml").read_text()
    path = tmp_path / "gnss_step.toml"
    path.write_text(text + '\n[[fault]]\nkind = "bias_step"\nsensor = "gnss"\nt_start_s = 10.0\n'
                    't_end_s = 25.0\npos_ned_m = [200.0, 0.0, 0.0]\n')
    sc = load_scenario(str(path))
    res, rep = _run("eskf", sc, 40.0)
    h = rep["health"]
    assert h["counters"]["gnss_pos_resets"] == 2 and h["counters"]["gnss_vel_resets"] == 0
    ev = [e for e in h["events"] if "position reset" in e["text"]]
    assert len(ev) == 2 and 15.0e6 < ev[0]["t_us"] < 16.0e6 and 30.0e6 < ev[1]["t_us"] < 31.0e6
    texts = [s["text"] for s in rep["telemetry"]["gcs"]["statustext"]]
    assert texts.count("EKF: GNSS rejected, position reset to fix") == 2
    assert any(w.startswith("aiding control acted: 2 × position reset") for w in rep["warnings"])
    # back on the true GNSS at the end
    t = res.t_us
    end = t > 36e6
    err = np.hypot(*(res.estimate["p"][end, :2] - res.truth["p"][end, :2]).T)
    assert np.nanmax(err) < 10.0
