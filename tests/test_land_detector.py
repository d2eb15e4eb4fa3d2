"""Land detector (firmware_sim/land_detector.py) and simulated battery (firmware_sim/battery.py), in process."""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from firmware_sim.battery import BatteryModel
from firmware_sim.land_detector import (
    FIXED_WING,
    IN_AIR,
    LANDING,
    MULTIROTOR,
    ON_GROUND,
    TAKEOFF,
    UNDEFINED,
    LandDetector,
    config_for,
)

DT_US = 100_000


def _fly(det: LandDetector, legs, t0_us: int = 0) -> list[tuple[int, int]]:
    """legs: (duration_s, v_ned, p_ned) held constant; returns (t_us, state) at every 100 ms."""
    out, t = [], t0_us
    for dur_s, v, p in legs:
        for _ in range(round(dur_s * 1e6 / DT_US)):
            t += DT_US
            out.append((t, det.update(t, True, v, p)))
    return out


def test_presets_and_undefined_without_an_estimate():
    assert config_for(mavlink2.MAV_TYPE_FIXED_WING) is FIXED_WING
    assert config_for(mavlink2.MAV_TYPE_QUADROTOR) is MULTIROTOR
    det = LandDetector()
    assert det.update(100_000, False) == UNDEFINED
    # the first estimate decides at once: a vehicle launched in the air is not "on the ground" for a while
    assert det.update(200_000, True, (50.0, 0.0, 0.0), (0.0, 0.0, -300.0)) == IN_AIR
    assert det.update(300_000, False) == UNDEFINED                 # estimate lost: undefined again
    assert LandDetector().update(0, True, (0.0, 0.0, 0.0), (0.0, 0.0, -1.0)) == ON_GROUND


def test_nan_is_not_still():
    det = LandDetector(MULTIROTOR)
    assert not det.still((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert not det.still((0.0, 0.0, 0.0), (0.0, 0.0, math.nan))


def test_takeoff_climb_out_and_landing_with_hysteresis():
    c = MULTIROTOR
    det = LandDetector(c)
    ground = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    states = _fly(det, [(1.0, *ground)])
    assert {s for _, s in states} == {ON_GROUND}
    # a 0.2 s gust-like blip of vertical speed is shorter than the take-off time: still on the ground
    states = _fly(det, [(0.2, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)), (1.0, *ground)], states[-1][0])
    assert {s for _, s in states} == {ON_GROUND}
    t = states[-1][0]
    # climb at 1 m/s from the ground: TAKEOFF after the 0.3 s hysteresis, until 5 m above home
    climb = []
    for k in range(80):
        t += DT_US
        climb.append((t, det.update(t, True, (0.0, 0.0, -1.0), (0.0, 0.0, -0.1 * (k + 1)))))
    first_off = next(i for i, (_, s) in enumerate(climb) if s != ON_GROUND)
    assert first_off == round(c.takeoff_time_s * 1e6 / DT_US)   # held for the take-off time, then off
    assert climb[first_off][1] == TAKEOFF
    above = [s for k, (_, s) in enumerate(climb) if 0.1 * (k + 1) >= c.transition_h_m]
    assert set(above) == {IN_AIR}
    # hover at 8 m, then descend at 1 m/s: LANDING below 5 m, ON_GROUND only after the land time at rest
    states = _fly(det, [(2.0, (0.0, 0.0, 0.0), (0.0, 0.0, -8.0))], t)
    assert {s for _, s in states} == {IN_AIR}
    t = states[-1][0]
    seq = []
    for k in range(120):
        t += DT_US
        h = max(0.0, 8.0 - 0.1 * (k + 1))
        seq.append((t, det.update(t, True, (0.0, 0.0, 1.0 if h > 0 else 0.0), (0.0, 0.0, -h))))
    kinds = [s for _, s in seq]
    assert LANDING in kinds and TAKEOFF not in kinds
    t_rest = next(t for (t, _), k in zip(seq, range(120), strict=True) if 8.0 - 0.1 * (k + 1) <= 0)
    t_ground = next(t for t, s in seq if s == ON_GROUND)
    assert t_ground - t_rest == round(c.land_time_s * 1e6)          # the land trigger time at rest


def test_a_hover_well_above_home_is_in_the_air():
    det = LandDetector(MULTIROTOR)
    states = _fly(det, [(5.0, (0.0, 0.0, 0.0), (0.0, 0.0, -10.0))])
    assert {s for _, s in states} == {IN_AIR}


def test_battery_model_is_consistent():
    b = BatteryModel()
    s0 = b.state(0)
    assert s0["remaining"] == 1.0 and math.isclose(s0["voltage_v"], 4 * 4.2 - 8.0 * 0.02)
    t_empty_s = b.capacity_mah * 3.6 / b.current_a
    # energy in closed form against a numerical integral of V·I
    t = np.linspace(0.0, 600.0, 60_001)
    v = np.array([b.state(round(x * 1e6))["voltage_v"] for x in t[::100]])
    e_num = np.trapezoid(v * b.current_a, t[::100])
    assert math.isclose(b.state(600_000_000)["energy_j"], e_num, rel_tol=1e-6)
    s = b.state(60_000_000)
    assert math.isclose(s["consumed_mah"], 8.0 * 60 / 3.6) and math.isclose(s["remaining"], 1 - 8 * 60 / 18000)
    flat = b.state(round((t_empty_s + 10) * 1e6))
    assert flat["remaining"] == 0.0 and flat["current_a"] == 0.0
    assert flat["charge_state"] == mavlink2.MAV_BATTERY_CHARGE_STATE_EMERGENCY
    m = b.battery_status(60_000_000)
    assert m.voltages[:4] == [round(s["cell_v"] * 1000)] * 4 and m.voltages[4:] == [65535] * 6
    assert m.battery_remaining == round(s["remaining"] * 100) and m.current_consumed == round(s["consumed_mah"])
    assert b.battery_status(60_000_000).pack(mavlink2.MAVLink(None)) == m.pack(mavlink2.MAVLink(None))  # pure
