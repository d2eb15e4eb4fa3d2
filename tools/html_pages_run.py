"""The content of a run's and a replay's report.html, from the directory's files alone.

A run directory (``kfsitl run``): report.json, estimate.csv, truth.csv, and when present nees.csv and
timing.json (tools/report_data.py) and innovations.csv. A replay directory (``kfsitl replay``):
compare.json, estimate.csv, reference.csv, and when present ekf2.csv and innovations.csv. Each builder
returns the template's context: ``summary`` and ``stats`` (lists of :class:`~tools.html_cells.Table`),
``figures`` (PageFigure) and ``absent`` (what the directory lacks, one sentence each).
"""

from __future__ import annotations

from pathlib import Path

from tools.html_cells import Cell, Table, derived, kv_table, lookup, num, text, verdict
from tools.html_data import read_csv, read_json
from tools.html_figures_run import (
    EULER,
    POS,
    SIG_EULER,
    SIG_POS,
    VEL,
    against_reference,
    error_band,
    innovation_figure,
    innovation_rms_figure,
    latency_figure,
    nees_figure,
    nis_figure,
    timing_figure,
)

INNOVATIONS_FILE = "innovations.csv"
INNOV_TEXT = ("kind", "reason")
INNOV_NEEDED = ("t_us", "fused", "test_ratio", "dim")
LINK_FIELDS = ("sent", "delivered", "dropped", "corrupted", "rejected", "retransmitted", "late")


def _rows(doc: dict, items: list[tuple[str, str]]) -> list:
    return [[text(label), num(doc, path)] for label, path in items]


def run_overview(rep: dict) -> Table:
    items = [("scenario", "scenario"), ("filter", "filter"), ("dtype", "dtype"), ("seed", "seed"),
             ("simulated (s)", "duration_s"), ("interrupted", "interrupted"),
             ("real-time factor (wall)", "realtime_factor"), ("real-time factor (CPU)", "realtime_factor_cpu"),
             ("start-up (s)", "startup_s"), ("convergence_s", "convergence_s"), ("scored rows", "scored_samples")]
    return Table("Run", ["", "value"], _rows(rep, items), id="summary-run",
                 note=rep.get("score_note") or "")


def rmse_table(rep: dict) -> Table:
    rows = []
    for group, unit, axes in (("attitude_rmse_deg", "deg", ("roll", "pitch", "yaw")),
                              ("position_rmse_m", "m", ("north", "east", "down", "horizontal")),
                              ("velocity_rmse_mps", "m/s", ("north", "east", "down"))):
        for a in axes:
            rows.append([text(f"{group.split('_')[0]} {a} ({unit})"), num(rep, f"{group}.{a}")])
    return Table("RMSE after convergence", ["", "RMSE"], rows, id="summary-rmse")


def nees_table(rep: dict) -> Table:
    """Mean NEES per subset over the run's epochs against the two-sided 95 % χ² bounds for that count."""
    from estimator.smoothing.consistency import chi2_bounds

    rows = []
    for name, v in (rep.get("nees") or {}).items():
        lo = hi = None
        if v.get("dof") and v.get("epochs"):
            lo, hi = chi2_bounds(int(v["dof"]), int(v["epochs"]))
        how = f"chi2_bounds({v.get('dof')}, {v.get('epochs')})"
        rows.append([text(name), num(rep, f"nees.{name}.mean"), num(rep, f"nees.{name}.dof"),
                     num(rep, f"nees.{name}.epochs"), derived(lo, how + "[0]"), derived(hi, how + "[1]"),
                     verdict(v.get("mean"), lo, hi)])
    note = rep.get("nees_note") or ("" if rows else "no NEES: this filter keeps no consistency log")
    return Table("ANEES (mean NEES over the epochs after convergence)",
                 ["subset", "mean", "dof", "epochs", "lower", "upper", "verdict"], rows, id="summary-nees", note=note)


def nis_table(rep: dict) -> Table:
    rows = []
    for k, v in (rep.get("nis") or {}).items():
        rows.append([text(k), num(rep, f"nis.{k}.mean"), num(rep, f"nis.{k}.lower"), num(rep, f"nis.{k}.upper"),
                     num(rep, f"nis.{k}.dof"), num(rep, f"nis.{k}.count"),
                     verdict(v.get("mean"), v.get("lower"), v.get("upper"))])
    return Table("Mean NIS per sensor (fused measurements)", ["sensor", "mean", "lower", "upper", "dof", "count",
                                                               "verdict"], rows, id="summary-nis")


def health_table(rep: dict) -> Table:
    h = rep.get("health") or {}
    rows = [[num(rep, f"health.transitions.{i}.t_us"), Cell(", ".join(tr.get("flags") or []) or "(none)")]
            for i, tr in enumerate(h.get("transitions") or [])]
    final = ", ".join(h.get("flags") or []) or "(none)"
    return Table("Health transitions", ["t_us", "flags from then on"], rows, id="summary-health",
                 note=f"final flags: {final}")


def budget_table(rep: dict, timing: dict | None) -> Table:
    """Task p99 against its budget (report.json), latency-stage and frame-load p99 against timing.json's."""
    rows = []
    for name, t in (rep.get("timing_us") or {}).items():
        rows.append([text(f"task {name} (µs)"), num(rep, f"timing_us.{name}.p99"),
                     num(rep, f"timing_us.{name}.budget_us"), num(rep, f"timing_us.{name}.overruns"),
                     _kept(t.get("p99"), t.get("budget_us"))])
    budgets = (timing or {}).get("budgets") or {}
    for stage, b in (budgets.get("latency_ms") or {}).items():
        p99 = lookup(rep, f"latency_ms.{stage}.p99")
        rows.append([text(f"latency {stage} (ms)"), num(rep, f"latency_ms.{stage}.p99"),
                     derived(b, "timing.json budget"), text(""),
                     _kept(p99 if isinstance(p99, float | int) else None, b, missing="no samples")])
    fb = (budgets.get("frame") or {}).get("load_p99_pct")
    if fb is not None:
        rows.append([text("frame load (%)"), num(rep, "frame.load_pct.p99"), derived(fb, "timing.json budget"),
                     num(rep, "frame.overruns"), _kept(lookup(rep, "frame.load_pct.p99"), fb)])
    note = "" if budgets else "timing.json absent: latency and frame budgets not shown"
    return Table("Budgets (p99 against the budget)", ["", "p99", "budget", "overruns", "verdict"], rows,
                 id="summary-budgets", note=note)


def _kept(p99, budget, missing: str = "n/a") -> Cell:
    if budget is None:
        return Cell("no budget")
    if p99 is None:
        return Cell(missing, cls="bad")
    return Cell("kept", cls="ok") if p99 <= budget else Cell("broken", cls="bad")


def link_tables(rep: dict) -> list:
    links = rep.get("links") or {}
    counted = [k for k, v in links.items() if isinstance(v, dict) and "sent" in v]
    rows = [[text(k)] + [num(rep, f"links.{k}.{f}") for f in LINK_FIELDS] for k in counted]
    out = [Table("Link statistics", ["link", *LINK_FIELDS], rows, id="stats-links")]
    for k, v in links.items():
        if k not in counted and isinstance(v, dict):
            t = kv_table(f"{k} statistics" if k != "can_bus" else "CAN-bus statistics", rep, f"links.{k}",
                         id=f"stats-{k.replace('/', '-').replace('_', '-')}")
            if t is not None:
                out.append(t)
    t = kv_table("Telemetry", {"telemetry": {k: v for k, v in (rep.get("telemetry") or {}).items()
                                             if not isinstance(v, dict | list)}}, "telemetry", id="stats-telemetry")
    if t is not None:
        out.append(t)
    return out


def innovation_figures(d: Path, gates: dict, absent: list) -> list:
    f = d / INNOVATIONS_FILE
    if not f.is_file():
        absent.append(f"{INNOVATIONS_FILE} is not in this directory: no innovation or test-ratio figures "
                      f"(runs before the innovation log)")
        return []
    tab = read_csv(f, INNOV_TEXT, required=INNOV_NEEDED)
    out = []
    for kind in dict.fromkeys(tab["kind"].tolist()):
        sel = tab["kind"] == kind
        rows = {k: v[sel] for k, v in tab.items()}
        fig = innovation_figure(kind, rows, gates.get(kind))
        if fig is not None:
            out.append(fig)
    return out


def run_gates(rep: dict) -> dict:
    fp = rep.get("firmware_params") or {}
    return {k[: -len("_gate_sigma")]: v.get("value") for k, v in fp.items()
            if k.endswith("_gate_sigma") and isinstance(v, dict)}


def run_context(d: Path) -> dict:
    rep = read_json(d / "report.json")
    est, truth = read_csv(d / "estimate.csv"), read_csv(d / "truth.csv")
    absent: list[str] = []
    timing = read_json(d / "timing.json") if (d / "timing.json").is_file() else None
    ref = "truth"
    conv = rep.get("convergence_s") if isinstance(rep.get("convergence_s"), int | float) else None
    series = [("estimate", est, "C0"), (ref, truth, "k")]
    figs = [against_reference("attitude", "Attitude against truth", EULER, series),
            against_reference("velocity", "Velocity against truth", VEL, series),
            against_reference("position", "Position against truth", POS, series),
            error_band("attitude-error", "Attitude error with ±3σ", EULER, SIG_EULER, est, truth, ref, t_from_s=conv),
            error_band("position-error", "Position error with ±3σ", POS, SIG_POS, est, truth, ref, t_from_s=conv),
            error_band("velocity-error", "Velocity error (no σ logged for velocity)", VEL, None, est, truth, ref,
                       t_from_s=conv)]
    for f, what in zip(figs[3:6], ("attitude", "position", "velocity"), strict=True):
        if f is None:
            absent.append(f"no {what} error figure: the estimate has no {what} on the run's rows (not aligned, "
                          f"or a filter that does not estimate it)")
    if (d / "nees.csv").is_file():
        figs.append(nees_figure(read_csv(d / "nees.csv"), rep.get("nees") or {}))
    else:
        absent.append("nees.csv is not in this directory: no NEES-against-time figure "
                      + (f"({rep['nees_note']})" if rep.get("nees_note") else "(a filter without a consistency log, "
                                                                                  "or a run before report.html)"))
    figs.append(nis_figure(rep.get("nis") or {}))
    figs += innovation_figures(d, run_gates(rep), absent)
    if timing is not None:
        figs.append(timing_figure(timing, (timing.get("budgets") or {}).get("tasks_us") or {}))
    else:
        absent.append("timing.json is not in this directory: no timing histogram")
    figs.append(latency_figure(rep.get("latency_ms") or {}, ((timing or {}).get("budgets") or {}).get("latency_ms")
                               or {}))
    summary = [run_overview(rep), rmse_table(rep), nees_table(rep), nis_table(rep), health_table(rep),
               budget_table(rep, timing)]
    return {"kind": "run", "source": "report.json",
            "title": f"kfsitl run: {rep.get('scenario')}, {rep.get('filter')} ({rep.get('dtype')}), "
                     f"seed {rep.get('seed')}",
            "summary": summary, "warnings": rep.get("warnings") or [], "figures": [f for f in figs if f is not None],
            "stats": link_tables(rep), "absent": absent}


# ---------------------------------------------------------------- replay
REPLAY_SCORES = (("roll RMS (deg)", "roll_rms_deg"), ("pitch RMS (deg)", "pitch_rms_deg"),
                 ("yaw RMS (deg)", "yaw_rms_deg"), ("roll max (deg)", "roll_max_deg"),
                 ("pitch max (deg)", "pitch_max_deg"), ("scored rows", "samples"),
                 ("horizontal position RMS (m)", "position_horizontal_rms_m"),
                 ("horizontal velocity RMS (m/s)", "velocity_horizontal_rms_mps"),
                 ("vertical velocity RMS (m/s)", "velocity_vertical_rms_mps"))


def replay_tables(c: dict) -> list:
    head = _rows(c, [("log", "log"), ("filter", "filter"), ("dtype", "dtype"), ("reference", "reference"),
                     ("IMU rate (Hz)", "imu_rate_hz"), ("× log time", "speed.x_log_time"),
                     ("CPU s", "speed.cpu_s"), ("log s", "speed.log_s")])
    has_ekf2 = "ekf2_vs_reference" in c
    rows = [[text(label), num(c, key)] + ([num(c, f"ekf2_vs_reference.{key}")] if has_ekf2 else [])
            for label, key in REPLAY_SCORES if key in c]
    scores = Table(f"Scores against {c.get('reference')}", ["", c.get("filter"), *(["EKF2"] if has_ekf2 else [])],
                   rows, id="summary-scores")
    nis_rows = []
    for k, v in (c.get("sensors") or {}).items():
        b = v.get("nis_bounds_95") or [None, None]
        nis_rows.append([text(k), num(c, f"sensors.{k}.nis_mean"), num(c, f"sensors.{k}.nis_bounds_95.0"),
                         num(c, f"sensors.{k}.nis_bounds_95.1"), num(c, f"sensors.{k}.nis_dof"),
                         num(c, f"sensors.{k}.fused"), num(c, f"sensors.{k}.rejected"),
                         verdict(v.get("nis_mean"), b[0], b[1])])
    nis = Table("Mean NIS per sensor", ["sensor", "mean", "lower", "upper", "dof", "fused", "rejected", "verdict"],
                nis_rows, id="summary-nis")
    return [Table("Replay", ["", "value"], head, id="summary-replay", note="; ".join(c.get("notes") or [])),
            scores, nis]


def replay_context(d: Path) -> dict:
    c = read_json(d / "compare.json")
    est, ref = read_csv(d / "estimate.csv"), read_csv(d / "reference.csv")
    ekf2 = read_csv(d / "ekf2.csv") if (d / "ekf2.csv").is_file() else None
    name = str(c.get("reference"))
    absent: list[str] = []
    if ekf2 is None and name != "ekf2":
        absent.append("ekf2.csv is not in this directory: the log has no EKF2 beside a ground truth, so no "
                      "EKF2 overlay")
    series = [("estimate", est, "C0"), (name, ref, "k")] + ([("EKF2", ekf2, "C3")] if ekf2 is not None else [])
    figs = [against_reference("attitude", f"Attitude against {name}", EULER, series),
            against_reference("velocity", f"Velocity against {name}", VEL, series),
            against_reference("position", f"Position against {name}", POS, series),
            error_band("attitude-error", f"Attitude error against {name} with ±3σ", EULER, SIG_EULER, est, ref, name,
                       ekf2),
            error_band("position-error", f"Position error against {name} with ±3σ", POS, SIG_POS, est, ref, name,
                       ekf2),
            error_band("velocity-error", f"Velocity error against {name}", VEL, None, est, ref, name, ekf2)]
    nis = {k: {"mean": v.get("nis_mean"), "lower": (v.get("nis_bounds_95") or [None])[0],
               "upper": (v.get("nis_bounds_95") or [None, None])[1], "dof": v.get("nis_dof")}
           for k, v in (c.get("sensors") or {}).items()}
    figs.append(nis_figure(nis))
    figs.append(innovation_rms_figure(c.get("sensors") or {}))
    gates = lookup(c, "inputs.params.gates_sigma.value")
    figs += innovation_figures(d, gates if isinstance(gates, dict) else {}, absent)
    for f, what in zip(figs[3:6], ("attitude", "position", "velocity"), strict=True):
        if f is None:
            absent.append(f"no {what} error figure: the reference ({name}) has no {what} on the replay's rows")
    return {"kind": "replay", "source": "compare.json",
            "title": f"kfsitl replay: {c.get('log')}, {c.get('filter')} ({c.get('dtype')}) against {name}",
            "summary": replay_tables(c), "warnings": [], "figures": [f for f in figs if f is not None],
            "stats": [], "absent": absent}

