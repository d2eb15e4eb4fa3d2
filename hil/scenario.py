"""Scenario files (TOML): vehicle, duration, home, initial state, manoeuvres, sensor profile, seed, and
the ``[firmware]`` table that overrides the firmware's datasheet-derived parameters (firmware_sim/tuning.py).

``load_scenario(name_or_path)`` finds a built-in scenario by name in ``hil/scenarios/`` or reads
a file, and validates every key: an unknown key, a wrong type or an out-of-range value raises
``ScenarioError`` with one line that names the file, the key and what is allowed.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from firmware_sim.tuning import TUNABLES

SCENARIO_DIR = Path(__file__).parent / "scenarios"


class ScenarioError(ValueError):
    pass


# key: (type, min, max) — None bounds are open; nested tables are dicts of the same.
_NUM = (int, float)
SCHEMA = {
    "name": (str, None, None),
    "description": (str, None, None),
    "vehicle": (str, None, None),
    "duration_s": (_NUM, 0.1, 36000.0),
    "seed": (int, 0, 2**63 - 1),
    "sensor_profile": (str, None, None),
    "convergence_s": (_NUM, 0.0, 3600.0),
    "home": {"lat_deg": (_NUM, -89.0, 89.0), "lon_deg": (_NUM, -180.0, 180.0), "alt_m": (_NUM, -500.0, 9000.0)},
    "initial": {"alt_agl_m": (_NUM, 0.0, 10000.0), "speed_kts": (_NUM, 0.0, 200.0),
                "heading_deg": (_NUM, 0.0, 360.0)},
    # manoeuvre keys by vehicle: c172x heading_deg, altitude_ft, bank_deg, load_factor (hil.plant);
    # F450 north_m, east_m, alt_agl_m, yaw_deg, yaw_rate_dps (hil.multirotor); see MANOEUVRE_KEYS.
    # The F450's stick gives at most 0.75 rad/s (43°/s) of yaw rate, hence the ±40°/s spins.
    "manoeuvre": [{"t_s": (_NUM, 0.0, 36000.0), "heading_deg": (_NUM, 0.0, 360.0),
                   "altitude_ft": (_NUM, 0.0, 40000.0), "bank_deg": (_NUM, -75.0, 75.0),
                   "load_factor": (_NUM, -1.0, 3.5), "north_m": (_NUM, -10000.0, 10000.0),
                   "east_m": (_NUM, -10000.0, 10000.0), "alt_agl_m": (_NUM, 1.0, 1000.0),
                   "yaw_deg": (_NUM, 0.0, 360.0), "yaw_rate_dps": (_NUM, -40.0, 40.0)}],
    "fault": "faults",      # [[fault]] tables: validated by hil.faults (kind-specific keys)
    # link mapping (links/hil_mapping.py) and the HIL link's channel model (links/channel.py ChannelConfig)
    "links": {"mapping": (str, None, None),
              # default mapping: the IMU's direct (SPI-like) wire into the driver's FIFO (links/direct.py)
              "imu": {"latency_us": (int, 0, 100_000), "jitter_us": (int, 0, 100_000)},
              "hil": {"latency_us": (int, 0, 10_000_000), "jitter": (str, None, None), "jitter_us": (_NUM, 0.0, 1e7),
                      "loss": (_NUM, 0.0, 1.0), "burst_enter": (_NUM, 0.0, 1.0), "burst_exit": (_NUM, 0.0, 1.0),
                      "burst_loss_good": (_NUM, 0.0, 1.0), "burst_loss_bad": (_NUM, 0.0, 1.0),
                      "ber": (_NUM, 0.0, 1.0), "reorder": (_NUM, 0.0, 1.0), "reorder_delay_us": (int, 0, 10_000_000),
                      "bandwidth_bps": (_NUM, 0.0, 1e10), "overhead_bytes": (int, 0, 1000)},
              # default mapping: the CAN bus's channel (links/dronecan_link.py: per-frame loss, bit errors that
              # cost error frames and retransmissions, the receiving driver's delay and reordering)
              "can": {"latency_us": (int, 0, 10_000_000), "jitter": (str, None, None), "jitter_us": (_NUM, 0.0, 1e7),
                      "loss": (_NUM, 0.0, 1.0), "burst_enter": (_NUM, 0.0, 1.0), "burst_exit": (_NUM, 0.0, 1.0),
                      "burst_loss_good": (_NUM, 0.0, 1.0), "burst_loss_bad": (_NUM, 0.0, 1.0),
                      "ber": (_NUM, 0.0, 1.0), "reorder": (_NUM, 0.0, 1.0),
                      "reorder_delay_us": (int, 0, 10_000_000)}},
    "wind": {"north_mps": (_NUM, -40.0, 40.0), "east_mps": (_NUM, -40.0, 40.0), "down_mps": (_NUM, -10.0, 10.0),
             "turbulence": (str, None, None)},
    # the firmware's parameters over the ones it derives from the declared parts (firmware_sim/tuning.py)
    "firmware": {t.key: (_NUM, t.lo, t.hi) for t in TUNABLES},
}
REQUIRED = ("name", "vehicle", "duration_s", "home", "initial")
VEHICLES = ("c172x", "F450", "static")
MANOEUVRE_KEYS = {"c172x": ("t_s", "heading_deg", "altitude_ft", "bank_deg", "load_factor"),
                  "F450": ("t_s", "north_m", "east_m", "alt_agl_m", "yaw_deg", "yaw_rate_dps"),
                  "static": ()}
# initial-state ranges by vehicle (the schema's are the union): key -> (min, max)
INITIAL_RANGES = {"c172x": {"alt_agl_m": (10.0, 10000.0), "speed_kts": (40.0, 200.0)},
                  "F450": {"alt_agl_m": (2.0, 500.0), "speed_kts": (0.0, 0.0)},
                  "static": {"alt_agl_m": (0.0, 0.0), "speed_kts": (0.0, 0.0)}}


def _check(table: dict, schema: dict, where: str, prefix: str) -> None:
    for key, val in table.items():
        name = f"{prefix}{key}"
        if key not in schema:
            raise ScenarioError(f"{where}: unknown key '{name}' (allowed: {', '.join(sorted(schema))})")
        spec = schema[key]
        if spec == "faults":
            _check_faults(val, where)
            continue
        if isinstance(spec, dict):
            if not isinstance(val, dict):
                raise ScenarioError(f"{where}: '{name}' must be a table")
            _check(val, spec, where, f"{name}.")
        elif isinstance(spec, list):
            if not isinstance(val, list):
                raise ScenarioError(f"{where}: '{name}' must be an array of tables ([[{name}]])")
            for i, item in enumerate(val):
                if not isinstance(item, dict):
                    raise ScenarioError(f"{where}: '{name}[{i}]' must be a table")
                _check(item, spec[0], where, f"{name}[{i}].")
        else:
            typ, lo, hi = spec
            if isinstance(val, bool) or not isinstance(val, typ):
                tname = "number" if typ is _NUM else typ.__name__
                raise ScenarioError(f"{where}: '{name}' must be a {tname}, got {val!r}")
            if lo is not None and not (lo <= val <= hi):
                raise ScenarioError(f"{where}: '{name}' = {val} is out of range [{lo}, {hi}]")


def _check_vehicle(data: dict, where: str) -> None:
    """Vehicle-specific keys and ranges (a fixed-wing setpoint on a multirotor is an error)."""
    v = data["vehicle"]
    ini = data["initial"]
    for key, (lo, hi) in INITIAL_RANGES[v].items():
        if key in ini and not (lo <= ini[key] <= hi):
            raise ScenarioError(f"{where}: 'initial.{key}' = {ini[key]} is out of range [{lo}, {hi}] for vehicle {v}")
    need = {"c172x": ("alt_agl_m", "speed_kts"), "F450": ("alt_agl_m",), "static": ()}[v]
    for key in need:
        if key not in ini:
            raise ScenarioError(f"{where}: missing required key 'initial.{key}' (vehicle {v})")
    allowed = MANOEUVRE_KEYS[v]
    for i, m in enumerate(data.get("manoeuvre", [])):
        for key in m:
            if key not in allowed:
                what = ", ".join(allowed) if allowed else "none: a static scenario has no manoeuvres"
                raise ScenarioError(f"{where}: 'manoeuvre[{i}].{key}' does not apply to vehicle {v} (allowed: {what})")
        if "t_s" not in m:
            raise ScenarioError(f"{where}: missing required key 'manoeuvre[{i}].t_s'")


def _check_faults(val, where: str) -> None:
    from .faults import FaultSchedule

    if not isinstance(val, list) or not all(isinstance(v, dict) for v in val):
        raise ScenarioError(f"{where}: 'fault' must be an array of tables ([[fault]])")
    try:
        FaultSchedule.from_config(val, 0)
    except ValueError as e:
        raise ScenarioError(f"{where}: {e}") from None


def list_scenarios() -> list[tuple[str, str]]:
    out = []
    for p in sorted(SCENARIO_DIR.glob("*.toml")):
        try:
            out.append((p.stem, load_scenario(str(p)).get("description", "")))
        except ScenarioError as e:
            out.append((p.stem, f"(invalid: {e})"))
    return out


def load_scenario(name_or_path: str) -> dict:
    p = Path(name_or_path)
    if p.suffix != ".toml":
        p = SCENARIO_DIR / f"{name_or_path}.toml"
        if not p.is_file():
            known = ", ".join(s.stem for s in sorted(SCENARIO_DIR.glob("*.toml")))
            raise ScenarioError(f"unknown scenario '{name_or_path}' (known: {known}; or give a .toml file)")
    if not p.is_file():
        raise ScenarioError(f"scenario file not found: {p}")
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: bad TOML: {e}") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{p}: bad TOML: not a UTF-8 text file") from None
    except OSError as e:
        raise ScenarioError(f"{p}: cannot read: {e.strerror}") from None
    _check(data, SCHEMA, str(p), "")
    for key in REQUIRED:
        if key not in data:
            raise ScenarioError(f"{p}: missing required key '{key}'")
    if data["vehicle"] not in VEHICLES:
        raise ScenarioError(f"{p}: 'vehicle' = {data['vehicle']!r} is not supported (allowed: {', '.join(VEHICLES)})")
    for key in ("lat_deg", "lon_deg", "alt_m"):
        if key not in data["home"]:
            raise ScenarioError(f"{p}: missing required key 'home.{key}'")
    _check_vehicle(data, str(p))
    # no default seed here: resolve_seed() tells a scenario's own seed from the default
    data.setdefault("sensor_profile", "default")
    _check_sensor_profile(data["sensor_profile"], str(p))
    data.setdefault("convergence_s", 5.0)
    data.setdefault("manoeuvre", [])
    wind = data.setdefault("wind", {})
    if wind.get("turbulence", "none") not in ("none", "light", "moderate"):
        raise ScenarioError(f"{p}: 'wind.turbulence' = {wind['turbulence']!r} (allowed: none, light, moderate)")
    _check_links(data.get("links") or {}, str(p))
    data["_path"] = str(p)
    return data


DEFAULT_SEED = 1


def resolve_seed(sc: dict, cli_seed: int | None) -> tuple[int, str]:
    """The run's seed and its source: ``--seed`` (``cli_seed``), else the scenario's ``seed``, else 1.

    Returns ``(seed, source)`` with source ``"--seed"``, ``"scenario"`` or ``"default"``.
    """
    if cli_seed is not None:
        return int(cli_seed), "--seed"
    if "seed" in sc:
        return int(sc["seed"]), "scenario"
    return DEFAULT_SEED, "default"


def _check_sensor_profile(name: str, where: str) -> None:
    """An unknown or invalid sensor profile is a scenario error (one line, with the known profiles)."""
    from .sensors import load_profile

    try:
        load_profile(name)
    except ValueError as e:
        raise ScenarioError(f"{where}: 'sensor_profile': {e}") from None


def _check_links(table: dict, where: str) -> None:
    from links.hil_mapping import MAPPINGS, channel_from_table

    mapping = table.get("mapping", "default")
    if mapping not in MAPPINGS:
        raise ScenarioError(f"{where}: 'links.mapping' = {mapping!r} (allowed: {', '.join(MAPPINGS)})")
    try:
        channel_from_table(table.get("hil"))
        channel_from_table(table.get("can"), "links.can")
    except ValueError as e:
        raise ScenarioError(f"{where}: {e}") from None
