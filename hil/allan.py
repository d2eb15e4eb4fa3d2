"""Allan-deviation characterisation of the IMU model on a static truth (no JSBSim).

The IMU model runs alone on a level, motionless truth (rate 0, specific force ``[0, 0, −g]``)
built here in chunks, through the same ``ImuModel.process_arrays`` path a run uses (only the
message objects are skipped). The overlapping Allan deviation comes from ``allantools``.

Read-outs (IEEE Std 952 conventions):

- noise density N: the white-noise line ``σ(τ) = N/√τ`` fitted (least squares in log space, slope
  fixed at −½) over short averaging times, ``τ ∈ [20, 200]`` samples, where white noise dominates;
  N is that line at τ = 1 s. Computed on the first 200 s of the record (≥ 1000 intervals per τ).
- bias instability B = σ_min / 0.664, the minimum taken over ``0.2 s ≤ τ ≤ T/20`` (T the record
  length, so each point still averages ≥ 20 disjoint intervals: beyond that the estimate scatters
  by ±25 % and its minimum is biased low, measured over 8 seeds). This long-τ curve is computed on
  the record pre-averaged to 10 Hz: averaging over 0.1 s leaves the Allan deviation at τ ≥ 0.2 s
  unchanged in expectation and makes ``oadev`` on a 2-hour 1 kHz record take a second, not minutes.

Units: gyro N in °/s/√Hz and B in °/h; accelerometer N in µg/√Hz and B in µg — the profile's units.
"""

from __future__ import annotations

import math

import numpy as np

from .sensors import DEG, FLICKER_ADEV, G0, ImuModel, section_config
from .truth import G_N_MPS2, TruthBlock

WHITE_FIT_SAMPLES = (20, 200)
WHITE_FIT_RECORD_S = 200.0
LONG_TAU_RATE_HZ = 10.0


def static_truth(t_us: np.ndarray) -> TruthBlock:
    """A level, motionless truth at the given sample times (home position, zero velocity)."""
    n = t_us.shape[0]
    q = np.zeros((n, 4))
    q[:, 0] = 1.0
    z = np.zeros((n, 3))
    return TruthBlock(t_us=t_us, q_nb=q, v_ned_mps=z, p_ned_m=z, omega_b_rps=z,
                      f_b_mps2=np.broadcast_to(-G_N_MPS2, (n, 3)).copy(), lat_deg=np.zeros(n), lon_deg=np.zeros(n),
                      alt_m=np.zeros(n))


def simulate_static_imu(imu_cfg: dict, seed: int, duration_s: float, chunk: int = 200_000, progress=None):
    """Run the IMU model for ``duration_s`` on a static truth sampled at the IMU's own period.

    Returns ``(rate_hz, gyro_b_rps (m, 3), accel_b_mps2 (m, 3))``. The truth grid equals the IMU
    period, so each truth row is one IMU sample (the model's interval mean is then the row itself).
    ``progress(done_s, total_s)`` (optional) is told the simulated seconds before the first chunk and after each.
    """
    model = ImuModel(imu_cfg, seed)
    period = model.period_us
    m = int(round(duration_s * 1e6 / period))
    gyro = np.empty((m, 3))
    accel = np.empty((m, 3))
    truth = static_truth(np.zeros(min(chunk, m), np.int64))
    k = 0
    if progress is not None:
        progress(0.0, m * period * 1e-6)
    while k < m:
        n = min(chunk, m - k)
        tb = truth if n == truth.t_us.shape[0] else static_truth(np.zeros(n, np.int64))
        tb.t_us = (np.arange(k + 1, k + n + 1, dtype=np.int64)) * period
        a = model.process_arrays(tb)
        gyro[k:k + n] = a.gyro_b_rps
        accel[k:k + n] = a.accel_b_mps2
        k += n
        if progress is not None:
            progress(k * period * 1e-6, m * period * 1e-6)
    return 1e6 / period, gyro, accel


MIN_INTERVALS = 20


def default_taus(rate_hz: float, n: int, per_decade: int = 12) -> np.ndarray:
    """Log-spaced averaging times from 2 samples to T/20, rounded to whole samples (deduplicated)."""
    t_max = n / rate_hz / MIN_INTERVALS
    m = np.unique(np.round(np.logspace(math.log10(2.0), math.log10(t_max * rate_hz),
                                       int(per_decade * math.log10(t_max * rate_hz / 2.0)) + 1)))
    return m / rate_hz


def allan_deviation(x: np.ndarray, rate_hz: float, taus=None):
    """Overlapping Allan deviation of a rate signal (``allantools.oadev``, data_type="freq")."""
    import allantools  # optional dependency (dev extra): only the Allan tools need it

    taus = default_taus(rate_hz, x.shape[0]) if taus is None else np.asarray(taus, dtype=float)
    t, ad, _, _ = allantools.oadev(np.asarray(x, dtype=float), rate=rate_hz, data_type="freq", taus=taus)
    return np.asarray(t), np.asarray(ad)


def noise_density(taus: np.ndarray, adev: np.ndarray, rate_hz: float) -> float:
    """N from the −½-slope line through the short-τ points (white-noise region), at τ = 1 s."""
    lo, hi = WHITE_FIT_SAMPLES[0] / rate_hz, WHITE_FIT_SAMPLES[1] / rate_hz
    sel = (taus >= lo) & (taus <= hi)
    return float(np.exp(np.mean(np.log(adev[sel]) + 0.5 * np.log(taus[sel]))))


def bias_instability(taus: np.ndarray, adev: np.ndarray) -> tuple[float, float]:
    """(B = σ_min / 0.664, τ at the minimum)."""
    i = int(np.argmin(adev))
    return float(adev[i] / FLICKER_ADEV), float(taus[i])


def analyse(x: np.ndarray, rate_hz: float) -> dict:
    """N (white-noise line at 1 s) and B (σ_min / 0.664) of one axis, in the signal's units."""
    n_short = min(x.shape[0], int(WHITE_FIT_RECORD_S * rate_hz))
    lo, hi = WHITE_FIT_SAMPLES
    taus_w = np.unique(np.round(np.logspace(math.log10(lo), math.log10(hi), 9))) / rate_hz
    t_w, ad_w = allan_deviation(x[:n_short], rate_hz, taus_w)
    d = max(1, int(round(rate_hz / LONG_TAU_RATE_HZ)))
    xa = x[: x.shape[0] // d * d].reshape(-1, d).mean(axis=1)
    taus, ad = allan_deviation(xa, rate_hz / d)
    b, tau_min = bias_instability(taus, ad)
    return {"N": noise_density(t_w, ad_w, rate_hz), "B": b, "tau_min_s": tau_min, "taus_s": taus, "adev": ad}


def characterise(imu_cfg: dict, seed: int = 1, duration_s: float = 7200.0, axes=range(3), progress=None) -> dict:
    """Allan read-outs of every requested axis against the profile's figures.

    Returns ``{"gyro": [...], "accel": [...]}``, each entry a dict with the measured and profile
    N and B (profile units) and the τ of the minimum. ``progress``: see :func:`simulate_static_imu`.
    """
    cfg = section_config("imu", imu_cfg)
    rate, gyro, accel = simulate_static_imu(cfg, seed, duration_s, progress=progress)
    out = {}
    for name, data, n_scale, b_scale, n_prof, b_prof in (
            ("gyro", gyro, 1.0 / DEG, 3600.0 / DEG, cfg["gyro_noise_dps_rthz"], cfg["gyro_bias_instability_dph"]),
            ("accel", accel, 1e6 / G0, 1e6 / G0, cfg["accel_noise_ug_rthz"], cfg["accel_bias_instability_ug"])):
        rows = []
        for a in axes:
            r = analyse(np.ascontiguousarray(data[:, a]), rate)
            rows.append({"axis": int(a), "N": r["N"] * n_scale, "N_profile": n_prof, "B": r["B"] * b_scale,
                         "B_profile": b_prof, "tau_min_s": r["tau_min_s"], "sigma_min": float(r["adev"].min()),
                         "taus_s": r["taus_s"], "adev": r["adev"]})
        out[name] = rows
    return out


# ---- a recorded stretch (kfsitl allan FILE): N, B and K from one fit of the whole curve ----

#: K is reported when the +½ (rate-random-walk) term is at least this share of the fitted σ² at the longest τ
K_RESOLVED_SHARE = 1.0 / 3.0


def noise_terms(taus: np.ndarray, adev: np.ndarray, record_s: float) -> dict:
    """White noise N, flat floor and rate random walk K from σ²(τ) = N²/τ + C + K²τ/3 (IEEE Std 952).

    A non-negative weighted least-squares fit of the Allan variance (``scipy.optimize.nnls``), each τ weighted
    by the inverse of its relative uncertainty (≈ √(τ/T) for the overlapping estimator: about T/τ independent
    intervals), so that every decade of τ counts. N is the −½ line at τ = 1 s (√(N²)), K the +½ line at
    τ = 3 s (σ(3 s) of that term alone). Units: the signal's (e.g. rad/s/√Hz and rad/s/√s for a rate in rad/s).
    ``K`` is None when the +½ term is under ``K_RESOLVED_SHARE`` of σ² at the longest τ: the curve does not
    rise there (a stretch too short to see the random walk), and the fit's K would be noise.
    """
    from scipy.optimize import nnls

    var = adev ** 2
    a = np.column_stack([1.0 / taus, np.ones_like(taus), taus / 3.0])
    w = 1.0 / (var * np.sqrt(taus / record_s))
    (n2, c, k2), _ = nnls(a * w[:, None], var * w)
    t_end = float(taus[-1])
    fitted_end = n2 / t_end + c + k2 * t_end / 3.0
    k_ok = fitted_end > 0.0 and k2 * t_end / 3.0 >= K_RESOLVED_SHARE * fitted_end
    return {"N": float(np.sqrt(n2)), "floor": float(np.sqrt(c)), "K": float(np.sqrt(k2)) if k_ok else None,
            "K_fit": float(np.sqrt(k2))}


def analyse_record(x: np.ndarray, rate_hz: float) -> dict:
    """N, B and K of one axis of a recorded static stretch, in the signal's units; the curve too.

    The overlapping Allan deviation at every τ from 2 samples to T/20 (``default_taus``, full rate: a real
    stretch is minutes, not hours); N and K from :func:`noise_terms`; B = σ_min / 0.664 over the same τ.
    ``B_at_longest_tau``: the minimum is the longest τ read, so the true B is no larger (the curve still falls).
    """
    taus, ad = allan_deviation(x, rate_hz)
    terms = noise_terms(taus, ad, x.shape[0] / rate_hz)
    b, tau_min = bias_instability(taus, ad)
    return {**terms, "B": b, "tau_min_s": tau_min, "B_at_longest_tau": bool(tau_min >= taus[-1]),
            "taus_s": taus, "adev": ad}
