"""tools/verdict.run_warnings: the console's warning lines on a report (synthetic reports)."""

from __future__ import annotations

import copy

from tools.verdict import run_warnings

CLEAN = {
    "nees": {"9dof": {"mean": 13.3, "dof": 9, "epochs": 549}, "core15": {"mean": 20.5, "dof": 15, "epochs": 549},
             "full": {"mean": 25.1, "dof": 22, "epochs": 549}},
    "fusion": {"gnss_pos": {"fused": 298, "rejected": 0}, "gnss_vel": {"fused": 298, "rejected": 0},
               "baro": {"fused": 2976, "rejected": 0}, "mag": {"fused": 2976, "rejected": 0}},
    "health": {"counters": {"numeric_faults": 0, "gnss_glitches": 0, "gnss_pos_resets": 0, "gnss_vel_resets": 0,
                            "mag_heading_fallbacks": 0, "mag_faults": 0, "mag_3d_resumed": 0}},
}


def test_a_clean_run_has_no_warning():
    assert run_warnings(CLEAN) == []
    assert run_warnings({}) == []                        # attitude-only or simulator truth: nothing to say


def test_nees_far_above_its_dof_is_one_warning():
    rep = copy.deepcopy(CLEAN)
    rep["nees"]["core15"]["mean"] = 3.6e5                 # eskf15 on cruise before the fix
    rep["nees"]["9dof"]["mean"] = 1.9e5
    w = run_warnings(rep)
    assert len(w) == 1 and w[0].startswith("NEES 9dof") and "dof" in w[0]
    rep = copy.deepcopy(CLEAN)
    rep["nees"]["full"]["mean"] = 10 * 22                 # exactly 10× is not "above"
    assert run_warnings(rep) == []
    rep["nees"]["full"]["mean"] = 10 * 22 + 1
    assert len(run_warnings(rep)) == 1


def test_a_sensor_with_more_than_half_its_samples_rejected_is_named():
    rep = copy.deepcopy(CLEAN)
    rep["fusion"]["mag"] = {"fused": 457, "rejected": 2519}
    rep["fusion"]["gnss_pos"] = {"fused": 133, "rejected": 165}
    rep["fusion"]["baro"] = {"fused": 1488, "rejected": 1488}     # exactly half: not more
    w = run_warnings(rep)
    assert w == ["gnss_pos: 165 of 298 samples rejected by the gate", "mag: 2519 of 2976 samples rejected by the gate"]


def test_resets_and_fallbacks_are_one_warning():
    rep = copy.deepcopy(CLEAN)
    rep["health"]["counters"].update(gnss_pos_resets=2, gnss_vel_resets=1, mag_heading_fallbacks=1)
    w = run_warnings(rep)
    assert w == ["aiding control acted: 2 × position reset to GNSS, 1 velocity reset to GNSS, "
                 "1 magnetometer fallback to heading only"]
