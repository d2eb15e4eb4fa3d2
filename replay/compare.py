"""Scoring a replay: our estimate against the log's reference, and EKF2 against ground truth.

Rows are the replay's 10 ms rows (firmware time, µs). A reference series (the log's own time stamps,
shifted to firmware time) is put on them by normalised linear interpolation of the quaternion between
its two neighbouring samples (sign-aligned), only where those are at most ``MAX_GAP_US`` apart; elsewhere
the row has no reference. A row is scored only where both sides have the quantity and after the
convergence window (counted from the first IMU sample). Angles are ZYX Euler (roll, pitch, yaw) in
degrees and their differences are wrapped to (−180°, 180°].

``nis_summary`` turns the recorded fusions (replay/run.py) into the per-sensor figures PX4's replay
prints for tuning: the RMS innovation per axis, the mean NIS with its two-sided 95 % χ² bounds, and
the fused / rejected counts.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

MAX_GAP_US = 200_000


def quat_to_euler_deg(q: np.ndarray) -> np.ndarray:
    """(N, 4) Hamilton [w, x, y, z] body → NED as (N, 3) ZYX roll, pitch, yaw in degrees."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - x * z), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.degrees(np.column_stack([roll, pitch, yaw]))


def wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def on_rows(t_rows: np.ndarray, t_ref: np.ndarray, values: np.ndarray, quaternion: bool) -> np.ndarray:
    """``values`` (M, k) at ``t_ref`` put on ``t_rows`` (N,): (N, k), NaN where no two close neighbours."""
    out = np.full((len(t_rows), values.shape[1]), np.nan)
    if len(t_ref) < 2:
        return out
    j = np.searchsorted(t_ref, t_rows, side="right")
    ok = (j > 0) & (j < len(t_ref))
    jj = j[ok]
    t_a, t_b = t_ref[jj - 1], t_ref[jj]
    ok_gap = (t_b - t_a) <= MAX_GAP_US
    idx = np.flatnonzero(ok)[ok_gap]
    a, b = values[jj - 1][ok_gap], values[jj][ok_gap]
    s = ((t_rows[idx] - t_a[ok_gap]) / (t_b[ok_gap] - t_a[ok_gap]))[:, None]
    if quaternion:
        b = np.where(np.sum(a * b, axis=1, keepdims=True) < 0.0, -b, b)
        v = (1.0 - s) * a + s * b
        v /= np.linalg.norm(v, axis=1, keepdims=True)
    else:
        v = (1.0 - s) * a + s * b
    out[idx] = v
    return out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if len(x) else float("nan")


def score(t_rows: np.ndarray, est: dict, ref: dict, t_start_us: int, window_end_us: int | None = None) -> dict:
    """RMS of ``est`` against ``ref`` over the rows at or after ``t_start_us``: attitude always (numbers,
    NaN-free only when there are rows), position and velocity where both have them.

    ``est`` / ``ref``: {"q": (N,4), optionally "p": (N,3), "v": (N,3)} on ``t_rows``, NaN where absent.
    """
    win = t_rows >= t_start_us
    if window_end_us is not None:
        win &= t_rows <= window_end_us
    both = win & np.all(np.isfinite(est["q"]), axis=1) & np.all(np.isfinite(ref["q"]), axis=1)
    e = wrap_deg(quat_to_euler_deg(est["q"][both]) - quat_to_euler_deg(ref["q"][both]))
    out = {"roll_rms_deg": _rms(e[:, 0]), "pitch_rms_deg": _rms(e[:, 1]), "yaw_rms_deg": _rms(e[:, 2]),
           "roll_max_deg": float(np.max(np.abs(e[:, 0]))) if len(e) else float("nan"),
           "pitch_max_deg": float(np.max(np.abs(e[:, 1]))) if len(e) else float("nan"),
           "samples": int(both.sum())}
    for key, unit in (("p", "m"), ("v", "mps")):
        if key not in est or key not in ref:
            continue
        name = "position" if key == "p" else "velocity"
        d = est[key] - ref[key]
        for part, cols in (("horizontal", [0, 1]), ("vertical", [2])):
            ok = win & np.all(np.isfinite(d[:, cols]), axis=1)
            if ok.any():
                out[f"{name}_{part}_rms_{unit}"] = _rms(np.linalg.norm(d[ok][:, cols], axis=1))
                out[f"{name}_{part}_samples"] = int(ok.sum())
    return out


def nis_summary(innov: dict, fusion: dict) -> dict:
    """Per sensor kind: RMS innovation per axis, mean NIS with its 95 % χ² bounds, fused / rejected counts.

    ``innov``: kind → list of (innovation vector (dim,), NIS) of the fused measurements; ``fusion``: the
    firmware's fusion counters (``Firmware.fusion_report``).
    """
    out = {}
    for kind, rec in fusion.items():
        rows = innov.get(kind, [])
        entry = {"fused": rec["fused"], "rejected": rec["rejected"], "recorded": len(rows)}
        if rows:
            y = np.array([r[0] for r in rows], float)
            nis = np.array([r[1] for r in rows], float)
            dof, n = y.shape[1], len(nis)
            entry["innovation_rms"] = [float(v) for v in np.sqrt(np.mean(y * y, axis=0))]
            entry["nis_mean"] = float(np.mean(nis))
            entry["nis_dof"] = dof
            entry["nis_bounds_95"] = [float(chi2.ppf(0.025, n * dof) / n), float(chi2.ppf(0.975, n * dof) / n)]
        out[kind] = entry
    return out
