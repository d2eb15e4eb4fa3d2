"""Estimator health: MAVLink ``ESTIMATOR_STATUS_FLAGS`` plus our own numeric-fault bits.

Evaluated by the housekeeping task from the filter's fusion status records and counters, the
way PX4 derives its ``estimator_status`` flags from fusion timeouts. A flag is "good" when its
aiding source fused recently (within ``timeout_us`` of the newest IMU sample time).
"""

from __future__ import annotations

import numpy as np

from estimator.core.status import MEAS

# MAVLink common.xml ESTIMATOR_STATUS_FLAGS (values as in the dialect)
ESTIMATOR_ATTITUDE = 1
ESTIMATOR_VELOCITY_HORIZ = 2
ESTIMATOR_VELOCITY_VERT = 4
ESTIMATOR_POS_HORIZ_REL = 8
ESTIMATOR_POS_HORIZ_ABS = 16
ESTIMATOR_POS_VERT_ABS = 32
ESTIMATOR_CONST_POS_MODE = 128
ESTIMATOR_GPS_GLITCH = 1024
ESTIMATOR_ACCEL_ERROR = 2048
MAV_FLAGS = {
    "attitude": ESTIMATOR_ATTITUDE, "velocity_horiz": ESTIMATOR_VELOCITY_HORIZ,
    "velocity_vert": ESTIMATOR_VELOCITY_VERT, "pos_horiz_rel": ESTIMATOR_POS_HORIZ_REL,
    "pos_horiz_abs": ESTIMATOR_POS_HORIZ_ABS, "pos_vert_abs": ESTIMATOR_POS_VERT_ABS,
    "const_pos_mode": ESTIMATOR_CONST_POS_MODE, "gps_glitch": ESTIMATOR_GPS_GLITCH,
    "accel_error": ESTIMATOR_ACCEL_ERROR,
}
# our numeric-fault bits, above the MAVLink range
NUMERIC_NONFINITE_INPUT = 1 << 16     # a NaN/Inf sample or measurement was rejected
NUMERIC_COV_NOT_PD = 1 << 17          # P lost positive definiteness
NUMERIC_Q_NORM = 1 << 18              # |‖q‖ − 1| too large
NUMERIC_FLAGS = {"nonfinite_input": NUMERIC_NONFINITE_INPUT, "cov_not_pd": NUMERIC_COV_NOT_PD,
                 "quat_norm": NUMERIC_Q_NORM}
# sensor-input bits (firmware_sim/data_validator.py): a stuck (stale) sensor is not fused; a timed-out one is silent
SENSOR_STALE = {"mag": 1 << 24, "baro": 1 << 25, "gnss": 1 << 26, "imu": 1 << 30}
SENSOR_TIMEOUT = {"mag": 1 << 27, "baro": 1 << 28, "gnss": 1 << 29, "imu": 1 << 31}
SENSOR_FLAGS = {**{f"{k}_stale": b for k, b in SENSOR_STALE.items()},
                **{f"{k}_timeout": b for k, b in SENSOR_TIMEOUT.items()}}
# aiding-control bits (estimator/eskf/aid_control.py, EKF2's control_status mag_hdg / mag_fault)
AID_MAG_HEADING_ONLY = 1 << 19        # the magnetometer is fused as a heading only
AID_MAG_FAULT = 1 << 20               # the magnetometer is not fused
AID_FLAGS = {"mag_heading_only": AID_MAG_HEADING_ONLY, "mag_fault": AID_MAG_FAULT}
# IMU clipping (estimator_task: an axis at full scale since the last evaluation): the accelerometer's raises
# MAVLink's ESTIMATOR_ACCEL_ERROR ("accel_error"), the gyro's this bit
GYRO_CLIPPING = 1 << 21
ALL_FLAGS = {**MAV_FLAGS, **NUMERIC_FLAGS, **AID_FLAGS, **SENSOR_FLAGS, "gyro_clipping": GYRO_CLIPPING}
# MAV_SEVERITY (common.xml) of the events below
SEVERITY_ERROR, SEVERITY_WARNING, SEVERITY_INFO = 3, 4, 6
# filter counter → (health counter, severity, STATUSTEXT of the event, at most 50 characters)
AID_EVENTS = {
    "n_pos_reset": ("gnss_pos_resets", SEVERITY_WARNING, "EKF: GNSS rejected, position reset to fix"),
    "n_vel_reset": ("gnss_vel_resets", SEVERITY_WARNING, "EKF: GNSS rejected, velocity reset to fix"),
    "n_mag_heading": ("mag_heading_fallbacks", SEVERITY_WARNING, "EKF: mag 3D rejected, heading only"),
    "n_mag_off": ("mag_faults", SEVERITY_ERROR, "EKF: mag fault, magnetometer not fused"),
    "n_mag_3d": ("mag_3d_resumed", SEVERITY_INFO, "EKF: mag 3D fusion resumed"),
}




def flag_names(bits: int) -> list[str]:
    return [name for name, b in ALL_FLAGS.items() if bits & b]


class Health:
    """Flags at each evaluation, a log of their transitions, and fault counters."""

    def __init__(self, timeout_us: int = 1_000_000):
        self.timeout_us = timeout_us
        self.flags = 0
        self.transitions: list[tuple[int, int]] = []
        self.counters = {"numeric_faults": 0, "gnss_glitches": 0, "accel_clipped": 0, "gyro_clipped": 0,
                         **{c: 0 for c, _s, _t in AID_EVENTS.values()}}
        # (t_us, MAV_SEVERITY, text) of every aiding reset or fallback, in order: sent as STATUSTEXT
        self.events: list[tuple[int, int, str]] = []
        self._nonfinite_seen = 0
        self._gnss_rejected_seen = 0
        self._validators: dict = {}         # the estimator task's input validators (data_validator.py)
        self._mag_bits = 0

    def evaluate(self, t_us: int, est) -> int:
        f = est.filter
        bits = 0
        if f.initialised:
            st = f.status
            bits |= ESTIMATOR_ATTITUDE
            if not est.attitude_only:
                # the fusion times, one read of the column (per-record scalar reads were most of this 10 Hz task)
                t_fused = st["t_fused_us"].tolist()
                limit = self.timeout_us + 300_000

                def recent(kind):
                    t = t_fused[MEAS[kind]]
                    return t >= 0 and t_us - int(t) <= limit
                if recent("gnss_vel"):
                    bits |= ESTIMATOR_VELOCITY_HORIZ | ESTIMATOR_VELOCITY_VERT
                if recent("gnss_pos"):
                    bits |= ESTIMATOR_POS_HORIZ_REL | ESTIMATOR_POS_HORIZ_ABS
                if recent("baro") or recent("gnss_pos"):
                    bits |= ESTIMATOR_POS_VERT_ABS
                rej = int(st["n_rejected"][MEAS["gnss_pos"]])
                if rej > self._gnss_rejected_seen:
                    bits |= ESTIMATOR_GPS_GLITCH
                    self.counters["gnss_glitches"] += rej - self._gnss_rejected_seen
                    self._gnss_rejected_seen = rej
            bits |= self._aid_events(t_us, f.counters())
        nonfinite = (int(np.sum(f.status["n_nonfinite"])) + est.n_imu_rejected
                     + sum(v.n_nonfinite + v.n_out_of_range for v in est.sensors.values()))
        if nonfinite > self._nonfinite_seen:
            bits |= NUMERIC_NONFINITE_INPUT
            self.counters["numeric_faults"] += nonfinite - self._nonfinite_seen
            self._nonfinite_seen = nonfinite
        if est.n_accel_clipped > self.counters["accel_clipped"]:
            bits |= ESTIMATOR_ACCEL_ERROR
            self.counters["accel_clipped"] = est.n_accel_clipped
        if est.n_gyro_clipped > self.counters["gyro_clipped"]:
            bits |= GYRO_CLIPPING
            self.counters["gyro_clipped"] = est.n_gyro_clipped
        if est.numeric["min_eig_P"] <= 0.0:
            bits |= NUMERIC_COV_NOT_PD
        if est.numeric["max_q_norm_err"] > 1e-4:
            bits |= NUMERIC_Q_NORM
        for name, v in est.sensors.items():
            if v.stale:
                bits |= SENSOR_STALE[name]
            if v.timed_out(t_us):
                bits |= SENSOR_TIMEOUT[name]
        self._validators = est.sensors
        if bits != self.flags:
            self.transitions.append((int(t_us), bits))
            self.flags = bits
        return bits

    def _aid_events(self, t_us: int, n: dict) -> int:
        """Count the filter's new resets and fallbacks (its ``n_*`` counters of eskf/aid_control.py), log
        each as an event, and return the magnetometer's mode bits (AID_FLAGS)."""
        for name, (counter, severity, text) in AID_EVENTS.items():
            new = n.get(name, 0) - self.counters[counter]
            if new > 0:
                self.counters[counter] += new
                self.events.extend([(int(t_us), severity, text)] * new)
                if name == "n_mag_heading":
                    self._mag_bits = AID_MAG_HEADING_ONLY
                elif name == "n_mag_off":
                    self._mag_bits = AID_MAG_FAULT
                else:
                    self._mag_bits = 0 if name == "n_mag_3d" else self._mag_bits
        return self._mag_bits

    def report(self) -> dict:
        return {"flags": flag_names(self.flags), "flags_bits": self.flags, "counters": dict(self.counters),
                "transitions": [{"t_us": t, "flags": flag_names(b)} for t, b in self.transitions],
                "events": [{"t_us": t, "severity": s, "text": x} for t, s, x in self.events],
                "sensors": {name: v.report() for name, v in self._validators.items()}}
