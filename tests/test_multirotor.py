"""The JSBSim F450 multirotor plant flown by our cascaded controller (hil.multirotor, hil.controller).

One module-scoped flight of the built-in ``hover_box`` scenario (through ``make_plant``, as a run
builds it) up to the end of its box and into its first yaw spin: ~45 s simulated, ~1-2 s of wall
time. Truth consistency is checked on it with the same independent references as the c172x.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.multirotor import MultirotorPlant, Setpoint
from hil.scenario import load_scenario
from hil.truth import G_N_MPS2, TruthBlock, quat_to_euler_zyx
from hil.vehicle import make_plant
from tests.test_plant import _angle_deg, _integrate_gyro

HOME = dict(home_lat_deg=47.397742, home_lon_deg=8.545594, home_alt_m=488.0)
FLY_S = 56  # the box (5-45 s), the climb to 15 m and 6 s of the first yaw spin (40°/s)


@pytest.fixture(scope="module")
def box():
    sc = load_scenario("hover_box")
    plant = make_plant(sc, 1000, seed=1)
    assert isinstance(plant, MultirotorPlant)
    plant.start()
    b = TruthBlock.concatenate([plant.step_block(1000) for _ in range(FLY_S)])
    return sc, plant, b


def _box_path(sc):
    """The commanded corners (north, east) in order, starting at home."""
    corners = [(0.0, 0.0)]
    n = e = 0.0
    for m in sc["manoeuvre"]:
        if "north_m" in m or "east_m" in m:
            n, e = m.get("north_m", n), m.get("east_m", e)
            corners.append((n, e))
    return np.array(corners)


def _dist_to_polyline(p, corners):
    """Distance of each point (m, 2) to the closed-by-construction polyline through ``corners``."""
    best = np.full(p.shape[0], np.inf)
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        ab = b - a
        s = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (a + s[:, None] * ab), axis=1))
    return best


def test_hover_box_tracks_its_box_within_2_m(box):
    sc, plant, b = box
    t = b.t_us * 1e-6
    corners = _box_path(sc)
    assert corners.tolist() == [[0, 0], [20, 0], [20, 20], [0, 20], [0, 0]]
    during = t < 45.0
    dev = _dist_to_polyline(b.p_ned_m[during, :2], corners)
    print(f"\nmax deviation from the box {dev.max():.2f} m")
    assert dev.max() < 2.0
    # it does fly the box: each corner is reached (within 0.5 m) before the next leg starts
    for corner, t_end in zip(corners[1:], (15.0, 25.0, 35.0, 45.0), strict=True):
        k = np.searchsorted(t, t_end) - 1
        assert np.linalg.norm(b.p_ned_m[k, :2] - corner) < 0.5, (corner, b.p_ned_m[k])
    # height held at 10 m during the box, then the climb to 15 m
    assert np.max(np.abs(-b.p_ned_m[(t > 2.0) & during, 2] - 10.0)) < 1.0
    assert abs(-b.p_ned_m[-1, 2] - 15.0) < 0.5


def test_hover_then_yaw_spin(box):
    _, _, b = box
    t = b.t_us * 1e-6
    phi, theta, psi = quat_to_euler_zyx(b.q_nb)
    hover = t < 5.0
    assert np.max(np.abs(b.v_ned_mps[hover])) < 0.2 and np.max(np.degrees(np.abs(phi[hover]))) < 1.0
    spin = (t > 51.0) & (t < 56.0)
    rate_dps = np.degrees(np.diff(np.unwrap(psi[spin]))) / 1e-3
    assert abs(np.median(rate_dps) - 40.0) < 2.0
    assert np.degrees(np.max(np.abs(b.omega_b_rps[spin, 2]))) < 45.0


def test_multirotor_truth_is_consistent(box):
    """Integrated truth gyro reproduces the attitude (< 0.01° over 10 s, a leg and its stop), and
    the specific force equals R_nbᵀ(a_n − g_n) with a from the velocity differences."""
    _, plant, b = box
    w = b[10_000:20_000]  # 10-20 s: decelerating at the first corner, then the second leg
    q = _integrate_gyro(b.q_nb[9_999], w.omega_b_rps, 1e-3)
    assert np.max(_angle_deg(q, w.q_nb)) < 0.01
    from scipy.spatial.transform import Rotation

    v = b.v_ned_mps[9_999:20_000]
    a = np.diff(v, axis=0) / 1e-3
    r_mid = Rotation.from_quat(b.q_nb[9_999:19_999][:, [1, 2, 3, 0]]) * Rotation.from_rotvec(w.omega_b_rps * 5e-4)
    np.testing.assert_allclose(w.f_b_mps2, r_mid.inv().apply(a - G_N_MPS2), atol=1e-9)
    # hovering, the accelerometer reads about −g along body z
    assert abs(b.f_b_mps2[:4000, 2].mean() + 9.80665) < 0.05


def test_start_is_quiet_and_setpoints_validate(capfd):
    plant = MultirotorPlant(manoeuvres=[Setpoint(0.5, north_m=1.0)], **HOME)
    plant.start()
    blk = plant.step_block(100)
    out, err = capfd.readouterr()
    assert out == "" and err == ""  # the F450 loader's std::cerr notices go to the debug log
    assert blk.t_us[0] == 1000 and len(blk) == 100 and plant.t_us == 100_000
    # it starts in a settled hover at the commanded height over home
    b0 = plant.initial_truth
    assert np.linalg.norm(b0.p_ned_m[0] - [0.0, 0.0, -10.0]) < 1.0 and np.linalg.norm(b0.v_ned_mps[0]) < 0.1
    with pytest.raises(ValueError):
        MultirotorPlant(initial_speed_kts=20.0, **HOME)


def test_heading_frame_of_the_controller():
    """A box leg flown at 90° heading still goes where commanded (the tilt is rotated by yaw)."""
    plant = MultirotorPlant(initial_heading_deg=90.0, manoeuvres=[Setpoint(0.0, north_m=5.0, east_m=-5.0)], **HOME)
    plant.start()
    b = TruthBlock.concatenate([plant.step_block(1000) for _ in range(8)])
    assert np.linalg.norm(b.p_ned_m[-1, :2] - [5.0, -5.0]) < 0.5
    psi = quat_to_euler_zyx(b.q_nb)[2]
    assert abs(math.degrees(psi[-1]) - 90.0) < 2.0
