"""Tests for hil.plant: the JSBSim c172x plant, its autopilot manoeuvres and the tangent-plane truth.

Flights are shared through module-scoped fixtures (a 10 s level flight, a 60 s-max turn) so the
whole module runs in a few seconds.
"""

import math
import warnings

import numpy as np
import pymap3d
import pytest
from scipy.spatial.transform import Rotation

from hil.plant import JsbsimPlant, Manoeuvre
from hil.truth import G_N_MPS2, TruthBlock, quat_from_euler_zyx, quat_to_euler_zyx, quat_to_rotmat

HOME = dict(home_lat_deg=47.397742, home_lon_deg=8.545594, home_alt_m=488.0)
BLOCK = 1000  # 1 s blocks at 1 kHz


def _fly(plant, seconds, block=BLOCK):
    blocks = [plant.step_block(block) for _ in range(int(round(seconds * 1e6 / (block * plant.dt_us))))]
    return TruthBlock.concatenate(blocks)


@pytest.fixture(scope="module")
def level():
    """10 s of trimmed straight and level flight; the plant is kept for frame cross-checks."""
    plant = JsbsimPlant(**HOME)
    plant.start()
    return plant, _fly(plant, 10.0)


@pytest.fixture(scope="module")
def turn():
    """+120° heading change commanded at t = 2 s; flown until 90° of change or 60 s."""
    plant = JsbsimPlant(manoeuvres=[Manoeuvre(t_s=2.0, heading_deg=120.0)], **HOME)
    plant.start()
    blocks = []
    psi0 = None
    while plant.t_us < 60_000_000:
        blk = plant.step_block(BLOCK)
        blocks.append(blk)
        psi = np.unwrap(quat_to_euler_zyx(TruthBlock.concatenate(blocks).q_nb)[2])
        psi0 = psi[0] if psi0 is None else psi0
        if np.degrees(psi[-1] - psi0) >= 95.0:
            break
    return plant, TruthBlock.concatenate(blocks)


# --------------------------------------------------------------------------------------------------
# Start-up, trim, straight and level
# --------------------------------------------------------------------------------------------------


def test_start_is_quiet_and_writes_no_files(tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    plant = JsbsimPlant(**HOME)
    plant.start()
    plant.step_block(200)  # c172x declares a 10 Hz CSV output: it must not appear
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert list(tmp_path.iterdir()) == []


def test_initial_state_matches_ics(level):
    plant, _ = level
    b0 = plant.initial_truth
    assert plant.t_us == 10_000_000 and b0.t_us.tolist() == [0]
    np.testing.assert_allclose(b0.p_ned_m[0], [0.0, 0.0, -300.0], atol=1e-6)
    np.testing.assert_allclose([b0.lat_deg[0], b0.lon_deg[0], b0.alt_m[0]], [47.397742, 8.545594, 788.0], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(b0.v_ned_mps[0]), 100.0 * 1852.0 / 3600.0, rtol=1e-6)  # vt
    phi, theta, psi = (float(np.degrees(a[0])) for a in quat_to_euler_zyx(b0.q_nb))
    assert abs(phi) < 1.0 and 0.0 < theta < 5.0 and abs(psi) < 0.1  # wings level, trim pitch, north


def test_trimmed_level_flight_holds(level):
    _, b = level
    for name in ("q_nb", "v_ned_mps", "p_ned_m", "omega_b_rps", "f_b_mps2", "lat_deg", "lon_deg", "alt_m"):
        assert np.all(np.isfinite(getattr(b, name))), name
    assert b.t_us[0] == 1000 and np.all(np.diff(b.t_us) == 1000)
    alt = -b.p_ned_m[:, 2]
    assert np.ptp(alt[:5000]) < 10.0 and np.max(np.abs(alt - 300.0)) < 10.0
    phi, theta, psi = quat_to_euler_zyx(b.q_nb)
    assert np.max(np.abs(np.degrees(phi))) < 3.0 and np.max(np.abs(np.degrees(psi))) < 2.0
    assert b.p_ned_m[-1, 0] > 450.0  # ~51 m/s northwards for 10 s
    # Level, unaccelerated flight: the accelerometer reads about -g along body z.
    f_mean = b.f_b_mps2.mean(axis=0)
    assert abs(f_mean[2] + 9.80665) < 0.2 and np.hypot(f_mean[0], f_mean[1]) < 0.5
    np.testing.assert_allclose(np.linalg.norm(b.f_b_mps2, axis=1), 9.8, atol=0.5)
    assert np.max(np.abs(b.omega_b_rps)) < 0.05


def test_quaternions_unit_and_continuous(level, turn):
    for _, b in (level, turn):
        np.testing.assert_allclose(np.linalg.norm(b.q_nb, axis=1), 1.0, atol=1e-12)
        assert np.all(np.sum(b.q_nb[1:] * b.q_nb[:-1], axis=1) > 0.0)


# --------------------------------------------------------------------------------------------------
# Truth consistency
# --------------------------------------------------------------------------------------------------


def _integrate_gyro(q0, omega, dt):
    """Plain-Python strapdown attitude integration q_k = q_{k-1} ⊗ Exp(omega_k dt), independent of
    hil.truth (math module, scalar Hamilton product)."""
    w, x, y, z = (float(c) for c in q0)
    out = np.empty((omega.shape[0], 4))
    for k, (ox, oy, oz) in enumerate(omega.tolist()):
        th = math.sqrt(ox * ox + oy * oy + oz * oz) * dt
        s = 0.5 * dt if th < 1e-12 else math.sin(0.5 * th) * dt / th
        c, bx, by, bz = math.cos(0.5 * th), s * ox, s * oy, s * oz
        w, x, y, z = (
            w * c - x * bx - y * by - z * bz,
            w * bx + x * c + y * bz - z * by,
            w * by - x * bz + y * c + z * bx,
            w * bz + x * by - y * bx + z * c,
        )
        out[k] = (w, x, y, z)
    return out


def _angle_deg(qa, qb):
    """Rotation angle between attitudes: 2·atan2(|vec(qa* ⊗ qb)|, |w|) (arccos of the dot product
    would be blind below ~1e-6° and mix in norm drift)."""
    qa, qb = np.atleast_2d(qa), np.atleast_2d(qb)
    w = np.sum(qa * qb, axis=-1)
    vec = qa[:, :1] * qb[:, 1:] - qb[:, :1] * qa[:, 1:] - np.cross(qa[:, 1:], qb[:, 1:])
    return np.degrees(2.0 * np.arctan2(np.linalg.norm(vec, axis=-1), np.abs(w)))


@pytest.mark.parametrize("flight", ["level", "turn"])
def test_integrated_gyro_reproduces_attitude(flight, request):
    plant, b = request.getfixturevalue(flight)
    b = b[:10_000]  # 10 s
    q = _integrate_gyro(plant.initial_truth.q_nb[0], b.omega_b_rps, plant.dt_us * 1e-6)
    assert np.max(_angle_deg(q, b.q_nb)) < 0.01


@pytest.mark.parametrize("flight", ["level", "turn"])
def test_specific_force_is_rotated_kinematic_acceleration(flight, request):
    plant, b = request.getfixturevalue(flight)
    b = TruthBlock.concatenate([plant.initial_truth, b[:10_000]])
    dt = np.diff(b.t_us)[:, None] * 1e-6
    a = np.diff(b.v_ned_mps, axis=0) / dt
    omega, f = b.omega_b_rps[1:], b.f_b_mps2[1:]
    r_mid = Rotation.from_quat(b.q_nb[:-1][:, [1, 2, 3, 0]]) * Rotation.from_rotvec(omega * dt / 2.0)
    np.testing.assert_allclose(f, r_mid.inv().apply(a - G_N_MPS2), atol=1e-9)
    # And rotated back it is the acceleration: a = R f + g.
    np.testing.assert_allclose(r_mid.apply(f) + G_N_MPS2, a, atol=1e-9)


@pytest.mark.parametrize("flight", ["level", "turn"])
def test_position_consistent_with_integrated_velocity(flight, request):
    plant, b = request.getfixturevalue(flight)
    b = TruthBlock.concatenate([plant.initial_truth, b[:10_000]])
    dt = np.diff(b.t_us)[:, None] * 1e-6
    p_int = b.p_ned_m[0] + np.cumsum(0.5 * (b.v_ned_mps[1:] + b.v_ned_mps[:-1]) * dt, axis=0)
    assert np.max(np.linalg.norm(p_int - b.p_ned_m[1:], axis=1)) < 0.05


def test_truth_matches_jsbsim_ecef_state(level):
    """Independent path to the same truth: JSBSim's ECEF position and ECEF->body matrix, projected
    with pymap3d, against the block's last sample (taken from geodetic position and local Euler)."""
    plant, b = level
    fdm = plant.fdm
    ft = 0.3048
    x, y, z = (fdm[f"position/ecef-{c}-ft"] * ft for c in "xyz")
    p_ref = pymap3d.ecef2ned(x, y, z, HOME["home_lat_deg"], HOME["home_lon_deg"], HOME["home_alt_m"])
    np.testing.assert_allclose(b.p_ned_m[-1], p_ref, atol=1e-3)
    # R_n0_e: the ECEF axes expressed in the home NED.
    r_n0_e = np.column_stack([pymap3d.ecef2nedv(*e, HOME["home_lat_deg"], HOME["home_lon_deg"]) for e in np.eye(3)])
    with warnings.catch_warnings():  # jsbsim returns a numpy.matrix
        warnings.simplefilter("ignore", PendingDeprecationWarning)
        tec2b = np.array(fdm.get_propagate().get_Tec2b())
    r_ref = r_n0_e @ tec2b.T  # R_n0_b = R_n0_e · R_e_b
    np.testing.assert_allclose(quat_to_rotmat(b.q_nb[-1]), r_ref, atol=1e-9)
    # JSBSim's Euler attitude is in the local NED, which after ~510 m north is tilted from the home
    # NED by the arc travelled (510 m / 6.37e6 m = 0.0046°): the frame rotation is really applied.
    phi, theta, psi = fdm["attitude/phi-rad"], fdm["attitude/theta-rad"], fdm["attitude/psi-rad"]
    arc_deg = np.degrees(np.linalg.norm(b.p_ned_m[-1, :2]) / 6.37e6)
    got = _angle_deg(quat_from_euler_zyx(phi, theta, psi), b.q_nb[-1])
    assert abs(got - arc_deg) < 0.2 * arc_deg


def test_blocks_chain_byte_identical():
    a = JsbsimPlant(**HOME)
    a.start()
    chained = TruthBlock.concatenate([a.step_block(50), a.step_block(50)])
    b = JsbsimPlant(**HOME)
    b.start()
    whole = b.step_block(100)
    assert a.t_us == b.t_us == 100_000
    for name in ("t_us", "q_nb", "v_ned_mps", "p_ned_m", "omega_b_rps", "f_b_mps2", "lat_deg", "lon_deg", "alt_m"):
        x, y = getattr(chained, name), getattr(whole, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert chained.t_us.dtype == np.int64
    empty = a.step_block(0)
    assert len(empty) == 0 and a.t_us == 100_000 and empty.q_nb.shape == (0, 4)


# --------------------------------------------------------------------------------------------------
# Manoeuvres
# --------------------------------------------------------------------------------------------------


def test_heading_change_is_a_coordinated_turn(turn):
    _, b = turn
    t_s = b.t_us * 1e-6
    phi, _, psi = quat_to_euler_zyx(b.q_nb)
    dpsi_deg = np.degrees(np.unwrap(psi) - psi[0])
    reached = np.nonzero(dpsi_deg >= 90.0)[0]
    assert reached.size, f"heading changed only {dpsi_deg.max():.1f} deg in {t_s[-1]:.0f} s"
    t90 = t_s[reached[0]] - 2.0
    print(f"\n90 deg of heading change {t90:.2f} s after the command")
    assert t90 < 58.0
    bank_deg = np.degrees(np.max(phi[t_s > 2.0]))
    assert 20.0 < bank_deg < 40.0
    assert np.max(np.abs(np.degrees(phi[t_s < 2.0]))) < 3.0  # nothing happens before t_s
    # Roughly coordinated (no rudder coordination in this autopilot: up to ~0.05 g of side force)
    # with the load factor of a level turn, and altitude held.
    turning = np.abs(np.degrees(phi)) > 20.0
    assert np.max(np.abs(b.f_b_mps2[turning, 1])) < 1.0
    # The altitude loop pitches up and down while rolling in: compare the median load factor.
    load_ratio = np.linalg.norm(b.f_b_mps2[turning], axis=1) * np.cos(phi[turning]) / 9.80665
    assert 0.9 < np.median(load_ratio) < 1.1
    assert np.max(np.abs(-b.p_ned_m[:, 2] - 300.0)) < 25.0


def test_manoeuvre_applies_at_first_tick_at_or_after_t_s():
    plant = JsbsimPlant(manoeuvres=[Manoeuvre(t_s=0.0105, heading_deg=-30.0, altitude_ft=1200.0)], **HOME)
    plant.start()
    hdg = plant.fdm.get_property_manager().get_node("ap/heading_setpoint")
    alt = plant.fdm.get_property_manager().get_node("ap/altitude_setpoint")
    plant.step_block(11)  # steps starting at t = 0 .. 10 ms: before t_s
    assert hdg.get_double_value() == 0.0
    plant.step_block(1)  # the step starting at 11 ms is the first with t >= 10.5 ms
    assert hdg.get_double_value() == 330.0 and alt.get_double_value() == 1200.0


def test_bad_arguments():
    with pytest.raises(ValueError):
        JsbsimPlant(dt_us=0.5)
    plant = JsbsimPlant(**HOME)
    with pytest.raises(RuntimeError):
        plant.step_block(10)  # not started
    plant.start()
    with pytest.raises(ValueError):
        plant.step_block(-1)
    with pytest.raises(RuntimeError):
        plant.start()


# --------------------------------------------------------------------------------------------------
# The aggressive scenario (our bank / load-factor controller), the static plant, the factory
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def aggressive():
    """The built-in `aggressive` scenario through make_plant, to 62 s (past the pull-up)."""
    from hil.scenario import load_scenario
    from hil.vehicle import make_plant

    sc = load_scenario("aggressive")
    plant = make_plant(sc, 1000, seed=1)
    plant.start()
    return sc, plant, TruthBlock.concatenate([plant.step_block(BLOCK) for _ in range(62)])


def test_aggressive_reaches_its_bank_and_load_factor(aggressive):
    sc, _, b = aggressive
    t = b.t_us * 1e-6
    phi_deg = np.degrees(quat_to_euler_zyx(b.q_nb)[0])
    # load factor from the truth: the specific force along body −z in units of g
    n_g = -b.f_b_mps2[:, 2] / 9.80665
    right, left, pull = (t > 22) & (t < 28), (t > 32) & (t < 37), (t > 50) & (t < 52)
    print(f"\nbank {phi_deg[right].mean():.1f}° / {phi_deg[left].mean():.1f}°, "
          f"max load factor in the pull-up {n_g[pull].max():.2f} g")
    # each steep turn holds its ±60° bank (reached, held within a few degrees, no runaway)
    assert abs(np.median(phi_deg[right]) - 60.0) < 3.0 and np.max(np.abs(phi_deg[right] - 60.0)) < 8.0
    assert abs(np.median(phi_deg[left]) + 60.0) < 3.0 and np.max(np.abs(phi_deg[left] + 60.0)) < 8.0
    # 2 g in the 60° turns (level turn: 1/cos 60°), 2.5 g reached in the pull-up, wings level there
    assert abs(np.median(n_g[right]) - 2.0) < 0.1
    assert n_g[pull].max() >= 2.5 and np.mean(n_g[pull] > 2.3) > 0.4
    assert np.max(np.abs(phi_deg[pull])) < 15.0
    # before the aggressive phase it is the ordinary 30° autopilot turn
    assert np.max(np.abs(phi_deg[t < 20.0])) < 35.0
    # back on the autopilot at the end: wings nearly level and no overstress anywhere
    assert np.max(np.abs(phi_deg[t > 60.0])) < 10.0
    assert n_g.max() < 3.5 and n_g.min() > -2.0


def test_aggressive_truth_stays_consistent(aggressive):
    """The < 0.01° gyro-integration check holds through a 60° bank reversal (25-35 s)."""
    _, _, b = aggressive
    w = b[25_000:35_000]
    q = _integrate_gyro(b.q_nb[24_999], w.omega_b_rps, 1e-3)
    assert np.max(_angle_deg(q, w.q_nb)) < 0.01


def test_bank_and_load_factor_are_handed_back():
    """A bank/load-factor manoeuvre switches the c172x autopilot holds off; heading/altitude back on."""
    plant = JsbsimPlant(manoeuvres=[Manoeuvre(0.1, bank_deg=45.0, load_factor=1.4),
                                    Manoeuvre(3.0, heading_deg=0.0, altitude_ft=984.0)], **HOME)
    plant.start()
    hold = {k: plant.fdm.get_property_manager().get_node(f"ap/{k}_hold") for k in ("heading", "altitude")}
    plant.step_block(500)
    assert hold["heading"].get_double_value() == 0.0 and hold["altitude"].get_double_value() == 0.0
    b = TruthBlock.concatenate([plant.step_block(500) for _ in range(6)])  # to 3.5 s
    assert np.degrees(quat_to_euler_zyx(b.q_nb)[0]).max() > 40.0
    assert hold["heading"].get_double_value() == 1.0 and hold["altitude"].get_double_value() == 1.0


def test_static_plant_is_at_rest_on_the_ground():
    from hil.plant import StaticPlant

    p = StaticPlant(initial_heading_deg=90.0, **HOME)
    p.start()
    a, b = p.step_block(3), p.step_block(2)
    assert a.t_us.tolist() == [1000, 2000, 3000] and b.t_us.tolist() == [4000, 5000]
    assert np.all(b.v_ned_mps == 0.0) and np.all(b.p_ned_m == 0.0) and np.all(b.omega_b_rps == 0.0)
    np.testing.assert_allclose(np.degrees(quat_to_euler_zyx(b.q_nb)[2]), 90.0, atol=1e-12)
    np.testing.assert_allclose(b.f_b_mps2, [[0.0, 0.0, -9.80665]] * 2, atol=1e-12)  # level: −g on body z
    np.testing.assert_allclose(b.alt_m, HOME["home_alt_m"])


def test_make_plant_picks_the_vehicle():
    from hil.multirotor import MultirotorPlant
    from hil.plant import StaticPlant
    from hil.scenario import load_scenario
    from hil.vehicle import make_plant

    kinds = {n: type(make_plant(load_scenario(n), 1000, 1)) for n in ("cruise", "hover_box", "static")}
    assert kinds == {"cruise": JsbsimPlant, "hover_box": MultirotorPlant, "static": StaticPlant}
