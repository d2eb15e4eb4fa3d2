"""One SITL run, the thin harness: plant → sensors → links → ``Firmware`` ticks; truth kept aside.

``run(cfg)`` builds the rig (``_build``: plant, sensor suite, link mapping, and the firmware
(firmware_sim/firmware.py) on the links' receive ports), runs the loop (``_loop``), records the
10 ms rows and the NEES logs (hil/recorder.py) and assembles the ``RunResult`` (``_result``).

The harness owns the simulation clock (integer µs, 1 kHz ticks). The plant runs ahead in
blocks of ``BLOCK`` ticks: it is open loop (JSBSim's own autopilot flies it; nothing from the
firmware feeds back), so stepping it in blocks changes no result and lets truth conversion and
sensor noise be vectorised. By default it runs in its own process on the second core
(hil/plant_worker.py, ``--plant``), a block ahead, with bit-identical truth. Each sensor
message is sent on its link at the time the sensor emits it; the firmware's scheduler then
runs its tasks in a fixed order every tick:

    drivers (mag, baro, GNSS) → estimator (IMU sample → filter) → telemetry (50 Hz / 1 Hz)

Every 10 ms the truth and the published (current-time) estimate are recorded at the same t_us. With
an external simulator (``hil_tcp``) that sends HIL_STATE_QUATERNION the truth rows are its ground truth
instead (hil/external_truth.py; ``truth_source``), and the plant's NEES logs are dropped.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pygeomag import GeoMag

from firmware_sim.firmware import Firmware, FirmwareConfig
from firmware_sim.innovation_log import INNOVATIONS_FILE
from firmware_sim.tuning import TuningError, check_table
from links.hil_mapping import MAPPINGS, build_links, channel_from_table
from links.mavlink_out import MAV_TYPE_FIXED_WING, MAV_TYPE_QUADROTOR

from .error_truth import ErrorTruthLog
from .external_truth import ExternalTruth
from .plant_worker import open_plant, resolve_mode
from .recorder import LOG_PERIOD_US, Recorder
from .scenario import ScenarioError
from .sensor_stream import VERSION as SENSOR_STREAM_VERSION
from .sensor_stream import SensorStream, StreamRecorder
from .sensors import SensorSuite, load_profile, rng_stream

BLOCK = 1000           # plant ticks per block
TICK_US = 1000
# the airframe each vehicle announces (HEARTBEAT type; the firmware's land detector takes its preset from it)
VEHICLE_MAV_TYPE = {"c172x": MAV_TYPE_FIXED_WING, "F450": MAV_TYPE_QUADROTOR, "static": MAV_TYPE_FIXED_WING}
WMM_YEAR = 2026.5      # fixed epoch: the world-model field must not depend on the host's date


@dataclass
class RunConfig:
    scenario: dict
    filter: str = "eskf"
    dtype: str = "float64"
    seed: int = 1
    duration_s: float | None = None
    out_dir: Path | None = None
    realtime: bool = False
    mavlink_out: str | None = "udpout:127.0.0.1:14550"
    quiet: bool = False
    progress: object = None       # callable(done_s, total_s): simulated seconds, at the start and after each block
    target_scale: float = 1.0     # emulated target: host time × K is charged against budgets and frames
    budgets: object = None        # firmware_sim.budgets.Budgets (None: the defaults)
    gnss_latency_ms: float | None = None   # override the profile's receiver latency (same noise streams)
    gnss_fuse_at_arrival: bool = False     # ablation: restamp fixes at reception, as if they were current
    consistency: bool = True      # log the horizon state + P at 10 Hz and the sensor-error truth (for NEES)
    smooth: bool = False          # keep the estimator's input log for a post-flight RTS replay (tools/smooth.py)
    params: dict | None = None             # {MAVLink param name: value} applied at start (--params FILE)
    mavlink_key: bytes | None = None       # 32-byte MAVLink 2 signing key (--mavlink-key FILE)
    links: str | None = None               # link mapping, one of MAPPINGS (None: the scenario's [links] mapping)
    px4_sim: str | None = None             # hil_tcp: simulator TCP server HOST:PORT (None: 127.0.0.1:4560)
    zenoh_listen: list | None = None       # zenoh state out: endpoints to listen on; with zenoh_connect
    zenoh_connect: list | None = None      # also None, no zenoh session at all
    zenoh_vehicle: str = "sitl1"           # key expressions kfsitl/<vehicle>/...
    zenoh_fallback: bool = False           # listen endpoint in use: fall back to a free port (CLI default)
    plant: str = "auto"                    # plant in a worker process | inline | auto (process with ≥ 2 CPUs)
    stop: object = None                    # callable() -> bool, asked before every tick: True ends the run there
    record_sensors: Path | None = None     # write what reached the firmware's ports here (hil/sensor_stream.py)
    sensors: object = None                 # hil.sensor_stream.SensorStream: replay it instead of plant + links
    firmware_overrides: dict | None = None  # extra [firmware] keys on top of the scenario's (origin "override")
    innovation_log: bool = True            # keep every fusion attempt (innovations.csv); False: for its cost bench
    observe: object = None                 # callable(fw, tick) after each block's ticks: read-only (tools/soak.py)


@dataclass
class RunResult:
    config: RunConfig
    duration_s: float
    t_us: np.ndarray
    truth: dict
    estimate: dict
    valid: np.ndarray             # estimate row is published (filter aligned)
    timing_us: dict
    startup_s: float
    loop_wall_s: float
    counters: dict = field(default_factory=dict)
    links: dict = field(default_factory=dict)
    fusion: dict = field(default_factory=dict)
    telemetry: dict = field(default_factory=dict)
    numeric: dict = field(default_factory=dict)
    health: dict = field(default_factory=dict)
    latency_ms: dict = field(default_factory=dict)    # per stage: p50, p99, max, count
    frame: dict = field(default_factory=dict)         # CPU load per frame, frame overruns
    layers_s: dict = field(default_factory=dict)      # host seconds per layer of the loop
    loop_cpu_s: float = 0.0                           # process CPU time of the loop (robust on a shared host)
    plant: dict = field(default_factory=dict)         # mode, worker_step_s (the worker's own host time)
    raw: dict = field(default_factory=dict)           # task_ns {task: int64 ns}, latency_us {stage: int64 µs}
    truth_source: str = "plant"                       # "simulator": truth rows from an external simulator
    nees_note: str | None = None                      # why there is no NEES (simulator truth)
    source: dict = field(default_factory=lambda: {"kind": "plant"})   # or the replayed sensor stream's description
    firmware_params: dict = field(default_factory=dict)   # {name: {value, unit, origin}} in effect (tuning.py)
    stopped_early: bool = False                       # cfg.stop ended the run before its duration (duration_s: reached)


def world_field_ned_gauss(lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
    """WMM field at a location (NED, gauss). Sensors and firmware both use this world model."""
    r = GeoMag().calculate(glat=lat_deg, glon=lon_deg, alt=alt_m / 1000.0, time=WMM_YEAR)
    return np.array([r.x, r.y, r.z]) * 1e-5


def _build_links(cfg: RunConfig, sc: dict, profile: dict):
    """The link mapping of this run: ``cfg.links``, else the scenario's ``[links] mapping``, else default."""
    table = sc.get("links") or {}
    imu = table.get("imu") or {}       # the default mapping's IMU wire: latency and read jitter (µs)
    mapping = cfg.links or table.get("mapping", "default")
    if mapping not in MAPPINGS:
        raise ScenarioError(f"unknown link mapping {mapping!r} (known: {', '.join(MAPPINGS)})")
    try:
        channel = channel_from_table(table.get("hil"))
        can_channel = channel_from_table(table.get("can"), "links.can")
    except ValueError as e:
        raise ScenarioError(f"{sc.get('_path', sc['name'])}: {e}") from None
    return build_links(mapping, lambda name: rng_stream(cfg.seed, name), hil_channel=channel, can_channel=can_channel,
                       gnss_speed_acc_mps=float(profile["gnss"]["vel_sigma_mps"]),
                       zenoh_vehicle=cfg.zenoh_vehicle, px4_sim=cfg.px4_sim,
                       imu_latency_us=int(imu.get("latency_us", 0)), imu_jitter_us=int(imu.get("jitter_us", 0)))


@dataclass
class _Rig:
    """What one run is built of: the plant (and its block plan), the sensors, the links and the firmware."""

    plant: object
    plant_mode: str
    blocks: list
    sensors: SensorSuite | None
    lk: object
    fw: Firmware
    inputs: dict                 # the firmware's inputs derived by the harness (see _firmware)
    srec: StreamRecorder | None = None    # --record-sensors
    stream: SensorStream | None = None    # --sensors: the replayed stream (no plant, sensors, links)


def _build(cfg: RunConfig, home: tuple, n_ticks: int) -> _Rig:
    sc = cfg.scenario
    # ---- plant and sensors (hil side) ----
    # c172x, F450 or static, by the scenario's vehicle; a worker process loads and trims it while
    # the firmware below compiles its kernels
    if cfg.record_sensors is not None and (cfg.links or (sc.get("links") or {}).get("mapping")) == "hil_tcp":
        raise ScenarioError("--record-sensors: the hil_tcp mapping's truth is the external simulator's; "
                            "record the default, hil or zenoh mapping")
    blocks = [BLOCK] * (n_ticks // BLOCK) + ([n_ticks % BLOCK] if n_ticks % BLOCK else [])
    try:
        plant_mode = resolve_mode(cfg.plant)
    except ValueError as e:
        raise ScenarioError(str(e)) from None
    # what is opened here (the plant worker, zenoh sessions, a TCP connection) is closed again if a later
    # step fails: an open zenoh session would keep the process alive after the error
    with ExitStack() as undo:
        plant = open_plant(sc, TICK_US, cfg.seed, blocks, plant_mode)
        undo.callback(plant.close)
        rig = _build_after_plant(cfg, sc, home, plant, plant_mode, blocks, undo)
        undo.pop_all()                  # built: the run owns them now and closes them in _result
    return rig


def _build_after_plant(cfg: RunConfig, sc: dict, home: tuple, plant, plant_mode: str, blocks: list,
                       undo: ExitStack) -> _Rig:
    profile = load_profile(sc["sensor_profile"])
    if cfg.gnss_latency_ms is not None:
        profile = {**profile, "gnss": {**profile["gnss"], "latency_ms": float(cfg.gnss_latency_ms)}}
    m_ned = world_field_ned_gauss(*home)
    try:
        sensors = SensorSuite.from_profile(profile, cfg.seed, home, m_ned, faults=sc.get("fault") or None)
    except ValueError as e:
        raise ScenarioError(f"{sc.get('_path', sc['name'])}: {e}") from None

    # ---- links: the mapping says which transport carries which sensor (links/hil_mapping.py):
    # default = IMU on a direct (SPI-like) wire, mag, baro and GNSS on one DroneCAN bus; hil = all over MAVLink
    lk = _build_links(cfg, sc, profile)
    undo.callback(lk.close)

    # ---- firmware: knows the links' receive ports, never the plant ----
    inputs = {"home": list(home), "mag_ned_gauss": [float(x) for x in m_ned], "sensor_profile": profile,
              "sensor_nominal_latency_us": int(lk.sensor_nominal_latency_us),
              "mav_type": VEHICLE_MAV_TYPE[sc["vehicle"]]}
    srec = StreamRecorder(lk.imu_rx, lk.sensor_rx, sensors) if cfg.record_sensors is not None else None
    imu_rx, sensor_rx = (srec.imu_rx, srec.sensor_rx) if srec is not None else (lk.imu_rx, lk.sensor_rx)
    fw = _firmware(cfg, inputs, imu_rx, sensor_rx)
    return _Rig(plant, plant_mode, blocks, sensors, lk, fw, inputs, srec)


def _firmware(cfg: RunConfig, inputs: dict, imu_rx, sensor_rx) -> Firmware:
    """The firmware on two receive ports; ``inputs``: what the harness derived for it (home, world field, the
    vehicle's declared parts, the links' nominal latency, MAV_TYPE), recorded in a sensor stream."""
    return Firmware(FirmwareConfig(
        home=tuple(inputs["home"]), filter=cfg.filter, dtype=cfg.dtype, mag_ned_gauss=tuple(inputs["mag_ned_gauss"]),
        sensor_profile=inputs["sensor_profile"], tuning_layers=_tuning_layers(cfg),
        mavlink_out=cfg.mavlink_out, tlog_path=Path(cfg.out_dir) / "telemetry.tlog" if cfg.out_dir else None,
        mavlink_key=cfg.mavlink_key, params=cfg.params, zenoh_listen=cfg.zenoh_listen,
        zenoh_connect=cfg.zenoh_connect, zenoh_vehicle=cfg.zenoh_vehicle, zenoh_fallback=cfg.zenoh_fallback,
        realtime=cfg.realtime, target_scale=cfg.target_scale, budgets=cfg.budgets,
        gnss_fuse_at_arrival=cfg.gnss_fuse_at_arrival, sensor_nominal_latency_us=inputs["sensor_nominal_latency_us"],
        mav_type=inputs["mav_type"], innovation_log=cfg.innovation_log),
        imu_rx, sensor_rx)


def _tuning_layers(cfg: RunConfig) -> tuple:
    """The [firmware] overrides of the run, in order: the scenario's table, then ``firmware_overrides``."""
    layers = (("scenario", cfg.scenario.get("firmware") or {}), ("override", cfg.firmware_overrides or {}))
    for origin, table in layers:
        try:
            check_table(table, cfg.scenario.get("_path", cfg.scenario["name"]) if origin == "scenario"
                        else "firmware_overrides")
        except TuningError as e:
            raise ScenarioError(str(e)) from None
    return tuple((origin, dict(table)) for origin, table in layers if table)


def _progress_hook(cfg: RunConfig, n_ticks: int):
    """(``cfg.progress`` or a no-op, the run's simulated seconds); the hook is told 0 s before the first block."""
    total_s = n_ticks * TICK_US / 1e6
    if cfg.progress is None:
        return (lambda done_s, total_s: None), total_s
    cfg.progress(0.0, total_s)
    return cfg.progress, total_s


def _loop(cfg: RunConfig, rig: _Rig, rec: Recorder, n_ticks: int) -> dict:
    """Plant block → sensors → links → firmware ticks (and the 10 ms rows); host time per layer.

    ``cfg.stop`` is asked before every tick: True ends the run at that tick boundary (the rest of the
    plant's block, simulated ahead, is dropped); ``ticks`` is the number of ticks run.
    """
    plant, sensors, lk, fw = rig.plant, rig.sensors, rig.lk, rig.fw
    imu_link, can = lk.imu_tx, lk.sensor_tx
    gnss_latency_us = sensors.gnss.latency_us
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    fw.start(TICK_US)
    tick = 0
    clock = time.perf_counter_ns
    layer_ns = {"plant": 0, "sensors": 0, "link_send": 0}
    pace = fw.pace if cfg.realtime else None
    imu_send_block = imu_link.send_block       # every IMU link takes a block (links/ports.py SharedLink)
    tick_fn = fw.tick
    record = rec.row
    stop = cfg.stop or (lambda: False)
    progress, total_s = _progress_hook(cfg, n_ticks)
    srec = rig.srec
    observe = cfg.observe
    while tick < n_ticks:              # stop() is asked before each tick, below
        c0 = clock()
        tb = plant.step_block(min(BLOCK, n_ticks - tick))
        c1 = clock()
        # each message leaves its sensor at the true sample time (a timestamp-jump fault only
        # corrupts the stamp it carries); GNSS messages leave after the receiver's latency
        imu_emit_us, imu_msgs = sensors.imu.emit(tb)
        out_msgs = [(*model.emit(tb), extra_us)
                    for model, extra_us in ((sensors.mag, 0), (sensors.baro, 0), (sensors.gnss, gnss_latency_us))]
        c2 = clock()
        imu_send_block(imu_emit_us.tolist(), imu_msgs)
        for emit_us, msgs, extra_us in out_msgs:
            for t, s in zip(emit_us.tolist(), msgs, strict=True):
                can.send(t + extra_us, s)
        lk.flush(int(tb.t_us[-1]))      # links that encode in send-time order do it now (HIL)
        rec.after_block(tb)
        layer_ns["plant"] += c1 - c0
        layer_ns["sensors"] += c2 - c1
        layer_ns["link_send"] += clock() - c2
        tb_t = tb.t_us
        done = len(tb_t)                # ticks of this block run: fewer when stop() ends the run mid-block
        if pace is None:                # lockstep: the 1 kHz loop without the pacing test
            for k, t_us in enumerate(tb_t.tolist()):
                if stop():
                    done = k
                    break
                tick_fn(t_us)
                if t_us % LOG_PERIOD_US == 0:
                    record(t_us, tb, k)
        else:
            for k, t_us in enumerate(tb_t.tolist()):
                if stop():
                    done = k
                    break
                pace(t_us)
                tick_fn(t_us)
                if t_us % LOG_PERIOD_US == 0:
                    record(t_us, tb, k)
        if srec is not None:
            srec.after_block(tb)       # the block's receives are in: drain them into the stream's columns
        tick += done
        if done < len(tb_t):
            break
        if observe is not None:
            observe(fw, tick)
        progress(tick * TICK_US / 1e6, total_s)
    return {"wall_s": time.perf_counter() - wall0, "cpu_s": time.process_time() - cpu0, "layer_ns": layer_ns,
            "ticks": tick}


def run(cfg: RunConfig) -> RunResult:
    t_start = time.perf_counter()
    sc = cfg.scenario
    duration_s = float(cfg.duration_s if cfg.duration_s is not None else sc["duration_s"])
    n_ticks = int(round(duration_s * 1e6 / TICK_US))
    home = (sc["home"]["lat_deg"], sc["home"]["lon_deg"], sc["home"]["alt_m"])
    if cfg.sensors is not None:
        rig = _build_replay(cfg, n_ticks)
        ext_truth, error_truth = None, rig.stream.error_truth()
    else:
        rig = _build(cfg, home, n_ticks)
        ext_truth, error_truth = ExternalTruth.for_links(rig.lk, home, n_ticks * TICK_US // LOG_PERIOD_US), \
            ErrorTruthLog(rig.sensors)
    rec = Recorder(n_ticks, TICK_US, rig.fw, ext_truth, error_truth, consistency=cfg.consistency,
                   smooth=cfg.smooth)
    if rig.plant is not None:
        rig.plant.wait_started()          # the worker's model load and trim belong to start-up
    startup_s = time.perf_counter() - t_start
    loop = _loop(cfg, rig, rec, n_ticks) if rig.stream is None else _replay_loop(cfg, rig, rec, n_ticks)
    if loop["ticks"] < n_ticks:        # stopped early: the result covers what was simulated
        duration_s = loop["ticks"] * TICK_US / 1e6
    res = _result(cfg, rig, rec, loop, duration_s, startup_s)
    res.stopped_early = loop["ticks"] < n_ticks
    if rig.srec is not None:
        rig.srec.write(Path(cfg.record_sensors), {
            "scenario": sc, "seed": cfg.seed, "links_mapping": rig.lk.mapping, "duration_s": duration_s,
            "tick_us": TICK_US, "recorded_filter": cfg.filter, "firmware": rig.inputs, "links": res.links})
    return res


def _build_replay(cfg: RunConfig, n_ticks: int) -> _Rig:
    """The rig of a replay: the firmware on the stream's replay ports; no plant, no sensors, no links."""
    stream = cfg.sensors
    if n_ticks != stream.n_ticks:
        raise ScenarioError(f"--duration {n_ticks * TICK_US / 1e6:g} s: the sensor stream lasts "
                            f"{stream.duration_s:g} s")
    if cfg.gnss_latency_ms is not None:
        raise ScenarioError("gnss_latency_ms changes the GNSS receiver: a recorded stream cannot take it")
    imu_rx, sensor_rx = stream.ports()
    fw = _firmware(cfg, stream.firmware, imu_rx, sensor_rx)
    return _Rig(None, "replay", [], None, None, fw, stream.firmware, None, stream)


def _replay_loop(cfg: RunConfig, rig: _Rig, rec: Recorder, n_ticks: int) -> dict:
    """Firmware ticks on the recorded stream (and the 10 ms rows from its truth), block by block like ``_loop``."""
    stream, fw = rig.stream, rig.fw
    wall0, cpu0 = time.perf_counter(), time.process_time()
    fw.start(TICK_US)
    pace = fw.pace if cfg.realtime else None
    tick_fn, record = fw.tick, rec.row
    stop = cfg.stop or (lambda: False)
    progress, total_s = _progress_hook(cfg, n_ticks)
    tick = 0
    while tick < n_ticks:              # stop() is asked before each tick, below
        tb = stream.truth_block(tick, min(BLOCK, n_ticks - tick))
        done = tb.t_us.size
        for k, t_us in enumerate(tb.t_us.tolist()):
            if stop():
                done = k
                break
            if pace is not None:
                pace(t_us)
            tick_fn(t_us)
            if t_us % LOG_PERIOD_US == 0:
                record(t_us, tb, k)
        tick += done
        if done < tb.t_us.size:
            break
        progress(tick * TICK_US / 1e6, total_s)
    return {"wall_s": time.perf_counter() - wall0, "cpu_s": time.process_time() - cpu0, "layer_ns": {},
            "ticks": tick}


def _result(cfg: RunConfig, rig: _Rig, rec: Recorder, loop: dict, duration_s: float, startup_s: float) -> RunResult:
    """Close the plant, the firmware and the links, and assemble the run's result."""
    plant, fw, lk = rig.plant, rig.fw, rig.lk
    worker_step_s = 0.0
    if plant is not None:
        plant.close()
        worker_step_s = plant.step_ns * 1e-9     # an in-process plant's stepping is in the loop's layers: 0
    loop_cpu_s = loop["cpu_s"] + worker_step_s     # the worker's core counts too: CPU cost, not waiting
    fw.close()
    if cfg.out_dir:
        fw.write_params(Path(cfg.out_dir) / "params.txt")
        fw.write_innovations(Path(cfg.out_dir) / INNOVATIONS_FILE)
    # where the loop's host time went: the firmware's tasks from the scheduler's own timing (the
    # receive side of the links runs inside the drivers/estimator tasks), the rest is the logging
    # and loop overhead
    layers_s = {k: v * 1e-9 for k, v in loop["layer_ns"].items()}
    layers_s.update(fw.layers_s())
    layers_s["logging_and_loop"] = max(0.0, loop["wall_s"] - sum(layers_s.values()))
    rows = rec.finish()
    fwr = fw.report()
    if lk is not None:
        links = lk.report()
        lk.close()                      # zenoh sensor sessions, the simulator's TCP connection (idempotent)
    else:                               # a replay: the recording run's link report (how the stream was delivered)
        links = dict(rig.stream.links)
    if fwr["zenoh"] is not None:
        links["zenoh"] = fwr["zenoh"]
    raw = fwr["raw"]
    return RunResult(cfg, duration_s, rows["t_us"], rows["truth"], rows["estimate"], rows["valid"],
                     fwr["timing_us"], startup_s, loop["wall_s"], counters=fwr["counters"], links=links,
                     fusion=fwr["fusion"], telemetry=fwr["telemetry"], numeric=fwr["numeric"], health=fwr["health"],
                     latency_ms=fwr["latency_ms"], frame=fwr["frame"], layers_s=layers_s, loop_cpu_s=loop_cpu_s,
                     plant={"mode": rig.plant_mode,
                            "worker_step_s": worker_step_s if rig.plant_mode == "process" else None},
                     raw={"task_ns": raw["task_ns"], "latency_us": raw["latency_us"],
                          "delivered_t_us": raw["delivered_t_us"], "fused_t_us": raw["fused_t_us"],
                          "state_log": rows["state_log"], "error_truth": rows["error_truth"],
                          "input_log": rows["input_log"], "filter_cfg": raw["filter_cfg"],
                          "filter_prm": raw["filter_prm"]},
                     truth_source=rows["truth_source"], nees_note=rows["nees_note"], source=_source(rig),
                     firmware_params=fwr["firmware_params"])


def _source(rig: _Rig) -> dict:
    """Where the firmware's sensor messages came from (report.json ``source``)."""
    if rig.stream is None:
        return {"kind": "plant", "record_sensors": rig.srec is not None}
    st = rig.stream
    return {"kind": "sensor_stream", "file": str(st.path), "format_version": SENSOR_STREAM_VERSION,
            "recorded_filter": st.recorded_filter, "links_mapping": st.links_mapping}
