"""The published-state snapshot: the Euler-angle σ against a numeric Jacobian (scipy Rotation), the rest exact."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.core.snapshot import SNAP, SNAP_LEN, euler_sigma_rad, nav_snapshot


def _euler_rpy(R: Rotation) -> np.ndarray:
    yaw, pitch, roll = R.as_euler("ZYX")
    return np.array([roll, pitch, yaw])


def _numeric_sigma(q_wxyz, P_att, h=1e-6) -> np.ndarray:
    """σ of (roll, pitch, yaw) for the right, body-frame error q ⊗ Exp(δθ): J P Jᵀ with J by central differences."""
    R = Rotation.from_quat(np.r_[q_wxyz[1:], q_wxyz[0]])
    J = np.zeros((3, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        J[:, j] = (_euler_rpy(R * Rotation.from_rotvec(d)) - _euler_rpy(R * Rotation.from_rotvec(-d))) / (2 * h)
    return np.sqrt(np.diag(J @ P_att @ J.T))


def test_snapshot_fields_and_euler_sigma():
    rng = np.random.default_rng(2)
    for _ in range(50):
        eul = rng.uniform([-1.2, -1.2, -2.5], [1.2, 1.2, 2.5])          # away from gimbal lock and ±180° yaw
        R = Rotation.from_euler("ZYX", eul[::-1])
        x, y, z, w = R.as_quat()
        n = 22
        A = rng.normal(size=(n, n)) * 0.05
        P = A @ A.T + np.eye(n) * 1e-4
        xo = rng.normal(size=26)
        ix_q, ix_v, ix_p, ix_bg, id_att, id_pos = 0, 4, 7, 10, 0, 6
        xo[ix_q:ix_q + 4] = (w, x, y, z)
        gyro = rng.normal(size=3)
        out = np.full(SNAP_LEN, np.nan)
        nav_snapshot(xo, P, ix_q, ix_v, ix_p, ix_bg, id_att, id_pos, gyro, out)
        assert np.array_equal(out[SNAP["q"]], xo[0:4]) and np.array_equal(out[SNAP["v"]], xo[4:7])
        assert np.array_equal(out[SNAP["p"]], xo[7:10])
        assert np.allclose(out[SNAP["sig_p"]], np.sqrt(np.diag(P)[6:9]), rtol=0, atol=1e-15)
        assert np.allclose(out[SNAP["omega"]], gyro - xo[10:13], rtol=0, atol=1e-15)
        ref = _numeric_sigma(np.array([w, x, y, z]), P[0:3, 0:3])
        assert np.allclose(out[SNAP["sig_e"]], ref, rtol=1e-6, atol=1e-9)
        assert np.array_equal(euler_sigma_rad((w, x, y, z), P[0:3, 0:3]), out[SNAP["sig_e"]])
