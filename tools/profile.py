"""``kfsitl profile``: per-task timing and end-to-end latency of one run, judged against budgets.

Writes ``profile.json`` and ``profile.png`` (task-duration histograms and the latency-stage
breakdown) and prints a table. Exit 0 when every budget holds, 1 when one is broken (each
named on its own line), 2 for bad input (a malformed budget file, an unknown scenario).

``profile.json``::

    {"scenario", "filter", "seed", "seed_source", "duration_s", "target_scale", "realtime_factor", "budget_file",
     "tasks": {<task>: {p50_us, p99_us, max_us, budget_us, overruns, runs, start_jitter_us, load_pct}},
     "frame": {frames, load_pct: {p50, p99, max}, overruns, budget_load_p99_pct},
     "latency_ms": {<stage>: {p50, p99, max, count, budget}},
     "layers_s": {<layer>: host seconds}, "budgets_ok": bool, "broken": [str],
     "interrupted": bool, "sim_time_reached_s"}   (SIGINT / SIGTERM: the part run, exit 130 / 143)

Task times are host time × ``--target-scale`` (see firmware_sim/scheduler.py for what that
emulation means and does not mean). A stage without a budget has ``"budget": null``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from links.atomic_file import atomic_write, write_text

EXIT_BROKEN = 1
PROFILE_FILES = ("profile.json", "profile.png")     # what cmd_profile writes into its out dir


def build_profile(res, budgets, seed_source: str = "default") -> dict:
    k = res.config.target_scale
    tasks = {}
    for name, t in res.timing_us.items():
        tasks[name] = {"p50_us": t["p50"], "p99_us": t["p99"], "max_us": t["max"], "budget_us": t["budget_us"],
                       "overruns": t["overruns"], "runs": t["runs"], "start_jitter_us": t["start_jitter_us"],
                       "load_pct": t["load_pct"]}
    latency = {s: {**v, "budget": budgets.latency_ms.get(s)} for s, v in res.latency_ms.items()}
    for s, b in budgets.latency_ms.items():        # a budgeted stage that saw no samples still shows
        latency.setdefault(s, {"p50": None, "p99": None, "max": None, "count": 0, "budget": b})
    frame = {**res.frame, "budget_load_p99_pct": budgets.frame.get("load_p99_pct")}
    broken = budgets.evaluate(tasks, latency, frame)
    return {"scenario": res.config.scenario["name"], "filter": res.config.filter, "seed": res.config.seed,
            "seed_source": seed_source, "duration_s": res.duration_s, "target_scale": k,
            "realtime_factor": res.duration_s / res.loop_wall_s if res.loop_wall_s > 0 else None,
            "budget_file": budgets.source, "tasks": tasks, "frame": frame, "latency_ms": latency,
            "layers_s": res.layers_s, "budgets_ok": not broken, "broken": broken}


def _fmt(v, spec="{:9.1f}") -> str:
    return f"{'-':>9}" if v is None else spec.format(v)


def print_table(prof: dict) -> None:
    print(f"  tasks (host µs × target scale {prof['target_scale']:g})")
    cols = ("p50", "p99", "max", "budget", "overruns", "jitter", "load %")
    print(f"    {'task':14s} " + " ".join(f"{c:>9}" for c in cols))
    for name, t in prof["tasks"].items():
        print(f"    {name:14s} {_fmt(t['p50_us'])} {_fmt(t['p99_us'])} {_fmt(t['max_us'])} {_fmt(t['budget_us'])} "
              f"{t['overruns']:9d} {_fmt(t['start_jitter_us'])} {_fmt(t['load_pct'], '{:9.2f}')}")
    fr = prof["frame"]
    lp = fr["load_pct"]
    print(f"    frame load %   p50 {_fmt(lp['p50'], '{:.1f}')}  p99 {_fmt(lp['p99'], '{:.1f}')}  "
          f"max {_fmt(lp['max'], '{:.1f}')}  overruns {fr['overruns']} of {fr['frames']}")
    print("  end-to-end latency (ms)")
    print(f"    {'stage':18s} {'p50':>9} {'p99':>9} {'max':>9} {'budget':>9} {'count':>7}")
    for s, v in prof["latency_ms"].items():
        print(f"    {s:18s} {_fmt(v['p50'], '{:9.3f}')} {_fmt(v['p99'], '{:9.3f}')} {_fmt(v['max'], '{:9.3f}')} "
              f"{_fmt(v['budget'], '{:9.1f}')} {v['count']:7d}")
    rt = prof["realtime_factor"]
    print(f"  real-time factor {rt:.1f}×; host time by layer: "
          + ", ".join(f"{k} {v:.2f} s" for k, v in prof["layers_s"].items() if v >= 0.005))


def write_png(path: Path, res, prof: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task_ns = res.raw["task_ns"]
    k = prof["target_scale"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5))
    for name, d in task_ns.items():
        if d.size:
            us = d * (k / 1000.0)
            lo, hi = max(float(us.min()), 1e-3), float(us.max()) * 1.01 + 1e-3
            _, _, patches = ax1.hist(us, bins=np.geomspace(lo, hi, 60), histtype="step", label=name)
            b = prof["tasks"][name]["budget_us"]
            if b is not None:
                ax1.axvline(b, ls=":", lw=1.0, color=patches[0].get_edgecolor())
    ax1.set_xscale("log")
    ax1.set_yscale("log")
    ax1.set_xlabel(f"task duration, µs (host × {k:g})")
    ax1.set_ylabel("runs")
    ax1.set_title("task durations (dotted: budget)")
    ax1.legend(fontsize=8)
    stages = [(s, v) for s, v in prof["latency_ms"].items() if v["count"]]
    names = [s for s, _ in stages]
    y = np.arange(len(names))
    ax2.barh(y, [v["p50"] for _, v in stages], color="tab:blue", label="p50")
    ax2.barh(y, [v["p99"] - v["p50"] for _, v in stages], left=[v["p50"] for _, v in stages],
             color="tab:orange", label="p50 → p99")
    for i, (_, v) in enumerate(stages):
        if v["budget"] is not None:
            ax2.plot([v["budget"]] * 2, [i - 0.4, i + 0.4], color="k", lw=1.5)
    ax2.set_yticks(y, names, fontsize=8)
    ax2.invert_yaxis()
    ax2.set_xscale("symlog", linthresh=1.0)
    ax2.set_xlabel("ms from the sample's timestamp (black: budget)")
    ax2.set_title("end-to-end latency by stage")
    ax2.legend(fontsize=8)
    fig.suptitle(f"kfsitl profile: {prof['scenario']}, {prof['filter']}, seed {prof['seed']}, "
                 f"{prof['duration_s']:.0f} s, budgets {'kept' if prof['budgets_ok'] else 'BROKEN'}")
    fig.tight_layout()
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)


def cmd_profile(args, usage_error, prepare_out) -> int:
    """Run the profile; ``usage_error`` is the CLI's exit-2 exception type, ``prepare_out`` its out-dir check.
    SIGINT / SIGTERM stop the run at the next tick: the profile covers that part (exit 130 / 143)."""
    from tools.interrupt import StopOnSignal

    with StopOnSignal() as ctrl_c:
        return _cmd_profile(args, usage_error, prepare_out, ctrl_c)


def _cmd_profile(args, usage_error, prepare_out, ctrl_c) -> int:
    from firmware_sim.budgets import BudgetError, load_budgets
    from firmware_sim.firmware import task_names
    from hil.run import RunConfig, run
    from hil.scenario import ScenarioError, load_scenario, resolve_seed

    try:
        budgets = load_budgets(args.budget)
        budgets.check_task_names(task_names(zenoh=False))     # before the out dir and the compile
    except BudgetError as e:
        raise usage_error(str(e)) from None
    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as e:
        raise usage_error(str(e)) from None
    seed, seed_source = resolve_seed(sc, args.seed)
    out = prepare_out(Path(args.out) if args.out else Path("runs") / f"profile-{sc['name']}-{args.filter}-{seed}")
    duration_s = float(args.duration if args.duration is not None else sc["duration_s"])
    cfg = RunConfig(scenario=sc, filter=args.filter, seed=seed, duration_s=duration_s, out_dir=None,
                    mavlink_out=None, quiet=True, target_scale=args.target_scale, budgets=budgets,
                    stop=ctrl_c.requested)
    print(f"kfsitl profile: scenario {sc['name']}, {duration_s:g} s, filter {args.filter}, seed {seed} "
          f"({seed_source}), sensor profile {sc['sensor_profile']}, target scale {args.target_scale:g}, "
          f"budgets {budgets.source}", flush=True)
    from tools.compile_notice import warm_kernels
    warm_kernels(args.filter, cfg.dtype)        # first-use compile: visible, outside the profiled run
    try:
        res = run(cfg)
    except BudgetError as e:
        raise usage_error(str(e)) from None
    prof = build_profile(res, budgets, seed_source)
    prof["interrupted"] = res.stopped_early
    prof["sim_time_reached_s"] = res.duration_s
    from tools.report import _clean

    write_text(out / "profile.json", json.dumps(_clean(prof), indent=2, allow_nan=False) + "\n")
    write_png(out / "profile.png", res, prof)
    print_table(prof)
    print(f"  outputs in {out}/ ({', '.join(PROFILE_FILES)})")
    if ctrl_c.stopped:
        print(f"kfsitl: interrupted ({ctrl_c.signame}): {res.duration_s:.1f} s simulated; the profile covers that "
              f"part", file=sys.stderr)
        return ctrl_c.exit_code
    if prof["broken"]:
        for line in prof["broken"]:
            print(f"kfsitl profile: budget broken: {line}")
        return EXIT_BROKEN
    print("  all budgets kept")
    return 0
