"""MEKF: right (body-frame) attitude error, q = q̂ ⊗ Exp(δθ); attitude + gyro bias AHRS, 6 states
(9 with ``MekfConfig(accel_bias=True)``: + accelerometer bias).

``Mekf`` is the thin Python owner of the kernel arrays (mekf/kernels.py has the math and the
design notes: tilt from velocity differences, or from the accelerometer with kinematic
compensation and a norm gate; 3-D mag and heading; delayed fusion against a ring of
gyro-propagated attitudes). It validates shapes and dtypes once, calls the compiled kernels, and
exposes read-only views. One instance runs in float32 or float64 from the same kernels.

Usage::

    f = Mekf(MekfConfig(accel_bias=True), dtype=np.float32); f.warmup()
    f.imu(t_us, gyro_b_rps, accel_b_mps2)        # every IMU sample (plain tilt is fused from it)
    f.initialise()                               # once, from the averaged samples (+ a mag)
    f.set_velocity_ned(v_ned_mps, t_sample_us, var)   # every GNSS fix: the tilt reference in motion
    f.push("heading", t_sample_us, m_b_gauss, var)    # magnetic heading; or "mag" (3-D), "gravity"
    f.set_kinematic_accel(a_ned_mps2, t_us)      # alternatives: an NED acceleration held, or
    f.set_body_velocity(v_b_mps, t_us)           # airspeed along body x: a_b ≈ ω × v_b (steady turns)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from estimator.core.align import euler_to_quat_np, heading_from_mag, tilt_from_accel
from estimator.core.attempts import drain_ring, ring_counters
from estimator.core.layout import MEKF_PACK, StateLayout, mekf_layout
from estimator.core.params import IV, MEKF_INT_NAMES, MIV, MPRM, N_MEKF_INTS, N_MEKF_PARAMS
from estimator.core.status import MAX_MEAS_DIM, MEAS, MEAS_DIM, MEAS_KINDS, attempt_dtype, status_dtype
from estimator.mekf import kernels as K

DEG = np.pi / 180.0
MEKF_KINDS = ("mag", "heading", "gravity")
# shared int slots the MEKF does not use (it has no aiding control: eskf/aid_control.py)
_ESKF_ONLY = ("n_imu_overflow", "n_cov_predict", "n_pos_reset", "n_vel_reset", "n_mag_heading", "n_mag_off",
              "n_mag_3d")


@dataclass
class MekfConfig:
    """Tuning, in physical units. Noise figures match the ``default`` sensor profile's IMU."""

    gyro_noise: float = 0.0028 * DEG          # rad/s/√Hz
    gyro_bias_rw: float = 1e-5                # rad/s²/√Hz
    accel_bias: bool = False                  # add an accelerometer-bias block (9 error states)
    accel_bias_rw: float = 1e-4               # m/s³/√Hz (accel_bias only)
    accel_sigma_mps2: float = 0.5             # 1-σ per axis of the window-mean accelerometer as gravity
    accel_fuse_every: int = 10                # tilt update every N IMU samples (10 → 100 Hz); 0: never
    accel_norm_gate_mps2: float = 0.1 * 9.80665   # |‖f‖ − ‖ĥ‖| gate (PX4: ±10% of g); ≤ 0: off
    kin_timeout_us: int = 500_000             # kinematic input older than this is not used
    vel_sigma_mps: float = 0.05               # velocity fixes (set_velocity_ned) given without a variance
    vel_window_us: int = 150_000              # shortest velocity-difference interval that is fused
    kin_accel_sigma_mps2: float = 0.25        # 1-σ per axis of the velocity-difference tilt reference beyond
    #                                           the fixes' own noise: accelerometer bias (20 mg) and vibration
    gates_sigma: dict = field(default_factory=lambda: {"mag": 5.0, "heading": 5.0, "gravity": 5.0})
    mag_ned_gauss: tuple = (0.215, 0.014, 0.433)
    gravity_mps2: float = 9.80665
    gyro_limit_rps: float = 35.0              # ±2000 °/s
    accel_limit_mps2: float = 16 * 9.80665
    max_imu_dt_us: int = 50_000
    history: int = 256                        # attitude-history samples: the oldest fusable delay
    meas_queue: int = 16
    # initial 1-σ uncertainty
    sigma0_tilt_rad: float = 3.0 * DEG
    sigma0_yaw_rad: float = 10.0 * DEG        # heading from a magnetometer or a heading value
    sigma0_yaw_unknown_rad: float = 90.0 * DEG  # no heading source at initialisation
    sigma0_gyro_bias_rps: float = 0.5 * DEG
    sigma0_accel_bias_mps2: float = 0.3       # accel_bias only (the default profile: 20 mg 1-σ per axis)


def mekf_accel_bias_layout() -> StateLayout:
    """The ``mekf_ba`` layout (layout.py): ``mekf`` plus the accelerometer bias, 9 error states."""
    return mekf_layout(accel_bias=True)


def _floors(layout, dtype) -> tuple[np.ndarray, np.ndarray]:
    """Per-index variance floors and ceilings (float32 needs larger floors)."""
    f32 = np.dtype(dtype) == np.float32
    vmin = np.empty(layout.ndx)
    vmin[layout.dx["att"]] = 1e-10 if f32 else 1e-14
    vmin[layout.dx["gyro_bias"]] = 1e-13 if f32 else 1e-18
    vmax = np.empty(layout.ndx)
    vmax[layout.dx["att"]] = (np.pi / 2) ** 2
    vmax[layout.dx["gyro_bias"]] = (10 * DEG) ** 2
    if layout.has("accel_bias"):
        vmin[layout.dx["accel_bias"]] = 1e-9 if f32 else 1e-14
        vmax[layout.dx["accel_bias"]] = 2.0 ** 2
    return vmin.astype(dtype), vmax.astype(dtype)


class Mekf:
    """Multiplicative EKF AHRS (attitude + gyro bias [+ accelerometer bias]) over the ``mekf`` layout
    (``mekf_ba`` with ``accel_bias``)."""

    name = "mekf"

    def __init__(self, config: MekfConfig | None = None, dtype=np.float64):
        dtype = np.dtype(dtype)
        if dtype not in (np.float32, np.float64):
            raise ValueError(f"dtype must be float32 or float64, not {dtype}")
        self.cfg = cfg = config or MekfConfig()
        if cfg.history < 2 or cfg.meas_queue < 1:
            raise ValueError("history must be ≥ 2 and meas_queue ≥ 1")
        self.layout = L = mekf_layout(accel_bias=cfg.accel_bias)
        self.dtype = dtype
        n = L.ndx
        H, Q = cfg.history, cfg.meas_queue
        # every kernel array is a view of two buffers (layout.MEKF_PACK: argument unboxing
        # dominates a per-sample call from Python otherwise)
        self._fb, self._ib, v = MEKF_PACK.allocate(dtype, K.buffer_shapes(
            n, L.nx, N_MEKF_PARAMS, N_MEKF_INTS, L.lay.shape[0], H, Q, len(MEAS_KINDS), dtype))
        v["status"] = v["status"].view(status_dtype(dtype))
        self.x, self.P, self.prm, self.acc = v["x"], v["P"], v["prm"], v["acc"]
        self.hist_q, self.hist_a, self.mq_z, self.mq_r = v["hist_q"], v["hist_a"], v["mq_z"], v["mq_r"]
        self.var_min, self.var_max = v["var_min"], v["var_max"]
        self.lay, self.iv, self.hist_t, self.mq_t = v["lay"], v["iv"], v["hist_t"], v["mq_t"]
        self.mq_k, self.hcols, self.status = v["mq_k"], v["hcols"], v["status"]
        self._att, self._ah = v["attempts"].view(attempt_dtype(dtype)), v["attempt_head"]   # core/attempts.py
        self.lay[:] = L.lay
        self.x[L.x["att"].start] = 1.0
        self.mq_k[:] = -1
        self.status["t_fused_us"] = -1
        self.status["t_us"] = -1
        self.var_min[:], self.var_max[:] = _floors(L, dtype)
        self._z = np.zeros(MAX_MEAS_DIM, dtype)
        self._r = np.zeros(MAX_MEAS_DIM, dtype)
        self._last_mag = None
        self._apply_config()

    # ---------------------------------------------------------------- configuration
    def _apply_config(self) -> None:
        c, p, iv = self.cfg, self.prm, self.iv
        p[MPRM["gyro_noise"]] = c.gyro_noise
        p[MPRM["gyro_bias_rw"]] = c.gyro_bias_rw
        p[MPRM["accel_bias_rw"]] = c.accel_bias_rw if c.accel_bias else 0.0
        p[MPRM["accel_sigma"]] = c.accel_sigma_mps2
        p[MPRM["accel_norm_gate"]] = c.accel_norm_gate_mps2
        for kind in MEKF_KINDS:
            p[MPRM[f"gate_{kind}"]] = c.gates_sigma[kind]
        p[MPRM["mag_n_x"]:MPRM["mag_n_x"] + 3] = c.mag_ned_gauss
        p[MPRM["gravity"]] = c.gravity_mps2
        p[MPRM["gyro_limit"]] = c.gyro_limit_rps
        p[MPRM["accel_limit"]] = c.accel_limit_mps2
        iv[MIV["max_dt_us"]] = c.max_imu_dt_us
        iv[MIV["grav_every"]] = c.accel_fuse_every
        iv[MIV["kin_timeout_us"]] = c.kin_timeout_us

    def set_mag_reference(self, m_ned_gauss) -> None:
        self.prm[MPRM["mag_n_x"]:MPRM["mag_n_x"] + 3] = m_ned_gauss

    def set_kinematic_accel(self, a_ned_mps2, t_us: int | None = None) -> None:
        """Kinematic acceleration estimate (NED, m/s²) valid at t_us (default: the filter time).

        Subtracted from the tilt reference until replaced, cleared, or older than kin_timeout_us.
        """
        a = a_ned_mps2
        K.mekf_set_kinematics(self.prm, self.iv, K.KIN_A_NED, self._t(t_us), float(a[0]), float(a[1]), float(a[2]))

    def set_body_velocity(self, v_b_mps, t_us: int | None = None) -> None:
        """Body-frame velocity (m/s), e.g. (TAS, 0, 0): the tilt reference subtracts a_b ≈ ω × v_b.

        Valid in steady turns only (v̇_b ≈ 0). Its gyro-bias column [v_b]× is a V-long lever: an
        accelerometer bias the model lacks becomes a gyro-bias error (20 mg at 50 m/s: 0.2 °/s, then
        drift in tilt). With GNSS velocity, use ``set_velocity_ned`` instead."""
        v = v_b_mps
        K.mekf_set_kinematics(self.prm, self.iv, K.KIN_V_BODY, self._t(t_us), float(v[0]), float(v[1]), float(v[2]))

    def set_velocity_ned(self, v_ned_mps, t_us: int | None = None, var=None) -> int:
        """A velocity fix (NED, m/s; e.g. GNSS) sampled at ``t_us`` (≤ the filter time; default: now),
        with variance ``var`` per axis (default: ``vel_sigma_mps``²). Call it with every fix.

        Consecutive fixes give the kinematic acceleration over the interval between them, which is
        fused, at the second fix's sample time, against the accelerometer integrated over the same
        interval (mekf.kernels.mekf_velocity_fix): the tilt reference of a turning, accelerating
        vehicle. While fixes keep coming, the uncompensated window-mean tilt updates are not made.
        Returns the fusion's FUSE_* code (≥ 0), −2 if the fix only started an interval, −3 if it fell
        inside the current one (shorter than ``vel_window_us``), −1 refused.
        """
        v = v_ned_mps
        vv = self.cfg.vel_sigma_mps ** 2 if var is None else float(np.max(var))
        return K.mekf_velocity_fix(self._fb, self._ib, self._t(t_us), float(v[0]), float(v[1]),
                                   float(v[2]), vv, self.cfg.kin_accel_sigma_mps2 ** 2, int(self.cfg.vel_window_us))

    def clear_kinematics(self) -> None:
        K.mekf_set_kinematics(self.prm, self.iv, K.KIN_NONE, self._t(None), 0.0, 0.0, 0.0)

    def _t(self, t_us):
        return int(self.iv[IV["t_last_imu_us"]]) if t_us is None else int(t_us)

    # ---------------------------------------------------------------- compiled calls
    def imu(self, t_us: int, gyro_b_rps, accel_b_mps2) -> int:
        """One IMU sample: float64 3-vectors (numpy arrays), converted to the filter dtype inside.

        Returns fusions attempted (≥ 0) or −1 if rejected (counted, state unchanged).
        """
        return K.mekf_step(self._fb, self._ib, t_us, gyro_b_rps, accel_b_mps2)

    def run_batch(self, t_us, gyro_b_rps, accel_b_mps2, q_out=None) -> int:
        """Run many IMU samples in one compiled call: t_us (N) int64, gyro/accel (N×3) float64.

        ``q_out`` (N×4, this dtype) receives q_nb after each sample when given.
        """
        t = np.ascontiguousarray(t_us, np.int64)
        g = np.ascontiguousarray(gyro_b_rps, np.float64)
        a = np.ascontiguousarray(accel_b_mps2, np.float64)
        if g.shape != (t.shape[0], 3) or a.shape != (t.shape[0], 3):
            raise ValueError("gyro and accel must be N×3 with N = len(t_us)")
        if q_out is None:
            q_out = np.zeros((0, 4), self.dtype)
        elif q_out.dtype != self.dtype or q_out.shape != (t.shape[0], 4) or not q_out.flags.c_contiguous:
            raise ValueError("q_out must be a C-contiguous N×4 array of the filter dtype")
        return K.mekf_run_batch(self._fb, self._ib, t, g, a, q_out)

    def push(self, kind: str, t_us: int, z, var) -> int:
        """Queue measurement ``kind`` sampled at ``t_us``, with variances ``var``.

        ``mag``: body field, gauss (3); ``gravity``: specific force, m/s² (3); ``heading``: either
        one true heading (rad) from a source independent of this filter, or the raw body field
        (3 values, gauss) for the magnetic heading, levelled inside the model; var in rad².

        Fused at the next IMU sample at or after t_us, against the attitude at t_us.
        Returns 0, or −1 late, −2 queue full, −3 unknown kind / bad size (all counted).
        """
        if kind not in MEKF_KINDS:
            self.iv[IV["n_meas_bad"]] += 1
            return -3
        zz = np.asarray(z, float).reshape(-1)
        m = MEAS_DIM[kind]
        if kind == "heading" and zz.shape[0] == 3:       # magnetic heading from the raw field
            m = 3
        nvar = 1 if kind == "heading" else m
        rr = np.broadcast_to(np.asarray(var, float).reshape(-1), (nvar,)) if np.size(var) in (1, nvar) else None
        if zz.shape[0] != m or rr is None:
            self.iv[IV["n_meas_bad"]] += 1
            return -3
        if kind == "mag":
            self._last_mag = zz.copy()
        self._z[:m] = zz
        self._r[:nvar] = rr
        return K.mekf_push_meas(self.iv, self.hist_t, self.mq_t, self.mq_k, self.mq_z, self.mq_r,
                                MEAS[kind], t_us, self._z, self._r, m)

    def heading_from_mag(self, m_b_gauss) -> float:
        """True heading (rad) of a body-frame field sample, levelled with the current tilt estimate
        and referred to true north by the world-model declination. For display and logs: to fuse a
        magnetic heading, push the raw field as ``heading`` (3 values), not this value (see
        models/heading.py: levelling with the filter's own tilt is part of that model)."""
        roll, pitch, _ = self.euler_rad
        m_ned = self.prm[MPRM["mag_n_x"]:MPRM["mag_n_x"] + 3].astype(np.float64)
        return heading_from_mag(m_b_gauss, float(roll), float(pitch), m_ned)

    # ---------------------------------------------------------------- initialisation
    def initialise(self, t_us: int | None = None, accel_mean_b=None, mag_b=None, heading_rad=None,
                   gyro_bias_rps=None) -> None:
        """Align from sensor data alone and start the filter at sample time ``t_us``.

        Tilt from ``accel_mean_b`` (default: the mean of the IMU samples received so far; the
        vehicle should be unaccelerated), heading from ``mag_b`` (default: the last pushed mag
        sample) against the world-model field, or from ``heading_rad``; with neither, yaw = 0 with
        a 90° σ. ``gyro_bias_rps`` is an optional prior (e.g. the mean gyro of a stationary start).
        """
        c, L = self.cfg, self.layout
        if t_us is None:
            t_us = int(self.iv[IV["t_last_imu_us"]])
        if accel_mean_b is None:
            npre = int(self.iv[MIV["pre_n"]])
            if npre == 0:
                raise ValueError("no IMU samples yet: pass accel_mean_b")
            accel_mean_b = self.acc[K.ACC_PF:K.ACC_PF + 3].astype(np.float64) / npre
        if mag_b is None and heading_rad is None:
            mag_b = self._last_mag
        roll, pitch = tilt_from_accel(accel_mean_b)
        sy = c.sigma0_yaw_rad
        if heading_rad is not None:
            yaw = float(heading_rad)
        elif mag_b is not None:
            m_ned = self.prm[MPRM["mag_n_x"]:MPRM["mag_n_x"] + 3].astype(np.float64)
            yaw = heading_from_mag(mag_b, roll, pitch, m_ned)
        else:
            yaw, sy = 0.0, c.sigma0_yaw_unknown_rad
        x = self.x
        x[:] = 0
        x[L.x["att"]] = euler_to_quat_np(roll, pitch, yaw)
        if gyro_bias_rps is not None:
            x[L.x["gyro_bias"]] = gyro_bias_rps
        P = np.zeros((L.ndx, L.ndx))
        d = L.dx
        # tilt and yaw are independent in the ZYX frame; δθ is body-frame: map yaw σ through R
        R = _quat_to_rot_np(np.asarray(x[L.x["att"]], float))
        P_nav = np.diag([c.sigma0_tilt_rad ** 2] * 2 + [sy ** 2])   # (N, E, D) rotation-error cov
        P[d["att"], d["att"]] = R.T @ P_nav @ R
        P[d["gyro_bias"], d["gyro_bias"]] = np.eye(3) * c.sigma0_gyro_bias_rps ** 2
        if L.has("accel_bias"):
            # the tilt was levelled on f = Rᵀ(−g_n) + b_a: its error is δθ = J b_a, J = [f]×/‖f‖²
            # ([f]× δθ + b_a = 0 across f), so tilt and accelerometer bias start correlated
            u = np.asarray(accel_mean_b, float)
            J = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]]) / float(u @ u)
            Pa = np.eye(3) * c.sigma0_accel_bias_mps2 ** 2
            P[d["att"], d["att"]] += J @ Pa @ J.T
            P[d["att"], d["accel_bias"]] = J @ Pa
            P[d["accel_bias"], d["att"]] = (J @ Pa).T
            P[d["accel_bias"], d["accel_bias"]] = Pa
        self.P[:] = P
        K.mekf_start(self.x, self.iv, self.acc, self.hist_t, self.hist_q, self.hist_a, self.lay, int(t_us))

    def warmup(self) -> None:
        """Compile every kernel the firmware uses for this dtype on a scratch copy (no state is touched)."""
        s = Mekf(self.cfg, self.dtype)
        f = np.array([0.0, 0.0, -self.cfg.gravity_mps2])
        z3 = np.zeros(3)
        for k in range(20):
            s.imu(k * 1000, z3, f)
        s.initialise(mag_b=np.asarray(self.cfg.mag_ned_gauss))
        s.set_body_velocity((30.0, 0.0, 0.0))
        s.set_kinematic_accel((0.0, 0.0, 0.0))
        s.clear_kinematics()
        s.push("mag", 20_000, s.cfg.mag_ned_gauss, 1e-4)
        s.push("heading", 25_000, [0.0], 1e-2)
        s.push("gravity", 30_000, f, 0.25)
        s.set_velocity_ned((1.0, 0.0, 0.0), 19_000)                  # starts an interval
        for k in range(20, 60):
            s.imu(k * 1000, z3, f)
        s.set_velocity_ned((1.1, 0.0, 0.0), 50_000, (0.01, 0.01, 0.01))     # fuses (delayed)
        s.push("mag", 40_000, s.cfg.mag_ned_gauss, 1e-4)        # delayed path
        s.push("heading", 41_000, [0.0], 1e-2)
        s.push("heading", 41_500, s.cfg.mag_ned_gauss, 1e-2)            # magnetic heading
        s.push("gravity", 42_000, f, 0.25)
        s.imu(60_000, z3, f)
        s.imu(200_000, z3, f)                                     # a time jump
        # run_batch is left out: the firmware never calls it (replay and the bench compile it on use)

    # ---------------------------------------------------------------- read-only views
    def _ro(self, a):
        v = a.view()
        v.flags.writeable = False
        return v

    def _rot(self) -> np.ndarray:
        return _quat_to_rot_np(np.asarray(self.q_nb, float))

    @property
    def initialised(self) -> bool:
        return bool(self.iv[IV["initialised"]])

    @property
    def t_us(self) -> int:
        return int(self.iv[IV["t_last_imu_us"]])

    @property
    def q_nb(self):
        return self._ro(self.x[self.layout.x["att"]])

    @property
    def gyro_bias_rps(self):
        return self._ro(self.x[self.layout.x["gyro_bias"]])

    @property
    def accel_bias_mps2(self):
        """The accelerometer-bias estimate (``accel_bias`` layouts), else zeros."""
        if not self.layout.has("accel_bias"):
            return self._ro(np.zeros(3, self.dtype))
        return self._ro(self.x[self.layout.x["accel_bias"]])

    @property
    def euler_rad(self) -> np.ndarray:
        """(roll, pitch, yaw), ZYX, rad (a copy)."""
        w, x, y, z = (float(v) for v in self.q_nb)
        roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        return np.array([roll, pitch, yaw])

    @property
    def covariance(self):
        return self._ro(self.P)

    def block(self, name: str):
        return self._ro(self.x[self.layout.x[name]])

    def counters(self) -> dict[str, int]:
        return {**{k: int(self.iv[MIV[k]]) for k in MEKF_INT_NAMES if k.startswith("n_") and k not in _ESKF_ONLY},
                **ring_counters(self._ah)}

    def drain_attempts(self, out) -> int:
        """Move the fusion attempts recorded since the last call into ``out`` (oldest first, as many as
        fit; ``attempt_dtype`` of the filter's dtype); returns how many (core/attempts.py)."""
        return drain_ring(self._att, self._ah, out)


def _quat_to_rot_np(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
