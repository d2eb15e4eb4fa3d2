"""Telemetry task: what the vehicle tells a ground station, over MAVLink, at settable rates.

The stream table (message, default rate)::

    HEARTBEAT 1 Hz, ATTITUDE 50, ATTITUDE_QUATERNION 50, ODOMETRY 25, LOCAL_POSITION_NED 10,
    GLOBAL_POSITION_INT 10, GPS_RAW_INT 5, VFR_HUD 4, ESTIMATOR_STATUS 2, EKF_STATUS_REPORT 2,
    SYS_STATUS 1, SYSTEM_TIME 1, HOME_POSITION 1, EXTENDED_SYS_STATE 1, BATTERY_STATUS 1

Scheduling
    ``tick(t_us)`` runs every 1 ms tick; a stream with period ``P`` µs (a whole number of ticks) and phase
    ``φ`` (``STREAMS``) is due at the sim times ``φ + k·P``, so the phases are fixed (ATTITUDE at every
    20 ms of sim time, the slower streams spread over the frame) and a lockstep run is reproducible.
    ``set_interval`` (MAV_CMD_SET_MESSAGE_INTERVAL) rounds a requested interval to whole 1 ms ticks (half
    a tick up, at least one tick) and keeps the stream's phase; ``-1`` stops a stream, ``0`` restores its
    default. The first tick of a run starts every stream on its grid. Streams that need the estimate
    wait for alignment (their ticks pass); position streams are not sent by an attitude-only filter;
    GPS_RAW_INT waits for the first fix.

Payload conventions (no host-time value anywhere: every field is a function of sim time and state)
    * ``time_boot_ms`` / ``time_usec`` of estimate-derived messages are the sim time of the estimate
      (the newest fused IMU sample); other messages carry the tick's sim time.
    * Positions are NED metres about the home/origin the firmware uses; GLOBAL_POSITION_INT and
      VFR_HUD ``alt`` are heights above the WGS84 ellipsoid (the firmware has no geoid model), as is
      GPS_RAW_INT ``alt`` (also in ``alt_ellipsoid``).
    * VFR_HUD ``airspeed`` is the ground speed (no airspeed sensor is simulated) and ``throttle`` 0: the
      firmware commands no actuators (the aircraft is flown by the simulator's own autopilot or the bench's
      controller), so there is no throttle it could report.
    * SYS_STATUS sensor bitmasks: present = enabled = 3D gyro, accel, mag, absolute pressure, GPS, AHRS and
      battery (the simulated one); health clears AHRS (not aligned, a numeric fault, attitude flag down), GPS
      (absolute position not fused recently) and battery (below 15 %). Health also carries the GEOFENCE bit
      although no fence is present or enabled: health 1 means "no error", and a fence that does not exist has
      not been breached (ArduPilot's rule; MAVProxy and other stations read a clear health bit as a breach).
      ``load`` is 0: the scheduler's CPU load is host-measured and stays out of payloads (it is in
      report.json). Battery voltage, current and remaining come from ``battery.BatteryModel`` (sim time).
    * GPS_RAW_INT ``eph`` / ``epv`` are the fix's ``h_acc`` / ``v_acc`` in cm. The message defines them as
      HDOP / VDOP × 100, which PX4 fills from the receiver's DOP; our fix carries no DOP, and accuracy =
      DOP × σ_UERE, so this is the DOP for a 1 m user-range error (and the value the pre-2018 definition,
      "in cm", asked for). The exact accuracies are in ``h_acc`` / ``v_acc`` / ``vel_acc`` (mm, mm/s).
    * EXTENDED_SYS_STATE: ``vtol_state`` UNDEFINED (no VTOL), ``landed_state`` from ``land_detector`` on the
      estimate (evaluated on a fixed 100 ms sim-time grid, whatever the stream rate).
    * BATTERY_STATUS: ``battery.BatteryModel`` (a 4S 5 Ah pack drawing 8 A from full at t = 0).
    * SYSTEM_TIME ``time_unix_usec`` is **simulated** UTC: the fixed epoch ``SIM_EPOCH_UNIX_US``
      (2026-07-02T00:00:00Z, the world-model epoch the run uses) plus sim time.
    * ESTIMATOR_STATUS ``flags`` are the MAVLink bits of ``health.Health`` (the numeric-fault bits above
      bit 15 do not fit the uint16 field; SYS_STATUS marks the AHRS unhealthy instead); its ratios are the
      newest fusion test ratios (NIS / gate², > 1 rejected) of gnss_vel, gnss_pos, baro and mag
      (heading for the MEKF); accuracies are 1-σ (NaN where the filter has no position).
    * EKF_STATUS_REPORT (ArduPilot dialect, id 193) carries the same flags mapped to ``EKF_STATUS_FLAGS``
      and, as ArduPilot does, the test ratios in its ``*_variance`` fields.
    * ODOMETRY: ``MAV_FRAME_LOCAL_NED`` pose, velocity in the child frame ``MAV_FRAME_BODY_FRD``, pose
      covariance diagonal (x, y, z, roll, pitch, yaw; upper-triangle entries 0, 6, 11, 15, 18, 20),
      velocity covariance unknown (NaN first element, as the message defines).
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common as mavlink2

from estimator.core.snapshot import SNAP
from estimator.core.status import MEAS
from links.mavlink_fast import FrameEncoder

from .battery import BatteryModel
from .health import (
    AID_MAG_FAULT,
    ESTIMATOR_ATTITUDE,
    ESTIMATOR_GPS_GLITCH,
    ESTIMATOR_POS_HORIZ_ABS,
    NUMERIC_FLAGS,
    SENSOR_STALE,
    SENSOR_TIMEOUT,
)
from .land_detector import LandDetector, config_for

TICK_US = 1000
SIM_EPOCH_UNIX_US = 1_782_950_400_000_000   # 2026-07-02T00:00:00Z
NAN = float("nan")
_U16 = 0xFFFF
# the high-rate streams go through the fast encoder (links/mavlink_fast.py; same bytes as pymavlink)
_Odometry = mavlink2.MAVLink_odometry_message
_LocalPositionNed = mavlink2.MAVLink_local_position_ned_message
_GlobalPositionInt = mavlink2.MAVLink_global_position_int_message
_ENC_ODOMETRY = FrameEncoder(_Odometry)
_ENC_LOCAL_POSITION_NED = FrameEncoder(_LocalPositionNed)
_ENC_GLOBAL_POSITION_INT = FrameEncoder(_GlobalPositionInt)
_VEL_COV_UNKNOWN = (float("nan"),) + (0.0,) * 20      # ODOMETRY: velocity covariance not sent (first element NaN)
# the published state's fields (EstimatorTask.snapshot, laid out by estimator.core.snapshot.SNAP)
_SNAP_Q, _SNAP_V, _SNAP_P, _SNAP_SIG_E, _SNAP_SIG_P, _SNAP_OMEGA = (SNAP[k] for k in ("q", "v", "p", "sig_e", "sig_p",
                                                                                     "omega"))

# (name, MAVLink message id, default rate in Hz, phase in ms); the order is the send order within a tick.
# The state streams (attitude, odometry, positions) share the 20 ms grid's ticks: they read one snapshot of
# the estimate and leave in one UDP datagram (MavlinkOut.begin_batch). The slow streams are spread over other
# ticks so that no tick carries all fifteen. The estimate-derived streams sit on the 10 ms grid of
# estimate.csv, so each can be checked against its row.
STREAMS = (
    ("HEARTBEAT", mavlink2.MAVLINK_MSG_ID_HEARTBEAT, 1, 0),
    ("ATTITUDE", mavlink2.MAVLINK_MSG_ID_ATTITUDE, 50, 0),
    ("ATTITUDE_QUATERNION", mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50, 0),
    ("ODOMETRY", mavlink2.MAVLINK_MSG_ID_ODOMETRY, 25, 0),
    ("LOCAL_POSITION_NED", mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10, 0),
    ("GLOBAL_POSITION_INT", mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10, 0),
    ("GPS_RAW_INT", mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT, 5, 7),
    ("VFR_HUD", mavlink2.MAVLINK_MSG_ID_VFR_HUD, 4, 3),
    ("ESTIMATOR_STATUS", mavlink2.MAVLINK_MSG_ID_ESTIMATOR_STATUS, 2, 13),
    ("EKF_STATUS_REPORT", apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 2, 17),
    ("SYS_STATUS", mavlink2.MAVLINK_MSG_ID_SYS_STATUS, 1, 9),
    ("SYSTEM_TIME", mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME, 1, 19),
    ("HOME_POSITION", mavlink2.MAVLINK_MSG_ID_HOME_POSITION, 1, 11),
    ("EXTENDED_SYS_STATE", mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1, 5),
    ("BATTERY_STATUS", mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS, 1, 15),
)
LAND_PERIOD_US = 100_000        # the land detector's evaluation grid (sim time), independent of stream rates
STREAM_IDS = {mid: name for name, mid, _, _ in STREAMS}

_SENSORS = (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_AHRS
            | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY)
_NOT_PRESENT_HEALTHY = mavlink2.MAV_SYS_STATUS_GEOFENCE     # absent, so never failed (see the docstring)
_NUMERIC_BITS = sum(NUMERIC_FLAGS.values())
# SYS_STATUS health bit of each validated sensor, cleared while it is stale or timed out (data_validator.py)
_SENSOR_HEALTH_BIT = {"mag": mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG,
                      "baro": mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
                      "gnss": mavlink2.MAV_SYS_STATUS_SENSOR_GPS,
                      "imu": mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL}


def euler_zyx(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad, ZYX, from q_nb = [w, x, y, z]; yaw in [-pi, pi]."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


_WGS84_A = 6378137.0
_WGS84_F = 1 / 298.257223563
_WGS84_E2 = _WGS84_F * (2 - _WGS84_F)


def _geodetic_to_ecef(lat_deg: float, lon_deg: float, h_m: float) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(lat), math.cos(lat)
    n = _WGS84_A / math.sqrt(1 - _WGS84_E2 * s * s)
    return (n + h_m) * c * math.cos(lon), (n + h_m) * c * math.sin(lon), (n * (1 - _WGS84_E2) + h_m) * s


class NedToGeodetic:
    """Tangent-plane NED (m) about a WGS84 origin → (lat_deg, lon_deg, h_m), exact (no flat-earth error).

    The inverse of the drivers' ``pymap3d.geodetic2ned`` (checked against ``pymap3d.ned2geodetic`` in the
    tests) at ~5 µs instead of pymap3d's ~500 µs: NED → ECEF by the origin's rotation, then ECEF →
    geodetic by fixed-point iteration on the latitude (converges to < 1e-12 rad in 5 steps near the
    surface).
    """

    def __init__(self, lat0_deg: float, lon0_deg: float, h0_m: float):
        self.x0, self.y0, self.z0 = _geodetic_to_ecef(lat0_deg, lon0_deg, h0_m)
        lat, lon = math.radians(lat0_deg), math.radians(lon0_deg)
        self.sl, self.cl = math.sin(lat), math.cos(lat)
        self.so, self.co = math.sin(lon), math.cos(lon)

    def __call__(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        sl, cl, so, co = self.sl, self.cl, self.so, self.co
        u = -d
        x = self.x0 - sl * co * n - so * e + cl * co * u
        y = self.y0 - sl * so * n + co * e + cl * so * u
        z = self.z0 + cl * n + sl * u
        lon = math.atan2(y, x)
        p = math.hypot(x, y)
        lat = math.atan2(z, p * (1 - _WGS84_E2))
        for _ in range(5):
            s = math.sin(lat)
            nn = _WGS84_A / math.sqrt(1 - _WGS84_E2 * s * s)
            h = p / math.cos(lat) - nn
            lat = math.atan2(z, p * (1 - _WGS84_E2 * nn / (nn + h)))
        s = math.sin(lat)
        nn = _WGS84_A / math.sqrt(1 - _WGS84_E2 * s * s)
        h = p / math.cos(lat) - nn
        return math.degrees(lat), math.degrees(lon), h


def _i16(x: float) -> int:
    return int(max(-32768, min(32767, round(x)))) if math.isfinite(x) else 0


def _i32(x: float) -> int:
    return int(max(-2**31, min(2**31 - 1, round(x)))) if math.isfinite(x) else 0


def _cm_u16(x_m: float) -> int:
    """A length in cm for a uint16 field (UINT16_MAX when unknown, UINT16_MAX - 1 at most)."""
    return int(min(_U16 - 1, round(x_m * 100.0))) if math.isfinite(x_m) and x_m >= 0 else _U16


def _mm_u32(x: float) -> int:
    """A length (or speed) in mm for a uint32 accuracy field; UINT32_MAX when unknown (NaN: a receiver that
    reports no accuracy, e.g. HIL_GPS eph = 65535) or not a length (negative, ±inf)."""
    return int(min(2**32 - 1, round(x * 1000.0))) if math.isfinite(x) and x >= 0 else 2**32 - 1


def _cdeg(yaw_rad: float) -> int:
    """Heading in centidegrees 0..35999 (UINT16_MAX when unknown)."""
    if not math.isfinite(yaw_rad):
        return _U16
    return int(round(math.degrees(yaw_rad) * 100.0)) % 36000


def ekf_status_flags(bits: int, aligned: bool) -> int:
    """health bits (ESTIMATOR_STATUS_FLAGS) → ArduPilot EKF_STATUS_FLAGS (low 8 bits mean the same)."""
    out = bits & 0xFF
    if bits & ESTIMATOR_GPS_GLITCH:
        out |= apm.EKF_GPS_GLITCHING
    if not aligned:
        out |= apm.EKF_UNINITIALIZED
    return out


class TelemetryTask:
    """The stream table over one ``MavlinkOut``; see the module docstring."""

    def __init__(self, est_task, mav, health=None, home=(0.0, 0.0, 0.0), mav_type: int | None = None):
        self.est = est_task
        self.mav = mav
        self.health = health
        self.home = tuple(float(v) for v in home)       # lat_deg, lon_deg, alt_m (ellipsoid)
        self._to_geodetic = NedToGeodetic(*self.home)
        self.gnss_fix = None                             # the last links.messages.GnssFix received
        self.n_attitude = 0
        self.sent: dict[str, int] = {name: 0 for name, _, _, _ in STREAMS}
        self._send = {
            "HEARTBEAT": self._heartbeat, "ATTITUDE": self._attitude,
            "ATTITUDE_QUATERNION": self._attitude_quaternion, "ODOMETRY": self._odometry,
            "LOCAL_POSITION_NED": self._local_position, "GLOBAL_POSITION_INT": self._global_position,
            "GPS_RAW_INT": self._gps_raw, "VFR_HUD": self._vfr_hud, "ESTIMATOR_STATUS": self._estimator_status,
            "EKF_STATUS_REPORT": self._ekf_status, "SYS_STATUS": self._sys_status,
            "SYSTEM_TIME": self._system_time, "HOME_POSITION": self._home_position,
            "EXTENDED_SYS_STATE": self._extended_sys_state, "BATTERY_STATUS": self._battery_status,
        }
        self.battery = BatteryModel()
        self.land = LandDetector(config_for(mav_type if mav_type is not None else mav.mav_type))
        self._land_due = LAND_PERIOD_US
        self.default_period_us = {name: int(round(1e6 / hz)) for name, _, hz, _ in STREAMS}
        self.period_us = dict(self.default_period_us)   # 0: stream off
        self.phase_us = {name: ms * TICK_US for name, _, _, ms in STREAMS}
        self._due = {name: self.phase_us[name] for name, _, _, _ in STREAMS}
        self._next = 0
        self._started = False
        self._cache_t = -1

    # ---------------------------------------------------------------- rates
    def set_interval(self, msg_id: int, interval_us: float, t_us: int) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics; False for a message that is not streamed or a bad value."""
        name = STREAM_IDS.get(int(msg_id)) if math.isfinite(msg_id) else None
        if name is None or not math.isfinite(interval_us):
            return False
        if interval_us == -1:
            self.period_us[name] = 0
        elif interval_us == 0:
            self.period_us[name] = self.default_period_us[name]
        elif interval_us > 0:
            ticks = max(1, int(math.floor(interval_us / TICK_US + 0.5)))   # half a tick rounds up
            if ticks > 3_600_000:              # more than an hour: not an interval anyone means
                return False
            self.period_us[name] = ticks * TICK_US
        else:
            return False
        period = self.period_us[name]
        self._due[name] = self._next_due(name, t_us) if period else 0
        self._reschedule()
        return True

    def interval_us(self, msg_id: int) -> int | None:
        """Current interval in µs (-1 when off), None for a message that is not streamed."""
        name = STREAM_IDS.get(int(msg_id))
        if name is None:
            return None
        return self.period_us[name] or -1

    def rates_hz(self) -> dict[str, float]:
        return {n: (1e6 / p if p else 0.0) for n, p in self.period_us.items()}

    def _next_due(self, name: str, t_us: int) -> int:
        """The first time after ``t_us`` on the stream's grid: ``phase + k·period``."""
        period = self.period_us[name]
        phase = self.phase_us[name] % period
        return ((t_us - phase) // period + 1) * period + phase

    def _reschedule(self) -> None:
        due = [self._due[n] for n, p in self.period_us.items() if p]
        self._next = min(due + [self._land_due])

    # ---------------------------------------------------------------- the 1 kHz task
    def next_due_us(self) -> int:
        """The sim time of the next tick with work (a stream or the land detector due): earlier ticks do
        nothing, so the scheduler need not run them (``Scheduler.add(..., due=...)``)."""
        return self._next

    def tick(self, t_us: int) -> None:
        if t_us < self._next:
            return
        if not self._started:      # first tick (1 ms for a run): every stream starts on its own grid
            self._started = True
            for name, period in self.period_us.items():
                if period:
                    self._due[name] = self._next_due(name, t_us - 1)
            self._land_due = ((t_us - 1) // LAND_PERIOD_US + 1) * LAND_PERIOD_US
            self._reschedule()
            if t_us < self._next:
                return
        if t_us >= self._land_due:
            self._land_due = (t_us // LAND_PERIOD_US + 1) * LAND_PERIOD_US
            self._update_land(t_us)
        mav = self.mav
        mav.begin_batch()           # the frames of one tick leave in one UDP datagram
        try:
            for name, _, _, _ in STREAMS:
                period = self.period_us[name]
                if period and t_us >= self._due[name]:
                    self._due[name] = self._next_due(name, t_us)
                    if self._send[name](t_us):
                        self.sent[name] += 1
        finally:
            mav.end_batch()
        self._reschedule()

    def send_now(self, msg_id: int, t_us: int) -> bool:
        """Send one streamed message now (MAV_CMD_REQUEST_MESSAGE); False if unknown or not available."""
        name = STREAM_IDS.get(int(msg_id))
        if name is None:
            return False
        ok = bool(self._send[name](t_us))
        if ok:
            self.sent[name] += 1
        return ok

    def heartbeat(self, t_us: int) -> None:
        """One HEARTBEAT now (outside the table; kept for callers that schedule it themselves)."""
        self._heartbeat(t_us)

    def attitude(self, t_us: int) -> None:
        """ATTITUDE and ATTITUDE_QUATERNION now, if aligned (outside the table)."""
        if self._attitude(t_us):
            self._attitude_quaternion(t_us)

    def _update_land(self, t_us: int) -> None:
        """One land-detector evaluation on the estimate (nothing from the plant)."""
        if self._has_position():
            self._snap(t_us)
            self.land.update(t_us, True, self._v, self._p)
        else:       # not aligned, or an attitude-only filter: no velocity or height to judge
            self.land.update(t_us, False)

    def on_gnss_fix(self, fix) -> None:
        """Remember the newest GNSS fix the firmware received (for GPS_RAW_INT)."""
        self.gnss_fix = fix

    # ---------------------------------------------------------------- estimate snapshot (once per tick)
    def _snap(self, t_us: int) -> int:
        """Read the published estimate once per tick (as Python floats); returns its sim time (µs).

        Euler angles and body rates are derived on first use in the tick (not every stream needs them).
        """
        est = self.est
        if t_us != self._cache_t:
            snap = self._s = est.snapshot()
            self._q = snap[_SNAP_Q]
            self._v = snap[_SNAP_V]
            self._p = snap[_SNAP_P]
            self._euler = None
            self._cache_t = t_us
        return est.t_imu_us

    def _eul(self) -> tuple[float, float, float]:
        if self._euler is None:
            self._euler = euler_zyx(self._q)
        return self._euler

    def _rts(self) -> list[float]:
        return self._s[_SNAP_OMEGA]

    def _flags(self) -> int:
        return self.health.flags if self.health is not None else 0

    def _ratio(self, kind: str) -> float:
        rec = self.est.filter.status[MEAS[kind]]     # rows in status.MEAS_KINDS order
        return float(rec["test_ratio"]) if rec["t_us"] >= 0 else 0.0

    # ---------------------------------------------------------------- messages (True when sent)
    def _heartbeat(self, t_us: int) -> bool:
        self.mav.heartbeat(t_us)
        return True

    def _attitude(self, t_us: int) -> bool:
        if not self.est.aligned:
            return False
        t = self._snap(t_us)
        self.mav.attitude(t, *self._eul(), *self._rts())
        self.n_attitude += 1
        return True

    def _attitude_quaternion(self, t_us: int) -> bool:
        if not self.est.aligned:
            return False
        t = self._snap(t_us)
        self.mav.attitude_quaternion(t, self._q, *self._rts())
        return True

    def _has_position(self) -> bool:
        return self.est.aligned and not self.est.attitude_only

    def _odometry(self, t_us: int) -> bool:
        if not self._has_position():
            return False
        t = self._snap(t_us)
        w, x, y, z = self._q
        vn, ve, vd = self._v
        # body velocity v_b = R_nbᵀ v_ned, R_nb (body FRD → NED) from q (columns of R_nb dotted with v_ned)
        v_b = ((1 - 2 * (y * y + z * z)) * vn + 2 * (x * y + w * z) * ve + 2 * (x * z - w * y) * vd,
               2 * (x * y - w * z) * vn + (1 - 2 * (x * x + z * z)) * ve + 2 * (y * z + w * x) * vd,
               2 * (x * z + w * y) * vn + 2 * (y * z - w * x) * ve + (1 - 2 * (x * x + y * y)) * vd)
        snap = self._s
        pose_cov = [0.0] * 21
        for k, sigma in zip((0, 6, 11, 15, 18, 20), snap[_SNAP_SIG_P] + snap[_SNAP_SIG_E], strict=True):
            pose_cov[k] = sigma * sigma
        rates = snap[_SNAP_OMEGA]
        fr, child = mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD
        est_type = mavlink2.MAV_ESTIMATOR_TYPE_AUTOPILOT
        self.mav.send_fields(t, _ENC_ODOMETRY,
                             (t, *self._p, w, x, y, z, *v_b, *rates, *pose_cov, *_VEL_COV_UNKNOWN, fr, child, 0,
                              est_type, 0),
                             lambda: _Odometry(t, fr, child, *self._p, self._q, *v_b, *rates, pose_cov,
                                               list(_VEL_COV_UNKNOWN), 0, est_type, 0))
        return True

    def _local_position(self, t_us: int) -> bool:
        if not self._has_position():
            return False
        t = self._snap(t_us)
        vals = ((t // 1000) & 0xFFFFFFFF, *self._p, *self._v)
        self.mav.send_fields(t, _ENC_LOCAL_POSITION_NED, vals, lambda: _LocalPositionNed(*vals))
        return True

    def _geodetic(self) -> tuple[float, float, float]:
        return self._to_geodetic(*self._p)

    def _global_position(self, t_us: int) -> bool:
        if not self._has_position():
            return False
        t = self._snap(t_us)
        lat, lon, alt = self._geodetic()
        vn, ve, vd = self._v
        vals = ((t // 1000) & 0xFFFFFFFF, _i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000.0),
                _i32(-self._p[2] * 1000.0), _i16(vn * 100.0), _i16(ve * 100.0), _i16(vd * 100.0),
                _cdeg(self._eul()[2]))
        self.mav.send_fields(t, _ENC_GLOBAL_POSITION_INT, vals, lambda: _GlobalPositionInt(*vals))
        return True

    def _gps_raw(self, t_us: int) -> bool:
        fix = self.gnss_fix
        if fix is None:
            return False
        vn, ve = np.asarray(fix.v_ned_mps, float).tolist()[:2]
        speed = math.hypot(vn, ve)
        cog = _cdeg(math.atan2(ve, vn)) if speed > 0.1 else _U16   # course undefined when standing still
        msg = mavlink2.MAVLink_gps_raw_int_message(
            int(fix.t_us), int(fix.fix_type), _i32(fix.lat_deg * 1e7), _i32(fix.lon_deg * 1e7),
            _i32(fix.alt_m * 1000.0), _cm_u16(fix.h_acc_m), _cm_u16(fix.v_acc_m),
            _cm_u16(speed), cog,
            min(254, int(fix.num_sats)), _i32(fix.alt_m * 1000.0),
            _mm_u32(fix.h_acc_m), _mm_u32(fix.v_acc_m), _mm_u32(fix.s_acc_mps), 0, 0)
        self.mav.send(t_us, msg)
        return True

    def _vfr_hud(self, t_us: int) -> bool:
        if not self._has_position():
            return False
        t = self._snap(t_us)
        vn, ve, vd = self._v
        gs = math.hypot(vn, ve)
        heading = int(round(math.degrees(self._eul()[2]))) % 360
        msg = mavlink2.MAVLink_vfr_hud_message(gs, gs, heading, 0, self._geodetic()[2], -vd)
        self.mav.send(t, msg)
        return True

    def _estimator_status(self, t_us: int) -> bool:
        est = self.est
        flags = self._flags() & 0xFFFF
        if est.aligned:
            mag = self._ratio("heading" if est.attitude_only else "mag")
            sp = est.snapshot()[_SNAP_SIG_P]
            h_acc, v_acc = math.hypot(sp[0], sp[1]), sp[2]
        else:
            mag, h_acc, v_acc = 0.0, NAN, NAN
        msg = mavlink2.MAVLink_estimator_status_message(
            max(est.t_imu_us, 0), flags, self._ratio("gnss_vel"), self._ratio("gnss_pos"), self._ratio("baro"),
            mag, 0.0, 0.0, h_acc, v_acc)
        self.mav.send(t_us, msg)
        return True

    def _ekf_status(self, t_us: int) -> bool:
        est = self.est
        mag = self._ratio("heading" if est.attitude_only else "mag")
        msg = apm.MAVLink_ekf_status_report_message(
            ekf_status_flags(self._flags(), est.aligned), self._ratio("gnss_vel"), self._ratio("gnss_pos"),
            self._ratio("baro"), mag, 0.0, 0.0)
        self.mav.send(t_us, msg)
        return True

    def _sys_status(self, t_us: int) -> bool:
        flags = self._flags()
        health = _SENSORS
        if not self.est.aligned or flags & _NUMERIC_BITS or not flags & ESTIMATOR_ATTITUDE:
            health &= ~mavlink2.MAV_SYS_STATUS_AHRS
        if not flags & ESTIMATOR_POS_HORIZ_ABS and not self.est.attitude_only:
            health &= ~mavlink2.MAV_SYS_STATUS_SENSOR_GPS
        for kind, bit in _SENSOR_HEALTH_BIT.items():
            if flags & (SENSOR_STALE[kind] | SENSOR_TIMEOUT[kind]):
                health &= ~bit
        if flags & AID_MAG_FAULT:           # the filter no longer fuses the magnetometer
            health &= ~mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
        bat = self.battery.state(t_us)
        if bat["remaining"] <= 0.15:
            health &= ~mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
        msg = mavlink2.MAVLink_sys_status_message(
            _SENSORS, _SENSORS, health | _NOT_PRESENT_HEALTHY, 0, int(round(bat["voltage_v"] * 1000.0)),
            int(round(bat["current_a"] * 100.0)), int(round(bat["remaining"] * 100.0)), 0, 0, 0, 0, 0, 0)
        self.mav.send(t_us, msg)
        return True

    def _system_time(self, t_us: int) -> bool:
        msg = mavlink2.MAVLink_system_time_message(SIM_EPOCH_UNIX_US + t_us, (t_us // 1000) & 0xFFFFFFFF)
        self.mav.send(t_us, msg)
        return True

    def _extended_sys_state(self, t_us: int) -> bool:
        msg = mavlink2.MAVLink_extended_sys_state_message(mavlink2.MAV_VTOL_STATE_UNDEFINED, self.land.state)
        self.mav.send(t_us, msg)
        return True

    def _battery_status(self, t_us: int) -> bool:
        self.mav.send(t_us, self.battery.battery_status(t_us))
        return True

    def _home_position(self, t_us: int) -> bool:
        if not self.est.aligned:
            return False
        lat, lon, alt = self.home
        msg = mavlink2.MAVLink_home_position_message(
            _i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000.0), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
            0.0, 0.0, 0.0, t_us)
        self.mav.send(t_us, msg)
        return True
