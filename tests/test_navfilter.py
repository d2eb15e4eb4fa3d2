"""``estimator.api.NavFilter``: every firmware filter satisfies it and behaves, and the estimator task
needs nothing else (issue 13, "a filter interface").

* every name in ``FILTERS`` builds, through the firmware's ``make_filter``, an instance of the
  runtime-checkable protocol, and each member does what the protocol says (alignment, rejected
  samples, queued measurements reaching the status records, the horizon time, the snapshot against
  an independent numeric Euler-σ, the navigation-frame covariance, warm-up touching nothing);
* ``EstimatorTask`` runs a filter that is nothing but the protocol (a pure-Python fake), both a
  navigation filter and an attitude-only one, and its source reaches into no filter internals;
* the MEKF adapter maps the navigation measurements as the firmware did before it existed;
* telemetry, the zenoh state and health read the snapshot and the status rows by name.
"""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import firmware_sim.estimator_task as task_mod
from estimator.api import NavFilter
from estimator.core.layout import eskf_layout, mekf_layout
from estimator.core.snapshot import SNAP, SNAP_LEN, empty_snapshot
from estimator.core.status import MEAS, MEAS_KINDS, new_status
from estimator.eskf.filter import EskfConfig
from estimator.mekf.filter import Mekf, MekfConfig
from estimator.mekf.nav import MEKF_HEADING_CORR_S, MEKF_KIN_ACCEL_SIGMA, MekfNav
from firmware_sim.estimator_task import FILTERS, EstimatorTask, make_filter

ROOT = Path(__file__).resolve().parent.parent
G_N = np.array([0.0, 0.0, 9.80665])
Q_TRUE = Rotation.from_euler("ZYX", [40.0, 3.0, -5.0], degrees=True)      # body → NED
P0 = np.array([1.0, 2.0, -50.0])
V0 = np.array([3.0, -1.0, 0.5])
# what a navigation filter has: hard iron, GNSS Gauss-Markov bias
HAS = {"eskf": (True, True, True), "eskf15": (True, False, False), "iekf": (True, True, True),
       "inekf": (True, True, True), "mekf": (False, False, False), "ukfm": (True, True, True),
       "ukf": (True, True, True), "ckf": (True, True, True)}


def _static_imu():
    return np.zeros(3), Q_TRUE.inv().apply(-G_N)


def _euler_sigma_numeric(q_wxyz, P_att) -> np.ndarray:
    """1-σ of (roll, pitch, yaw) for the right, body-frame error q ⊗ Exp(δθ), by central differences."""
    w, x, y, z = q_wxyz
    R = Rotation.from_quat([x, y, z, w])
    J = np.zeros((3, 3))
    h = 1e-6
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        e_p = np.array((R * Rotation.from_rotvec(d)).as_euler("ZYX"))[::-1]
        e_m = np.array((R * Rotation.from_rotvec(-d)).as_euler("ZYX"))[::-1]
        J[:, j] = (e_p - e_m) / (2 * h)
    return np.sqrt(np.diag(J @ P_att @ J.T))


# ---------------------------------------------------------------- the protocol, per filter
@pytest.mark.parametrize("name", list(FILTERS))
def test_every_firmware_filter_is_a_navfilter(name):
    f = make_filter(name, np.float64, EskfConfig())
    assert isinstance(f, NavFilter)
    assert f.estimates_position == (name != "mekf")
    assert (f.estimates_position, f.has_mag_bias, f.has_gnss_bias) == HAS[name]
    # the flags say what the covariance holds
    assert f.layout.has("mag_bias") == f.has_mag_bias and f.layout.has("gnss_bias") == f.has_gnss_bias
    assert f.layout.has("pos") == f.estimates_position


def test_the_protocol_check_can_fail():
    """The raw MEKF (no navigation measurements, no snapshot) is not a NavFilter: that is what its adapter adds."""
    assert not isinstance(Mekf(MekfConfig()), NavFilter)
    assert not isinstance(object(), NavFilter)


@pytest.mark.parametrize("name", list(FILTERS))
def test_navfilter_members_behave(name):
    cfg = EskfConfig()
    f = make_filter(name, np.float64, cfg)
    assert not f.initialised
    assert len(f.status) == len(MEAS_KINDS) and f.status.dtype.names == new_status().dtype.names
    x0 = f.x.copy()
    f.warmup()                                            # compiles on a scratch copy: no state touched
    assert not f.initialised and np.array_equal(f.x, x0)
    c = f.counters()
    assert c and all(isinstance(k, str) and k.startswith("n_") and type(v) is int for k, v in c.items())
    g, a = _static_imu()
    n = 0
    for k in range(1, 201):
        assert f.imu(k * 1000, g, a) >= 0
        n += 1
    assert f.counters()["n_imu"] == n
    nb = f.counters()["n_bad_imu"]
    assert f.imu(201_000, np.array([np.nan, 0.0, 0.0]), a) < 0, "a non-finite sample is rejected"
    assert f.counters()["n_bad_imu"] == nb + 1 and f.counters()["n_imu"] == n
    m_b = Q_TRUE.inv().apply(cfg.mag_ned_gauss)
    # a navigation filter starts at a (past) fix's sample time; the attitude-only one at the newest sample
    t0 = 100_000 if f.estimates_position else 200_000
    f.initialise(t0, a, m_b, P0, V0, (2.0, 2.0, 3.0), True)
    assert f.initialised
    w, x, y, z = np.asarray(f.q_nb, float)
    assert np.degrees((Rotation.from_quat([x, y, z, w]).inv() * Q_TRUE).magnitude()) < 0.01
    if f.estimates_position:
        assert np.allclose(f.v_ned_mps, V0) and np.allclose(f.p_ned_m, P0 + V0 * 0.1, atol=1e-9)   # now: 200 ms
    else:
        assert np.all(np.isnan(f.v_ned_mps)) and np.all(np.isnan(f.p_ned_m))
    assert np.array_equal(f.gyro_bias_rps, np.zeros(3))

    # a measurement it uses is queued (0) and reaches its status record when the horizon gets there
    t = 200_000
    if f.estimates_position:
        kind, z, var = "gnss_pos", P0 + V0 * 0.15, (0.25, 0.25, 0.64)
        rec = "gnss_pos"
    else:
        kind, z, var, rec = "mag", m_b, (2.5e-5,) * 3, "heading"
    t_m = t0 + 50_000
    assert f.push(kind, t_m, z, var) == 0
    for k in range(201, 451):
        assert f.imu(k * 1000, g, a) >= 0
        t = k * 1000
    st = f.status[MEAS[rec]]
    assert int(st["n_fused"]) == 1 and int(st["t_fused_us"]) == t_m
    # the horizon: delay_us behind the newest sample (UKF-M: at its last covariance step, ≤ 10 ms
    # earlier); the MEKF's state is current-time
    t_h = f.t_horizon_us
    if name == "mekf":
        assert t_h == t
    else:
        assert t - cfg.delay_us - cfg.cov_decim * 1000 < t_h <= t - cfg.delay_us
    if not f.estimates_position:
        assert f.push("gnss_pos", t, P0, (1.0,) * 3) < 0 and f.push("baro", t, (0.0,), (1.0,)) < 0

    # the snapshot, against the members and an independent numeric Euler σ
    gyro = np.array([0.01, -0.02, 0.03])
    out = np.full(SNAP_LEN, -7.0)
    f.snapshot_into(gyro, out)
    assert np.array_equal(out[SNAP["q"]], np.asarray(f.q_nb, float))
    assert np.array_equal(out[SNAP["v"]], np.asarray(f.v_ned_mps, float), equal_nan=True)
    assert np.array_equal(out[SNAP["p"]], np.asarray(f.p_ned_m, float), equal_nan=True)
    assert np.array_equal(out[SNAP["omega"]], gyro - np.asarray(f.gyro_bias_rps, float))
    Pn = np.asarray(f.covariance_nav(), float)
    L = f.layout
    assert Pn.shape == (L.ndx, L.ndx) and np.allclose(Pn, Pn.T, rtol=0, atol=1e-12 * np.abs(Pn).max())
    assert np.linalg.eigvalsh(0.5 * (Pn + Pn.T))[0] > -1e-12
    sa = L.dx["att"]
    assert np.allclose(out[SNAP["sig_e"]], _euler_sigma_numeric(np.asarray(f.q_nb, float), Pn[sa, sa]),
                       rtol=1e-5, atol=1e-9)
    if f.estimates_position:
        sp = L.dx["pos"]
        assert np.allclose(out[SNAP["sig_p"]], np.sqrt(np.diag(Pn[sp, sp])), rtol=1e-12)
        assert np.all(out[SNAP["sig_p"]] > 0.1)
    else:
        assert np.all(np.isnan(out[SNAP["sig_p"]]))


# ---------------------------------------------------------------- the task uses only the protocol
def test_estimator_task_reaches_into_no_filter_internals():
    src = inspect.getsource(EstimatorTask)
    for pat in (r"hasattr\(", r"isinstance\(", r"\.xo\b", r"\.P\b", r"\blayout\b", r"\bL\.(x|dx)\b", r"\.iv\[",
                r"\bIV\[", r"\bEskf\b", r"\bMekf\b", r"nav_snapshot", r"attitude_only\s*=\s*.*ATTITUDE_ONLY",
                r"filter_name\s+in\b", r"\.block\(", r"set_velocity_ned", r"MEKF_"):
        assert not re.search(pat, src), f"EstimatorTask uses {pat!r}"


class FakeNav:
    """A filter that is nothing but the protocol: records what the task asks of it."""

    name = "fake"
    cfg = None
    has_mag_bias = False
    has_gnss_bias = False

    def __init__(self, estimates_position: bool = True):
        self.estimates_position = estimates_position
        self.prm = np.zeros(4)
        self.status = new_status()
        self.layout = eskf_layout("eskf15") if estimates_position else mekf_layout(accel_bias=True)
        self.x = np.zeros(self.layout.nx)
        self.calls: list = []
        self.initialised = False
        self.t_horizon_us = -1
        self.q_nb = np.array([1.0, 0.0, 0.0, 0.0])
        nan3 = np.full(3, np.nan)
        self.v_ned_mps = np.zeros(3) if estimates_position else nan3
        self.p_ned_m = np.zeros(3) if estimates_position else nan3
        self.gyro_bias_rps = np.array([0.001, 0.002, 0.003])
        self.covariance = np.eye(self.layout.ndx) * 1e-4
        self.n_snap = 0

    def warmup(self):
        self.calls.append(("warmup",))

    def initialise(self, t_us, accel_mean_b, mag_b, p_ned_m=None, v_ned_mps=None, gnss_sigma=(1.0, 1.0, 2.0),
                   baro_from_gnss=False):
        self.calls.append(("initialise", t_us, p_ned_m is not None))
        self.initialised = True
        self.t_horizon_us = t_us

    def imu(self, t_us, gyro_b_rps, accel_b_mps2):
        self.calls.append(("imu", t_us))
        return -1 if not np.all(np.isfinite(gyro_b_rps)) else 0

    def push(self, kind, t_us, z, var):
        self.calls.append(("push", kind, t_us, tuple(float(v) for v in var)))
        return 0

    def snapshot_into(self, gyro_b_rps, out):
        self.n_snap += 1
        out[:] = 1.0
        out[SNAP["omega"]] = np.asarray(gyro_b_rps, float) - self.gyro_bias_rps

    def covariance_nav(self):
        return self.covariance

    def counters(self):
        return {"n_imu": sum(1 for c in self.calls if c[0] == "imu")}

    def drain_attempts(self, out):
        return 0                         # it fuses nothing: no attempts for the innovation log


class _S:
    def __init__(self, **kw):
        self.__dict__.update(kw)


def _feed(est: EstimatorTask, t_end_us: int, fix_at_us: int | None = None):
    a = Q_TRUE.inv().apply(-G_N)
    m = Q_TRUE.inv().apply(EskfConfig().mag_ned_gauss)
    for k in range(1, t_end_us // 1000 + 1):
        t = k * 1000
        est.on_imu(_S(t_us=t, gyro_b_rps=np.array([0.0, 0.0, 0.01 * k]), accel_b_mps2=a))
        if k % 20 == 0:
            est.on_mag(_S(t_us=t, m_b_gauss=m + 1e-6 * k))
            est.on_baro(t, 100.0 + 1e-4 * k)
        if fix_at_us is not None and t % 100_000 == 0 and t >= fix_at_us:
            est.on_gnss(_S(t_us=t - 50_000, p_ned_m=np.array([0.0, 0.0, -1.0 * k * 1e-3]), v_ned_mps=np.zeros(3),
                           h_acc_m=1.0, v_acc_m=2.0, s_acc_mps=0.2))


@pytest.mark.parametrize("estimates_position", [True, False])
def test_estimator_task_runs_a_filter_that_is_only_the_protocol(monkeypatch, estimates_position):
    fake = FakeNav(estimates_position)
    assert isinstance(fake, NavFilter)
    monkeypatch.setattr(task_mod, "make_filter", lambda name, dtype, cfg: fake)
    cfg = EskfConfig()
    est = EstimatorTask("fake", np.float64, cfg)
    est.warmup()
    assert fake.calls == [("warmup",)]
    assert np.all(np.isnan(est.snapshot())) and fake.n_snap == 0         # before alignment: NaN, no call
    _feed(est, 600_000, fix_at_us=200_000)
    inits = [c for c in fake.calls if c[0] == "initialise"]
    assert len(inits) == 1 and est.aligned
    pushes = [c for c in fake.calls if c[0] == "push"]
    kinds = {c[1] for c in pushes}
    mag_var = cfg.mag_noise_gauss ** 2 + cfg.sigma0_mag_bias_gauss ** 2     # no hard iron: it is noise
    assert all(c[3] == (mag_var,) * 3 for c in pushes if c[1] == "mag")
    if estimates_position:
        # aligned at a fix (its sample time, with p and v), then baro and GNSS pushed
        assert inits[0][1] == 150_000 and inits[0][2] is True
        assert kinds == {"mag", "baro", "gnss_pos", "gnss_vel"}
        # no GNSS bias states: the fix's whole variance is white
        assert all(c[3] == (1.0, 1.0, 4.0) for c in pushes if c[1] == "gnss_pos")
        assert all(c[3] == (cfg.baro_noise_m ** 2,) for c in pushes if c[1] == "baro")
    else:
        # aligned from accel + mag alone, at an IMU sample, without a fix; no baro (no height offset)
        assert inits[0][2] is False and inits[0][1] % 1000 == 0 and inits[0][1] < 200_000
        assert kinds == {"mag", "gnss_pos", "gnss_vel"}
    s1 = est.snapshot()
    assert fake.n_snap == 1 and est.snapshot() is s1 and fake.n_snap == 1   # once per input change
    assert s1[SNAP["omega"]] == pytest.approx([0.0 - 0.001, 0.0 - 0.002, 6.0 - 0.003])
    assert est.omega_b_rps == pytest.approx([-0.001, -0.002, 6.0 - 0.003])
    n_rej = est.n_imu_rejected
    est.on_imu(_S(t_us=601_000, gyro_b_rps=np.array([np.nan, 0.0, 0.0]), accel_b_mps2=np.zeros(3)))
    assert est.n_imu_rejected == n_rej + 1
    est.housekeeping(601_000)
    assert est.numeric["checks"] == 1 and est.numeric["min_eig_P"] == pytest.approx(1e-4)


# ---------------------------------------------------------------- the MEKF adapter
def test_mekf_adapter_maps_navigation_measurements(monkeypatch):
    cfg = EskfConfig()
    f = make_filter("mekf", np.float64, cfg)
    assert isinstance(f, MekfNav) and f.cfg.kin_accel_sigma_mps2 == MEKF_KIN_ACCEL_SIGMA and f.cfg.accel_bias
    seen = []
    monkeypatch.setattr(f.mekf, "push", lambda kind, t, z, var: seen.append(("push", kind, t, var)) or 0)
    monkeypatch.setattr(f.mekf, "set_velocity_ned", lambda v, t, var: seen.append(("vel", t, var)) or -2)
    var = 4e-4
    b_h2 = cfg.mag_ned_gauss[0] ** 2 + cfg.mag_ned_gauss[1] ** 2
    assert f.push("mag", 1_000_000, (0.2, 0.0, 0.4), (var,) * 3) == 0
    assert f.push("mag", 1_020_000, (0.2, 0.0, 0.4), (var,) * 3) == 0
    assert f.push("mag", 1_025_000, (0.2, 0.0, 0.4), (var,) * 3) == 0
    assert f.push("gnss_vel", 1_030_000, (1.0, 2.0, 3.0), (0.04,) * 3) == -2
    assert f.push("gnss_pos", 1_030_000, (1.0, 2.0, 3.0), (1.0,) * 3) == -3
    assert f.push("baro", 1_030_000, (5.0,), (0.01,)) == -3
    # heading with R = 2 σ_ψ² τ / Δt, σ_ψ² = var / B_h² (Δt: 20 ms for the first, then the interval)
    r = [2.0 * var / b_h2 * MEKF_HEADING_CORR_S / dt for dt in (0.02, 0.02, 0.005)]
    assert [s[1] for s in seen[:3]] == ["heading"] * 3 and [s[2] for s in seen[:3]] == [1_000_000, 1_020_000,
                                                                                         1_025_000]
    assert [s[3] for s in seen[:3]] == pytest.approx(r, rel=1e-15)
    assert seen[3] == ("vel", 1_030_000, (0.04,) * 3) and len(seen) == 4
    assert f.counters()["n_meas_bad"] == 0          # unused kinds are not errors


# ---------------------------------------------------------------- consumers read by name
def test_consumers_read_the_snapshot_and_status_by_name():
    kinds_literal = re.compile(r'\(\s*"gnss_pos",\s*"gnss_vel",\s*"baro",\s*"mag"')
    for rel in ("firmware_sim/telemetry.py", "firmware_sim/firmware.py", "firmware_sim/health.py",
                "firmware_sim/estimator_task.py", "links/zenoh_link.py"):
        src = (ROOT / rel).read_text()
        for line in src.splitlines():
            if re.search(r"\b(snap|_s|s|sp|snapshot\(\))\[\d*:\d+\]", line):
                pytest.fail(f"{rel}: a literal slice of the snapshot: {line.strip()}")
            if re.search(r"status\[\d+\]|names\.index\(", line):
                pytest.fail(f"{rel}: a status row by number: {line.strip()}")
        assert not kinds_literal.search(src), f"{rel}: a hand-written copy of status.MEAS_KINDS"
    assert empty_snapshot().shape == (SNAP_LEN,)
