"""EKF2's GNSS quality checks, from the log's own parameters, applied to the fixes a replay delivers.

Onboard, EKF2 starts using GNSS only after the receiver has passed its checks continuously for
``EKF2_REQ_GPS_H`` seconds (10 s in PX4 ≤ 1.12) and then uses the fixes that pass. A replay that fused
every 3-D fix would score a different estimator: the shared CubeOrange log's receiver had just got its
fix (eph 3.3 → 2.5 m, speed accuracy 0.5–0.7 m/s, position drifting 4 m in 6 s), EKF2 never used it, and
fusing it tilted our ESKF by a degree. The checks enabled by ``EKF2_GPS_CHECK`` that a single fix carries
are applied (bit 0 satellites ≥ ``EKF2_REQ_NSATS``, bit 2 eph ≤ ``EKF2_REQ_EPH``, bit 3 epv ≤
``EKF2_REQ_EPV``, bit 4 speed accuracy ≤ ``EKF2_REQ_SACC``); PDOP (bit 1, not in our fix) and the
drift / speed checks (bits 5–8, EKF2's filtered drift rates) are not, and the report says so. A log
without these parameters (no EKF2) gets no checks: every 3-D fix is used.
"""

from __future__ import annotations

import numpy as np

BITS = {0: ("nsats", "EKF2_REQ_NSATS", 6.0), 2: ("eph", "EKF2_REQ_EPH", 3.0), 3: ("epv", "EKF2_REQ_EPV", 5.0),
        4: ("sacc", "EKF2_REQ_SACC", 0.5)}
NOT_APPLIED = {1: "pdop", 5: "horizontal drift", 6: "vertical drift", 7: "horizontal speed", 8: "vertical speed"}
DEFAULT_HEALTHY_S = 10.0


def gnss_use_mask(gnss, params: dict) -> tuple[np.ndarray, dict]:
    """(mask of the fixes EKF2's checks would let through, a report of what was applied and counted)."""
    n = len(gnss)
    c = gnss.cols
    fix3 = c["fix_type"] >= 3 if n else np.zeros(0, bool)
    if "EKF2_GPS_CHECK" not in params:
        return fix3, {"applied": False, "why": "no EKF2_GPS_CHECK in the log: every 3-D fix is used",
                      "fixes": int(n), "used": int(fix3.sum())}
    mask_bits = int(params["EKF2_GPS_CHECK"])
    ok = fix3.copy()
    applied, failed = {}, {}
    values = {"nsats": c["num_sats"], "eph": c["h_acc_m"], "epv": c["v_acc_m"], "sacc": c["s_acc_mps"]}
    for bit, (name, param, default) in BITS.items():
        if not mask_bits & (1 << bit):
            continue
        lim = float(params.get(param, default))
        good = values[name] >= lim if name == "nsats" else values[name] <= lim
        applied[name] = {"param": param, "limit": lim}
        failed[name] = int((fix3 & ~good).sum())
        ok &= good
    healthy_s = float(params.get("EKF2_REQ_GPS_H", DEFAULT_HEALTHY_S))
    use = np.zeros(n, bool)
    t_pass = None
    started = False
    for k in range(n):                  # the healthy-time requirement before the first use
        if not ok[k]:
            t_pass = None
            continue
        if t_pass is None:
            t_pass = gnss.t_us[k]
        if started or gnss.t_us[k] - t_pass >= healthy_s * 1e6:
            started = True
            use[k] = True
    rep = {"applied": True, "checks": applied, "failed": failed, "healthy_time_s": healthy_s,
           "not_applied": [v for b, v in NOT_APPLIED.items() if mask_bits & (1 << b)],
           "fixes": int(n), "fix3": int(fix3.sum()), "used": int(use.sum())}
    return use, rep
