"""``--filter ukf`` / ``ckf`` (``ukfm`` = ``ukf``): the UKF-M peer (ukf.py) run like the ESKF, on a delayed
fusion horizon, with the scaled unscented transform (``points="ut"``) or the cubature rule (``"cubature"``).

Same structure as the ESKF firmware filter, so the two compare on the same SITL runs:

* every IMU sample goes into a ring buffer and advances the current-time output state ``xo``
  (the ESKF's own nominal integration, ``eskf.kernels.nominal_step``);
* the horizon runs ``delay_us`` behind the newest sample. It predicts the sigma points over each
  covariance interval (``cov_decim`` samples, 10 ms by default) with the interval's mean sample,
  and splits an interval where a queued measurement's sample time falls, so every measurement is
  fused at its own sample time;
* a fusion is gated on its NIS (the UKF's own innovation covariance; a rejected update is undone
  and counted) and recorded in the same status records as the ESKF's;
* after a fusion ``xo`` is re-propagated from the horizon through the buffered samples.

Alignment is the ESKF's (align.py): the same initial state and correlated initial covariance.
NaN/Inf or out-of-range IMU samples and samples with a bad ``dt`` are rejected and counted;
non-finite measurements are rejected and counted, and never touch the state.

The UKF costs ~17 µs per prediction and ~20 µs per update (22 states, float64; the UT and the cubature
rule alike), about 100 times the ESKF's: this filter is a reference peer, not a flight filter.
"""

from __future__ import annotations

import math

import numpy as np

from estimator.core.align import initial_covariance, initial_nominal
from estimator.core.attempts import AttemptRing, ring_counters
from estimator.core.kernel_common import imu_sample_ok
from estimator.core.params import PRM
from estimator.core.snapshot import fill_snapshot
from estimator.core.status import FUSE_REJECT_GATE, FUSE_REJECT_NONFINITE, MEAS, MEAS_DIM, new_status
from estimator.eskf import kernels as EK
from estimator.eskf.filter import EskfConfig
from estimator.ukfm.ukf import KINDS, Ukfm


class UkfmFilter:
    """The UKF-M on the ESKF's delayed horizon; an ``estimator.api.NavFilter``."""

    name = "ukfm"
    estimates_position = True

    def __init__(self, config: EskfConfig | None = None, layout: str = "eskf", dtype=np.float64,
                 points: str = "cubature", name: str = "ukfm", **ut):
        """``points`` and ``ut`` (alpha, beta, kappa, form) as ``ukf.Ukfm``; ``name`` the --filter name."""
        self.cfg = c = config or EskfConfig()
        self.name = name
        self._points = (points, ut)
        self.u = Ukfm(c, layout=layout, dtype=dtype, points=points, **ut)
        self.layout = L = self.u.layout
        self.prm = self.u.prm
        self.dtype = np.dtype(dtype)
        self.x = self.u.x                    # horizon state (the UKF's)
        self.P = self.u.P
        self.xo = np.zeros(L.nx, self.dtype)  # current-time output state
        self.xo[L.x["att"].start] = 1.0
        self.status = new_status(self.dtype)
        self._ring = AttemptRing(self.dtype)  # every fusion attempt's record (core/attempts.py)
        n = c.imu_buffer
        self._rt = np.zeros(n, np.int64)
        self._rd = np.zeros((n, 6))
        self._head = self._count = 0
        self._queue: list[tuple[int, int, str, np.ndarray, np.ndarray]] = []
        self._qseq = 0
        self._acc = np.zeros(6)
        self._acc_n = 0
        self.t_horizon_us = -1
        self.t_last_us = -1
        self._init = False
        self._gates = {k: float(c.gates_sigma.get(k, 5.0)) ** 2 for k in KINDS}
        self._n = {"n_imu": 0, "n_bad_dt": 0, "n_bad_imu": 0, "n_imu_overflow": 0, "n_meas_late": 0,
                   "n_meas_bad": 0, "n_cov_predict": 0}

    # ------------------------------------------------------------------ API of the firmware filters
    @property
    def initialised(self) -> bool:
        return self._init

    @property
    def q_nb(self):
        return self.xo[self.layout.x["att"]]

    @property
    def v_ned_mps(self):
        return self.xo[self.layout.x["vel"]]

    @property
    def p_ned_m(self):
        return self.xo[self.layout.x["pos"]]

    @property
    def covariance(self):
        return self.P

    def block(self, name: str):
        return self.xo[self.layout.x[name]]

    def counters(self) -> dict[str, int]:
        return {**self._n, **ring_counters(self._ring.ah)}

    def drain_attempts(self, out) -> int:
        """Move the fusion attempts recorded since the last call into ``out`` (oldest first, as many as
        fit; ``attempt_dtype`` of the filter's dtype); returns how many (core/attempts.py)."""
        return self._ring.drain(out)

    @property
    def has_mag_bias(self) -> bool:
        return self.layout.has("mag_bias")

    @property
    def has_gnss_bias(self) -> bool:
        return self.layout.has("gnss_bias")

    @property
    def gyro_bias_rps(self):
        return self.xo[self.layout.x["gyro_bias"]]

    def covariance_nav(self):
        """The UKF's P: its retraction is the ESKF's (right, body-frame attitude error)."""
        return self.P

    def snapshot_into(self, gyro_b_rps, out) -> None:
        """The published state into ``out`` (``snapshot.SNAP``): xo, the horizon P's σ, gyro − bias."""
        fill_snapshot(out, self.q_nb, self.v_ned_mps, self.p_ned_m, self.P, self.layout, gyro_b_rps,
                      self.gyro_bias_rps)

    def warmup(self) -> None:
        """Compile the UKF and nominal kernels on a scratch copy (no state is touched)."""
        w = Ukfm(self.cfg, layout=self.layout.name, dtype=self.dtype, points=self._points[0], **self._points[1])
        w.start(self.x.copy(), np.eye(self.layout.ndx))
        w.predict(np.zeros(3), np.array([0.0, 0.0, -9.8]), 0.01)
        w.fuse("baro", (0.0,), (1.0,))
        AttemptRing(self.dtype, 2).capture(new_status(self.dtype))      # the ring's compiled capture
        xs = self.xo.copy()
        EK.nominal_step(xs, self.layout.lay, self.prm, 0.0, 0.0, 0.0, 0.0, 0.0, -9.8, self.dtype.type(0.001))

    def initialise(self, t_us: int, accel_mean_b, mag_b, p_ned_m, v_ned_mps,
                   gnss_sigma=(1.0, 1.0, 2.0), baro_from_gnss: bool = False, gyro_bias_rps=None) -> None:
        L = self.layout
        m_ned = self.prm[PRM["mag_n_x"]:PRM["mag_n_x"] + 3].astype(np.float64)
        x0 = initial_nominal(L, accel_mean_b, mag_b, m_ned, p_ned_m, v_ned_mps)
        if gyro_bias_rps is not None:         # optional prior (a stationary start's mean gyro), as the ESKF
            x0[L.x["gyro_bias"]] = gyro_bias_rps
        self.u.start(x0, initial_covariance(L, self.cfg, gnss_sigma, baro_from_gnss))
        self.t_horizon_us = int(t_us)
        # drop buffered samples at or before the start; the rest are the horizon's future
        while self._count and self._rt[self._tail()] <= t_us:
            self._pop()
        self._init = True
        self._repropagate()

    def push(self, kind: str, t_us: int, z, var) -> int:
        if kind not in KINDS:
            self._n["n_meas_bad"] += 1
            return -1
        if self._init and t_us < self.t_horizon_us:
            self._n["n_meas_late"] += 1
            return -1
        m = MEAS_DIM[kind]
        self._queue.append((int(t_us), self._qseq, kind, np.asarray(z, float)[:m].copy(),
                            np.asarray(var, float)[:m].copy()))
        self._qseq += 1
        self._queue.sort()
        return 0

    def imu(self, t_us: int, gyro_b_rps, accel_b_mps2) -> int:
        g = np.asarray(gyro_b_rps, float)
        a = np.asarray(accel_b_mps2, float)
        if not imu_sample_ok(self.prm, g[0], g[1], g[2], a[0], a[1], a[2]):    # the kernels' own check
            self._n["n_bad_imu"] += 1
            return -1
        dt_us = t_us - self.t_last_us
        if self.t_last_us >= 0 and dt_us <= 0:
            # time went backwards or repeated: rejected (−1, as the other filters), nothing changes
            self._n["n_bad_dt"] += 1
            return -1
        if self.t_last_us >= 0 and dt_us > self.cfg.max_imu_dt_us:
            self._n["n_bad_dt"] += 1
            self.t_last_us = max(self.t_last_us, t_us)
            return 0
        self._n["n_imu"] += 1
        if self.t_last_us >= 0:
            EK.nominal_step(self.xo, self.layout.lay, self.prm, g[0], g[1], g[2], a[0], a[1], a[2],
                            self.dtype.type(dt_us * 1e-6))
        self.t_last_us = t_us
        if self._count == self._rt.shape[0]:
            self._pop()
            self._n["n_imu_overflow"] += 1
        self._rt[self._head] = t_us
        self._rd[self._head, :3] = g
        self._rd[self._head, 3:] = a
        self._head = (self._head + 1) % self._rt.shape[0]
        self._count += 1
        if not self._init:
            return 0
        return self._advance(t_us - self.cfg.delay_us)

    # ------------------------------------------------------------------ the horizon
    def _tail(self) -> int:
        return (self._head - self._count) % self._rt.shape[0]

    def _pop(self):
        i = self._tail()
        self._count -= 1
        return int(self._rt[i]), self._rd[i]

    def _advance(self, t_target: int) -> int:
        nf = 0
        decim = self.cfg.cov_decim
        while self._count and self._rt[self._tail()] <= t_target:
            t_s, d = self._pop()
            self._acc += d
            self._acc_n += 1
            due = bool(self._queue) and self._queue[0][0] <= t_s
            if self._acc_n < decim and not due:
                continue
            mean = self._acc / self._acc_n
            if self.u.predict(mean[:3], mean[3:], (t_s - self.t_horizon_us) * 1e-6):
                self._n["n_cov_predict"] += 1
            self._acc[:] = 0.0
            self._acc_n = 0
            self.t_horizon_us = t_s
            while self._queue and self._queue[0][0] <= t_s:
                t_m, _, kind, z, var = self._queue.pop(0)
                nf += 1
                self._fuse(kind, t_m, z, var)
                self._ring.capture(self.status)
        if nf:
            self._repropagate()
        return nf

    def _fuse(self, kind: str, t_us: int, z, var) -> None:
        st = self.status[MEAS[kind]]
        m = z.shape[0]
        st["t_us"] = t_us
        st["dim"] = m
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(var)) and np.all(var > 0)):
            st["flags"], st["fused"], st["rejected"] = FUSE_REJECT_NONFINITE, False, True
            st["n_nonfinite"] += 1
            st["n_rejected"] += 1
            return
        x0, P0 = self.x.copy(), self.P.copy()
        ok = self.u.fuse(kind, z, var)
        y = z - np.asarray(self.u.yhat[:m], float)
        # the update leaves S's lower Cholesky factor in its lower triangle: NIS = ‖L⁻¹ y‖²
        Lc = np.tril(np.asarray(self.u.S[:m, :m], float))
        try:
            w = np.linalg.solve(Lc, y) if ok else np.full(m, np.inf)
            nis = float(w @ w)
        except np.linalg.LinAlgError:
            nis = math.inf
        ratio = nis / self._gates[kind]
        st["innov"][:m], st["innov_var"][:m] = y, np.sum(Lc * Lc, axis=1)
        st["nis"], st["test_ratio"] = nis, ratio
        if not ok or not math.isfinite(nis) or ratio > 1.0 or not np.all(np.isfinite(self.x)):
            self.x[:], self.P[:] = x0, P0                 # undo: the state is untouched by a rejection
            st["flags"] = FUSE_REJECT_GATE if math.isfinite(nis) else FUSE_REJECT_NONFINITE
            st["fused"], st["rejected"] = False, True
            st["n_rejected"] += 1
            return
        st["flags"], st["fused"], st["rejected"] = 0, True, False
        st["t_fused_us"] = t_us
        st["n_fused"] += 1
        st["nis_sum"] += nis

    def _repropagate(self) -> None:
        """xo = the horizon state advanced through every buffered sample (the output predictor)."""
        self.xo[:] = self.x
        t_prev = self.t_horizon_us
        n = self._rt.shape[0]
        lay, prm, T = self.layout.lay, self.prm, self.dtype.type
        for j in range(self._count):
            i = (self._head - self._count + j) % n
            d = self._rd[i]
            t = int(self._rt[i])
            EK.nominal_step(self.xo, lay, prm, d[0], d[1], d[2], d[3], d[4], d[5], T((t - t_prev) * 1e-6))
            t_prev = t
