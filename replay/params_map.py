"""The log's EKF2 parameters mapped to ours where they mean the same thing, each with its origin.

``map_params(log_params, overrides) -> Mapped``: ``overrides`` (from ``--params``) replace the log's values
of the same EKF2 name before mapping. Every mapped value names where it came from ("log", "--params" or
"default" when the log lacks the parameter), so report/compare.json can say what the replay ran with.

What is mapped, and why (EKF2 semantics from PX4's ekf2 parameter docs):

* ``EKF2_GPS_DELAY`` (ms): the receiver delay; a fix's sample time is its reception time minus it, and the
  firmware's delayed horizon covers it (``FirmwareConfig.sensor_profile`` ``gnss.latency_ms``, firmware_sim/tuning.py).
* ``EKF2_GPS_POS_{X,Y,Z}`` − ``EKF2_IMU_POS_{X,Y,Z}`` (m, body FRD, both about the vehicle's reference
  point): our lever arm is the antenna's position relative to the IMU (``EskfConfig.lever_arm_b_m``).
* ``EKF2_MAG_NOISE`` (gauss) → ``mag_noise_gauss``; ``EKF2_BARO_NOISE`` (m) → ``baro_noise_m``: 1-σ per
  observation in both.
* ``EKF2_{GPS_P,GPS_V,BARO,MAG}_GATE`` (σ) → ``gates_sigma``: innovation gates in standard deviations in both.
* ``EKF2_GBIAS_INIT`` (rad/s), ``EKF2_ABIAS_INIT`` (m/s²), ``EKF2_ANGERR_INIT`` (rad): initial 1-σ of the
  gyro bias, accelerometer bias and tilt in both (``sigma0_*``). The defaults are EKF2's when the log lacks
  them (an older log): a real board's turn-on biases are far above the ``default`` sensor profile's.
* ``EKF2_GPS_P_NOISE``, ``EKF2_GPS_V_NOISE`` (m, m/s): EKF2 uses them as floors under the receiver's own
  accuracy (eph, speed accuracy); the replay applies the same floors to the fixes it delivers.

Not mapped: ``EKF2_GYR_NOISE`` / ``EKF2_ACC_NOISE`` and the bias noises. EKF2 inflates them well above the
sensor (0.015 rad/s per sample against a gyro of ~0.003 rad/s/√Hz) to cover its own approximations; ours
are the sensor's densities, so copying them would not mean the same thing. They are listed as
``unmapped`` with that reason.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

# EKF2 name → (default when the log lacks it, unit)
EKF2_DEFAULTS = {
    "EKF2_GPS_DELAY": (110.0, "ms"),
    "EKF2_GPS_POS_X": (0.0, "m"), "EKF2_GPS_POS_Y": (0.0, "m"), "EKF2_GPS_POS_Z": (0.0, "m"),
    "EKF2_IMU_POS_X": (0.0, "m"), "EKF2_IMU_POS_Y": (0.0, "m"), "EKF2_IMU_POS_Z": (0.0, "m"),
    "EKF2_MAG_NOISE": (0.05, "gauss"), "EKF2_BARO_NOISE": (3.5, "m"),
    "EKF2_GPS_P_GATE": (5.0, "sigma"), "EKF2_GPS_V_GATE": (5.0, "sigma"),
    "EKF2_BARO_GATE": (5.0, "sigma"), "EKF2_MAG_GATE": (3.0, "sigma"),
    "EKF2_GPS_P_NOISE": (0.5, "m"), "EKF2_GPS_V_NOISE": (0.3, "m/s"),
    "EKF2_GBIAS_INIT": (0.1, "rad/s"), "EKF2_ABIAS_INIT": (0.2, "m/s^2"), "EKF2_ANGERR_INIT": (0.1, "rad"),
}
RANGES = {"EKF2_GPS_DELAY": (0.0, 1000.0), "EKF2_MAG_NOISE": (1e-4, 1.0), "EKF2_BARO_NOISE": (0.01, 15.0),
          "EKF2_GPS_P_GATE": (1.0, 100.0), "EKF2_GPS_V_GATE": (1.0, 100.0), "EKF2_BARO_GATE": (1.0, 100.0),
          "EKF2_MAG_GATE": (1.0, 100.0), "EKF2_GPS_P_NOISE": (0.01, 10.0), "EKF2_GPS_V_NOISE": (0.01, 5.0),
          "EKF2_GBIAS_INIT": (0.0, 0.2), "EKF2_ABIAS_INIT": (0.0, 0.5), "EKF2_ANGERR_INIT": (0.001, 0.5)}
UNMAPPED = {
    "EKF2_GYR_NOISE": "EKF2 inflates it above the sensor for its own approximations; ours is the sensor density",
    "EKF2_ACC_NOISE": "same reason as EKF2_GYR_NOISE",
    "EKF2_GYR_B_NOISE": "EKF2 process noise per 10 ms step, tuned with the inflated rate noise",
    "EKF2_ACC_B_NOISE": "same reason as EKF2_GYR_B_NOISE",
}
_QGC = re.compile(r"^\s*\d+\s+\d+\s+(\S+)\s+(\S+)\s+\d+\s*$")
_PAIR = re.compile(r"^\s*([^\s,=]+)\s*(?:[\s,=]\s*)(\S+)\s*$")


class ParamsError(ValueError):
    """A bad --params file; one line naming the file and the line."""


@dataclass
class Mapped:
    """The replay's inputs from the log's parameters; ``origin`` lists each with its source."""

    gnss_delay_us: int
    lever_arm_b_m: tuple
    mag_noise_gauss: float
    baro_noise_m: float
    gates_sigma: dict
    gnss_pos_floor_m: float
    gnss_vel_floor_mps: float
    sigma0_gyro_bias_rps: float
    sigma0_accel_bias_mps2: float
    sigma0_tilt_rad: float
    origin: dict = field(default_factory=dict)       # ours → {"value", "from": [EKF2 names], "source"}
    unmapped: dict = field(default_factory=dict)     # EKF2 name → {"value", "why"} for those in the log


def read_overrides(path, firmware_names) -> tuple[dict, dict]:
    """``--params FILE``: ``(EKF2 overrides, our firmware params)``. EKF2 names must be ones we map; any other
    name must be one of ``firmware_names`` (validated by the firmware's ParamTable later)."""
    shown = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ParamsError(f"bad --params file {shown!r}: not a UTF-8 text file") from None
    except OSError as e:
        raise ParamsError(f"bad --params file {shown!r}: cannot read it ({e.strerror or e})") from None
    ekf2, ours = {}, {}
    for k, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = _QGC.match(line) or _PAIR.match(line)
        if m is None:
            raise ParamsError(f"{shown} line {k}: expected 'NAME VALUE', got {raw.strip()!r}")
        name, text_v = m.group(1), m.group(2)
        try:
            v = float(text_v)
        except ValueError:
            raise ParamsError(f"{shown} line {k}: {name} value {text_v!r} is not a number") from None
        if name in EKF2_DEFAULTS:
            lo, hi = RANGES.get(name, (-10.0, 10.0))
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ParamsError(f"{shown} line {k}: {name} = {text_v} is out of range [{lo:g}, {hi:g}]")
            ekf2[name] = v
        elif name in firmware_names:
            ours[name] = v
        else:
            raise ParamsError(f"{shown} line {k}: unknown parameter {name!r} (mapped EKF2 names: "
                              f"{', '.join(EKF2_DEFAULTS)}; or the firmware's: {', '.join(firmware_names)})")
    return ekf2, ours


def map_params(log_params: dict, overrides: dict | None = None) -> Mapped:
    overrides = overrides or {}

    def get(name):
        if name in overrides:
            return float(overrides[name]), "--params"
        if name in log_params:
            return float(log_params[name]), "log"
        return EKF2_DEFAULTS[name][0], "default"

    origin = {}

    def take(ours, names, value):
        srcs = sorted({get(n)[1] for n in names})
        origin[ours] = {"value": value, "from": list(names), "source": "+".join(srcs)}
        return value

    delay_ms = get("EKF2_GPS_DELAY")[0]
    lever = tuple(get(f"EKF2_GPS_POS_{a}")[0] - get(f"EKF2_IMU_POS_{a}")[0] for a in "XYZ")
    names_lever = [f"EKF2_{s}_POS_{a}" for s in ("GPS", "IMU") for a in "XYZ"]
    gates = {"gnss_pos": get("EKF2_GPS_P_GATE")[0], "gnss_vel": get("EKF2_GPS_V_GATE")[0],
             "baro": get("EKF2_BARO_GATE")[0], "mag": get("EKF2_MAG_GATE")[0]}
    mapped = Mapped(
        gnss_delay_us=take("gnss_delay_us", ["EKF2_GPS_DELAY"], int(round(delay_ms * 1000.0))),
        lever_arm_b_m=take("lever_arm_b_m", names_lever, lever),
        mag_noise_gauss=take("mag_noise_gauss", ["EKF2_MAG_NOISE"], get("EKF2_MAG_NOISE")[0]),
        baro_noise_m=take("baro_noise_m", ["EKF2_BARO_NOISE"], get("EKF2_BARO_NOISE")[0]),
        gates_sigma=take("gates_sigma", ["EKF2_GPS_P_GATE", "EKF2_GPS_V_GATE", "EKF2_BARO_GATE", "EKF2_MAG_GATE"],
                         gates),
        gnss_pos_floor_m=take("gnss_pos_floor_m", ["EKF2_GPS_P_NOISE"], get("EKF2_GPS_P_NOISE")[0]),
        gnss_vel_floor_mps=take("gnss_vel_floor_mps", ["EKF2_GPS_V_NOISE"], get("EKF2_GPS_V_NOISE")[0]),
        sigma0_gyro_bias_rps=take("sigma0_gyro_bias_rps", ["EKF2_GBIAS_INIT"], get("EKF2_GBIAS_INIT")[0]),
        sigma0_accel_bias_mps2=take("sigma0_accel_bias_mps2", ["EKF2_ABIAS_INIT"], get("EKF2_ABIAS_INIT")[0]),
        sigma0_tilt_rad=take("sigma0_tilt_rad", ["EKF2_ANGERR_INIT"], get("EKF2_ANGERR_INIT")[0]),
    )
    mapped.origin = origin
    mapped.unmapped = {n: {"value": float(log_params[n]), "why": why} for n, why in UNMAPPED.items()
                       if n in log_params}
    return mapped
