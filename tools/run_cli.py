"""``kfsitl run``: its flags, the checks of the user's input, the run and the console summary.

Everything that can fail on the user's input (scenario, URLs, zenoh endpoints, parameter and key
files, ``--smooth`` limits, the out dir) is checked before the out dir is touched, and raises
:class:`~tools.cli_common.UsageError` (exit 2, one line). :func:`run_command` runs the subcommand in
this process with the CLI's own defaults, for ``kfsitl bench sitl``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from tools.cli_common import Parser, UsageError, guarded, positive_float, prepare_out, seed_arg


def add_run_parser(sub, filters: dict) -> None:
    """The ``run`` subcommand and its flags, on the subparsers ``sub``; ``filters``: name → description."""
    r = sub.add_parser("run", help="run one SITL scenario and write report.json, CSVs and a tlog",
                       description="Run one SITL scenario in lockstep (or --realtime) and print a summary.")
    r.add_argument("--scenario", default=None, metavar="NAME|FILE",
                   help="built-in scenario name (see `kfsitl scenarios`) or a .toml file (default: cruise; with "
                        "--sensors: the stream's)")
    r.add_argument("--filter", default="eskf", choices=sorted(filters),
                   help="estimator: " + "; ".join(f"{k} = {v}" for k, v in filters.items()) + " (default: eskf)")
    r.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="simulated seconds (default: the scenario's own duration)")
    r.add_argument("--seed", type=seed_arg, default=None, metavar="N",
                   help="random seed for all noise streams (default: the scenario's seed, else 1)")
    r.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default: runs/<scenario>-<filter>-<seed>/); the files an earlier run "
                        "wrote there are removed first, other files are left alone")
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
    r.add_argument("--record-sensors", action="store_true",
                   help="also write OUT/sensors.npz: every message that reached the firmware's link ports, with "
                        "its arrival time, plus the truth, for --sensors")
    r.add_argument("--sensors", default=None, metavar="FILE",
                   help="replay a sensor stream written by --record-sensors instead of the plant and links (no "
                        "JSBSim); --scenario, --seed, --duration and --links may only repeat the stream's")
    r.add_argument("--quiet", action="store_true",
                   help="print only the summary (and errors): no start line, compile notice or progress bar")


def _mavlink_url(text: str) -> str | None:
    """``--mavlink-out`` checked as MavlinkOut will use it: the syntax, then that the host resolves.

    Returns the URL, or None for ``none``; a bad one is a UsageError before any work starts.
    """
    import socket

    from links.mavlink_out import MavlinkUrlError, parse_mavlink_url

    if text.strip().lower() == "none":
        return None
    try:
        host, port = parse_mavlink_url(text)
    except MavlinkUrlError as e:
        raise UsageError(str(e)) from None
    try:
        socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as e:
        raise UsageError(f"bad --mavlink-out {text!r}: cannot resolve host {host!r} ({e})") from None
    return text


def _zenoh_settings(args) -> dict:
    """RunConfig's zenoh fields from the flags; a bad endpoint or vehicle name is a UsageError."""
    from links.zenoh_link import DEFAULT_LISTEN, ZenohError, check_vehicle, parse_endpoint

    try:
        vehicle = check_vehicle(args.zenoh_vehicle)    # also the zenoh sensor link's keys (--links zenoh)
    except ZenohError as e:
        raise UsageError(str(e)) from None
    if args.zenoh == "none":
        if args.zenoh_listen or args.zenoh_connect:
            raise UsageError("--zenoh none cannot be combined with --zenoh-listen or --zenoh-connect")
        return {"zenoh_vehicle": vehicle}
    try:
        listen = [parse_endpoint(args.zenoh_listen or DEFAULT_LISTEN, "--zenoh-listen")]
        connect = [parse_endpoint(args.zenoh_connect, "--zenoh-connect")] if args.zenoh_connect else None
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


def _check_smooth(args, sc: dict) -> None:
    if not args.smooth:
        return
    from tools.smooth import MAX_SMOOTH_S

    if args.filter not in ("eskf", "eskf15"):
        raise UsageError(f"--smooth needs --filter eskf or eskf15 (the RTS replays the ESKF), not {args.filter}")
    if float(args.duration if args.duration is not None else sc["duration_s"]) > MAX_SMOOTH_S:
        raise UsageError(f"--smooth keeps the filter history in memory: runs up to {MAX_SMOOTH_S:g} s")


def cmd_run(args) -> int:
    """``kfsitl run``; SIGINT / SIGTERM stop the loop at the next tick (exit 130 / 143, tools/interrupt.py)."""
    from tools.interrupt import StopOnSignal

    with StopOnSignal() as ctrl_c:
        return _cmd_run(args, ctrl_c)


def _cmd_run(args, ctrl_c) -> int:
    wall_start = time.perf_counter()
    from hil.scenario import ScenarioError, load_scenario, resolve_seed
    from links.mavlink_out import MavlinkUrlError
    from tools.sensors_cli import STREAM_FILE, check_not_cleaned, load_replay

    # everything that can fail on the user's input is checked before the out dir is touched
    stream = None
    if args.sensors is not None:
        sc, seed, stream = load_replay(args)
        seed_source = "--sensors"
    else:
        try:
            sc = load_scenario(args.scenario or "cruise")
        except ScenarioError as e:
            raise UsageError(str(e)) from None
        seed, seed_source = resolve_seed(sc, args.seed)
    url = _mavlink_url(args.mavlink_out)
    zenoh = _zenoh_settings(args)
    gcs = _gcs_settings(args)
    _check_smooth(args, sc)
    out_path = Path(args.out) if args.out else Path("runs") / f"{sc['name']}-{args.filter}-{seed}"
    check_not_cleaned(args.sensors, out_path)
    out = prepare_out(out_path)

    from firmware_sim.budgets import load_budgets
    from hil.run import RunConfig, run
    from tools.progress import ProgressBar, bar_enabled
    from tools.report import write_outputs

    total_s = stream.duration_s if stream is not None else float(args.duration or sc["duration_s"])
    bar = ProgressBar("simulating", total_s, enabled=bar_enabled(args.quiet))   # tools/progress.py
    cfg = RunConfig(scenario=sc, filter=args.filter, dtype=args.dtype, seed=seed,
                    duration_s=args.duration if stream is None else stream.duration_s, out_dir=out,
                    realtime=args.realtime, mavlink_out=url,
                    quiet=args.quiet, progress=bar.on_block if bar.enabled else None,
                    budgets=load_budgets(), links=args.links, smooth=args.smooth, plant=args.plant,
                    px4_sim=args.px4_sim, stop=ctrl_c.requested, sensors=stream,
                    record_sensors=out / STREAM_FILE if args.record_sensors else None,
                    **zenoh, **gcs)
    if not args.quiet:
        mapping = stream.links_mapping if stream is not None else \
            args.links or (sc.get("links") or {}).get("mapping", "default")
        source = f", sensors {args.sensors} (recorded under {stream.recorded_filter})" if stream is not None else ""
        print(f"kfsitl run: scenario {sc['name']}, filter {args.filter} ({args.dtype}), seed {seed} ({seed_source}), "
              f"links {mapping}, sensor profile {sc['sensor_profile']}{source}, out {out}", flush=True)
    from links.hil_mapping import LinkSetupError
    from links.zenoh_link import ZenohError
    from tools.compile_notice import warm_kernels

    warm_kernels(args.filter, args.dtype, quiet=args.quiet)     # first-use compile: visible, not in "start-up"
    try:
        with bar:
            res = run(cfg)
    except (ZenohError, LinkSetupError, ScenarioError, MavlinkUrlError) as e:
        raise UsageError(str(e)) from None
    if args.smooth:
        from tools.smooth import smooth_run

        try:
            res.raw["smoothed"] = smooth_run(res)
        except ValueError as e:
            raise UsageError(f"--smooth: {e}") from None
    rep = write_outputs(res, out, wall_start, seed_source=seed_source, interrupted=res.stopped_early)
    from tools.html_report import write_run_report
    from tools.report_data import write_run_data

    write_run_data(res, out)            # nees.csv, timing.json: what the page draws and report.json lacks
    write_run_report(out)               # report.html, from the folder's files alone (as `kfsitl report`)
    print_summary(rep, out)             # the one thing --quiet prints (issue 16)
    if not args.quiet:
        note = (rep.get("links", {}).get("zenoh") or {}).get("note")
        if note:
            print(f"kfsitl: note: zenoh: {note}", file=sys.stderr)
    if ctrl_c.stopped:          # a signal during the loop (or while the outputs were written: they are complete)
        print(f"kfsitl: interrupted ({ctrl_c.signame}): {rep['duration_s']:.1f} s simulated; the outputs in {out}/ "
              f"cover that part", file=sys.stderr)
        return ctrl_c.exit_code
    return 0


def _f(v, fmt="{:.2f}") -> str:
    return "n/a" if v is None else fmt.format(v)


def print_summary(rep: dict, out: Path) -> None:
    a, p = rep["attitude_rmse_deg"], rep["position_rmse_m"]
    est = rep["timing_us"].get("estimator", {})
    print(f"  simulated {rep['duration_s']:.1f} s" + (" (interrupted)" if rep.get("interrupted") else ""))
    if rep["scored_samples"]:
        w = rep["scored_window_s"]
        print(f"  scored {rep['scored_samples']} samples (10 ms rows) over {w[0]:.2f}–{w[1]:.2f} s, "
              f"after convergence_s = {rep['convergence_s']:g} s")
        print(f"  attitude RMSE   roll {_f(a['roll'], '{:.3f}')}°  pitch {_f(a['pitch'], '{:.3f}')}°  "
              f"yaw {_f(a['yaw'], '{:.3f}')}°")
        print(f"  position RMSE   horizontal {_f(p['horizontal'])} m  vertical {_f(p['down'])} m")
        if "smoothed_attitude_rmse_deg" in rep:
            sa, sp = rep["smoothed_attitude_rmse_deg"], rep["smoothed_position_rmse_m"]
            print(f"  smoothed (RTS)  roll {_f(sa['roll'], '{:.3f}')}°  pitch {_f(sa['pitch'], '{:.3f}')}°  "
                  f"yaw {_f(sa['yaw'], '{:.3f}')}°  horizontal {_f(sp['horizontal'])} m  "
                  f"vertical {_f(sp['down'])} m")
    else:
        print(f"  not scored: {rep['score_note']}")
    print(f"  real-time factor {_f(rep['realtime_factor'], '{:.1f}')}×  (start-up {rep['startup_s']:.1f} s)")
    print(f"  estimator step  p50 {_f(est.get('p50'), '{:.1f}')} µs  p99 {_f(est.get('p99'), '{:.1f}')} µs")
    for w in rep["warnings"]:
        print(f"  warning: {w}")
    from tools.outputs import kfsitl_files

    written = [name for name in kfsitl_files() if (out / name).is_file()]   # the folder was cleaned first
    print(f"  outputs in {out}/ ({', '.join(written)})")


def run_command(argv: list[str]) -> int:
    """``kfsitl run ARGV`` in this process: the CLI's defaults, checks and exit codes."""
    from firmware_sim.estimator_task import FILTERS

    p = Parser(prog="kfsitl")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND", parser_class=Parser)
    add_run_parser(sub, FILTERS)
    return guarded(cmd_run, p.parse_args(["run", *argv]))
