"""Consistency diagnostics: NEES against truth, NIS per sensor, ANEES over runs (χ² bounds).

Conventions (CONVENTIONS.md): the ESKF error is x_true ⊟ x̂ with the right, body-frame attitude
error q_true = q̂ ⊗ Exp(δθ), so δθ = Log(q̂⁻¹ ⊗ q_true); every other block is true − estimate.
State subsets are named blocks of a ``StateLayout`` (indices are never hand-numbered here):

    ``9dof``   att, vel, pos                         (9)
    ``core15`` + gyro_bias, accel_bias               (15)
    ``full``   every error state of the layout        (22 for ``eskf``)

NEES_k = e_kᵀ P_k⁻¹ e_k (a Cholesky solve per epoch, never an inverse); NIS_k = y_kᵀ S_k⁻¹ y_k is
logged by the filter (the status record's ``nis``). Bounds are two-sided 95 %: the mean of N
independent χ²(d) values lies in [χ²_{0.025}(N d)/N, χ²_{0.975}(N d)/N] with probability 0.95.

Output shapes (the report.json contract of issue 4)::

    nees_report  -> {<subset>: {"mean": float, "dof": int}}
    nis_report   -> {<sensor>: {"mean", "lower", "upper", "dof", "count"}}
    anees_report -> {<subset>: {"value", "lower", "upper", "dof", "runs", "epochs_inside"}}
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from estimator.core.layout import StateLayout

SUBSETS = {
    "9dof": ("att", "vel", "pos"),
    "core15": ("att", "vel", "pos", "gyro_bias", "accel_bias"),
    "full": None,                    # every block with an error state
}
NIS_SENSORS = ("gnss_pos", "gnss_vel", "baro", "mag", "gravity")


def subset_indices(layout: StateLayout, subset: str) -> np.ndarray:
    """Error-state indices of a named subset, in layout order."""
    if subset not in SUBSETS:
        raise ValueError(f"unknown NEES subset {subset!r} (expected one of {', '.join(SUBSETS)})")
    names = SUBSETS[subset]
    if names is None:
        names = tuple(b.name for b in layout.blocks if b.ndx)
    idx = []
    for name in names:
        if not layout.has(name):
            raise ValueError(f"NEES subset {subset!r} needs block {name!r}, absent from layout {layout.name}")
        s = layout.dx[name]
        idx.extend(range(s.start, s.stop))
    return np.asarray(idx, np.int64)


def chi2_bounds(dof: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds for the mean of n independent χ²(dof) values."""
    a = (1.0 - level) / 2.0
    return float(chi2.ppf(a, n * dof) / n), float(chi2.ppf(1.0 - a, n * dof) / n)


# ---------------------------------------------------------------- errors against truth
def _quat_conj_mul(a, b):
    """a⁻¹ ⊗ b for unit quaternions, rows [w, x, y, z] (Hamilton), vectorised over the first axis."""
    aw, ax, ay, az = a[:, 0], -a[:, 1], -a[:, 2], -a[:, 3]     # a⁻¹ = conjugate of a unit quaternion
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=1)


def quat_log(q) -> np.ndarray:
    """Log of unit quaternions (T, 4) [w, x, y, z] → rotation vectors (T, 3), shortest rotation."""
    q = np.where(q[:, :1] < 0, -q, q)
    nv = np.linalg.norm(q[:, 1:], axis=1)
    k = np.where(nv < 1e-12, 2.0 / np.maximum(q[:, 0], 1e-300), 2.0 * np.arctan2(nv, q[:, 0]) / np.maximum(nv, 1e-300))
    return k[:, None] * q[:, 1:]


def error_state(layout: StateLayout, x_est, x_true) -> np.ndarray:
    """e = x_true ⊟ x̂ for nominal states (T, nx) → (T, ndx), right body-frame attitude error."""
    x_est = np.atleast_2d(np.asarray(x_est, np.float64))
    x_true = np.atleast_2d(np.asarray(x_true, np.float64))
    e = np.zeros((x_est.shape[0], layout.ndx))
    for b in layout.blocks:
        if not b.ndx:
            continue
        sx, sd = layout.x[b.name], layout.dx[b.name]
        if b.name == "att":
            e[:, sd] = quat_log(_quat_conj_mul(x_est[:, sx], x_true[:, sx]))
        else:
            e[:, sd] = x_true[:, sx] - x_est[:, sx]
    return e


def nees_epochs(err, P) -> np.ndarray:
    """e_kᵀ P_k⁻¹ e_k for err (T, d) and P (T, d, d), by Cholesky solves. NaN where P is not PD."""
    err = np.asarray(err, np.float64)
    P = np.asarray(P, np.float64)
    out = np.full(err.shape[0], np.nan)
    for k in range(err.shape[0]):
        try:
            L = np.linalg.cholesky(P[k])
        except np.linalg.LinAlgError:
            continue
        w = np.linalg.solve(L, err[k])          # triangular system; small d, clarity over speed
        out[k] = w @ w
    return out


def nees_subsets(layout: StateLayout, err, P, subsets=tuple(SUBSETS)) -> dict[str, np.ndarray]:
    """Per-epoch NEES of each subset: {subset: (T,)}; err (T, ndx), P (T, ndx, ndx)."""
    out = {}
    for s in subsets:
        idx = subset_indices(layout, s)
        out[s] = nees_epochs(err[:, idx], P[:, idx[:, None], idx[None, :]])
    return out


# ---------------------------------------------------------------- report fields
def nees_report(layout: StateLayout, err, P, mask=None, subsets=tuple(SUBSETS)) -> dict:
    """Single-run ``nees: {<subset>: {mean, dof}}``; ``mask`` (T,) bool selects the epochs averaged."""
    per = nees_subsets(layout, err, P, subsets)
    out = {}
    for s, v in per.items():
        v = v if mask is None else v[mask]
        out[s] = {"mean": float(np.nanmean(v)) if v.size else float("nan"), "dof": int(len(subset_indices(layout, s)))}
    return out


def nis_report(nis: dict, level: float = 0.95) -> dict:
    """``nis: {<sensor>: {mean, lower, upper, dof, count}}`` from {sensor: (values, dof)}.

    ``values`` are the NIS of the fused measurements of that sensor; ``lower``/``upper`` are the
    two-sided bounds for their mean (count·dof degrees of freedom).
    """
    out = {}
    for sensor, (values, dof) in nis.items():
        if sensor not in NIS_SENSORS:
            raise ValueError(f"unknown NIS sensor {sensor!r} (expected one of {', '.join(NIS_SENSORS)})")
        v = np.asarray(values, np.float64)
        v = v[np.isfinite(v)]
        n = int(v.size)
        lo, hi = chi2_bounds(int(dof), n, level) if n else (float("nan"), float("nan"))
        out[sensor] = {"mean": float(v.mean()) if n else float("nan"), "lower": lo, "upper": hi, "dof": int(dof),
                       "count": n}
    return out


def anees(nees_runs, dof: int, level: float = 0.95) -> dict:
    """ANEES of one subset from per-run, per-epoch NEES (runs, T), all on the same epoch grid.

    ``value`` is the time average of the per-epoch ANEES (mean over runs); ``epochs_inside`` the
    fraction of epochs whose ANEES lies inside the bounds for ``runs`` runs.
    """
    a = np.asarray(nees_runs, np.float64)
    if a.ndim != 2 or a.shape[0] < 1:
        raise ValueError("anees needs a (runs, epochs) array")
    runs = a.shape[0]
    per_epoch = np.mean(a, axis=0)
    per_epoch = per_epoch[np.isfinite(per_epoch)]
    lo, hi = chi2_bounds(dof, runs, level)
    return {"value": float(per_epoch.mean()), "lower": lo, "upper": hi, "dof": int(dof), "runs": int(runs),
            "epochs_inside": float(np.mean((per_epoch >= lo) & (per_epoch <= hi)))}


def anees_report(layout: StateLayout, nees_by_run: list[dict], subsets=tuple(SUBSETS), level: float = 0.95) -> dict:
    """Multi-run ``anees: {<subset>: {value, lower, upper, dof, runs, epochs_inside}}``.

    ``nees_by_run`` holds one ``nees_subsets`` dict per run, on a common epoch grid (e.g. the
    10 Hz epochs in 5–60 s).
    """
    return {s: anees(np.stack([r[s] for r in nees_by_run]), len(subset_indices(layout, s)), level) for s in subsets}
