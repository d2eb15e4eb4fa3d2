"""``kfsitl bench innovations``: what the innovation log costs the 1 kHz loop.

Runs the default scenario with the log on and off (``RunConfig.innovation_log``, i.e.
``FirmwareConfig.innovation_log``: off, the estimator task never drains the attempt ring and writes no
innovations.csv), alternating on / off in this process so that a host loaded by other work shifts both
sides alike, and compares the real-time factor on process CPU time (``time.process_time`` over the
loop; the plant runs inline, so its CPU time counts on both sides). The figure is the median over the
pairs of RTF(on) / RTF(off); the issue's bound is ≥ 0.95 (the log costs ≤ 5 %).

What the switch leaves in on both sides: the kernels' per-attempt copy into the ring (a few tens of
ns per attempt, ~110 attempts per simulated second). ``kernel_capture_ns`` times that copy alone.

JSON: ``{"cases": [{"filter", "duration_s", "pairs": [[rtf_on, rtf_off], ...], "ratio_median",
"cost_pct", "rows", "rows_off", "kernel_capture_ns"}]}`` (``rows_off``: 0, the off runs write no log).
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

BOUND_RATIO = 0.95


def _rtf(filter_name: str, on: bool, duration_s: float, scenario: dict) -> tuple[float, int]:
    """(real-time factor on CPU time, innovation rows) of one run."""
    from hil.run import RunConfig, run

    with tempfile.TemporaryDirectory(prefix="kfsitl-bench-innov-") as d:
        res = run(RunConfig(scenario=scenario, filter=filter_name, duration_s=duration_s, out_dir=Path(d),
                            mavlink_out=None, quiet=True, plant="inline", innovation_log=on))
        f = Path(d) / "innovations.csv"
        rows = sum(1 for _ in f.open()) - 1 if f.exists() else 0
    return res.duration_s / res.loop_cpu_s, rows


def kernel_capture_ns(n: int = 200_000) -> float:
    """CPU ns of one ``attempt_capture`` (six records scanned, one copied) from compiled code."""
    from estimator.core.attempts import AH_LEN, ATTEMPT_RING_LEN, bench_capture
    from estimator.core.status import attempt_dtype, new_status

    att = np.zeros(ATTEMPT_RING_LEN, attempt_dtype(np.float64))
    ah = np.zeros(AH_LEN, np.int64)
    st = new_status(np.float64)
    bench_capture(att, ah, st, 10)               # compile
    t0 = time.process_time()
    bench_capture(att, ah, st, n)
    return (time.process_time() - t0) / n * 1e9


def run_bench_innovations(json_path: str | None, quick: bool = False, filters=("eskf",),
                          duration_s: float | None = None, n_pairs: int | None = None) -> int:
    """The bench (module docstring); ``duration_s`` / ``n_pairs`` override the run length and pair count
    (default 30 s × 5, ``quick`` 10 s × 3)."""
    from hil.scenario import load_scenario
    from tools.compile_notice import warm_kernels

    d0, p0 = (10.0, 3) if quick else (30.0, 5)
    duration_s, n_pairs = duration_s or d0, n_pairs or p0
    sc = load_scenario("cruise")
    cases = []
    for name in filters:
        warm_kernels(name, "float64", quiet=True)
        _rtf(name, True, 2.0, sc)                 # first run: imports, plant and writer warm-up
        pairs, rows, rows_off = [], 0, 0
        for _ in range(n_pairs):
            on, rows = _rtf(name, True, duration_s, sc)
            off, rows_off = _rtf(name, False, duration_s, sc)
            pairs.append([on, off])
        ratio = statistics.median(a / b for a, b in pairs)
        c = {"filter": name, "duration_s": duration_s, "pairs": pairs, "ratio_median": ratio,
             "cost_pct": 100.0 * (1.0 - ratio), "rows": rows, "rows_off": rows_off,
             "kernel_capture_ns": kernel_capture_ns()}
        cases.append(c)
        print(f"{name:6s} {duration_s:4.0f} s × {n_pairs} pairs: RTF(on)/RTF(off) median {ratio:.4f} "
              f"(cost {c['cost_pct']:+.2f} %, bound {100 * (1 - BOUND_RATIO):.0f} %), {rows} rows, "
              f"kernel capture {c['kernel_capture_ns']:.0f} ns/attempt; pairs "
              + ", ".join(f"{a:.1f}/{b:.1f}" for a, b in pairs), flush=True)
    if json_path:
        Path(json_path).write_text(json.dumps({"cases": cases}, indent=2) + "\n")
    return 0
