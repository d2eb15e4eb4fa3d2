"""The firmware without a plant: hand-made sensor messages through real link ports (issue 13).

A vehicle at rest at a known attitude: the IMU reads gravity and no rotation, the magnetometer the world
field rotated into the body, the barometer the ISA pressure of the home height and the receiver 3-D fixes
at home. Fed through a direct (SPI-like) link and a DroneCAN bus, the ``Firmware`` must align and publish
ATTITUDE (read back from its tlog with pymavlink) close to the attitude the messages imply. No JSBSim,
no hil package.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink import mavutil
from scipy.spatial.transform import Rotation

from firmware_sim.drivers import P0_PA, T0_K, Driver, SensorDriver, altitude_from_pressure, restamp
from firmware_sim.firmware import Firmware, FirmwareConfig
from links.direct import DirectLink
from links.dronecan_link import DroneCanLink
from links.messages import BaroSample, GnssFix, ImuSample, MagSample

HOME = (47.397742, 8.545594, 488.0)
M_NED_GAUSS = (0.216, 0.0176, 0.424)
G_MPS2 = 9.80665
ROLL_DEG, PITCH_DEG, YAW_DEG = 4.0, -2.5, 63.0


def _pressure_pa(h_m: float) -> float:
    """Inverse of altitude_from_pressure (ISA troposphere)."""
    from firmware_sim.drivers import EXP_INV, LAPSE_KPM

    return P0_PA * (1.0 - h_m * LAPSE_KPM / T0_K) ** (1.0 / EXP_INV)


def _fly(fw: Firmware, imu: DirectLink, can: DroneCanLink, duration_s: float) -> None:
    r_nb = Rotation.from_euler("ZYX", [YAW_DEG, PITCH_DEG, ROLL_DEG], degrees=True)
    accel_b = r_nb.inv().apply([0.0, 0.0, -G_MPS2])          # specific force at rest, body FRD
    mag_b = r_nb.inv().apply(M_NED_GAUSS)
    p_pa = _pressure_pa(HOME[2])
    gnss_latency_us = 100_000
    fixes = []
    # a little sensor noise: bit-identical repeats are what a stuck sensor sends (data_validator.py)
    rng = np.random.default_rng(7)
    fw.start(1000)
    for t in range(1000, int(duration_s * 1e6) + 1, 1000):
        imu.send(t, ImuSample(t, np.zeros(3), accel_b.copy()))
        if t % 20_000 == 0:
            can.send(t, MagSample(t, mag_b + rng.normal(0.0, 0.002, 3), stamped=False))
            can.send(t + 500, BaroSample(t, p_pa + rng.normal(0.0, 1.0), 15.0, stamped=False))
        if t % 100_000 == 0:
            dlat, dlon = rng.normal(0.0, 1e-7, 2)          # ~1 cm
            fixes.append(GnssFix(t, HOME[0] + dlat, HOME[1] + dlon, HOME[2] + rng.normal(0.0, 0.05),
                                 np.zeros(3) + rng.normal(0.0, 0.01, 3), 3, 12, 0.6, 0.9, 0.15))
        while fixes and fixes[0].t_us + gnss_latency_us <= t:
            f = fixes.pop(0)
            can.send(f.t_us + gnss_latency_us, f)
        fw.tick(t)


@pytest.mark.parametrize("filter_name", ["eskf", "mekf"])
def test_firmware_aligns_and_publishes_attitude_from_hand_made_messages(tmp_path, filter_name):
    tlog = tmp_path / "telemetry.tlog"
    imu = DirectLink("imu")
    can = DroneCanLink("can", rng=np.random.default_rng(0))
    cfg = FirmwareConfig(home=HOME, filter=filter_name, mag_ned_gauss=M_NED_GAUSS,
                         tlog_path=tlog, sensor_nominal_latency_us=200)
    fw = Firmware(cfg, imu, can)
    assert not fw.initialised
    _fly(fw, imu, can, 4.0)
    assert fw.initialised
    fw.close()
    rep = fw.report()
    assert rep["counters"]["imu_rejected_by_task"] == 0
    if filter_name == "eskf":
        assert rep["fusion"]["gnss_pos"]["fused"] > 10 and rep["fusion"]["mag"]["fused"] > 50

    log = mavutil.mavlink_connection(str(tlog))
    att = []
    while (m := log.recv_match(type="ATTITUDE")) is not None:
        att.append((m.roll, m.pitch, m.yaw))
    assert len(att) > 20, "no ATTITUDE stream"
    roll, pitch, yaw = np.degrees(att[-1])
    # noiseless messages: the only errors are the DroneCAN float16 mag quantisation and the filter's settling
    assert abs(roll - ROLL_DEG) < 0.3 and abs(pitch - PITCH_DEG) < 0.3
    assert abs((yaw - YAW_DEG + 180.0) % 360.0 - 180.0) < 1.0
    # the snapshot the harness logs agrees with what went out on the wire
    q = np.array(fw.snapshot()[0:4])
    e = Rotation.from_quat(q[[1, 2, 3, 0]]).as_euler("ZYX", degrees=True)
    assert abs(e[2] - roll) < 0.1 and abs(e[1] - pitch) < 0.1


class _ListPort:
    """A minimal receive port: hands over everything sent by ``t_now`` (arrival = send time)."""

    def __init__(self):
        self._q: list = []
        self.last_arrival_us: list[int] = []

    def send(self, t_us: int, msg) -> None:
        self._q.append((t_us, msg))

    def receive(self, t_now_us: int) -> list:
        out = [(t, m) for t, m in self._q if t <= t_now_us]
        self._q = [(t, m) for t, m in self._q if t > t_now_us]
        self.last_arrival_us = [t for t, _ in out]
        return [m for _, m in out]


def test_restamping_never_mutates_the_delivered_message():
    port = _ListPort()
    mag = MagSample(0, np.array([0.2, 0.0, 0.4]), stamped=False)
    stamped = MagSample(5_000, np.array([0.2, 0.0, 0.4]))
    port.send(9_000, mag)
    port.send(9_000, stamped)
    got = Driver(port, nominal_latency_us=300).poll(10_000)
    assert mag.t_us == 0 and not mag.stamped             # what the link delivered is untouched
    assert got[0] is not mag and got[0].t_us == 9_700 and not got[0].stamped
    assert got[1] is stamped and got[1].t_us == 5_000
    c = restamp(stamped, 1)
    assert c is not stamped and stamped.t_us == 5_000 and c.t_us == 1


def test_fix_ablation_restamps_a_copy_and_the_drivers_convert():
    port = _ListPort()
    fix = GnssFix(1_000, HOME[0], HOME[1] + 1e-4, HOME[2] + 2.0, np.array([1.0, 0.0, 0.0]), 3, 10, 1.0, 1.5, 0.2)
    baro = BaroSample(2_000, _pressure_pa(300.0), 20.0)
    port.send(150_000, fix)
    port.send(150_000, baro)
    port.send(150_000, GnssFix(1_000, 0.0, 0.0, 0.0, np.zeros(3), 0, 0, 99.0, 99.0, 99.0))   # no fix
    seen = {"fix": [], "ned": [], "baro": []}
    drv = SensorDriver(port, HOME, on_mag=lambda m: None, on_baro=lambda t, h: seen["baro"].append((t, h)),
                       on_gnss=seen["ned"].append, on_fix=seen["fix"].append, fix_time=lambda: 149_000)
    drv.service(150_000)
    assert fix.t_us == 1_000                          # the ablation restamps a copy
    assert [f.t_us for f in seen["fix"]] == [149_000, 149_000]
    assert len(seen["ned"]) == 1                       # the no-fix message is not passed on as a position
    g = seen["ned"][0]
    east_m = math.radians(1e-4) * 6378137.0 * math.cos(math.radians(HOME[0]))
    assert g.t_us == 149_000 and abs(g.p_ned_m[1] - east_m) < 0.05 and abs(g.p_ned_m[2] + 2.0) < 1e-3
    assert seen["baro"][0][0] == 2_000 and abs(seen["baro"][0][1] - 300.0) < 1e-6
    assert abs(altitude_from_pressure(_pressure_pa(1234.0)) - 1234.0) < 1e-6
