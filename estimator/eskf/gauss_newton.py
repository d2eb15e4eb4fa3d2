"""Iterated update: Gauss-Newton on the single-step MAP, on a manifold (IKFoM form).

For a prior x̄ (nominal, storage form) with tangent covariance P (n×n) and a measurement z with
noise covariance R (m×m), the single-step MAP minimises (He, Xu & Zhang 2021, eq. 27-28)::

    J(x) = ½ |x ⊟ x̄|²_{P⁻¹} + ½ |z ⊟ h(x)|²_{R⁻¹}

Each iterate x⁽ʲ⁾ is perturbed in its own tangent space, x = x⁽ʲ⁾ ⊞ δ, so

    x ⊟ x̄ ≈ d + A δ,   d = x⁽ʲ⁾ ⊟ x̄,   A = ∂((x⁽ʲ⁾ ⊞ δ) ⊟ x̄)/∂δ   (the correction Jacobian;
                                                                  J_r⁻¹(d) on SO(3), I on ℝⁿ)
    z ⊟ h(x) ≈ r − H δ,  r = z ⊟ h(x⁽ʲ⁾), H = ∂h(x⁽ʲ⁾ ⊞ δ)/∂δ

and the Gauss-Newton step solves (Aᵀ P⁻¹ A + Hᵀ R⁻¹ H) δ = −(Aᵀ P⁻¹ d − Hᵀ R⁻¹ r). The term
Aᵀ P⁻¹ d is the *prior shift*: dropping it (``shift=False``, a common bug) re-centres the prior on
every iterate and the fixed point leaves the MAP. The posterior covariance, in the tangent space
of the final iterate, is (Aᵀ P⁻¹ A + Hᵀ R⁻¹ H)⁻¹ = (I − K H) A⁻¹ P A⁻ᵀ (IKFoM).

Everything is whitened with Cholesky factors (P = L Lᵀ, R = L_R L_Rᵀ), never inverted:
e_p = L⁻¹ d, W_p = L⁻¹ A, e_r = L_R⁻¹ r, W_r = L_R⁻¹ H; J = ½(|e_p|² + |e_r|²), gradient
g = W_pᵀ e_p − W_rᵀ e_r, Gauss-Newton Hessian W_pᵀ W_p + W_rᵀ W_r.

Step control (``mode``):
  * ``IT_GN``: plain Gauss-Newton (the classic IEKF);
  * ``IT_LM``: Levenberg-Marquardt, Hessian + λI, with Nielsen's rule (accept when the gain ratio
    ρ > 0 and λ ← λ·max(1/3, 1 − (2ρ − 1)³), ν ← 2; otherwise λ ← λ·ν, ν ← 2ν); λ₀ = τ·max diag;
  * ``IT_ARMIJO``: backtracking line search, accept α when J(x ⊞ αδ) ≤ J(x) + c₁ α gᵀδ, else halve.
Convergence: max |applied step| < ``tol``; at most ``max_iter`` iterations (default 4; one
iteration = one accepted or rejected step).

Model interface: the loop is written in reverse-communication style (as ARPACK), so no compiled
function takes another function as an argument (numba then misses its on-disk cache). A model
file supplies three small njit functions and one driver loop::

    model(x, z, prm, r, H)         r = z ⊟ h(x) (m), H = ∂h(x ⊞ δ)/∂δ at δ = 0 (m×n)
    plus(x, dx, alpha, lay, out)   out = x ⊞ (alpha·dx)
    minus(x, x0, lay, d, A)        d = x ⊟ x0, A = ∂((x ⊞ δ) ⊟ x0)/∂δ at δ = 0

    code = it_start(xbar, P, R, opts, x, Wnn, Wn, LR, st, cost)
    while code == IT_EVAL:
        plus(x, Wn[2], st[ST_ALPHA], lay, xt)
        minus(xt, xbar, lay, Wn[3], Wnn[4])
        model(xt, z, prm, Wm[0], Wmn[0])
        code = it_advance(x, xt, opts, Wnn, Wn, Wm, Wmn, LR, st, cost)
    code = it_finish(code, Pout, Wnn, Wn, st)

(tests/iterated_models.py has four such drivers.) ``x`` always holds the accepted iterate; ``cost[k]``
is J after the k-th accepted step (cost[0] at x̄).
"""

import numpy as np
from numba import njit

from estimator.core.update import cholesky_inplace

IT_GN, IT_LM, IT_ARMIJO = 0, 1, 2
# return codes
IT_CONVERGED, IT_MAX_ITER, IT_NO_DESCENT, IT_NOT_PD, IT_NONFINITE = 0, 1, 2, 3, 4


# ``st`` (float64, ST_LEN) carries the iteration state between calls.
ST_PHASE, ST_COST, ST_LAMBDA, ST_NU, ST_ALPHA, ST_SLOPE, ST_HALVINGS, ST_ACCEPTED, ST_REJECTED, ST_EVALS, \
    ST_ITER, ST_LAST = range(12)
ST_LEN = 12
_PHASE_INIT, _PHASE_TRIAL = 0, 1
IT_EVAL = -1          # "evaluate the model at xt = x ⊞ (st[ST_ALPHA]·step) and call it_advance again"


# options vector slots
OPT_MODE, OPT_MAX_ITER, OPT_TOL, OPT_SHIFT, OPT_USE_JAC, OPT_LM_TAU, OPT_C1, OPT_MAX_HALVINGS = range(8)
OPT_LEN = 8


def make_opts(mode: int = IT_GN, max_iter: int = 4, tol: float = 1e-10, shift: bool = True, use_jac: bool = True,
              lm_tau: float = 1e-3, c1: float = 1e-4, max_halvings: int = 30) -> np.ndarray:
    """The ``opts`` array: step control, iteration limit, convergence tolerance (tangent units)."""
    o = np.zeros(OPT_LEN)
    o[OPT_MODE], o[OPT_MAX_ITER], o[OPT_TOL] = mode, max_iter, tol
    o[OPT_SHIFT], o[OPT_USE_JAC] = float(shift), float(use_jac)
    o[OPT_LM_TAU], o[OPT_C1], o[OPT_MAX_HALVINGS] = lm_tau, c1, max_halvings
    return o


class IteratedWork:
    """Preallocated work arrays for one (nx, n, m) problem; build once, reuse every update.

    ``Wnn`` (6, n, n): chol(P), damped Hessian, Hessian, trial Hessian, A, L⁻¹A;
    ``Wn`` (5, n): gradient, trial gradient, step, d, L⁻¹d; ``Wm`` (2, m): r, L_R⁻¹r;
    ``Wmn`` (2, m, n): H, L_R⁻¹H; ``LR`` (m, m): chol(R); ``xt`` (nx): trial state;
    ``st`` (ST_LEN): iteration state and counters; ``cost`` (max_iter + 1): J of every accepted iterate.
    """

    def __init__(self, nx: int, n: int, m: int, max_iter: int = 4, dtype=np.float64):
        self.Wnn = np.zeros((6, n, n), dtype)
        self.Wn = np.zeros((5, n), dtype)
        self.Wm = np.zeros((2, m), dtype)
        self.Wmn = np.zeros((2, m, n), dtype)
        self.LR = np.zeros((m, m), dtype)
        self.xt = np.zeros(nx, dtype)
        self.st = np.zeros(ST_LEN, np.float64)
        self.cost = np.full(max_iter + 1, np.nan, np.float64)

    def args(self):
        """The work arrays in the drivers' order (after x and Pout)."""
        return self.Wnn, self.Wn, self.Wm, self.Wmn, self.LR, self.xt, self.st, self.cost


@njit(cache=True)
def accept_trial(x, xt, v, vt, M, Mt, m, k):
    """The trial iterate becomes the current one with its linearisation: x ← xt (all of x),
    v[:m] ← vt[:m], M[:m, :k] ← Mt[:m, :k] (it_advance: g, Hs; eskf.iterated_update: y, Hc)."""
    for i in range(x.shape[0]):
        x[i] = xt[i]
    for i in range(m):
        v[i] = vt[i]
        for j in range(k):
            M[i, j] = Mt[i, j]


@njit(cache=True)
def _fwd_sub(L, n, b):
    """b ← L⁻¹ b in place (L lower, only its lower triangle is read)."""
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * b[k]
        b[i] = s / L[i, i]


@njit(cache=True)
def _bwd_sub(L, n, b):
    """b ← L⁻ᵀ b in place."""
    for i in range(n - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, n):
            s -= L[k, i] * b[k]
        b[i] = s / L[i, i]


@njit(cache=True)
def _linearise(L, LR, d, A, r, H, ep, Wp, er, Wr, g, Hs, shift):
    """Whiten (d, A, r, H) and form g and the Gauss-Newton Hessian. Returns J (cost)."""
    n = d.shape[0]
    m = r.shape[0]
    zero = d.dtype.type(0.0)
    half = d.dtype.type(0.5)
    for i in range(n):
        ep[i] = d[i]
    _fwd_sub(L, n, ep)
    for j in range(n):                     # W_p = L⁻¹ A, column by column (column i of the rows)
        for i in range(n):
            s = A[i, j]
            for k in range(i):
                s -= L[i, k] * Wp[k, j]
            Wp[i, j] = s / L[i, i]
    for i in range(m):
        er[i] = r[i]
    _fwd_sub(LR, m, er)
    for j in range(n):
        for i in range(m):
            s = H[i, j]
            for k in range(i):
                s -= LR[i, k] * Wr[k, j]
            Wr[i, j] = s / LR[i, i]
    J = zero
    for i in range(n):
        J += ep[i] * ep[i]
    for i in range(m):
        J += er[i] * er[i]
    for j in range(n):
        s = zero
        if shift:
            for i in range(n):
                s += Wp[i, j] * ep[i]
        for i in range(m):
            s -= Wr[i, j] * er[i]
        g[j] = s
    for a in range(n):
        for b in range(a, n):
            s = zero
            for i in range(n):
                s += Wp[i, a] * Wp[i, b]
            for i in range(m):
                s += Wr[i, a] * Wr[i, b]
            Hs[a, b] = s
            Hs[b, a] = s
    return half * J



@njit(cache=True)
def it_start(xbar, P, R, opts, x, Wnn, Wn, LR, st, cost):
    """Factor P and R, set x = x̄ and ask for the first evaluation (at x̄). Returns IT_EVAL or IT_NOT_PD."""
    n = P.shape[0]
    m = R.shape[0]
    L = Wnn[0]
    for k in range(cost.shape[0]):
        cost[k] = np.nan
    for k in range(ST_LEN):
        st[k] = 0.0
    for i in range(n):
        Wn[2, i] = P.dtype.type(0.0)      # step = 0, alpha = 0: the first xt is x̄ itself
        for j in range(n):
            L[i, j] = P[i, j]
    for i in range(m):
        for j in range(m):
            LR[i, j] = R[i, j]
    if not cholesky_inplace(L, n):
        return IT_NOT_PD
    if not cholesky_inplace(LR, m):
        return IT_NOT_PD
    for i in range(x.shape[0]):
        x[i] = xbar[i]
    st[ST_PHASE] = _PHASE_INIT
    st[ST_NU] = 2.0
    return IT_EVAL


@njit(cache=True)
def _propose(opts, Wnn, Wn, st):
    """Next step from the current iterate's (g, Hs): IT_EVAL, or a final code."""
    M, Hs = Wnn[1], Wnn[2]
    g, step = Wn[0], Wn[2]
    n = g.shape[0]
    dt = g.dtype.type
    zero = dt(0.0)
    mode = int(opts[OPT_MODE])
    if st[ST_ITER] >= opts[OPT_MAX_ITER]:
        return IT_MAX_ITER
    lam = dt(st[ST_LAMBDA])
    for i in range(n):
        for j in range(n):
            M[i, j] = Hs[i, j]
        if mode == IT_LM:
            M[i, i] += lam
    if not cholesky_inplace(M, n):
        return IT_NOT_PD
    big = zero
    for i in range(n):
        step[i] = -g[i]
    _fwd_sub(M, n, step)
    _bwd_sub(M, n, step)
    slope = zero                          # gᵀδ, < 0 for a descent direction
    for i in range(n):
        slope += g[i] * step[i]
        if abs(step[i]) > big:
            big = abs(step[i])
    if not np.isfinite(big):
        return IT_NONFINITE
    if big < dt(opts[OPT_TOL]):           # the proposed step is below tolerance: converged
        st[ST_LAST] = big
        return IT_CONVERGED
    if mode == IT_ARMIJO and not (slope < zero):
        return IT_NO_DESCENT
    st[ST_SLOPE] = slope
    st[ST_ALPHA] = 1.0
    st[ST_HALVINGS] = 0.0
    st[ST_PHASE] = _PHASE_TRIAL
    return IT_EVAL


@njit(cache=True)
def it_advance(x, xt, opts, Wnn, Wn, Wm, Wmn, LR, st, cost):
    """Consume the evaluation at xt (d, A in Wn[3], Wnn[4]; r, H in Wm[0], Wmn[0]); decide.

    Returns IT_EVAL (evaluate again at the new xt) or a final IT_* code.
    """
    L, Hs, Hs_t, A, Wp = Wnn[0], Wnn[2], Wnn[3], Wnn[4], Wnn[5]
    g, g_t, step, d, ep = Wn[0], Wn[1], Wn[2], Wn[3], Wn[4]
    r, er = Wm[0], Wm[1]
    H, Wr = Wmn[0], Wmn[1]
    n = g.shape[0]
    dt = g.dtype.type
    zero = dt(0.0)
    one = dt(1.0)
    mode = int(opts[OPT_MODE])
    if opts[OPT_USE_JAC] == 0.0:          # the "no correction Jacobian" variant (wrong on purpose)
        for i in range(n):
            for j in range(n):
                A[i, j] = one if i == j else zero
    Jt = _linearise(L, LR, d, A, r, H, ep, Wp, er, Wr, g_t, Hs_t, opts[OPT_SHIFT] != 0.0)
    st[ST_EVALS] += 1
    ok = np.isfinite(Jt)
    if st[ST_PHASE] == _PHASE_INIT:
        if not ok:
            return IT_NONFINITE
        if mode == IT_LM:
            lam = zero
            for i in range(n):
                if Hs_t[i, i] > lam:
                    lam = Hs_t[i, i]
            st[ST_LAMBDA] = opts[OPT_LM_TAU] * lam
    else:
        Jc = dt(st[ST_COST])
        alpha = dt(st[ST_ALPHA])
        if mode == IT_ARMIJO:
            if not (ok and Jt <= Jc + dt(opts[OPT_C1]) * alpha * dt(st[ST_SLOPE])):
                st[ST_HALVINGS] += 1
                if st[ST_HALVINGS] >= opts[OPT_MAX_HALVINGS]:
                    return IT_NO_DESCENT
                st[ST_ALPHA] = 0.5 * st[ST_ALPHA]
                return IT_EVAL
        elif mode == IT_LM:
            lam = dt(st[ST_LAMBDA])
            pred = zero                   # L(0) − L(δ) = ½ δᵀ(λδ − g)  (Madsen-Nielsen)
            for i in range(n):
                pred += step[i] * (lam * step[i] - g[i])
            pred *= dt(0.5)
            rho = (Jc - Jt) / pred if (ok and pred > zero) else dt(-1.0)
            if rho > zero:
                f = one - (dt(2.0) * rho - one) ** 3
                st[ST_LAMBDA] = lam * (f if f > dt(1.0 / 3.0) else dt(1.0 / 3.0))
                st[ST_NU] = 2.0
            else:
                st[ST_LAMBDA] = lam * st[ST_NU]
                st[ST_NU] = 2.0 * st[ST_NU]
                st[ST_REJECTED] += 1
                st[ST_ITER] += 1
                return _propose(opts, Wnn, Wn, st)
        elif not ok:
            return IT_NONFINITE
        st[ST_ITER] += 1
        last = zero
        for i in range(n):
            s = abs(alpha * step[i])
            if s > last:
                last = s
        st[ST_LAST] = last
    # accept xt: it becomes the current iterate, with its linearisation
    accept_trial(x, xt, g, g_t, Hs, Hs_t, n, n)
    st[ST_COST] = Jt
    k = int(st[ST_ACCEPTED]) + (0 if st[ST_PHASE] == _PHASE_INIT else 1)
    st[ST_ACCEPTED] = k
    if k < cost.shape[0]:
        cost[k] = Jt
    if st[ST_PHASE] == _PHASE_TRIAL and st[ST_LAST] < opts[OPT_TOL]:
        return IT_CONVERGED
    return _propose(opts, Wnn, Wn, st)


@njit(cache=True)
def it_finish(code, Pout, Wnn, Wn, st):
    """Posterior covariance Pout = Hs⁻¹ at the final iterate (Cholesky solves); returns the code.

    The prior shift does not enter the Hessian, so Hs is right in every variant.
    """
    M, Hs = Wnn[1], Wnn[2]
    e = Wn[2]
    n = e.shape[0]
    dt = e.dtype.type
    if code == IT_NOT_PD and st[ST_EVALS] == 0:
        return code
    for i in range(n):
        for j in range(n):
            M[i, j] = Hs[i, j]
    if not cholesky_inplace(M, n):
        return IT_NOT_PD
    for j in range(n):
        for i in range(n):
            e[i] = dt(1.0) if i == j else dt(0.0)
        _fwd_sub(M, n, e)
        _bwd_sub(M, n, e)
        for i in range(n):
            Pout[i, j] = e[i]
    for i in range(n):
        for j in range(i + 1, n):
            s = dt(0.5) * (Pout[i, j] + Pout[j, i])
            Pout[i, j] = s
            Pout[j, i] = s
    return code
