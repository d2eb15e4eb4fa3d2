"""The IMU record of a real log for ``kfsitl allan FILE``, and its static stretch.

:func:`read_imu` reads a PX4 ULog through the replay package's reader (replay/ulog_reader.py: ``vehicle_imu``
delta angle / velocity over their interval when logged at the IMU rate, else ``sensor_combined``), or a CSV
with the header ``t_us,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z`` (any column order; t_us integer µs,
gyro in rad/s, accel in m/s², body axes). It returns an :class:`ImuRecord`.

:func:`static_stretch` finds the longest run of consecutive ``BLOCK_S`` blocks in which the vehicle is still:
in each block the spread of the gyro norm and of the accelerometer norm stays under ``GYRO_NORM_STD_MAX_RPS``
and ``ACCEL_NORM_STD_MAX_MPS2``, no sample gap exceeds ``GAP_FACTOR`` × the median interval, and from one block
to the next the mean gyro and accelerometer vectors move by less than ``GYRO_STEP_MAX_RPS`` and
``ACCEL_STEP_MAX_MPS2``, and the mean accelerometer vector from the stretch's first block's by less than
``ACCEL_DRIFT_MAX_MPS2`` (a slow tilt keeps the norms and every step small, but turns gravity in the body
axes). The gyro's mean may drift (its bias does, with temperature); a slow turn about the vertical is
indistinguishable from a gyro bias and harms no axis's Allan curve.
A stretch shorter than ``MIN_STATIC_S`` is no stretch.

Every problem with the file is an :class:`AllanFileError` (a ``ValueError``) with one line.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CSV_COLUMNS = ("t_us", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z")
BLOCK_S = 1.0
GYRO_NORM_STD_MAX_RPS = 0.05        # hand-held motion is ≥ 0.2 rad/s; a still MEMS gyro's noise is ~0.01
ACCEL_NORM_STD_MAX_MPS2 = 0.3
GYRO_STEP_MAX_RPS = 0.02
ACCEL_STEP_MAX_MPS2 = 0.15          # ≈ 0.9° of tilt between two 1 s blocks
ACCEL_DRIFT_MAX_MPS2 = 0.2          # from the stretch's first block (≈ 1.2° of tilt): a slow tilt's steps are small
GAP_FACTOR = 10.0                   # a dropout; SITL logs jitter by up to ~7 intervals
MIN_STATIC_S = 4.0
MIN_SAMPLES = 50


class AllanFileError(ValueError):
    """A log that ``kfsitl allan FILE`` cannot read or analyse; ``str`` is one line."""


@dataclass
class ImuRecord:
    """IMU samples of one log: ``t_us`` (n,) int64 increasing, ``gyro_rps`` and ``accel_mps2`` (n, 3) body axes."""

    path: str
    source: str                     # "csv", or the ULog topic (vehicle_imu / sensor_combined)
    t_us: np.ndarray
    gyro_rps: np.ndarray
    accel_mps2: np.ndarray

    def rate_hz(self) -> float:
        return (len(self.t_us) - 1) / ((self.t_us[-1] - self.t_us[0]) * 1e-6)

    def span_s(self) -> float:
        return (self.t_us[-1] - self.t_us[0]) * 1e-6


def read_imu(path: str) -> ImuRecord:
    p = Path(path)
    if not p.is_file():
        raise AllanFileError(f"{path}: no such file")
    if p.stat().st_size == 0:
        raise AllanFileError(f"{path}: the file is empty")
    rec = _read_ulog(p) if p.suffix.lower() == ".ulg" else _read_csv(p)
    _check(rec)
    return rec


def _read_ulog(p: Path) -> ImuRecord:
    from replay.ulog_reader import LogError, read_log

    try:
        log = read_log(p)
    except LogError as e:
        raise AllanFileError(str(e)) from None
    imu = log.imu
    return ImuRecord(str(p), f"ULog {imu.source}", np.asarray(imu.t_us, np.int64),
                     np.asarray(imu.cols["gyro_rps"], float), np.asarray(imu.cols["accel_mps2"], float))


def _read_csv(p: Path) -> ImuRecord:
    try:
        with p.open(encoding="utf-8") as f:
            header = [h.strip() for h in f.readline().strip().split(",")]
            missing = [c for c in CSV_COLUMNS if c not in header]
            if missing:
                raise AllanFileError(f"{p}: not an IMU CSV: the header needs {','.join(CSV_COLUMNS)} "
                                     f"(missing {', '.join(missing)}; got {','.join(header)[:80]!r})")
            with warnings.catch_warnings():     # "input contained no data": said below, in one line
                warnings.simplefilter("ignore", UserWarning)
                data = np.loadtxt(f, delimiter=",", ndmin=2, dtype=float)
    except UnicodeDecodeError:
        raise AllanFileError(f"{p}: not a text CSV (nor a .ulg ULog)") from None
    except ValueError as e:
        raise AllanFileError(f"{p}: unreadable CSV row ({(str(e).splitlines() or [''])[0]})") from None
    if data.size == 0:
        raise AllanFileError(f"{p}: no data rows after the header")
    if data.shape[1] != len(header):
        raise AllanFileError(f"{p}: {data.shape[1]} columns per row, {len(header)} in the header")
    col = {name: data[:, header.index(name)] for name in CSV_COLUMNS}
    bad = ~np.isfinite(data[:, [header.index(c) for c in CSV_COLUMNS]]).all(axis=1)
    if bad.any():
        raise AllanFileError(f"{p}: {int(bad.sum())} row(s) with NaN or infinite values (first at data row "
                             f"{int(np.flatnonzero(bad)[0]) + 1})")
    t = col["t_us"]
    if np.any(t != np.round(t)):
        raise AllanFileError(f"{p}: t_us must be whole microseconds")
    return ImuRecord(str(p), "csv", t.astype(np.int64), np.column_stack([col[f"gyro_{a}"] for a in "xyz"]),
                     np.column_stack([col[f"accel_{a}"] for a in "xyz"]))


def _check(rec: ImuRecord) -> None:
    n = len(rec.t_us)
    if n < MIN_SAMPLES:
        raise AllanFileError(f"{rec.path}: {n} IMU samples; at least {MIN_SAMPLES} are needed")
    if not (np.isfinite(rec.gyro_rps).all() and np.isfinite(rec.accel_mps2).all()):
        raise AllanFileError(f"{rec.path}: the IMU data hold NaN or infinite values")
    if np.any(np.diff(rec.t_us) <= 0):
        raise AllanFileError(f"{rec.path}: t_us must increase strictly")


def _blocks(rec: ImuRecord) -> tuple[np.ndarray, dict]:
    """Block boundaries (sample indices) and per-block statistics."""
    t = rec.t_us
    edges_us = np.arange(t[0], t[-1] + 1, int(BLOCK_S * 1e6))
    idx = np.searchsorted(t, edges_us)
    med_dt = float(np.median(np.diff(t)))
    stats = {k: [] for k in ("still", "g_mean", "a_mean")}
    gn, an = np.linalg.norm(rec.gyro_rps, axis=1), np.linalg.norm(rec.accel_mps2, axis=1)
    for i0, i1 in zip(idx[:-1], idx[1:], strict=True):
        if i1 - i0 < 3:
            stats["still"].append(False)
            stats["g_mean"].append(np.full(3, np.nan))
            stats["a_mean"].append(np.full(3, np.nan))
            continue
        gap = np.max(np.diff(t[i0:i1])) > GAP_FACTOR * med_dt
        still = (not gap and gn[i0:i1].std() <= GYRO_NORM_STD_MAX_RPS and an[i0:i1].std() <= ACCEL_NORM_STD_MAX_MPS2)
        stats["still"].append(bool(still))
        stats["g_mean"].append(rec.gyro_rps[i0:i1].mean(axis=0))
        stats["a_mean"].append(rec.accel_mps2[i0:i1].mean(axis=0))
    return idx, {k: np.array(v) for k, v in stats.items()}


def static_stretch(rec: ImuRecord) -> tuple[int, int]:
    """Sample indices ``[i0, i1)`` of the longest still stretch (see the module docstring)."""
    idx, st = _blocks(rec)
    best, start = (0, 0), None
    n_blocks = len(st["still"])
    for b in range(n_blocks + 1):
        joins = (b < n_blocks and st["still"][b] and start is not None
                 and np.linalg.norm(st["g_mean"][b] - st["g_mean"][b - 1]) <= GYRO_STEP_MAX_RPS
                 and np.linalg.norm(st["a_mean"][b] - st["a_mean"][b - 1]) <= ACCEL_STEP_MAX_MPS2
                 and np.linalg.norm(st["a_mean"][b] - st["a_mean"][start]) <= ACCEL_DRIFT_MAX_MPS2)
        if joins:
            continue
        if start is not None and b - start > best[1] - best[0]:
            best = (start, b)
        start = b if b < n_blocks and st["still"][b] else None
    if best[1] - best[0] < MIN_STATIC_S / BLOCK_S:
        raise AllanFileError(f"{rec.path}: no static stretch of at least {MIN_STATIC_S:g} s (gyro-norm spread "
                             f"≤ {GYRO_NORM_STD_MAX_RPS} rad/s and accelerometer-norm spread ≤ "
                             f"{ACCEL_NORM_STD_MAX_MPS2} m/s² per {BLOCK_S:g} s); choose one with --from/--to")
    return int(idx[best[0]]), int(idx[best[1]])


def chosen_stretch(rec: ImuRecord, from_s: float | None, to_s: float | None) -> tuple[int, int, bool]:
    """``(i0, i1, automatic)``: ``--from/--to`` (seconds after the first sample) if given, else the static stretch."""
    if from_s is None and to_s is None:
        return (*static_stretch(rec), True)
    t_s = (rec.t_us - rec.t_us[0]) * 1e-6
    a = 0.0 if from_s is None else from_s
    b = t_s[-1] if to_s is None else to_s
    if b <= a:
        raise AllanFileError(f"--to {b:g} must be after --from {a:g}")
    i0, i1 = int(np.searchsorted(t_s, a)), int(np.searchsorted(t_s, b, side="right"))
    if (i1 - i0) < MIN_SAMPLES or (t_s[i1 - 1] - t_s[i0]) < MIN_STATIC_S:
        raise AllanFileError(f"--from {a:g} --to {b:g}: the window holds {max(0, i1 - i0)} samples; at least "
                             f"{MIN_STATIC_S:g} s of the log's {t_s[-1]:.1f} s are needed")
    return i0, i1, False
