"""Sigma-point sets: the scaled unscented transform (2n+1 points) and the cubature rule (2n points).

A point set is a :class:`PointSet`: the mean weights ``Wm``, covariance weights ``Wc`` and the spread
``c`` (points at ``x ± c · Lᵢ``, ``Lᵢ`` the i-th column of the lower Cholesky factor of P). Points are
rows: ``X[i]`` is point i, shape (N, n).

Scaled UT (Julier 2002, Wan & van der Merwe 2000), ``λ = α² (n + κ) − n``, ``c = √(n + λ)``:

    X₀ = x,  Xᵢ = x + c Lᵢ,  Xₙ₊ᵢ = x − c Lᵢ               (i = 1..n)
    Wm₀ = λ / (n + λ),  Wc₀ = Wm₀ + (1 − α² + β),  Wmᵢ = Wcᵢ = 1 / (2 (n + λ))

Cubature rule (Arasaratnam & Haykin 2009): ``Xᵢ = x ± √n Lᵢ``, all weights ``1 / (2n)``. It is the
scaled UT with α = 1, β = 0, κ = 0 (then λ = 0, the central point has weight 0).

Defaults α = 1, β = 2, κ = 0: β = 2 is optimal for a Gaussian prior; α = 1, κ = 0 put the points at
the cubature spread √n with ``Wm₀ = 0``, so no mean weight is negative and nothing cancels in float32
(the popular α = 10⁻³ makes ``Wm₀ ≈ −10⁶``).

Negative central weight. With ``Wc₀ < 0`` (e.g. Julier's κ = 3 − n for n > 3, β = 0) the weighted sum
of outer products about the mean is not positive semi-definite for a nonlinear map. The **central
form** computes the covariance about the transformed central point Y₀ instead, using the parallel-axis
identity (``ȳ = Σ Wmᵢ Yᵢ``, ``dᵢ = Yᵢ − Y₀``, ``e = ȳ − Y₀``)

    Σᵢ Wcᵢ (Yᵢ − ȳ)(Yᵢ − ȳ)ᵀ = Σᵢ₌₁..₂ₙ Wmᵢ dᵢ dᵢᵀ + (β − α²) e eᵀ

and keeps the last term only when ``β − α² ≥ 0`` (Julier's modified form drops it otherwise). Every
kept term is positive semi-definite, so the result is; it equals the standard form exactly whenever
``β ≥ α²`` and, for any α, β, κ, whenever the map is linear (then e = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PointSet:
    """Weights and spread of a symmetric sigma-point set; ``central`` marks a 2n+1 set (X₀ = x)."""
    n: int
    Wm: np.ndarray
    Wc: np.ndarray
    c: float
    central: bool
    alpha: float = 1.0
    beta: float = 0.0

    @property
    def num_points(self) -> int:
        return len(self.Wm)


def merwe_points(n: int, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0) -> PointSet:
    """The scaled UT's 2n+1 point set (weights as in FilterPy's ``MerweScaledSigmaPoints``)."""
    lam = alpha ** 2 * (n + kappa) - n
    if n + lam <= 0.0:
        raise ValueError(f"alpha²(n + kappa) must be > 0, got {n + lam}")
    Wm = np.full(2 * n + 1, 0.5 / (n + lam))
    Wc = Wm.copy()
    Wm[0] = lam / (n + lam)
    Wc[0] = Wm[0] + (1.0 - alpha ** 2 + beta)
    return PointSet(n, Wm, Wc, float(np.sqrt(n + lam)), True, float(alpha), float(beta))


def cubature_points(n: int) -> PointSet:
    """The third-degree spherical-radial cubature rule: 2n points at ±√n, weights 1/(2n)."""
    W = np.full(2 * n, 0.5 / n)
    return PointSet(n, W, W.copy(), float(np.sqrt(n)), False, 1.0, 0.0)


def sigma_points(ps: PointSet, x: np.ndarray, P: np.ndarray | None = None,
                 L: np.ndarray | None = None) -> np.ndarray:
    """Points (N, n) for mean ``x`` and covariance ``P`` or its lower factor ``L`` (``P = L Lᵀ``)."""
    n = ps.n
    if L is None:
        L = np.linalg.cholesky(P)
    cL = (ps.c * L).T.astype(x.dtype)                 # row i = c · (column i of L)
    rows = [x[None, :]] if ps.central else []
    return np.concatenate(rows + [x + cL, x - cL], axis=0).reshape(-1, n)


def weights(ps: PointSet, dtype) -> tuple[np.ndarray, np.ndarray]:
    """``(Wm, Wc)`` cast to ``dtype`` (so a float32 filter stays float32)."""
    return ps.Wm.astype(dtype), ps.Wc.astype(dtype)


def use_central_form(ps: PointSet) -> bool:
    """True when the standard form could lose positive semi-definiteness (``Wc₀ < 0``)."""
    return ps.central and ps.Wc[0] < 0.0


def unscented_transform(ps: PointSet, Y: np.ndarray, noise_cov: np.ndarray | None = None,
                        central_form: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of transformed points ``Y`` (N, m), plus ``noise_cov``.

    ``central_form=None`` chooses the central form exactly when ``Wc₀ < 0`` (module docstring).
    """
    Wm, Wc = weights(ps, Y.dtype)
    ybar = Wm @ Y
    if central_form is None:
        central_form = use_central_form(ps)
    if central_form and ps.central:
        d = Y[1:] - Y[0]
        P = (d.T * Wm[1:]) @ d
        k = ps.beta - ps.alpha ** 2
        if k > 0.0:
            e = ybar - Y[0]
            P = P + Y.dtype.type(k) * np.outer(e, e)
    else:
        d = Y - ybar
        P = (d.T * Wc) @ d
    if noise_cov is not None:
        P = P + noise_cov
    return ybar, P


def cross_covariance(ps: PointSet, X: np.ndarray, x: np.ndarray, Y: np.ndarray,
                     y: np.ndarray) -> np.ndarray:
    """``Σ Wcᵢ (Xᵢ − x)(Yᵢ − y)ᵀ``, shape (n, m)."""
    _, Wc = weights(ps, X.dtype)
    return ((X - x).T * Wc) @ (Y - y)
