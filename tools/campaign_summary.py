"""campaign.json and campaign.md: per scenario × filter × dtype × overrides, the campaign's figures.

Per group (``groups[]``): the run count and failures; median and p90 over its runs of the RMSE of roll,
pitch, yaw (deg), horizontal and vertical position (m) and velocity (3-D, m/s); ANEES per state subset
over the 10 Hz epochs after the scenario's ``convergence_s`` with the two-sided 95 % χ² bounds for the
group's run count and the fraction of epochs inside (``estimator.smoothing.consistency.anees``; filters with a
consistency log); mean NIS per sensor pooled over the runs' fused samples with its χ² bounds for the
pooled count; the estimator step's host cost (median over runs of its p50 and p99, µs) and the run's
CPU seconds. ``failures[]`` lists each failed run with its error; ``totals`` the campaign's throughput.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from links.atomic_file import write_text

RMSE = {"roll": ("attitude_rmse_deg.roll",), "pitch": ("attitude_rmse_deg.pitch",),
        "yaw": ("attitude_rmse_deg.yaw",), "horizontal": ("position_rmse_m.horizontal",),
        "vertical": ("position_rmse_m.down",),
        "velocity": ("velocity_rmse_mps.north", "velocity_rmse_mps.east", "velocity_rmse_mps.down")}
UNITS = {"roll": "°", "pitch": "°", "yaw": "°", "horizontal": "m", "vertical": "m", "velocity": "m/s"}
SUBSETS = ("9dof", "core15", "full")


def group_key(row: dict) -> tuple:
    return row["scenario"], row["filter"], row["dtype"], row["overrides"]


def rmse_value(row: dict, name: str) -> float | None:
    vals = [row.get(c) for c in RMSE[name]]
    if any(v is None for v in vals):
        return None
    return float(math.sqrt(sum(v * v for v in vals)))


def _stats(vals: list) -> dict:
    a = np.array([v for v in vals if v is not None], float)
    if a.size == 0:
        return {"median": None, "p90": None, "runs": 0}
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "runs": int(a.size)}


def group_anees(rows: list[dict], store) -> dict:
    """``{subset: {value, lower, upper, dof, runs, epochs_inside}}`` over the group's runs' common epochs."""
    from estimator.smoothing.consistency import anees

    per = [(r, store.load_series(r["key"])) for r in rows]
    per = [(r, s) for r, s in per if s is not None and "nees_t_s" in s]
    if not per:
        return {}
    out = {}
    conv = float(per[0][0].get("convergence_s") or 0.0)
    t0 = per[0][1]["nees_t_s"]
    sel0 = t0 >= conv
    for subset in SUBSETS:
        stack = []
        for _, s in per:
            if f"nees_{subset}" not in s or not np.array_equal(s["nees_t_s"][s["nees_t_s"] >= conv], t0[sel0]):
                break
            stack.append(s[f"nees_{subset}"][s["nees_t_s"] >= conv])
        else:
            if stack and stack[0].size:
                out[subset] = anees(np.stack(stack), int(per[0][1][f"nees_dof_{subset}"]))
    return out


def group_nis(rows: list[dict]) -> dict:
    from estimator.smoothing.consistency import chi2_bounds

    sensors = sorted({k.split(".")[1] for r in rows for k in r if k.startswith("nis.") and k.endswith(".mean")})
    out = {}
    for s in sensors:
        pairs = [(r.get(f"nis.{s}.mean"), r.get(f"nis.{s}.count"), r.get(f"nis.{s}.dof")) for r in rows]
        pairs = [(m, n, d) for m, n, d in pairs if m is not None and n]
        if not pairs:
            continue
        n = sum(p[1] for p in pairs)
        dof = int(pairs[0][2])
        lo, hi = chi2_bounds(dof, int(n))
        out[s] = {"mean": float(sum(m * c for m, c, _ in pairs) / n), "lower": lo, "upper": hi, "dof": dof,
                  "count": int(n), "runs": len(pairs)}
    return out


def _group(rows: list[dict], store) -> dict:
    ok = [r for r in rows if r.get("ok")]
    first = rows[0]
    return {
        "scenario": first["scenario"], "filter": first["filter"], "dtype": first["dtype"],
        "overrides": first["overrides"], "runs": len(rows), "failed": len(rows) - len(ok),
        "rmse": {m: _stats([rmse_value(r, m) for r in ok]) for m in RMSE},
        "anees": group_anees(ok, store),
        "nis": group_nis(ok),
        "cost": {"estimator_step_p50_us": _stats([r.get("timing_us.estimator.p50") for r in ok])["median"],
                 "estimator_step_p99_us": _stats([r.get("timing_us.estimator.p99") for r in ok])["median"],
                 "run_cpu_s": _stats([r.get("cpu_s") for r in ok])["median"]},
    }


def summarise(spec, rows: list[dict], store, code: str, wall_s: float, resumed: int = 0,
              runs_wall_s: float | None = None) -> dict:
    """campaign.json's content; ``wall_s`` is the whole campaign's wall time, ``runs_wall_s`` the part from the
    first task submitted to the last result (no cluster start-up, no summary)."""
    groups: dict = {}
    for r in rows:
        groups.setdefault(group_key(r), []).append(r)
    ok = [r for r in rows if r.get("ok")]
    sim_s = float(sum(r.get("duration_s") or 0.0 for r in ok))
    cpu_s = float(sum(r.get("cpu_s") or 0.0 for r in rows))
    ran = len(rows) - resumed
    return {
        "campaign": spec.name, "code_version": code, "spec": spec.describe(),
        "runs": len(rows), "expected_runs": spec.n_runs(), "ok": len(ok), "failed": len(rows) - len(ok),
        "resumed": resumed,
        "groups": [_group(g, store) for g in groups.values()],
        "failures": [{"scenario": r["scenario"], "filter": r["filter"], "seed": r["seed"], "dtype": r["dtype"],
                      "overrides": r["overrides"], "key": r["key"], "error": r.get("error")}
                     for r in rows if not r.get("ok")],
        "totals": {"wall_s": wall_s, "runs_wall_s": runs_wall_s, "runs_cpu_s": cpu_s, "sim_s": sim_s,
                   "sim_s_per_wall_s": sim_s / wall_s if wall_s > 0 and not resumed else None,
                   "runs_per_hour": ran * 3600.0 / wall_s if wall_s > 0 else None},
    }


def _f(v, fmt: str = "{:.3f}") -> str:
    return "–" if v is None else fmt.format(v)


def markdown(doc: dict) -> str:
    """campaign.md: a person's first read of campaign.json."""
    lines = [f"# Campaign {doc['campaign']}", "",
             f"{doc['runs']} runs ({doc['ok']} ok, {doc['failed']} failed), code {doc['code_version']}; "
             f"wall {doc['totals']['wall_s']:.1f} s.", "", "## RMSE (median / p90 over seeds)", "",
             "| scenario | filter | dtype | overrides | runs | " + " | ".join(f"{m} ({UNITS[m]})" for m in RMSE) + " |",
             "|---" * (5 + len(RMSE)) + "|"]
    for g in doc["groups"]:
        cells = [f"{_f(g['rmse'][m]['median'])} / {_f(g['rmse'][m]['p90'])}" for m in RMSE]
        lines.append(f"| {g['scenario']} | {g['filter']} | {g['dtype']} | {g['overrides']} | "
                     f"{g['runs'] - g['failed']}/{g['runs']} | " + " | ".join(cells) + " |")
    lines += ["", "## ANEES (95 % χ² bounds for the run count; share of epochs inside)", "",
              "| scenario | filter | dtype | overrides | subset | ANEES | bounds | inside |", "|---" * 8 + "|"]
    for g in doc["groups"]:
        for s, a in g["anees"].items():
            flag = "" if a["lower"] <= a["value"] <= a["upper"] else " ⚠"
            lines.append(f"| {g['scenario']} | {g['filter']} | {g['dtype']} | {g['overrides']} | {s} ({a['dof']}) | "
                         f"{a['value']:.2f}{flag} | {a['lower']:.2f}–{a['upper']:.2f} | {a['epochs_inside']:.0%} |")
    lines += ["", "## Mean NIS per sensor (pooled; χ² bounds)", "",
              "| scenario | filter | dtype | overrides | sensor | NIS | bounds |", "|---" * 7 + "|"]
    for g in doc["groups"]:
        for s, n in g["nis"].items():
            lines.append(f"| {g['scenario']} | {g['filter']} | {g['dtype']} | {g['overrides']} | {s} ({n['dof']}) | "
                         f"{n['mean']:.2f} | {n['lower']:.2f}–{n['upper']:.2f} |")
    lines += ["", "## Cost", "",
              "| scenario | filter | dtype | overrides | step p50 (µs) | step p99 (µs) | run CPU (s) |",
              "|---" * 7 + "|"]
    for g in doc["groups"]:
        c = g["cost"]
        lines.append(f"| {g['scenario']} | {g['filter']} | {g['dtype']} | {g['overrides']} | "
                     f"{_f(c['estimator_step_p50_us'], '{:.1f}')} | {_f(c['estimator_step_p99_us'], '{:.1f}')} | "
                     f"{_f(c['run_cpu_s'], '{:.2f}')} |")
    if doc["failures"]:
        lines += ["", "## Failures", "", "| scenario | filter | seed | dtype | overrides | error |", "|---" * 6 + "|"]
        for f in doc["failures"]:
            err = (f["error"] or "").replace("|", "\\|")
            lines.append(f"| {f['scenario']} | {f['filter']} | {f['seed']} | {f['dtype']} | {f['overrides']} | {err} |")
    t = doc["totals"]
    lines += ["", f"Throughput: {_f(t['runs_per_hour'], '{:.0f}')} runs/hour, "
              f"{_f(t['sim_s_per_wall_s'], '{:.1f}')} simulated s per wall s, {t['runs_cpu_s']:.1f} CPU s in runs.", ""]
    return "\n".join(lines)


def write_markdown(doc: dict, path: Path) -> None:
    write_text(path, markdown(doc))
