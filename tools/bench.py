"""``kfsitl bench kernels``: our compiled kernels against peer baselines, in one process.

Every kernel is compiled (warm-up) before timing; each case reports the median over several
repeats of µs per step. Ratios compare like with like: one call from Python per step on both
sides (that is how the 1 kHz scheduler calls a kernel); the batched figures (many steps inside
one compiled call) are reported too. These machines are shared and noisy: read the ratios.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np

from links.atomic_file import write_text as atomic_text

G = 9.80665


def _median_us(fn, n_calls: int, repeats: int = 5, steps_per_call: int = 1) -> float:
    fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n_calls):
            fn()
        out.append((time.perf_counter() - t0) / (n_calls * steps_per_call) * 1e6)
    return float(np.median(out))


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _rot(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _qexp(phi):
    th = np.linalg.norm(phi)
    if th < 1e-12:
        return np.array([1.0, *(0.5 * phi)])
    return np.array([math.cos(th / 2), *(math.sin(th / 2) / th * phi)])


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


class NumpyEskf15:
    """The straightforward NumPy ESKF-15 a newcomer writes: dense F, P = F P Fᵀ + Q."""

    def __init__(self, dt):
        self.dt = dt
        self.q = np.array([1.0, 0, 0, 0])
        self.v = np.zeros(3)
        self.p = np.zeros(3)
        self.bg = np.zeros(3)
        self.ba = np.zeros(3)
        self.P = np.eye(15) * 1e-2
        self.Q = np.eye(15) * 1e-8

    def F(self, w, f):
        dt = self.dt
        R = _rot(self.q)
        F = np.eye(15)
        F[0:3, 0:3] = _rot(_qexp(w * dt)).T
        F[0:3, 9:12] = -np.eye(3) * dt
        F[3:6, 0:3] = -R @ _skew(f) * dt
        F[3:6, 12:15] = -R * dt
        F[6:9, 3:6] = np.eye(3) * dt
        return F

    def predict(self, gyro, accel):
        w, f = gyro - self.bg, accel - self.ba
        F = self.F(w, f)
        R = _rot(self.q)
        v_new = self.v + (R @ f + np.array([0, 0, G])) * self.dt
        self.p = self.p + 0.5 * (self.v + v_new) * self.dt
        self.v = v_new
        self.q = _qmul(self.q, _qexp(w * self.dt))
        self.q /= np.linalg.norm(self.q)
        self.P = F @ self.P @ F.T + self.Q


N_KERNEL_CASES = 10      # what bench_kernels measures (its progress bar's total)


def bench_kernels(quick: bool = False, progress=lambda n_done: None) -> list[dict]:
    """The cases; ``progress(n_done)`` is told the number of cases measured after each."""
    from filterpy.kalman import KalmanFilter

    from estimator.core.status import MEAS_GNSS_POS
    from estimator.eskf import kernels as K
    from estimator.eskf.filter import Eskf, fuse_direct

    n_calls = 2000 if quick else 20000
    dt = 0.001
    gyro = np.array([0.01, -0.02, 0.03])
    accel = np.array([0.1, 0.05, -G])
    cases = []

    def case(name, mode, states, us, baseline=None, baseline_us=None):
        cases.append({"name": name, "mode": mode, "states": states, "us_per_step": us, "baseline": baseline,
                      "baseline_us": baseline_us, "ratio": (baseline_us / us) if baseline_us else None})
        progress(len(cases))

    # ---- peers ----
    npk = NumpyEskf15(dt)
    numpy_us = _median_us(lambda: npk.predict(gyro, accel), n_calls // 10)
    kf = KalmanFilter(dim_x=15, dim_z=3)
    kf.P = np.eye(15) * 1e-2
    kf.Q = np.eye(15) * 1e-8

    def filterpy_predict():
        kf.predict(F=npk.F(gyro, accel))     # F rebuilt from the state every step, as a user would
    filterpy_us = _median_us(filterpy_predict, n_calls // 10)
    kf22 = KalmanFilter(dim_x=22, dim_z=3)
    kf22.P = np.eye(22)
    kf22.R = np.eye(3)
    kf22.H = np.zeros((3, 22))
    kf22.H[:, 6:9] = np.eye(3)
    kf22.H[:, 19:22] = np.eye(3)
    z3 = np.zeros(3)
    filterpy_upd_us = _median_us(lambda: kf22.update(z3), n_calls // 10)

    for layout, states in (("eskf15", 15), ("eskf", 22)):
        f = Eskf(layout=layout)
        f.initialise(0, -np.array([0, 0, -G]) * -1, f.cfg.mag_ned_gauss, np.zeros(3), np.zeros(3))
        fb, ib = f._fb, f._ib

        def ours():
            K.eskf_predict_packed(fb, ib, gyro, accel, dt)
        us = _median_us(ours, n_calls)
        if states == 15:
            case("eskf15_predict", "per_call", 15, us, "filterpy.KalmanFilter.predict (F rebuilt)", filterpy_us)
            case("eskf15_predict_vs_numpy", "per_call", 15, us, "NumPy ESKF-15 predict", numpy_us)
            imu = np.tile(np.concatenate([gyro, accel]), (1000, 1))
            bus = _median_us(lambda: K.eskf_predict_batch_packed(fb, ib, imu, dt), max(5, n_calls // 1000),
                             steps_per_call=1000)
            case("eskf15_predict", "batched", 15, bus)
        else:
            case("eskf22_predict", "per_call", 22, us)
            huge = np.full(3, 1e8)            # keeps P from collapsing over many timed updates
            assert fuse_direct(f, "gnss_pos", 0, z3, huge) == 0

            def upd():
                K.eskf_fuse_packed(fb, ib, MEAS_GNSS_POS, 0, z3, huge, None)
            uus = _median_us(upd, n_calls)
            case("eskf22_gnss_pos_update", "per_call", 22, uus, "filterpy.KalmanFilter.update (z=3, Joseph)",
                 filterpy_upd_us)
    cases += bench_inekf(n_calls)
    progress(len(cases))
    cases += bench_mekf(n_calls)
    progress(len(cases))
    return cases


def bench_inekf(n_calls: int) -> list[dict]:
    """InEKF predict through its per-sample entry point (horizon + output predictor, no fusion)."""
    from estimator.inekf.filter import Inekf

    gyro = np.array([0.01, -0.02, 0.03])
    accel = np.array([0.1, 0.05, -G])
    f = Inekf()
    f.warmup()
    for k in range(1, 200):
        f.imu(k * 1000, gyro, accel)
    f.initialise(100_000, accel, f.cfg.mag_ned_gauss, np.zeros(3), np.zeros(3))
    t = [200_000]

    def ours():
        t[0] += 1000
        f.imu(t[0], gyro, accel)
    us = _median_us(ours, n_calls)
    return [{"name": "inekf_predict", "mode": "per_call", "states": f.layout.ndx, "us_per_step": us,
             "baseline": None, "baseline_us": None, "ratio": None}]


def bench_mekf(n_calls: int) -> list[dict]:
    """MEKF (attitude + gyro bias) vs the ``ahrs`` package EKF (gyro + accel + mag per call)."""
    from ahrs.filters import EKF

    from estimator.mekf.filter import Mekf, MekfConfig

    out = []
    gyro = np.array([0.01, -0.02, 0.03])
    accel = np.array([0.1, 0.05, -G])
    mag = np.array([0.2, 0.01, 0.43])
    ekf = EKF(frequency=1000.0, frame="NED", magnetic_ref=mag)
    ekf.mag = mag[None, :]           # marks the filter as gyro+acc+mag (its h() then predicts both)
    q = np.array([1.0, 0.0, 0.0, 0.0])

    def peer():
        nonlocal q
        q = ekf.update(q, gyro, accel, mag)
    peer_us = _median_us(peer, max(200, n_calls // 50))
    for every, label in ((1, "update every step"), (10, "tilt update at 100 Hz")):
        f = Mekf(MekfConfig(accel_fuse_every=every))
        f.warmup()
        for k in range(1, 60):
            f.imu(k * 1000, gyro, accel)
        f.initialise(59_000, accel, mag)
        t = [60_000]

        def ours():
            t[0] += 1000
            f.imu(t[0], gyro, accel)
        us = _median_us(ours, n_calls)
        out.append({"name": f"mekf_predict_update ({label})", "mode": "per_call", "states": 6, "us_per_step": us,
                    "baseline": "ahrs.filters.EKF.update (gyro+acc+mag)", "baseline_us": peer_us,
                    "ratio": peer_us / us})
        n = 1000
        tt = np.arange(n, dtype=np.int64) * 1000
        g = np.tile(gyro, (n, 1))
        a = np.tile(accel, (n, 1))
        base = [t[0]]

        def batch():
            base[0] += n * 1000
            f.run_batch(tt + base[0], g, a)
        bus = _median_us(batch, max(5, n_calls // 1000), steps_per_call=n)
        out.append({"name": f"mekf_predict_update ({label})", "mode": "batched", "states": 6, "us_per_step": bus,
                    "baseline": None, "baseline_us": None, "ratio": None})
    return out


def print_table(cases: list[dict]) -> None:
    print(f"{'case':44s} {'mode':9s} {'n':>3s} {'µs/step':>9s} {'baseline µs':>12s} {'ratio':>8s}  baseline")
    for c in cases:
        b = f"{c['baseline_us']:.2f}" if c["baseline_us"] else "-"
        r = f"{c['ratio']:.1f}×" if c["ratio"] else "-"
        print(f"{c['name']:44s} {c['mode']:9s} {c['states']:3d} {c['us_per_step']:9.3f} {b:>12s} {r:>8s}  "
              f"{c['baseline'] or ''}")


def run_bench(what: str, json_path: str | None, quick: bool = False) -> int:
    if what != "kernels":
        raise ValueError(f"unknown benchmark {what!r} (known: kernels)")
    from tools.progress import ProgressBar, bar_enabled

    with ProgressBar("bench kernels", N_KERNEL_CASES, enabled=bar_enabled(False), unit="cases", rtf=False) as bar:
        bar.update(0)
        cases = bench_kernels(quick=quick, progress=bar.update)
    print_table(cases)
    if json_path:
        atomic_text(json_path, json.dumps({"cases": cases}, indent=2) + "\n")
    return 0
