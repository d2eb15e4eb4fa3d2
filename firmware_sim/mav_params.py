"""Ground-station parameters: MAVLink names ↔ slots of the estimator's tunables array ``prm``, with ranges.

Conventions
    * Every parameter is a float (``MAV_PARAM_TYPE_REAL32``) and travels as the float32 in
      ``PARAM_VALUE.param_value``. For REAL32 the two MAVLink encodings (C cast and bytewise) are the same
      bytes; AUTOPILOT_VERSION declares ``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST``.
    * A set value is rounded to float32 first (what the wire holds), then range-checked against
      ``[min, max]`` (NaN and ±inf always fail) and written into the live ``prm`` array, which the kernels
      read at their next step. A default that is not a float32 (e.g. 0.0028°/s in rad) is reported
      rounded to float32; it changes only when set.
    * Names have at most 16 characters (MAVLink ``param_id``), upper case, ``EKF_`` prefix.
    * The table is per filter: the MEKF adds its own gates. A tunable the chosen filter does not read
      (e.g. ``EKF_MAG_B_RW`` for ``eskf15``) is still listed; setting it has no effect on that filter.
    * ``FIRMWARE_SPECS`` are the firmware's own tunables, not slots of ``prm`` (``EKF_GPS_DELAY``,
      ``EKF_MAG_NOISE``, ``EKF_BARO_NOISE``): ``ParamTable`` reads and writes them through the ``live``
      getter/setter pairs the firmware gives it (firmware_sim/firmware.py).
    * ``ParamTable.origins`` records, per name, the last source that set it: ``params file`` (``apply``)
      or ``ground station`` (``set``); report.json ``firmware_params`` shows it (firmware_sim/tuning.py).

Parameter files
    ``read_param_file`` accepts, one parameter per line (``#`` starts a comment, blank lines skipped):
    ``NAME VALUE``, ``NAME,VALUE`` (Mission Planner) or QGroundControl's tab-separated
    ``SYSID COMPID NAME VALUE TYPE``. ``write_param_file`` writes QGroundControl's format, so QGC loads
    it too. Errors raise ``ParamFileError`` naming the file and the line.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from pathlib import Path

from estimator.core.params import MEKF_PARAM_NAMES, MPRM, PARAM_NAMES, PRM
from links.atomic_file import write_text

MAV_PARAM_TYPE_REAL32 = 9
NAME_MAX = 16


@dataclass(frozen=True)
class ParamSpec:
    name: str        # MAVLink param_id, <= 16 characters
    slot: str        # name in estimator.core.params
    min: float
    max: float
    unit: str
    doc: str


SPECS = (
    ParamSpec("EKF_GYR_NOISE", "gyro_noise", 1e-6, 0.1, "rad/s/rtHz", "gyro white noise density"),
    ParamSpec("EKF_ACC_NOISE", "accel_noise", 1e-5, 1.0, "m/s^2/rtHz", "accelerometer white noise density"),
    ParamSpec("EKF_GYR_B_RW", "gyro_bias_rw", 1e-9, 1e-2, "rad/s^2/rtHz", "gyro bias random walk"),
    ParamSpec("EKF_ACC_B_RW", "accel_bias_rw", 1e-9, 0.1, "m/s^3/rtHz", "accelerometer bias random walk"),
    ParamSpec("EKF_MAG_B_RW", "mag_bias_rw", 1e-9, 1e-2, "gauss/s/rtHz", "hard-iron random walk"),
    ParamSpec("EKF_BARO_B_RW", "baro_bias_rw", 1e-6, 1.0, "m/s/rtHz", "baro bias random walk"),
    ParamSpec("EKF_GPS_P_GATE", "gate_gnss_pos", 1.0, 100.0, "sigma", "GNSS position innovation gate"),
    ParamSpec("EKF_GPS_V_GATE", "gate_gnss_vel", 1.0, 100.0, "sigma", "GNSS velocity innovation gate"),
    ParamSpec("EKF_BARO_GATE", "gate_baro", 1.0, 100.0, "sigma", "baro innovation gate"),
    ParamSpec("EKF_MAG_GATE", "gate_mag", 1.0, 100.0, "sigma", "magnetometer innovation gate"),
    ParamSpec("EKF_GAP_ACC_SIG", "gap_accel_sigma", 0.01, 50.0, "m/s^2", "manoeuvre sigma while bridging IMU gaps"),
    ParamSpec("EKF_GAP_RAT_SIG", "gap_rate_sigma", 1e-3, 10.0, "rad/s", "rate sigma while bridging IMU gaps"),
    ParamSpec("EKF_GYR_LIMIT", "gyro_limit", 1.0, 100.0, "rad/s", "gyro samples beyond are rejected"),
    ParamSpec("EKF_ACC_LIMIT", "accel_limit", 10.0, 2000.0, "m/s^2", "accelerometer samples beyond are rejected"),
)
MEKF_SPECS = (
    ParamSpec("EKF_HDG_GATE", "gate_heading", 1.0, 100.0, "sigma", "magnetic heading innovation gate"),
    ParamSpec("EKF_GRAV_GATE", "gate_gravity", 1.0, 100.0, "sigma", "accelerometer tilt innovation gate"),
)
# the firmware's own tunables (slot: the firmware_sim.tuning key), read and written through ParamTable's ``live``
FIRMWARE_SPECS = (
    ParamSpec("EKF_GPS_DELAY", "gnss_delay_ms", 0.0, 500.0, "ms",
              "GNSS receiver delay: a fix is fused at its output time minus this"),
    ParamSpec("EKF_MAG_NOISE", "mag_noise_gauss", 1e-5, 1.0, "gauss", "magnetometer noise, 1-sigma per axis"),
    ParamSpec("EKF_BARO_NOISE", "baro_noise_m", 1e-3, 100.0, "m", "baro height noise, 1-sigma"),
)
FIRMWARE_SLOTS = tuple(s.slot for s in FIRMWARE_SPECS)
for _s in SPECS + MEKF_SPECS + FIRMWARE_SPECS:  # checked at import: a bad table is a programming error
    assert len(_s.name) <= NAME_MAX and _s.name.isupper() and _s.min < _s.max, _s
    if _s not in FIRMWARE_SPECS:
        assert _s.slot in (PARAM_NAMES if _s in SPECS else MEKF_PARAM_NAMES), _s


def specs_for(filter_name: str) -> tuple[ParamSpec, ...]:
    """The parameter table of a filter (``eskf``, ``eskf15``, ``inekf``, ``mekf``)."""
    return SPECS + FIRMWARE_SPECS + (MEKF_SPECS if filter_name == "mekf" else ())


def f32(x: float) -> float:
    """The float32 nearest to ``x`` (what PARAM_VALUE / PARAM_SET carry), as a Python float."""
    try:
        return struct.unpack("<f", struct.pack("<f", x))[0]
    except OverflowError:
        return math.copysign(math.inf, x)


class ParamError(ValueError):
    """A rejected set: one line, e.g. ``EKF_GPS_P_GATE = 500 is out of range [1, 100]``."""


class ParamTable:
    """The live parameter set over a filter's ``prm`` array (written in place) and the firmware's own
    tunables (``live``: {slot: (get() -> float, set(float))} for the ``FIRMWARE_SPECS`` in ``specs``)."""

    def __init__(self, prm, specs: tuple[ParamSpec, ...], live: dict | None = None):
        self.prm = prm
        self.specs = specs
        index = MPRM if len(prm) == len(MEKF_PARAM_NAMES) else PRM
        live = live or {}
        missing = [s.name for s in specs if s.slot in FIRMWARE_SLOTS and s.slot not in live]
        if missing:
            raise ValueError(f"ParamTable: no live getter/setter for {', '.join(missing)}")
        self._live = [live.get(s.slot) if s.slot in FIRMWARE_SLOTS else None for s in specs]
        self._slot = [-1 if self._live[i] is not None else index[s.slot] for i, s in enumerate(specs)]
        self._by_name = {s.name: i for i, s in enumerate(specs)}
        self.n_set = 0
        self.n_rejected = 0
        self.origins: dict[str, str] = {}      # name -> "params file" | "ground station": the last that set it

    def __len__(self) -> int:
        return len(self.specs)

    def index(self, name: str) -> int | None:
        return self._by_name.get(name)

    def value(self, i: int) -> float:
        lv = self._live[i]
        return float(lv[0]() if lv is not None else self.prm[self._slot[i]])

    def _write(self, i: int, v: float) -> None:
        lv = self._live[i]
        if lv is not None:
            lv[1](v)
        else:
            self.prm[self._slot[i]] = v

    def values(self) -> dict[str, float]:
        return {s.name: self.value(i) for i, s in enumerate(self.specs)}

    def check(self, name: str, value: float) -> tuple[int, float]:
        """``(index, float32 value)`` if ``name = value`` is acceptable; else raise ``ParamError``."""
        i = self._by_name.get(name)
        if i is None:
            raise ParamError(f"unknown parameter {name!r}")
        try:
            v = f32(float(value))
        except (TypeError, ValueError):
            raise ParamError(f"{name}: {value!r} is not a number") from None
        s = self.specs[i]
        if not (math.isfinite(v) and s.min <= v <= s.max):
            raise ParamError(f"{name} = {v:g} is out of range [{s.min:g}, {s.max:g}] {s.unit}")
        return i, v

    def set(self, name: str, value: float) -> float:
        """Range-check and apply live; returns the stored value. Rejected: ``ParamError``, nothing changes."""
        try:
            i, v = self.check(name, value)
        except ParamError:
            self.n_rejected += 1
            raise
        self._write(i, v)
        self.n_set += 1
        self.origins[name] = "ground station"
        return self.value(i)

    def apply(self, values: dict[str, float], origin: str = "params file") -> None:
        """Set several parameters (from a file); all are checked before any is applied."""
        checked = [self.check(n, v) for n, v in values.items()]
        for i, v in checked:
            self._write(i, v)
            self.origins[self.specs[i].name] = origin


class ParamFileError(ValueError):
    """A bad parameter file; one line naming the file and the line."""


_QGC = re.compile(r"^\s*\d+\s+\d+\s+(\S+)\s+(\S+)\s+\d+\s*$")
_PAIR = re.compile(r"^\s*([^\s,=]+)\s*(?:[\s,=]\s*)(\S+)\s*$")


def read_param_file(path: str | Path, specs: tuple[ParamSpec, ...]) -> dict[str, float]:
    """Parse and validate a parameter file against ``specs``; returns ``{NAME: float32 value}``."""
    shown = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ParamFileError(f"bad --params file {shown!r}: not a UTF-8 text file") from None
    except OSError as exc:
        raise ParamFileError(f"bad --params file {shown!r}: cannot read it ({exc.strerror or exc})") from None
    by_name = {s.name: s for s in specs}
    out: dict[str, float] = {}
    for k, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = _QGC.match(line) or _PAIR.match(line)
        if m is None:
            raise ParamFileError(f"{shown} line {k}: expected 'NAME VALUE' or 'SYSID COMPID NAME VALUE TYPE', "
                                 f"got {raw.strip()!r}")
        name, value_text = m.group(1), m.group(2)
        spec = by_name.get(name)
        if spec is None:
            raise ParamFileError(f"{shown} line {k}: unknown parameter {name!r} "
                                 f"(known: {', '.join(by_name)})")
        try:
            value = float(value_text)
        except ValueError:
            raise ParamFileError(f"{shown} line {k}: {name} value {value_text!r} is not a number") from None
        v = f32(value)
        if not (math.isfinite(v) and spec.min <= v <= spec.max):
            raise ParamFileError(f"{shown} line {k}: {name} = {value_text} is out of range "
                                 f"[{spec.min:g}, {spec.max:g}] {spec.unit}")
        if name in out:
            raise ParamFileError(f"{shown} line {k}: {name} is set twice")
        out[name] = v
    return out


def write_param_file(path: str | Path, values: dict[str, float], system_id: int = 1, component_id: int = 1) -> None:
    """Write QGroundControl's parameter file format (``repr`` of each float32 value: exact round trip)."""
    lines = ["# kfsitl estimator parameters (QGroundControl format)",
             "# Vehicle-Id Component-Id Name Value Type"]
    lines += [f"{system_id}\t{component_id}\t{n}\t{v!r}\t{MAV_PARAM_TYPE_REAL32}" for n, v in values.items()]
    write_text(path, "\n".join(lines) + "\n")         # atomic, UTF-8
