"""The innovation log: every fusion attempt of a run, written as ``innovations.csv`` at its end.

PX4 publishes an ``estimator_aid_src_*`` record per fusion; here the filter's compiled fusion path
appends each attempt's record to its attempt ring (estimator/core/attempts.py) and the estimator
task drains the ring into this log in batches (``EstimatorTask.drain_attempts``), so the 1 kHz loop
pays one comparison per sample and a slice copy every few hundred attempts.

The CSV (one row per attempt, in attempt order)::

    t_us,kind,fused,reason,test_ratio,nis,dim,innov_0,innov_1,innov_2,innov_var_0,innov_var_1,innov_var_2

* ``t_us``: the measurement's sample time (integer µs); ``kind``: a ``core.status.MEAS_KINDS`` name;
* ``fused``: 1 or 0; ``reason``: empty when fused, else the lowest set FUSE_REJECT_* bit's name
  (``nonfinite``, ``gate``, ``not_pd``, ``numeric``, ``accel_norm``);
* ``test_ratio`` (NIS / gate², > 1 is a gate rejection; for ``accel_norm`` the specific-force norm
  test's ratio) and ``nis`` as in the status record; ``dim``: the measurement dimension;
* ``innov_k`` / ``innov_var_k`` for k < dim, empty for unused axes and for values the attempt did not
  reach (a non-finite input has none).

Floats are written repr-exact in the filter's dtype (``%.17g`` float64, ``%.9g`` float32), so a
reader recovers the filter's numbers bit for bit.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from estimator.core.status import (
    FUSE_REJECT_ACCEL_NORM,
    FUSE_REJECT_GATE,
    FUSE_REJECT_NONFINITE,
    FUSE_REJECT_NOT_PD,
    FUSE_REJECT_NUMERIC,
    MEAS_KINDS,
    attempt_dtype,
)
from links.atomic_file import write_text

INNOVATIONS_FILE = "innovations.csv"
N_AXES = 3           # innovation columns: no fusion of a run's filters has more than 3 dimensions
HEADER = ("t_us,kind,fused,reason,test_ratio,nis,dim,"
          + ",".join(f"innov_{k}" for k in range(N_AXES)) + ","
          + ",".join(f"innov_var_{k}" for k in range(N_AXES)))
REASONS = ((FUSE_REJECT_NONFINITE, "nonfinite"), (FUSE_REJECT_GATE, "gate"), (FUSE_REJECT_NOT_PD, "not_pd"),
           (FUSE_REJECT_NUMERIC, "numeric"), (FUSE_REJECT_ACCEL_NORM, "accel_norm"))


def reason_name(flags: int) -> str:
    """The rejection reason of a status ``flags`` word: the lowest set FUSE_REJECT_* bit's name ('' for 0)."""
    for bit, name in REASONS:              # ascending bits
        if flags & bit:
            return name
    return "" if flags == 0 else f"flags_{flags}"


class InnovationLog:
    """Batches of drained attempt records, and the CSV writer.

    ``buffer`` is the drain target the estimator task hands the filter (``capacity`` records of
    ``attempt_dtype(float_dtype)``); ``take(n)`` keeps a copy of its first n rows.
    """

    def __init__(self, float_dtype, capacity: int):
        self.dtype = np.dtype(float_dtype)
        self.buffer = np.zeros(capacity, attempt_dtype(self.dtype))
        self._chunks: list[np.ndarray] = []
        self.rows = 0

    def take(self, n: int) -> None:
        if n > 0:
            self._chunks.append(self.buffer[:n].copy())
            self.rows += n

    def records(self) -> np.ndarray:
        """Every attempt taken so far, in attempt order (one structured array)."""
        if not self._chunks:
            return np.zeros(0, self.buffer.dtype)
        return np.concatenate(self._chunks)

    def fused_by_kind(self) -> dict[str, list]:
        """kind → [(innovation (dim,) float64, NIS)] of every fused attempt, in attempt order."""
        out: dict[str, list] = {k: [] for k in MEAS_KINDS}
        for r in self.records():
            if r["fused"]:
                out[MEAS_KINDS[int(r["kind"])]].append((np.array(r["innov"][:int(r["dim"])], float),
                                                        float(r["nis"])))
        return out

    def write_csv(self, path: Path) -> int:
        """Write ``innovations.csv`` (module docstring); returns the row count."""
        recs = self.records()
        fmt = "%.9g" if self.dtype == np.float32 else "%.17g"

        def num(v) -> str:
            v = float(v)
            return "" if math.isnan(v) else fmt % v

        lines = [HEADER]
        for r in recs.tolist():            # tuples in field order: innov, innov_var, test_ratio, nis, t_us, kind, ...
            innov, innov_var, ratio, nis, t_us, kind, dim, flags, fused = r
            d = min(int(dim), N_AXES)
            cells = [str(int(t_us)), MEAS_KINDS[int(kind)], str(int(fused)), "" if fused else reason_name(int(flags)),
                     num(ratio), num(nis), str(int(dim))]
            cells += [num(innov[k]) if k < d else "" for k in range(N_AXES)]
            cells += [num(innov_var[k]) if k < d else "" for k in range(N_AXES)]
            lines.append(",".join(cells))
        write_text(path, "\n".join(lines) + "\n")     # atomic: temp file + rename (links/atomic_file.py)
        return len(recs)

    def report(self) -> dict:
        return {"file": INNOVATIONS_FILE, "rows": self.rows}
