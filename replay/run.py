"""One replay: a log's samples through ``firmware_sim.Firmware`` on its 1 kHz scheduler, scored against the log.

``replay(opts) -> ReplayResult``: read the log (replay/ulog_reader.py), map its parameters
(replay/params_map.py), build the two ports (replay/ports.py) and the firmware, tick it every 1 ms of log
time from the first tick of the window to the last IMU sample, keep a 10 ms row of the published estimate
and every fused measurement's innovation, then score it (replay/compare.py). The firmware's inputs that a
simulation harness takes from its simulator come from the log:

* home: the first 3-D GNSS fix (lat, lon, ellipsoid height); without a fix, (0, 0, 0) and the firmware's
  no-GNSS aiding (firmware_sim/no_gnss_aid.py) for the filters that need one;
* the world magnetic field (NED, gauss): the log's own magnetometer over the first ``MAG_REF_S`` seconds,
  levelled by the mean accelerometer (field strength and inclination), turned by the log's declination
  parameter (``EKF2_MAG_DECL``, else ``ATT_MAG_DECL``; deg). So yaw is magnetic heading plus the declination
  the onboard estimator used.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pymap3d

from firmware_sim.firmware import SNAP, Firmware, FirmwareConfig
from firmware_sim.tuning import DELAY_MARGIN_US, MIN_DELAY_US  # the horizon covers the GNSS delay as in a run

from .compare import nis_summary, on_rows, score
from .gnss_checks import gnss_use_mask
from .params_map import Mapped, map_params
from .ports import TICK_US, imu_port, sensor_port, time_origin_us
from .ulog_reader import LogData

ROW_US = 10_000
MAG_REF_S = 1.0


class ReplayInputError(ValueError):
    """Options that do not fit the log (e.g. a window past its end); ``str`` is one line."""


@dataclass
class ReplayOptions:
    filter: str = "eskf"
    dtype: str = "float64"
    ekf2_overrides: dict = field(default_factory=dict)     # --params: EKF2 names
    firmware_params: dict = field(default_factory=dict)    # --params: our EKF_* names
    from_s: float = 0.0
    to_s: float | None = None
    convergence_s: float = 5.0
    mavlink_out: str | None = None
    tlog_path: Path | None = None
    realtime: bool = False
    progress: object = None        # callable(done_s, total_s): log seconds replayed, at the start and every 1 s
    stop: object = None            # callable() -> bool, asked before every tick: True ends the replay there



@dataclass
class ReplayResult:
    t_us: np.ndarray                 # (N,) firmware time of the 10 ms rows
    est: dict                        # q (N,4), v, p (N,3), sig_e (N,3) rad, sig_p (N,3); NaN before alignment
    ref: dict                        # the reference on the rows (q, and p / v where it has them)
    ekf2: dict | None                # EKF2 on the rows when the reference is ground truth
    compare: dict
    fw_report: dict
    cpu_s: float
    log_s: float
    interrupted: bool = False        # ``stop`` ended it before the window's end (the rows cover what was replayed)
    innovations: object = None       # firmware_sim.innovation_log.InnovationLog: every fusion attempt


def declination_deg(params: dict) -> tuple[float, str]:
    for name in ("EKF2_MAG_DECL", "ATT_MAG_DECL"):
        if name in params:
            return float(params[name]), name
    return 0.0, "none (0)"


def mag_reference(log: LogData, decl_deg: float) -> tuple[float, float, float]:
    """World field (NED, gauss) from the first MAG_REF_S s of the log: strength and inclination from the
    mean mag levelled by the mean specific force; horizontal part turned by ``decl_deg``."""
    t0 = log.imu.t_us[0]
    a = log.imu.cols["accel_mps2"][log.imu.t_us < t0 + MAG_REF_S * 1e6].mean(axis=0)
    if len(log.mag) == 0:
        return (0.2, 0.0, 0.4)       # unused without a magnetometer
    sel = log.mag.t_us < log.mag.t_us[0] + MAG_REF_S * 1e6
    m = log.mag.cols["m_gauss"][sel].mean(axis=0)
    down = -a / np.linalg.norm(a)                  # body-frame down
    m_d = float(m @ down)
    m_h = float(np.linalg.norm(m - m_d * down))
    d = np.radians(decl_deg)
    return (m_h * np.cos(d), m_h * np.sin(d), m_d)


def firmware_config(log: LogData, mapped: Mapped, opts: ReplayOptions, home, m_ned) -> FirmwareConfig:
    from estimator.eskf.filter import EskfConfig  # the filter configuration type the firmware takes

    gates = {**EskfConfig().gates_sigma, **mapped.gates_sigma}
    ecfg = EskfConfig(mag_ned_gauss=tuple(m_ned), lever_arm_b_m=tuple(mapped.lever_arm_b_m),
                      mag_noise_gauss=mapped.mag_noise_gauss, baro_noise_m=mapped.baro_noise_m, gates_sigma=gates,
                      delay_us=max(MIN_DELAY_US, mapped.gnss_delay_us + DELAY_MARGIN_US),
                      sigma0_gyro_bias_rps=mapped.sigma0_gyro_bias_rps,
                      sigma0_accel_bias_mps2=mapped.sigma0_accel_bias_mps2, sigma0_tilt_rad=mapped.sigma0_tilt_rad)
    return FirmwareConfig(home=home, mag_ned_gauss=m_ned, filter=opts.filter, dtype=opts.dtype,
                          # the log's EKF2_GPS_DELAY is the receiver latency this vehicle declares (tuning.py)
                          sensor_profile={"gnss": {"latency_ms": mapped.gnss_delay_us / 1000.0}},
                          estimator=ecfg, mavlink_out=opts.mavlink_out,
                          tlog_path=opts.tlog_path, params=opts.firmware_params or None, realtime=opts.realtime,
                          no_gnss_aid=True, static_gyro_bias=True)


def home_of(log: LogData) -> tuple[float, float, float]:
    if not log.has_fix:
        return (0.0, 0.0, 0.0)
    g = log.gnss.cols
    k = int(np.flatnonzero(g["fix_type"] >= 3)[0])
    return (float(g["lat_deg"][k]), float(g["lon_deg"][k]), float(g["alt_m"][k]))


PROGRESS_US = 1_000_000


def _loop(fw: Firmware, t_first: int, t_last: int, pace: bool, stop, progress=None):
    """Tick every 1 ms; a 10 ms row of the snapshot; (the fusions are in the firmware's innovation log).

    ``stop()`` is asked before every tick: True ends the loop at that tick boundary. ``progress(done_s,
    total_s)`` (optional) is told the log seconds replayed before the first tick, then every
    ``PROGRESS_US`` of log time and at the end. Returns the rows, the time of the last
    tick run (``t_first - TICK_US`` if none) and whether ``stop`` ended the loop."""
    n_rows = (t_last - t_first) // ROW_US + 2
    t_rows = np.zeros(n_rows, np.int64)
    rows = np.full((n_rows, len(fw.snapshot())), np.nan)
    tick, snapshot = fw.tick, fw.snapshot
    i = 0
    total_s = (t_last - t_first) * 1e-6
    next_report = t_first if progress is not None else t_last + 1     # never, without a hook
    t_done = t_first - TICK_US
    fw.start(t_first)
    stopped = False
    for t in range(t_first, t_last + 1, TICK_US):
        if t >= next_report:
            progress((t - t_first) * 1e-6, total_s)
            next_report += PROGRESS_US
        if stop():
            stopped = True
            break
        tick(t)
        t_done = t
        if pace:
            fw.pace(t)
        if t % ROW_US == 0:
            t_rows[i] = t
            if fw.initialised:
                rows[i] = snapshot()
            i += 1
    if progress is not None and not stopped:
        progress(total_s, total_s)
    return t_rows[:i], rows[:i], t_done, stopped


def _ned_about(home, ref_geo: np.ndarray, p_ned: np.ndarray, undulation_m: float) -> np.ndarray:
    """Positions NED about their own per-row origin ``ref_geo`` (lat, lon, AMSL) → NED about ``home``."""
    lat, lon, alt = pymap3d.ned2geodetic(p_ned[:, 0], p_ned[:, 1], p_ned[:, 2],
                                         ref_geo[:, 0], ref_geo[:, 1], ref_geo[:, 2] + undulation_m)
    n, e, d = pymap3d.geodetic2ned(lat, lon, alt, *home)
    return np.column_stack([n, e, d])


def _undulation_m(log: LogData) -> float:
    """Ellipsoid − AMSL height of the first fix (PX4's local-position origins are AMSL, our home ellipsoid)."""
    g = log.gnss.cols
    ok = np.flatnonzero(g["fix_type"] >= 3)
    return float(g["alt_m"][ok[0]] - g["alt_msl_m"][ok[0]]) if len(ok) else 0.0


def references(log: LogData, t0_us: int, t_rows: np.ndarray, home) -> tuple[str, dict, dict | None]:
    """(reference name, reference on the rows, EKF2 on the rows when the reference is ground truth)."""
    def att(name):
        s = log.attitude[name]
        return on_rows(t_rows, s.t_us - t0_us, s.cols["q"], quaternion=True)

    def pos(name):
        s = log.position.get(name)
        if s is None or not log.has_fix:
            return {}
        p = _ned_about(home, s.cols["ref"], s.cols["p_ned_m"], _undulation_m(log))
        if not np.any(s.cols["ref"][:, 2]):     # origin altitude not logged (SITL ground truth): no vertical
            p[:, 2] = np.nan
        return {"p": on_rows(t_rows, s.t_us - t0_us, p, False),
                "v": on_rows(t_rows, s.t_us - t0_us, s.cols["v_ned_mps"], False)}

    if "groundtruth" in log.attitude:
        ref = {"q": att("groundtruth"), **pos("groundtruth")}
        ekf2 = {"q": att("ekf2"), **pos("onboard")} if "ekf2" in log.attitude else None
        return "groundtruth", ref, ekf2
    name = log.onboard_name
    if name not in log.attitude:
        return "none", {"q": np.full((len(t_rows), 4), np.nan)}, None
    extra = pos("onboard") if name == "ekf2" else {}
    return name, {"q": att(name), **extra}, None


def replay(log: LogData, opts: ReplayOptions) -> ReplayResult:
    mapped = map_params(log.params, opts.ekf2_overrides)
    decl, decl_src = declination_deg(log.params)
    home, m_ned = home_of(log), mag_reference(log, decl)
    t0 = time_origin_us(log)
    t_imu0 = int(log.imu.t_us[0] - t0)
    t_end_log = int(log.imu.t_us[-1] - t0)
    t_from = t_imu0 + int(round(opts.from_s * 1e6))
    t_to = t_end_log if opts.to_s is None else min(t_end_log, t_imu0 + int(round(opts.to_s * 1e6)))
    if t_to <= t_from:
        raise ReplayInputError(f"--from {opts.from_s:g} s is at or after the end of the replayed window "
                         f"({(t_to - t_imu0) * 1e-6:.1f} s of IMU data)")
    imu_rx = imu_port(log, t0, t_to)
    imu_rx.skip_before(t_from)
    gnss_use, gnss_rep = gnss_use_mask(log.gnss, log.params)
    sensor_rx = sensor_port(log, t0, t_to, mapped.gnss_delay_us, mapped.gnss_pos_floor_m, mapped.gnss_vel_floor_mps,
                            gnss_use)
    sensor_rx.skip_before(t_from)
    fw = Firmware(firmware_config(log, mapped, opts, home, m_ned), imu_rx, sensor_rx)
    t_first = (t_from // TICK_US + 1) * TICK_US
    c0 = time.process_time()
    t_rows, rows, t_done, interrupted = _loop(fw, t_first, t_to + TICK_US, opts.realtime,
                                               opts.stop or (lambda: False), opts.progress)
    cpu_s = time.process_time() - c0
    fw.close()
    innov = fw.est.innovations.fused_by_kind()
    fw_rep = fw.report()
    est = {"q": rows[:, SNAP["q"]], "v": rows[:, SNAP["v"]], "p": rows[:, SNAP["p"]],
           "sig_e": rows[:, SNAP["sig_e"]], "sig_p": rows[:, SNAP["sig_p"]]}
    ref_name, ref, ekf2 = references(log, t0, t_rows, home)
    scored_est = {"q": est["q"]}
    if log.has_fix and gnss_rep["used"] and not fw.est.attitude_only:
        scored_est.update(p=est["p"], v=est["v"])
    t_start = t_imu0 + int(round(opts.convergence_s * 1e6))
    cmp = {"log": Path(log.path).name, "filter": opts.filter, "dtype": opts.dtype, "reference": ref_name,
           **score(t_rows, scored_est, ref, t_start),
           "imu_rate_hz": log.imu.rate_hz(), "imu_source": log.imu.source,
           "window_s": [round((t_start - t_imu0) * 1e-6, 6),
                        round(((t_rows[-1] if len(t_rows) else t_first) - t_imu0) * 1e-6, 6)]}
    if ekf2 is not None:
        cmp["ekf2_vs_reference"] = score(t_rows, ekf2, ref, t_start)
    if fw.filter.layout.has("gyro_bias"):
        cmp["gyro_bias_rps"] = [float(v) for v in fw.filter.block("gyro_bias")]
    cmp["sensors"] = nis_summary(innov, fw_rep["fusion"])
    cmp["sources"] = {"imu": log.imu.source, "mag": log.mag.source or None, "baro": log.baro.source or None,
                      "gnss": log.gnss.source or None}
    cmp["notes"] = list(log.notes)
    cmp["gnss_checks"] = gnss_rep
    if log.has_fix and not gnss_rep["used"]:
        cmp["notes"].append("no GNSS fix passed EKF2's quality checks: position not scored")
    cmp["static_gyro_bias"] = fw.est.static_gyro_bias.report()
    cmp["no_gnss_aid"] = aid = fw.est.no_gnss_aid.report()
    if aid["pseudo_measurements"] and not fw.est.attitude_only:
        cmp["notes"].append("fake position: the gnss_pos figures include the constant-position pseudo-measurement")
    cmp["inputs"] = {"home": list(home), "mag_ned_gauss": list(m_ned), "mag_reference_from":
                     f"the log's first {MAG_REF_S:g} s of magnetometer and accelerometer, declination {decl_src}",
                     "declination_deg": decl, "time_origin_us": t0,
                     "params": mapped.origin, "unmapped_params": mapped.unmapped}
    log_s = (t_rows[-1] - t_rows[0]) * 1e-6 if len(t_rows) > 1 else 0.0
    cmp["speed"] = {"cpu_s": cpu_s, "log_s": log_s, "x_log_time": log_s / cpu_s if cpu_s > 0 else None}
    # log time (s from the first IMU sample) the firmware was ticked to, and the window's end
    cmp["interrupted"] = interrupted
    cmp["sim_time_reached_s"] = round((t_done - t_imu0) * 1e-6, 6)
    cmp["sim_time_requested_s"] = round((t_to - t_imu0) * 1e-6, 6)
    return ReplayResult(t_rows, est, ref, ekf2, cmp, fw_rep, cpu_s, log_s, interrupted, fw.est.innovations)
