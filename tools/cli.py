"""The ``kfsitl`` command line: run, scenarios, bench.

Bad user input (unknown scenario or filter, bad flag values, unwritable out dir, bad TOML) ends
with exit code 2 and one clear ``kfsitl: error: ...`` line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

EXIT_USAGE = 2


class UsageError(Exception):
    pass


def _positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {s!r}") from None
    if not (v > 0 and v < 1e6):
        raise argparse.ArgumentTypeError(f"must be > 0 and < 1e6 s, got {s!r}")
    return v


def _target_scale(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not (v > 0 and v <= 1e6):
        raise argparse.ArgumentTypeError(f"must be > 0 and <= 1e6, got {s!r}")
    return v


def _seed(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {s!r}") from None
    if v < 0 or v >= 2**63:
        raise argparse.ArgumentTypeError(f"must be in [0, 2^63), got {s!r}")
    return v


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line usage hint before the one error line (no wrapped usage block)."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"usage: {self.prog} [options]  (see {self.prog} --help)\n"
                              f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    from firmware_sim.estimator_task import FILTERS

    p = _Parser(prog="kfsitl", description="SITL test bench for flight estimators "
                                "(JSBSim plant → sensors → links → firmware scheduler → Numba filters).")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    r = sub.add_parser("run", help="run one SITL scenario and write report.json, CSVs and a tlog",
                       description="Run one SITL scenario in lockstep (or --realtime) and print a summary.")
    r.add_argument("--scenario", default="cruise", metavar="NAME|FILE",
                   help="built-in scenario name (see `kfsitl scenarios`) or a .toml file (default: cruise)")
    r.add_argument("--filter", default="eskf", choices=sorted(FILTERS),
                   help="estimator: " + "; ".join(f"{k} = {v}" for k, v in FILTERS.items()) + " (default: eskf)")
    r.add_argument("--duration", type=_positive_float, default=None, metavar="S",
                   help="simulated seconds (default: the scenario's own duration)")
    r.add_argument("--seed", type=_seed, default=1, metavar="N", help="random seed for all noise streams (default: 1)")
    r.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default: runs/<scenario>-<filter>-<seed>/)")
    r.add_argument("--dtype", default="float64", choices=["float32", "float64"],
                   help="floating-point type of the filter kernels (default: float64)")
    r.add_argument("--realtime", action="store_true",
                   help="pace the simulation on the wall clock (for a live ground station)")
    r.add_argument("--mavlink-out", default="udpout:127.0.0.1:14550", metavar="URL",
                   help="MAVLink telemetry destination, udpout:HOST:PORT, or 'none' (default: udpout:127.0.0.1:14550)")
    r.add_argument("--params", default=None, metavar="FILE",
                   help="estimator parameters to load at start (NAME VALUE per line, or a QGroundControl .params "
                        "file); the final values are saved to OUT/params.txt")
    r.add_argument("--mavlink-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (64 hex digits, or a passphrase hashed with SHA-256): sign "
                        "everything sent, reject unsigned or wrongly signed input")
    r.add_argument("--links", default=None, choices=["default", "hil", "zenoh", "hil_tcp"],
                   help="sensor link mapping: default = IMU direct, mag/baro/GNSS over DroneCAN; hil = every sensor "
                        "over MAVLink HIL_SENSOR/HIL_GPS; zenoh = every sensor over zenoh (kfsitl/<vehicle>/in/*); "
                        "hil_tcp = every sensor from an external simulator over PX4's TCP 4560 interface (see "
                        "--px4-sim; not deterministic) (default: the scenario's [links] mapping, else default)")
    r.add_argument("--px4-sim", default=None, metavar="HOST:PORT",
                   help="--links hil_tcp: the external simulator's TCP server to connect to, as PX4 does "
                        "(default 127.0.0.1:4560, or $KFSITL_PX4_SIM)")
    r.add_argument("--zenoh", default="peer", choices=["peer", "none"],
                   help="estimator state out over zenoh (peer mode, no multicast scouting), or none (default: peer)")
    r.add_argument("--zenoh-listen", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to listen on (default: tcp/127.0.0.1:7447; if that port is taken, a free one)")
    r.add_argument("--zenoh-connect", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to join, e.g. a router tcp/HOST:7447")
    r.add_argument("--zenoh-vehicle", default="sitl1", metavar="NAME",
                   help="vehicle name in the key expressions kfsitl/<NAME>/... (default: sitl1)")
    r.add_argument("--smooth", action="store_true",
                   help="also write smoothed.csv: a post-flight RTS smoother over a replay of the filter's inputs "
                        "(eskf and eskf15; runs up to 300 s)")
    r.add_argument("--plant", default="auto", choices=["auto", "process", "inline"],
                   help="where the plant (JSBSim) steps: its own process on the second core, a block ahead of the "
                        "firmware (same truth, bit for bit), or inline; auto = process with 2 or more CPUs "
                        "(default: auto)")
    r.add_argument("--quiet", action="store_true", help="print nothing but errors")

    sub.add_parser("scenarios", help="list the built-in scenarios, one line each")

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
    pr.add_argument("--duration", type=_positive_float, default=60.0, metavar="S",
                    help="simulated seconds (default: 60)")
    pr.add_argument("--filter", default="eskf", choices=sorted(FILTERS), help="estimator (default: eskf)")
    pr.add_argument("--seed", type=_seed, default=1, metavar="N", help="random seed (default: 1)")

    al = sub.add_parser("allan", help="Allan deviation of a sensor profile's IMU on a static truth (no JSBSim)",
                        description="Run the IMU model alone on a static truth, compute the Allan deviation with "
                                    "allantools and print noise density and bias instability vs the profile.")
    al.add_argument("--profile", default="default", metavar="NAME|FILE", help="sensor profile (default: default)")
    from tools.allan_cli import hours_arg

    al.add_argument("--hours", type=hours_arg, default=2.0, metavar="H",
                    help="simulated hours (default: 2; at most 24)")
    al.add_argument("--seed", type=_seed, default=1, metavar="N", help="random seed (default: 1)")
    al.add_argument("--json", default=None, metavar="FILE", help="also write the figures and curves as JSON")

    b = sub.add_parser("bench", help="benchmarks against peer baselines, in one process",
                       description="Time compiled kernels (after warm-up) against FilterPy, NumPy and ahrs baselines.")
    b.add_argument("what", choices=["kernels", "links", "sim", "sitl"], help="what to benchmark")
    b.add_argument("--json", default=None, metavar="FILE", help="also write the cases as JSON")
    b.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    return p


def _prepare_out(path: Path) -> Path:
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".kfsitl-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"cannot write to output directory {str(path)!r}: {e.strerror or e}") from None
    return path


def _zenoh_settings(args) -> dict:
    """RunConfig's zenoh fields from the flags; a bad endpoint or vehicle name is a UsageError."""
    from links.zenoh_link import DEFAULT_LISTEN, ZenohError, check_vehicle, parse_endpoint

    if args.zenoh == "none":
        if args.zenoh_listen or args.zenoh_connect:
            raise UsageError("--zenoh none cannot be combined with --zenoh-listen or --zenoh-connect")
        return {}
    try:
        listen = [parse_endpoint(args.zenoh_listen or DEFAULT_LISTEN, "--zenoh-listen")]
        connect = [parse_endpoint(args.zenoh_connect, "--zenoh-connect")] if args.zenoh_connect else None
        vehicle = check_vehicle(args.zenoh_vehicle)
    except ZenohError as e:
        raise UsageError(str(e)) from None
    return {"zenoh_listen": listen, "zenoh_connect": connect, "zenoh_vehicle": vehicle,
            "zenoh_fallback": args.zenoh_listen is None}


def _gcs_settings(args) -> dict:
    """RunConfig's ground-station fields (--params, --mavlink-key); a bad file is a UsageError."""
    from firmware_sim.mav_params import ParamFileError, read_param_file, specs_for
    from links.mavlink_out import MavlinkKeyError, load_signing_key

    out = {}
    try:
        if args.params is not None:
            out["params"] = read_param_file(args.params, specs_for(args.filter))
        if args.mavlink_key is not None:
            out["mavlink_key"] = load_signing_key(args.mavlink_key)
    except (ParamFileError, MavlinkKeyError) as e:
        raise UsageError(str(e)) from None
    return out


def cmd_run(args) -> int:
    wall_start = time.perf_counter()
    from hil.scenario import ScenarioError, load_scenario
    from links.mavlink_out import MavlinkUrlError, parse_mavlink_url

    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as e:
        raise UsageError(str(e)) from None
    url = None if args.mavlink_out.lower() == "none" else args.mavlink_out
    if url is not None:
        try:
            parse_mavlink_url(url)
        except MavlinkUrlError as e:
            raise UsageError(str(e)) from None
    zenoh = _zenoh_settings(args)
    gcs = _gcs_settings(args)
    out = Path(args.out) if args.out else Path("runs") / f"{sc['name']}-{args.filter}-{args.seed}"
    out = _prepare_out(out)

    from firmware_sim.budgets import load_budgets
    from hil.run import RunConfig, run
    from tools.compile_notice import warm_kernels
    from tools.report import write_outputs

    def progress(frac: float) -> None:
        print(f"\r  simulating... {frac * 100:5.1f} %", end="", file=sys.stderr, flush=True)

    cfg = RunConfig(scenario=sc, filter=args.filter, dtype=args.dtype, seed=args.seed,
                    duration_s=args.duration, out_dir=out, realtime=args.realtime, mavlink_out=url,
                    quiet=args.quiet, progress=None if args.quiet or not sys.stderr.isatty() else progress,
                    budgets=load_budgets(), links=args.links, smooth=args.smooth, plant=args.plant,
                    px4_sim=args.px4_sim,
                    **zenoh, **gcs)
    if args.smooth:
        from tools.smooth import MAX_SMOOTH_S

        if args.filter not in ("eskf", "eskf15"):
            raise UsageError(f"--smooth needs --filter eskf or eskf15 (the RTS replays the ESKF), not {args.filter}")
        if float(args.duration if args.duration is not None else sc["duration_s"]) > MAX_SMOOTH_S:
            raise UsageError(f"--smooth keeps the filter history in memory: runs up to {MAX_SMOOTH_S:g} s")
    if not args.quiet:
        print(f"kfsitl run: scenario {sc['name']}, filter {args.filter} ({args.dtype}), seed {args.seed}, "
              f"out {out}", flush=True)
    from links.hil_mapping import LinkSetupError
    from links.zenoh_link import ZenohError

    warm_kernels(args.filter, args.dtype, quiet=args.quiet)     # first-use compile: visible, not in "start-up"
    try:
        res = run(cfg)
    except (ZenohError, LinkSetupError) as e:
        raise UsageError(str(e)) from None
    if cfg.progress is not None:
        print(file=sys.stderr)
    if args.smooth:
        from tools.smooth import smooth_run

        try:
            res.raw["smoothed"] = smooth_run(res)
        except ValueError as e:
            raise UsageError(f"--smooth: {e}") from None
    rep = write_outputs(res, out, wall_start)
    if not args.quiet:
        print_summary(rep, out)
        note = (rep.get("links", {}).get("zenoh") or {}).get("note")
        if note:
            print(f"kfsitl: note: zenoh: {note}", file=sys.stderr)
    return 0


def _f(v, fmt="{:.2f}") -> str:
    return "n/a" if v is None else fmt.format(v)


def print_summary(rep: dict, out: Path) -> None:
    a, p = rep["attitude_rmse_deg"], rep["position_rmse_m"]
    est = rep["timing_us"].get("estimator", {})
    print(f"  simulated {rep['duration_s']:.1f} s, scored after {rep['convergence_s']:.1f} s")
    print(f"  attitude RMSE   roll {_f(a['roll'], '{:.3f}')}°  pitch {_f(a['pitch'], '{:.3f}')}°  "
          f"yaw {_f(a['yaw'], '{:.3f}')}°")
    print(f"  position RMSE   horizontal {_f(p['horizontal'])} m  vertical {_f(p['down'])} m")
    if "smoothed_attitude_rmse_deg" in rep:
        sa, sp = rep["smoothed_attitude_rmse_deg"], rep["smoothed_position_rmse_m"]
        print(f"  smoothed (RTS)  roll {_f(sa['roll'], '{:.3f}')}°  pitch {_f(sa['pitch'], '{:.3f}')}°  "
              f"yaw {_f(sa['yaw'], '{:.3f}')}°  horizontal {_f(sp['horizontal'])} m  vertical {_f(sp['down'])} m")
    print(f"  real-time factor {_f(rep['realtime_factor'], '{:.1f}')}×  (start-up {rep['startup_s']:.1f} s)")
    print(f"  estimator step  p50 {_f(est.get('p50'), '{:.1f}')} µs  p99 {_f(est.get('p99'), '{:.1f}')} µs")
    print(f"  outputs in {out}/ (report.json, estimate.csv, truth.csv, telemetry.tlog)")


def cmd_scenarios(args) -> int:
    from hil.scenario import list_scenarios

    for name, desc in list_scenarios():
        print(f"{name:16s} {desc}")
    return 0


def main(argv=None) -> int:
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.cmd == "run":
            return cmd_run(args)
        if args.cmd == "scenarios":
            return cmd_scenarios(args)
        if args.cmd == "profile":
            from tools.profile import cmd_profile

            return cmd_profile(args, UsageError, _prepare_out)
        if args.cmd == "allan":
            from tools.allan_cli import AllanInputError, run_allan

            try:
                return run_allan(args.profile, args.hours, args.json, seed=args.seed)
            except AllanInputError as e:
                raise UsageError(str(e)) from None
        if args.cmd == "bench" and args.what == "sim":
            from tools.bench_sim import run_bench_sim

            return run_bench_sim(args.json, quick=args.quick)
        if args.cmd == "bench" and args.what == "sitl":
            from tools.bench_sitl import run_bench_sitl

            return run_bench_sitl(args.json, quick=args.quick)
        if args.cmd == "bench" and args.what == "links":
            from tools.bench_links import run_bench_links

            return run_bench_links(args.json, quick=args.quick)
        if args.cmd == "bench":
            from tools.bench import run_bench

            return run_bench(args.what, args.json, quick=args.quick)
    except UsageError as e:
        print(f"kfsitl: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("kfsitl: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
