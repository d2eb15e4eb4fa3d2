"""``kfsitl bench replay``: how fast a real log replays through the firmware (issue 14 target: ≥ 50× log time).

Cases: the ESKF (and the MEKF) on the shared 69 s hand-moved AUAV-X2.1 log (248 Hz, no GNSS: the
constant-position aid runs) and on the 31 s SITL takeoff log (250 Hz, GNSS, baro, mag), telemetry off
(no socket, no tlog). Figure: log seconds per CPU second of the 1 kHz loop (``time.process_time``; start-up,
the log read and the scoring excluded), median of the repeats. Logs in ../shared/data/ulog/ (a case whose
log is absent is skipped and says so).
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

from links.atomic_file import write_text as atomic_text

ULOG = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "ulog"
CASES = (("eskf", "pyulog_sample_auavx21_2016.ulg"), ("eskf", "sitl_pyulog_px4_events_takeoff.ulg"),
         ("mekf", "pyulog_sample_auavx21_2016.ulg"))
TARGET_X = 50.0


def bench_replay(quick: bool = False, progress=None) -> list[dict]:
    """The cases; ``progress`` (a tools.progress.ProgressBar, optional) is updated after each timed replay."""
    from replay.run import ReplayOptions, replay
    from replay.ulog_reader import read_log

    out = []
    done, log_s = 0, 0.0
    for flt, name in CASES[:2] if quick else CASES:
        path = ULOG / name
        if not path.is_file():
            out.append({"case": f"{flt}:{name}", "skipped": f"log not present: {path}"})
            continue
        log = read_log(path)
        opts = ReplayOptions(filter=flt, to_s=15.0 if quick else None)
        xs, cpu = [], []
        for _ in range(1 if quick else 3):
            r = replay(log, opts)
            xs.append(r.log_s / r.cpu_s)
            cpu.append(r.cpu_s)
            done, log_s = done + 1, log_s + r.log_s
            if progress is not None:
                progress.update(done, sim_s=log_s)
        out.append({"case": f"{flt}:{name}", "log_s": float(r.log_s), "cpu_s": statistics.median(cpu),
                    "x_log_time": float(statistics.median(xs)), "imu_rate_hz": float(log.imu.rate_hz()),
                    "target_x": TARGET_X,
                    "ok": bool(statistics.median(xs) >= TARGET_X)})
    return out


def run_bench_replay(json_path: str | None, quick: bool = False) -> int:
    from tools.progress import ProgressBar, bar_enabled

    n = 2 if quick else 3 * len(CASES)
    with ProgressBar("bench replay", n, enabled=bar_enabled(False), unit="replays") as bar:
        bar.update(0, sim_s=0.0)
        cases = bench_replay(quick=quick, progress=bar)
    print(f"{'case':48s} {'log s':>7s} {'CPU s':>7s} {'× log time':>11s}  (target ≥ {TARGET_X:.0f}×, telemetry off)")
    for c in cases:
        if "skipped" in c:
            print(f"{c['case']:48s} skipped: {c['skipped']}")
            continue
        print(f"{c['case']:48s} {c['log_s']:7.1f} {c['cpu_s']:7.2f} {c['x_log_time']:10.1f}×"
              f"{'' if c['ok'] else '  below target'}")
    if json_path:
        atomic_text(json_path, json.dumps({"cases": cases}, indent=2) + "\n")
    return 0
