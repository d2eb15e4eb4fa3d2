"""``kfsitl bench innovations``: what the innovation log costs the 1 kHz loop.

Three figures:

* **End to end**: the default scenario with the log on and off (``RunConfig.innovation_log``, i.e.
  ``FirmwareConfig.innovation_log``: off, the estimator task never drains the attempt ring and writes no
  innovations.csv), in this process, in pairs whose order alternates (on/off, off/on, ...) so that a
  host loaded by other work shifts both sides alike; the real-time factor is on process CPU time
  (``time.process_time`` over the loop; the plant runs inline, so its CPU time counts on both sides).
  The figures are the median over the pairs of RTF(on) / RTF(off), and best against best (the least
  disturbed run of each side, max RTF(on) / max RTF(off)); the issue's bound is ≥ 0.95. On a shared
  host single pairs scatter by ±20 % or more, so neither resolves a cost below several percent.
* **Interleaved estimator task**: two ``EstimatorTask``s (log on, log off) fed the same synthetic
  static-vehicle stream at the firmware's rates (IMU 1 kHz, mag and baro 50 Hz, GNSS 5 Hz, small
  deterministic noise), alternately 100 ms at a time (the order swapped each block), each block timed
  on process CPU time: drift in the host load hits both sides within milliseconds. CPU(on) / CPU(off)
  of the estimator task alone, the part the log touches: in the whole loop (plant, links, telemetry)
  the same extra work is a smaller share.
* **Accounted**: the log's own work per simulated second, from its parts timed alone (each a median
  of repeats, CPU time): the per-IMU-sample drain test and per-push budget step in the estimator task,
  the kernels' per-attempt copy into the ring (``attempt_capture``, which runs on both sides of the
  end-to-end pairs), and the batched drains (512 records copied out of the ring and kept), at the
  run's measured attempt rate; as a share of the loop's CPU time per simulated second (1 / RTF(off)).
  This is the figure to hold against the bound; the CSV is written after the loop.

JSON: ``{"cases": [{"filter", "duration_s", "pairs": [[rtf_on, rtf_off], ...], "ratio_median",
"ratio_best", "cost_pct", "rows", "rows_off", "attempts_per_s", "parts_ns": {...}, "accounted_us_per_s",
"accounted_pct", "task_cpu_ratio", "task_rows"}]}`` (``rows_off`` is 0: the off runs write no log).
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

BOUND_RATIO = 0.95
IMU_HZ = 1000


def _rtf(filter_name: str, on: bool, duration_s: float, scenario: dict) -> tuple[float, int]:
    """(real-time factor on CPU time, innovation rows) of one run."""
    from hil.run import RunConfig, run

    with tempfile.TemporaryDirectory(prefix="kfsitl-bench-innov-") as d:
        res = run(RunConfig(scenario=scenario, filter=filter_name, duration_s=duration_s, out_dir=Path(d),
                            mavlink_out=None, quiet=True, plant="inline", innovation_log=on))
        f = Path(d) / "innovations.csv"
        rows = sum(1 for _ in f.open()) - 1 if f.exists() else 0
    return res.duration_s / res.loop_cpu_s, rows


def _median_ns(fn, number: int, repeat: int = 7) -> float:
    return statistics.median(timeit.repeat(fn, number=number, repeat=repeat, timer=time.process_time)) / number * 1e9


def parts_ns() -> dict[str, float]:
    """CPU ns of each part of the log's work (module docstring)."""
    from estimator.core.attempts import AH_LEN, AH_READ, AH_WRITE, ATTEMPT_RING_LEN, AttemptRing, bench_capture
    from estimator.core.status import attempt_dtype, new_status
    from firmware_sim.innovation_log import InnovationLog

    att = np.zeros(ATTEMPT_RING_LEN, attempt_dtype(np.float64))
    ah = np.zeros(AH_LEN, np.int64)
    st = new_status(np.float64)
    bench_capture(att, ah, st, 10)               # compile
    n = 200_000
    capture = _median_ns(lambda: bench_capture(att, ah, st, n), 1) / n

    class _Task:                                 # the estimator task's two new statements, as it runs them
        fusions, _drain_at = 0, 512

    task = _Task()
    check = _median_ns(lambda: task.fusions >= task._drain_at, 200_000)

    def step():
        task._drain_at -= 1
    push = _median_ns(step, 200_000)
    ring, log = AttemptRing(np.float64), InnovationLog(np.float64, ATTEMPT_RING_LEN)
    half = ATTEMPT_RING_LEN // 2

    def drain():
        ring.ah[AH_WRITE] = ring.ah[AH_READ] + half
        log.take(ring.drain(log.buffer))
        log._chunks.clear()                      # keep the bench's memory flat (a run keeps them)
    return {"imu_check": check, "push_step": push, "kernel_capture": capture, "drain_half_ring": _median_ns(drain, 200)}


def accounted(parts: dict, attempts_per_s: float, rtf_off: float) -> tuple[float, float]:
    """(µs of log work per simulated second, its % of the loop's CPU time per simulated second)."""
    from estimator.core.attempts import ATTEMPT_RING_LEN

    pushes_per_s = attempts_per_s                # every fusion attempt was a queued measurement (or a window)
    drains_per_s = (attempts_per_s + pushes_per_s) / (ATTEMPT_RING_LEN // 2)     # the drain bound counts both
    ns = (IMU_HZ * parts["imu_check"] + pushes_per_s * parts["push_step"] + attempts_per_s * parts["kernel_capture"]
          + drains_per_s * parts["drain_half_ring"])
    return ns * 1e-3, 100.0 * ns / (1e9 / rtf_off)


class _Sample:
    """A sensor sample as the estimator task reads it (links.messages fields)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _stream(seconds: float, seed: int = 1) -> list[tuple]:
    """A static, level vehicle's samples in time order: (tick index, method name, sample)."""
    from estimator.eskf.filter import EskfConfig

    rng = np.random.default_rng(seed)
    mag = np.asarray(EskfConfig().mag_ned_gauss, float)
    g = np.array([0.0, 0.0, -9.80665])
    out = []
    for k in range(int(seconds * IMU_HZ)):
        t = (k + 1) * 1000
        out.append((k, "on_imu", _Sample(t_us=t, gyro_b_rps=rng.normal(0.0, 1e-3, 3),
                                         accel_b_mps2=g + rng.normal(0.0, 2e-2, 3), stamped=True)))
        if k % 20 == 0:
            out.append((k, "on_mag", _Sample(t_us=t, m_b_gauss=mag + rng.normal(0.0, 2e-3, 3))))
            out.append((k, "on_baro", (t, 100.0 + rng.normal(0.0, 0.1))))
        if k % 200 == 100:
            out.append((k, "on_gnss", _Sample(t_us=t - 50_000, p_ned_m=rng.normal(0.0, 0.3, 3),
                                              v_ned_mps=rng.normal(0.0, 0.05, 3), h_acc_m=0.5, v_acc_m=0.8,
                                              s_acc_mps=0.1)))
    return out


def estimator_interleaved(filter_name: str, seconds: float, block_ticks: int = 100) -> tuple[float, int]:
    """(CPU(on) / CPU(off) of the estimator task, rows the on side logged): see the module docstring."""
    from estimator.eskf.filter import EskfConfig
    from firmware_sim.estimator_task import EstimatorTask

    cfg = EskfConfig()
    tasks = {on: EstimatorTask(filter_name, np.float64, cfg, innovation_log=on) for on in (True, False)}
    for t in tasks.values():
        t.warmup()
    stream = _stream(seconds)
    blocks: list[list[tuple]] = [[] for _ in range(stream[-1][0] // block_ticks + 1)]
    for k, meth, smp in stream:
        blocks[k // block_ticks].append((meth, smp))
    cpu = {True: 0.0, False: 0.0}
    for j, block in enumerate(blocks):
        for on in ((True, False) if j % 2 == 0 else (False, True)):
            task = tasks[on]
            calls = [(getattr(task, m), smp) for m, smp in block]
            t0 = time.process_time()
            for fn, smp in calls:
                if type(smp) is tuple:
                    fn(*smp)
                else:
                    fn(smp)
            cpu[on] += time.process_time() - t0
    tasks[True].drain_attempts()
    return cpu[True] / cpu[False], tasks[True].innovations.rows


def run_bench_innovations(json_path: str | None, quick: bool = False, filters=("eskf",),
                          duration_s: float | None = None, n_pairs: int | None = None) -> int:
    """The bench (module docstring); ``duration_s`` / ``n_pairs`` override the run length and pair count
    (default 30 s × 8, ``quick`` 10 s × 4)."""
    from hil.scenario import load_scenario
    from tools.compile_notice import warm_kernels

    d0, p0 = (10.0, 4) if quick else (30.0, 8)
    duration_s, n_pairs = duration_s or d0, n_pairs or p0
    sc = load_scenario("cruise")
    parts = parts_ns()
    cases = []
    for name in filters:
        warm_kernels(name, "float64", quiet=True)
        _rtf(name, True, 2.0, sc)                 # first run: imports, plant and writer warm-up
        pairs, rows, rows_off = [], 0, 0
        for k in range(n_pairs):
            first_on = k % 2 == 0                 # alternate the order: a trend in the host load cancels
            a, ra = _rtf(name, first_on, duration_s, sc)
            b, rb = _rtf(name, not first_on, duration_s, sc)
            (on, rows), (off, rows_off) = ((a, ra), (b, rb)) if first_on else ((b, rb), (a, ra))
            pairs.append([on, off])
        ratio = statistics.median(a / b for a, b in pairs)
        best = max(a for a, _ in pairs) / max(b for _, b in pairs)
        rtf_off = statistics.median(b for _, b in pairs)
        us_per_s, pct = accounted(parts, rows / duration_s, rtf_off)
        task_ratio, task_rows = estimator_interleaved(name, 3 * duration_s)
        c = {"filter": name, "duration_s": duration_s, "pairs": pairs, "ratio_median": ratio, "ratio_best": best,
             "cost_pct": 100.0 * (1.0 - ratio), "rows": rows, "rows_off": rows_off,
             "attempts_per_s": rows / duration_s, "parts_ns": parts, "accounted_us_per_s": us_per_s,
             "accounted_pct": pct, "task_cpu_ratio": task_ratio, "task_rows": task_rows}
        cases.append(c)
        print(f"{name:6s} {duration_s:4.0f} s × {n_pairs} pairs: RTF(on)/RTF(off) median {ratio:.3f}, best/best "
              f"{best:.3f} (bound {BOUND_RATIO}); pairs " + ", ".join(f"{a:.1f}/{b:.1f}" for a, b in pairs), flush=True)
        print(f"       accounted: {us_per_s:.1f} µs of log work per simulated second at {rows / duration_s:.0f} "
              f"attempts/s = {pct:.3f} % of the loop (RTF {rtf_off:.1f}); parts (ns): "
              + ", ".join(f"{k} {v:.0f}" for k, v in parts.items()), flush=True)
        print(f"       estimator task interleaved, {3 * duration_s:.0f} s of samples: CPU(on)/CPU(off) "
              f"{task_ratio:.4f} ({task_rows} rows)", flush=True)
    if json_path:
        Path(json_path).write_text(json.dumps({"cases": cases}, indent=2) + "\n")
    return 0
