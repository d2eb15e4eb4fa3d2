"""``kfsitl soak``: a long lockstep SITL flight, sampled once per simulated second, with pass/fail verdicts (issue 17).

The run is the default lockstep SITL (plant → sensors → DroneCAN/direct links → firmware) of ``--scenario``
(default ``soak``: an hour round a box, hil/scenarios/soak.toml) for ``--minutes`` simulated minutes, without
outputs (no out dir, no telemetry socket, no NEES log). ``hil.run.RunConfig.observe`` is called after each
plant block (1000 ticks = 1 s of flight); :class:`Sampler` reads, through the public interfaces only:

- the filter (``estimator.api.NavFilter``): the published snapshot, ``x``, the native ``covariance`` P and the
  current-time ``q_nb``: finiteness, ‖P − Pᵀ‖∞ / ‖P‖∞, the minimum eigenvalue of (P + Pᵀ)/2
  (``numpy.linalg.eigvalsh``, in float64), |‖q‖ − 1|;
- the resident memory of this process, the firmware's (``VmRSS`` of /proc/self/status after glibc's
  ``malloc_trim``, see ``_trim_heap``; the plant steps in its own worker process by default, sampled as
  ``plant_rss``), and ``Firmware.record_bytes()``: the bytes of the
  per-event timing and latency records the report keeps by design (one int64 per task run and latency event);
- how many runs each scheduler task has had, so that its host durations (``RunResult.raw["task_ns"]``) can be
  cut into the first and last windows after the run.

Criteria (``check``; the limits are ``LIMITS``): no non-finite value in any sample after alignment; P symmetric
(relative asymmetry ≤ 1e-6) and positive definite (minimum eigenvalue > 0) at every sample; |‖q‖ − 1| ≤ 1e-6;
resident memory grows ≤ 5 MB after the settling time (60 s; a quarter of a soak shorter than 10 min), counted
net of the run's by-design records (the timing/latency arrays above and the recorder's 10 ms truth rows,
``RECORDER_ROW_BYTES`` each) as the difference of the medians of the first and last window (``mem_growth``),
with the raw growth reported too; each task's p99 host duration drifts ≤ 20 % between the first and the last
window (5 min; 20 % of a soak shorter than 25 min; ``p99_windows``), for the tasks with at least
``MIN_RUNS_PER_S`` runs per second (the 1 kHz ones: the 1, 10 and 50 Hz tasks are reported, not rated).
A soak of both dtypes runs each in its own interpreter, so that the second does not reuse the first's heap.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from links.atomic_file import write_text as atomic_text

LIMITS = {"asymmetry_rel": 1e-6, "min_eig": 0.0, "q_norm_err": 1e-6, "mem_growth_mb": 5.0, "p99_drift": 0.20}
MIN_RUNS_PER_S = 500     # a per-second p99 needs a few hundred runs: the 1 kHz tasks (drivers, estimator, telemetry)
# bytes of one 10 ms row of the recorder's zero-initialised (lazily paged) arrays, written as the flight goes:
# t_us int64, truth q (4), p (3), v (3) float64, valid bool (hil/recorder.py); the estimate rows are NaN-filled
# at allocation, so they are resident from the start
RECORDER_ROW_BYTES = 8 + 8 * (4 + 3 + 3) + 1
RECORDER_ROWS_PER_S = 100


def _rss_bytes(pid: int | str = "self") -> int | None:
    """VmRSS of a process in bytes (None: gone or unreadable)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _trim_heap() -> None:
    """Give the allocator's free pages back before a memory sample (glibc ``malloc_trim``; elsewhere nothing).

    The run's records are large growing buffers: each reallocation in the heap leaves the old block's pages
    resident until reused, about 0.6 × the records' own size on glibc with its dynamic mmap threshold. Trimming
    before each sample measures what live allocations hold, as ``gc.collect()`` before a heap count would.
    """
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)


_LIBC = None


def _child_pids() -> list[int]:
    """This process's children (the plant worker), from /proc/self/task/*/children."""
    out = []
    for task in Path("/proc/self/task").glob("*"):
        try:
            out += [int(p) for p in (task / "children").read_text().split()]
        except OSError:
            continue
    return out


@dataclass
class Sampler:
    """``RunConfig.observe``: one sample per simulated second (see the module docstring); series as lists."""

    t_s: list = field(default_factory=list)
    finite: list = field(default_factory=list)
    asymmetry_rel: list = field(default_factory=list)
    min_eig: list = field(default_factory=list)
    q_norm_err: list = field(default_factory=list)
    rss_bytes: list = field(default_factory=list)
    record_bytes: list = field(default_factory=list)
    plant_rss_bytes: list = field(default_factory=list)
    cpu_share: list = field(default_factory=list)      # this process's CPU time / wall time over the second
    load_1min: list = field(default_factory=list)      # the host's 1-minute load average
    task_runs: dict = field(default_factory=dict)     # task name -> runs so far, at each sample
    n_before_alignment: int = 0
    _next_tick: int = 1000
    _clocks: tuple = (0.0, 0.0)

    def __call__(self, fw, tick: int) -> None:
        if tick < self._next_tick:
            return
        self._next_tick = (tick // 1000 + 1) * 1000
        for t in fw.sched.tasks:
            self.task_runs.setdefault(t.name, []).append(len(t.durations_ns))
        self.t_s.append(tick / 1000.0)
        wall, cpu = time.perf_counter(), time.process_time()
        w0, c0 = self._clocks
        self.cpu_share.append((cpu - c0) / (wall - w0) if w0 and wall > w0 else None)
        self._clocks = (wall, cpu)
        self.load_1min.append(os.getloadavg()[0])
        _trim_heap()
        self.rss_bytes.append(_rss_bytes())
        self.record_bytes.append(fw.record_bytes() + (tick // 10) * RECORDER_ROW_BYTES)
        kids = _child_pids()
        self.plant_rss_bytes.append(sum(_rss_bytes(p) or 0 for p in kids) if kids else None)
        f = fw.filter
        if not f.initialised:
            self.n_before_alignment += 1
            self.finite.append(None)
            self.asymmetry_rel.append(None)
            self.min_eig.append(None)
            self.q_norm_err.append(None)
            return
        P = np.asarray(f.covariance, np.float64)
        q = np.asarray(f.q_nb, np.float64)
        snap = np.asarray(fw.snapshot(), np.float64)
        x = np.asarray(f.x, np.float64)
        ok = bool(np.isfinite(P).all() and np.isfinite(q).all() and np.isfinite(x).all() and _finite_snapshot(fw, snap))
        self.finite.append(ok)
        if not np.isfinite(P).all():
            self.asymmetry_rel.append(float("nan"))
            self.min_eig.append(float("nan"))
        else:
            norm = float(np.abs(P).sum(axis=1).max()) or 1.0
            self.asymmetry_rel.append(float(np.abs(P - P.T).sum(axis=1).max()) / norm)
            self.min_eig.append(float(np.linalg.eigvalsh(0.5 * (P + P.T))[0]))
        self.q_norm_err.append(abs(float(np.linalg.norm(q)) - 1.0))


def _finite_snapshot(fw, snap: np.ndarray) -> bool:
    """The published snapshot's estimated parts are finite (an attitude-only filter publishes v, p as NaN)."""
    from firmware_sim.firmware import SNAP

    keys = ("q", "v", "p", "sig_e", "sig_p") if fw.filter.estimates_position else ("q", "sig_e")
    return all(np.isfinite(snap[SNAP[k]]).all() for k in keys)


def windows_s(duration_s: float) -> tuple[float, float]:
    """(settling time for the memory criterion, length of the first/last p99 windows), both in s."""
    settle = 60.0 if duration_s >= 600.0 else duration_s / 4.0
    window = 300.0 if duration_s >= 1500.0 else 0.2 * duration_s
    return settle, window


def p99_windows(task_ns: dict, samples: Sampler, window_s: float) -> dict:
    """{task: figures} of the first and last window of ``window_s`` seconds of flight.

    ``first_us`` / ``last_us``: the p99 host duration (µs) of all the window's runs together (the criterion);
    ``median_first_us`` / ``median_last_us``: the median over the window's seconds of each second's p99, which
    a few seconds of load from the host's other processes do not move (but which flips with the count of a
    task's rare heavy runs in a second: the drivers' GNSS fixes, the telemetry's 10 Hz messages);
    ``runs_first`` / ``runs_last``: how many runs each window has.
    """
    t = np.asarray(samples.t_s)
    out = {}
    for name, runs in samples.task_runs.items():
        edges = np.concatenate([[0], np.asarray(runs, np.int64)])   # runs done before each second, then at its end
        d_us = np.asarray(task_ns[name], np.int64) / 1000.0
        first = np.flatnonzero(t <= window_s)
        last = np.flatnonzero(t > t[-1] - window_s)
        fig = {}
        for key, sec in (("first", first), ("last", last)):
            per_s = [np.percentile(d_us[edges[k]:edges[k + 1]], 99) for k in sec if edges[k + 1] > edges[k]]
            pooled = d_us[edges[sec[0]]:edges[sec[-1] + 1]] if sec.size else d_us[:0]
            fig[f"{key}_us"] = float(np.percentile(pooled, 99)) if pooled.size else None
            fig[f"median_{key}_us"] = float(np.median(per_s)) if per_s else None
            fig[f"runs_{key}"] = int(pooled.size)
            fig[f"seconds_{key}"] = int(sec.size)
        out[name] = fig
    return out


def p99_per_second(task_ns: dict, samples: Sampler) -> dict:
    """{task: [p99 µs of each simulated second]} for the tasks with ``MIN_RUNS_PER_S`` runs a second (JSON series)."""
    out = {}
    for name, runs in samples.task_runs.items():
        edges = np.concatenate([[0], np.asarray(runs, np.int64)])
        if edges[-1] < MIN_RUNS_PER_S * len(runs):
            continue
        d_us = np.asarray(task_ns[name], np.int64) / 1000.0
        out[name] = [round(float(np.percentile(d_us[a:b], 99)), 2) if b > a else None
                     for a, b in zip(edges[:-1], edges[1:], strict=True)]
    return out


def mem_growth(t_s, rss_bytes, record_bytes, settle_s: float, window_s: float) -> dict:
    """Resident-memory growth after ``settle_s``, in MB: raw, and net of the run's records (``record_bytes``).

    The growth is the median over the last ``window_s`` seconds minus the median over the ``window_s`` seconds
    from ``settle_s`` on: reallocating the records (tens of MB each by the end of an hour) moves the RSS by a
    few MB for a moment, up and down, which a leak does not; ``net_peak_mb`` is the largest excursion.
    """
    t = np.asarray(t_s, float)
    rss = np.asarray([np.nan if v is None else v for v in rss_bytes], float)
    rec = np.asarray(record_bytes, float)
    k = min(int(np.searchsorted(t, settle_s, side="left")), t.size - 1)
    first = (t >= t[k]) & (t <= t[k] + window_s)
    last = t > t[-1] - window_s
    net = rss - rec

    def growth(x):
        return float(np.nanmedian(x[last]) - np.nanmedian(x[first])) / 1e6

    return {"settle_s": float(t[k]), "window_s": float(window_s), "raw_mb": growth(rss), "net_mb": growth(net),
            "records_mb": growth(rec), "net_peak_mb": float(np.nanmax(net[k:]) - net[k]) / 1e6,
            "rss_start_mb": float(rss[k]) / 1e6, "rss_end_mb": float(rss[-1]) / 1e6}


def check(finite, asymmetry_rel, min_eig, q_norm_err, memory: dict, p99: dict, limits: dict = LIMITS) -> list:
    """The verdicts: [(criterion, passed, figure text)]. Series hold None for samples before alignment."""
    def aligned(xs):
        return np.asarray([x for x in xs if x is not None], float)

    fin = [x for x in finite if x is not None]
    asym, eig, qerr = aligned(asymmetry_rel), aligned(min_eig), aligned(q_norm_err)
    out = []
    n_bad = sum(1 for x in fin if not x)
    out.append(("no NaN", bool(fin) and n_bad == 0, f"{len(fin) - n_bad}/{len(fin)} samples finite (state, P, q)"))
    worst = float(np.max(asym)) if asym.size and np.isfinite(asym).all() else float("nan")
    out.append(("P symmetric", bool(worst <= limits["asymmetry_rel"]),
                f"max ‖P − Pᵀ‖∞/‖P‖∞ = {worst:.3g} (limit {limits['asymmetry_rel']:g})"))
    low = float(np.min(eig)) if eig.size and np.isfinite(eig).all() else float("nan")
    out.append(("P positive definite", bool(low > limits["min_eig"]), f"min eigenvalue {low:.3g} (limit > 0)"))
    qw = float(np.max(qerr)) if qerr.size and np.isfinite(qerr).all() else float("nan")
    out.append(("quaternion norm", bool(qw <= limits["q_norm_err"]),
                f"max |‖q‖ − 1| = {qw:.3g} (limit {limits['q_norm_err']:g})"))
    out.append(("memory", bool(memory["net_mb"] <= limits["mem_growth_mb"]),
                f"RSS growth after {memory['settle_s']:g} s, net of the run's records: {memory['net_mb']:+.2f} MB "
                f"(limit {limits['mem_growth_mb']:g} MB; raw {memory['raw_mb']:+.2f} MB, records "
                f"{memory['records_mb']:+.2f} MB; medians of the first and last {memory['window_s']:g} s; "
                f"peak {memory['net_peak_mb']:+.2f} MB)"))
    rated = {k: v for k, v in p99.items() if v["first_us"] and v["last_us"]
             and min(v["runs_first"] / v["seconds_first"], v["runs_last"] / v["seconds_last"]) >= MIN_RUNS_PER_S}
    drift = {k: (v["last_us"] - v["first_us"]) / v["first_us"] for k, v in rated.items()}
    if drift:
        name = max(drift, key=lambda k: abs(drift[k]))
        text = (f"worst {name} {drift[name] * 100:+.1f} % (p99 {rated[name]['first_us']:.1f} → "
                f"{rated[name]['last_us']:.1f} µs; limit ±{limits['p99_drift'] * 100:g} %; "
                + ", ".join(f"{k} {v * 100:+.1f} %" for k, v in drift.items()) + ")")
        out.append(("task p99 drift", bool(abs(drift[name]) <= limits["p99_drift"]), text))
    else:
        out.append(("task p99 drift", False, f"no task has {MIN_RUNS_PER_S} runs per second in both windows"))
    return out


def _host_windows(samples: Sampler, window_s: float) -> dict:
    """The host's state in the first and last p99 window: this process's mean CPU share and the 1-min load."""
    t = np.asarray(samples.t_s)
    share = np.asarray([np.nan if v is None else v for v in samples.cpu_share], float)
    load = np.asarray(samples.load_1min, float)
    first, last = t <= window_s, t > t[-1] - window_s
    return {"cpu_share_first": float(np.nanmean(share[first])), "cpu_share_last": float(np.nanmean(share[last])),
            "load_first": float(load[first].mean()), "load_last": float(load[last].mean())}


def soak_one(sc: dict, dtype: str, minutes: float, seed: int, filter_name: str = "eskf") -> dict:
    """One soak run: the figures and verdicts of one dtype (a dict, JSON-ready)."""
    from hil.run import RunConfig, run

    duration_s = minutes * 60.0
    sampler = Sampler()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    res = run(RunConfig(scenario=sc, filter=filter_name, dtype=dtype, seed=seed, duration_s=duration_s,
                        out_dir=None, mavlink_out=None, quiet=True, consistency=False, observe=sampler))
    wall_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
    settle_s, window_s = windows_s(duration_s)
    memory = mem_growth(sampler.t_s, sampler.rss_bytes, sampler.record_bytes, settle_s, window_s)
    plant = [v for v in sampler.plant_rss_bytes if v is not None]
    p99 = p99_windows(res.raw["task_ns"], sampler, window_s)
    verdicts = check(sampler.finite, sampler.asymmetry_rel, sampler.min_eig, sampler.q_norm_err, memory, p99)
    aligned = [x for x in sampler.min_eig if x is not None]
    return {
        "dtype": dtype, "filter": filter_name, "scenario": sc["name"], "seed": seed,
        "simulated_s": res.duration_s, "wall_s": wall_s, "cpu_s": cpu_s, "loop_wall_s": res.loop_wall_s,
        "rtf": res.duration_s / res.loop_wall_s if res.loop_wall_s else None,
        "plant_mode": res.plant["mode"], "samples": len(sampler.t_s),
        "samples_before_alignment": sampler.n_before_alignment,
        "min_eig": min(aligned) if aligned else None,
        "max_asymmetry_rel": max((x for x in sampler.asymmetry_rel if x is not None), default=None),
        "max_q_norm_err": max((x for x in sampler.q_norm_err if x is not None), default=None),
        "memory": memory, "memory_process": "firmware (this process, /proc/self/status VmRSS)",
        "plant_rss_mb": {"first": plant[0] / 1e6, "last": plant[-1] / 1e6} if plant else None,
        "p99_window_s": window_s, "p99_us": p99, "host": _host_windows(sampler, window_s),
        "frame_overruns": res.frame["overruns"],
        "verdicts": [{"criterion": c, "pass": ok, "figure": text} for c, ok, text in verdicts],
        "series": {"t_s": sampler.t_s, "min_eig": sampler.min_eig, "asymmetry_rel": sampler.asymmetry_rel,
                   "q_norm_err": sampler.q_norm_err, "rss_bytes": sampler.rss_bytes,
                   "record_bytes": sampler.record_bytes, "plant_rss_bytes": sampler.plant_rss_bytes,
                   "p99_us": p99_per_second(res.raw["task_ns"], sampler), "cpu_share": sampler.cpu_share,
                   "load_1min": sampler.load_1min},
    }


def add_soak_parser(sub, filters: dict) -> None:
    """The ``soak`` subcommand and its flags."""
    s = sub.add_parser("soak", help="a long lockstep flight checked each simulated second (NaN, P, q, memory, p99)",
                       description="Fly the soak scenario in lockstep and check, once per simulated second: no NaN, "
                                   "P symmetric positive definite, |‖q‖ − 1| ≤ 1e-6, memory growth ≤ 5 MB after "
                                   "the first minute, task p99 drift ≤ 20 %% (first vs last 5 min). Exit 1 on a FAIL.")
    s.add_argument("--minutes", type=_minutes, default=60.0, metavar="M", help="simulated minutes (default: 60)")
    s.add_argument("--dtype", default="both", choices=["float32", "float64", "both"],
                   help="floating-point type of the filter kernels (default: both, one run each)")
    s.add_argument("--scenario", default="soak", metavar="NAME|FILE",
                   help="scenario (default: soak, an hour round a box); flown for --minutes whatever its duration")
    s.add_argument("--filter", default="eskf", choices=sorted(filters), help="estimator (default: eskf)")
    s.add_argument("--json", default=None, metavar="FILE", help="also write every figure and series as JSON")


def _minutes(s: str) -> float:
    import argparse

    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of minutes, got {s!r}") from None
    if not (1.0 <= v <= 600.0):
        raise argparse.ArgumentTypeError(f"must be between 1 and 600 minutes, got {s!r}")
    return v


def cmd_soak(args) -> int:
    """Run the soak per dtype, print one PASS/FAIL line per criterion; 0 all pass, 1 a FAIL."""
    from hil.scenario import ScenarioError, load_scenario, resolve_seed
    from tools.cli_common import UsageError, check_out_file

    check_out_file(args.json, "--json")
    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as e:
        raise UsageError(str(e)) from None
    seed, _ = resolve_seed(sc, None)
    dtypes = ("float32", "float64") if args.dtype == "both" else (args.dtype,)
    if sc["duration_s"] < args.minutes * 60.0:
        print(f"note: scenario {sc['name']} lasts {sc['duration_s']:g} s; flown on past its last manoeuvre "
              f"to {args.minutes * 60.0:g} s", file=sys.stderr)
    runs = []
    for dt in dtypes:
        r = soak_one(sc, dt, args.minutes, seed, args.filter) if len(dtypes) == 1 else \
            _soak_in_child(args, dt)          # one process per dtype: the second run must not reuse the first's heap
        runs.append(r)
        h = r["host"]
        print(f"soak {args.filter} {dt}: {r['simulated_s']:g} s simulated in {r['wall_s']:.0f} s wall "
              f"({r['cpu_s']:.0f} s CPU), {r['samples']} samples; host: CPU share {h['cpu_share_first']:.2f} → "
              f"{h['cpu_share_last']:.2f}, load {h['load_first']:.1f} → {h['load_last']:.1f} (first → last window)")
        for v in r["verdicts"]:
            print(f"  {'PASS' if v['pass'] else 'FAIL'}  {v['criterion']}: {v['figure']}")
        sys.stdout.flush()
    if args.json:
        atomic_text(args.json, json.dumps(_strict({"limits": LIMITS, "runs": runs}), indent=1,
                                          allow_nan=False) + "\n")
    return 0 if all(v["pass"] for r in runs for v in r["verdicts"]) else 1


def _strict(obj):
    """``obj`` with every non-finite float as None (strict JSON: a NaN figure is a null)."""
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _soak_in_child(args, dtype: str) -> dict:
    """One dtype's soak in a fresh interpreter (``kfsitl soak --dtype DTYPE --json TMP``); its figures."""
    with tempfile.TemporaryDirectory(prefix="kfsitl-soak-") as tmp:
        out = Path(tmp) / "soak.json"
        cmd = [sys.executable, "-m", "tools.cli", "soak", "--minutes", repr(args.minutes), "--dtype", dtype,
               "--scenario", args.scenario, "--filter", args.filter, "--json", str(out)]
        p = subprocess.run(cmd, stdout=subprocess.DEVNULL, check=False)
        if not out.exists():
            raise RuntimeError(f"the {dtype} soak exited with {p.returncode} and no figures")
        return json.loads(out.read_text())["runs"][0]

