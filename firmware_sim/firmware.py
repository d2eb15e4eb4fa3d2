"""The firmware as one object: drivers → estimator task → telemetry, on a deterministic 1 kHz scheduler.

``Firmware(cfg, imu_rx, sensor_rx)`` is what would run on the flight controller. Its inputs are two link
receive ports (``receive(t_us) -> list`` of ``links.messages`` records, plus ``last_arrival_us`` in the same
order): the IMU port, polled by the estimator task, and the port of the other sensors (mag, baro, GNSS),
polled by the driver task. Its outputs are MAVLink telemetry (``links.mavlink_out.MavlinkOut``, with the
ground-station handler ``Gcs`` answering on the same socket) and, optionally, the state over zenoh
(``links.zenoh_link.StateOut``). It knows nothing of the plant or the truth: a test builds it and ticks it
from hand-made messages (tests/test_firmware.py).

Scheduler task table (fixed order; every task runs at the tick it is due, see firmware_sim/scheduler.py):

    drivers      1 kHz  mag, baro, GNSS from the sensor port → the estimator task's queues
    estimator    1 kHz  IMU samples from the IMU port → the filter (delayed horizon + output predictor)
    telemetry    1 kHz  the MAVLink stream table (50 Hz ATTITUDE, 1 Hz HEARTBEAT, ...)
    housekeeping 1 Hz   numeric health of the filter
    health       10 Hz  sensor health flags (SYS_STATUS, EKF_STATUS_REPORT)
    zenoh        50 Hz  state out (only with a zenoh session)
    gcs          50 Hz  ground-station output: queued PARAM_VALUEs, STATUSTEXT of health transitions
    gcs_in       50 Hz  inbound ground-station messages (params, commands, missions, FTP), offset 10 ms,
                        bounded per poll (a flood's excess is dropped, counted; tests/test_gcs_flood.py)

The harness drives it: ``start(t0_us)``, then ``tick(t_us)`` (the scheduler's own bound method, no extra
call per tick) at every 1 ms; ``pace(t_us)`` in real time. It reads the published state by ``snapshot()``
(a list laid out by ``SNAP``, re-exported here) when ``initialised``; after the loop ``close()`` and
``report()`` (the fusion / counters / telemetry / health / latency / numeric / timing sections), and
``write_innovations(path)``: every fusion attempt (firmware_sim/innovation_log.py).

The 1 kHz path is kept lean: task bodies are methods, but what they call per tick is bound once here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimator.core.snapshot import SNAP, SNAP_LEN
from estimator.core.status import MEAS_KINDS
from estimator.eskf.filter import EskfConfig
from links.mavlink_in import MavlinkIn
from links.mavlink_out import MAV_TYPE_FIXED_WING, MavlinkOut
from links.zenoh_link import STATE_RATE_HZ, StateOut

from .drivers import Driver, SensorDriver, restamp
from .estimator_task import EstimatorTask
from .gcs import Gcs
from .health import Health
from .input_log import InputLog
from .latency import FusionWatch, LatencyProbe
from .mav_params import ParamTable, specs_for, write_param_file
from .no_gnss_aid import ConstantPositionAid
from .scheduler import Scheduler
from .state_log import StateLog
from .static_align import StaticGyroBias
from .telemetry import TelemetryTask
from .tuning import Tuning, resolve

__all__ = ["SNAP", "SNAP_LEN", "Firmware", "FirmwareConfig"]

TICK_US = 1000
GCS_IN_OFFSET_US = 10_000
STATE_LOG_FILTERS = ("eskf", "eskf15", "iekf", "ukf", "ckf", "ukfm")   # filters with an x, P for NEES (StateLog)
INPUT_LOG_FILTERS = ("eskf", "eskf15")                   # filters the RTS replay (tools/smooth.py) can replay


def task_names(zenoh: bool) -> list[str]:
    """The scheduler's tasks of a firmware with or without zenoh state out, in ``_build_tasks``' order (a
    budget file is checked against them before a run starts)."""
    return ["drivers", "estimator", "telemetry", "housekeeping", "health", *(["zenoh"] if zenoh else []), "gcs",
            "gcs_in"]


@dataclass
class FirmwareConfig:
    """What the firmware is told: filter, numeric type, home, tuning inputs, outputs and their settings.

    ``home`` is (lat°, lon°, alt m above the ellipsoid), the NED origin. ``mag_ned_gauss`` is the world
    magnetic field at home (NED, gauss). ``sensor_profile`` is the vehicle's hardware declaration (a
    sensor-profile dict, hil/profiles format: the declared parts' datasheet figures; None: no parts
    declared, firmware defaults), ``tuning_layers`` the ``[firmware]`` overrides as ``(origin, table)``
    pairs applied in order (firmware_sim/tuning.py; ``params`` come after them). ``estimator``
    replaces the whole estimator configuration (a test's; then the tuning sets only the GNSS figures).
    """

    home: tuple[float, float, float]
    mag_ned_gauss: tuple[float, float, float]
    filter: str = "eskf"
    dtype: str = "float64"
    sensor_profile: dict | None = None
    tuning_layers: tuple = ()
    estimator: EskfConfig | None = None
    mavlink_out: str | None = None          # URL (None: no socket; the tlog is still written)
    tlog_path: Path | None = None
    mavlink_key: bytes | None = None        # 32-byte MAVLink 2 signing key
    params: dict | None = None              # {MAVLink param name: value} applied at start
    zenoh_listen: list | None = None        # state out: endpoints; with zenoh_connect also None, no session
    zenoh_connect: list | None = None
    zenoh_vehicle: str = "sitl1"
    zenoh_fallback: bool = False
    realtime: bool = False
    target_scale: float = 1.0
    budgets: object = None                  # firmware_sim.budgets.Budgets (None: the defaults)
    gnss_fuse_at_arrival: bool = False      # ablation: fixes taken as current at reception
    sensor_nominal_latency_us: int = 0      # stamps messages without a sample time: reception − this
    mav_type: int = MAV_TYPE_FIXED_WING     # the airframe's MAV_TYPE (HEARTBEAT, land-detector preset)
    no_gnss_aid: bool = False               # no GNSS: align from accel + mag, constant-position aid (no_gnss_aid.py)
    static_gyro_bias: bool = False          # a stationary start's mean gyro as the gyro-bias prior (static_align.py)
    innovation_log: bool = True             # keep every fusion attempt (innovation_log.py); False: measure its cost

    def tuning(self) -> Tuning:
        """The parameters in effect at start, with their origins (before ``params``)."""
        return resolve(self.sensor_profile, self.tuning_layers, float(self.home[2]),
                       float(np.linalg.norm(self.mag_ned_gauss)))

    def estimator_config(self, tuning: Tuning | None = None) -> EskfConfig:
        if self.estimator is not None:
            return self.estimator
        return (tuning or self.tuning()).eskf_config(self.mag_ned_gauss)


class Firmware:
    def __init__(self, cfg: FirmwareConfig, imu_rx, sensor_rx):
        self.cfg = cfg
        self.home = home = tuple(cfg.home)
        self.tuning = tuning = cfg.tuning()
        self.est = est = EstimatorTask(cfg.filter, np.dtype(cfg.dtype), cfg.estimator_config(tuning),
                                       gnss_gm_fraction=tuning.values["gnss_gm_fraction"],
                                       no_gnss_aid=ConstantPositionAid() if cfg.no_gnss_aid else None,
                                       static_gyro_bias=StaticGyroBias() if cfg.static_gyro_bias else None,
                                       innovation_log=cfg.innovation_log)
        self._gnss_delay_ms = tuning.values["gnss_delay_ms"]
        self._fix_offset_us = tuning.fix_offset_us()     # 0 unless the GNSS delay is mistuned
        est.warmup()
        self.imu_drv = Driver(imu_rx)      # IMU samples carry their sample time on every link
        self.mav = mav = MavlinkOut(cfg.mavlink_out, cfg.tlog_path, signing_key=cfg.mavlink_key,
                                     mav_type=cfg.mav_type)
        self.health = health = Health()
        self.tele = tele = TelemetryTask(est, mav, health, home)
        # ground-station side: parameters over the live tunables array, inbound on the telemetry socket
        self.params = ParamTable(est.filter.prm, specs_for(cfg.filter), self._live_tunables())
        if cfg.params:
            self.params.apply(cfg.params)
        self.gcs = Gcs(mav, MavlinkIn(mav), tele, self.params, health)
        self.sched = sched = Scheduler(TICK_US, realtime=cfg.realtime, target_scale=cfg.target_scale)
        self.probe = probe = LatencyProbe()
        self.watch = watch = FusionWatch(est.filter.status, MEAS_KINDS, probe)
        # MagneticFieldStrength2 and StaticPressure carry no timestamp: stamp them at reception minus
        # the link's nominal latency, as ArduPilot does (the residual timing error is simulated too)
        self.sensor_drv = SensorDriver(
            sensor_rx, home, on_mag=est.on_mag, on_baro=est.on_baro, on_gnss=self._on_gnss, on_fix=tele.on_gnss_fix,
            delivered=probe.delivered, now=sched.emulated_now_us,
            fix_time=self._filter_time_us if cfg.gnss_fuse_at_arrival else None,
            nominal_latency_us=cfg.sensor_nominal_latency_us)
        self._sensor_service = self.sensor_drv.service
        self.filter = est.filter
        self.snapshot = est.snapshot
        self.tick = sched.tick              # the harness calls the scheduler directly: no call added per tick
        self.pace = sched.pace
        # bound once: the 1 kHz task bodies read these instead of walking attribute chains
        self._now = sched.emulated_now_us
        self._imu_rx = imu_rx
        self._imu_receive = imu_rx.receive
        self._imu_path = (*(a.append for a in probe.delivery_arrays("imu")), probe.samples["imu_to_fused"].append,
                          est.on_imu, est, sched)
        self._after_estimator = watch.after_estimator
        self._tele_tick = tele.tick
        self.state_out = None
        self._build_tasks()

    def _build_tasks(self) -> None:
        cfg, sched = self.cfg, self.sched
        sched.add("drivers", 1000, self._sensor_service)     # drivers_task's body, without the wrapper call
        sched.add("estimator", 1000, self.estimator_task)
        sched.add("telemetry", 1000, self.telemetry_task)
        sched.add("housekeeping", 1, self.est.housekeeping)   # HEARTBEAT is in the telemetry stream table
        sched.add("health", 10, self.health_task)
        if cfg.zenoh_listen or cfg.zenoh_connect:
            self.state_out = StateOut.open(cfg.zenoh_listen, cfg.zenoh_connect, cfg.zenoh_vehicle,
                                           cfg.zenoh_fallback)
            self._publish_state = self.state_out.pub.publish
            sched.add("zenoh", STATE_RATE_HZ, self.state_out_task)
        sched.add("gcs", 50, self.gcs.poll_outbound)
        # inbound on the ticks 10 ms apart: a 50 Hz slot at offset 10 ms never meets the 10 Hz / 1 Hz tasks
        sched.add("gcs_in", 50, self.gcs.poll_inbound, offset_us=GCS_IN_OFFSET_US)
        assert sched.task_names == task_names(self.state_out is not None)
        if cfg.budgets is not None:
            cfg.budgets.check_task_names(sched.task_names)
        budgets_us = cfg.budgets.tasks_us if cfg.budgets is not None else {}
        for task in sched.tasks:
            task.budget_us = budgets_us.get(task.name, task.budget_us)

    # ---------------------------------------------------------------- tuning
    def _live_tunables(self) -> dict:
        """The firmware's own MAVLink tunables (mav_params.FIRMWARE_SPECS): slot -> (get, set)."""
        est = self.est
        return {"gnss_delay_ms": (lambda: self._gnss_delay_ms, self._set_gnss_delay_ms),
                "mag_noise_gauss": (lambda: est.mag_noise_gauss, est.set_mag_noise),
                "baro_noise_m": (lambda: est.baro_noise_m, est.set_baro_noise)}

    def _set_gnss_delay_ms(self, ms: float) -> None:
        """A new GNSS delay shifts the fixes' stamps from now on (the horizon keeps its start size)."""
        self._gnss_delay_ms = ms
        self._fix_offset_us = self.tuning.fix_offset_us(ms)

    def _on_gnss(self, g) -> None:
        """A fix to the estimator at its assumed sample time: the stamp + declared latency − GNSS delay."""
        off = self._fix_offset_us
        self.est.on_gnss(g if not off else dataclasses.replace(g, t_us=g.t_us + off))

    def firmware_params(self) -> dict:
        """report.json ``firmware_params``: every parameter in effect, its unit and origin (tuning.py)."""
        return self.tuning.report(self.params.values(), self.params.origins)

    # ---------------------------------------------------------------- tasks
    def drivers_task(self, t_us: int) -> None:
        """One driver for the bus carrying mag, baro and GNSS: it stamps, converts and dispatches by type."""
        self._sensor_service(t_us)

    def _filter_time_us(self) -> int:
        """The ablation's stamp for a fix taken as current: the filter's newest IMU time."""
        return max(self.est.t_imu_us, 0)

    def estimator_task(self, t_us: int) -> None:
        """The IMU driver drains its FIFO; each sample goes to the filter with its own sample time.

        This runs for every sample, so ``imu_drv.poll``, ``LatencyProbe.delivered("imu", ...)`` and the
        scheduler's emulated clock (``emulated_now_us``) are inlined: the same stamps and probe values with
        about half the interpreter work.
        """
        msgs = self._imu_receive(t_us)
        if not msgs:
            return
        imu_sent, imu_to_link, imu_to_driver, imu_fused, on_imu, est, sched = self._imu_path
        clock, t_frame, f0, k = sched.clock, sched.frame_t_us, sched.frame_start_ns, sched.target_scale
        t_drv = t_frame + k * (clock() - f0) * 1e-3
        for s, t_arr in zip(msgs, self._imu_rx.last_arrival_us, strict=True):
            if s.stamped:
                t = s.t_us
                imu_to_link(t_arr - t)
            else:                             # the IMU driver's stamp: reception time (Driver.poll)
                s = restamp(s, t_us)
                t = t_us
            imu_sent(t)
            imu_to_driver(int(t_drv - t))
            n_fusions = est.fusions
            on_imu(s)
            t_now = t_frame + k * (clock() - f0) * 1e-3
            imu_fused(int(t_now - t))
            if est.fusions != n_fusions:      # only then can a fusion counter have moved
                self._after_estimator(t_now)

    def telemetry_task(self, t_us: int) -> None:
        tele = self.tele
        if t_us < tele.next_due_us():         # no stream due: the stream table's own first test, one call less
            return
        n = tele.n_attitude
        self._tele_tick(t_us)      # the stream table (1 ms resolution for MAV_CMD_SET_MESSAGE_INTERVAL)
        if tele.n_attitude != n:
            self.watch.after_attitude(self._now(), self.est.t_imu_us)

    def health_task(self, t_us: int) -> None:
        self.health.evaluate(self.est.t_imu_us, self.est)

    def state_out_task(self, t_us: int) -> None:
        """50 Hz zenoh state publication: an output only (nothing it does feeds back into the run)."""
        est = self.est
        if not est.aligned:
            return
        s = est.snapshot()
        p = s[SNAP["p"]]
        flags = 1 | (2 if p[0] == p[0] else 0)      # position valid: not NaN
        self._publish_state(est.t_imu_us, flags, s[SNAP["q"]], s[SNAP["v"]], p, s[SNAP["sig_e"]], s[SNAP["sig_p"]],
                            self.home)

    # ---------------------------------------------------------------- harness interface
    def start(self, t0_us: int) -> None:
        """Anchor the scheduler (real-time pacing) at sim time ``t0_us``."""
        self.sched.start(t0_us)

    @property
    def initialised(self) -> bool:
        """The filter runs: ``snapshot()`` is the published estimate (before: all NaN)."""
        return self.filter.initialised

    @property
    def task_names(self) -> list[str]:
        return self.sched.task_names

    def open_state_log(self, n_max: int) -> StateLog | None:
        """The 10 Hz horizon state + P log for NEES (None for a filter without one)."""
        return StateLog(self.est, n_max) if self.cfg.filter in STATE_LOG_FILTERS else None

    def open_input_log(self) -> InputLog | None:
        """The estimator's input log for the post-flight RTS replay (None for a filter it cannot replay)."""
        if self.cfg.filter not in INPUT_LOG_FILTERS:
            return None
        self.est.input_log = InputLog()
        return self.est.input_log

    def write_params(self, path: Path) -> None:
        """params.txt: the final values, live edits included."""
        write_param_file(path, self.params.values())

    def record_bytes(self) -> int:
        """Bytes held by the per-event records kept for the report: the scheduler's task and frame timings and the
        latency probe's samples (one int64 per task run, frame and latency event). They grow with the flight by
        design (the report's percentiles are exact); a soak subtracts them from the resident-memory growth."""
        sched, probe = self.sched, self.probe
        arrays = [sched.frame_ns, *(a for t in sched.tasks for a in (t.durations_ns, t.starts_ns)),
                  *probe.samples.values(), *probe.delivered_t_us.values(), *probe.fused_t_us.values()]
        return sum(len(a) * a.itemsize for a in arrays)

    def close(self) -> None:
        """Close the telemetry socket, the tlog and the zenoh session (call once, after the loop); the
        innovation log takes the last fusion attempts."""
        self.est.drain_attempts()
        self.mav.close()
        if self.state_out is not None:
            self.state_out.close()

    def write_innovations(self, path: Path) -> int | None:
        """innovations.csv: every fusion attempt of the run (after ``close()``); None when the log is off."""
        log = self.est.innovations
        return None if log is None else log.write_csv(path)

    def fusion_report(self) -> dict:
        fusion = {}
        for i, kind in enumerate(MEAS_KINDS):
            rec = self.filter.status[i]
            if rec["n_fused"] or rec["n_rejected"]:
                fusion[kind] = {"fused": int(rec["n_fused"]), "rejected": int(rec["n_rejected"]),
                                "nonfinite": int(rec["n_nonfinite"]),
                                "nis_mean": float(rec["nis_sum"] / rec["n_fused"]) if rec["n_fused"] else None,
                                "iter_mean": float(rec["iter_sum"] / rec["n_fused"]) if rec["n_fused"] else None}
        return fusion

    def layers_s(self) -> dict:
        """Host seconds per firmware task and the scheduler's own overhead (from the scheduler's timing)."""
        sched = self.sched
        out = {f"firmware/{task.name}": sum(task.durations_ns) * 1e-9 for task in sched.tasks}
        out["scheduler_overhead"] = max(0.0, sum(sched.frame_ns) * 1e-9 - sum(out.values()))
        return out

    def report(self) -> dict:
        """The firmware's sections of the run's result (after ``close()``)."""
        f, sched, probe, mav, tele, gcs = self.filter, self.sched, self.probe, self.mav, self.tele, self.gcs
        return {
            "timing_us": sched.timing_report(),
            "counters": {**f.counters(), "imu_rejected_by_task": self.est.n_imu_rejected,
                         "gnss_no_fix_by_driver": self.sensor_drv.n_no_fix,
                         **{f"{k}_future_by_task": n for k, n in self.est.n_meas_future.items()},
                         "accel_clipped_by_task": self.est.n_accel_clipped,
                         "gyro_clipped_by_task": self.est.n_gyro_clipped},
            "fusion": self.fusion_report(),
            "telemetry": {**mav.stats, "signing": mav.signing, "inbound": dict(gcs.inp.stats),
                          "gcs": gcs.report(), "streams_sent": dict(tele.sent), "rates_hz": tele.rates_hz(),
                          "params": self.params.values()},
            "numeric": dict(self.est.numeric),
            "firmware_params": self.firmware_params(),
            "health": self.health.report(),
            "latency_ms": probe.report_ms(),
            "frame": sched.frame_report(),
            "zenoh": self.state_out.report() if self.state_out is not None else None,
            "raw": {"task_ns": {t.name: np.frombuffer(t.durations_ns, np.int64) for t in sched.tasks},
                    "latency_us": {k: np.frombuffer(a, np.int64) for k, a in probe.samples.items()},
                    "delivered_t_us": {k: np.frombuffer(a, np.int64) for k, a in probe.delivered_t_us.items()},
                    "fused_t_us": {k: np.frombuffer(a, np.int64) for k, a in probe.fused_t_us.items()},
                    "filter_cfg": f.cfg, "filter_prm": np.array(f.prm, np.float64)},
        }
