"""One campaign task on a Dask worker: the plant once, then every filter on the recorded sensor stream.

``run_task(task)`` runs the task's first (filter, dtype) as a full SITL run (plant → sensors → links →
firmware) with ``record_sensors`` into a temporary file, then replays that stream into each other
(filter, dtype) (hil/sensor_stream.py): every filter sees exactly the same flight, bit for bit, and the
plant is paid once. If a run fails before a stream exists, the next run records it. A run that raises is
returned with its error (one line, and the traceback); the others still run.

Each run gives one result: ``row`` (flat: the run's identity, ``ok``, ``error``, host ``wall_s`` and
``cpu_s`` (process CPU time of this worker process during the run), then report.json
(tools/report.build_report) flattened with dotted names, e.g. ``attitude_rmse_deg.roll``,
``nees.9dof.mean``), and ``series``: the arrays the campaign's figures need (10 Hz rows of attitude
(deg) and NED position (m) error with the filter's 1-σ, and the per-epoch NEES per subset).
Runs use no telemetry socket, no zenoh and the plant inline, so one worker uses one core.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

# report.json fields measured on the host (not results): excluded from the determinism checks
HOST_TIME_PREFIXES = ("timing_us.", "frame.", "layers_s.", "latency_ms.", "realtime_factor", "startup_s",
                      "loop_wall_s", "plant.worker_step_s", "links.zenoh.", "wall_s", "cpu_s")
IDENTITY = ("scenario", "filter", "seed", "dtype", "overrides")
_DROP = set(IDENTITY) | {"source.file", "seed_source"}
SERIES_EVERY = 10          # keep every 10th 10 ms row: 10 Hz error series


def is_host_time(column: str) -> bool:
    return column.startswith(HOST_TIME_PREFIXES)


def flatten(d: dict, prefix: str = "") -> dict:
    """Nested dicts → ``{"a.b.c": scalar}``; lists become JSON text (one column each)."""
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
        elif isinstance(v, (list, tuple)):
            out[name] = json.dumps(v)
        elif isinstance(v, float) and not math.isfinite(v):
            out[name] = None
        else:
            out[name] = v
    return out


def _series(res, conv_s: float) -> dict:
    """The figures' arrays of one run (float64; NaN before alignment)."""
    from tools.report import wrap_deg

    sl = slice(0, None, SERIES_EVERY)
    tr, es = res.truth, res.estimate
    valid = res.valid[sl]
    att = wrap_deg(es["euler_deg"][sl] - tr["euler_deg"][sl])
    pos = es["p"][sl] - tr["p"][sl]
    out = {"t_s": res.t_us[sl] * 1e-6, "att_err_deg": att, "pos_err_m": pos,
           "sig_att_deg": es["sigma_euler_deg"][sl], "sig_pos_m": es["sigma_p"][sl]}
    for k in ("att_err_deg", "pos_err_m", "sig_att_deg", "sig_pos_m"):
        a = np.array(out[k], np.float64)
        a[~valid] = np.nan
        out[k] = a
    log = (res.raw or {}).get("state_log")
    if log is not None and log["t_us"].size:
        from estimator.smoothing.consistency import subset_indices
        from tools.nees import nees_per_epoch

        n = nees_per_epoch(log, res.raw["error_truth"])
        out["nees_t_s"] = n["t_us"] * 1e-6
        for name, v in n.items():
            if name != "t_us":
                out[f"nees_{name}"] = np.asarray(v, np.float64)
                out[f"nees_dof_{name}"] = np.array(subset_indices(log["layout"], name).size)
    return out


def _config(task, filt: str, dtype: str, record: Path | None, stream):
    from hil.run import RunConfig

    extra = {"firmware_overrides": dict(task.overrides)} if task.overrides else {}
    return RunConfig(scenario=task.scenario.scenario, filter=filt, dtype=dtype, seed=task.seed,
                     duration_s=task.duration_s if stream is None else stream.duration_s, out_dir=None,
                     mavlink_out=None, quiet=True, plant="inline", record_sensors=record, sensors=stream, **extra)


def _one_run(task, filt: str, dtype: str, record: Path | None, stream) -> tuple[dict, dict]:
    from hil.run import run
    from tools.report import _clean, build_report

    res = run(_config(task, filt, dtype, record, stream))
    rep = _clean(build_report(res, seed_source="campaign"))
    conv = float(rep["convergence_s"])
    return {k: v for k, v in flatten(rep).items() if k not in _DROP}, _series(res, conv)


def _identity(task, filt: str, dtype: str, key: str) -> dict:
    from tools.campaign_spec import override_label

    return {"scenario": task.scenario.name, "filter": filt, "seed": int(task.seed), "dtype": dtype,
            "overrides": override_label(task.overrides), "overrides_json": json.dumps(task.overrides, sort_keys=True),
            "key": key}


def run_task(task) -> list[dict]:
    """``[{"row": {...}, "series": {...} | None}, ...]``, one per (filter, dtype, key) of ``task.runs``."""
    from hil.sensor_stream import load_stream
    from tools.compile_notice import warm_kernels

    out = []
    stream = None
    with tempfile.TemporaryDirectory(prefix="kfsitl-campaign-") as tmp:
        path = Path(tmp) / "sensors.npz"
        for filt, dtype, key in task.runs:
            row = _identity(task, filt, dtype, key)
            warm_kernels(filt, dtype, quiet=True)          # a compile on a cold worker is not the run's cost
            wall0, cpu0 = time.perf_counter(), time.process_time()
            series = None
            try:
                metrics, series = _one_run(task, filt, dtype, path if stream is None else None, stream)
                if stream is None:
                    stream = load_stream(path)
                row.update(ok=True, error=None, error_traceback=None, plant_shared=stream is not None and
                           metrics.get("source.kind") == "sensor_stream")
                row.update(metrics)
            except Exception as e:          # a failing run is a result; the task goes on
                first = (str(e).splitlines() or [""])[0]
                row.update(ok=False, error=f"{type(e).__name__}: {first}".rstrip(": "),
                           error_traceback=traceback.format_exc(limit=8), plant_shared=False)
            row.update(wall_s=time.perf_counter() - wall0, cpu_s=time.process_time() - cpu0)
            out.append({"row": row, "series": series})
    return out
