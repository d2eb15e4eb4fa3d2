"""Van Loan Φ, Q_d and the compiled Padé(13) expm against scipy.linalg.expm (issue 20)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm as scipy_expm

from estimator.reference.van_loan import PADE_13, expm, expm_into, expm_workspace, van_loan

TOL = 1e-12


def rel(a, b):
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("scale", [1e-4, 0.1, 1.0, 4.0, 40.0])
def test_expm_matches_scipy_over_norms_that_need_and_do_not_need_squaring(scale):
    rng = np.random.default_rng(int(scale * 1000))
    for n in (3, 8, 30):
        A = scale * rng.normal(size=(n, n)) / np.sqrt(n)
        assert rel(expm(A), scipy_expm(A)) < 1e-12 * max(1.0, scale), (n, scale)


def test_expm_without_squaring_would_fail():
    """A norm well past θ₁₃ needs s > 0: the bare Padé approximant of A is far from e^A."""
    A = 12.0 * np.random.default_rng(1).normal(size=(6, 6)) / np.sqrt(6)
    work, piv = expm_workspace(6)
    out = np.empty_like(A)
    expm_into(A / 64.0, out, work, piv, PADE_13)     # r(A/64)⁶⁴ by hand: the squarings matter
    for _ in range(6):
        out = out @ out
    assert rel(out, scipy_expm(A)) < 1e-11
    expm_into(A, out, work, piv, PADE_13)
    assert rel(out, scipy_expm(A)) < 1e-11
    b_bad = PADE_13.copy()
    b_bad[1] *= 1 + 1e-9                             # one wrong Padé coefficient is seen
    expm_into(A, out, work, piv, b_bad)
    assert rel(out, scipy_expm(A)) > 1e-10


def _van_loan_block(F, GQGt, dt):
    n = F.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n], M[:n, n:], M[n:, n:] = -F, GQGt, F.T
    E = scipy_expm(M * dt)
    Phi = E[n:, n:].T
    return Phi, Phi @ E[:n, n:]


@pytest.mark.parametrize("dt", [1e-3, 0.01, 0.1, 1.0])
def test_van_loan_matches_scipy_expm_of_the_block_matrix(dt):
    rng = np.random.default_rng(int(dt * 1e4))
    for n, r in ((3, 2), (9, 6), (15, 12)):
        F = rng.normal(size=(n, n))
        G = rng.normal(size=(n, r))
        A = rng.normal(size=(r, r))
        Qc = A @ A.T + 0.1 * np.eye(r)
        Phi, Qd = van_loan(F, G, Qc, dt)
        Phi_s, Qd_s = _van_loan_block(F, G @ Qc @ G.T, dt)
        assert rel(Phi, Phi_s) < TOL and rel(Qd, 0.5 * (Qd_s + Qd_s.T)) < TOL, (n, dt)
        assert rel(Phi, scipy_expm(F * dt)) < TOL
        if dt >= 0.01:                                # first order Q_d ≈ G Q_c Gᵀ dt is not it
            assert rel(G @ Qc @ G.T * dt, Qd_s) > 1e-6


def test_van_loan_double_integrator_closed_form():
    """ẋ = [v, w]: Φ = [[1, dt], [0, 1]], Q_d = q [[dt³/3, dt²/2], [dt²/2, dt]]."""
    dt, q = 0.37, 2.5
    Phi, Qd = van_loan(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), np.array([[q]]), dt)
    assert rel(Phi, np.array([[1.0, dt], [0.0, 1.0]])) < 1e-15
    assert rel(Qd, q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])) < 1e-14


def test_expm_compiles_for_float32_from_the_same_source():
    A = 0.3 * np.random.default_rng(4).normal(size=(5, 5))
    E32 = expm(A.astype(np.float32))
    assert E32.dtype == np.float32 and rel(E32, scipy_expm(A)) < 1e-5
