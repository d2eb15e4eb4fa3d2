"""Read a PX4 ULog into the sensor arrays the firmware consumes and the references it is scored against.

``read_log(path) -> LogData``. Times are integer µs of the log's own clock (``timestamp_sample`` where the
topic has it, else ``timestamp``); vectors are body FRD (sensors) or NED (references), quaternions
Hamilton [w, x, y, z] rotating body vectors into NED (as ``vehicle_attitude.q``).

Sources, first found wins (the facts are in ../shared/data/README.md):

* IMU: ``vehicle_imu`` delta angle / delta velocity over ``delta_*_dt`` (µs), what EKF2 consumes, when it is
  logged at the IMU rate (≥ ``MIN_IMU_RATE_HZ``; logs often record it at 2 Hz only), primary instance 0;
  else ``sensor_combined`` (``gyro_rad`` and ``accelerometer_m_s2`` are already the mean rate and specific
  force over the integration interval; ``*_integral_dt`` is in s in 2016 logs and in µs later, used only to
  check the interval).
* magnetometer: ``vehicle_magnetometer``, else ``sensor_mag`` (instance 0), else the mag inside
  ``sensor_combined`` (2016), where ``magnetometer_timestamp_relative`` = INT32_MAX means no new sample.
* baro: ``vehicle_air_data`` (pressure, else the ISA pressure of ``baro_alt_meter``), else ``sensor_baro``,
  else ``sensor_combined``'s baro (2016, same INT32_MAX rule).
* GNSS: the higher-rate of ``vehicle_gps_position`` and ``sensor_gps``, with both field-name sets (``lat``
  / ``lon`` 1e-7 deg and ``alt`` / ``alt_ellipsoid`` mm up to PX4 1.13; ``latitude_deg`` / ``longitude_deg``
  / ``altitude_ellipsoid_m`` from 1.15). ``timestamp`` is the reception time; the sample time is that minus
  the receiver delay, applied by the replay's ports (``EKF2_GPS_DELAY``, mapped in replay/params_map.py).
* references: ``vehicle_attitude_groundtruth`` (+ ``vehicle_local_position_groundtruth``) → "groundtruth";
  ``vehicle_attitude`` is "ekf2" unless ``SYS_MC_EST_GROUP`` says the attitude came from
  ``attitude_estimator_q`` (0 or 1) → "attitude_estimator_q"; ``vehicle_local_position`` is the onboard
  position (NED about its own ``ref_lat`` / ``ref_lon`` / ``ref_alt``).

Every problem is a ``LogError`` with one line naming it: a missing, empty, non-ULog, truncated or corrupt
file (replay/ulog_framing.py and pyulog's own corruption flag) or a log without IMU data. A missing
optional sensor is an empty array, noted in ``LogData.notes``.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .ulog_framing import UlogFormatError, check_framing

INT32_MAX = 2**31 - 1
MIN_IMU_RATE_HZ = 100.0
MIN_IMU_SAMPLES = 50
G0_MPS2 = 9.80665
# ISA troposphere (the inverse of firmware_sim.drivers.altitude_from_pressure)
_P0_PA, _T0_K, _LAPSE_KPM, _EXP = 101325.0, 288.15, 0.0065, 0.190263


class LogError(ValueError):
    """A log that cannot be replayed; ``str`` is one line."""


@dataclass
class Series:
    """Time-stamped samples: ``t_us`` (N,) int64 and named value columns, each (N,) or (N, k)."""

    t_us: np.ndarray
    cols: dict
    source: str = ""

    def __len__(self) -> int:
        return len(self.t_us)

    def rate_hz(self) -> float:
        if len(self.t_us) < 2:
            return 0.0
        return (len(self.t_us) - 1) / max((self.t_us[-1] - self.t_us[0]) * 1e-6, 1e-9)


@dataclass
class LogData:
    """What a replay needs from one log (see the module docstring for sources and units)."""

    path: str
    imu: Series                       # gyro_rps (N,3), accel_mps2 (N,3), dt_s (N,)
    mag: Series                       # m_gauss (N,3)
    baro: Series                      # pressure_pa, temperature_c
    gnss: Series                      # lat_deg, lon_deg, alt_m (ellipsoid), v_ned_mps (N,3), fix_type, ...
    attitude: dict                    # reference name → Series(q (N,4))
    position: dict                    # "groundtruth" / "onboard" → Series(p_ned_m, v_ned_mps, ref (lat,lon,alt))
    onboard_name: str                 # "ekf2" or "attitude_estimator_q": what produced vehicle_attitude
    params: dict                      # the log's initial parameters
    info: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    @property
    def has_fix(self) -> bool:
        return len(self.gnss) > 0 and bool(np.any(self.gnss.cols["fix_type"] >= 3))


def _quiet_ulog(path: Path):
    """pyulog's ULog, with its progress and warning prints kept off our one-line output."""
    from pyulog import ULog

    with contextlib.redirect_stdout(io.StringIO()):
        return ULog(str(path))


def _topic(ulog, name: str, instance: int = 0):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == instance:
            return d.data
    return None


def _t_sample(d) -> np.ndarray:
    """``timestamp_sample`` where the topic fills it (some SITL ground-truth topics log it as 0), else ``timestamp``."""
    t = np.asarray(d["timestamp"], np.int64)
    if "timestamp_sample" in d:
        ts = np.asarray(d["timestamp_sample"], np.int64)
        return np.where(ts > 0, ts, t)
    return t


def _vec(d, stem: str, n: int = 3) -> np.ndarray:
    return np.column_stack([np.asarray(d[f"{stem}[{i}]"], np.float64) for i in range(n)])


def _ordered(s: Series) -> Series:
    """Samples in strictly increasing time (a repeated or backward stamp is dropped, as a driver would)."""
    if len(s.t_us) == 0:
        return s
    keep = np.concatenate(([True], np.diff(s.t_us) > 0))
    if keep.all():
        return s
    return Series(s.t_us[keep], {k: v[keep] for k, v in s.cols.items()}, s.source)


def _empty(cols: dict, source: str = "") -> Series:
    return Series(np.zeros(0, np.int64), {k: np.zeros((0,) + shape) for k, shape in cols.items()}, source)


def _imu(ulog) -> Series:
    vi = _topic(ulog, "vehicle_imu")
    if vi is not None and len(vi["timestamp"]) >= MIN_IMU_SAMPLES:
        t = _t_sample(vi)
        if (len(t) - 1) / max((t[-1] - t[0]) * 1e-6, 1e-9) >= MIN_IMU_RATE_HZ:
            dta = np.asarray(vi["delta_angle_dt"], np.float64) * 1e-6
            dtv = np.asarray(vi["delta_velocity_dt"], np.float64) * 1e-6
            ok = (dta > 0) & (dtv > 0)
            return Series(t[ok], {"gyro_rps": _vec(vi, "delta_angle")[ok] / dta[ok, None],
                                  "accel_mps2": _vec(vi, "delta_velocity")[ok] / dtv[ok, None],
                                  "dt_s": dta[ok]}, "vehicle_imu")
    sc = _topic(ulog, "sensor_combined")
    if sc is None or len(sc["timestamp"]) == 0:
        raise LogError("no IMU data (neither vehicle_imu at the IMU rate nor sensor_combined)")
    dt = np.asarray(sc["gyro_integral_dt"], np.float64)
    # 2016 logs: float seconds; later: uint32 µs (a value above 1 cannot be seconds for an IMU sample)
    dt_s = dt if np.nanmedian(dt) < 1.0 else dt * 1e-6
    return Series(np.asarray(sc["timestamp"], np.int64),
                  {"gyro_rps": _vec(sc, "gyro_rad"), "accel_mps2": _vec(sc, "accelerometer_m_s2"), "dt_s": dt_s},
                  "sensor_combined")


def _relative(sc, stem: str):
    """Rows of sensor_combined carrying a new ``stem`` sample (2016): (mask, their sample times)."""
    rel = np.asarray(sc[f"{stem}_timestamp_relative"], np.int64)
    ok = rel != INT32_MAX
    return ok, np.asarray(sc["timestamp"], np.int64)[ok] + rel[ok]


def _mag(ulog) -> Series:
    vm = _topic(ulog, "vehicle_magnetometer")
    if vm is not None and len(vm["timestamp"]):
        return Series(_t_sample(vm), {"m_gauss": _vec(vm, "magnetometer_ga")}, "vehicle_magnetometer")
    sm = _topic(ulog, "sensor_mag")
    if sm is not None and len(sm["timestamp"]):
        m = np.column_stack([np.asarray(sm[a], np.float64) for a in "xyz"])
        return Series(_t_sample(sm), {"m_gauss": m}, "sensor_mag")
    sc = _topic(ulog, "sensor_combined")
    if sc is not None and "magnetometer_timestamp_relative" in sc:
        ok, t = _relative(sc, "magnetometer")
        m = _vec(sc, "magnetometer_ga")[ok]
        good = np.all(np.isfinite(m), axis=1) & (np.linalg.norm(m, axis=1) > 0)
        if good.any():
            return Series(t[good], {"m_gauss": m[good]}, "sensor_combined")
    return _empty({"m_gauss": (3,)})


def _pressure_from_alt(h_m: np.ndarray) -> np.ndarray:
    return _P0_PA * (1.0 - h_m * _LAPSE_KPM / _T0_K) ** (1.0 / _EXP)


def _baro(ulog) -> Series:
    ad = _topic(ulog, "vehicle_air_data")
    if ad is not None and len(ad["timestamp"]):
        p = (np.asarray(ad["baro_pressure_pa"], np.float64) if "baro_pressure_pa" in ad
             else _pressure_from_alt(np.asarray(ad["baro_alt_meter"], np.float64)))
        return Series(_t_sample(ad), {"pressure_pa": p, "temperature_c": np.asarray(ad["baro_temp_celcius"], float)},
                      "vehicle_air_data")
    sb = _topic(ulog, "sensor_baro")
    if sb is not None and len(sb["timestamp"]):
        return Series(_t_sample(sb), {"pressure_pa": np.asarray(sb["pressure"], np.float64),
                                      "temperature_c": np.asarray(sb["temperature"], np.float64)}, "sensor_baro")
    sc = _topic(ulog, "sensor_combined")
    if sc is not None and "baro_timestamp_relative" in sc:
        ok, t = _relative(sc, "baro")
        h = np.asarray(sc["baro_alt_meter"], np.float64)[ok]
        good = np.isfinite(h) & (h != 0.0)
        if good.any():
            return Series(t[good], {"pressure_pa": _pressure_from_alt(h[good]),
                                    "temperature_c": np.asarray(sc["baro_temp_celcius"], float)[ok][good]},
                          "sensor_combined")
    return _empty({"pressure_pa": (), "temperature_c": ()})


_GNSS_COLS = {"lat_deg": (), "lon_deg": (), "alt_m": (), "alt_msl_m": (), "v_ned_mps": (3,), "fix_type": (),
              "num_sats": (), "h_acc_m": (), "v_acc_m": (), "s_acc_mps": ()}


def _gnss_series(d, source: str) -> Series:
    if "latitude_deg" in d:                    # PX4 ≥ 1.15
        lat, lon = np.asarray(d["latitude_deg"], float), np.asarray(d["longitude_deg"], float)
        msl = np.asarray(d["altitude_msl_m"], float)
        alt = np.asarray(d["altitude_ellipsoid_m"], float) if "altitude_ellipsoid_m" in d else msl
    else:                                      # up to 1.13: 1e-7 deg, mm
        lat, lon = np.asarray(d["lat"], float) * 1e-7, np.asarray(d["lon"], float) * 1e-7
        msl = np.asarray(d["alt"], float) * 1e-3
        alt = np.asarray(d["alt_ellipsoid"], float) * 1e-3 if "alt_ellipsoid" in d else msl
    alt = np.where(alt != 0.0, alt, msl)       # alt_ellipsoid left 0 by some drivers (SITL PX4 1.8)
    v = np.column_stack([np.asarray(d[f"vel_{a}_m_s"], float) for a in "ned"])
    return Series(np.asarray(d["timestamp"], np.int64), {
        "lat_deg": lat, "lon_deg": lon, "alt_m": alt, "alt_msl_m": msl, "v_ned_mps": v,
        "fix_type": np.asarray(d["fix_type"], np.int64), "num_sats": np.asarray(d["satellites_used"], np.int64),
        "h_acc_m": np.asarray(d["eph"], float), "v_acc_m": np.asarray(d["epv"], float),
        "s_acc_mps": np.asarray(d["s_variance_m_s"], float)}, source)


def _gnss(ulog) -> Series:
    found = [_gnss_series(d, n) for n in ("vehicle_gps_position", "sensor_gps")
             if (d := _topic(ulog, n)) is not None and len(d["timestamp"])]
    if not found:
        return _empty(_GNSS_COLS)
    return max(found, key=lambda s: len(s))


def _attitude(ulog, name: str) -> Series | None:
    d = _topic(ulog, name)
    if d is None or len(d["timestamp"]) == 0:
        return None
    q = _vec(d, "q", 4)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Series(_t_sample(d), {"q": q}, name)


def _local_position(ulog, name: str) -> Series | None:
    d = _topic(ulog, name)
    if d is None or len(d["timestamp"]) == 0:
        return None
    p = np.column_stack([np.asarray(d[a], float) for a in "xyz"])
    v = np.column_stack([np.asarray(d[a], float) for a in ("vx", "vy", "vz")])
    ref = np.column_stack([np.asarray(d[a], float) for a in ("ref_lat", "ref_lon", "ref_alt")])
    ok = np.asarray(d["xy_valid"], bool) & np.asarray(d["z_valid"], bool) if "xy_valid" in d else np.ones(len(p), bool)
    return Series(_t_sample(d)[ok], {"p_ned_m": p[ok], "v_ned_mps": v[ok], "ref": ref[ok]}, name)


def _open(path: Path):
    if path.is_dir():
        raise LogError(f"{path}: is a directory, not a ULog file")
    if not path.is_file():
        raise LogError(f"{path}: no such file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise LogError(f"{path}: cannot read ({e.strerror})") from None
    try:
        check_framing(data, str(path))
    except UlogFormatError as e:
        raise LogError(str(e)) from None
    try:
        ulog = _quiet_ulog(path)
    except Exception as e:        # pyulog raises several types on a malformed file: all mean "unreadable"
        raise LogError(f"{path}: corrupt ULog ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
                       .replace(": )", ")")) from None
    if ulog.file_corruption:
        raise LogError(f"{path}: corrupt ULog (pyulog skipped damaged bytes to resynchronise)")
    return ulog


def read_log(path) -> LogData:
    """The log at ``path`` as a ``LogData`` (LogError with one line when it cannot be replayed)."""
    path = Path(path)
    ulog = _open(path)
    try:
        imu = _ordered(_imu(ulog))
    except LogError as e:
        raise LogError(f"{path}: {e}") from None
    except (KeyError, ValueError, TypeError) as e:
        raise LogError(f"{path}: unreadable IMU data ({type(e).__name__}: {e})") from None
    if len(imu) < MIN_IMU_SAMPLES:
        raise LogError(f"{path}: no IMU data ({len(imu)} samples)")
    notes = []
    mag, baro, gnss = (_ordered(f(ulog)) for f in (_mag, _baro, _gnss))
    if len(mag) == 0:
        notes.append("no magnetometer: yaw is not observable")
    if len(baro) == 0:
        notes.append("no barometer")
    params = dict(ulog.initial_parameters)
    est_group = params.get("SYS_MC_EST_GROUP")
    onboard = "attitude_estimator_q" if est_group in (0, 1) else "ekf2"
    attitude = {}
    if (gt := _attitude(ulog, "vehicle_attitude_groundtruth")) is not None:
        attitude["groundtruth"] = gt
    if (va := _attitude(ulog, "vehicle_attitude")) is not None:
        attitude[onboard] = va
    position = {}
    if (gp := _local_position(ulog, "vehicle_local_position_groundtruth")) is not None:
        position["groundtruth"] = gp
    if (lp := _local_position(ulog, "vehicle_local_position")) is not None:
        position["onboard"] = lp
    info = {k: v for k, v in ulog.msg_info_dict.items() if isinstance(v, str | int | float)}
    log = LogData(str(path), imu, mag, baro, gnss, attitude, position, onboard, params, info, notes)
    if not log.has_fix:
        notes.append("no GNSS fix: position not scored")
    return log
