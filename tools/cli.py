"""The ``kfsitl`` command line: the parser and the dispatch to each subcommand.

The subcommands live in their own modules below this one (``run``: tools/run_cli.py; ``profile``:
tools/profile.py; ``report``: tools/report_cli.py; ``allan``: tools/allan_cli.py; ``bench``:
tools/bench*.py; the info commands: tools/info_cli.py); none of them imports tools/cli.py. Bad user
input (unknown scenario or filter, bad flag values, unwritable out dir, bad TOML) ends with exit code 2
and one clear ``kfsitl: error: ...`` line on stderr, never a traceback (tools/cli_common.py).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from tools.campaign_cli import add_campaign_parser, cmd_campaign
from tools.cli_common import (
    Parser,
    UsageError,
    check_out_file,
    guarded,
    positive_float,
    prepare_out,
    seed_arg,
)
from tools.replay_cli import add_replay_parser, cmd_replay
from tools.report_cli import add_report_parser, cmd_report
from tools.run_cli import add_run_parser, cmd_run


def _target_scale(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not (v > 0 and v <= 1e6):
        raise argparse.ArgumentTypeError(f"must be > 0 and <= 1e6, got {s!r}")
    return v


BENCH_TARGETS = {
    "kernels": ("our compiled filter kernels against FilterPy, a NumPy ESKF and ahrs",
                "Time the compiled kernels (ESKF predict and update, InEKF, MEKF; after warm-up) against FilterPy, "
                "a straightforward NumPy ESKF-15 and the ahrs package, in one process: µs per step, median of "
                "several repeats, one call from Python per step on both sides (as the 1 kHz scheduler calls a "
                "kernel), batched figures too, and the ratios."),
    "links": ("our DroneCAN, MAVLink and zenoh codecs against their reference libraries",
              "Time one encode + one decode per message (µs, median of repeats): DroneCAN RawIMU, "
              "MagneticFieldStrength2, StaticPressure and Fix2 against the dronecan package; MAVLink HIL_SENSOR "
              "and ATTITUDE against raw pymavlink; the zenoh STATE payload against a bare struct pack/unpack. "
              "Also the bytes on the wire per message. Same JSON shape as `bench kernels`."),
    "sim": ("the plant and all sensor models per 1 kHz tick against bare JSBSim",
            "Time, in µs of CPU time per simulated 1 ms tick, the plant (c172x in the run's 1000-tick blocks) "
            "alone and with the IMU, magnetometer, baro and GNSS models of the default profile, and the F450 "
            "with its controller, against JSBSim's bare FGFDMExec.run(). Same JSON shape as `bench kernels`."),
    "replay": ("how fast the ESKF replays the shared PX4 logs (x log time, telemetry off)",
               "Replay the shared PX4 logs (../shared/data/ulog/) through the firmware with the ESKF and the MEKF, "
               "telemetry off, and print log seconds per CPU second of the loop (target >= 50x)."),
    "sitl": ("the real-time factor of whole SITL runs, with a per-layer breakdown",
             "Run the default scenario as `kfsitl run` does, with the CLI's defaults (default link mapping, and "
             "--links hil), and print the real-time factor on wall and CPU time and each layer's share of the "
             "loop's host time (60 s runs; 10 s with --quick)."),
    "innovations": ("what the innovation log (innovations.csv) costs the real-time factor, log on vs off",
                    "Run the cruise scenario with the ESKF, the innovation log on and off in alternating order "
                    "in one process (30 s runs, 8 pairs; 10 s x 4 with --quick), and print the median ratio of "
                    "the real-time factors on CPU time, RTF(on) / RTF(off) (bound: >= 0.95), and the log's own "
                    "work per simulated second from its parts timed alone, as a share of the loop "
                    "(tools/bench_innovations.py)."),
    "campaign": ("campaign cost: five filters on a shared plant vs one ESKF run, 1 vs 2 workers",
                 "CPU seconds of five filters (eskf, eskf15, iekf, inekf, mekf) on one (scenario, seed) with the "
                 "plant run once, against one ESKF run and five full runs; wall time of a campaign on 1 and 2 "
                 "local workers (speedup), sim-seconds per wall-second and runs per hour (tools/bench_campaign.py)."),
}


def _add_profile(sub, filters: dict) -> None:
    pr = sub.add_parser("profile", help="time every task and latency stage of a run and check them against budgets",
                        description="Run a scenario (no telemetry socket) and report per-task host timing × target "
                                    "scale and end-to-end latency by stage. Exit 1 when a budget is broken.")
    pr.add_argument("--scenario", default="cruise", metavar="NAME|FILE", help="scenario (default: cruise)")
    pr.add_argument("--budget", default=None, metavar="FILE",
                    help="budget TOML; its sections replace the defaults' (firmware_sim/budgets.toml)")
    pr.add_argument("--target-scale", type=_target_scale, default=1.0, metavar="K",
                    help="emulated target: charge host time × K against budgets and the 1 ms frame (default: 1)")
    pr.add_argument("--out", default=None, metavar="DIR",
                    help="output directory (default: runs/profile-<scenario>-<filter>-<seed>/)")
    pr.add_argument("--duration", type=positive_float, default=None, metavar="S",
                    help="simulated seconds (default: the scenario's own duration)")
    pr.add_argument("--filter", default="eskf", choices=sorted(filters), help="estimator (default: eskf)")
    pr.add_argument("--seed", type=seed_arg, default=None, metavar="N",
                    help="random seed (default: the scenario's seed, else 1)")


def _add_allan(sub) -> None:
    al = sub.add_parser("allan", help="Allan deviation of a sensor profile's IMU (simulated) or of a real log's "
                                      "static stretch",
                        description="Without FILE: run the IMU model alone on a static truth, compute the Allan "
                                    "deviation with allantools and print noise density and bias instability vs the "
                                    "profile. With FILE (a PX4 .ulg, or a CSV with the header t_us,gyro_x,gyro_y,"
                                    "gyro_z,accel_x,accel_y,accel_z: t_us in µs, gyro in rad/s, accel in m/s²): find "
                                    "the log's longest static stretch (or take --from/--to) and print N, B and K per "
                                    "axis, with the plot.")
    al.add_argument("file", nargs="?", default=None, metavar="FILE",
                    help="a PX4 ULog (.ulg) or an IMU CSV (see above); without it, the simulated profile")
    al.add_argument("--profile", default=None, metavar="NAME|FILE", help="sensor profile (default: default)")
    from tools.allan_cli import hours_arg, seconds_arg

    al.add_argument("--hours", type=hours_arg, default=None, metavar="H",
                    help="simulated hours (default: 2; at most 24)")
    al.add_argument("--seed", type=seed_arg, default=None, metavar="N", help="random seed (default: 1)")
    al.add_argument("--json", default=None, metavar="FILE", help="also write the figures and curves as JSON")
    al.add_argument("--plot", default=None, metavar="FILE.png",
                    help="FILE: where to write the Allan plot (default: next to --json, else runs/allan-<stem>.png)")
    al.add_argument("--from", dest="from_s", type=seconds_arg, default=None, metavar="S",
                    help="FILE: start of the stretch, seconds after the first IMU sample (default: found)")
    al.add_argument("--to", dest="to_s", type=seconds_arg, default=None, metavar="S",
                    help="FILE: end of the stretch, seconds after the first IMU sample (default: found)")
    al.add_argument("--quiet", action="store_true", help="no progress bar (the report is still printed)")


def _add_bench(sub) -> None:
    b = sub.add_parser("bench", help="benchmarks against peer baselines, in one process",
                       description="Benchmarks against peer baselines, in one process: "
                                   + "; ".join(f"{k}: {h}" for k, (h, _) in BENCH_TARGETS.items())
                                   + ". See `kfsitl bench TARGET --help`.")
    targets = b.add_subparsers(dest="what", metavar="TARGET", parser_class=Parser)
    targets.required = True
    for name, (short, long) in BENCH_TARGETS.items():
        t = targets.add_parser(name, help=short, description=long)
        t.add_argument("--json", default=None, metavar="FILE", help="also write the cases as JSON")
        t.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")


def _version() -> str:
    """``kfsitl X.Y.Z`` from the package metadata, with the git commit when this is a checkout."""
    import subprocess
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("kfsitl")
    except PackageNotFoundError:
        v = "unknown (not installed)"
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty", "--abbrev=10"],
                                capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return f"kfsitl {v}" + (f" (git {commit})" if commit else "")


class _VersionAction(argparse.Action):
    """--version, computed only when asked (it runs git)."""

    def __init__(self, option_strings, dest, **kw):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        print(_version())
        parser.exit(0)


def build_parser() -> argparse.ArgumentParser:
    from firmware_sim.estimator_task import FILTERS

    p = Parser(prog="kfsitl", description="SITL test bench for flight estimators "
                                "(JSBSim plant → sensors → links → firmware scheduler → Numba filters).")
    p.add_argument("--version", action=_VersionAction, help="print the version (and git commit) and exit")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    add_run_parser(sub, FILTERS)
    add_replay_parser(sub, FILTERS)
    sub.add_parser("scenarios", help="list the built-in scenarios, one line each")
    _add_profile(sub, FILTERS)
    _add_allan(sub)
    _add_bench(sub)
    add_campaign_parser(sub)      # tools/campaign_cli.py
    add_report_parser(sub)        # tools/report_cli.py
    from tools.soak import add_soak_parser  # kfsitl soak (tools/soak.py)

    add_soak_parser(sub, FILTERS)
    from tools.info_cli import add_info_commands  # scenarios --schema, sensor-profiles, faults (tools/info_cli.py)

    add_info_commands(sub)
    return p


def cmd_scenarios(args) -> int:
    from hil.scenario import list_scenarios

    for name, desc in list_scenarios():
        print(f"{name:16s} {desc}")
    return 0


def main(argv=None) -> int:
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    args = build_parser().parse_args(argv)
    return guarded(_dispatch, args)


def _dispatch(args) -> int:
    """Run the parsed subcommand; its UsageError / Ctrl-C become exit codes in :func:`main`."""
    from tools.info_cli import run_info

    if (rc := run_info(args)) is not None:
        return rc
    if args.cmd == "run":
        return cmd_run(args)
    if args.cmd == "replay":
        return cmd_replay(args)
    if args.cmd == "scenarios":
        return cmd_scenarios(args)
    if args.cmd == "campaign":
        return cmd_campaign(args)
    if args.cmd == "report":
        return cmd_report(args)
    if args.cmd == "soak":
        from tools.soak import cmd_soak

        return cmd_soak(args)
    if args.cmd == "profile":
        from tools.profile import cmd_profile

        return cmd_profile(args, UsageError, prepare_out)
    if args.cmd in ("allan", "bench"):
        check_out_file(args.json, "--json")
    if args.cmd == "allan":
        from tools.allan_cli import AllanInputError, cmd_allan

        try:
            return cmd_allan(args)
        except AllanInputError as e:
            raise UsageError(str(e)) from None
    if args.cmd == "bench" and args.what == "sim":
        from tools.bench_sim import run_bench_sim

        return run_bench_sim(args.json, quick=args.quick)
    if args.cmd == "bench" and args.what == "sitl":
        from tools.bench_sitl import run_bench_sitl

        return run_bench_sitl(args.json, quick=args.quick)
    if args.cmd == "bench" and args.what == "replay":
        from tools.bench_replay import run_bench_replay

        return run_bench_replay(args.json, quick=args.quick)
    if args.cmd == "bench" and args.what == "campaign":
        from tools.bench_campaign import run_bench_campaign

        return run_bench_campaign(args.json, quick=args.quick)
    if args.cmd == "bench" and args.what == "innovations":
        from tools.bench_innovations import run_bench_innovations

        return run_bench_innovations(args.json, quick=args.quick)
    if args.cmd == "bench" and args.what == "links":
        from tools.bench_links import run_bench_links

        return run_bench_links(args.json, quick=args.quick)
    if args.cmd == "bench":
        from tools.bench import run_bench

        return run_bench(args.what, args.json, quick=args.quick)
    return 0


if __name__ == "__main__":
    sys.exit(main())
