"""``kfsitl allan [--profile NAME] [--hours H] [--seed N] [--json FILE]``: Allan deviation of an IMU profile.

Runs the profile's IMU model alone on a static, level truth (no JSBSim; :mod:`hil.allan`) for
``H`` simulated hours, computes the overlapping Allan deviation with ``allantools`` and prints, per
sensor and axis, the measured noise density N (white-noise line at τ = 1 s) and bias instability
B = σ_min / 0.664 beside the profile's figures. Units are the profile's: gyro °/s/√Hz and °/h,
accelerometer µg/√Hz and µg. A profile figure of 0 means the term is off: the profile does not model
it and the sensor model adds nothing for it. The default profile has no bias instability, so the B
measured on it is the floor of the white-noise/random-walk valley of the Allan curve (σ²_min =
2 N K / √3, IEEE Std 952), not a bias instability; the report says so under the table, with the B
that valley predicts from the profile's N and K (``notes`` in the JSON).

Bad input (unknown profile, non-positive hours, unwritable JSON path) raises :class:`AllanInputError`
(a ``ValueError``), which the CLI turns into one ``kfsitl: error: ...`` line and exit code 2. (Not the
CLI's own ``UsageError``: under ``python -m tools.cli`` that class lives in ``__main__``.)
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from links.atomic_file import write_text as atomic_text

MAX_HOURS = 24.0


class AllanInputError(ValueError):
    """A bad ``kfsitl allan`` argument; the message is the one line shown to the user."""


def check_hours(hours: float) -> float:
    if not (math.isfinite(hours) and 0.0 < hours <= MAX_HOURS):
        raise ValueError(f"--hours must be > 0 and <= {MAX_HOURS:g}, got {hours:g}")
    # B is read over τ ≤ T/20 from a 10 Hz pre-average; below ~2 minutes there is nothing to read
    if hours * 3600.0 < 120.0:
        raise ValueError(f"--hours must cover at least 120 s of data (0.034 h), got {hours:g}")
    return hours


def hours_arg(s: str) -> float:
    """argparse type for ``--hours``: a number of hours in (0, 24]."""
    import argparse

    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of hours, got {s!r}") from None
    if not (math.isfinite(v) and 0.0 < v <= MAX_HOURS):
        raise argparse.ArgumentTypeError(f"must be > 0 and <= {MAX_HOURS:g} h, got {s!r}")
    return v


def seconds_arg(s: str) -> float:
    """argparse type for ``allan FILE --from/--to``: seconds after the first IMU sample, finite and >= 0."""
    import argparse

    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {s!r}") from None
    if not (math.isfinite(v) and v >= 0.0):
        raise argparse.ArgumentTypeError(f"must be >= 0 s, got {s!r}")
    return v


def _rel(measured: float, profile: float) -> str:
    return f"{(measured / profile - 1.0) * 100.0:+6.1f} %" if profile > 0 else "     n/a"


#: the B-profile cell of a term the profile switches off (explained by a note under the table)
B_OFF = "off*"
_B_UNIT = {"gyro": "°/h", "accel": "µg"}
_K_UNIT = {"gyro": "°/s/√s", "accel": "m/s²/√s"}


def valley_b(sensor: str, n: float, k: float) -> float | None:
    """B read off a white-noise + bias-random-walk Allan curve (no bias instability), in the profile's B unit.

    σ²(τ) = N²/τ + K²τ/3 has its minimum 2 N K / √3 at τ = √3 N / K; B = σ_min / 0.664. ``n`` and ``k`` in
    the profile's units (gyro °/s/√Hz and °/s/√s, accelerometer µg/√Hz and m/s²/√s). None when K = 0 (white
    noise only: the curve falls to the longest τ, there is no valley).
    """
    from hil.sensors import FLICKER_ADEV, G0

    if k <= 0.0:
        return None
    if sensor == "accel":
        k = k * 1e6 / G0                      # m/s²/√s -> µg/√s
    sigma_min = math.sqrt(2.0 * n * k / math.sqrt(3.0))
    return sigma_min / FLICKER_ADEV * (3600.0 if sensor == "gyro" else 1.0)


def b_off_note(sensor: str, n: float, k: float) -> str:
    """What a measured B means when the profile's bias instability is 0 (off: not modelled)."""
    head = (f"* {sensor} B profile off: this profile does not model bias instability (its B term is 0), so the "
            f"measured B is not a bias instability: ")
    b = valley_b(sensor, n, k)
    if b is None:
        return head + "with no bias random walk either, it is the Allan curve at the longest τ read (white noise)."
    return head + (f"it is σ_min/0.664 of the white-noise/random-walk valley; the profile's N and "
                   f"K = {k:g} {_K_UNIT[sensor]} predict {b:.3g} {_B_UNIT[sensor]}.")


def allan_report(profile_name: str, hours: float, seed: int = 1, progress=None) -> dict:
    """Characterise the profile's IMU; returns a JSON-ready dict (curves included).

    ``progress(done_s, total_s)``: told the simulated seconds after each chunk (hil.allan.simulate_static_imu).
    """
    from hil.allan import characterise
    from hil.sensors import load_profile

    check_hours(hours)
    prof = load_profile(profile_name)  # ValueError with the known names on a bad one
    res = characterise(prof["imu"], seed=seed, duration_s=hours * 3600.0, progress=progress)
    out = {"profile": prof.get("name", profile_name), "hours": hours, "seed": seed,
           "units": {"gyro": {"N": "deg/s/rtHz", "B": "deg/h"}, "accel": {"N": "ug/rtHz", "B": "ug"}}}
    for sensor in ("gyro", "accel"):
        out[sensor] = [{"axis": "xyz"[r["axis"]], "N": r["N"], "N_profile": r["N_profile"], "B": r["B"],
                        "B_profile": r["B_profile"], "tau_min_s": r["tau_min_s"],
                        "taus_s": [float(t) for t in r["taus_s"]], "adev": [float(a) for a in r["adev"]]}
                       for r in res[sensor]]
    imu = prof["imu"]
    out["notes"] = [b_off_note(sensor, imu[f"{sensor}_noise_{nu}"], imu[f"{sensor}_bias_rw_{ku}"])
                    for sensor, nu, ku in (("gyro", "dps_rthz", "dps_rts"), ("accel", "ug_rthz", "mps2_rts"))
                    if imu[f"{sensor}_bias_instability_{'dph' if sensor == 'gyro' else 'ug'}"] == 0.0]
    return out


def print_report(rep: dict) -> None:
    print(f"Allan deviation, profile {rep['profile']}, {rep['hours']:g} h at the IMU rate, seed {rep['seed']} "
          "(static truth, no JSBSim)")
    print(f"{'sensor':7s} {'axis':4s} {'N measured':>12s} {'N profile':>11s} {'ΔN':>9s}   "
          f"{'B measured':>11s} {'B profile':>10s} {'ΔB':>9s}  τ(σmin)")
    for sensor, nu, bu in (("gyro", "°/s/√Hz", "°/h"), ("accel", "µg/√Hz", "µg")):
        for r in rep[sensor]:
            b_prof = f"{r['B_profile']:10.4g}" if r["B_profile"] > 0 else f"{B_OFF:>10s}"
            print(f"{sensor:7s} {r['axis']:4s} {r['N']:12.5g} {r['N_profile']:11.5g} {_rel(r['N'], r['N_profile'])}   "
                  f"{r['B']:11.4g} {b_prof} {_rel(r['B'], r['B_profile'])}  {r['tau_min_s']:.1f} s")
        print(f"{'':7s} units: N in {nu}, B in {bu}")
    for note in rep.get("notes", ()):
        print(note)


def file_report(path: str, from_s: float | None = None, to_s: float | None = None) -> dict:
    """N, B and K per axis of a log's static stretch (tools/allan_log.py, hil.allan.analyse_record); JSON-ready.

    Units as the profile report's: gyro N °/s/√Hz, B °/h, K °/s/√s; accelerometer N µg/√Hz, B µg, K m/s²/√s.
    """
    import numpy as np

    from hil.allan import analyse_record
    from hil.sensors import DEG, G0
    from tools.allan_log import chosen_stretch, read_imu

    rec = read_imu(path)
    i0, i1, auto = chosen_stretch(rec, from_s, to_s)
    t_s = (rec.t_us - rec.t_us[0]) * 1e-6
    seg_s = (rec.t_us[i1 - 1] - rec.t_us[i0]) * 1e-6
    rate = (i1 - i0 - 1) / seg_s
    out = {"file": str(path), "source": rec.source, "rate_hz": rate, "log_span_s": rec.span_s(),
           "stretch_s": [float(t_s[i0]), float(t_s[i1 - 1])], "stretch_auto": auto, "samples": i1 - i0,
           "units": {"gyro": {"N": "deg/s/rtHz", "B": "deg/h", "K": "deg/s/rts"},
                     "accel": {"N": "ug/rtHz", "B": "ug", "K": "m/s^2/rts"}}, "notes": []}
    for sensor, data, n_k, b_k in (("gyro", rec.gyro_rps, 1.0 / DEG, 3600.0 / DEG),
                                   ("accel", rec.accel_mps2, 1e6 / G0, 1e6 / G0)):
        k_k = 1.0 / DEG if sensor == "gyro" else 1.0
        rows = []
        for a in range(3):
            r = analyse_record(np.ascontiguousarray(data[i0:i1, a]), rate)
            rows.append({"axis": "xyz"[a], "N": r["N"] * n_k, "B": r["B"] * b_k,
                         "K": None if r["K"] is None else r["K"] * k_k, "tau_min_s": r["tau_min_s"],
                         "B_at_longest_tau": r["B_at_longest_tau"],
                         "taus_s": [float(t) for t in r["taus_s"]], "adev": [float(v) for v in r["adev"]]})
        out[sensor] = rows
    if rec.source.startswith("ULog"):
        out["notes"].append("a ULog holds the IMU after PX4's onboard low-pass filters: at the shortest τ (a few "
                            "samples) the curve lies under the white-noise line, so N can read low")
    if any(r["K"] is None for s in ("gyro", "accel") for r in out[s]):
        out["notes"].append(f"K n/r: not resolved, the Allan curve does not rise by τ = T/20 "
                            f"({seg_s / 20:.1f} s): a longer static stretch is needed to see the rate random walk")
    if any(r["B_at_longest_tau"] for s in ("gyro", "accel") for r in out[s]):
        out["notes"].append("B ≤: the minimum is at the longest τ read, so the bias instability is at most that")
    return out


def print_file_report(rep: dict) -> None:
    a, b = rep["stretch_s"]
    how = "found automatically" if rep["stretch_auto"] else "chosen with --from/--to"
    print(f"Allan deviation of {rep['file']} ({rep['source']} at {rep['rate_hz']:.0f} Hz): static stretch "
          f"{a:.1f}–{b:.1f} s of {rep['log_span_s']:.1f} s ({b - a:.1f} s, {rep['samples']} samples, {how})")
    print(f"{'sensor':7s} {'axis':4s} {'N':>12s} {'B':>12s} {'K':>12s}  τ(σmin)")
    for sensor, nu, bu, ku in (("gyro", "°/s/√Hz", "°/h", "°/s/√s"), ("accel", "µg/√Hz", "µg", "m/s²/√s")):
        for r in rep[sensor]:
            k = "n/r" if r["K"] is None else f"{r['K']:.4g}"
            bb = ("≤ " if r["B_at_longest_tau"] else "") + f"{r['B']:.4g}"
            print(f"{sensor:7s} {r['axis']:4s} {r['N']:12.5g} {bb:>12s} {k:>12s}  {r['tau_min_s']:.2f} s")
        print(f"{'':7s} units: N in {nu}, B in {bu}, K in {ku}")
    for note in rep["notes"]:
        print(note)
    if rep.get("plot"):
        print(f"plot: {rep['plot']}")


def default_plot_path(file: str, json_path: str | None) -> Path:
    """Next to ``--json`` (same stem, .png), else runs/allan-<log stem>.png (as run and replay use runs/)."""
    if json_path is not None:
        return Path(json_path).with_suffix(".png")
    return Path("runs") / f"allan-{Path(file).stem}.png"


def run_allan_file(file: str, json_path: str | None, plot_path: str | None, from_s: float | None,
                   to_s: float | None) -> int:
    """``kfsitl allan FILE``: the report, the plot and the JSON; bad input is an AllanInputError (one line)."""
    from tools.allan_log import AllanFileError
    from tools.outputs import OutputPathError, check_out_file

    plot = Path(plot_path) if plot_path is not None else default_plot_path(file, json_path)
    try:
        if plot_path is None:
            plot.parent.mkdir(parents=True, exist_ok=True)
        check_out_file(str(plot), "--plot")
        rep = file_report(file, from_s, to_s)
    except (AllanFileError, OutputPathError) as e:
        raise AllanInputError(str(e)) from None
    except OSError as e:
        raise AllanInputError(f"cannot write the plot {str(plot)!r}: {e.strerror or e}") from None
    except ImportError as e:
        raise AllanInputError(f"kfsitl allan needs allantools (pip install allantools): {e}") from None
    from tools.allan_plot import plot_allan

    rep["plot"] = str(plot_allan(rep, plot))
    print_file_report(rep)
    if json_path is not None:
        atomic_text(json_path, json.dumps(rep, indent=2) + "\n")
    return 0


def run_allan(profile: str, hours: float, json_path: str | None, seed: int = 1, quiet: bool = False) -> int:
    if json_path is not None:
        try:
            Path(json_path).open("a").close()
        except OSError as e:
            raise AllanInputError(f"cannot write --json file {json_path!r}: {e.strerror or e}") from None
    from tools.progress import ProgressBar, bar_enabled

    try:
        with ProgressBar("simulating the IMU", hours * 3600.0, enabled=bar_enabled(quiet)) as bar:
            rep = allan_report(profile, hours, seed, progress=bar.on_block if bar.enabled else None)
    except ValueError as e:
        raise AllanInputError(str(e)) from None
    except ImportError as e:
        raise AllanInputError(f"kfsitl allan needs allantools (pip install allantools): {e}") from None
    print_report(rep)
    if json_path is not None:
        atomic_text(json_path, json.dumps(rep, indent=2) + "\n")
    return 0


def cmd_allan(args) -> int:
    """``kfsitl allan [FILE]``: a log's static stretch with FILE, else the simulated profile."""
    if args.file is not None:
        given = [f for f, v in (("--profile", args.profile), ("--hours", args.hours), ("--seed", args.seed))
                 if v is not None]
        if given:
            raise AllanInputError(f"{given[0]} is for the simulated profile: not with FILE ({args.file})")
        return run_allan_file(args.file, args.json, args.plot, args.from_s, args.to_s)
    given = [f for f, v in (("--plot", args.plot), ("--from", args.from_s), ("--to", args.to_s)) if v is not None]
    if given:
        raise AllanInputError(f"{given[0]} is for a log: kfsitl allan FILE {given[0]} ...")
    return run_allan(args.profile or "default", 2.0 if args.hours is None else args.hours, args.json,
                     seed=1 if args.seed is None else args.seed, quiet=args.quiet)
