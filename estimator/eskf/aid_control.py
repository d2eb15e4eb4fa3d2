"""Aiding control of the ESKF family (EKF2's ``control_status`` and its GNSS / mag control). Numba.

A filter whose model is smaller than the sensors' errors (the 15-state ESKF has no hard-iron or
GNSS Gauss-Markov states) or that met a fault it cannot model must degrade, not run away: once
its χ² gate has rejected an aid source for a sustained time, the gate would otherwise keep
rejecting the very measurement that could bring it back. As PX4 EKF2 does, per aid source:

GNSS position / velocity (EKF2 ``resetHorizontalPositionToGnss`` / ``resetVelocityToGnss`` when
``_time_last_hor_pos_fuse`` is older than ``reset_timeout``)
  * continue: a fusion passed the gate → ``t_pos_aid_us`` / ``t_vel_aid_us`` ← its sample time;
  * reset: a gate rejection more than ``gnss_reset_timeout_us`` after the last fusion or reset →
    the horizon state is reset to the fix at the fix's sample time (horizontal position, the
    3-D velocity), with the fix's variance, and counted (``n_pos_reset``, ``n_vel_reset``).

Magnetometer (EKF2 ``mag_3D`` → ``mag_hdg`` → ``mag_fault``), mode in ``iv[mag_mode]``
  * 3-D: the field is fused as usual; a gate rejection more than ``mag_fault_timeout_us`` after the
    last fusion → heading-only fusion (``n_mag_heading``);
  * heading: the same sample is fused as a magnetic heading (``mag_heading_model``: levelled inside
    the model, so no tilt information), variance σ_ψ² = r / B_h² (B_h: the world model's horizontal
    field), status row ``heading``; sustained rejection again → none (``n_mag_off``, mag fault);
  * in either fallback mode every sample's 3-D innovation is still tested (no update): once it
    passes the gate the filter returns to 3-D fusion (``n_mag_3d``), e.g. after a disturbance ends.

Reset algebra (error e = x_true ⊟ x̂, measurement z = h(x) + w, w ~ N(0, diag r)): the nominal
block is moved so that the innovation is zero, x̂_b ← x̂_b + y_b (the model is linear in v and p).
Its error is then −w (minus the GNSS Gauss-Markov error δb_gnss for position when the layout has
one): its rows and columns of P become −P[δb_gnss, :] (or 0, EKF2's uncorrelated reset) and its
block diag(r) (+ P[δb_gnss, δb_gnss]). The Kahan compensation of the reset components is cleared.
The caller's output predictor follows (the horizon state changed, so it is re-propagated).

Every function is allocation-free and dtype-generic (float32 / float64 from the array dtype).
"""

import numpy as np
from numba import njit

from estimator.core.layout import BLK_COMP, BLK_GNSSB, BLK_POS, BLK_VEL
from estimator.core.params import (
    IV_GNSS_RESET_TO,
    IV_MAG_FAULT_TO,
    IV_MAG_MODE,
    IV_N_MAG_3D,
    IV_N_MAG_HDG,
    IV_N_MAG_OFF,
    IV_N_POS_RESET,
    IV_N_VEL_RESET,
    IV_T_AID_RESET,
    IV_T_MAG_AID,
    IV_T_POS_AID,
    IV_T_VEL_AID,
    PRM_MAG_N,
)
from estimator.core.status import FUSE_OK, FUSE_REJECT_GATE, MEAS_GNSS_POS, MEAS_GNSS_VEL, MEAS_HEADING, MEAS_MAG
from estimator.core.update import cholesky_inplace, innovation_cov, innovation_nis, kalman_update
from estimator.eskf.iterated_update import inject
from estimator.models.gnss_pos import gnss_pos_model
from estimator.models.gnss_vel import gnss_vel_model
from estimator.models.heading import mag_heading_model
from estimator.models.mag import mag_model

MAG_3D, MAG_HDG, MAG_OFF = 0, 1, 2
MAG_MODES = ("3d", "heading", "off")
FUSE_SKIPPED_MAG_OFF = -2      # fusion code of a sample not fused because the magnetometer is off

# Compile time: the functions below are inlined into their one compiled caller (eskf.kernels
# _fuse_controlled), except mag_fallback_fuse, which is compiled once on its own (see the note
# above eskf.kernels.work_shape).


@njit(cache=True, inline="always")
def aid_start(iv, t_us):
    """Start every aid source's timer at the filter's start time and fuse the field in 3-D."""
    iv[IV_T_POS_AID] = t_us
    iv[IV_T_VEL_AID] = t_us
    iv[IV_T_MAG_AID] = t_us
    iv[IV_MAG_MODE] = MAG_3D


@njit(cache=True, inline="always")
def _timed_out(iv, slot_t, slot_timeout, t_us):
    to = iv[slot_timeout]
    return to > 0 and t_us - iv[slot_t] > to


@njit(cache=True, inline="always")
def reset_to_gnss(x, P, prm, lay, kind, z, r, y, Hc, hcols, R):
    """Reset the horizontal position (``kind`` gnss_pos) or the velocity (gnss_vel) of the horizon
    state ``x, P`` to the fix z (NED, m or m/s) with variances r (module docstring). y (≥3), Hc
    (≥3 × ≥9), hcols (≥9), R (3×3): scratch of the measurement model."""
    if kind == MEAS_GNSS_POS:
        gnss_pos_model(x, lay, prm, z, y, Hc, hcols, R)
        ix, ex, nr, cofs = lay[2 * BLK_POS], lay[2 * BLK_POS + 1], 2, 7
        eb = lay[2 * BLK_GNSSB + 1]
    else:
        gnss_vel_model(x, lay, prm, z, y, Hc, hcols, R)
        ix, ex, nr, cofs = lay[2 * BLK_VEL], lay[2 * BLK_VEL + 1], 3, 4
        eb = -1
    zero = x.dtype.type(0.0)
    c = x[lay[2 * BLK_COMP]:]
    for i in range(nr):
        x[ix + i] += y[i]
        c[cofs + i] = zero
    n = P.shape[0]
    for i in range(nr):        # cross-covariances: −P[δb_gnss, :] or none
        e = ex + i
        for j in range(n):
            if j >= ex and j < ex + nr:
                continue
            v = -P[eb + i, j] if eb >= 0 else zero
            P[e, j] = v
            P[j, e] = v
    for i in range(nr):
        for k in range(nr):
            v = P[eb + i, eb + k] if eb >= 0 else zero
            if i == k:
                v += r[i]
            P[ex + i, ex + k] = v


@njit(cache=True, inline="always")
def gnss_control(x, P, prm, lay, iv, kind, t_us, z, r, code, y, Hc, hcols, R):
    """After a GNSS position / velocity fusion attempt with result ``code``: continue or reset.
    Returns 1 if the state was reset, else 0."""
    slot = IV_T_POS_AID if kind == MEAS_GNSS_POS else IV_T_VEL_AID
    if code == FUSE_OK:
        iv[slot] = t_us
        return 0
    if code != FUSE_REJECT_GATE or not _timed_out(iv, slot, IV_GNSS_RESET_TO, t_us):
        return 0
    reset_to_gnss(x, P, prm, lay, kind, z, r, y, Hc, hcols, R)
    iv[slot] = t_us
    iv[IV_T_AID_RESET] = t_us
    iv[IV_N_POS_RESET if kind == MEAS_GNSS_POS else IV_N_VEL_RESET] += 1
    return 1


@njit(cache=True, inline="always")
def mag_control(iv, kind, t_us, code):
    """After a 3-D (``kind`` mag) or heading fusion attempt: continue, or fall back one mode."""
    if code == FUSE_OK:
        iv[IV_T_MAG_AID] = t_us
        return
    if code != FUSE_REJECT_GATE or not _timed_out(iv, IV_T_MAG_AID, IV_MAG_FAULT_TO, t_us):
        return
    iv[IV_T_MAG_AID] = t_us
    iv[IV_T_AID_RESET] = t_us
    if kind == MEAS_MAG:
        iv[IV_MAG_MODE] = MAG_HDG
        iv[IV_N_MAG_HDG] += 1
    else:
        iv[IV_MAG_MODE] = MAG_OFF
        iv[IV_N_MAG_OFF] += 1


@njit(cache=True, inline="always")
def mag3d_passes(x, P, prm, lay, z, r, gate, HP, G, S, Hc, hcols, R, u, y):
    """True if the 3-D field sample z (variances r) passes the χ² gate at the state (x, P); nothing
    is updated. Work arrays as ``update.kalman_update``'s."""
    m, nh = mag_model(x, lay, prm, z, y, Hc, hcols, R)
    innovation_cov(P, Hc, hcols, nh, r, m, P.dtype.type(1.0), HP, G, S)
    if not cholesky_inplace(S, m):
        return False
    ratio = innovation_nis(S, m, y, u) / (gate * gate)
    return ratio <= P.dtype.type(1.0)


@njit(cache=True)
def mag_fallback_fuse(x, P, prm, lay, st, iv, hcols, t_us, z, r, gate, var_min, var_max,
                      HP, Kt, Bt, S, G, Hc, R, u, y, dx):
    """One magnetometer sample (3-D field z, gauss; variances r, gauss², overwritten) while the
    filter is in a fallback mode: back to 3-D if its innovation passes (returns −1: the caller fuses
    it as usual), else fused as a heading (the FUSE_* code) or skipped (FUSE_SKIPPED_MAG_OFF)."""
    if mag3d_passes(x, P, prm, lay, z, r, gate, HP, G, S, Hc, hcols, R, u, y):
        iv[IV_MAG_MODE] = MAG_3D
        iv[IV_T_MAG_AID] = t_us
        iv[IV_N_MAG_3D] += 1
        return -1
    if iv[IV_MAG_MODE] == MAG_OFF:
        return FUSE_SKIPPED_MAG_OFF
    m, nh = mag_heading_model(x, lay, prm, z, y, Hc, hcols, R)
    bh2 = prm[PRM_MAG_N] * prm[PRM_MAG_N] + prm[PRM_MAG_N + 1] * prm[PRM_MAG_N + 1]
    r[0] = r[0] / bh2          # σ_ψ² = σ_field² / B_h² (rad²)
    # np.int64(): plain integers, not the model's literal constants, so this call shares the one
    # compiled kalman_update of fuse_one (a literal argument would compile a second copy)
    code = kalman_update(P, y, Hc, hcols, np.int64(nh), r, np.int64(m), gate, var_min, var_max, dx, S, G, HP, Kt,
                         Bt, u, st, np.int64(MEAS_HEADING), t_us)
    if code == FUSE_OK:
        inject(x, dx, P, lay)
        rec = st[MEAS_HEADING]
        rec.n_iter = 1
        rec.iter_sum += 1
    mag_control(iv, MEAS_HEADING, t_us, code)
    return code


@njit(cache=True, inline="always")
def is_gnss(kind):
    return kind == MEAS_GNSS_POS or kind == MEAS_GNSS_VEL
