"""The delayed-horizon engine's properties, one uniform set per filter, through ``estimator.api.NavFilter``.

Parametrised over every firmware filter (eskf, eskf15, iekf, inekf, mekf, ukfm), manif-style: the same
assertions for each, written against the protocol only, so they hold whatever engine runs underneath.

* **gap bridging**: an IMU dropout longer than ``max_imu_dt_us`` is bridged with the last good sample
  held, not skipped: the sample after it is accepted (not rejected), ``n_bad_dt`` says a gap was bridged,
  the horizon crosses the gap, the attitude carries on through it (constant body rate: a held sample is
  exact), the state stays finite and near the truth, and the attitude variance grows with the gap's noise;
* **a measurement inside a gap** is fused at its own sample time (the bridge stops there);
* **out-of-order samples** (a repeated or older time stamp) are rejected (< 0) and counted, and leave the
  state, covariance and published snapshot bit-identical; the next in-order sample is taken;
* **the output predictor is exact**: right after a fusion, the published current-time state equals the
  horizon state propagated through the buffered IMU samples (re-integrated here in float64 with the
  textbook discretisation: q ⊗ Exp(ω dt), v += (R(q ⊗ Exp(ω dt/2)) f + g) dt, p += ½(v₋ + v₊) dt). The
  MEKF has no output predictor (its state is current-time, ``t_horizon_us`` is the newest sample): its
  delayed fusion must instead give the state a twin fed the same measurement without latency gives.

The motion is a constant body rate at constant NED velocity (specific force Rᵀ(−g)), so truth is exact:
q(t) = q₀ ⊗ Exp(ω t), v = v₀, p = p₀ + v₀ t.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator.api import NavFilter
from estimator.core.snapshot import SNAP, empty_snapshot
from estimator.core.status import MEAS
from estimator.eskf.filter import EskfConfig
from firmware_sim.estimator_task import make_filter

FILTER_NAMES = ("eskf", "eskf15", "iekf", "inekf", "mekf", "ukfm")
# Today's MEKF and UKF-M do not bridge IMU gaps (CONVENTIONS.md "IMU gaps"): the UKF-M drops the sample
# after a dropout (its current-time state loses the gap: 0.95° at 0.2 rad/s over 80 ms) and fuses a
# measurement from inside the gap at the first sample after it; the MEKF restarts its attitude history
# and loses the gap's rotation, and a measurement inside the gap is never fused. Strict: when the unified
# horizon engine bridges gaps for them, these turn XPASS and the marks must go.
# The InEKF bridges a gap in one step and fuses a measurement from inside it at the gap's end (its
# status says the sample time; the innovation shows the 43 ms of motion).
_NO_GAP_BRIDGE = {"mekf": "the MEKF does not bridge IMU gaps", "ukfm": "the UKF-M does not bridge IMU gaps"}
_NO_STOP_IN_GAP = {**_NO_GAP_BRIDGE, "inekf": "the InEKF fuses a measurement inside a gap at the gap's end"}


def _params(known_failures: dict):
    return [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=known_failures[n]))
            if n in known_failures else n for n in FILTER_NAMES]
G_N = np.array([0.0, 0.0, 9.80665])
OMEGA_B = np.array([0.05, -0.03, 0.2])         # rad/s, body FRD
V0_NED = np.array([10.0, 2.0, 0.0])            # m/s
P0_NED = np.array([5.0, -3.0, -100.0])         # m
Q0 = Rotation.from_euler("ZYX", [30.0, 2.0, -3.0], degrees=True)   # body → NED
T0_US = 100_000                                # alignment time
DT_US = 1000
GAP_US = 80_000                                # > max_imu_dt_us (50 ms)


def _rot(t_us: int) -> Rotation:
    """Truth attitude R_nb at t_us: q₀ ⊗ Exp(ω (t − T0))."""
    return Q0 * Rotation.from_rotvec(OMEGA_B * (t_us - T0_US) * 1e-6)


def _imu(t_us: int):
    """Truth IMU sample at t_us: gyro ω, specific force Rᵀ(a − g) with a = 0."""
    return OMEGA_B.copy(), _rot(t_us).inv().apply(-G_N)


def _p_true(t_us: int) -> np.ndarray:
    return P0_NED + V0_NED * (t_us - T0_US) * 1e-6


def _att_err_deg(f, t_us: int) -> float:
    w, x, y, z = np.asarray(f.q_nb, float)
    return float(np.degrees((Rotation.from_quat([x, y, z, w]).inv() * _rot(t_us)).magnitude()))


class Run:
    """A filter built by the firmware's ``make_filter``, fed the truth IMU at 1 kHz, aligned at T0."""

    def __init__(self, name: str, delay_us: int | None = None):
        cfg = EskfConfig() if delay_us is None else EskfConfig(delay_us=delay_us)
        self.f = make_filter(name, np.float64, cfg)
        assert isinstance(self.f, NavFilter)
        self.fed: list[tuple[int, np.ndarray, np.ndarray]] = []      # accepted samples (t, gyro, accel)
        self.t = 0
        self.mag_ned = np.array(cfg.mag_ned_gauss)
        self.step_to(T0_US + 50_000)
        f_b = _rot(T0_US).inv().apply(-G_N)
        m_b = _rot(T0_US).inv().apply(self.mag_ned)
        self.f.initialise(T0_US, f_b, m_b, P0_NED, V0_NED, (2.0, 2.0, 3.0), True)   # σ > the GNSS GM σ: P > 0
        assert self.f.initialised

    def imu(self, t_us: int) -> int:
        g, a = _imu(t_us)
        r = self.f.imu(t_us, g, a)
        if r >= 0:
            self.fed.append((t_us, g, a))
            self.t = t_us
        return r

    def step_to(self, t_end_us: int) -> int:
        """Feed every 1 ms sample up to t_end_us; returns the fusions they caused."""
        n = 0
        while self.t + DT_US <= t_end_us:
            r = self.imu(self.t + DT_US)
            assert r >= 0
            n += r
        return n

    def mag_b(self, t_us: int) -> np.ndarray:
        return _rot(t_us).inv().apply(self.mag_ned)

    def push_aid(self, t_us: int, offset: float = 0.0) -> str:
        """A measurement sampled at t_us: GNSS position (``offset`` m north of the truth) for a navigation
        filter, the magnetometer (field turned by ``offset`` ° about down) for an attitude-only one.
        Returns the status kind it lands in."""
        f = self.f
        if f.estimates_position:
            z = _p_true(t_us) + np.array([offset, 0.0, 0.0])
            assert f.push("gnss_pos", t_us, z, (0.25, 0.25, 0.64)) == 0
            return "gnss_pos"
        var = EskfConfig().mag_noise_gauss ** 2 + EskfConfig().sigma0_mag_bias_gauss ** 2
        m_n = Rotation.from_euler("z", offset, degrees=True).apply(self.mag_ned)
        assert f.push("mag", t_us, _rot(t_us).inv().apply(m_n), (var, var, var)) == 0
        return "heading"

    def state(self):
        f = self.f
        out = empty_snapshot()
        f.snapshot_into(self.fed[-1][1], out)
        return (f.x.copy(), np.array(f.covariance, float).copy(), out, np.array(f.q_nb, float).copy(),
                np.array(f.v_ned_mps, float).copy(), np.array(f.p_ned_m, float).copy())


def _att_var(f) -> float:
    P = np.asarray(f.covariance_nav(), float)
    s = f.layout.dx["att"]
    return float(np.trace(P[s, s]))


# ---------------------------------------------------------------- gap bridging
@pytest.mark.parametrize("name", _params(_NO_GAP_BRIDGE))
def test_imu_gap_is_bridged_counted_and_sane(name):
    run, twin = Run(name), Run(name)
    t_gap = T0_US + 300_000
    run.step_to(t_gap)
    twin.step_to(t_gap)
    n0 = run.f.counters()["n_bad_dt"]
    t_after = t_gap + GAP_US
    r = run.imu(t_after)                                  # the first sample after the dropout
    assert r >= 0, "the sample after a gap is taken, not rejected"
    assert run.f.counters()["n_bad_dt"] == n0 + 1, "the bridged gap is counted"
    assert _att_err_deg(run.f, t_after) < 0.02, "the current-time attitude carries on through the gap"
    t_end = t_after + 400_000                             # the horizon crosses the gap
    run.step_to(t_end)
    twin.step_to(t_end)
    f = run.f
    assert f.t_horizon_us > t_after, "the horizon moved past the gap"
    x, P, snap, q, v, p = run.state()
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P)) and np.all(np.isfinite(snap[SNAP["q"]]))
    assert np.allclose(P, P.T, atol=1e-12 * np.abs(P).max())
    assert np.linalg.eigvalsh(0.5 * (P + P.T))[0] > 0.0
    assert _att_err_deg(f, t_end) < 0.02, "no attitude lost over the gap (constant rate: the held sample is exact)"
    if f.estimates_position:
        assert np.linalg.norm(v - V0_NED) < 0.05 and np.linalg.norm(p - _p_true(t_end)) < 0.05
    assert _att_var(f) > _att_var(twin.f), "the gap's manoeuvre noise entered P"


@pytest.mark.parametrize("name", _params(_NO_STOP_IN_GAP))
def test_measurement_inside_a_gap_is_fused_at_its_sample_time(name):
    run = Run(name)
    t_gap = T0_US + 300_000
    run.step_to(t_gap)
    t_after = t_gap + GAP_US
    t_m = t_gap + 37_000                                  # inside the dropout, off the 1 ms grid of the ends
    kind = run.push_aid(t_m)
    st = run.f.status[MEAS[kind]]
    n_fused = int(st["n_fused"])
    assert run.imu(t_after) >= 0
    run.step_to(t_after + 400_000)
    assert int(st["t_us"]) == t_m and int(st["n_fused"]) == n_fused + 1 and int(st["t_fused_us"]) == t_m
    # fused against the state at t_m (the bridge stopped there), not at the end of the gap: the truth
    # measurement then has (almost) no innovation; at the gap's end it would have v·43 ms ≈ 0.44 m
    # (GNSS) or ω_z·43 ms ≈ 0.5° (heading)
    innov = np.abs(np.asarray(st["innov"][:int(st["dim"])], float)).max()
    assert innov < (0.05 if kind == "gnss_pos" else np.radians(0.1))


# ---------------------------------------------------------------- out-of-order samples
@pytest.mark.parametrize("name", FILTER_NAMES)
@pytest.mark.parametrize("back_us", [0, 1, 5000])
def test_out_of_order_imu_is_rejected_counted_and_changes_nothing(name, back_us):
    run = Run(name)
    run.step_to(T0_US + 300_000)
    before = run.state()
    c0 = run.f.counters()
    t_bad = run.t - back_us
    g, a = _imu(t_bad)
    assert run.f.imu(t_bad, g, a) < 0, "an out-of-order sample is rejected"
    c1 = run.f.counters()
    assert c1["n_bad_dt"] == c0["n_bad_dt"] + 1
    assert {k: v for k, v in c1.items() if k != "n_bad_dt"} == {k: v for k, v in c0.items() if k != "n_bad_dt"}
    after = run.state()
    for b, a_ in zip(before, after, strict=True):
        assert np.array_equal(b, a_, equal_nan=True), "state, covariance and snapshot untouched"
    assert run.imu(run.t + DT_US) >= 0, "the next in-order sample is taken"


# ---------------------------------------------------------------- output predictor
def _quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def _quat_exp(phi):
    th = float(np.linalg.norm(phi))
    if th < 1e-300:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.concatenate([[np.cos(th / 2)], np.sin(th / 2) * phi / th])


def _quat_rot(q):
    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def _reintegrate(f, samples):
    """The horizon state x (at t_horizon_us) propagated through ``samples`` in float64 (module docstring)."""
    L = f.layout
    x = np.asarray(f.x, float)
    q, v, p = x[L.x["att"]].copy(), x[L.x["vel"]].copy(), x[L.x["pos"]].copy()
    bg = x[L.x["gyro_bias"]] if L.has("gyro_bias") else np.zeros(3)
    ba = x[L.x["accel_bias"]] if L.has("accel_bias") else np.zeros(3)
    t_prev = f.t_horizon_us
    for t, g, a in samples:
        dt = (t - t_prev) * 1e-6
        w, fb = g - bg, a - ba
        a_n = _quat_rot(_quat_mul(q, _quat_exp(0.5 * dt * w))) @ fb + G_N
        v_new = v + a_n * dt
        p = p + 0.5 * (v + v_new) * dt
        v = v_new
        q = _quat_mul(q, _quat_exp(dt * w))
        t_prev = t
    return q / np.linalg.norm(q), v, p


@pytest.mark.parametrize("name", [n for n in FILTER_NAMES if n != "mekf"])
def test_output_predictor_is_the_horizon_propagated_through_the_buffer(name):
    run = Run(name)
    run.step_to(T0_US + 300_000)
    t_m = run.t - 40_000
    kind = run.push_aid(t_m, 2.0)                # a 2 m (4 σ) correction: the horizon state jumps
    st = run.f.status[MEAS[kind]]
    n_fused = int(st["n_fused"])
    nf = 0
    while nf == 0:                               # up to the tick that fuses it
        nf = run.imu(run.t + DT_US)
        assert nf >= 0 and run.t < T0_US + 600_000
    assert int(st["n_fused"]) == n_fused + 1
    f = run.f
    t_h = f.t_horizon_us
    assert t_m <= t_h < run.t
    buffered = [s for s in run.fed if s[0] > t_h]
    assert len(buffered) == (run.t - t_h) // DT_US
    q, v, p = _reintegrate(f, buffered)
    _, _, snap, q_pub, v_pub, p_pub = run.state()
    # bounds: the InEKF integrates on SE2(3) (differs from the textbook steps by ~7e-9 m here); one
    # buffered sample skipped or counted twice moves q by ~2e-4, p by ~1e-2, a stale horizon p by ~0.5
    assert np.abs(q_pub - q).max() < 1e-9
    assert np.abs(v_pub - v).max() < 1e-8
    assert np.abs(p_pub - p).max() < 1e-7
    assert np.array_equal(snap[SNAP["q"]], q_pub) and np.array_equal(snap[SNAP["p"]], p_pub)
    # the correction reached the published state: it is not the uncorrected truth propagation
    assert np.linalg.norm(p_pub - _p_true(run.t)) > 0.05


def test_mekf_delayed_fusion_equals_fusion_without_latency():
    """The MEKF's state is current-time (no output predictor): a measurement fused late, against its
    attitude history, must make the correction a twin that got it on time makes: to 5 % (measured: 0.02 %
    attitude, 1.1 % gyro bias, as the late fusion uses the covariance of its arrival time, not of its
    sample time). Fused against the current attitude instead of the historic one, the innovation would be
    off by ω_z · 120 ms = 1.4° of the 3° error, about 50 %."""
    late, prompt, none = Run("mekf"), Run("mekf"), Run("mekf")
    t_m = T0_US + 300_000
    for r in (late, prompt, none):
        r.step_to(t_m - DT_US)
    kind = prompt.push_aid(t_m, 3.0)           # a field turned by 3°: a heading correction to make
    st_p, st_l = prompt.f.status[MEAS[kind]], late.f.status[MEAS[kind]]
    for r in (late, prompt, none):
        r.step_to(t_m + 120_000)
    assert int(st_p["t_fused_us"]) == t_m and int(st_l["n_fused"]) == 0
    assert late.push_aid(t_m, 3.0) == kind     # the same sample, 120 ms late
    for r in (late, prompt, none):
        r.step_to(t_m + 121_000)
    assert int(st_l["t_fused_us"]) == t_m

    def rotvec(f):
        w, x, y, z = np.asarray(f.q_nb, float)
        return Rotation.from_quat([x, y, z, w])

    dq_prompt = (rotvec(none.f).inv() * rotvec(prompt.f)).as_rotvec()     # the correction (body frame)
    dq_late = (rotvec(none.f).inv() * rotvec(late.f)).as_rotvec()
    db_prompt = np.asarray(prompt.f.gyro_bias_rps) - np.asarray(none.f.gyro_bias_rps)
    db_late = np.asarray(late.f.gyro_bias_rps) - np.asarray(none.f.gyro_bias_rps)
    assert np.linalg.norm(dq_prompt) > 1e-5, "the fusion moved the attitude (else the comparison says nothing)"
    assert np.linalg.norm(dq_late - dq_prompt) < 0.05 * np.linalg.norm(dq_prompt)
    assert np.linalg.norm(db_late - db_prompt) < 0.05 * np.linalg.norm(db_prompt)
