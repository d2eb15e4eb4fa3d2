"""Quaternion / SO(3) kernels against scipy.spatial.transform.Rotation (which stores [x,y,z,w])."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator.core import so3

rng = np.random.default_rng(42)


def to_scipy(q):
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def from_scipy(r):
    x, y, z, w = r.as_quat()
    return np.array([w, x, y, z])


@pytest.mark.parametrize("k", range(20))
def test_product_rotation_exp_log_euler_match_scipy(k):
    ra, rb = Rotation.random(random_state=k), Rotation.random(random_state=100 + k)
    a, b = from_scipy(ra), from_scipy(rb)
    out = np.zeros(4)
    so3.quat_mul(a, b, out)
    # Hamilton a ⊗ b = rotation a applied after b
    assert np.allclose(to_scipy(out).as_matrix(), (ra * rb).as_matrix(), atol=1e-12)
    R = np.zeros((3, 3))
    so3.quat_to_rot(a, R)
    assert np.allclose(R, ra.as_matrix(), atol=1e-12)
    axis = rng.normal(size=3)
    phi = axis / np.linalg.norm(axis) * rng.uniform(1e-9, 3.1)     # |φ| < π: Log is unique
    so3.quat_exp(phi[0], phi[1], phi[2], out)
    assert np.allclose(to_scipy(out).as_matrix(), Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)
    back = np.zeros(3)
    so3.quat_log(out, back)
    assert np.allclose(back, phi, atol=1e-9)
    e = np.zeros(3)
    so3.quat_to_euler(a, e)
    assert np.allclose(e, ra.as_euler("ZYX")[::-1], atol=1e-9)
    q2 = np.zeros(4)
    so3.euler_to_quat(e[0], e[1], e[2], q2)
    assert np.allclose(to_scipy(q2).as_matrix(), ra.as_matrix(), atol=1e-9)


def test_small_angle_exp_is_accurate_and_float32_stays_float32():
    for th in (0.0, 1e-12, 1e-6, 1e-4):
        out = np.zeros(4)
        so3.quat_exp(th, 0.0, 0.0, out)
        assert np.allclose(out, [np.cos(th / 2), np.sin(th / 2), 0, 0], atol=1e-15)
    out32 = np.zeros(4, np.float32)
    so3.quat_exp(np.float32(0.1), np.float32(0.2), np.float32(0.3), out32)
    sigs = [s for s in so3.quat_exp.nopython_signatures if str(s.args[-1].dtype) == "float32"]
    assert sigs and all(str(a) == "float32" for a in sigs[0].args[:3])
    assert np.allclose(out32, from_scipy(Rotation.from_rotvec([0.1, 0.2, 0.3])) * np.sign(out32[0]), atol=1e-6)


def test_skew_is_cross_product():
    S = np.zeros((3, 3))
    v, u = rng.normal(size=3), rng.normal(size=3)
    so3.skew(v[0], v[1], v[2], S)
    assert np.allclose(S @ u, np.cross(v, u))
