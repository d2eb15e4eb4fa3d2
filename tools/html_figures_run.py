"""report.html figures of one run or replay, from its files (tools/html_report.py loads them).

Series are the output CSVs' columns (estimate.csv, truth.csv or reference.csv, ekf2.csv): time in s,
Euler ZYX roll/pitch/yaw in degrees, NED position (m) and velocity (m/s). Errors are estimate − reference,
angles wrapped to ±180°; the bands are ±3 × the filter's own σ columns (``sigma_*``; velocity has none).
Each function returns one :class:`~tools.html_figures.PageFigure` (or None when its data are absent).
"""

from __future__ import annotations

import numpy as np

from tools.html_data import columns
from tools.html_figures import finite_any, fixed_margins, page_figure, plt, thin

EULER = ("roll_deg", "pitch_deg", "yaw_deg")
POS = ("pn_m", "pe_m", "pd_m")
VEL = ("vn_mps", "ve_mps", "vd_mps")
SIG_EULER = ("sigma_roll_deg", "sigma_pitch_deg", "sigma_yaw_deg")
SIG_POS = ("sigma_pn_m", "sigma_pe_m", "sigma_pd_m")
AXES = {EULER: (("roll", "pitch", "yaw"), "deg"), POS: (("north", "east", "down"), "m"),
        VEL: (("north", "east", "down"), "m/s")}


def wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def _three(title: str):
    fig, axes = plt().subplots(3, 1, figsize=(9, 6), sharex=True)
    fig.suptitle(title, fontsize=10)
    return fig, axes


def against_reference(name: str, title: str, cols: tuple, series: list) -> object:
    """Three panels: each (label, table, style) of ``series`` drawn on ``cols`` over time."""
    labels, unit = AXES[cols]
    fig, axes = _three(title)
    for label, table, color in series:
        t = table["t_us"] * 1e-6
        v = columns(table, cols)
        s = thin(len(t))
        for k, ax in enumerate(axes):
            ax.plot(t[s], v[s, k], lw=0.9, color=color, label=label)
    for k, ax in enumerate(axes):
        ax.set_ylabel(f"{labels[k]} ({unit})")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fixed_margins(fig)
    return page_figure(name, title, fig)


def _error(est: dict, ref: dict, cols: tuple) -> np.ndarray:
    d = columns(est, cols) - columns(ref, cols)
    return wrap_deg(d) if cols is EULER else d


def _limits(t: np.ndarray, t_from_s: float | None, *series) -> tuple[float, float] | None:
    """y limits covering every series after ``t_from_s`` (default: the first tenth of the run), so that the
    alignment transient does not flatten the rest of the figure; None when nothing is finite there."""
    if t.size == 0:
        return None
    t0 = t_from_s if t_from_s is not None else t[0] + 0.1 * (t[-1] - t[0])
    sel = t >= t0
    vals = [np.abs(np.asarray(a)[sel]) for a in series if a is not None]
    vals = [v[np.isfinite(v)] for v in vals]
    hi = max((float(v.max()) for v in vals if v.size), default=0.0)
    return (-1.15 * hi, 1.15 * hi) if hi > 0 else None


def error_band(name: str, title: str, cols: tuple, sig_cols: tuple | None, est: dict, ref: dict,
               ref_label: str, ekf2: dict | None = None, t_from_s: float | None = None):
    """estimate − reference per axis with ±3σ of the filter (when ``sig_cols``) and EKF2's error beside it;
    the y range is that after ``t_from_s`` (the transient before it runs off the panel)."""
    labels, unit = AXES[cols]
    e = _error(est, ref, cols)
    if not finite_any(e):
        return None
    fig, axes = _three(title)
    t = est["t_us"] * 1e-6
    s = thin(len(t))
    sig = 3.0 * columns(est, sig_cols) if sig_cols else None
    e2 = _error(ekf2, ref, cols) if ekf2 is not None else None
    for k, ax in enumerate(axes):
        ax.plot(t[s], e[s, k], lw=0.9, color="C0", label=f"estimate − {ref_label}")
        if sig is not None:
            ax.fill_between(t[s], -sig[s, k], sig[s, k], color="C0", alpha=0.15, label="±3σ (filter)")
        if e2 is not None and finite_any(e2[:, k]):
            ax.plot(t[s], e2[s, k], lw=0.8, color="C3", label=f"EKF2 − {ref_label}")
        ax.axhline(0.0, color="k", lw=0.5)
        lim = _limits(t, t_from_s, e[:, k], None if sig is None else sig[:, k], None if e2 is None else e2[:, k])
        if lim is not None:
            ax.set_ylim(*lim)
        ax.set_ylabel(f"{labels[k]} ({unit})")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fixed_margins(fig)
    return page_figure(name, title, fig)


def nees_figure(nees: dict, summary: dict):
    """NEES / dof against time per subset, with the single-epoch two-sided 95 % χ² band and the mean's band."""
    from estimator.smoothing.consistency import chi2_bounds

    subsets = [c[len("nees_"):] for c in nees if c.startswith("nees_") and (summary.get(c[len("nees_"):]) or {})
               .get("dof")]
    if not subsets:
        return None
    fig, axes = plt().subplots(len(subsets), 1, figsize=(9, 2.4 * len(subsets) + 0.8), sharex=True, squeeze=False)
    t = nees["t_us"] * 1e-6
    for ax, name in zip(axes[:, 0], subsets, strict=True):
        dof = int(summary[name]["dof"])
        lo, hi = chi2_bounds(dof, 1)
        ax.fill_between([t[0], t[-1]], lo / dof, hi / dof, color="C2", alpha=0.15, label="95 % χ² band, one epoch")
        ax.plot(t, nees[f"nees_{name}"] / dof, lw=0.8, color="C0", label=f"NEES {name} / {dof}")
        ep = summary[name].get("epochs") or 0
        if summary[name].get("mean") is not None and ep:
            mlo, mhi = chi2_bounds(dof, int(ep))
            ax.axhline(summary[name]["mean"] / dof, color="C1", lw=1.2, label="mean after convergence")
            ax.axhspan(mlo / dof, mhi / dof, color="C1", alpha=0.2, label=f"95 % band of the mean ({ep} epochs)")
        ax.axhline(1.0, color="k", lw=0.5)
        ax.set_yscale("log")
        ax.set_ylabel("NEES / dof")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("horizon time (s)")
    fig.suptitle("NEES against time with the χ² band", fontsize=10)
    fixed_margins(fig)
    return page_figure("nees", "NEES against time", fig)


def nis_figure(nis: dict, title: str = "Mean NIS per sensor against its 95 % χ² bounds"):
    """``nis``: {sensor: {"mean", "lower", "upper", "dof"}} → mean / dof per sensor with its bounds / dof."""
    rows = [(k, v) for k, v in nis.items() if v.get("mean") is not None and v.get("dof")]
    if not rows:
        return None
    fig, ax = plt().subplots(figsize=(8, 0.6 * len(rows) + 1.6))
    y = np.arange(len(rows))
    for i, (_, v) in enumerate(rows):
        d = v["dof"]
        ax.plot([v["lower"] / d, v["upper"] / d], [i, i], color="C2", lw=8, alpha=0.4,
                label="95 % bounds" if i == 0 else None)
        ax.plot(v["mean"] / d, i, "o", color="C0", label="mean NIS / dof" if i == 0 else None)
    ax.set_yticks(y, [f"{k} ({v['dof']} dof)" for k, v in rows])
    ax.set_xscale("log")
    ax.axvline(1.0, color="k", lw=0.5)
    ax.set_xlabel("NIS / dof")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return page_figure("nis", title, fig)


def innovation_figure(kind: str, rows: dict, gate_sigma: float | None):
    """One sensor kind of innovations.csv: innovation per axis with ±gate·√var (±3√var when the gate is
    unknown), rejected attempts marked, and the test ratio against its gate (1)."""
    dim = int(np.nanmax(rows["dim"])) if len(rows["dim"]) else 0
    if dim == 0:
        return None
    k_sig = gate_sigma if gate_sigma else 3.0
    fig, axes = plt().subplots(dim + 1, 1, figsize=(9, 1.7 * (dim + 1) + 0.8), sharex=True)
    t = rows["t_us"] * 1e-6
    fused = rows["fused"] > 0.5
    for k in range(dim):
        ax = axes[k]
        nan = np.full(t.size, np.nan)
        y, var = rows.get(f"innov_{k}", nan), rows.get(f"innov_var_{k}", nan)
        band = k_sig * np.sqrt(np.maximum(var, 0.0))
        ax.fill_between(t, -band, band, color="C2", alpha=0.2, step="mid",
                        label=f"±{k_sig:g}·√(innovation variance)")
        ax.plot(t[fused], y[fused], ".", ms=2, color="C0", label="fused")
        if (~fused).any():
            ax.plot(t[~fused], y[~fused], "x", ms=4, color="C3", label="rejected")
        ax.set_ylabel(f"innov[{k}]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7)
    ax = axes[dim]
    ax.plot(t, rows["test_ratio"], ".", ms=2, color="C0")
    ax.axhline(1.0, color="C3", lw=1.0, label="gate (test ratio 1)")
    ax.set_yscale("log")
    ax.set_ylabel("test ratio")
    ax.legend(loc="upper right", fontsize=7)
    ax.grid(alpha=0.3)
    ax.set_xlabel("sample time (s)")
    n_rej = int((~fused).sum())
    title = f"{kind}: innovations and test ratios ({len(t)} attempts, {n_rej} rejected)"
    fig.suptitle(title, fontsize=10)
    fixed_margins(fig)
    return page_figure(f"innov-{kind}", title, fig)


def timing_figure(timing: dict, task_budgets_us: dict):
    """Histogram per task (timing.json), log-log, with each task's budget dotted."""
    tasks = timing.get("tasks") or {}
    if not tasks:
        return None
    fig, ax = plt().subplots(figsize=(9, 4.5))
    for name, h in tasks.items():
        edges, counts = np.asarray(h["edges_us"]), np.asarray(h["counts"])
        line = ax.stairs(counts, edges, label=name)
        b = task_budgets_us.get(name)
        if b is not None:
            ax.axvline(b, ls=":", lw=1.0, color=line.get_edgecolor())
    ax.set_xscale("log")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel(f"task duration, µs (host × {timing.get('target_scale', 1.0):g})")
    ax.set_ylabel("runs")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle("Timing histogram per task (dotted: budget)", fontsize=10)
    fixed_margins(fig)
    return page_figure("timing", "Timing histogram per task", fig)


def latency_figure(latency_ms: dict, budgets_ms: dict):
    """p50 and p99 per latency stage (report.json ``latency_ms``), budgets as black ticks."""
    stages = [(s, v) for s, v in latency_ms.items() if v.get("count") and v.get("p50") is not None]
    if not stages:
        return None
    fig, ax = plt().subplots(figsize=(9, 0.35 * len(stages) + 1.8))
    y = np.arange(len(stages))
    p50 = np.array([v["p50"] for _, v in stages])
    p99 = np.array([v["p99"] for _, v in stages])
    ax.barh(y, p50, color="C0", label="p50")
    ax.barh(y, p99 - p50, left=p50, color="C1", label="p50 → p99")
    for i, (s, _) in enumerate(stages):
        if budgets_ms.get(s) is not None:
            ax.plot([budgets_ms[s]] * 2, [i - 0.4, i + 0.4], color="k", lw=1.5)
    ax.set_yticks(y, [s for s, _ in stages], fontsize=8)
    ax.invert_yaxis()
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlabel("ms from the sample's timestamp (black: budget)")
    ax.legend(fontsize=8)
    fig.suptitle("Latency per stage", fontsize=10)
    fig.tight_layout()
    return page_figure("latency", "Latency per stage", fig)


def innovation_rms_figure(sensors: dict):
    """A replay's RMS innovation per sensor and axis (compare.json ``sensors``)."""
    rows = [(k, v["innovation_rms"]) for k, v in sensors.items() if v.get("innovation_rms")]
    if not rows:
        return None
    fig, ax = plt().subplots(figsize=(8, 0.5 * len(rows) + 1.8))
    width = 0.25
    for i, (_, r) in enumerate(rows):
        for k, v in enumerate(r):
            ax.barh(i + (k - 1) * width, v if v is not None else 0.0, height=width, color=f"C{k}",
                    label=f"axis {k}" if i == 0 or k >= len(rows[0][1]) else None)
    ax.set_yticks(np.arange(len(rows)), [k for k, _ in rows])
    ax.set_xscale("log")
    ax.set_xlabel("RMS innovation (sensor units)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle("RMS innovation per sensor and axis", fontsize=10)
    fig.tight_layout()
    return page_figure("innovation-rms", "RMS innovation per sensor", fig)
