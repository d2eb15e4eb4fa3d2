"""Linear Gaussian test systems and a relative-error helper for tests/test_reference_*.py."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LinearSystem:
    """x' = F x + w, z = H x + v, w ~ N(0, Q), v ~ N(0, R); zs (T, m) simulated from a seed."""
    F: np.ndarray
    H: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    x0: np.ndarray
    P0: np.ndarray
    zs: np.ndarray
    xs_true: np.ndarray


def simulate(F, H, Q, R, x0, P0, T, seed) -> LinearSystem:
    rng = np.random.default_rng(seed)
    n, m = F.shape[0], H.shape[0]
    x = rng.multivariate_normal(x0, P0)
    zs, xs = np.empty((T, m)), np.empty((T, n))
    for k in range(T):
        x = F @ x + (rng.multivariate_normal(np.zeros(n), Q) if Q.any() else 0.0)
        xs[k] = x
        zs[k] = H @ x + rng.multivariate_normal(np.zeros(m), R)
    return LinearSystem(F, H, Q, R, x0, P0, zs, xs)


def constant_velocity_2d(T: int = 50, seed: int = 7, q: float = 0.05, dt: float = 0.1) -> LinearSystem:
    """4 states [pN, pE, vN, vE], position measured; a non-trivial, fully observable system."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    G = np.array([[0.5 * dt ** 2, 0], [0, 0.5 * dt ** 2], [dt, 0], [0, dt]])
    Q = q * G @ G.T + 1e-6 * np.eye(4)       # keep Q invertible for the information filter
    H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0.0]])
    R = np.array([[0.3, 0.05], [0.05, 0.2]])
    x0 = np.array([1.0, -2.0, 0.5, 0.3])
    P0 = np.diag([2.0, 1.5, 0.8, 0.6])
    return simulate(F, H, Q, R, x0, P0, T, seed)


def rel_err(a, b) -> float:
    """max |a − b| / max |b| over the whole array."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))
