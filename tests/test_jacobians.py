"""Every measurement Jacobian H against a central difference on the manifold (right error).

x ⊞ δx: q ⊗ Exp(δθ) for attitude, + for every other block. Relative error < 1e-6 in float64,
on random states including 89° pitch.
"""

import numpy as np
import pytest

from estimator.core.layout import eskf_layout
from estimator.core.params import PRM
from estimator.core.so3 import euler_to_quat, quat_exp, quat_mul
from estimator.eskf.filter import Eskf
from estimator.models.baro import baro_model
from estimator.models.gnss_pos import gnss_pos_model
from estimator.models.gnss_vel import gnss_vel_model
from estimator.models.mag import mag_model

MODELS = {"gnss_pos": gnss_pos_model, "gnss_vel": gnss_vel_model, "baro": baro_model, "mag": mag_model}


def boxplus(x, dx, L):
    out = x.copy()
    a = L.x["att"]
    dq = np.zeros(4)
    quat_exp(*dx[L.dx["att"]], dq)
    q = np.zeros(4)
    quat_mul(x[a], dq, q)
    out[a] = q
    for b in L.blocks[1:]:
        if b.ndx:
            out[L.x[b.name]] += dx[L.dx[b.name]]
    return out


def h_and_H(model, x, L, prm):
    y, Hc, hcols, R = np.zeros(6), np.zeros((6, 12)), np.zeros(12, np.int64), np.zeros((3, 3))
    m, nh = model(x, L.lay, prm, np.zeros(6), y, Hc, hcols, R)
    H = np.zeros((m, L.ndx))
    for c in range(nh):
        H[:, hcols[c]] += Hc[:m, c]
    return -y[:m].copy(), H


def random_state(rng, L, pitch=None):
    x = np.zeros(L.nx)
    q = np.zeros(4)
    euler_to_quat(rng.uniform(-3, 3), pitch if pitch is not None else rng.uniform(-1.4, 1.4), rng.uniform(-3, 3), q)
    x[L.x["att"]] = q
    for b in L.blocks[1:]:
        if b.ndx:
            x[L.x[b.name]] = rng.normal(size=b.nx)
    return x


@pytest.mark.parametrize("layout", ["eskf", "eskf15"])
@pytest.mark.parametrize("kind", list(MODELS))
@pytest.mark.parametrize("case", range(6))
def test_measurement_jacobian_matches_numeric(layout, kind, case):
    rng = np.random.default_rng(1000 * case + len(kind))
    L = eskf_layout(layout)
    prm = Eskf(layout=layout).prm.copy()
    prm[PRM["lever_x"]:PRM["lever_x"] + 3] = rng.normal(size=3)       # exercise lever-arm terms
    prm[PRM["gyro_meas_x"]:PRM["gyro_meas_x"] + 3] = rng.normal(size=3)
    x = random_state(rng, L, pitch=np.radians(89.0) if case == 0 else None)
    h0, H = h_and_H(MODELS[kind], x, L, prm)
    eps = 1e-6
    Hn = np.zeros_like(H)
    for j in range(L.ndx):
        d = np.zeros(L.ndx)
        d[j] = eps
        hp, _ = h_and_H(MODELS[kind], boxplus(x, d, L), L, prm)
        hm, _ = h_and_H(MODELS[kind], boxplus(x, -d, L), L, prm)
        Hn[:, j] = (hp - hm) / (2 * eps)
    err = np.linalg.norm(H - Hn) / max(np.linalg.norm(Hn), 1e-9)
    assert err < 1e-6, (kind, err)
