"""A log's samples as ``links.messages`` records on the firmware's two receive ports.

Firmware time is the log's time shifted by ``t0_us`` (``t_fw = t_log − t0_us``), chosen so that the first IMU
sample falls in the firmware's first 1 ms tick; every sample keeps its own time (no rounding to ticks).
Each record is delivered at the first 1 kHz tick at or after its arrival:

* IMU, magnetometer, baro: arrival = sample time (``timestamp_sample``, else ``timestamp``);
* GNSS: arrival = the log's ``timestamp`` (when the firmware got the fix); sample time = arrival − the receiver
  delay (``EKF2_GPS_DELAY`` through replay/params_map.py), so a different delay stamps the same fixes
  differently. The fix's accuracies are floored by ``EKF2_GPS_P_NOISE`` / ``EKF2_GPS_V_NOISE`` as EKF2 does.

``LogPort.receive(t_us)`` returns the records due by ``t_us`` in order, with ``last_arrival_us`` (the
arrival times, µs of firmware time) in the same order, as a link port does.
"""

from __future__ import annotations

import numpy as np

from links.messages import BaroSample, GnssFix, ImuSample, MagSample

TICK_US = 1000


class LogPort:
    """Records delivered at precomputed ticks (``tick_us`` ascending, one per record)."""

    def __init__(self, tick_us: np.ndarray, arrival_us: np.ndarray, msgs: list):
        order = np.argsort(tick_us, kind="stable")
        self._tick = [int(v) for v in np.asarray(tick_us)[order]]
        self._arr = [int(v) for v in np.asarray(arrival_us)[order]]
        self._msgs = [msgs[i] for i in order]
        self._i = 0
        self._n = len(self._msgs)
        self.last_arrival_us: list[int] = []

    def receive(self, t_us: int) -> list:
        i = j = self._i
        tick, n = self._tick, self._n
        while j < n and tick[j] <= t_us:
            j += 1
        if j == i:
            self.last_arrival_us = []
            return []
        self._i = j
        self.last_arrival_us = self._arr[i:j]
        return self._msgs[i:j]

    def skip_before(self, t_us: int) -> None:
        """Drop the records due before ``t_us`` (``--from``): the firmware starts there."""
        while self._i < self._n and self._tick[self._i] < t_us:
            self._i += 1

    def __len__(self) -> int:
        return self._n


def _due(t_us: np.ndarray) -> np.ndarray:
    """The first 1 ms tick at or after each time (µs)."""
    return -((-t_us) // TICK_US) * TICK_US


def time_origin_us(log) -> int:
    """``t0_us`` with the first IMU sample in (1000, 2000] µs of firmware time."""
    return int(log.imu.t_us[0] // TICK_US) * TICK_US - TICK_US


def imu_port(log, t0_us: int, t_end_us: int) -> LogPort:
    t = log.imu.t_us - t0_us
    keep = (t > 0) & (t <= t_end_us)
    g, a = log.imu.cols["gyro_rps"][keep], log.imu.cols["accel_mps2"][keep]
    ts = t[keep]
    msgs = [ImuSample(int(ts[k]), g[k].copy(), a[k].copy()) for k in range(len(ts))]
    return LogPort(_due(ts), ts, msgs)


def sensor_port(log, t0_us: int, t_end_us: int, gnss_delay_us: int, pos_floor_m: float,
                vel_floor_mps: float, gnss_use=None) -> LogPort:
    """Mag, baro and GNSS records; ``gnss_use`` (a mask over the log's fixes, replay/gnss_checks.py) keeps
    the fixes the onboard EKF2 would have used (default: all)."""
    ticks, arrivals, msgs = [], [], []
    t = log.mag.t_us - t0_us
    m = log.mag.cols["m_gauss"]
    for k in np.flatnonzero((t > 0) & (t <= t_end_us)):
        ticks.append(_due(t[k]))
        arrivals.append(t[k])
        msgs.append(MagSample(int(t[k]), m[k].copy()))
    t = log.baro.t_us - t0_us
    p, tc = log.baro.cols["pressure_pa"], log.baro.cols["temperature_c"]
    for k in np.flatnonzero((t > 0) & (t <= t_end_us)):
        ticks.append(_due(t[k]))
        arrivals.append(t[k])
        msgs.append(BaroSample(int(t[k]), float(p[k]), float(tc[k])))
    g = log.gnss.cols
    t_arr = log.gnss.t_us - t0_us
    t_smp = t_arr - int(gnss_delay_us)
    use = np.ones(len(t_arr), bool) if gnss_use is None else np.asarray(gnss_use, bool)
    for k in np.flatnonzero((t_smp > 0) & (t_arr <= t_end_us) & use):
        ticks.append(_due(t_arr[k]))
        arrivals.append(t_arr[k])
        msgs.append(GnssFix(int(t_smp[k]), float(g["lat_deg"][k]), float(g["lon_deg"][k]), float(g["alt_m"][k]),
                            g["v_ned_mps"][k].copy(), int(g["fix_type"][k]), int(g["num_sats"][k]),
                            max(float(g["h_acc_m"][k]), pos_floor_m), max(float(g["v_acc_m"][k]), pos_floor_m),
                            max(float(g["s_acc_mps"][k]), vel_floor_mps)))
    return LogPort(np.asarray(ticks, np.int64), np.asarray(arrivals, np.int64), msgs)
