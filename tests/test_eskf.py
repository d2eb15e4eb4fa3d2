"""ESKF kernels: error-dynamics Jacobians, sparse covariance prediction, guards, float32, allocation."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from numba import njit

from estimator.core.layout import eskf_layout
from estimator.core.params import IV_T_LAST
from estimator.core.so3 import euler_to_quat, quat_log, quat_mul
from estimator.eskf import kernels as K
from estimator.eskf.filter import Eskf, fuse_direct
from estimator.eskf.jacobians import J_errdot_err, J_errdot_noise, discrete_F, discrete_Q, noise_layout

G0 = 9.80665


# ---------------------------------------------------------------------------------- helpers
def _qexp(phi):
    th = np.linalg.norm(phi)
    if th < 1e-15:
        return np.array([1.0, 0, 0, 0])
    return np.concatenate([[np.cos(th / 2)], np.sin(th / 2) / th * phi])


def _qmul(a, b):
    out = np.zeros(4)
    quat_mul(a, b, out)
    return out


def _rot(q):
    from estimator.eskf.jacobians import _rot as r
    return r(q)


def boxplus(L, x, dx):
    out = x.copy()
    out[L.x["att"]] = _qmul(x[L.x["att"]], _qexp(dx[L.dx["att"]]))
    for b in L.blocks[1:]:
        if b.ndx:
            out[L.x[b.name]] += dx[L.dx[b.name]]
    return out


def boxminus(L, x, y):
    """x ⊟ y: the error δx with x = y ⊞ δx."""
    d = np.zeros(L.ndx)
    qy = y[L.x["att"]] * np.array([1, -1, -1, -1])
    lg = np.zeros(3)
    quat_log(_qmul(qy, x[L.x["att"]]), lg)
    d[L.dx["att"]] = lg
    for b in L.blocks[1:]:
        if b.ndx:
            d[L.dx[b.name]] = x[L.x[b.name]] - y[L.x[b.name]]
    return d


def xdot(L, x, omega_m, f_m, w, nl, tau):
    """Continuous true dynamics with noise inputs w (the model the ESKF linearises)."""
    dxdt = np.zeros_like(x)
    q = x[L.x["att"]]
    wn = w[nl["gyro"]]
    an = w[nl["accel"]]
    om = omega_m - x[L.x["gyro_bias"]] - wn
    fb = f_m - x[L.x["accel_bias"]] - an
    dxdt[L.x["att"]] = 0.5 * _qmul(q, np.concatenate([[0.0], om]))
    dxdt[L.x["vel"]] = _rot(q / np.linalg.norm(q)) @ fb + np.array([0, 0, G0])
    dxdt[L.x["pos"]] = x[L.x["vel"]]
    for name, blk in (("gyro_bias", "gyro_bias"), ("accel_bias", "accel_bias"), ("mag_bias", "mag_bias"),
                      ("baro_bias", "baro_bias")):
        if name in nl:
            dxdt[L.x[blk]] = w[nl[name]]
    if "gnss_bias" in nl:
        dxdt[L.x["gnss_bias"]] = -x[L.x["gnss_bias"]] / tau + w[nl["gnss_bias"]]
    return dxdt


def rk4(L, x, h, *args):
    k1 = xdot(L, x, *args)
    k2 = xdot(L, x + h / 2 * k1, *args)
    k3 = xdot(L, x + h / 2 * k2, *args)
    k4 = xdot(L, x + h * k3, *args)
    out = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    out[L.x["att"]] /= np.linalg.norm(out[L.x["att"]])
    return out


def random_state(rng, L, pitch=None):
    x = np.zeros(L.nx)
    q = np.zeros(4)
    euler_to_quat(rng.uniform(-3, 3), rng.uniform(-1.4, 1.4) if pitch is None else pitch, rng.uniform(-3, 3), q)
    x[L.x["att"]] = q
    for b in L.blocks[1:]:
        if b.ndx:
            x[L.x[b.name]] = rng.normal(size=b.nx) * 0.1
    x[L.x["vel"]] = rng.normal(size=3) * 20
    return x


# ------------------------------------------------------------------- continuous Jacobians
@pytest.mark.parametrize("layout", ["eskf", "eskf15"])
@pytest.mark.parametrize("case", range(4))
def test_error_dynamics_A_and_G_match_numeric(layout, case):
    rng = np.random.default_rng(case)
    L = eskf_layout(layout)
    x0 = random_state(rng, L, pitch=np.radians(89.0) if case == 0 else None)
    om, fm = rng.normal(size=3), rng.normal(size=3) + np.array([0, 0, -G0])
    tau = 60.0
    nl = noise_layout(L)
    nw = max(s.stop for s in nl.values())
    h, eps = 1e-4, 1e-4

    def errdot(d0, w):
        x = boxplus(L, x0, d0)
        zero = np.zeros(nw)
        ep = boxminus(L, rk4(L, x, h, om, fm, w, nl, tau), rk4(L, x0, h, om, fm, zero, nl, tau))
        em = boxminus(L, rk4(L, x, -h, om, fm, w, nl, tau), rk4(L, x0, -h, om, fm, zero, nl, tau))
        return (ep - em) / (2 * h)

    A = J_errdot_err(L, x0, om, fm, tau)
    An = np.zeros_like(A)
    for j in range(L.ndx):
        e = np.zeros(L.ndx)
        e[j] = eps
        An[:, j] = (errdot(e, np.zeros(nw)) - errdot(-e, np.zeros(nw))) / (2 * eps)
    assert np.linalg.norm(A - An) / max(np.linalg.norm(An), 1e-9) < 1e-6
    G = J_errdot_noise(L, x0)
    Gn = np.zeros_like(G)
    for k in range(nw):
        w = np.zeros(nw)
        w[k] = eps
        Gn[:, k] = (errdot(np.zeros(L.ndx), w) - errdot(np.zeros(L.ndx), -w)) / (2 * eps)
    assert np.linalg.norm(G - Gn) / max(np.linalg.norm(Gn), 1e-9) < 1e-6


@pytest.mark.parametrize("layout", ["eskf", "eskf15"])
def test_sparse_cov_predict_equals_dense_F_P_Ft_plus_Q(layout):
    rng = np.random.default_rng(7)
    f = Eskf(layout=layout)
    L = f.layout
    x = random_state(rng, L)
    M = rng.normal(size=(L.ndx, L.ndx))
    P = M @ M.T + np.eye(L.ndx)
    om, fb = rng.normal(size=3), rng.normal(size=3)
    dt = 0.01
    Pk = P.copy()
    K.cov_predict(Pk, x, L.lay, f.prm, *om, *fb, dt, f.Pw)
    F = discrete_F(L, x, om, fb, dt, f.cfg.gnss_bias_tau_s)
    ref = F @ P @ F.T + discrete_Q(L, f.prm, dt)
    assert np.allclose(Pk, ref, rtol=1e-12, atol=1e-12)
    assert np.array_equal(Pk, Pk.T)
    # and the discrete F is the first-order transition of A
    A = J_errdot_err(L, x, om + x[L.x["gyro_bias"]], fb + x[L.x["accel_bias"]], f.cfg.gnss_bias_tau_s)
    assert np.linalg.norm(F - (np.eye(L.ndx) + A * dt)) < 10 * dt * dt * (1 + np.linalg.norm(A) ** 2)


# ------------------------------------------------------------------------ guards
def _started(dtype=np.float64, layout="eskf"):
    f = Eskf(layout=layout, dtype=dtype)
    for k in range(1, 100):
        f.imu(k * 1000, np.zeros(3), np.array([0, 0, -G0]))
    f.initialise(50_000, np.array([0, 0, -G0]), f.cfg.mag_ned_gauss, np.zeros(3), np.zeros(3))
    for k in range(100, 400):
        f.imu(k * 1000, np.zeros(3), np.array([0, 0, -G0]))
    return f


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e9])
def test_bad_imu_sample_is_rejected_counted_and_state_untouched(bad):
    f = _started()
    snap = (f.x.copy(), f.xo.copy(), f.P.copy(), f.iv.copy())
    for axis in range(6):
        s = np.zeros(6)
        s[2 + 3 * (axis // 3)] = 0 if axis >= 3 else 0
        s[5] = -G0
        s[axis] = bad
        assert f.imu(400_000 + 1000, s[:3], s[3:]) == -1
    assert np.array_equal(f.x, snap[0]) and np.array_equal(f.xo, snap[1]) and np.array_equal(f.P, snap[2])
    assert f.counters()["n_bad_imu"] == 6
    assert f.iv[IV_T_LAST] == snap[3][IV_T_LAST]


@pytest.mark.parametrize("kind, dim", [("gnss_pos", 3), ("gnss_vel", 3), ("baro", 1), ("mag", 3)])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nonfinite_measurement_rejected_through_the_queue(kind, dim, bad):
    f = _started()
    z = np.zeros(dim)
    z[0] = bad
    assert f.push(kind, 390_000, z, np.ones(dim)) == 0
    x0, P0 = f.x.copy(), f.P.copy()
    for k in range(400, 600):
        f.imu(k * 1000, np.zeros(3), np.array([0, 0, -G0]))
    rec = f.status[["gnss_pos", "gnss_vel", "baro", "mag"].index(kind)]
    assert rec["n_nonfinite"] == 1 and rec["n_fused"] == 0
    assert np.all(np.isfinite(f.x)) and np.all(np.isfinite(f.P))
    # the horizon moved on (prediction ran) but no measurement changed the state: compare with a twin
    g = _started()
    for k in range(400, 600):
        g.imu(k * 1000, np.zeros(3), np.array([0, 0, -G0]))
    assert np.array_equal(f.x, g.x) and np.array_equal(f.P, g.P)
    assert not np.array_equal(x0, f.x) or not np.array_equal(P0, f.P)


def test_imu_time_jump_is_counted_and_survived():
    f = _started()
    P_before = f.P.copy()
    t = 400_000
    f.imu(t + 1000, np.zeros(3), np.array([0, 0, -G0]))
    f.imu(t + 1000 + 200_000, np.zeros(3), np.array([0, 0, -G0]))   # 200 ms jump: > 50 ms
    assert f.counters()["n_bad_dt"] == 1
    f.imu(t + 1000, np.zeros(3), np.array([0, 0, -G0]))             # backwards: dropped
    assert f.counters()["n_bad_dt"] == 2
    for k in range(1, 400):
        f.imu(t + 201_000 + k * 1000, np.zeros(3), np.array([0, 0, -G0]))
    assert np.all(np.isfinite(f.x)) and np.all(np.linalg.eigvalsh(f.P) > 0)
    ip = f.layout.dx["pos"]
    assert np.all(np.diag(f.P)[ip] > np.diag(P_before)[ip])       # covariance grew over the gap


def test_delayed_measurement_is_fused_at_its_sample_time():
    f = _started()
    t_sample = 330_000
    assert f.push("gnss_pos", t_sample, np.zeros(3), np.ones(3)) == 0
    for k in range(400, 700):
        f.imu(k * 1000, np.zeros(3), np.array([0, 0, -G0]))
    rec = f.status[0]
    assert rec["n_fused"] == 1 and rec["t_fused_us"] == t_sample
    # older than the horizon on arrival: late, counted, not fused
    assert f.push("gnss_pos", 100_000, np.zeros(3), np.ones(3)) == -1
    assert f.counters()["n_meas_late"] == 1


def test_variance_floor_engages_in_float32():
    f = _started(np.float32, layout="eskf15")
    ip = f.layout.dx["pos"].start + 2
    floor = float(f.var_min[ip])
    assert f.P[ip, ip] > 100 * floor
    assert fuse_direct(f, "baro", 0, [0.0], [1e-12]) == 0     # a (nonsensically) perfect baro
    assert f.P.dtype == np.float32
    assert f.P[ip, ip] == pytest.approx(floor)                 # would be ≈1e-12 (or < 0) without it
    assert np.all(np.isfinite(f.P)) and np.array_equal(f.P, f.P.T)


# ------------------------------------------------------------------------ float32
IR_SCRIPT = textwrap.dedent("""
    import numpy as np
    from numba.core import types as nbtypes
    from estimator.eskf import kernels as K
    from estimator.eskf.filter import Eskf, predict_direct
    f = Eskf(dtype=np.float32)
    for k in range(1, 300):
        f.imu(k * 1000, np.zeros(3), np.array([0, 0, -9.80665]))
    f.initialise(100_000, np.array([0, 0, -9.80665]), f.cfg.mag_ned_gauss, np.zeros(3), np.zeros(3))
    f.push("gnss_pos", 150_000, np.zeros(3), np.ones(3))
    for k in range(300, 600):
        f.imu(k * 1000, np.zeros(3), np.array([0, 0, -9.80665]))
    predict_direct(f, np.zeros(3), np.array([0, 0, -9.80665]), 0.001)
    bad = []
    # (eskf_step is inlined into eskf_imu, checked below; fuse_one is the fusion it calls)
    for kern in (K.fuse_one, K.eskf_predict):
        sig = [s for s in kern.nopython_signatures if str(s.args[0].dtype) == "float32"][0]
        arrays = [str(a.dtype) for a in sig.args if isinstance(getattr(a, "dtype", None), nbtypes.Float)]
        assert arrays and all(t == "float32" for t in arrays), arrays
        ir = kern.inspect_llvm(sig.args)
        assert "define" in ir
        for op in ("fadd double", "fsub double", "fmul double", "fdiv double", "fpext float"):
            if op in ir:
                bad.append((kern.__name__, op))
    # the packed entry points: float32 buffer (the IMU sample arrives as float64 and is cast once)
    for kern in (K.eskf_imu, K.eskf_predict_packed):
        sig = [s for s in kern.nopython_signatures if str(s.args[0].dtype) == "float32"][0]
        ir = kern.inspect_llvm(sig.args)
        for op in ("fadd double", "fsub double", "fmul double", "fdiv double", "fpext float"):
            if op in ir:
                bad.append((kern.__name__, op))
    print("BAD", bad)
""")


def test_float32_kernels_take_float32_and_emit_no_double_arithmetic(tmp_path):
    # a fresh cache dir: numba does not keep the IR of kernels loaded from its cache
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    r = subprocess.run([sys.executable, "-c", IR_SCRIPT], capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "BAD []", r.stdout


def test_float32_integration_tracks_float64_closely():
    out = {}
    for dt in (np.float64, np.float32):
        f = Eskf(dtype=dt)
        x = f.x.copy()
        L = f.layout
        x[L.x["vel"]] = [50.0, 10.0, 0.0]
        imu = np.tile(np.array([0.05, 0.02, 0.1, 0.1, -0.2, -G0]), (60_000, 1)).astype(dt)
        P = f.P.copy()
        # nominal only: a huge prediction loop, compiled
        for k in range(60):
            K.eskf_predict_batch(x, P, f.Pw, f.prm, L.lay, imu[k * 1000:(k + 1) * 1000], dt(0.001))
        out[dt] = x.astype(np.float64)
    L = eskf_layout("eskf")
    d = boxminus(L, out[np.float32], out[np.float64])
    assert np.degrees(np.linalg.norm(d[L.dx["att"]])) < 1e-3        # 60 s at 1 kHz
    assert np.linalg.norm(d[L.dx["vel"]]) < 1e-3
    assert np.linalg.norm(d[L.dx["pos"]]) < 0.02                    # 3.2 km away


# ------------------------------------------------------------------------ allocation
ALLOC_SCRIPT = textwrap.dedent("""
    import numpy as np
    from numba.core.runtime import rtsys
    from estimator.eskf.filter import Eskf, run_batch
    G0 = 9.80665
    def make(n):
        t = (np.arange(n, dtype=np.int64) + 1) * 1000
        imu = np.tile(np.array([0.01, -0.02, 0.03, 0.1, 0.0, -G0]), (n, 1))
        meas = []
        for k in range(300, n, 20):
            meas.append((k, "mag", int(t[k]), (0.2, 0.0, 0.4), (1e-4,) * 3))
            meas.append((k, "baro", int(t[k]), (0.0,), (0.01,)))
        for k in range(300, n, 200):
            meas.append((k, "gnss_pos", int(t[k]) - 120_000, (0.0, 0.0, 0.0), (1.0,) * 3))
            meas.append((k, "gnss_vel", int(t[k]) - 120_000, (0.0, 0.0, 0.0), (0.01,) * 3))
        return t, imu, meas
    def fresh():
        f = Eskf()
        f.initialise(0, np.array([0, 0, -G0]), f.cfg.mag_ned_gauss, np.zeros(3), np.zeros(3))
        return f
    w = fresh(); run_batch(w, *make(400))            # compile everything first
    out = []
    for n in (10, 10_000):
        f = fresh()
        args = make(n)
        a0 = rtsys.get_allocation_stats()
        fused = run_batch(f, *args)
        a1 = rtsys.get_allocation_stats()
        out.append((a1.alloc - a0.alloc, a1.free - a0.free, fused))
    print(out)
""")


def test_no_allocation_in_the_compiled_loop():
    env = dict(os.environ, NUMBA_NRT_STATS="1")
    r = subprocess.run([sys.executable, "-c", ALLOC_SCRIPT], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr
    (a10, f10, n10), (a10k, f10k, n10k) = eval(r.stdout.strip().splitlines()[-1])
    assert n10k > 500 and n10 == 0                   # the long loop really fused measurements
    assert a10 == a10k and f10 == f10k, (a10, a10k)  # only the per-call argument wrappers


# ------------------------------------------------------------------------ packed buffers
def test_packed_views_tile_the_two_buffers_and_match_the_kernel_views():
    from estimator.core.layout import ESKF_PACK

    f = Eskf(layout="eskf", dtype=np.float32)
    fb, ib = f._fb, f._ib
    views = {name: getattr(f, name) for name in ("x", "xo", "P", "Pw", "prm", "acc", "var_min", "var_max", "imu_d",
                                                 "mq_z", "mq_r", "wk", "lay", "iv", "imu_t", "mq_t", "mq_k",
                                                 "hcols", "imu_f")}
    # every named array is a view of fb (floats) or ib (ints), and together they tile each buffer
    cover_f = np.zeros(fb.size, int)
    cover_i = np.zeros(ib.size, int)
    for name, v in views.items():
        base, cover = (fb, cover_f) if name in ESKF_PACK.float_names else (ib, cover_i)
        assert np.shares_memory(v, base), name
        o = (v.__array_interface__["data"][0] - base.__array_interface__["data"][0]) // base.itemsize
        cover[o:o + v.size] += 1
    for st in (f.status.view(np.int64), f._att.view(np.int64), f._ah):    # status records, the attempt ring
        o = (st.__array_interface__["data"][0] - ib.__array_interface__["data"][0]) // 8
        cover_i[o:o + st.size] += 1
    assert np.all(cover_f == 1)
    assert np.all(cover_i[ESKF_PACK.header_len:] == 1) and np.all(cover_i[:ESKF_PACK.header_len] == 0)
    # the kernels carve the same arrays back from the header: mark each Python view, read it back in
    # compiled code (never box a kernel view to Python: the packed entry points are compiled without
    # NRT, and numba may reuse that compilation of ``unpack`` for a call from Python)
    order = ("x", "xo", "P", "Pw", "prm", "lay", "iv", "acc", "imu_t", "imu_d", "mq_t", "mq_k", "mq_z", "mq_r")
    for k, name in enumerate(order):
        views[name].reshape(-1)[-1] = 100 + k
    sizes, last = _probe_unpack(fb, ib)
    assert list(sizes) == [views[name].size for name in order]
    assert list(last) == [100 + k for k in range(len(order))]


@njit(cache=False)
def _probe_unpack(fb, ib):
    x, xo, P, Pw, prm, lay, iv, acc, imu_t, imu_d, mq_t, mq_k, mq_z, mq_r = K.unpack(fb, ib)[:14]
    sizes = np.array([x.size, xo.size, P.size, Pw.size, prm.size, lay.size, iv.size, acc.size, imu_t.size,
                      imu_d.size, mq_t.size, mq_k.size, mq_z.size, mq_r.size])
    last = np.array([x[-1], xo[-1], P[-1, -1], Pw[-1, -1], prm[-1], lay[-1], iv[-1], acc[-1], imu_t[-1],
                     imu_d[-1, -1], mq_t[-1], mq_k[-1], mq_z[-1, -1], mq_r[-1, -1]], np.float64)
    return sizes, last
