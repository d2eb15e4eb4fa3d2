"""The one shared Kalman update: gate, Joseph form, symmetrise, variance limits, NaN guards.

Every measurement model produces an innovation ``y`` (m), a compact Jacobian ``Hc`` (m × nh)
whose columns are the error-state indices ``hcols`` (nh), and diagonal noise variances ``r``.
``kalman_update`` then computes (textbook names, FilterPy-style)::

    S  = H P Hᵀ + R                  (Cholesky in place, m ≤ 6; never inv)
    K  = P Hᵀ S⁻¹                   (solved column by column)
    dx = K y
    P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ      (Joseph form, evaluated in factored form)
    P⁺ symmetric by construction: its upper triangle is evaluated and mirrored; then per-index
    variance floors and ceilings on the diagonal.

P is written only after every ingredient of P⁺ was checked finite, so a bad measurement never
touches the state. Test ratio = NIS / gate_sigma² (for m = 1 this is
PX4's ``innovation² / (gate² · S)``).
"""

import numpy as np
from numba import njit

from estimator.core.status import (
    FUSE_OK,
    FUSE_REJECT_GATE,
    FUSE_REJECT_NONFINITE,
    FUSE_REJECT_NOT_PD,
    FUSE_REJECT_NUMERIC,
)


@njit(cache=True, inline="always")   # small: inlined into each caller (see kalman_update)
def cholesky_inplace(S, m):
    """Lower Cholesky factor of S[:m,:m] written into its lower triangle. False if not PD."""
    zero = S.dtype.type(0.0)
    for j in range(m):
        d = S[j, j]
        for k in range(j):
            d -= S[j, k] * S[j, k]
        if not (d > zero):
            return False
        d = np.sqrt(d)
        S[j, j] = d
        for i in range(j + 1, m):
            s = S[i, j]
            for k in range(j):
                s -= S[i, k] * S[j, k]
            S[i, j] = s / d
    return True


@njit(cache=True, inline="always")   # small: inlined into each caller (see kalman_update)
def cholesky_solve(L, m, b):
    """Solve (L Lᵀ) u = b in place (b has length ≥ m), L from ``cholesky_inplace``."""
    for i in range(m):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * b[k]
        b[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, m):
            s -= L[k, i] * b[k]
        b[i] = s / L[i, i]


@njit(cache=True, inline="always")   # small: inlined into each caller (see kalman_update)
def innovation_nis(L, m, y, u):
    """NIS yᵀ S⁻¹ y with S = L Lᵀ (``L`` from ``cholesky_inplace``, m × m); u (≥m) gets S⁻¹ y."""
    for i in range(m):
        u[i] = y[i]
    cholesky_solve(L, m, u)
    nis = L.dtype.type(0.0)
    for i in range(m):
        nis += y[i] * u[i]
    return nis


@njit(cache=True, inline="always")   # small: inlined into each caller (see kalman_update)
def innovation_cov(P, Hc, hcols, nh, r, m, s, HP, G, S):
    """HP = H P (m×n), G = s·H P Hᵀ and S = G + R (m×m) for the compact H (``Hc`` m×nh at columns
    ``hcols``) and diagonal R = diag(r); s scales P (s = 1: the plain update; s·a is then a exactly).

    Shapes (n = P.shape[0]; work arrays may be wider): Hc (≥m × ≥nh), hcols (≥nh) int, r (≥m),
    HP (≥m × ≥n), G, S (≥m × ≥m). H is sparse (identity-like position/bias columns, one nonzero
    per row): zero entries are skipped, which changes no value (P is finite, so 0·P adds an exact
    zero).
    """
    n = P.shape[0]
    zero = P.dtype.type(0.0)
    for i in range(m):          # row-wise axpys over contiguous rows of P
        hpi = HP[i]
        for j in range(n):
            hpi[j] = zero
        for c in range(nh):
            h = Hc[i, c]
            if h == zero:
                continue
            pr = P[hcols[c]]
            for j in range(n):
                hpi[j] += h * pr[j]
    for i in range(m):
        for k in range(m):
            a = zero
            for c in range(nh):
                a += HP[i, hcols[c]] * Hc[k, c]
            a = s * a
            G[i, k] = a
            S[i, k] = a
        S[i, i] += r[i]


@njit(cache=True)
def kalman_update(P, y, Hc, hcols, nh, r, m, gate_sigma, var_min, var_max,
                  dx, S, G, HP, Kt, Bt, u, st, kind, t_us):
    """Fuse one measurement; returns a FUSE_* code. On FUSE_OK ``dx`` holds K y and P is updated.

    Shapes (n = P.shape[0]; work arrays may be wider than needed): y, r, u (≥m); Hc (≥m × ≥nh);
    hcols (≥nh) int; var_min/var_max (n); S, G (≥6 × ≥6); HP, Kt, Bt (≥6 × ≥n).
    ``st`` is the status array; row ``kind`` is filled.

    The Joseph form is evaluated in factored form without an n×n temporary:
        A = (I − K H) P,   B = A Hᵀ = P Hᵀ − K (H P Hᵀ)        (exact for any K)
        P⁺ = A (I − K H)ᵀ + K R Kᵀ,  i.e. for j ≥ i
        P⁺[i,j] = P[i,j] − Σ_k K[i,k] HP[k,j] − Σ_k B[i,k] K[j,k] + Σ_k K[i,k] r_k K[j,k]
    Every ingredient (K, B, dx) is checked finite before P is written.
    """
    n = P.shape[0]
    zero = P.dtype.type(0.0)
    rec = st[kind]
    rec.t_us = t_us
    rec.dim = m
    rec.fused = False
    rec.rejected = True

    # --- NaN/Inf guard on the inputs ----------------------------------------------------
    ok = True
    for i in range(m):
        if not (np.isfinite(y[i]) and np.isfinite(r[i]) and r[i] > zero):
            ok = False
        for c in range(nh):
            if not np.isfinite(Hc[i, c]):
                ok = False
    if not ok:
        rec.flags = FUSE_REJECT_NONFINITE
        rec.n_rejected += 1
        rec.n_nonfinite += 1
        return FUSE_REJECT_NONFINITE

    # --- HP = H P (m×n), G = H P Hᵀ, S = G + R ----------------------------------------
    innovation_cov(P, Hc, hcols, nh, r, m, P.dtype.type(1.0), HP, G, S)
    for i in range(m):
        rec.innov[i] = y[i]
        rec.innov_var[i] = S[i, i]

    if not cholesky_inplace(S, m):
        rec.flags = FUSE_REJECT_NOT_PD
        rec.n_rejected += 1
        return FUSE_REJECT_NOT_PD

    # --- gate on the normalised innovation squared --------------------------------------
    nis = innovation_nis(S, m, y, u)
    ratio = nis / (gate_sigma * gate_sigma)
    rec.nis = nis
    rec.test_ratio = ratio
    if not np.isfinite(nis):
        rec.flags = FUSE_REJECT_NUMERIC
        rec.n_rejected += 1
        rec.n_nonfinite += 1
        return FUSE_REJECT_NUMERIC
    if ratio > P.dtype.type(1.0):
        rec.flags = FUSE_REJECT_GATE
        rec.n_rejected += 1
        return FUSE_REJECT_GATE

    # --- Kᵀ = S⁻¹ H P (m×n), dx = K y, Bᵀ = (P Hᵀ − K G)ᵀ ------------------------------
    finite = True
    for j in range(n):
        for i in range(m):
            u[i] = HP[i, j]
        cholesky_solve(S, m, u)
        d = zero
        for i in range(m):
            Kt[i, j] = u[i]
            d += u[i] * y[i]
        dx[j] = d
        for k in range(m):
            s = HP[k, j]
            for i in range(m):
                s -= u[i] * G[i, k]
            Bt[k, j] = s
            if not (np.isfinite(s) and np.isfinite(u[k])):
                finite = False
        if not np.isfinite(d):
            finite = False
    if not finite:
        rec.flags = FUSE_REJECT_NUMERIC
        rec.n_rejected += 1
        rec.n_nonfinite += 1
        return FUSE_REJECT_NUMERIC

    # --- Joseph form, upper triangle, mirrored (symmetric by construction) --------------
    # Row i of the upper triangle runs over contiguous rows of Kt and HP; each element takes its
    # m terms in k order (the same sums as one axpy per k, in one pass over the row). m = 3 (GNSS,
    # mag) and m = 1 (baro, heading) are written out: an inner loop over k costs more than its work.
    if m == 3:
        k0, k1, k2 = Kt[0], Kt[1], Kt[2]
        h0, h1, h2 = HP[0], HP[1], HP[2]
        r0, r1, r2 = r[0], r[1], r[2]
        for i in range(n):
            pi = P[i]
            d0, d1, d2 = k0[i], k1[i], k2[i]
            c0 = r0 * d0 - Bt[0, i]
            c1 = r1 * d1 - Bt[1, i]
            c2 = r2 * d2 - Bt[2, i]
            for j in range(i, n):
                v = pi[j]
                v += c0 * k0[j] - d0 * h0[j]
                v += c1 * k1[j] - d1 * h1[j]
                v += c2 * k2[j] - d2 * h2[j]
                pi[j] = v
    elif m == 1:
        k0, h0, r0 = Kt[0], HP[0], r[0]
        for i in range(n):
            pi = P[i]
            d0 = k0[i]
            c0 = r0 * d0 - Bt[0, i]
            for j in range(i, n):
                pi[j] += c0 * k0[j] - d0 * h0[j]
    else:
        for i in range(n):
            pi = P[i]
            for k in range(m):
                c = r[k] * Kt[k, i] - Bt[k, i]
                d = Kt[k, i]
                kr = Kt[k]
                hr = HP[k]
                for j in range(i, n):
                    pi[j] += c * kr[j] - d * hr[j]
    for j in range(1, n):       # mirror row by row: unit-stride stores, strided loads
        pj = P[j]
        for i in range(j):
            pj[i] = P[i, j]
    for i in range(n):
        if P[i, i] < var_min[i]:
            P[i, i] = var_min[i]
        elif P[i, i] > var_max[i]:
            P[i, i] = var_max[i]
    rec.flags = FUSE_OK
    rec.fused = True
    rec.rejected = False
    rec.t_fused_us = t_us
    rec.n_fused += 1
    rec.nis_sum += nis
    return FUSE_OK
