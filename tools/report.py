"""Run outputs: truth.csv, estimate.csv and report.json (strict JSON, null for what is absent).

Metrics (after ``convergence_s``): RMS of the Euler-angle differences, each wrapped to ±180°;
position RMSE per NED axis and horizontal = √mean(eN² + eE²); velocity RMSE per axis.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from links.atomic_file import write_text
from tools.verdict import run_warnings

TRUTH_COLS = ["t_us", "roll_deg", "pitch_deg", "yaw_deg", "qw", "qx", "qy", "qz",
              "pn_m", "pe_m", "pd_m", "vn_mps", "ve_mps", "vd_mps"]
# every file a run writes into its out dir (this module, hil/run.py: telemetry.tlog, params.txt and
# innovations.csv);
# a run removes these from the folder before it starts, so a reused folder never mixes two runs
RUN_FILES = ("report.json", "estimate.csv", "truth.csv", "smoothed.csv", "telemetry.tlog", "params.txt",
             "sensors.npz", "innovations.csv")
EST_COLS = TRUTH_COLS + ["sigma_roll_deg", "sigma_pitch_deg", "sigma_yaw_deg", "sigma_pn_m", "sigma_pe_m", "sigma_pd_m"]


def wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def _rms(a) -> float | None:
    a = np.asarray(a, float)
    if a.size == 0 or not np.all(np.isfinite(a)):
        return None
    return float(np.sqrt(np.mean(a * a)))


def _ends_after(t_us: np.ndarray, convergence_s: float) -> bool:
    """The rows (10 ms, the last at the run's end) reach past ``convergence_s``: the run can be scored."""
    return bool(t_us.size) and int(t_us[-1]) > convergence_s * 1e6


def metrics(res, convergence_s: float) -> dict:
    """RMSEs over the aligned rows at or after ``convergence_s``; none when the run ends by then.

    ``scored_window_s`` is ``[first, last]`` scored row time (s), or None; ``score_note`` says why
    nothing was scored.
    """
    t_s = res.t_us * 1e-6
    sel = res.valid & (t_s >= convergence_s)
    note = None
    if not _ends_after(res.t_us, convergence_s):     # a last row at exactly convergence_s is no score
        sel[:] = False
        end_s = float(t_s[-1]) if t_s.size else 0.0
        note = (f"the run ended at {end_s:g} s, not after convergence_s = {convergence_s:g} s: "
                f"nothing scored (run longer, or lower the scenario's convergence_s)")
    elif not sel.any():
        note = f"no aligned estimate after convergence_s = {convergence_s:g} s: nothing scored"
    tr, es = res.truth, res.estimate
    de = wrap_deg(es["euler_deg"][sel] - tr["euler_deg"][sel])
    dp = es["p"][sel] - tr["p"][sel]
    dv = es["v"][sel] - tr["v"][sel]
    horiz = _rms(np.hypot(dp[:, 0], dp[:, 1]))
    return {
        "attitude_rmse_deg": {"roll": _rms(de[:, 0]), "pitch": _rms(de[:, 1]), "yaw": _rms(de[:, 2])},
        "position_rmse_m": {"north": _rms(dp[:, 0]), "east": _rms(dp[:, 1]), "down": _rms(dp[:, 2]),
                            "horizontal": horiz},
        "velocity_rmse_mps": {"north": _rms(dv[:, 0]), "east": _rms(dv[:, 1]), "down": _rms(dv[:, 2])},
        "scored_samples": int(sel.sum()),
        "scored_window_s": [float(t_s[sel][0]), float(t_s[sel][-1])] if sel.any() else None,
        "score_note": note,
    }


def smoothed_metrics(res, smoothed: dict, convergence_s: float) -> dict:
    """:func:`metrics` of the RTS-smoothed estimate (tools/smooth.py ``smooth_run``) on the run's own rows."""
    view = SimpleNamespace(t_us=res.t_us, valid=smoothed["valid"], truth=res.truth, estimate=smoothed["estimate"])
    return metrics(view, convergence_s)


def nees_summary(res, convergence_s: float) -> dict | None:
    """``{subset: {mean, dof, epochs}}`` over the 10 Hz epochs after convergence (ESKF runs; else None)."""
    raw = res.raw
    log, truth = raw.get("state_log"), raw.get("error_truth")
    if log is None or truth is None or log["t_us"].size == 0:
        return None
    from estimator.smoothing.consistency import subset_indices
    from tools.nees import nees_per_epoch

    n = nees_per_epoch(log, truth)
    sel = (n["t_us"] >= convergence_s * 1e6) & _ends_after(res.t_us, convergence_s)
    out = {}
    for name, v in n.items():
        if name == "t_us":
            continue
        out[name] = {"mean": float(np.nanmean(v[sel])) if sel.any() else None,
                     "dof": int(subset_indices(log["layout"], name).size), "epochs": int(sel.sum())}
    return out


def nis_summary(res) -> dict:
    """``{sensor: {mean, lower, upper, dof, count}}``: mean NIS of the fused measurements and its
    two-sided 95 % χ² bounds, ``χ²(0.025 / 0.975, dof · count) / count`` (NIS of rejected ones is
    not in the mean, as in PX4's innovation statistics)."""
    from estimator.core.status import MEAS_DIM
    from estimator.smoothing.consistency import chi2_bounds

    out = {}
    for kind, rec in (res.fusion or {}).items():
        n, mean = rec.get("fused", 0), rec.get("nis_mean")
        dof = MEAS_DIM[kind]
        if not n or mean is None:
            continue
        lower, upper = chi2_bounds(dof, int(n))
        out[kind] = {"mean": mean, "lower": lower, "upper": upper, "dof": dof, "count": int(n)}
    return out


def write_csv(path: Path, cols: list[str], t_us: np.ndarray, data: np.ndarray) -> None:
    """One row per t_us; NaN cells are written empty (a field the filter does not give)."""
    lines = [",".join(cols)]
    for i in range(len(t_us)):
        row = data[i]
        lines.append(str(int(t_us[i])) + "," + ",".join("" if not math.isfinite(v) else f"{v:.9g}" for v in row))
    write_text(path, "\n".join(lines) + "\n")


def _clean(o):
    """Strict JSON: NaN/Inf become null, numpy scalars become Python numbers."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (np.floating, float)):
        f = float(o)
        return f if math.isfinite(f) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def build_report(res, seed_source: str = "default", interrupted: bool = False) -> dict:
    """report.json's content; ``seed_source`` is resolve_seed's ``--seed | scenario | default``,
    ``interrupted`` that the run was stopped early (Ctrl-C): it covers what was simulated."""
    cfg = res.config
    sc = cfg.scenario
    conv = float(sc.get("convergence_s", 5.0))
    rep = {
        "scenario": sc["name"],
        "filter": cfg.filter,
        "dtype": cfg.dtype,
        "seed": cfg.seed,
        "seed_source": seed_source,
        "interrupted": interrupted,
        "sim_time_reached_s": res.duration_s,        # = duration_s; less than requested when interrupted
        "sim_time_requested_s": float(cfg.duration_s if cfg.duration_s is not None else sc["duration_s"]),
        "duration_s": res.duration_s,
        "realtime_factor": res.duration_s / res.loop_wall_s if res.loop_wall_s > 0 else None,
        "startup_s": res.startup_s,
        "loop_wall_s": res.loop_wall_s,
        # the same on process CPU time: what the loop costs when it does not wait for a shared core
        "realtime_factor_cpu": res.duration_s / res.loop_cpu_s if res.loop_cpu_s > 0 else None,
        "convergence_s": conv,
    }
    rep.update(metrics(res, conv))
    keep = ("p50", "p99", "max", "runs", "idle", "budget_us", "overruns", "start_jitter_us", "load_pct")
    rep["timing_us"] = {k: {f: v.get(f) for f in keep} for k, v in res.timing_us.items()}
    rep["frame"] = res.frame
    rep["truth_source"] = res.truth_source
    rep["nees"] = nees_summary(res, conv)
    if res.nees_note:
        rep["nees_note"] = res.nees_note
    rep["nis"] = nis_summary(res)
    rep["latency_ms"] = res.latency_ms
    rep["layers_s"] = res.layers_s
    rep["plant"] = res.plant
    rep["source"] = res.source
    rep["counters"] = res.counters
    rep["fusion"] = res.fusion
    rep["links"] = res.links
    rep["telemetry"] = res.telemetry
    rep["numeric"] = res.numeric
    rep["firmware_params"] = res.firmware_params
    rep["health"] = res.health
    rep["warnings"] = run_warnings(rep)
    return rep


def write_outputs(res, out_dir: Path, wall_start: float, seed_source: str = "default",
                  interrupted: bool = False) -> dict:
    import time

    out_dir = Path(out_dir)
    tr, es = res.truth, res.estimate
    truth = np.column_stack([tr["euler_deg"], tr["q"], tr["p"], tr["v"]])
    est = np.column_stack([es["euler_deg"], es["q"], es["p"], es["v"], es["sigma_euler_deg"], es["sigma_p"]])
    write_csv(out_dir / "truth.csv", TRUTH_COLS, res.t_us, truth)
    write_csv(out_dir / "estimate.csv", EST_COLS, res.t_us, est)
    rep = build_report(res, seed_source, interrupted)
    sm = res.raw.get("smoothed")
    if sm is not None:
        se = sm["estimate"]
        write_csv(out_dir / "smoothed.csv", EST_COLS, res.t_us,
                  np.column_stack([se["euler_deg"], se["q"], se["p"], se["v"], se["sigma_euler_deg"], se["sigma_p"]]))
        m = smoothed_metrics(res, sm, rep["convergence_s"])
        rep["smoothed_attitude_rmse_deg"] = m["attitude_rmse_deg"]
        rep["smoothed_position_rmse_m"] = m["position_rmse_m"]
        rep["smoothed_epochs"] = sm["epochs"]
    rep["wall_s"] = time.perf_counter() - wall_start
    write_text(out_dir / "report.json", json.dumps(_clean(rep), indent=2, allow_nan=False) + "\n")
    return rep
