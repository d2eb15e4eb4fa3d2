"""Run one scenario over many seeds in this process (warm kernels): RMSE summary and ANEES.

A plain serial loop (direct runs, the RTS smoother on request). Many seeds and filters run as a campaign
(tools/campaign.py: Dask, the plant once per seed); tests/test_campaign_dask.py checks that both agree.

    python -m tools.seeds [FILTER] [N] [--json FILE]

prints the RMSE summary and, for ESKF runs, writes ``anees: {<subset>: {value, lower, upper, dof,
runs, epochs_inside}}`` over the 10 Hz epochs in 5–60 s (estimator.smoothing.consistency.anees_report).
"""

from __future__ import annotations

import numpy as np

from hil.run import RunConfig, run
from hil.scenario import load_scenario
from links.atomic_file import write_text as atomic_text
from tools.report import metrics, smoothed_metrics

ANEES_WINDOW_S = (5.0, 60.0)


def run_seeds(scenario: str = "cruise", filt: str = "eskf", seeds=range(1, 31), dtype: str = "float64",
              duration_s: float | None = None, smooth_seeds=()) -> list[dict]:
    """One metrics row per seed; ESKF rows also hold ``nees`` (per-epoch NEES by subset) and ``layout``,
    and, for the seeds in ``smooth_seeds``, ``smoothed`` (the RTS-smoothed run's metrics)."""
    from tools.nees import nees_per_epoch
    from tools.smooth import smooth_run

    sc = load_scenario(scenario)
    out = []
    for seed in seeds:
        res = run(RunConfig(scenario=sc, filter=filt, dtype=dtype, seed=seed, duration_s=duration_s,
                            out_dir=None, mavlink_out=None, quiet=True, smooth=seed in smooth_seeds))
        m = metrics(res, float(sc.get("convergence_s", 5.0)))
        if seed in smooth_seeds:
            m["smoothed"] = smoothed_metrics(res, smooth_run(res), float(sc.get("convergence_s", 5.0)))
        m["seed"] = seed
        log = res.raw.get("state_log")
        if log is not None and log["t_us"].size:
            m["nees"] = nees_per_epoch(log, res.raw["error_truth"])
            m["layout"] = log["layout"]
        out.append(m)
    return out


def summarise(rows: list[dict]) -> dict:
    def col(get):
        a = np.array([get(r) for r in rows], float)
        return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "max": float(a.max())}
    return {
        "roll": col(lambda r: r["attitude_rmse_deg"]["roll"]),
        "pitch": col(lambda r: r["attitude_rmse_deg"]["pitch"]),
        "yaw": col(lambda r: r["attitude_rmse_deg"]["yaw"]),
        "horizontal": col(lambda r: r["position_rmse_m"]["horizontal"]),
        "runs": len(rows),
    }


def anees(rows: list[dict], window_s: tuple[float, float] = ANEES_WINDOW_S) -> dict:
    """ANEES over the runs' common 10 Hz epochs with horizon time in ``window_s``."""
    from estimator.smoothing.consistency import SUBSETS, anees_report

    rows = [r for r in rows if "nees" in r]
    if not rows:
        raise ValueError("no run has a consistency log (ANEES needs ESKF runs)")
    t0 = rows[0]["nees"]["t_us"]
    sel0 = (t0 >= window_s[0] * 1e6) & (t0 <= window_s[1] * 1e6)
    grid = t0[sel0]
    per_run = []
    for r in rows:
        t = r["nees"]["t_us"]
        if not np.array_equal(t[(t >= window_s[0] * 1e6) & (t <= window_s[1] * 1e6)], grid):
            raise ValueError(f"seed {r['seed']}: its NEES epochs differ from seed {rows[0]['seed']}'s")
        sel = (t >= window_s[0] * 1e6) & (t <= window_s[1] * 1e6)
        per_run.append({s: r["nees"][s][sel] for s in SUBSETS})
    return anees_report(rows[0]["layout"], per_run)


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(description="RMSE and ANEES over seeds 1..N of the default scenario")
    ap.add_argument("filter", nargs="?", default="eskf")
    ap.add_argument("n", nargs="?", type=int, default=30)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rows = run_seeds(filt=a.filter, seeds=range(1, a.n + 1))
    doc = {"rmse": summarise(rows)}
    if any("nees" in r for r in rows):
        doc["anees"] = anees(rows)
    print(json.dumps(doc, indent=1))
    if a.json:
        atomic_text(a.json, json.dumps(doc, indent=1) + "\n")
