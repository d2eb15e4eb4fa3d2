"""The fusion-attempt ring: every fusion attempt's record, kept until the firmware drains it.

The status array (core/status.py) holds one record per measurement kind, the *last* attempt. Several
attempts of one kind can happen inside one estimator call (the delayed horizon fuses everything that
is due), so the innovation log (PX4's ``estimator_aid_src_*`` topics, firmware_sim/innovation_log.py)
cannot sample it from Python. Instead each filter's compiled fusion path calls ``attempt_capture``
after every attempt, which appends a copy of the record that moved to a fixed-size ring:

* ``att``: ``capacity`` records of ``status.attempt_dtype(float dtype)`` (the filter's float dtype,
  so float32 kernels copy float32 values). In a packed filter it is a view of int64 words of ``ib``
  (``attempt_words``), like the status array.
* ``ah``: int64 head (``AH_LEN``): records written (``AH_WRITE``) and drained (``AH_READ``), both
  running totals (slot = total mod capacity); attempts lost to a full ring (``AH_OVERFLOW``); attempts
  not captured one by one (``AH_UNLOGGED``: a record moved by more than one attempt between two
  captures; zero by construction, counted so a test can say so); and per kind the attempts already
  captured (``AH_SEEN + kind``, n_fused + n_rejected of the status record).

An attempt is what the status counters count: ``attempt_capture`` appends a row for a kind exactly
when that record's n_fused + n_rejected moved, so the ring's rows per kind equal the report's
fused + rejected counts whatever path made the attempt (the ESKF's magnetic-heading fallback fuses a
``mag`` sample as ``heading``, the MEKF's window tilt is a ``gravity`` attempt, a skipped sample is
none). Fields an attempt did not reach are NaN in its row (the status record keeps the previous
attempt's there): a non-finite input has no innovation, variance, NIS or test ratio; a covariance
that is not positive definite no NIS or test ratio; the MEKF's specific-force norm gate no variance
or NIS (its test ratio is the norm test's, |‖f‖ − ‖ĥ‖| / gate).

Nothing here allocates; a full ring drops the new row and counts it (the firmware drains long
before: ``ATTEMPT_RING_LEN`` is ~9 s of attempts at the default sensor rates, and it drains at half).
Draining (``drain_ring``) runs in Python, outside the 1 kHz kernels, in two slice copies.
"""

import numpy as np
from numba import njit, types
from numba.extending import overload

from estimator.core.status import (
    FUSE_REJECT_ACCEL_NORM,
    FUSE_REJECT_NONFINITE,
    FUSE_REJECT_NOT_PD,
    MAX_MEAS_DIM,
    MEAS_KINDS,
    attempt_dtype,
)

ATTEMPT_RING_LEN = 1024      # records; the default run makes ~110 attempts/s (GNSS 2 × 5 Hz, baro and mag 50 Hz)
AH_WRITE, AH_READ, AH_OVERFLOW, AH_UNLOGGED, AH_SEEN = range(5)
AH_LEN = AH_SEEN + len(MEAS_KINDS)

AT32 = attempt_dtype(np.float32)
AT64 = attempt_dtype(np.float64)


def attempt_words(capacity: int, float_dtype) -> int:
    """int64 words that hold ``capacity`` attempt records of the given float dtype."""
    ad = attempt_dtype(float_dtype)
    assert ad.itemsize % 8 == 0
    return capacity * (ad.itemsize // 8)


def attempt_view(raw, like):
    """The attempt records stored in the int64 words ``raw``, typed for ``like``'s float dtype."""
    return raw.view(attempt_dtype(like.dtype))


@overload(attempt_view, jit_options={"_nrt": True})
def _attempt_view_ov(raw, like):
    if like.dtype == types.float32:
        return lambda raw, like: raw.view(AT32)
    return lambda raw, like: raw.view(AT64)


@njit(cache=True, inline="always")
def attempt_put(att, ah, rec, kind):
    """Append status record ``rec`` (of kind ``kind``) as one attempt; a full ring counts it lost."""
    w = ah[AH_WRITE]
    cap = att.shape[0]
    if w - ah[AH_READ] >= cap:
        ah[AH_OVERFLOW] += 1
        return
    a = att[w % cap]
    flags = rec.flags
    nan = np.nan                         # cast to the record's float dtype on store (no arithmetic)
    a.t_us = rec.t_us
    a.kind = kind
    a.dim = rec.dim
    a.flags = flags
    a.fused = 1 if rec.fused else 0
    no_innov = (flags & FUSE_REJECT_NONFINITE) != 0
    no_nis = no_innov or (flags & (FUSE_REJECT_NOT_PD | FUSE_REJECT_ACCEL_NORM)) != 0
    no_var = no_innov or (flags & FUSE_REJECT_ACCEL_NORM) != 0
    for i in range(MAX_MEAS_DIM):
        a.innov[i] = nan if no_innov else rec.innov[i]
        a.innov_var[i] = nan if no_var else rec.innov_var[i]
    a.nis = nan if no_nis else rec.nis
    a.test_ratio = nan if (no_nis and (flags & FUSE_REJECT_ACCEL_NORM) == 0) else rec.test_ratio
    ah[AH_WRITE] = w + 1


@njit(cache=True, inline="always")
def attempt_capture(att, ah, st):
    """After a fusion attempt: append every status record whose attempt count moved (one row each;
    a record that moved by more than one attempt is counted in ``AH_UNLOGGED`` for the rest)."""
    for k in range(st.shape[0]):
        rec = st[k]
        n = rec.n_fused + rec.n_rejected
        d = n - ah[AH_SEEN + k]
        if d > 0:
            ah[AH_SEEN + k] = n
            if d > 1:
                ah[AH_UNLOGGED] += d - 1
            attempt_put(att, ah, rec, k)


def drain_ring(att: np.ndarray, ah: np.ndarray, out: np.ndarray) -> int:
    """Move the pending attempts, oldest first, into ``out[:n]`` (same dtype; as many as fit) and
    return n. Two slice copies; nothing is allocated."""
    w, r = int(ah[AH_WRITE]), int(ah[AH_READ])
    n = min(w - r, out.shape[0])
    if n <= 0:
        return 0
    cap = att.shape[0]
    i0 = r % cap
    k = min(n, cap - i0)
    out[:k] = att[i0:i0 + k]
    if n > k:
        out[k:n] = att[:n - k]
    ah[AH_READ] = r + n
    return n


def ring_counters(ah: np.ndarray) -> dict[str, int]:
    """The ring's loss counters for a filter's ``counters()``: both stay 0 in a healthy run."""
    return {"n_attempt_overflow": int(ah[AH_OVERFLOW]), "n_attempt_unlogged": int(ah[AH_UNLOGGED])}


class AttemptRing:
    """A ring owned outside a packed buffer (the UKF-M's Python fusion path, tests): ``att``, ``ah``."""

    def __init__(self, float_dtype=np.float64, capacity: int = ATTEMPT_RING_LEN):
        self.att = np.zeros(capacity, attempt_dtype(float_dtype))
        self.ah = np.zeros(AH_LEN, np.int64)

    def capture(self, st: np.ndarray) -> None:
        attempt_capture_py(self.att, self.ah, st)

    def drain(self, out: np.ndarray) -> int:
        return drain_ring(self.att, self.ah, out)


@njit(cache=True)
def attempt_capture_py(att, ah, st):
    """``attempt_capture`` as a compiled call from Python."""
    attempt_capture(att, ah, st)


@njit(cache=True)
def bench_capture(att, ah, st, n):
    """``n`` attempts of kind 0 captured (and drained by moving the read counter): the ring's own cost
    for tools/bench_innovations.py."""
    for _ in range(n):
        st[0].n_fused += 1
        attempt_capture(att, ah, st)
        ah[AH_READ] = ah[AH_WRITE]
