"""JPL / left-perturbation conversions, checked against scipy and against the definitions."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.conventions import (
    hamilton_to_jpl,
    jpl_product,
    jpl_rotation,
    jpl_to_hamilton,
    left_to_right_error,
    right_to_left_error,
)


def _ham(r):
    x, y, z, w = r.as_quat()
    return np.array([w, x, y, z])


def _hmul(a, b):
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    return np.array([aw * bw - av @ bv, *(aw * bv + bw * av + np.cross(av, bv))])


def _hexp(phi):
    return _ham(Rotation.from_rotvec(phi))


@pytest.mark.parametrize("seed", range(10))
def test_jpl_global_to_body_is_our_q_nb_reordered(seed):
    r = Rotation.random(random_state=seed)
    q = _ham(r)
    qj = hamilton_to_jpl(q)
    assert np.allclose(jpl_rotation(qj), r.as_matrix().T, atol=1e-12)      # C(q̄_GtoI) = R_nbᵀ
    assert np.allclose(jpl_to_hamilton(qj), q)


@pytest.mark.parametrize("seed", range(10))
def test_jpl_left_error_equals_our_right_error(seed):
    rng = np.random.default_rng(seed)
    q_hat = _ham(Rotation.random(random_state=seed))
    dth = rng.normal(size=3) * 0.1
    q_true = _hmul(q_hat, _hexp(dth))                                    # ours: q = q̂ ⊗ Exp(δθ)
    dq_j = hamilton_to_jpl(_hexp(dth))                                   # JPL δq̄ with the same δθ
    q_true_j = jpl_product(dq_j, hamilton_to_jpl(q_hat))                 # JPL: q̄ = δq̄ ⊗_J q̂̄
    assert np.allclose(np.abs(q_true_j @ hamilton_to_jpl(q_true)), 1.0, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_left_right_error_conversion(seed):
    rng = np.random.default_rng(seed)
    q_hat = _ham(Rotation.random(random_state=seed))
    dn = rng.normal(size=3) * 1e-4
    db = left_to_right_error(q_hat, dn)
    left = _hmul(_hexp(dn), q_hat)
    right = _hmul(q_hat, _hexp(db))
    assert np.allclose(np.abs(left @ right), 1.0, atol=1e-12)
    M = rng.normal(size=(3, 3))
    P = M @ M.T
    d2, Pb = left_to_right_error(q_hat, dn, P)
    d3, Pn = right_to_left_error(q_hat, d2, Pb)
    assert np.allclose(d3, dn) and np.allclose(Pn, P)
