"""The scenario format as data: every key the validators accept, with its unit, default and meaning.

Types and ranges are not repeated here. They are read from the validators' own tables:
``hil.scenario.SCHEMA`` / ``INITIAL_RANGES`` / ``MANOEUVRE_KEYS`` / ``VEHICLES`` for the scenario keys,
``links.channel.ChannelConfig`` for the defaults of ``[links.hil]``, ``hil.faults.KIND_SPECS`` /
``VALUE_KEYS`` for the ``[[fault]]`` tables, ``hil.sensors.load_profile`` for the sensor profiles' figures.
This module adds only what a validator does not need: the unit, the default a run uses when the key is
left out, and one line of meaning. ``tests/test_docs_scenarios.py`` checks that these notes and the
validators name exactly the same keys, and feeds every documented key and range to the validators.

Consumers: ``kfsitl scenarios --schema``, ``kfsitl faults``, ``kfsitl sensor-profiles`` (tools/info_cli.py)
and the generated tables of ``docs/scenarios.md`` (tools/scenario_docs.py). Key paths are dotted, with ``[]``
for an array of tables: ``links.hil.loss``, ``manoeuvre[].t_s``.
"""

from __future__ import annotations

from dataclasses import fields

from firmware_sim import tuning as _tuning
from links.channel import JITTER_KINDS, ChannelConfig
from links.hil_mapping import MAPPINGS

from . import faults as _faults
from . import scenario as _scenario
from . import sensors as _sensors

REQUIRED = "required"
#: (unit, default, meaning) shown for a key the validator accepts but this module does not describe (a test fails)
_UNDOCUMENTED = ("?", "?", "UNDOCUMENTED: describe it in hil/scenario_doc.py")
#: levels of ``wind.turbulence`` (checked in hil.scenario.load_scenario; hil.plant.TURBULENCE holds their figures)
TURBULENCE_LEVELS = ("none", "light", "moderate")

#: table path -> what the table is
TABLE_NOTES = {
    "": "top level",
    "home": "the NED origin: geodetic home on the WGS-84 ellipsoid, at ground level (required table)",
    "initial": "the state at t = 0 (required table; required keys and ranges depend on the vehicle)",
    "manoeuvre[]": "setpoints, each applied from its t_s on; a key left out keeps the current setpoint",
    "links": "how the sensors reach the firmware (links/hil_mapping.py)",
    "links.imu": "the default mapping's IMU wire into the driver's FIFO (links/direct.py); default mapping only",
    "links.hil": "the seeded channel of the hil mapping (links/channel.py ChannelConfig); hil mapping only",
    "links.can": "the seeded channel of the default mapping's CAN bus (links/dronecan_link.py: loss per frame, bit "
                 "errors cost an error frame and a retransmission, delay and reordering in the receiving driver); "
                 "default mapping only",
    "wind": "steady wind in the home NED frame plus Dryden turbulence (c172x and F450; the static plant has none)",
    "fault[]": "sensor faults by time window (hil/faults.py): see the fault kinds",
    "firmware": "the firmware's parameters over the ones it derives from the declared parts' datasheets "
                "(firmware_sim/tuning.py; report.json `firmware_params` shows each value in effect and its origin; "
                "the MAVLink and PX4 names are in the README)",
}

# key path -> (unit, default when left out, meaning). "required": the validator rejects a scenario without it.
_TOP = {
    "name": ("", REQUIRED, "scenario name: the run header; the default out dir is `runs/<name>-<filter>-<seed>/`"),
    "description": ("", '""', "one line shown by `kfsitl scenarios`"),
    "vehicle": ("", REQUIRED, "c172x: JSBSim Cessna 172 with its autopilot and our bank/load-factor holds; "
                              "F450: JSBSim quadcopter flown by our cascaded controller; static: at rest on the "
                              "ground, constant truth, no JSBSim"),
    "duration_s": ("s", REQUIRED, "simulated seconds (`kfsitl run --duration` overrides)"),
    "seed": ("", str(_scenario.DEFAULT_SEED), "seed of every random stream (noise, turn-on biases, links, faults); "
                      "precedence: `--seed`, else this key, else 1"),
    "sensor_profile": ("", '"default"', "a profile in hil/profiles/ (`kfsitl sensor-profiles`) or a path to a "
                                        "profile .toml; an unknown name is an error when the scenario is loaded"),
    "convergence_s": ("s", "5.0", "scoring starts here: RMSE and NEES use the samples at t >= convergence_s"),
    "home.lat_deg": ("deg", REQUIRED, "geodetic latitude of home (north positive)"),
    "home.lon_deg": ("deg", REQUIRED, "geodetic longitude of home (east positive)"),
    "home.alt_m": ("m", REQUIRED, "height of home above the WGS-84 ellipsoid: the ground level (JSBSim's flat "
                                  "terrain is placed there)"),
    "initial.alt_agl_m": ("m", "required (c172x, F450); 0 (static)", "height above home at t = 0"),
    "initial.speed_kts": ("kt", "required (c172x); 0 (F450, static)", "true airspeed at t = 0 (the F450 starts in "
                                                                    "hover, the static plant at rest)"),
    "initial.heading_deg": ("deg", "0", "true heading at t = 0, wings level"),
    "manoeuvre[].t_s": ("s", REQUIRED, "simulated time from which this table's setpoints apply"),
    "manoeuvre[].heading_deg": ("deg", "unset", "true heading for the autopilot's heading hold; hands the roll "
                                                "axis back from a bank_deg hold"),
    "manoeuvre[].altitude_ft": ("ft", "unset", "height above home for the autopilot's altitude hold; ends a "
                                               "load_factor hold"),
    "manoeuvre[].bank_deg": ("deg", "unset", "bank angle, positive right wing down: our bank hold takes the roll "
                                             "axis until a later heading_deg"),
    "manoeuvre[].load_factor": ("g", "unset", "normal load factor (1 in level flight): our elevator hold replaces "
                                              "the altitude hold until a later altitude_ft"),
    "manoeuvre[].north_m": ("m", "unset", "position setpoint, north in the home NED"),
    "manoeuvre[].east_m": ("m", "unset", "position setpoint, east in the home NED"),
    "manoeuvre[].alt_agl_m": ("m", "unset", "height setpoint above home"),
    "manoeuvre[].yaw_deg": ("deg", "unset", "true heading to hold; ends a yaw_rate_dps spin"),
    "manoeuvre[].yaw_rate_dps": ("deg/s", "unset", "spin at this rate, clockwise seen from above, until a later "
                                                   "yaw_deg (the stick gives at most 43 deg/s)"),
    "fault": ("", "none", "array of [[fault]] tables (see the fault kinds)"),
    "links.mapping": ("", '"default"', "default: IMU direct, mag/baro/GNSS over DroneCAN; hil: every sensor over "
                                       "MAVLink HIL_SENSOR/HIL_GPS; zenoh: every sensor over zenoh; hil_tcp: an "
                                       "external simulator over PX4's TCP 4560 interface (`--links` overrides)"),
    "links.imu.latency_us": ("µs", "0", "delay of each IMU sample on the wire"),
    "links.imu.jitter_us": ("µs", "0", "uniform extra delay in [0, jitter_us] per sample (past a tick, a read "
                                       "finds the FIFO empty and the next finds two samples)"),
    "links.hil.latency_us": ("µs", None, "fixed delay of each message"),
    "links.hil.jitter": ("", None, "distribution of the extra delay: uniform on [0, jitter_us], normal "
                                   "|N(0, jitter_us²)|, exponential with mean jitter_us, or none"),
    "links.hil.jitter_us": ("µs", None, "scale of the jitter distribution"),
    "links.hil.loss": ("probability", None, "Bernoulli loss per message"),
    "links.hil.burst_enter": ("probability", None, "Gilbert-Elliott Good→Bad transition per message (0: no bursts)"),
    "links.hil.burst_exit": ("probability", None, "Gilbert-Elliott Bad→Good transition per message (> 0 when "
                                                  "burst_enter > 0); mean burst 1/burst_exit messages"),
    "links.hil.burst_loss_good": ("probability", None, "loss per message in the Good state"),
    "links.hil.burst_loss_bad": ("probability", None, "loss per message in the Bad state"),
    "links.hil.ber": ("probability", None, "bit error rate: each bit flips independently (the MAVLink CRC "
                                           "rejects a hit message)"),
    "links.hil.reorder": ("probability", None, "a message is held back by reorder_delay_us with this probability"),
    "links.hil.reorder_delay_us": ("µs", None, "extra delay of a held-back message"),
    "links.hil.bandwidth_bps": ("bit/s", None, "line rate of a single FIFO line (0: unlimited)"),
    "links.hil.overhead_bytes": ("bytes", None, "bytes added to each message on the line (framing)"),
    "links.can.latency_us": ("µs", None, "fixed delay of each delivered message in the receiving driver"),
    "links.can.jitter": ("", None, "distribution of the extra delay, as links.hil.jitter"),
    "links.can.jitter_us": ("µs", None, "scale of the jitter distribution"),
    "links.can.loss": ("probability", None, "Bernoulli loss per frame (a lost frame breaks its transfer)"),
    "links.can.burst_enter": ("probability", None, "Gilbert-Elliott Good→Bad transition per frame (0: no bursts)"),
    "links.can.burst_exit": ("probability", None, "Gilbert-Elliott Bad→Good transition per frame (> 0 when "
                                                  "burst_enter > 0); mean burst 1/burst_exit frames"),
    "links.can.burst_loss_good": ("probability", None, "loss per frame in the Good state"),
    "links.can.burst_loss_bad": ("probability", None, "loss per frame in the Bad state"),
    "links.can.ber": ("probability", None, "bit error rate on the wire: a hit frame costs an error frame and is "
                                           "retransmitted (CRC-15)"),
    "links.can.reorder": ("probability", None, "a message is held back by reorder_delay_us with this probability"),
    "links.can.reorder_delay_us": ("µs", None, "extra delay of a held-back message"),
    "wind.north_mps": ("m/s", "0", "steady wind velocity, north component (the direction the air moves)"),
    "wind.east_mps": ("m/s", "0", "steady wind velocity, east component"),
    "wind.down_mps": ("m/s", "0", "steady wind velocity, down component"),
    "wind.turbulence": ("", '"none"', "Dryden turbulence (MIL-F-8785C): none, light (15 ft/s at 20 ft, severity "
                                      "3) or moderate (30 ft/s, severity 4)"),
}


def _firmware_notes() -> dict:
    """``firmware.<key>`` -> (unit, default, meaning), from the firmware's own table (firmware_sim/tuning.py)."""
    defaults = _tuning.resolve(None).values
    datasheet = set(_tuning.resolve(_sensors.load_profile("default")).origins.items())
    out = {}
    for t in _tuning.TUNABLES:
        default = "datasheet" if (t.key, "datasheet") in datasheet else _fmt_default(float(defaults[t.key]))
        mav = f" (MAVLink `{t.mav}`)" if t.mav else ""
        out[f"firmware.{t.key}"] = (t.unit, default, t.doc + mav)
    return out


#: string keys with a closed set of values (the validator checks each set)
ENUMS = {"vehicle": _scenario.VEHICLES, "links.mapping": MAPPINGS, "links.hil.jitter": JITTER_KINDS,
         "links.can.jitter": JITTER_KINDS,
         "wind.turbulence": TURBULENCE_LEVELS}


def _channel_defaults() -> dict:
    return {f"links.{t}.{f.name}": f.default for t in ("hil", "can") for f in fields(ChannelConfig)}


def _fmt_default(v) -> str:
    return f'"{v}"' if isinstance(v, str) else f"{v:g}" if isinstance(v, float) else str(v)


_TOP.update(_firmware_notes())


def _walk(schema: dict, prefix: str):
    """(path, spec) of every leaf key of a validator schema table, in declaration order."""
    for key, spec in schema.items():
        path = f"{prefix}{key}"
        if isinstance(spec, dict):
            yield from _walk(spec, f"{path}.")
        elif isinstance(spec, list):
            yield from _walk(spec[0], f"{path}[].")
        else:
            yield path, spec


def validator_key_paths() -> list[str]:
    """Every key path ``hil.scenario.SCHEMA`` accepts (``fault`` is one entry: its tables are the fault kinds')."""
    return [p for p, _ in _walk(_scenario.SCHEMA, "")]


def _type_name(spec) -> str:
    if spec == "faults":
        return "array of tables"
    typ = spec[0]
    return "number" if isinstance(typ, tuple) else "integer" if typ is int else "string"


def _table_of(path: str) -> str:
    return path.rsplit(".", 1)[0] if "." in path else ""


def scenario_keys() -> list[dict]:
    """One row per scenario key: path, table, type, min, max, allowed, unit, default, required, vehicles, meaning.

    ``min``/``max`` are the validator's (inclusive; None if open); ``by_vehicle`` holds the narrower
    ranges of ``initial`` keys per vehicle; ``vehicles`` the vehicles a manoeuvre key applies to.
    """
    chan = _channel_defaults()
    rows = []
    for path, spec in _walk(_scenario.SCHEMA, ""):
        unit, default, meaning = _TOP.get(path, _UNDOCUMENTED)
        if default is None:
            default = _fmt_default(chan[path])
        lo, hi = (spec[1], spec[2]) if isinstance(spec, tuple) else (None, None)
        row = {"path": path, "table": _table_of(path), "type": _type_name(spec), "min": lo, "max": hi,
               "allowed": list(ENUMS.get(path, ())), "unit": unit, "default": default,
               "required": default == REQUIRED or path in _scenario.REQUIRED, "meaning": meaning}
        if path.startswith("initial."):
            key = path.split(".", 1)[1]
            row["by_vehicle"] = {v: list(r[key]) for v, r in _scenario.INITIAL_RANGES.items() if key in r}
        if path.startswith("manoeuvre[]."):
            key = path.split(".", 1)[1]
            row["vehicles"] = [v for v, keys in _scenario.MANOEUVRE_KEYS.items() if key in keys]
        rows.append(row)
    return rows


def documented_scenario_paths() -> list[str]:
    return list(_TOP)


# ----------------------------------------------------------------------------------------------------------
# [[fault]] tables
# ----------------------------------------------------------------------------------------------------------

FAULT_KIND_NOTES = {
    "dropout": "the sensor emits nothing in the window",
    "frozen": "values repeat the last value emitted before the window (a stuck sensor)",
    "nan_burst": "values are NaN, +Inf or -Inf (`value`)",
    "spike": "a value is added to the samples picked with `probability` (from the fault's own random stream)",
    "bias_step": "a value is added to every sample in the window",
    "gnss_outage": "no fix: position held at the last fix, velocity zero, accuracies 9999, fix type and satellite "
                   "count as given",
    "mag_disturbance": "an external magnetic field is added (it passes through the soft iron)",
    "vibration": "sinusoidal vibration added before range clipping (a large one clips the IMU); per-axis phases "
                 "0, 120°, 240°",
    "timestamp_jump": "each sample's timestamp is off by offset_ms (the true sampling time is unchanged)",
}

# key -> (unit, meaning); kind-specific keys may be named "<kind>.<key>" where a key means different things
_FAULT_KEY_NOTES = {
    "kind": ("", "the fault kind"),
    "sensor": ("", "the sensor the fault acts on (implied when the kind allows only one)"),
    "t_start_s": ("s", "start of the window: a sample at t is affected when t_start_s <= t < t_end_s"),
    "t_end_s": ("s", "end of the window (exclusive), > t_start_s"),
    "channel": ("", "which IMU channel turns NaN; on mag, baro and gnss only both (the default) is accepted"),
    "value": ("", "the non-finite value written: NaN (the default), +Inf or -Inf"),
    "probability": ("probability", "share of the window's samples that get the spike"),
    "fix_type": ("", "GNSS fix type reported in the window (0 no fix, 1 dead reckoning, 2 2-D)"),
    "num_sats": ("", "satellite count reported in the window"),
    "field_gauss": ("gauss", "field added per axis, [x, y, z] in `frame` (mag_disturbance) or in the body "
                             "frame (spike, bias_step)"),
    "frame": ("", "frame of field_gauss: body (e.g. motor currents, turns with the vehicle) or ned (e.g. a steel "
                  "structure)"),
    "accel_amplitude_g": ("g", "accelerometer vibration amplitude per axis"),
    "gyro_amplitude_dps": ("deg/s", "gyro vibration amplitude per axis"),
    "freq_hz": ("Hz", "vibration frequency"),
    "offset_ms": ("ms", "timestamp offset, non-zero, a whole number of µs"),
    "gyro_dps": ("deg/s", "value added to the gyro, [x, y, z] body FRD"),
    "accel_mps2": ("m/s²", "value added to the accelerometer, [x, y, z] body FRD"),
    "height_m": ("m", "value added to the barometric height"),
    "pos_ned_m": ("m", "value added to the GNSS position, [north, east, down]"),
    "vel_ned_mps": ("m/s", "value added to the GNSS velocity, [north, east, down]"),
}


def _fault_key_row(key: str, spec) -> dict:
    unit, meaning = _FAULT_KEY_NOTES.get(key, _UNDOCUMENTED[::2])
    kind = spec[0]
    if kind == "enum":
        return {"key": key, "type": "string", "allowed": list(spec[1]), "default": _fmt_default(spec[2]),
                "unit": unit, "meaning": meaning}
    if kind == "int":
        return {"key": key, "type": "integer", "range": f"[{spec[1]}, {spec[2]}]", "default": str(spec[3]),
                "unit": unit, "meaning": meaning}
    if kind == "vec3":
        return {"key": key, "type": "3 numbers", "range": f"each in [-{spec[1]:g}, {spec[1]:g}]", "default": REQUIRED,
                "unit": unit, "meaning": meaning}
    _, lo, hi, lo_open, hi_open, default = spec
    rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    return {"key": key, "type": "number", "range": rng, "default": REQUIRED if default is None else f"{default:g}",
            "unit": unit, "meaning": meaning}


def _value_key_rows(sensor: str) -> list[dict]:
    rows = []
    for key, (_chan, _scale, limit) in _faults.VALUE_KEYS[sensor].items():
        spec = ("float", -limit, limit, False, False, None) if sensor == "baro" else ("vec3", limit, None)
        row = _fault_key_row(key, spec)
        row["default"] = "unset"
        row["sensor"] = sensor
        rows.append(row)
    return rows


def fault_kinds() -> list[dict]:
    """One entry per fault kind: kind, sensors, what it does, and its keys beyond the common ones.

    ``keys`` rows: key, type, range or allowed, default, unit, meaning (and ``sensor`` for the value keys of
    spike / bias_step, of which a fault needs at least one for its sensor).
    """
    out = []
    for kind in _faults.KINDS:
        sensors, spec = _faults.KIND_SPECS[kind]
        keys = [_fault_key_row(k, s) for k, s in spec.items()]
        if kind in ("spike", "bias_step"):
            for sensor in _faults.SENSORS:
                keys.extend(_value_key_rows(sensor))
        out.append({"kind": kind, "sensors": list(sensors), "effect": FAULT_KIND_NOTES.get(kind, _UNDOCUMENTED[2]),
                    "additive": kind in _faults.ADDITIVE, "keys": keys})
    return out


def fault_common_keys() -> list[dict]:
    """The keys every fault table has: kind, sensor, t_start_s, t_end_s."""
    rng = f"[0, {_faults.T_MAX_S:g}]"
    return [{"key": "kind", "type": "string", "allowed": list(_faults.KINDS), "default": REQUIRED,
             "unit": "", "meaning": _FAULT_KEY_NOTES["kind"][1]},
            {"key": "sensor", "type": "string", "allowed": list(_faults.SENSORS),
             "default": "the kind's only sensor, else required", "unit": "", "meaning": _FAULT_KEY_NOTES["sensor"][1]},
            {"key": "t_start_s", "type": "number", "range": rng, "default": REQUIRED, "unit": "s",
             "meaning": _FAULT_KEY_NOTES["t_start_s"][1]},
            {"key": "t_end_s", "type": "number", "range": rng, "default": REQUIRED, "unit": "s",
             "meaning": _FAULT_KEY_NOTES["t_end_s"][1]}]


def documented_fault_keys() -> list[str]:
    return list(_FAULT_KEY_NOTES)


# ----------------------------------------------------------------------------------------------------------
# Sensor profiles
# ----------------------------------------------------------------------------------------------------------

#: headline figures: (label, section, key, unit shown, scale from the profile's unit)
HEADLINE = (
    ("IMU rate", "imu", "rate_hz", "Hz", 1.0),
    ("gyro N", "imu", "gyro_noise_dps_rthz", "°/s/√Hz", 1.0),
    ("gyro B", "imu", "gyro_bias_instability_dph", "°/h", 1.0),
    ("gyro K", "imu", "gyro_bias_rw_dps_rts", "°/s/√s", 1.0),
    ("gyro turn-on bias", "imu", "gyro_turn_on_bias_dps", "°/s", 1.0),
    ("accel N", "imu", "accel_noise_ug_rthz", "µg/√Hz", 1.0),
    ("accel B", "imu", "accel_bias_instability_ug", "µg", 1.0),
    ("accel turn-on bias", "imu", "accel_turn_on_bias_mg", "mg", 1.0),
    ("mag rate", "mag", "rate_hz", "Hz", 1.0),
    ("mag noise", "mag", "noise_gauss", "mG", 1000.0),
    ("hard iron", "mag", "hard_iron_gauss", "mG", 1000.0),
    ("baro rate", "baro", "rate_hz", "Hz", 1.0),
    ("baro noise (height)", "baro", "noise_m", "m", 1.0),
    ("baro noise (pressure)", "baro", "noise_pa", "Pa", 1.0),
    ("baro drift", "baro", "drift_rw_m_rts", "m/√s", 1.0),
    ("GNSS rate", "gnss", "rate_hz", "Hz", 1.0),
    ("GNSS latency", "gnss", "latency_ms", "ms", 1.0),
    ("GNSS σ horizontal", "gnss", "pos_sigma_h_m", "m", 1.0),
    ("GNSS σ vertical", "gnss", "pos_sigma_v_m", "m", 1.0),
    ("GNSS σ velocity", "gnss", "vel_sigma_mps", "m/s", 1.0),
)
#: what 0 means for a headline figure: the term is not modelled (the model adds nothing for it)
OFF = "off (not modelled)"


def sensor_profiles() -> list[dict]:
    """Every profile in hil/profiles/: name, description, parts, and the headline figures (value, unit).

    A figure of 0 is a term the profile switches off (the model does not add it): ``value`` 0, ``off`` True.
    A profile that fails to load is listed with ``error`` instead of figures.
    """
    out = []
    for name in _sensors.known_profiles():
        try:
            prof = _sensors.load_profile(name)
        except ValueError as e:
            out.append({"name": name, "error": str(e)})
            continue
        parts = {sec: prof[sec]["part"] for sec in _sensors.SECTIONS if "part" in prof[sec]}
        figs = [{"label": label, "section": sec, "key": key, "value": prof[sec][key] * scale, "unit": unit,
                 "off": prof[sec][key] == 0}
                for label, sec, key, unit, scale in HEADLINE]
        out.append({"name": name, "description": prof.get("description", ""), "parts": parts, "figures": figs})
    return out
