"""The run's files that only its HTML page reads: nees.csv and timing.json (written at the end of ``kfsitl run``).

report.html is built from a run directory's files alone (tools/html_report.py), so what it draws and
report.json does not hold is written here, from the run's result:

``nees.csv``
    ``t_us,nees_<subset>...``: NEES per 10 Hz consistency epoch (t_us is the delayed-horizon time,
    integer µs) for each state subset of ``estimator.smoothing.consistency.SUBSETS`` (the dof of each is
    report.json's ``nees.<subset>.dof``). Only runs with a consistency log and plant truth (ESKF family).
``timing.json``
    ``{"target_scale", "tasks": {<task>: {"edges_us": [61], "counts": [60]}}, "budgets": {"source",
    "tasks_us", "latency_ms", "frame"}}``: a histogram of every task's run durations (µs of host time ×
    target scale, log-spaced bins from the shortest to the longest run) and the budgets the run was
    judged against (firmware_sim/budgets.toml unless replaced).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from links.atomic_file import write_text

NEES_FILE = "nees.csv"
TIMING_FILE = "timing.json"
DATA_FILES = (NEES_FILE, TIMING_FILE)
HIST_BINS = 60


def nees_columns(res) -> tuple[np.ndarray, dict] | None:
    """(horizon t_us (n,), {subset: NEES (n,)}) of a run with a consistency log and truth, else None."""
    log, truth = res.raw.get("state_log"), res.raw.get("error_truth")
    if log is None or truth is None or log["t_us"].size == 0:
        return None
    from tools.nees import nees_per_epoch

    n = nees_per_epoch(log, truth)
    return np.asarray(n["t_us"], np.int64), {k: np.asarray(v, np.float64) for k, v in n.items() if k != "t_us"}


def task_histograms(task_ns: dict, target_scale: float) -> dict:
    """``{task: {"edges_us", "counts"}}``: log-spaced histogram of each task's durations (empty tasks left out)."""
    out = {}
    for name, d in task_ns.items():
        d = np.asarray(d)
        if d.size == 0:
            continue
        us = d * (target_scale / 1000.0)
        lo, hi = max(float(us.min()), 1e-3), float(us.max()) * 1.01 + 1e-3
        counts, edges = np.histogram(us, bins=np.geomspace(lo, hi, HIST_BINS + 1))
        out[name] = {"edges_us": [float(f"{e:.6g}") for e in edges], "counts": [int(c) for c in counts]}
    return out


def write_run_data(res, out_dir: Path) -> list[str]:
    """Write nees.csv (when the run has NEES) and timing.json into ``out_dir``; return the names written."""
    from tools.report import _clean, write_csv

    out_dir = Path(out_dir)
    written = []
    nees = nees_columns(res)
    if nees is not None:
        t_us, cols = nees
        names = list(cols)
        write_csv(out_dir / NEES_FILE, ["t_us"] + [f"nees_{n}" for n in names], t_us,
                  np.column_stack([cols[n] for n in names]))
        written.append(NEES_FILE)
    cfg = res.config
    b = cfg.budgets
    budgets = None if b is None else {"source": b.source, "tasks_us": dict(b.tasks_us),
                                      "latency_ms": dict(b.latency_ms), "frame": dict(b.frame)}
    doc = {"target_scale": cfg.target_scale, "tasks": task_histograms(res.raw.get("task_ns") or {}, cfg.target_scale),
           "budgets": budgets}
    write_text(out_dir / TIMING_FILE, json.dumps(_clean(doc), allow_nan=False) + "\n")
    written.append(TIMING_FILE)
    return written
