"""Aiding control (estimator/eskf/aid_control.py): EKF2-style GNSS resets and the magnetometer fallback,
driven through the ESKF's delayed horizon with forced sustained rejections."""

from __future__ import annotations

import numpy as np
import pytest

from estimator.core.params import IV
from estimator.core.status import MEAS
from estimator.eskf.aid_control import MAG_3D, MAG_HDG, MAG_OFF
from estimator.eskf.filter import Eskf

G0 = 9.80665
F_REST = np.array([0.0, 0.0, -G0])


def _started(layout="eskf15"):
    """A filter at rest at the origin, level, heading north, started at 50 ms (horizon 150 ms)."""
    f = Eskf(layout=layout)
    for k in range(1, 100):
        f.imu(k * 1000, np.zeros(3), F_REST)
    f.initialise(50_000, F_REST, f.cfg.mag_ned_gauss, np.zeros(3), np.zeros(3))
    return f


def _n(f, name):
    return int(f.iv[IV[name]])


@pytest.mark.parametrize("layout", ["eskf15", "eskf"])
def test_sustained_gnss_rejection_resets_position_and_velocity_to_the_fix(layout):
    """Fixes 500 m north with 20 m/s east (far outside the gate): rejected, no reset before the 5 s
    timeout, then one reset of each at a fix's sample time: the horizon state's horizontal position and
    velocity equal the fix, their variances are the fix's (plus the GNSS Gauss-Markov part where the
    layout has one) with the matching correlations, and the output predictor follows."""
    f = _started(layout)
    L = f.layout
    z_p, z_v = np.array([500.0, 0.0, 0.0]), np.array([0.0, 20.0, 0.0])
    r_p, r_v = np.array([0.7, 0.7, 3.0]), np.array([0.01, 0.01, 0.01])
    ip, iv_ = L.x["pos"], L.x["vel"]
    ep, ev = L.dx["pos"], L.dx["vel"]
    reset_seen = {}
    t_fix = 0
    for k in range(100, 9000):
        t = k * 1000
        if k % 200 == 0:                       # 5 Hz, 120 ms latency; zero IMU motion: p̂, v̂ stay 0
            t_fix = t - 120_000
            moved = (t_fix - reset_seen["t"]) * 1e-6 * z_v if reset_seen else 0.0
            f.push("gnss_pos", t_fix, z_p + moved, r_p)
            f.push("gnss_vel", t_fix, z_v, r_v)
        before = (_n(f, "n_pos_reset"), _n(f, "n_vel_reset"))
        P_before = f.P.copy()
        f.imu(t, np.zeros(3), F_REST)
        after = (_n(f, "n_pos_reset"), _n(f, "n_vel_reset"))
        if after != before and not reset_seen:
            t_hor = int(f.iv[IV["t_horizon_us"]])
            reset_seen = {"t": t_hor, "x": f.x.copy(), "P": f.P.copy(), "xo": f.xo.copy(), "P_before": P_before,
                          "after": after, "t_last": t}
    assert reset_seen, "no reset after 9 s of rejected fixes"
    # the first reset came after the timeout (the filter started at 50 ms, nothing ever fused) and at
    # a fix's sample time on the horizon
    t_r = reset_seen["t"]
    assert 5_050_000 < t_r <= 5_050_000 + 200_000 and (t_r + 120_000) % 200_000 == 0
    assert reset_seen["after"] == (1, 1)       # position and velocity: the same fix time, the same step
    x, P = reset_seen["x"], reset_seen["P"]
    np.testing.assert_allclose(x[ip][:2], z_p[:2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(x[iv_], z_v, rtol=0, atol=1e-12)
    assert abs(x[ip][2]) < 1.0                 # vertical position is not reset (EKF2: height has its own)
    Pb = reset_seen["P_before"]
    if L.has("gnss_bias"):
        eb = L.dx["gnss_bias"]
        # δp = −(δb_gnss + w): var = r + P_bb, cov(δp, ·) = −P[δb_gnss, ·]
        for i in range(2):
            assert P[ep.start + i, ep.start + i] == pytest.approx(r_p[i] + P[eb.start + i, eb.start + i], rel=1e-12)
            others = [j for j in range(L.ndx) if j not in (ep.start, ep.start + 1)]
            np.testing.assert_allclose(P[ep.start + i, others], -P[eb.start + i, others], rtol=0, atol=1e-15)
    else:
        np.testing.assert_array_equal(np.diag(P)[ep][:2], r_p[:2])
        off = P[ep.start:ep.start + 2].copy()
        off[:, ep.start:ep.start + 2] = 0.0
        assert np.all(off == 0.0)
    np.testing.assert_array_equal(np.diag(P)[ev], r_v)
    offv = P[ev].copy()
    offv[:, ev] = 0.0
    assert np.all(offv == 0.0) and np.all(np.isfinite(Pb))
    # the published state follows: the horizon's reset propagated through the buffered samples
    dt = (reset_seen["t_last"] - t_r) * 1e-6
    np.testing.assert_allclose(reset_seen["xo"][iv_], z_v, atol=1e-9)
    np.testing.assert_allclose(reset_seen["xo"][ip][:2], z_p[:2] + z_v[:2] * dt, atol=1e-6)
    # afterwards the fixes (now moving with the reset velocity) are fused: no second reset
    assert (_n(f, "n_pos_reset"), _n(f, "n_vel_reset")) == (1, 1)
    assert f.status[MEAS["gnss_pos"]]["n_fused"] > 10 and f.status[MEAS["gnss_vel"]]["n_fused"] > 10


def test_no_reset_while_fixes_are_fused_or_with_the_control_off():
    from dataclasses import replace

    for timeout, z in ((5.0, np.zeros(3)), (0.0, np.array([500.0, 0.0, 0.0]))):
        f = Eskf(replace(Eskf().cfg, gnss_reset_timeout_s=timeout), layout="eskf15")
        for k in range(1, 100):
            f.imu(k * 1000, np.zeros(3), F_REST)
        f.initialise(50_000, F_REST, f.cfg.mag_ned_gauss, np.zeros(3), np.zeros(3))
        for k in range(100, 8000):
            if k % 200 == 0:
                f.push("gnss_pos", k * 1000 - 120_000, z, np.ones(3))
            f.imu(k * 1000, np.zeros(3), F_REST)
        assert _n(f, "n_pos_reset") == 0
        assert f.status[MEAS["gnss_pos"]]["n_fused" if timeout else "n_rejected"] > 30


def _mag_run(f, field_b, t0_ms, t1_ms):
    """Feed the IMU at rest and a 50 Hz magnetometer sample ``field_b(t_ms)`` from t0 to t1 (ms)."""
    modes = []
    for k in range(t0_ms, t1_ms):
        if k % 20 == 0:
            f.push("mag", k * 1000 - 20_000, field_b(k), np.full(3, 0.005 ** 2))
        f.imu(k * 1000, np.zeros(3), F_REST)
        modes.append(_n(f, "mag_mode"))
    return modes


def test_sustained_mag_rejection_falls_back_to_heading_then_none_then_resumes_3d():
    """A body field rotated 90° in yaw: the 3-D field and its heading are both rejected; after 5 s
    the filter fuses the heading only, after 5 s more nothing (mag fault); a clean field then passes
    the 3-D gate again and 3-D fusion resumes."""
    f = _started("eskf")
    m_n = np.array(f.cfg.mag_ned_gauss)
    clean = m_n.copy()                                  # level, heading north: m_b = m_n
    turned = np.array([m_n[1], -m_n[0], m_n[2]])        # the field as seen 90° off in yaw
    modes = _mag_run(f, lambda k: turned, 100, 12_000)
    assert _n(f, "n_mag_heading") == 1 and _n(f, "n_mag_off") == 1 and modes[-1] == MAG_OFF
    t_hdg = 100 + modes.index(MAG_HDG)
    t_off = 100 + modes.index(MAG_OFF)
    assert 5_000 < t_hdg < 5_500 and 10_000 < t_off < 10_700
    hd = f.status[MEAS["heading"]]
    assert hd["n_rejected"] > 200 and hd["n_fused"] == 0   # heading tried (and rejected) in heading mode
    n_hd = int(hd["n_rejected"])
    n_3d = int(f.status[MEAS["mag"]]["n_rejected"])
    _mag_run(f, lambda k: turned, 12_000, 13_000)
    assert int(hd["n_rejected"]) == n_hd                     # off: no heading attempt ...
    assert int(f.status[MEAS["mag"]]["n_rejected"]) == n_3d   # ... nor a 3-D update
    x_before = f.x.copy()
    modes = _mag_run(f, lambda k: clean, 13_000, 14_000)
    assert _n(f, "n_mag_3d") == 1 and modes[-1] == MAG_3D
    assert f.status[MEAS["mag"]]["n_fused"] > 20 and not np.array_equal(f.x, x_before)


def test_heading_fallback_fuses_the_heading_of_a_field_with_a_wrong_vertical():
    """A vertical field error (0.1 gauss, 20 σ) fails the 3-D gate but not the magnetic heading: after
    the timeout the sample is fused as a heading (status row ``heading``), and nothing goes off."""
    f = _started("eskf15")
    bad = np.array(f.cfg.mag_ned_gauss) + np.array([0.0, 0.0, 0.1])
    modes = _mag_run(f, lambda k: bad, 100, 9_000)
    assert modes[-1] == MAG_HDG and _n(f, "n_mag_heading") == 1 and _n(f, "n_mag_off") == 0
    hd = f.status[MEAS["heading"]]
    assert hd["n_fused"] > 150 and hd["n_rejected"] == 0
    # the heading's noise is σ_field² / B_h² (rad²): after ~190 fusions H P Hᵀ is small beside it, so
    # the innovation variance S = H P Hᵀ + R sits just above it
    bh2 = f.cfg.mag_ned_gauss[0] ** 2 + f.cfg.mag_ned_gauss[1] ** 2
    r_hdg = 0.005 ** 2 / bh2
    assert r_hdg < hd["innov_var"][0] < 1.1 * r_hdg
