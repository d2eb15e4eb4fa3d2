"""Byte-identity check for refactors that must not change any result (issue 13).

    python -m tools.check_identical record DIR [--duration S] [--repo PATH] [--only NAME,...]
    python -m tools.check_identical compare DIR_A DIR_B

``record`` runs the CLI (``python -m tools.cli run``, in a subprocess, so the whole path is exercised)
with a fixed seed and ``--mavlink-out none`` for every case of ``CASES`` into ``DIR/<case>/``: the six
filters on the default link mapping, and the ESKF on the ``hil`` and ``zenoh`` mappings. ``--repo``
runs another checkout's code (default: this one), e.g. a ``git worktree`` of the base commit.

``compare`` checks ``estimate.csv``, ``truth.csv`` and ``telemetry.tlog`` of every case present in both
directories byte for byte, prints the first differing byte offset (and, for the CSVs, the first
differing row), and exits 1 on any difference or missing file.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

SEED = 1
# case name → extra CLI arguments
CASES: dict[str, list[str]] = {
    "eskf": ["--filter", "eskf"],
    "eskf15": ["--filter", "eskf15"],
    "iekf": ["--filter", "iekf"],
    "inekf": ["--filter", "inekf"],
    "mekf": ["--filter", "mekf"],
    "ukfm": ["--filter", "ukfm"],
    "ukf": ["--filter", "ukf"],
    "ckf": ["--filter", "ckf"],
    "eskf-hil": ["--filter", "eskf", "--links", "hil"],
    "eskf-zenoh": ["--filter", "eskf", "--links", "zenoh"],
}
FILES = ("estimate.csv", "truth.csv", "telemetry.tlog")
REPO = Path(__file__).resolve().parent.parent


def record(out: Path, duration_s: float | None, repo: Path, names: list[str]) -> int:
    env = {**os.environ, "PYTHONPATH": str(repo)}
    rc_all = 0
    for name in names:
        d = out / name
        cmd = [sys.executable, "-m", "tools.cli", "run", "--seed", str(SEED), "--mavlink-out", "none",
               "--quiet", "--out", str(d), *CASES[name]]
        if duration_s is not None:
            cmd += ["--duration", f"{duration_s:g}"]
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, cwd=repo, env=env).returncode
        print(f"{name:12s} rc={rc}  {time.perf_counter() - t0:6.1f} s  -> {d}", flush=True)
        rc_all = rc_all or rc
    return 1 if rc_all else 0


def _first_diff(a: bytes, b: bytes) -> int:
    n = min(len(a), len(b))
    lo = 0
    step = 1 << 16
    while lo < n and a[lo:lo + step] == b[lo:lo + step]:
        lo += step
    for i in range(lo, min(lo + step, n)):
        if a[i] != b[i]:
            return i
    return n


def compare_file(fa: Path, fb: Path) -> str | None:
    """None if identical, else one line saying where the files first differ."""
    if not fa.exists() or not fb.exists():
        return f"missing: {fa if not fa.exists() else fb}"
    a, b = fa.read_bytes(), fb.read_bytes()
    if a == b:
        return None
    off = _first_diff(a, b)
    msg = f"differ at byte {off} (sizes {len(a)} vs {len(b)})"
    if fa.suffix == ".csv":
        row = a[:off].count(b"\n")
        la, lb = a.split(b"\n")[row:row + 1], b.split(b"\n")[row:row + 1]
        msg += f", row {row}:\n    A: {la[0][:200].decode(errors='replace') if la else '<eof>'}" \
               f"\n    B: {lb[0][:200].decode(errors='replace') if lb else '<eof>'}"
    return msg


def compare(da: Path, db: Path) -> int:
    cases = sorted({p.name for p in da.iterdir() if p.is_dir()} & {p.name for p in db.iterdir() if p.is_dir()})
    if not cases:
        print(f"no common cases in {da} and {db}")
        return 1
    bad = 0
    for name in cases:
        for f in FILES:
            msg = compare_file(da / name / f, db / name / f)
            print(f"{name:12s} {f:15s} {'identical' if msg is None else 'DIFFERENT: ' + msg}")
            bad += msg is not None
    only = sorted({p.name for p in da.iterdir() if p.is_dir()} ^ {p.name for p in db.iterdir() if p.is_dir()})
    if only:
        print(f"(cases in one directory only, not compared: {', '.join(only)})")
    print("all identical" if not bad else f"{bad} file(s) differ")
    return 1 if bad else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.check_identical", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="run every case into DIR/<case>/")
    r.add_argument("dir", type=Path)
    r.add_argument("--duration", type=float, default=None, metavar="S", help="seconds (default: the scenario's)")
    r.add_argument("--repo", type=Path, default=REPO, metavar="PATH", help="checkout whose code runs (default: this)")
    r.add_argument("--only", default=None, metavar="NAME,...", help=f"cases to run (default all: {', '.join(CASES)})")
    c = sub.add_parser("compare", help="compare two recorded directories byte for byte")
    c.add_argument("dir_a", type=Path)
    c.add_argument("dir_b", type=Path)
    args = p.parse_args(argv)
    if args.cmd == "record":
        names = args.only.split(",") if args.only else list(CASES)
        unknown = [n for n in names if n not in CASES]
        if unknown:
            p.error(f"unknown case(s) {', '.join(unknown)} (known: {', '.join(CASES)})")
        return record(args.dir, args.duration, args.repo.resolve(), names)
    return compare(args.dir_a, args.dir_b)


if __name__ == "__main__":
    sys.exit(main())
