"""Fusion status records (PX4 ``EstimatorAidSource`` style) and measurement kinds.

One record per measurement kind, filled on every fusion attempt. Stored as an aligned numpy
structured array so compiled kernels write it in place; times are int64 µs.
"""

import numpy as np

# Measurement kinds: the row of the status array and the tag in the measurement queue.
MEAS_KINDS = ("gnss_pos", "gnss_vel", "baro", "mag", "heading", "gravity")
MEAS = {name: i for i, name in enumerate(MEAS_KINDS)}
MEAS_GNSS_POS, MEAS_GNSS_VEL, MEAS_BARO, MEAS_MAG, MEAS_HEADING, MEAS_GRAVITY = range(len(MEAS_KINDS))
MEAS_DIM = {"gnss_pos": 3, "gnss_vel": 3, "baro": 1, "mag": 3, "heading": 1, "gravity": 3}
MAX_MEAS_DIM = 6

# Status bits of one fusion attempt (``flags``), also returned by the update kernel.
FUSE_OK = 0
FUSE_REJECT_NONFINITE = 1      # NaN/Inf in z, R, H or the prediction: state untouched
FUSE_REJECT_GATE = 2           # χ² gate: test_ratio > 1
FUSE_REJECT_NOT_PD = 4         # innovation covariance not positive definite
FUSE_REJECT_NUMERIC = 8        # the update produced non-finite numbers: state untouched
FUSE_REJECT_ACCEL_NORM = 16    # MEKF tilt: |‖f‖ − ‖ĥ‖| beyond the specific-force norm gate

def status_dtype(float_dtype=np.float64) -> np.dtype:
    """The fusion-status record with float fields in the filter's dtype (float32 kernels write it
    without float64 arithmetic)."""
    f = np.dtype(float_dtype)
    return np.dtype(
        [
            ("innov", f, (MAX_MEAS_DIM,)),        # y = z - h(x̂)
            ("innov_var", f, (MAX_MEAS_DIM,)),    # diag(S)
            ("test_ratio", f),                    # NIS / gate_sigma²; > 1 is rejected
            ("nis", f),                           # yᵀ S⁻¹ y
            ("dim", np.int64),
            ("fused", np.bool_),
            ("rejected", np.bool_),
            ("flags", np.int64),
            ("t_us", np.int64),                   # sample time the last attempt was made at
            ("t_fused_us", np.int64),             # sample time of the last successful fusion
            ("n_fused", np.int64),
            ("n_rejected", np.int64),
            ("n_nonfinite", np.int64),
            ("nis_sum", f),                       # for the mean NIS of a run
            ("n_iter", np.int64),                 # ESKF: update steps of the last fusion (iterated: ≥ 1)
            ("iter_sum", np.int64),               # ESKF: update steps summed over the fused measurements
        ],
        align=True,
    )


FUSION_STATUS = status_dtype(np.float64)


def attempt_dtype(float_dtype=np.float64) -> np.dtype:
    """One fusion attempt as the attempt ring keeps it (core/attempts.py): the status record's
    per-attempt fields, floats in the filter's dtype. Every field is 8-byte aligned and the size a
    multiple of 8, so the ring lives in int64 words of a packed buffer like the status array.

    ``kind`` is the MEAS_KINDS index, ``fused`` 1 or 0, ``flags`` the FUSE_* bits; fields the
    attempt did not reach are NaN (see ``attempts.attempt_put``)."""
    f = np.dtype(float_dtype)
    return np.dtype(
        [
            ("innov", f, (MAX_MEAS_DIM,)),        # y = z - h(x̂), first ``dim`` used
            ("innov_var", f, (MAX_MEAS_DIM,)),    # diag(S)
            ("test_ratio", f),                    # NIS / gate_sigma² (MEKF norm gate: |Δ‖f‖| / gate)
            ("nis", f),                           # yᵀ S⁻¹ y
            ("t_us", np.int64),                   # the measurement's sample time
            ("kind", np.int64),
            ("dim", np.int64),
            ("flags", np.int64),
            ("fused", np.int64),
        ],
        align=True,
    )


def new_status(float_dtype=np.float64) -> np.ndarray:
    st = np.zeros(len(MEAS_KINDS), dtype=status_dtype(float_dtype))
    st["t_fused_us"] = -1
    st["t_us"] = -1
    return st
