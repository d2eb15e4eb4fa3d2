"""``kfsitl bench campaign``: what a campaign costs and how it scales.

Every run as a campaign runs it: no telemetry socket, no zenoh, the plant inline, so one worker is one core.

* ``filters_shared_plant``: one (scenario, seed) through five filters (eskf, eskf15, iekf, inekf, mekf) as a
  campaign task does (the plant once, the other four on its recorded stream), in process CPU seconds,
  against one ESKF run and against five full runs (each with its own plant). Target: ≤ 3.2× one ESKF run.
* ``workers``: the same campaign (cruise × eskf × several seeds) on a local cluster of 1 and of 2 workers:
  wall time of each (the speedup; target ≥ 1.7× on 2 cores) and the CPU seconds spent in runs, with the
  host's load average (the host is shared: a loaded host cannot give 2 workers two cores), and the speedup
  with a core per worker, 2 × (CPU s per run on 1 worker) / (CPU s per run on 2), which the load does not set.
* throughput of the 2-worker campaign: simulated seconds per wall second and runs per hour.
Wall times are from the first task submitted to the last result (``runs_wall_s``), so that the cluster's
start-up and the summary (figures), paid once per campaign, do not dilute the speedup; the whole
campaign's figure is given too.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

from links.atomic_file import write_text as atomic_text

FIVE = ("eskf", "eskf15", "iekf", "inekf", "mekf")


def _cpu(fn) -> tuple[float, object]:
    c0 = time.process_time()
    out = fn()
    return time.process_time() - c0, out


def _no_progress(n_runs: int, duration_s: float) -> None:
    pass


def bench_filters(duration_s: float, seed: int = 1, progress=_no_progress) -> dict:
    """CPU seconds: one ESKF run, five full runs, and one task of five filters on a shared plant.

    ``progress(n_runs, duration_s)`` is told each measured step's runs as it ends (tools/progress.py's bar)."""
    from hil.run import RunConfig, run
    from tools.campaign_spec import expand, spec_from_flags
    from tools.campaign_task import run_task
    from tools.compile_notice import warm_kernels

    for f in FIVE:
        warm_kernels(f, "float64", quiet=True)
    spec = spec_from_flags("cruise", ",".join(FIVE), str(seed), None)
    spec.duration_s = duration_s
    sc = spec.scenarios[0].scenario

    def direct(f):
        res = run(RunConfig(scenario=sc, filter=f, seed=seed, duration_s=duration_s, mavlink_out=None,
                            quiet=True, plant="inline"))
        progress(1, duration_s)
        return res
    full = {f: _cpu(lambda f=f: direct(f))[0] for f in FIVE}
    task = expand(spec, "bench")[0]
    shared_s, results = _cpu(lambda: run_task(task))
    progress(len(FIVE), duration_s)
    failed = [r["row"]["error"] for r in results if not r["row"]["ok"]]
    if failed:
        raise RuntimeError(f"bench campaign: a run failed: {failed[0]}")
    per_run = {r["row"]["filter"]: r["row"]["cpu_s"] for r in results}
    one = full["eskf"]
    return {"duration_s": duration_s, "eskf_run_cpu_s": one, "five_full_runs_cpu_s": sum(full.values()),
            "five_filters_shared_plant_cpu_s": shared_s, "per_filter_cpu_s_shared": per_run,
            "per_filter_cpu_s_full": full,
            "ratio_shared_vs_one_eskf": shared_s / one, "ratio_full_vs_one_eskf": sum(full.values()) / one,
            "target_ratio": 3.2}


def bench_workers(duration_s: float, seeds: str, progress=_no_progress) -> dict:
    from tools.campaign import run_campaign
    from tools.campaign_spec import spec_from_flags

    out = {"seeds": seeds, "duration_s": duration_s, "load_avg_before": os.getloadavg()[0]}
    for k in (1, 2):
        spec = spec_from_flags("cruise", "eskf", seeds, None)
        spec.duration_s = duration_s
        with tempfile.TemporaryDirectory(prefix="kfsitl-bench-campaign-") as tmp:
            w0 = time.perf_counter()
            doc = run_campaign(spec, Path(tmp), workers=k, quiet=True)
            wall = time.perf_counter() - w0
        progress(doc["runs"], duration_s)
        t = doc["totals"]
        rw = t["runs_wall_s"]
        out[f"workers_{k}"] = {"wall_s": wall, "runs_wall_s": rw, "runs_cpu_s": t["runs_cpu_s"], "runs": doc["runs"],
                               "failed": doc["failed"], "sim_s_per_wall_s": t["sim_s"] / rw,
                               "runs_per_hour": doc["runs"] * 3600.0 / rw,
                               "cores_busy": t["runs_cpu_s"] / rw}
    out["load_avg_after"] = os.getloadavg()[0]
    out["speedup_2_vs_1"] = out["workers_1"]["runs_wall_s"] / out["workers_2"]["runs_wall_s"]
    out["speedup_2_vs_1_whole_campaign"] = out["workers_1"]["wall_s"] / out["workers_2"]["wall_s"]
    # what 2 workers give when each has a core of its own (an idle 2-core host): 2 × the CPU per run on 1 worker
    # over the CPU per run on 2 (what the second worker costs each run: contention, Dask), load-independent
    out["speedup_2_vs_1_cpu_bound"] = 2.0 * out["workers_1"]["runs_cpu_s"] / out["workers_2"]["runs_cpu_s"]
    out["target_speedup"] = 1.7
    return out


def run_bench_campaign(json_path: str | None, quick: bool = False) -> int:
    from tools.progress import ProgressBar, bar_enabled

    dur, w_dur, seeds, n_seeds = (10.0, 10.0, "1-4", 4) if quick else (60.0, 30.0, "1-8", 8)
    with ProgressBar("bench campaign", 2 * len(FIVE) + 2 * n_seeds, enabled=bar_enabled(False), unit="runs") as bar:
        done = {"runs": 0, "sim_s": 0.0}

        def progress(n_runs: int, duration_s: float) -> None:
            done["runs"] += n_runs
            done["sim_s"] += n_runs * duration_s
            bar.update(done["runs"], sim_s=done["sim_s"])
        progress(0, 0.0)
        f = bench_filters(dur, progress=progress)
        w = bench_workers(w_dur, seeds, progress=progress)
    print(f"five filters on one (cruise, seed 1), {dur:g} s, CPU s: one ESKF run {f['eskf_run_cpu_s']:.2f}; "
          f"five full runs {f['five_full_runs_cpu_s']:.2f} ({f['ratio_full_vs_one_eskf']:.2f}×); "
          f"shared plant {f['five_filters_shared_plant_cpu_s']:.2f} ({f['ratio_shared_vs_one_eskf']:.2f}×, "
          f"target ≤ {f['target_ratio']}×)")
    print("  per filter (shared plant): " + ", ".join(f"{k} {v:.2f}" for k, v in f["per_filter_cpu_s_shared"].items()))
    for k in (1, 2):
        r = w[f"workers_{k}"]
        print(f"{k} worker{'s' if k > 1 else ''}: {r['runs']} runs in {r['runs_wall_s']:.1f} s wall from the first "
              f"task to the last result ({r['wall_s']:.1f} s with cluster start and summary; "
              f"{r['runs_cpu_s']:.1f} CPU s in runs: {r['cores_busy']:.2f} cores busy), "
              f"{r['sim_s_per_wall_s']:.1f} sim-s per wall-s, {r['runs_per_hour']:.0f} runs/hour")
    print(f"speedup 2 vs 1 workers: {w['speedup_2_vs_1']:.2f}× on the runs "
          f"({w['speedup_2_vs_1_whole_campaign']:.2f}× whole campaign; "
          f"{w['speedup_2_vs_1_cpu_bound']:.2f}× with a core per worker, from CPU s per run; "
          f"target ≥ {w['target_speedup']}×; load average "
          f"{w['load_avg_before']:.2f} before, {w['load_avg_after']:.2f} after, on {os.cpu_count()} CPUs)")
    if json_path:
        atomic_text(json_path, json.dumps({"filters_shared_plant": f, "workers": w}, indent=1) + "\n")
    return 0
