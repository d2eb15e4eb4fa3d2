"""Sensor models: truth blocks in, sensor messages out (IMU, magnetometer, barometer, GNSS).

Conventions (DESIGN §2, §6): body FRD, fixed tangent-plane NED at the scenario home, Hamilton
``q_nb``; SI units inside (rad/s, m/s², gauss, Pa, m), integer µs for times. Samples are taken on
the truth's tick grid: a sensor at rate ``r`` samples at ``t_us % (1e6/r) == 0``. The IMU reports
the mean truth rate and specific force over its sample interval (an integrating sampler; at
1 kHz that is the tick's own mean, see truth.py).

Random streams. Every random quantity has its own named stream spawned from the scenario seed
(:func:`hil.streams.rng_stream`, ``SeedSequence(seed, spawn_key=…)``): ``imu/turn_on``, ``imu/white``,
``imu/rw``, ``imu/flicker/<pole>``, ``mag/turn_on``, ``mag/noise``, ``baro/turn_on``, ``baro/white``,
``baro/drift``, ``gnss/turn_on``, ``gnss/gm``, ``gnss/white``, ``gnss/vel``, ``gnss/sats`` and
``fault/<i>``. Changing one sensor's rate (or one noise term) therefore leaves every other stream,
and so every other noise sequence, unchanged. Noise is drawn once per truth block per stream with
a fixed number of columns, so a sample's noise does not depend on how the run is cut into blocks.

Models (per-unit constants are drawn once per seed from the ``*/turn_on`` streams):

- IMU, per axis: ``y = clip(quant(M x + b0 + b_rw + b_fl + n + fault))`` with ``x`` the true
  rate / specific force, ``M = I + diag(scale) + cross-axis`` (misalignment), ``b0`` the turn-on
  bias, ``b_rw`` a random walk (``*_bias_rw_*``, per √s), ``b_fl`` a flicker-like bias
  instability (a sum of first-order Gauss-Markov processes, one per decade of correlation time
  between ``bias_instability_tau_min_s`` and ``…_max_s``, scaled so its Allan deviation floor is
  0.664·B with B = ``*_bias_instability_*``; a pole of correlation time τ is advanced every τ/100
  with its exact discretisation), ``n`` white noise of density N discretised as ``N/√Δt``
  (DESIGN §2: the variance of a Δt-mean of white noise of PSD N² is N²/Δt), quantisation to the
  LSB and clipping at the full-scale range. The per-sample loop is one Numba kernel per block.
- Magnetometer: ``m_b = S R_nbᵀ (m_ned + d_ned) + d_b + h + n``, quantised and clipped, with
  ``m_ned`` the world-model field at home (pygeomag, computed by the run), ``S = I + soft iron``
  (symmetric), ``h`` the hard iron and ``d_ned``/``d_b`` magnetic-disturbance faults (an external
  field passes through the soft iron).
- Barometer: ISA static pressure (hil/isa.py) at ``h = home_alt − p_d + offset + drift + n_h``,
  plus pressure noise ``n_p``, quantised; ``drift`` is a random walk.
- GNSS: position = truth + Gauss-Markov error (``gm_variance_fraction`` of the variance, ``gm_tau_s``)
  + white error, converted to geodetic with pymap3d about the home (the projection the firmware
  inverts), vectorised over the fixes in a block; velocity = truth + white error; fix type and a
  slowly varying satellite count. ``latency_us`` is applied by the composer when it sends the fix.

Profiles are TOML data files (``hil/profiles/<name>.toml``); a section may pull a part's datasheet
figures with ``part = "<name>"`` from ``hil/profiles/parts/<name>.toml`` and override single keys
beside it. Every key is validated against ``_SCHEMA`` (unknown key or out-of-range value →
ValueError naming the file, section, key and allowed range); keys left out take the schema
defaults, which switch the feature off.

Faults (hil/faults.py) come in through ``SensorSuite.from_profile(..., faults=...)``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pymap3d
from numba import njit

from links.messages import BaroSample, GnssFix, ImuSample, MagSample

from . import faults as _faults
from .isa import pressure_from_altitude, temperature_from_altitude
from .streams import rng_stream
from .truth import TruthBlock

DEG = math.pi / 180.0
G0 = 9.80665
PROFILE_DIR = Path(__file__).parent / "profiles"
PARTS_DIR = PROFILE_DIR / "parts"
_WGS84 = pymap3d.Ellipsoid.from_name("wgs84")
#: Allan deviation floor of flicker (bias instability) noise: σ_A = sqrt(2 ln 2 / π) · B (IEEE Std 952).
FLICKER_ADEV = math.sqrt(2.0 * math.log(2.0) / math.pi)      # 0.6643
FLICKER_HOLD_DIVISOR = 100.0                                    # a flicker pole is updated every τ/100


# ---------------------------------------------------------------------------------------------------
# Profiles: schema, loading, validation
# ---------------------------------------------------------------------------------------------------

_REQ = object()   # marks a required key

# section -> key -> (default, lo, hi, integer?). Ranges are inclusive.
_SCHEMA: dict[str, dict[str, tuple]] = {
    "imu": {
        "rate_hz": (1000.0, 1.0, 1000.0, False),
        "gyro_noise_dps_rthz": (_REQ, 0.0, 1.0, False),
        "gyro_turn_on_bias_dps": (0.0, 0.0, 10.0, False),
        "gyro_bias_rw_dps_rts": (0.0, 0.0, 1.0, False),
        "gyro_bias_instability_dph": (0.0, 0.0, 1000.0, False),
        "gyro_scale_sigma": (0.0, 0.0, 0.1, False),
        "gyro_cross_axis_sigma": (0.0, 0.0, 0.1, False),
        "gyro_lsb_dps": (0.0, 0.0, 10.0, False),
        "gyro_range_dps": (2000.0, 1.0, 1.0e5, False),
        "accel_noise_ug_rthz": (_REQ, 0.0, 1.0e5, False),
        "accel_turn_on_bias_mg": (0.0, 0.0, 1000.0, False),
        "accel_bias_rw_mps2_rts": (0.0, 0.0, 1.0, False),
        "accel_bias_instability_ug": (0.0, 0.0, 1.0e5, False),
        "accel_scale_sigma": (0.0, 0.0, 0.1, False),
        "accel_cross_axis_sigma": (0.0, 0.0, 0.1, False),
        "accel_lsb_mg": (0.0, 0.0, 100.0, False),
        "accel_range_g": (16.0, 0.5, 1000.0, False),
        "bias_instability_tau_min_s": (0.3, 0.01, 1.0e4, False),
        "bias_instability_tau_max_s": (3000.0, 0.01, 1.0e6, False),
    },
    "mag": {
        "rate_hz": (50.0, 1.0, 1000.0, False),
        "noise_gauss": (_REQ, 0.0, 1.0, False),
        "hard_iron_gauss": (0.0, 0.0, 10.0, False),
        "soft_iron_sigma": (0.0, 0.0, 0.5, False),
        "lsb_gauss": (0.0, 0.0, 1.0, False),
        "range_gauss": (0.0, 0.0, 1000.0, False),          # 0: no clipping
    },
    "baro": {
        "rate_hz": (50.0, 1.0, 1000.0, False),
        "noise_m": (0.0, 0.0, 100.0, False),
        "noise_pa": (0.0, 0.0, 1000.0, False),
        "drift_rw_m_rts": (0.0, 0.0, 10.0, False),
        "offset_sigma_pa": (0.0, 0.0, 10000.0, False),
        "lsb_pa": (0.0, 0.0, 100.0, False),
    },
    "gnss": {
        "rate_hz": (5.0, 0.1, 50.0, False),
        "latency_ms": (120.0, 0.0, 2000.0, False),
        "pos_sigma_h_m": (_REQ, 0.0, 100.0, False),
        "pos_sigma_v_m": (_REQ, 0.0, 100.0, False),
        "gm_variance_fraction": (0.0, 0.0, 1.0, False),
        "gm_tau_s": (60.0, 0.1, 1.0e5, False),
        "vel_sigma_mps": (_REQ, 0.0, 10.0, False),
        "fix_type": (3, 3, 6, True),
        "num_sats_mean": (14.0, 4.0, 64.0, False),
        "num_sats_sigma": (0.0, 0.0, 20.0, False),
        "num_sats_tau_s": (120.0, 0.1, 1.0e5, False),
    },
}
SECTIONS = tuple(_SCHEMA)
_TOP_KEYS = ("name", "description") + SECTIONS


def known_profiles() -> list[str]:
    return sorted(f.stem for f in PROFILE_DIR.glob("*.toml"))


def known_parts(section: str | None = None) -> list[str]:
    out = []
    for f in sorted(PARTS_DIR.glob("*.toml")):
        if section is None or section in _read_toml(f):
            out.append(f.stem)
    return out


def _read_toml(path: Path) -> dict:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: bad TOML: {e}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: bad TOML: not a UTF-8 text file") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read: {e.strerror or e}") from None


def load_profile(name_or_path: str) -> dict:
    """Load, resolve (``part = …``) and validate a sensor profile by name or path; defaults filled in."""
    p = Path(name_or_path)
    if not p.suffix:
        p = PROFILE_DIR / f"{name_or_path}.toml"
    if not p.is_file():
        raise ValueError(f"unknown sensor profile {name_or_path!r} (known: {', '.join(known_profiles())})")
    return resolve_profile(_read_toml(p), source=str(p))


def _load_part(section: str, name, where: str) -> dict:
    known = known_parts(section)
    if not isinstance(name, str) or name not in known:
        raise ValueError(f"{where}: 'part' = {name!r} is not a known {section} part (known: {', '.join(known)})")
    data = _read_toml(PARTS_DIR / f"{name}.toml")
    return dict(data[section])


def resolve_profile(data: dict, source: str = "profile") -> dict:
    """Validate a profile dict (as read from TOML, or already resolved) and return a resolved copy.

    Each sensor section is required; ``part`` pulls a part file's section, other keys override it.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{source}: a profile is a table, got {type(data).__name__}")
    for k in data:
        if k not in _TOP_KEYS:
            raise ValueError(f"{source}: unknown key {k!r} (allowed: {', '.join(_TOP_KEYS)})")
    out = {k: data[k] for k in ("name", "description") if k in data}
    for sec in SECTIONS:
        where = f"{source} [{sec}]"
        raw = data.get(sec)
        if not isinstance(raw, dict):
            raise ValueError(f"{where}: missing section (a table with keys {', '.join(_SCHEMA[sec])})")
        merged = {}
        if "part" in raw:
            merged.update(_load_part(sec, raw["part"], where))
        merged.update({k: v for k, v in raw.items() if k != "part"})
        res = {"part": raw["part"]} if "part" in raw else {}
        res.update(_validate_section(sec, merged, where))
        out[sec] = res
    return out


def _validate_section(sec: str, d: dict, where: str) -> dict:
    schema = _SCHEMA[sec]
    for k in d:
        if k not in schema:
            raise ValueError(f"{where}: unknown key {k!r} (allowed: {', '.join(schema)})")
    out = {}
    for k, (default, lo, hi, integer) in schema.items():
        if k not in d:
            if default is _REQ:
                raise ValueError(f"{where}: missing key {k!r} (allowed range [{lo:g}, {hi:g}])")
            out[k] = default
            continue
        v = d[k]
        ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok_type or not math.isfinite(v) or not lo <= v <= hi:
            kind = "an integer" if integer else "a number"
            raise ValueError(f"{where}: {k!r} = {v!r} must be {kind} in [{lo:g}, {hi:g}]")
        out[k] = int(v) if integer else float(v)
    if "rate_hz" in out:
        period = 1e6 / out["rate_hz"]
        if abs(period - round(period)) > 1e-6:
            raise ValueError(f"{where}: 'rate_hz' = {out['rate_hz']:g} must give a whole number of µs per sample "
                             "(1e6 / rate_hz integer, e.g. 1000, 500, 250, 200, 100, 50, 10, 5)")
    if sec == "imu" and not out["bias_instability_tau_min_s"] < out["bias_instability_tau_max_s"]:
        raise ValueError(f"{where}: 'bias_instability_tau_max_s' must be > 'bias_instability_tau_min_s' "
                         f"= {out['bias_instability_tau_min_s']:g}")
    return out


def section_config(sec: str, cfg: dict, where: str | None = None) -> dict:
    """Validate one sensor section (``part`` resolved, defaults filled in) for a model constructor."""
    d = dict(cfg)
    part = d.pop("part", None)
    if part is not None:
        d = {**_load_part(sec, part, where or f"[{sec}]"), **d}
    return _validate_section(sec, d, where or f"[{sec}]")


def _period_us(rate_hz: float) -> int:
    return int(round(1e6 / rate_hz))


def _sample_index(t_us: np.ndarray, period_us: int) -> np.ndarray:
    return np.flatnonzero(t_us % period_us == 0)


# ---------------------------------------------------------------------------------------------------
# IMU
# ---------------------------------------------------------------------------------------------------


def gauss_markov_avar(tau_s, corr_time_s: float, var: float):
    """Allan variance of a first-order Gauss-Markov process of variance ``var``, correlation time T.

    σ²(τ) = (2 var T / τ) · [1 − (T / 2τ)(3 − 4 e^{−τ/T} + e^{−2τ/T})]
    """
    tau = np.asarray(tau_s, dtype=float)
    x = tau / corr_time_s
    return (2.0 * var * corr_time_s / tau) * (1.0 - (3.0 - 4.0 * np.exp(-x) + np.exp(-2.0 * x)) / (2.0 * x))


def flicker_poles(tau_min_s: float, tau_max_s: float) -> np.ndarray:
    """Correlation times of the Gauss-Markov sum that imitates flicker: one per decade, both ends included."""
    n = max(2, int(round(math.log10(tau_max_s / tau_min_s))) + 1)
    return np.logspace(math.log10(tau_min_s), math.log10(tau_max_s), n)


def flicker_pole_sigma(b: float, poles: np.ndarray) -> float:
    """Per-pole σ so that the GM sum's Allan deviation averages 0.664·B over its flat band.

    The band is [3 τ_min, τ_max / 2] (inside it the sum is flat within a few %, see tests).
    """
    if b == 0.0:
        return 0.0
    tau = np.logspace(math.log10(3.0 * poles[0]), math.log10(poles[-1] / 2.0), 60)
    adev_unit = np.sqrt(sum(gauss_markov_avar(tau, p, 1.0) for p in poles))
    return FLICKER_ADEV * b / float(np.mean(adev_unit))


@njit(cache=True)
def _quantise_clip(v, lsb, full_scale):  # pragma: no cover (jit)
    if lsb > 0.0:
        v = np.floor(v / lsb + 0.5) * lsb
    if full_scale > 0.0:
        if v > full_scale:
            v = full_scale
        elif v < -full_scale:
            v = -full_scale
    return v


@njit(cache=True)
def _imu_kernel(t_us, omega, f, period_us, acc, white, rw_n, fl_n, fl_off, fl_every, extra, M, bias0, sig_white,
                sig_rw, rw_state, fl_state, fl_phi, fl_q, lsb, fs, out_t, out_g, out_a):  # pragma: no cover (jit)
    """One block of IMU samples (see ImuModel). State arrays (acc, rw_state, fl_state) are updated in place.

    acc (8,): running sums of rate (3) and specific force (3) since the last sample, their count, and
    the number of samples emitted so far (the clock of the decimated flicker poles). Flicker pole j
    is updated every ``fl_every[j]`` samples (exact discretisation over that interval, held in
    between) from rows ``fl_off[j]`` … of ``fl_n``. Returns the number of samples written.
    """
    n = t_us.shape[0]
    J = fl_phi.shape[0]
    has_extra = extra.shape[0] > 0
    x = np.empty(6)
    y = np.empty(6)
    ptr = fl_off[:J].copy()
    k = 0
    for i in range(n):
        for a in range(3):
            acc[a] += omega[i, a]
            acc[3 + a] += f[i, a]
        acc[6] += 1.0
        if t_us[i] % period_us != 0:
            continue
        cnt = acc[6]
        for c in range(6):
            x[c] = acc[c] / cnt
            acc[c] = 0.0
        acc[6] = 0.0
        k_abs = int(acc[7])
        acc[7] += 1.0
        for j in range(J):
            if k_abs % fl_every[j] == 0:
                for c in range(6):
                    fl_state[c, j] = fl_phi[j] * fl_state[c, j] + fl_q[c, j] * fl_n[ptr[j], c]
                ptr[j] += 1
        for s in range(2):
            for r in range(3):
                y[3 * s + r] = M[s, r, 0] * x[3 * s] + M[s, r, 1] * x[3 * s + 1] + M[s, r, 2] * x[3 * s + 2]
        for c in range(6):
            rw_state[c] += sig_rw[c] * rw_n[k, c]
            b = bias0[c] + rw_state[c]
            for j in range(J):
                b += fl_state[c, j]
            v = y[c] + b + sig_white[c] * white[k, c]
            if has_extra:
                v += extra[k, c]
            y[c] = _quantise_clip(v, lsb[c], fs[c])
        out_t[k] = t_us[i]
        for a in range(3):
            out_g[k, a] = y[a]
            out_a[k, a] = y[3 + a]
        k += 1
    return k


@dataclass
class ImuArrays:
    emit_us: np.ndarray     # (m,) true sample times
    t_us: np.ndarray        # (m,) stamped times (differ only under a timestamp_jump fault)
    gyro_b_rps: np.ndarray  # (m, 3)
    accel_b_mps2: np.ndarray


class ImuModel:
    """Gyro + accelerometer (see the module docstring for the model)."""

    def __init__(self, cfg: dict, seed: int, faults=()):
        self.cfg = cfg = section_config("imu", cfg)
        self.period_us = _period_us(cfg["rate_hz"])
        dt = self.period_us * 1e-6
        self.dt_s = dt
        self._rng_white = rng_stream(seed, "imu/white")
        self._rng_rw = rng_stream(seed, "imu/rw")
        # white noise N/√Δt; random walk K·√Δt per sample (Q_d = Q_c·Δt)
        sg, sa = cfg["gyro_noise_dps_rthz"] * DEG, cfg["accel_noise_ug_rthz"] * 1e-6 * G0
        self.sig_white = np.array([sg] * 3 + [sa] * 3) / math.sqrt(dt)
        kg, ka = cfg["gyro_bias_rw_dps_rts"] * DEG, cfg["accel_bias_rw_mps2_rts"]
        self.sig_rw = np.array([kg] * 3 + [ka] * 3) * math.sqrt(dt)
        # flicker-like bias instability: GM sum; zero poles when both B are 0
        bg, ba = cfg["gyro_bias_instability_dph"] * DEG / 3600.0, cfg["accel_bias_instability_ug"] * 1e-6 * G0
        if bg > 0.0 or ba > 0.0:
            poles = flicker_poles(cfg["bias_instability_tau_min_s"], cfg["bias_instability_tau_max_s"])
        else:
            poles = np.zeros(0)
        self.flicker_poles_s = poles
        J = poles.shape[0]
        # A pole of correlation time τ is updated every ~τ/100 (exactly discretised over that interval,
        # held in between): its content above 100/τ is negligible and it saves ~90 % of the draws.
        self.fl_every = np.array([max(1, int(p / (FLICKER_HOLD_DIVISOR * dt))) for p in poles], dtype=np.int64)
        self.fl_phi = np.exp(-self.fl_every * dt / poles) if J else np.zeros(0)
        pole_sig = np.array([flicker_pole_sigma(bg, poles)] * 3 + [flicker_pole_sigma(ba, poles)] * 3) if J \
            else np.zeros(6)
        self.fl_q = np.ascontiguousarray(pole_sig[:, None] * np.sqrt(1.0 - self.fl_phi**2)[None, :])
        self._rng_fl = [rng_stream(seed, f"imu/flicker/{j}") for j in range(J)]
        # per-unit constants, one draw from the turn-on stream (flicker start state last)
        z = rng_stream(seed, "imu/turn_on").standard_normal(24 + 6 * J)
        self.b_g0 = z[0:3] * cfg["gyro_turn_on_bias_dps"] * DEG
        self.b_a0 = z[3:6] * cfg["accel_turn_on_bias_mg"] * 1e-3 * G0
        self.M = np.empty((2, 3, 3))
        for s, (scale_key, cross_key, zs, zc) in enumerate(
                (("gyro_scale_sigma", "gyro_cross_axis_sigma", z[6:9], z[12:18]),
                 ("accel_scale_sigma", "accel_cross_axis_sigma", z[9:12], z[18:24]))):
            m = np.eye(3) + np.diag(zs * cfg[scale_key])
            m[~np.eye(3, dtype=bool)] += zc * cfg[cross_key]
            self.M[s] = m
        self.bias0 = np.concatenate((self.b_g0, self.b_a0))
        self.fl_state = np.ascontiguousarray((z[24:].reshape(6, J) if J else np.zeros((6, 0))) * pole_sig[:, None])
        self.rw_state = np.zeros(6)
        self.lsb = np.array([cfg["gyro_lsb_dps"] * DEG] * 3 + [cfg["accel_lsb_mg"] * 1e-3 * G0] * 3)
        self.fs = np.array([cfg["gyro_range_dps"] * DEG] * 3 + [cfg["accel_range_g"] * G0] * 3)
        self._acc = np.zeros(8)
        self._empty_extra = np.zeros((0, 6))
        self.set_faults(faults)
        self._warmup()

    def set_faults(self, faults) -> None:
        self._fault_add, self._fault_post = _faults.split(faults)
        self._last = None

    def _warmup(self) -> None:
        """Compile (or load from numba's cache) the kernel before time zero: no state is touched."""
        z3 = np.zeros((0, 3))
        _imu_kernel(np.zeros(0, np.int64), z3, z3, self.period_us, np.zeros(8), np.zeros((0, 6)), np.zeros((0, 6)),
                    np.zeros((0, 6)), np.zeros(len(self.fl_phi) + 1, np.int64), self.fl_every, self._empty_extra,
                    self.M, self.bias0, self.sig_white, self.sig_rw, np.zeros(6), self.fl_state.copy(), self.fl_phi,
                    self.fl_q, self.lsb, self.fs, np.zeros(0, np.int64), z3.copy(), z3.copy())

    def _flicker_draws(self, m: int):
        """Driving noise of each flicker pole for the next ``m`` samples (pole j: one row per update)."""
        J = self.fl_every.shape[0]
        off = np.zeros(J + 1, np.int64)
        if J == 0:
            return np.zeros((0, 6)), off
        k0 = int(self._acc[7])
        parts = []
        for j in range(J):
            e = int(self.fl_every[j])
            nj = -(-(k0 + m) // e) - (-(-k0 // e))        # updates at k ≡ 0 (mod e), k in [k0, k0 + m)
            off[j + 1] = off[j] + nj
            if nj:
                parts.append(self._rng_fl[j].standard_normal((nj, 6)))
        return (np.concatenate(parts) if len(parts) > 1 else parts[0]) if parts else np.zeros((0, 6)), off

    def process_arrays(self, tb: TruthBlock) -> ImuArrays:
        t = tb.t_us
        m = int(np.count_nonzero(t % self.period_us == 0))
        white = self._rng_white.standard_normal((m, 6))
        rw_n = self._rng_rw.standard_normal((m, 6))
        fl_n, fl_off = self._flicker_draws(m)
        extra = self._empty_extra
        if self._fault_add and m:
            ts = t[t % self.period_us == 0]
            add = _faults.additive(self._fault_add, ts, {"gyro": (3,), "accel": (3,)})
            if add is not None:
                extra = np.zeros((m, 6))
                if "gyro" in add:
                    extra[:, :3] = add["gyro"]
                if "accel" in add:
                    extra[:, 3:] = add["accel"]
        out_t = np.empty(m, np.int64)
        out_g = np.empty((m, 3))
        out_a = np.empty((m, 3))
        k = _imu_kernel(np.ascontiguousarray(t, dtype=np.int64), np.ascontiguousarray(tb.omega_b_rps),
                        np.ascontiguousarray(tb.f_b_mps2), self.period_us, self._acc, white, rw_n, fl_n, fl_off,
                        self.fl_every, extra, self.M, self.bias0, self.sig_white, self.sig_rw, self.rw_state,
                        self.fl_state, self.fl_phi, self.fl_q, self.lsb, self.fs, out_t, out_g, out_a)
        assert k == m
        emit = out_t
        if self._fault_post and m:
            values = {"gyro": out_g, "accel": out_a}
            keep, out_t = _faults.apply_post(self._fault_post, emit, values, self._last)
            self._last = {"gyro": out_g[-1].copy(), "accel": out_a[-1].copy()}
            if keep is not None:
                emit, out_t, out_g, out_a = emit[keep], out_t[keep], out_g[keep], out_a[keep]
        return ImuArrays(emit, out_t, out_g, out_a)

    def emit(self, tb: TruthBlock) -> tuple[np.ndarray, list[ImuSample]]:
        """The block's samples and the true sample time at which each leaves the sensor (int64 µs)."""
        a = self.process_arrays(tb)
        return a.emit_us, list(map(ImuSample, a.t_us.tolist(), a.gyro_b_rps, a.accel_b_mps2))



# ---------------------------------------------------------------------------------------------------
# Magnetometer
# ---------------------------------------------------------------------------------------------------


@njit(cache=True)
def _mag_kernel(q, m_ned, S, hard, noise, e, extra_b, extra_n, lsb, fs, out):  # pragma: no cover (jit)
    """m_b = S R(q)ᵀ (m_ned + extra_n) + extra_b + hard + noise e, quantised and clipped, row by row."""
    has_b = extra_b.shape[0] > 0
    has_n = extra_n.shape[0] > 0
    v = np.empty(3)
    b = np.empty(3)
    for k in range(q.shape[0]):
        w, x, y, z = q[k, 0], q[k, 1], q[k, 2], q[k, 3]
        for a in range(3):
            v[a] = m_ned[a] + extra_n[k, a] if has_n else m_ned[a]
        # b = R(q)ᵀ v, R the Hamilton rotation matrix of q_nb (body → NED)
        b[0] = (1.0 - 2.0 * (y * y + z * z)) * v[0] + 2.0 * (x * y + w * z) * v[1] + 2.0 * (x * z - w * y) * v[2]
        b[1] = 2.0 * (x * y - w * z) * v[0] + (1.0 - 2.0 * (x * x + z * z)) * v[1] + 2.0 * (y * z + w * x) * v[2]
        b[2] = 2.0 * (x * z + w * y) * v[0] + 2.0 * (y * z - w * x) * v[1] + (1.0 - 2.0 * (x * x + y * y)) * v[2]
        for r in range(3):
            m = S[r, 0] * b[0] + S[r, 1] * b[1] + S[r, 2] * b[2] + hard[r] + noise * e[k, r]
            if has_b:
                m += extra_b[k, r]
            out[k, r] = _quantise_clip(m, lsb, fs)


class MagModel:
    """m_b = S R_nbᵀ (m_ned + d_ned) + d_b + hard iron + white noise (gauss), quantised and clipped.

    ``S`` is the soft-iron matrix (symmetric, I + spread), ``d_ned``/``d_b`` magnetic-disturbance or
    bias faults in the NED / body frame (an external field passes through the soft iron).
    """

    def __init__(self, cfg: dict, seed: int, m_ned_gauss, faults=()):
        self.cfg = cfg = section_config("mag", cfg)
        self.period_us = _period_us(cfg["rate_hz"])
        self.noise = cfg["noise_gauss"]
        self.m_ned = np.ascontiguousarray(np.asarray(m_ned_gauss, dtype=float).reshape(3))
        self._rng = rng_stream(seed, "mag/noise")
        z = rng_stream(seed, "mag/turn_on").standard_normal(9)
        self.hard_iron = z[0:3] * cfg["hard_iron_gauss"]
        s = cfg["soft_iron_sigma"]
        S = np.eye(3) + np.diag(z[3:6] * s)
        for (i, j), zz in zip(((0, 1), (0, 2), (1, 2)), z[6:9], strict=True):
            S[i, j] = S[j, i] = zz * s
        self.soft_iron = S
        self._none = np.zeros((0, 3))
        self.set_faults(faults)
        _mag_kernel(np.zeros((0, 4)), self.m_ned, S, self.hard_iron, 0.0, self._none, self._none, self._none,
                    0.0, 0.0, np.zeros((0, 3)))                     # compile / load the cache before t = 0

    def set_faults(self, faults) -> None:
        self._fault_add, self._fault_post = _faults.split(faults)
        self._last = None

    def emit(self, tb: TruthBlock) -> tuple[np.ndarray, list[MagSample]]:
        """The block's messages and the true sample time at which each leaves the sensor (int64 µs)."""
        sel = _sample_index(tb.t_us, self.period_us)
        n = sel.shape[0]
        if n == 0:
            return np.zeros(0, np.int64), []
        e = self._rng.standard_normal((n, 3))
        ts = tb.t_us[sel]
        extra_b = extra_n = self._none
        if self._fault_add:
            add = _faults.additive(self._fault_add, ts, {"field": (3,), "field_ned": (3,)})
            if add is not None:
                extra_b = add.get("field", self._none)
                extra_n = add.get("field_ned", self._none)
        m_b = np.empty((n, 3))
        _mag_kernel(np.ascontiguousarray(tb.q_nb[sel]), self.m_ned, self.soft_iron, self.hard_iron, self.noise, e,
                    extra_b, extra_n, self.cfg["lsb_gauss"], self.cfg["range_gauss"], m_b)
        t_out = ts
        if self._fault_post:
            keep, t_out = _faults.apply_post(self._fault_post, ts, {"field": m_b}, self._last)
            self._last = {"field": m_b[-1].copy()}
            if keep is not None:
                ts, t_out, m_b = ts[keep], t_out[keep], m_b[keep]
        return ts, [MagSample(t, m) for t, m in zip(t_out.tolist(), m_b, strict=True)]



# ---------------------------------------------------------------------------------------------------
# Barometer
# ---------------------------------------------------------------------------------------------------

_isa_pressure = njit(cache=True)(pressure_from_altitude)        # the same ISA model (hil/isa.py), compiled
_isa_temperature = njit(cache=True)(temperature_from_altitude)


@njit(cache=True)
def _baro_kernel(pd, home_alt_m, drift, rw, e, d, noise_m, noise_pa, offset_pa, extra_h, lsb, out_p,
                 out_t):  # pragma: no cover (jit)
    has_h = extra_h.shape[0] > 0
    for k in range(pd.shape[0]):
        drift[0] += rw * d[k]
        h = home_alt_m - pd[k] + drift[0] + noise_m * e[k, 0]
        if has_h:
            h += extra_h[k]
        out_p[k] = _quantise_clip(_isa_pressure(h) + offset_pa + noise_pa * e[k, 1], lsb, 0.0)
        out_t[k] = _isa_temperature(h)


class BaroModel:
    """ISA static pressure at ``h = home_alt − p_d + drift + n_h (+ fault)``, plus offset and pressure noise."""

    def __init__(self, cfg: dict, seed: int, home_alt_m: float, faults=()):
        self.cfg = cfg = section_config("baro", cfg)
        self.period_us = _period_us(cfg["rate_hz"])
        self.home_alt_m = float(home_alt_m)
        self._rng_white = rng_stream(seed, "baro/white")
        self._rng_drift = rng_stream(seed, "baro/drift")
        self.offset_pa = float(rng_stream(seed, "baro/turn_on").standard_normal()) * cfg["offset_sigma_pa"]
        self.noise_m, self.noise_pa = cfg["noise_m"], cfg["noise_pa"]
        self.rw = cfg["drift_rw_m_rts"] * math.sqrt(self.period_us * 1e-6)
        self._drift = np.zeros(1)
        self._none = np.zeros(0)
        self.set_faults(faults)
        self._run(np.zeros(0), np.zeros((0, 2)), np.zeros(0), self._none, np.zeros(1))    # compile before t = 0

    @property
    def drift_m(self) -> float:
        return float(self._drift[0])

    def set_faults(self, faults) -> None:
        self._fault_add, self._fault_post = _faults.split(faults)
        self._last = None

    def _run(self, pd, e, d, extra_h, drift):
        n = pd.shape[0]
        p, temp = np.empty(n), np.empty(n)
        _baro_kernel(pd, self.home_alt_m, drift, self.rw, e, d, self.noise_m, self.noise_pa, self.offset_pa, extra_h,
                     self.cfg["lsb_pa"], p, temp)
        return p, temp

    def emit(self, tb: TruthBlock) -> tuple[np.ndarray, list[BaroSample]]:
        """The block's messages and the true sample time at which each leaves the sensor (int64 µs)."""
        sel = _sample_index(tb.t_us, self.period_us)
        n = sel.shape[0]
        if n == 0:
            return np.zeros(0, np.int64), []
        e = self._rng_white.standard_normal((n, 2))
        d = self._rng_drift.standard_normal(n)
        ts = tb.t_us[sel]
        extra_h = self._none
        if self._fault_add:
            add = _faults.additive(self._fault_add, ts, {"height": ()})
            if add is not None:
                extra_h = add["height"]
        p, temp = self._run(np.ascontiguousarray(tb.p_ned_m[sel, 2]), e, d, extra_h, self._drift)
        t_out = ts
        if self._fault_post:
            values = {"pressure": p, "temperature": temp}
            keep, t_out = _faults.apply_post(self._fault_post, ts, values, self._last)
            self._last = {"pressure": p[-1].copy(), "temperature": temp[-1].copy()}
            if keep is not None:
                ts, t_out, p, temp = ts[keep], t_out[keep], p[keep], temp[keep]
        return ts, [BaroSample(t, pp, tt) for t, pp, tt in zip(t_out.tolist(), p.tolist(), temp.tolist(), strict=True)]



# ---------------------------------------------------------------------------------------------------
# GNSS
# ---------------------------------------------------------------------------------------------------


class GnssModel:
    """Position = truth + Gauss-Markov error + white error; velocity = truth + white error.

    The position error is drawn in NED and converted to geodetic with pymap3d about the home, the
    same projection the firmware uses to convert back, vectorised over the fixes of a block.
    """

    def __init__(self, cfg: dict, seed: int, home: tuple[float, float, float], faults=()):
        self.cfg = cfg = section_config("gnss", cfg)
        self.period_us = _period_us(cfg["rate_hz"])
        self.latency_us = int(round(cfg["latency_ms"] * 1000))
        frac = cfg["gm_variance_fraction"]
        sh, sv = cfg["pos_sigma_h_m"], cfg["pos_sigma_v_m"]
        self.gm_sigma = np.array([sh, sh, sv]) * math.sqrt(frac)
        self.white_sigma = np.array([sh, sh, sv]) * math.sqrt(1.0 - frac)
        self.phi = math.exp(-self.period_us * 1e-6 / cfg["gm_tau_s"])
        self.vel_sigma = cfg["vel_sigma_mps"]
        self.sigma_h, self.sigma_v = sh, sv
        self.home = tuple(float(x) for x in home)
        self._x0 = pymap3d.geodetic2ecef(*self.home, _WGS84)        # the origin, once (see ned_to_geodetic)
        self._rng_gm = rng_stream(seed, "gnss/gm")
        self._rng_white = rng_stream(seed, "gnss/white")
        self._rng_vel = rng_stream(seed, "gnss/vel")
        self._rng_sats = rng_stream(seed, "gnss/sats")
        z = rng_stream(seed, "gnss/turn_on").standard_normal(4)
        self.gm = z[0:3] * self.gm_sigma                         # stationary start
        self.sats_phi = math.exp(-self.period_us * 1e-6 / cfg["num_sats_tau_s"])
        self.sats_state = float(z[3]) * cfg["num_sats_sigma"]
        self.set_faults(faults)

    def set_faults(self, faults) -> None:
        self._fault_add, self._fault_post = _faults.split(faults)
        self._last = None

    def ned_to_geodetic(self, p_ned_m: np.ndarray):
        """``pymap3d.ned2geodetic`` about the home, for (n, 3) positions, with the origin's ECEF precomputed.

        Exactly pymap3d's composition (ned2geodetic = ecef2geodetic ∘ (geodetic2ecef(origin) +
        enu2uvw)), so the bits equal ``pymap3d.ned2geodetic`` (tested); one call per block.
        """
        lat0, lon0, _ = self.home
        du, dv, dw = pymap3d.enu2uvw(p_ned_m[:, 1], p_ned_m[:, 0], -p_ned_m[:, 2], lat0, lon0)
        x0, y0, z0 = self._x0
        lat, lon, alt = pymap3d.ecef2geodetic(x0 + du, y0 + dv, z0 + dw, _WGS84)
        n = p_ned_m.shape[0]
        return tuple(np.asarray(a, dtype=float).reshape(n) for a in (lat, lon, alt))

    def emit(self, tb: TruthBlock) -> tuple[np.ndarray, list[GnssFix]]:
        """The block's messages and the true sample time at which each leaves the sensor (int64 µs)."""
        sel = _sample_index(tb.t_us, self.period_us)
        n = sel.shape[0]
        if n == 0:
            return np.zeros(0, np.int64), []
        e_gm = self._rng_gm.standard_normal((n, 3))
        e_w = self._rng_white.standard_normal((n, 3))
        e_v = self._rng_vel.standard_normal((n, 3))
        e_s = self._rng_sats.standard_normal(n)
        ts = tb.t_us[sel]
        drive = self.gm_sigma * math.sqrt(1.0 - self.phi * self.phi)
        gm = np.empty((n, 3))
        sats = np.empty(n)
        q_s = self.cfg["num_sats_sigma"] * math.sqrt(1.0 - self.sats_phi**2)
        for k in range(n):                      # a fix or two per block: sequential recursions
            self.gm = self.phi * self.gm + drive * e_gm[k]
            gm[k] = self.gm
            self.sats_state = self.sats_phi * self.sats_state + q_s * float(e_s[k])
            sats[k] = self.sats_state
        p = tb.p_ned_m[sel] + gm + self.white_sigma * e_w
        v = tb.v_ned_mps[sel] + self.vel_sigma * e_v
        if self._fault_add:
            add = _faults.additive(self._fault_add, ts, {"pos": (3,), "vel": (3,)})
            if add is not None:
                p = p + add.get("pos", 0.0)
                v = v + add.get("vel", 0.0)
        lat, lon, alt = self.ned_to_geodetic(p)
        num_sats = np.clip(np.rint(self.cfg["num_sats_mean"] + sats), 4, 64).astype(np.int64)
        fix_type = np.full(n, self.cfg["fix_type"], np.int64)
        h_acc, v_acc, s_acc = np.full(n, self.sigma_h), np.full(n, self.sigma_v), np.full(n, self.vel_sigma)
        t_out = ts
        if self._fault_post:
            values = {"lat": lat, "lon": lon, "alt": alt, "vel": v}
            meta = {"fix_type": fix_type, "num_sats": num_sats, "h_acc": h_acc, "v_acc": v_acc, "s_acc": s_acc}
            keep, t_out = _faults.apply_post(self._fault_post, ts, values, self._last, meta)
            self._last = {k: a[-1].copy() for k, a in values.items()}
            if keep is not None:
                ts, t_out, lat, lon, alt, v = ts[keep], t_out[keep], lat[keep], lon[keep], alt[keep], v[keep]
                fix_type, num_sats = fix_type[keep], num_sats[keep]
                h_acc, v_acc, s_acc = h_acc[keep], v_acc[keep], s_acc[keep]
        return ts, [GnssFix(*row) for row in zip(t_out.tolist(), lat.tolist(), lon.tolist(), alt.tolist(), v,
                                             fix_type.tolist(), num_sats.tolist(), h_acc.tolist(), v_acc.tolist(),
                                             s_acc.tolist(), strict=True)]



# ---------------------------------------------------------------------------------------------------
# Suite
# ---------------------------------------------------------------------------------------------------


@dataclass
class SensorSuite:
    imu: ImuModel
    mag: MagModel
    baro: BaroModel
    gnss: GnssModel
    faults: _faults.FaultSchedule | None = None

    @classmethod
    def from_profile(cls, profile: dict, seed: int, home: tuple[float, float, float], m_ned_gauss,
                     faults=None) -> SensorSuite:
        """Build the four models from a (validated or raw) profile.

        ``faults`` is a :class:`hil.faults.FaultSchedule` or the scenario's list of ``[[fault]]``
        tables (validated here with ``seed``); None means no faults.
        """
        name = profile.get("name", "?") if isinstance(profile, dict) else "?"
        profile = resolve_profile(profile, source=f"profile {name!r}")
        if faults is not None and not isinstance(faults, _faults.FaultSchedule):
            faults = _faults.FaultSchedule.from_config(faults, seed)
        fs = faults if faults is not None else _faults.FaultSchedule([])
        return cls(ImuModel(profile["imu"], seed, fs.for_sensor("imu")),
                   MagModel(profile["mag"], seed, m_ned_gauss, fs.for_sensor("mag")),
                   BaroModel(profile["baro"], seed, home[2], fs.for_sensor("baro")),
                   GnssModel(profile["gnss"], seed, home, fs.for_sensor("gnss")), fs)

    def models(self) -> dict:
        return {"imu": self.imu, "mag": self.mag, "baro": self.baro, "gnss": self.gnss}


def measure_cost(profile: dict, truth_blocks, seed: int = 1, home=(47.397742, 8.545594, 488.0),
                 m_ned_gauss=(0.2157, 0.0072, 0.4310)) -> dict:
    """Host time of each model and of all four over ``truth_blocks`` (fresh models), in µs per truth tick.

    For ``kfsitl bench sim``: run it beside JSBSim's bare ``run()`` in the same process and report
    the ratio (DESIGN §8); take the median of several calls on a shared machine.
    """
    import time

    ticks = sum(len(b) for b in truth_blocks)
    out = {}
    for which in ("imu", "mag", "baro", "gnss", "all"):
        suite = SensorSuite.from_profile(profile, seed, home, np.asarray(m_ned_gauss, dtype=float))
        models = list(suite.models().values()) if which == "all" else [getattr(suite, which)]
        t0 = time.perf_counter_ns()
        for b in truth_blocks:
            for m in models:
                m.emit(b)
        out[which] = (time.perf_counter_ns() - t0) / ticks / 1e3
    return out
