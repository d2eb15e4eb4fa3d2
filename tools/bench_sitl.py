"""``kfsitl bench sitl``: real-time factor of whole SITL runs, with a per-layer breakdown.

Each case is a real ``kfsitl run`` in this process, with the CLI's own defaults (so the figure is
what a user gets): the default scenario and mapping (IMU direct at 1 kHz; GNSS, magnetometer and
baro over DroneCAN; MAVLink telemetry to udpout:127.0.0.1:14550; zenoh state out), and ``hil``
(every sensor over MAVLink HIL_SENSOR at 1 kHz and HIL_GPS). Kernels are compiled before the
timed loop (the run's own warm-up), and the real-time factor counts the loop only.

JSON: ``{"cases": [{"name", "scenario", "duration_s", "realtime_factor", "realtime_factor_cpu", "loop_wall_s",
"layers_s", "layers_pct"}]}``; ``layers_pct`` is each layer's share of the loop's host time, and
``realtime_factor_cpu`` counts the process's CPU time instead of wall time (on a shared host it
leaves out the time spent waiting for a core, which is not the bench's cost).
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
from pathlib import Path

from links.atomic_file import write_text as atomic_text
from tools.cli_common import EXIT_INTERRUPTED, EXIT_TERMINATED
from tools.interrupt import SignalAbort
from tools.run_cli import run_command

CASES = (("default", []), ("hil", ["--links", "hil"]))


def _one(name: str, extra: list[str], duration_s: float, scenario: str) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"kfsitl-bench-{name}-") as d:
        with contextlib.redirect_stdout(io.StringIO()):     # the run's own summary is not the bench's output
            rc = run_command(["--scenario", scenario, "--duration", f"{duration_s:g}", "--out", d, "--quiet",
                              *extra])
        if rc in (EXIT_INTERRUPTED, EXIT_TERMINATED):   # a signal ended the run early: not the bench's figures
            raise SignalAbort(rc - 128)
        if rc != 0:
            raise RuntimeError(f"bench sitl case {name}: kfsitl run exited {rc}")
        rep = json.loads((Path(d) / "report.json").read_text())
    wall = rep["loop_wall_s"]
    layers = rep.get("layers_s") or {}
    return {"name": name, "scenario": rep["scenario"], "duration_s": rep["duration_s"],
            "realtime_factor": rep["realtime_factor"], "realtime_factor_cpu": rep.get("realtime_factor_cpu"),
            "loop_wall_s": wall, "layers_s": layers,
            "layers_pct": {k: 100.0 * v / wall for k, v in layers.items()} if wall else {}}


def run_bench_sitl(json_path: str | None, quick: bool = False, scenario: str = "cruise") -> int:
    from tools.progress import ProgressBar, bar_enabled

    duration_s = 10.0 if quick else 60.0
    cases = []
    with ProgressBar("bench sitl", len(CASES), enabled=bar_enabled(False), unit="runs") as bar:
        bar.update(0, sim_s=0.0)
        for name, extra in CASES:
            c = _one(name, extra, duration_s, scenario)
            cases.append(c)
            bar.update(len(cases), sim_s=len(cases) * duration_s)
            _print_case(name, c)
    if json_path:
        atomic_text(json_path, json.dumps({"cases": cases}, indent=2) + "\n")
    return 0


def _print_case(name: str, c: dict) -> None:
    top = sorted(c["layers_pct"].items(), key=lambda kv: -kv[1])[:6]
    print(f"{name:8s} {c['duration_s']:5.0f} s simulated in {c['loop_wall_s']:6.2f} s: "
          f"real-time factor {c['realtime_factor']:6.1f}× (on CPU time {c['realtime_factor_cpu']:6.1f}×)   "
          + ", ".join(f"{k} {v:.0f}%" for k, v in top), flush=True)
