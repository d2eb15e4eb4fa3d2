"""Per-sensor input check before the estimator: stuck (stale) values and timeouts.

Why: a working sensor's readings carry noise, so two consecutive samples are essentially never
bit-identical. A bit-identical repeat is not a new measurement: the sensor is hung (its data
registers no longer update, or a DroneCAN node re-publishes its last reading; MagneticFieldStrength2
and StaticPressure carry no timestamp, so the driver stamps each frame at reception and a stuck
value arrives with fresh times), or the driver re-read an unchanged register. Fused as independent
measurements, N repeats count one noise realisation N times: the filter reads that sample's noise
as a constant error and explains it along its least observable directions (issue 12 item 10: one
magnetometer sample repeated 200 times, a 10 mG offset, moved the yaw by 15° in straight flight
while every innovation passed the gate).

Rules, per sensor (the PX4 sensors module's ``DataValidator`` flags "stale data" after a run of
equal values in the same spirit; this is our own formulation):

* a sample whose values are bit-identical to the previous sample's is a *repeat* and is not
  fused (``put`` returns False); the first sample of a value is fused. A scalar sensor of finite
  resolution repeats legitimately now and then (the DroneCAN StaticPressure float32 has 7.8 mPa
  steps at 95 kPa against 1.2 Pa of noise: one sample in ~500 repeats the last; an MS5611's 1 Pa
  steps: one in four), so its validator is made with ``fuse_repeats``: repeats are fused until
  the sensor is stale. A 3-axis magnetometer or a GNSS fix (6 values) essentially never repeats,
  so theirs withhold every repeat;
* once a value has been repeated at least ``min_repeats`` times and for ``stale_after_us`` of
  sample time since it first appeared, the sensor is *stale*: a health flag, counted. With the
  defaults (0.5 s, 3 repeats) that is max(3, ⌈0.5 s × rate⌉) samples: 25 at 50 Hz, 3 at 5 Hz,
  so a stuck sensor is flagged within 0.6 s of its last change at any rate ≥ 5 Hz;
* the first sample that differs clears the flag and is fused again;
* timeout: no sample for more than ``timeout_us`` of the caller's clock (IMU sample time)
  since the newest one (a sensor that stopped), checked by ``timed_out``.

Times are integer µs (sample times, as stamped by the drivers). Values are compared as float64
bytes, so a repeat means the same bits. A non-finite sample (NaN or ±Inf in any value) is not a
measurement: it is rejected and counted (``n_nonfinite``; a numeric fault in ``health``, not a stuck
sensor) and leaves no other trace: it neither refreshes the timeout, nor clears a stale flag, nor
becomes the value the next sample is compared with. So a burst of them leaves the filter and this
check exactly as if those samples had never arrived (tests/test_fault_table.py). A sample with a value
beyond ``max_abs`` (a magnitude no such sensor reports) is treated the same and counted apart
(``n_out_of_range``): an Inf magnetometer reading travels on DroneCAN as the float16 saturation,
65504 G, since libuavcan's float16 cast saturates.
"""

from __future__ import annotations

import numpy as np

STALE_AFTER_US = 500_000      # a value unchanged this long (sample time) is stale ...
MIN_REPEATS = 3               # ... and repeated at least this many times (slow sensors)
TIMEOUT_US = 1_000_000        # no sample for this long: timed out
MAX_EVENTS = 64               # stale/fresh transitions kept for the report
# beyond the full scale of every magnetometer (LIS3MDL ±16 G, IST8310 ±16 G, RM3100 ±8 G, HMC5883L ±8 G)
MAG_MAX_ABS_GAUSS = 20.0


class DataValidator:
    """Stale and timeout check of one sensor's samples (see the module docstring)."""

    __slots__ = ("name", "stale_after_us", "min_repeats", "timeout_us", "fuse_repeats", "stale", "repeats",
                 "n_samples", "n_nonfinite", "n_out_of_range", "max_abs", "n_repeats", "n_withheld", "n_stale",
                 "n_timeouts", "events", "_key", "_t_value_us",
                 "_t_last_us", "_timed_out")

    def __init__(self, name: str, stale_after_us: int = STALE_AFTER_US, min_repeats: int = MIN_REPEATS,
                 timeout_us: int = TIMEOUT_US, fuse_repeats: bool = False, max_abs: float = float("inf")):
        if stale_after_us < 0 or min_repeats < 1 or timeout_us <= 0:
            raise ValueError(f"{name}: stale_after_us ≥ 0, min_repeats ≥ 1 and timeout_us > 0 expected")
        self.name = name
        self.stale_after_us = int(stale_after_us)
        self.min_repeats = int(min_repeats)
        self.timeout_us = int(timeout_us)
        self.fuse_repeats = bool(fuse_repeats)     # repeats are fused until stale (scalar sensors)
        self.stale = False
        self.repeats = 0               # consecutive repeats of the current value
        self.n_samples = 0
        self.n_nonfinite = 0           # samples with a NaN or ±Inf value: rejected, no other trace
        self.n_out_of_range = 0        # samples with a finite value beyond max_abs: the same
        self.max_abs = float(max_abs)
        self.n_repeats = 0             # samples bit-identical to the previous one
        self.n_withheld = 0            # ... of which not fused
        self.n_stale = 0               # times the sensor became stale
        self.n_timeouts = 0            # times the sensor timed out
        self.events: list[tuple[int, bool]] = []      # (t_us, stale) at each change of the flag
        self._key = None
        self._t_value_us = 0           # sample time at which the current value first appeared
        self._t_last_us = None         # newest sample time
        self._timed_out = False

    def put(self, t_us: int, *values) -> bool:
        """Check one sample (scalars and/or arrays); True: fuse it, False: a repeat or non-finite, do not."""
        arrays = [np.asarray(v, np.float64) for v in values]
        if not all(np.isfinite(a).all() for a in arrays):
            self.n_nonfinite += 1
            return False
        if self.max_abs != np.inf and any((np.abs(a) > self.max_abs).any() for a in arrays):
            self.n_out_of_range += 1
            return False
        return self.put_key(t_us, b"".join(a.tobytes() for a in arrays))

    def put_key(self, t_us: int, key: bytes) -> bool:
        """``put`` for a sample already known finite, given as the bytes of its values (the IMU's path:
        the filter has checked it, and this runs at 1 kHz)."""
        self.n_samples += 1
        self._t_last_us = t_us
        if key == self._key:
            self.repeats += 1
            self.n_repeats += 1
            if (not self.stale and self.repeats >= self.min_repeats
                    and t_us - self._t_value_us >= self.stale_after_us):
                self.stale = True
                self.n_stale += 1
                self._event(t_us, True)
            if self.fuse_repeats and not self.stale:
                return True
            self.n_withheld += 1
            return False
        self._key = key
        self._t_value_us = t_us
        self.repeats = 0
        if self.stale:
            self.stale = False
            self._event(t_us, False)
        return True

    def timed_out(self, t_now_us: int) -> bool:
        """No sample for more than ``timeout_us`` before ``t_now_us`` (False before the first one)."""
        out = self._t_last_us is not None and t_now_us - self._t_last_us > self.timeout_us
        if out and not self._timed_out:
            self.n_timeouts += 1
        self._timed_out = out
        return out

    def _event(self, t_us: int, stale: bool) -> None:
        if len(self.events) < MAX_EVENTS:
            self.events.append((int(t_us), stale))

    def report(self) -> dict:
        return {"samples": self.n_samples, "nonfinite": self.n_nonfinite,
                "out_of_range": self.n_out_of_range, "repeats": self.n_repeats, "not_fused": self.n_withheld,
                "stale_events": self.n_stale,
                "timeouts": self.n_timeouts, "stale": self.stale,
                "transitions": [{"t_us": t, "stale": s} for t, s in self.events]}


def sensor_validators() -> dict[str, DataValidator]:
    """One validator per sensor the estimator task checks: imu, mag, baro, gnss.

    The IMU's (gyro and accelerometer: six noisy values at 1 kHz, a bit-identical repeat of all six
    has no legitimate cause) only flags: the estimator task still propagates with a stale IMU's
    samples, since the IMU is the filter's only process input and a single-IMU system has nothing to
    switch to; the flag (stale within 0.5 s, 500 samples) is for the operator and the failsafe.
    """
    return {"imu": DataValidator("imu", fuse_repeats=True), "mag": DataValidator("mag", max_abs=MAG_MAX_ABS_GAUSS),
            "baro": DataValidator("baro", fuse_repeats=True), "gnss": DataValidator("gnss")}
