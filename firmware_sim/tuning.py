"""The firmware's estimator parameters: derived from the parts declared for the vehicle, then overridden.

The firmware is told which parts the vehicle carries (its hardware declaration: a sensor profile dict in
the format of hil/profiles/*.toml, the parts' datasheet figures resolved) and nothing about the simulator.
``resolve(profile, layers, home_alt_m, field_gauss)`` derives its parameters from those figures and applies the
overrides in order, each value keeping where it came from:

    origin          what sets it
    datasheet       a figure of a declared part, converted (below)
    default         a filter design choice that no datasheet gives (random walks, gates, timeouts), or a
                    figure the declaration leaves at 0 (not declared)
    scenario        the scenario's ``[firmware]`` table
    override        ``RunConfig.firmware_overrides`` (extra ``[firmware]`` keys, e.g. a campaign's grid)
    params file     ``kfsitl run --params FILE`` (MAVLink names, mav_params.py)
    ground station  a MAVLink PARAM_SET during the run (mav_params.ParamTable)

The last two act on the live MAVLink parameters (``Tunable.mav``); ``report()`` merges their origins.

Datasheet conversions (units as in the keys of hil/profiles; the results in the units of ``TUNABLES``):
    gyro noise density   N_g[°/s/√Hz]·π/180, RSS with the quantisation's white density q/√(12·rate)
    accel noise density  N_a[µg/√Hz]/10⁶·g0, RSS with the same for its LSB [mg]
    gnss_delay_ms        the receiver's declared latency
    GNSS Gauss-Markov    fraction and τ as declared; σ_GM = √fraction · σ_pos (horizontal, vertical)
    mag noise            noise [gauss] RSS the LSB's q/√12 RSS the declared soft-iron residual σ_S·|B| (the
                         per-axis error of (S − I)·m for a world-model field |B| at home; no filter state
                         absorbs it, unlike the hard iron)
    baro noise           noise [m] RSS (noise [Pa], LSB/√12 [Pa]) × |dh/dp| of the ISA at the home altitude
Each conversion is written so that the ``default`` profile gives EskfConfig's defaults bit for bit
(a division by 10⁶ rather than a product with 1e-6, a term of 0 left out of the RSS); tests assert it.

``gyro_noise_scale`` / ``accel_noise_scale`` multiply the density in effect after every layer (the datasheet's,
or ``gyro_noise_rps_rthz`` / ``accel_noise_mps2_rthz`` where a layer gives it); the last value of each wins.

GNSS delay. A fix's wire stamp is its time of validity; the receiver outputs it its declared latency
later. As PX4 does with EKF2_GPS_DELAY, the firmware takes a fix's sample time as its output time minus
``gnss_delay_ms``, i.e. the stamp shifted by ``declared latency − gnss_delay_ms`` (0 unless mistuned). The
fusion horizon is sized at start from ``gnss_delay_ms`` (``delay_us``); a larger delay set live later makes
fixes arrive behind the horizon, and they are counted late and dropped.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from estimator.eskf.filter import EskfConfig

from .drivers import EXP_INV, LAPSE_KPM, P0_PA, T0_K
from .mav_params import FIRMWARE_SPECS, SPECS

ORIGINS = ("datasheet", "default", "scenario", "override", "params file", "ground station")
LAYER_ORIGINS = ("scenario", "override")       # the [firmware]-key layers, in the order they apply
G0 = 9.80665
MIN_DELAY_US = 150_000          # the fusion horizon's delay: at least this ...
DELAY_MARGIN_US = 30_000        # ... and the GNSS delay plus this margin
DEFAULT_GNSS_DELAY_MS = 120.0   # with no receiver declared (PX4's EKF2_GPS_DELAY default is 110 ms)
DEFAULT_GM_FRACTION = 0.8
DEFAULT_GM_TAU_S = 60.0


@dataclass(frozen=True)
class Tunable:
    """One firmware parameter: its ``[firmware]`` key (the report's name), unit, allowed range, what it sets
    (``field``: an EskfConfig field, ``gates_sigma.<kind>``, or None for a firmware-level value), its MAVLink
    ``EKF_*`` name (None: not a live parameter) and the PX4 parameter a user knows it by ("" if none)."""

    key: str
    unit: str
    lo: float
    hi: float
    field: str | None
    mav: str | None
    px4: str
    doc: str


_MAV = {s.name: s for s in SPECS + FIRMWARE_SPECS}


def _live(key: str, mav: str, field: str | None, px4: str, unit: str, doc: str) -> Tunable:
    """A tunable that is also a MAVLink parameter: its range is the parameter's (mav_params.py)."""
    s = _MAV[mav]
    return Tunable(key, unit, s.min, s.max, field, mav, px4, doc)


TUNABLES = (
    _live("gnss_delay_ms", "EKF_GPS_DELAY", None, "EKF2_GPS_DELAY", "ms",
          "GNSS receiver delay: a fix is fused at its output time minus this; sizes the fusion horizon "
          "(datasheet: the receiver's declared latency)"),
    Tunable("gyro_noise_scale", "×", 0.01, 100.0, None, None, "",
            "multiplier on the gyro noise density in effect (the datasheet's, or gyro_noise_rps_rthz)"),
    Tunable("accel_noise_scale", "×", 0.01, 100.0, None, None, "",
            "multiplier on the accelerometer noise density in effect (the datasheet's, or accel_noise_mps2_rthz)"),
    _live("gyro_noise_rps_rthz", "EKF_GYR_NOISE", "gyro_noise", "EKF2_GYR_NOISE", "rad/s/√Hz",
          "gyro white noise density (datasheet: the IMU's rate noise density with its quantisation)"),
    _live("accel_noise_mps2_rthz", "EKF_ACC_NOISE", "accel_noise", "EKF2_ACC_NOISE", "m/s²/√Hz",
          "accelerometer white noise density (datasheet: the IMU's noise density with its quantisation)"),
    _live("gyro_bias_rw_rps_rts", "EKF_GYR_B_RW", "gyro_bias_rw", "EKF2_GYR_B_NOISE", "rad/s/√s",
          "gyro bias random walk (rad/s²/√Hz)"),
    _live("accel_bias_rw_mps2_rts", "EKF_ACC_B_RW", "accel_bias_rw", "EKF2_ACC_B_NOISE", "m/s²/√s",
          "accelerometer bias random walk (m/s³/√Hz)"),
    _live("mag_bias_rw_gauss_rts", "EKF_MAG_B_RW", "mag_bias_rw", "EKF2_MAG_B_NOISE", "gauss/√s",
          "hard-iron random walk (gauss/s/√Hz)"),
    _live("baro_bias_rw_m_rts", "EKF_BARO_B_RW", "baro_bias_rw", "", "m/√s",
          "baro bias random walk (m/s/√Hz; EKF2's is a constant)"),
    _live("mag_noise_gauss", "EKF_MAG_NOISE", "mag_noise_gauss", "EKF2_MAG_NOISE", "gauss",
          "magnetometer noise, 1-σ per axis (datasheet: noise with its quantisation and the installation's "
          "declared soft-iron residual × the field)"),
    _live("baro_noise_m", "EKF_BARO_NOISE", "baro_noise_m", "EKF2_BARO_NOISE", "m",
          "baro height noise, 1-σ (datasheet: height and pressure noise with the quantisation, through the "
          "ISA at the home altitude)"),
    Tunable("gnss_gm_fraction", "", 0.0, 0.99, None, None, "",
            "share of the fix's position variance in the Gauss-Markov error state (the rest is white)"),
    Tunable("gnss_gm_tau_s", "s", 0.1, 1.0e5, "gnss_bias_tau_s", None, "",
            "correlation time of the GNSS Gauss-Markov position error"),
    _live("gnss_pos_gate_sigma", "EKF_GPS_P_GATE", "gates_sigma.gnss_pos", "EKF2_GPS_P_GATE", "σ",
          "GNSS position innovation gate"),
    _live("gnss_vel_gate_sigma", "EKF_GPS_V_GATE", "gates_sigma.gnss_vel", "EKF2_GPS_V_GATE", "σ",
          "GNSS velocity innovation gate"),
    _live("baro_gate_sigma", "EKF_BARO_GATE", "gates_sigma.baro", "EKF2_BARO_GATE", "σ", "baro innovation gate"),
    _live("mag_gate_sigma", "EKF_MAG_GATE", "gates_sigma.mag", "EKF2_MAG_GATE", "σ",
          "magnetometer innovation gate"),
    _live("gap_accel_sigma_mps2", "EKF_GAP_ACC_SIG", "gap_accel_sigma_mps2", "", "m/s²",
          "manoeuvre σ while an IMU gap is bridged"),
    _live("gap_rate_sigma_rps", "EKF_GAP_RAT_SIG", "gap_rate_sigma_rps", "", "rad/s",
          "rate σ while an IMU gap is bridged"),
    _live("gyro_limit_rps", "EKF_GYR_LIMIT", "gyro_limit_rps", "", "rad/s", "gyro samples beyond are rejected"),
    _live("accel_limit_mps2", "EKF_ACC_LIMIT", "accel_limit_mps2", "", "m/s²",
          "accelerometer samples beyond are rejected"),
    Tunable("gnss_reset_timeout_s", "s", 0.0, 600.0, "gnss_reset_timeout_s", None, "",
            "GNSS position / velocity reset after this long of gate rejections (0: never)"),
    Tunable("mag_fault_timeout_s", "s", 0.0, 600.0, "mag_fault_timeout_s", None, "",
            "magnetometer fallback 3-D → heading → off after this long of rejections (0: never)"),
)
BY_KEY = {t.key: t for t in TUNABLES}
BY_MAV = {t.mav: t for t in TUNABLES if t.mav}
#: reported beside the tunables: derived from them, not set directly
DERIVED = {"gnss_gm_sigma_h_m": "m", "gnss_gm_sigma_v_m": "m", "fusion_delay_ms": "ms"}


_SCALES = (("gyro_noise_scale", "gyro_noise_rps_rthz"), ("accel_noise_scale", "accel_noise_mps2_rthz"))


class TuningError(ValueError):
    """A bad ``[firmware]`` table: one line naming the key and what is allowed."""


def check_table(table, where: str) -> None:
    """Validate a ``[firmware]`` table (key → number); raise TuningError naming ``where`` and the key."""
    if not isinstance(table, dict):
        raise TuningError(f"{where}: 'firmware' must be a table")
    for key, v in table.items():
        t = BY_KEY.get(key)
        if t is None:
            raise TuningError(f"{where}: unknown key 'firmware.{key}' (allowed: {', '.join(sorted(BY_KEY))})")
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise TuningError(f"{where}: 'firmware.{key}' must be a number, got {v!r}")
        if not (t.lo <= v <= t.hi):
            raise TuningError(f"{where}: 'firmware.{key}' = {v} is out of range [{t.lo:g}, {t.hi:g}]")


def _rss(*terms: float) -> float:
    """√(Σ t²) of the non-zero terms; a single term is returned as is (no rounding through the square)."""
    nz = [t for t in terms if t]
    if len(nz) <= 1:
        return nz[0] if nz else 0.0
    return math.sqrt(sum(t * t for t in nz))


def isa_height_per_pa(alt_m: float) -> float:
    """|dh/dp| (m/Pa) of the ISA troposphere the drivers invert (drivers.altitude_from_pressure) at ``alt_m``."""
    p = P0_PA * (1.0 - alt_m * LAPSE_KPM / T0_K) ** (1.0 / EXP_INV)
    return T0_K / LAPSE_KPM * EXP_INV * (p / P0_PA) ** (EXP_INV - 1.0) / P0_PA


def _datasheet(profile: dict | None, home_alt_m: float, field_gauss: float) -> dict[str, float]:
    """The values derived from the declared parts (a figure of 0 is not declared: left out). A section
    the profile does not have is a part not declared (a replayed log declares only its GNSS delay)."""
    profile = profile or {}
    sq12 = math.sqrt(12.0)
    out = {}
    if "imu" in profile:
        imu = profile["imu"]
        rate = imu["rate_hz"]
        out["gyro_noise_rps_rthz"] = _rss(imu["gyro_noise_dps_rthz"],
                                          imu.get("gyro_lsb_dps", 0.0) / sq12 / math.sqrt(rate)) * (math.pi / 180.0)
        out["accel_noise_mps2_rthz"] = _rss(imu["accel_noise_ug_rthz"] / 1e6,
                                            imu.get("accel_lsb_mg", 0.0) / 1e3 / sq12 / math.sqrt(rate)) * G0
    if "mag" in profile:
        mag = profile["mag"]
        out["mag_noise_gauss"] = _rss(mag["noise_gauss"], mag.get("lsb_gauss", 0.0) / sq12,
                                      mag.get("soft_iron_sigma", 0.0) * field_gauss)
    if "baro" in profile:
        baro = profile["baro"]
        out["baro_noise_m"] = _rss(baro.get("noise_m", 0.0),
                                   _rss(baro.get("noise_pa", 0.0), baro.get("lsb_pa", 0.0) / sq12)
                                   * isa_height_per_pa(home_alt_m))
    gnss = profile.get("gnss") or {}
    for key, name in (("gnss_delay_ms", "latency_ms"), ("gnss_gm_fraction", "gm_variance_fraction"),
                      ("gnss_gm_tau_s", "gm_tau_s")):
        if name in gnss:
            out[key] = float(gnss[name])
    return {k: v for k, v in out.items() if v or k in ("gnss_delay_ms", "gnss_gm_fraction")}


def _defaults() -> dict[str, float]:
    c = EskfConfig()
    out = {}
    for t in TUNABLES:
        if t.field is None:
            continue
        if t.field.startswith("gates_sigma."):
            out[t.key] = c.gates_sigma[t.field.split(".", 1)[1]]
        else:
            out[t.key] = getattr(c, t.field)
    out.update(gnss_delay_ms=DEFAULT_GNSS_DELAY_MS, gyro_noise_scale=1.0, accel_noise_scale=1.0,
               gnss_gm_fraction=DEFAULT_GM_FRACTION, gnss_gm_tau_s=DEFAULT_GM_TAU_S)
    return out


@dataclass
class Tuning:
    """The resolved parameters: ``values`` {key: value}, ``origins`` {key: origin}, and the GNSS figures of
    the declared receiver (``declared_latency_us``, ``pos_sigma_h_m``, ``pos_sigma_v_m``)."""

    values: dict
    origins: dict
    declared_latency_us: int
    pos_sigma_h_m: float
    pos_sigma_v_m: float

    @property
    def gnss_delay_us(self) -> int:
        return int(round(self.values["gnss_delay_ms"] * 1000))

    @property
    def delay_us(self) -> int:
        """The fusion horizon's delay behind the newest IMU sample (µs), sized from the GNSS delay."""
        return max(MIN_DELAY_US, self.gnss_delay_us + DELAY_MARGIN_US)

    def fix_offset_us(self, gnss_delay_ms: float | None = None) -> int:
        """Shift of a fix's stamp to its assumed sample time: declared latency − GNSS delay (µs)."""
        d = self.gnss_delay_us if gnss_delay_ms is None else int(round(gnss_delay_ms * 1000))
        return self.declared_latency_us - d

    def gm_sigmas_m(self) -> tuple[float, float]:
        """Stationary σ of the GNSS Gauss-Markov error, horizontal and vertical: √fraction · σ_pos."""
        s = math.sqrt(self.values["gnss_gm_fraction"])
        return s * self.pos_sigma_h_m, s * self.pos_sigma_v_m

    def eskf_config(self, mag_ned_gauss) -> EskfConfig:
        """EskfConfig with every tuned field set (the rest keep their defaults)."""
        v = self.values
        kw, gates = {}, dict(EskfConfig().gates_sigma)
        for t in TUNABLES:
            if t.field is None:
                continue
            if t.field.startswith("gates_sigma."):
                gates[t.field.split(".", 1)[1]] = v[t.key]
            else:
                kw[t.field] = v[t.key]
        kw["gnss_bias_sigma"], kw["gnss_bias_sigma_d"] = self.gm_sigmas_m()
        return EskfConfig(mag_ned_gauss=tuple(mag_ned_gauss), gates_sigma=gates, delay_us=self.delay_us, **kw)

    def report(self, live: dict | None = None, live_origins: dict | None = None) -> dict:
        """``{key: {"value", "unit", "origin"}}`` for every tunable and the derived figures; ``live`` /
        ``live_origins`` ({MAVLink name: value / origin}) replace the tunables set over MAVLink."""
        live, live_origins = live or {}, live_origins or {}
        vals, origins = dict(self.values), dict(self.origins)
        for name, origin in live_origins.items():
            t = BY_MAV.get(name)
            if t is not None:
                vals[t.key], origins[t.key] = float(live[name]), origin
        out = {t.key: {"value": vals[t.key], "unit": t.unit, "origin": origins[t.key]} for t in TUNABLES}
        gm_origin = origins["gnss_gm_fraction"]
        h, v = dataclasses.replace(self, values=vals).gm_sigmas_m()
        out["gnss_gm_sigma_h_m"] = {"value": h, "unit": "m", "origin": gm_origin}
        out["gnss_gm_sigma_v_m"] = {"value": v, "unit": "m", "origin": gm_origin}
        out["fusion_delay_ms"] = {"value": self.delay_us / 1000.0, "unit": "ms",
                                  "origin": self.origins["gnss_delay_ms"]}
        return out


def resolve(profile: dict | None, layers=(), home_alt_m: float = 0.0, field_gauss: float = 0.5) -> Tuning:
    """The parameters in effect at start: datasheet figures of ``profile`` (None: no parts declared), the
    firmware defaults for the rest, then each ``(origin, table)`` of ``layers`` ([firmware] keys) in order.
    ``home_alt_m`` and ``field_gauss`` (|world-model field| at home) convert baro and soft-iron figures.
    A table is validated here too (TuningError)."""
    values, origins = _defaults(), dict.fromkeys(BY_KEY, "default")
    for k, v in _datasheet(profile, home_alt_m, field_gauss).items():
        values[k], origins[k] = v, "datasheet"
    for origin, table in layers:
        check_table(table, f"[firmware] ({origin})")
        for k, v in table.items():
            values[k], origins[k] = float(v), origin
    for scale, dens in _SCALES:
        # the scale multiplies the density in effect (the datasheet's or the given one); ×1.0 keeps its bits
        if origins[scale] != "default":
            values[dens] = values[dens] * values[scale]
            origins[dens] = max(origins[dens], origins[scale], key=ORIGINS.index)
    gnss = (profile or {}).get("gnss") or {}
    latency_ms = float(gnss["latency_ms"]) if "latency_ms" in gnss else DEFAULT_GNSS_DELAY_MS
    return Tuning(values, origins, int(round(latency_ms * 1000)),
                  float(gnss.get("pos_sigma_h_m", 1.0)), float(gnss.get("pos_sigma_v_m", 2.0)))
