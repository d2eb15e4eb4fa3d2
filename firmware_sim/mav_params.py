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
for _s in SPECS + MEKF_SPECS:  # checked at import: a bad table is a programming error
    assert len(_s.name) <= NAME_MAX and _s.name.isupper() and _s.min < _s.max, _s
    assert _s.slot in (PARAM_NAMES if _s in SPECS else MEKF_PARAM_NAMES), _s


def specs_for(filter_name: str) -> tuple[ParamSpec, ...]:
    """The parameter table of a filter (``eskf``, ``eskf15``, ``inekf``, ``mekf``)."""
    return SPECS + MEKF_SPECS if filter_name == "mekf" else SPECS


def f32(x: float) -> float:
    """The float32 nearest to ``x`` (what PARAM_VALUE / PARAM_SET carry), as a Python float."""
    try:
        return struct.unpack("<f", struct.pack("<f", x))[0]
    except OverflowError:
        return math.copysign(math.inf, x)


class ParamError(ValueError):
    """A rejected set: one line, e.g. ``EKF_GPS_P_GATE = 500 is out of range [1, 100]``."""


class ParamTable:
    """The live parameter set over a filter's ``prm`` array (written in place)."""

    def __init__(self, prm, specs: tuple[ParamSpec, ...]):
        self.prm = prm
        self.specs = specs
        index = MPRM if len(prm) == len(MEKF_PARAM_NAMES) else PRM
        self._slot = [index[s.slot] for s in specs]
        self._by_name = {s.name: i for i, s in enumerate(specs)}
        self.n_set = 0
        self.n_rejected = 0

    def __len__(self) -> int:
        return len(self.specs)

    def index(self, name: str) -> int | None:
        return self._by_name.get(name)

    def value(self, i: int) -> float:
        return float(self.prm[self._slot[i]])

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
        self.prm[self._slot[i]] = v
        self.n_set += 1
        return self.value(i)

    def apply(self, values: dict[str, float]) -> None:
        """Set several parameters (from a file); all are checked before any is applied."""
        checked = [self.check(n, v) for n, v in values.items()]
        for i, v in checked:
            self.prm[self._slot[i]] = v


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
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
