"""``kfsitl replay LOG.ulg``: a real PX4 log through the firmware, scored against the log's own reference.

Flags, checks and the console summary; the work is in the ``replay`` package. Everything that can fail on
the user's input (the log, ``--params``, the window, the URL, the out dir) is checked before the out dir is
touched and raises UsageError (exit 2, one line). ``--filter all`` replays every filter into
``OUT/<filter>/`` and writes ``OUT/compare.md`` and ``OUT/report.html`` side by side.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from tools.cli_common import UsageError, positive_float


def _nonneg_float(s: str) -> float:
    import argparse

    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {s!r}") from None
    if not (v >= 0.0 and v < 1e7):
        raise argparse.ArgumentTypeError(f"must be >= 0, got {s!r}")
    return v


def add_replay_parser(sub, filters: dict) -> None:
    r = sub.add_parser("replay", help="replay a PX4 ULog through the firmware and compare with the onboard "
                                      "estimator / ground truth",
                       description="Replay a real PX4 flight log (ULog) through the firmware: every filter, scored "
                                   "against the log's ground truth, else EKF2, else attitude_estimator_q.")
    r.add_argument("log", metavar="LOG.ulg", help="the PX4 ULog file")
    r.add_argument("--filter", default="eskf", choices=sorted(filters) + ["all"],
                   help="estimator, or all (one compare.json per filter and compare.md) (default: eskf)")
    r.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    r.add_argument("--params", default=None, metavar="FILE",
                   help="NAME VALUE lines: the log's EKF2 parameters we map (e.g. EKF2_GPS_DELAY, ms) replace the "
                        "log's values; our EKF_* names set the firmware's parameters")
    r.add_argument("--from", dest="from_s", type=_nonneg_float, default=0.0, metavar="S",
                   help="start the replay S seconds after the first IMU sample (default: 0)")
    r.add_argument("--to", dest="to_s", type=positive_float, default=None, metavar="S",
                   help="end the replay S seconds after the first IMU sample (default: the end of the log)")
    r.add_argument("--convergence", type=_nonneg_float, default=5.0, metavar="S",
                   help="seconds from the first IMU sample before rows are scored (default: 5)")
    r.add_argument("--out", default=None, metavar="DIR", help="output directory (default: runs/replay-<log>-<filter>/)")
    r.add_argument("--mavlink-out", default="none", metavar="URL",
                   help="MAVLink telemetry destination, udpout:HOST:PORT, or 'none' (default: none; the tlog is "
                        "always written)")
    r.add_argument("--realtime", action="store_true", help="pace the replay on the wall clock (live ground station)")
    r.add_argument("--quiet", action="store_true", help="print nothing but errors")


def _load(args):
    from firmware_sim.mav_params import specs_for
    from replay.params_map import ParamsError, read_overrides
    from replay.ulog_reader import LogError, read_log

    try:
        log = read_log(args.log)
    except LogError as e:
        raise UsageError(str(e)) from None
    ekf2, ours = {}, {}
    if args.params is not None:
        names = [s.name for s in specs_for(args.filter if args.filter != "all" else "eskf")]
        try:
            ekf2, ours = read_overrides(args.params, names)
        except ParamsError as e:
            raise UsageError(str(e)) from None
    if args.to_s is not None and args.to_s <= args.from_s:
        raise UsageError(f"--to {args.to_s:g} must be after --from {args.from_s:g}")
    return log, ekf2, ours


def _summary(c: dict, out: Path) -> None:
    print(f"  {c['filter']:6s} vs {c['reference']}: roll {c['roll_rms_deg']:.3f}°  pitch {c['pitch_rms_deg']:.3f}°  "
          f"yaw {c['yaw_rms_deg']:.3f}° RMS over {c['samples']} rows; "
          f"{c['speed']['x_log_time']:.0f}× log time; {out}")
    for note in c["notes"]:
        print(f"         note: {note}")


def _one(log, flt: str, args, ekf2: dict, ours: dict, out: Path, url, stop) -> dict:
    from replay.outputs import REPLAY_FILES, write_replay
    from replay.run import ReplayInputError, ReplayOptions, replay
    from tools.cli_common import prepare_out
    from tools.compile_notice import warm_kernels
    from tools.outputs import clean_out_dir

    out = prepare_out(out)
    clean_out_dir(out, REPLAY_FILES)
    warm_kernels(flt, args.dtype, quiet=args.quiet)
    from tools.progress import ProgressBar, bar_enabled

    bar = ProgressBar(f"replaying {flt}", 0.0, enabled=bar_enabled(args.quiet))     # total: the window's
    opts = ReplayOptions(filter=flt, dtype=args.dtype, ekf2_overrides=ekf2, firmware_params=ours,
                         from_s=args.from_s, to_s=args.to_s, convergence_s=args.convergence, mavlink_out=url,
                         tlog_path=out / "telemetry.tlog", realtime=args.realtime, stop=stop,
                         progress=bar.on_block if bar.enabled else None)
    try:
        with bar:
            res = replay(log, opts)
    except ReplayInputError as e:
        raise UsageError(str(e)) from None
    write_replay(res, out)
    from tools.html_report import write_replay_report

    page = write_replay_report(out)     # report.html, from the folder's files alone (as `kfsitl report`)
    if not args.quiet:
        _summary(res.compare, out)
        print(f"         report: {page}")
    return res.compare


def cmd_replay(args) -> int:
    """``kfsitl replay``; SIGINT / SIGTERM stop the replay at the next tick (exit 130 / 143, tools/interrupt.py)."""
    from tools.interrupt import StopOnSignal

    with StopOnSignal() as ctrl_c:
        return _cmd_replay(args, ctrl_c)


def _cmd_replay(args, ctrl_c) -> int:
    from firmware_sim.estimator_task import FILTER_ALIASES, FILTERS
    from tools.run_cli import _mavlink_url

    url = _mavlink_url(args.mavlink_out)
    log, ekf2, ours = _load(args)
    stem = Path(args.log).stem
    filters = sorted(set(FILTERS) - set(FILTER_ALIASES)) if args.filter == "all" else [args.filter]
    out = Path(args.out) if args.out else Path("runs") / f"replay-{stem}-{args.filter}"
    if not args.quiet:
        print(f"kfsitl replay: {Path(args.log).name}, IMU {log.imu.source} at {log.imu.rate_hz():.0f} Hz, "
              f"{(log.imu.t_us[-1] - log.imu.t_us[0]) * 1e-6:.1f} s; reference "
              f"{'groundtruth' if 'groundtruth' in log.attitude else log.onboard_name}")
    t0 = time.time()
    compares = []
    for f in filters:           # after a signal, the filter being replayed is written and the rest skipped
        compares.append(_one(log, f, args, ekf2, ours, out / f if len(filters) > 1 else out, url, ctrl_c.requested))
        if ctrl_c.stopped:
            break
    if len(filters) > 1:
        from replay.outputs import TABLE_FILE, write_table

        text = write_table(compares, out / TABLE_FILE)
        from tools.html_report import write_replay_set_report

        page = write_replay_set_report(out)     # the filters side by side, from OUT's files (as `kfsitl report OUT`)
        if not args.quiet:
            sys.stdout.write(text)
            print(f"  report: {page}")
    if not args.quiet:
        print(f"  done in {time.time() - t0:.1f} s")
    if ctrl_c.stopped:
        c = compares[-1]
        print(f"kfsitl: interrupted ({ctrl_c.signame}): {c['filter']} replayed to {c['sim_time_reached_s']:.1f} s "
              f"of log time; the outputs cover that part", file=sys.stderr)
        return ctrl_c.exit_code
    return 0
