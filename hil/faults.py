"""Sensor faults by time window: validated from the scenario's ``[[fault]]`` tables, applied by the models.

A fault is a table with a ``kind``, a time window ``[t_start_s, t_end_s)`` in simulation seconds
(a sample at ``t`` is affected when ``t_start ≤ t < t_end``) and kind-specific keys::

    [[fault]]
    kind = "gnss_outage"
    t_start_s = 20.0
    t_end_s = 35.0

Kinds (``sensor`` is one of imu, mag, baro, gnss; implied where the kind names one):

============== ========= =====================================================================
kind           sensor    effect on the samples in the window (extra keys)
============== ========= =====================================================================
dropout        any       the sensor emits nothing
frozen         any       values repeat the last value emitted before the window, at the sensor's
                         rate with fresh sample times (a stuck sensor: a hung chip whose driver
                         re-reads unchanged registers, or a DroneCAN node re-publishing its
                         last reading; MagneticFieldStrength2 carries no timestamp)
nan_burst      any       values are NaN, or ``value`` = "inf" | "-inf" (imu: ``channel`` = "gyro" |
                         "accel" | "both")
spike          any       a value is added (imu: ``gyro_dps`` and/or ``accel_mps2``; mag:
                         ``field_gauss``; baro: ``height_m``; gnss: ``pos_ned_m`` and/or
                         ``vel_ned_mps``); ``probability`` (0, 1] picks the affected samples
                         at random from the fault's own stream (default 1: every sample)
bias_step      any       the same value keys as spike, added to every sample in the window
gnss_outage    gnss      no fix: ``fix_type`` (0..2, default 0), ``num_sats`` (0..4, default
                         0); position held at the last fix, velocity zero, accuracies 9999
mag_disturbance mag      an added magnetic field ``field_gauss`` [3] in ``frame`` "body"
                         (default, e.g. motor currents) or "ned" (e.g. a steel structure)
vibration      imu       sinusoidal vibration added before range clipping, so a large one
                         clips the IMU (``accel_amplitude_g``, ``gyro_amplitude_dps``,
                         ``freq_hz``; per-axis phases 0, 120°, 240°)
timestamp_jump any       the sample's timestamp is off by ``offset_ms`` (the true sampling
                         time is unchanged: the models' ``emit`` returns it)
============== ========= =====================================================================

Additive faults (spike, bias_step, mag_disturbance, vibration) enter the model before
quantisation and range clipping, as a physical error would; the others act on the finished
samples. No fault draws from a sensor's noise streams, so a faulted run has the same noise as the
clean run with the same seed and differs only inside the fault windows.

Errors name the fault (its index in the list), the key and the allowed values or range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from .streams import rng_stream

SENSORS = ("imu", "mag", "baro", "gnss")
DEG = math.pi / 180.0
G0 = 9.80665
T_MAX_S = 1e6

# Additive value keys per sensor: key -> (channel, scale to internal units, |limit| in the key's unit).
VALUE_KEYS = {
    "imu": {"gyro_dps": ("gyro", DEG, 5000.0), "accel_mps2": ("accel", 1.0, 2000.0)},
    "mag": {"field_gauss": ("field", 1.0, 10.0)},
    "baro": {"height_m": ("height", 1.0, 10000.0)},
    "gnss": {"pos_ned_m": ("pos", 1.0, 1e5), "vel_ned_mps": ("vel", 1.0, 1000.0)},
}

# kind -> (allowed sensors, {key: spec}); spec = ("float", lo, hi, lo_open, hi_open, default)
#                                                | ("int", lo, hi, default) | ("enum", values, default)
_KINDS: dict[str, tuple[tuple[str, ...], dict]] = {
    "dropout": (SENSORS, {}),
    "frozen": (SENSORS, {}),
    "nan_burst": (SENSORS, {"channel": ("enum", ("gyro", "accel", "both"), "both"),
                            "value": ("enum", ("nan", "inf", "-inf"), "nan")}),
    "spike": (SENSORS, {"probability": ("float", 0.0, 1.0, True, False, 1.0)}),
    "bias_step": (SENSORS, {}),
    "gnss_outage": (("gnss",), {"fix_type": ("int", 0, 2, 0), "num_sats": ("int", 0, 4, 0)}),
    "mag_disturbance": (("mag",), {"field_gauss": ("vec3", 10.0, None), "frame": ("enum", ("body", "ned"), "body")}),
    "vibration": (("imu",), {"accel_amplitude_g": ("float", 0.0, 100.0, False, False, 0.0),
                             "gyro_amplitude_dps": ("float", 0.0, 5000.0, False, False, 0.0),
                             "freq_hz": ("float", 0.0, 10000.0, True, False, 150.0)}),
    "timestamp_jump": (SENSORS, {"offset_ms": ("float", -10000.0, 10000.0, False, False, None)}),
}
KINDS = tuple(_KINDS)
#: read-only view of the kind table for the docs and `kfsitl faults` (hil/scenario_doc.py)
KIND_SPECS = MappingProxyType(_KINDS)
#: kinds that add to the value before quantisation/clipping (applied inside the models)
ADDITIVE = ("spike", "bias_step", "mag_disturbance", "vibration")
#: kinds that act on finished samples
POST = ("dropout", "frozen", "nan_burst", "gnss_outage", "timestamp_jump")
_COMMON = ("kind", "sensor", "t_start_s", "t_end_s")


@dataclass(eq=False)
class Fault:
    """One validated fault; times in integer µs, values in the models' internal units (rad/s, m/s², …)."""

    index: int
    kind: str
    sensor: str
    t_start_us: int
    t_end_us: int
    params: dict = field(default_factory=dict)
    add: dict = field(default_factory=dict)          # channel -> (3,) or scalar, for spike / bias_step
    rng: np.random.Generator | None = None            # own stream (spike probability)

    def overlaps(self, t_first_us: int, t_last_us: int) -> bool:
        return self.t_start_us <= t_last_us and self.t_end_us > t_first_us

    def mask(self, t_us: np.ndarray) -> np.ndarray:
        return (t_us >= self.t_start_us) & (t_us < self.t_end_us)

    def describe(self) -> str:
        return f"{self.kind} on {self.sensor} in [{self.t_start_us / 1e6:g}, {self.t_end_us / 1e6:g}) s"


class FaultSchedule:
    """The validated faults of a scenario, grouped by sensor."""

    def __init__(self, faults: list[Fault]):
        self.faults = tuple(faults)

    def __len__(self) -> int:
        return len(self.faults)

    def __iter__(self):
        return iter(self.faults)

    def for_sensor(self, sensor: str) -> list[Fault]:
        return [f for f in self.faults if f.sensor == sensor]

    @classmethod
    def from_config(cls, items, seed: int = 0) -> FaultSchedule:
        """Validate a list of fault tables (dicts). Raises ValueError naming the fault, key and allowed range."""
        if items is None:
            return cls([])
        if isinstance(items, dict) or not isinstance(items, (list, tuple)):
            raise ValueError("fault: expected a list of fault tables ([[fault]] in TOML)")
        faults = []
        for i, d in enumerate(items):
            f = _parse(i, d)
            f.rng = rng_stream(seed, f"fault/{i}")
            faults.append(f)
        return cls(faults)


def _where(i: int, d: dict) -> str:
    k = d.get("kind") if isinstance(d, dict) else None
    return f"fault[{i}]" + (f" (kind {k!r})" if k in _KINDS else "")


def _num(where, key, v, lo, hi, lo_open=False, hi_open=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{where}: {key!r} must be a finite number, got {v!r}")
    bad = (v <= lo if lo_open else v < lo) or (v >= hi if hi_open else v > hi)
    if bad:
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        raise ValueError(f"{where}: {key!r} = {v!r} out of range {rng}")
    return float(v)


def _vec3(where, key, v, limit) -> np.ndarray:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise ValueError(f"{where}: {key!r} must be a list of 3 numbers, each in [-{limit:g}, {limit:g}]")
    return np.array([_num(where, f"{key}[{j}]", x, -limit, limit) for j, x in enumerate(v)])


def _parse(i: int, d) -> Fault:
    where = _where(i, d)
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a table, got {type(d).__name__}")
    kind = d.get("kind")
    if kind not in _KINDS:
        raise ValueError(f"{where}: 'kind' = {kind!r} is not one of: {', '.join(KINDS)}")
    sensors, spec = _KINDS[kind]
    sensor = d.get("sensor", sensors[0] if len(sensors) == 1 else None)
    if sensor not in sensors:
        raise ValueError(f"{where}: 'sensor' = {sensor!r} is not one of: {', '.join(sensors)}")
    where = f"{where} on {sensor}"
    value_keys = VALUE_KEYS[sensor] if kind in ("spike", "bias_step") else {}
    allowed = set(_COMMON) | set(spec) | set(value_keys)
    for k in d:
        if k not in allowed:
            raise ValueError(f"{where}: unknown key {k!r} (allowed: {', '.join(sorted(allowed))})")
    if kind == "nan_burst" and sensor != "imu" and d.get("channel", "both") != "both":
        # only the IMU has gyro and accel channels: anything else would silently do nothing
        raise ValueError(f"{where}: 'channel' = {d['channel']!r} applies to the imu only (mag, baro, gnss: both)")
    for k in ("t_start_s", "t_end_s"):
        if k not in d:
            raise ValueError(f"{where}: missing key {k!r} (a time in s, in [0, {T_MAX_S:g}])")
    t0 = _num(where, "t_start_s", d["t_start_s"], 0.0, T_MAX_S)
    t1 = _num(where, "t_end_s", d["t_end_s"], 0.0, T_MAX_S)
    if not t1 > t0:
        raise ValueError(f"{where}: 't_end_s' = {t1:g} must be > 't_start_s' = {t0:g} (allowed range ({t0:g}, "
                         f"{T_MAX_S:g}])")
    params = {}
    for k, s in spec.items():
        kind_s = s[0]
        if kind_s == "enum":
            v = d.get(k, s[2])
            if v not in s[1]:
                raise ValueError(f"{where}: {k!r} = {v!r} is not one of: {', '.join(s[1])}")
        elif kind_s == "int":
            v = d.get(k, s[3])
            if isinstance(v, bool) or not isinstance(v, int) or not s[1] <= v <= s[2]:
                raise ValueError(f"{where}: {k!r} = {v!r} must be an integer in [{s[1]}, {s[2]}]")
        elif kind_s == "vec3":
            if k not in d:
                raise ValueError(f"{where}: missing key {k!r} (a list of 3 numbers, each in [-{s[1]:g}, {s[1]:g}])")
            v = _vec3(where, k, d[k], s[1])
        else:
            if k not in d and s[5] is None:
                raise ValueError(f"{where}: missing key {k!r} (a number in [{s[1]:g}, {s[2]:g}])")
            v = _num(where, k, d.get(k, s[5]), s[1], s[2], s[3], s[4])
        params[k] = v
    if kind == "timestamp_jump":
        params["offset_us"] = int(round(params["offset_ms"] * 1000.0))
        if params["offset_us"] == 0:
            raise ValueError(f"{where}: 'offset_ms' must be non-zero (a whole number of µs in [-10000, 10000] ms)")
    if kind == "vibration":
        if params["accel_amplitude_g"] == 0.0 and params["gyro_amplitude_dps"] == 0.0:
            raise ValueError(f"{where}: needs 'accel_amplitude_g' in (0, 100] and/or 'gyro_amplitude_dps' in "
                             "(0, 5000]")
        params["accel_amp_mps2"] = params["accel_amplitude_g"] * G0
        params["gyro_amp_rps"] = params["gyro_amplitude_dps"] * DEG
    add = {}
    if value_keys:
        for k, (chan, scale, limit) in value_keys.items():
            if k in d:
                v = d[k]
                arr = _num(where, k, v, -limit, limit) if sensor == "baro" else _vec3(where, k, v, limit)
                add[chan] = arr * scale
        if not add:
            need = " and/or ".join(f"{k!r}" for k in value_keys)
            raise ValueError(f"{where}: needs {need}")
    return Fault(i, kind, sensor, int(round(t0 * 1e6)), int(round(t1 * 1e6)), params, add)


# --------------------------------------------------------------------------------------------------
# Application helpers (called by the models with their sample times and value arrays)
# --------------------------------------------------------------------------------------------------


def split(faults) -> tuple[list[Fault], list[Fault]]:
    """(additive, post) faults, each in schedule order."""
    faults = list(faults)
    return [f for f in faults if f.kind in ADDITIVE], [f for f in faults if f.kind in POST]


def additive(faults: list[Fault], t_us: np.ndarray, shapes: dict) -> dict | None:
    """Sum of the additive faults at the sample times ``t_us``, per channel.

    ``shapes`` maps each channel the model accepts to its per-sample shape (``()`` or ``(3,)``);
    mag disturbances in the NED frame go to channel ``"field_ned"``. Returns None when no
    additive fault touches these samples (the fast path), else a dict of arrays.
    """
    if not faults or t_us.shape[0] == 0:
        return None
    t_first, t_last = int(t_us[0]), int(t_us[-1])
    out: dict = {}

    def chan(name):
        if name not in out:
            out[name] = np.zeros((t_us.shape[0],) + shapes[name])
        return out[name]

    for f in faults:
        if not f.overlaps(t_first, t_last):
            continue
        m = f.mask(t_us)
        if not m.any():
            continue
        if f.kind == "spike" and f.params["probability"] < 1.0:
            idx = np.flatnonzero(m)
            m = np.zeros_like(m)
            m[idx[f.rng.random(idx.shape[0]) < f.params["probability"]]] = True
        if f.kind in ("spike", "bias_step"):
            for name, v in f.add.items():
                chan(name)[m] += v
        elif f.kind == "mag_disturbance":
            chan("field" if f.params["frame"] == "body" else "field_ned")[m] += f.params["field_gauss"]
        elif f.kind == "vibration":
            t_s = t_us[m] * 1e-6
            ph = 2.0 * math.pi * f.params["freq_hz"] * t_s[:, None] + np.array([0.0, 2.0, 4.0]) * (math.pi / 3.0)
            s = np.sin(ph)
            if f.params["accel_amp_mps2"]:
                chan("accel")[m] += f.params["accel_amp_mps2"] * s
            if f.params["gyro_amp_rps"]:
                chan("gyro")[m] += f.params["gyro_amp_rps"] * s
    return out or None


OUTAGE_ACC = 9999.0


def apply_post(faults: list[Fault], t_us: np.ndarray, values: dict, last: dict | None,
               meta: dict | None = None) -> tuple[np.ndarray | None, np.ndarray]:
    """Apply the post faults in place on ``values`` (channel -> (m,) or (m, k) float arrays).

    ``last`` holds the last emitted value of each channel before this block (for ``frozen``), or
    None at the start. ``meta`` (GNSS only) holds fix_type, num_sats, h_acc, v_acc, s_acc arrays.
    Returns ``(keep, t_out)``: a boolean mask of the samples still emitted (None: all) and the
    stamped times (a new array if a timestamp jump applies, else ``t_us`` itself).
    """
    keep = None
    t_out = t_us
    if not faults or t_us.shape[0] == 0:
        return keep, t_out
    t_first, t_last = int(t_us[0]), int(t_us[-1])
    for f in faults:
        if not f.overlaps(t_first, t_last):
            continue
        m = f.mask(t_us)
        if not m.any():
            continue
        if f.kind == "dropout":
            keep = ~m if keep is None else keep & ~m
        elif f.kind == "frozen":
            first = int(np.argmax(m))
            for name, v in values.items():
                if first > 0:
                    ref = v[first - 1].copy()
                elif last is not None and name in last:
                    ref = last[name]
                else:
                    ref = v[first].copy()
                v[m] = ref
        elif f.kind == "nan_burst":
            ch = f.params["channel"]
            bad = float(f.params["value"])
            for name, v in values.items():
                if ch == "both" or name == ch:
                    v[m] = bad
        elif f.kind == "gnss_outage":
            first = int(np.argmax(m))
            for name in ("lat", "lon", "alt"):
                v = values[name]
                if first > 0:
                    ref = v[first - 1]
                elif last is not None and name in last:
                    ref = last[name]
                else:
                    ref = v[first]
                v[m] = ref
            values["vel"][m] = 0.0
            meta["fix_type"][m] = f.params["fix_type"]
            meta["num_sats"][m] = f.params["num_sats"]
            for name in ("h_acc", "v_acc", "s_acc"):
                meta[name][m] = OUTAGE_ACC
        elif f.kind == "timestamp_jump":
            if t_out is t_us:
                t_out = t_us.copy()
            t_out[m] += f.params["offset_us"]
    return keep, t_out
