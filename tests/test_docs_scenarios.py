"""The scenario format's documentation agrees with the validators (issue 12 item 7).

- hil/scenario_doc.py names exactly the keys the validators accept (hil.scenario.SCHEMA, hil.faults);
- every documented key and range is fed to the validator: both ends accepted, just outside rejected,
  an unknown key rejected in every table; documented defaults are the ones the loaders fill in;
- docs/scenarios.md is up to date with its generated tables, lists every accepted key in the section of
  its table, every fault kind with its keys and every sensor profile, and each of its examples (one per
  vehicle) loads through the validator;
- `kfsitl scenarios --schema [--json]`, `kfsitl faults` and `kfsitl sensor-profiles` print the same.
"""

from __future__ import annotations

import copy
import json
import math
import re

import pytest

from hil import faults as hf
from hil import scenario as hs
from hil import scenario_doc as sd
from hil.sensors import known_profiles, load_profile
from links.channel import ChannelConfig
from tests.conftest import ROOT, kfsitl
from tools import scenario_docs
from tools.cli import main

DOC = ROOT / "docs" / "scenarios.md"

BASE = {
    "c172x": {"name": "t", "vehicle": "c172x", "duration_s": 10.0,
              "home": {"lat_deg": 47.4, "lon_deg": 8.5, "alt_m": 488.0},
              "initial": {"alt_agl_m": 300.0, "speed_kts": 100.0}},
    "F450": {"name": "t", "vehicle": "F450", "duration_s": 10.0,
             "home": {"lat_deg": 47.4, "lon_deg": 8.5, "alt_m": 488.0}, "initial": {"alt_agl_m": 10.0}},
    "static": {"name": "t", "vehicle": "static", "duration_s": 10.0,
               "home": {"lat_deg": 47.4, "lon_deg": 8.5, "alt_m": 488.0}, "initial": {}},
}


# ---- a minimal TOML writer (scalars, arrays of numbers, tables, arrays of tables) ----------------------

def _val(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_val(x) for x in v) + "]"
    return repr(v)


def _toml(d: dict, prefix: str = "") -> str:
    lines = [f"{k} = {_val(v)}" for k, v in d.items()
             if not isinstance(v, dict) and not (isinstance(v, list) and v and isinstance(v[0], dict))]
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            lines += ["", f"[{name}]", _toml(v, f"{name}.")]
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines += ["", f"[[{name}]]", _toml(item, f"{name}.")]
    return "\n".join(lines)


def _load(tmp_path, data: dict) -> dict:
    p = tmp_path / "s.toml"
    p.write_text(_toml(data) + "\n")
    return hs.load_scenario(str(p))


def _with(vehicle: str, path: str, value) -> dict:
    d = copy.deepcopy(BASE[vehicle])
    if path.startswith("manoeuvre[]."):
        key = path.split(".", 1)[1]
        d["manoeuvre"] = [{"t_s": 1.0, key: value}]
        return d
    *tables, key = path.split(".")
    t = d
    for name in tables:
        t = t.setdefault(name, {})
    t[key] = value
    return d


def _vehicle_ranges(row: dict) -> list[tuple[str, float, float]]:
    if row.get("by_vehicle"):
        return [(v, lo, hi) for v, (lo, hi) in row["by_vehicle"].items()]
    return [(v, row["min"], row["max"]) for v in row.get("vehicles") or ["c172x"]]


def _outside(v, down: bool, integer: bool):
    if integer:
        return v - 1 if down else v + 1
    return math.nextafter(float(v), -math.inf if down else math.inf)


# ---- the description names the validator's keys -------------------------------------------------------

def test_description_names_exactly_the_keys_the_scenario_validator_accepts():
    assert sorted(sd.documented_scenario_paths()) == sorted(sd.validator_key_paths())
    tables = {r["table"] for r in sd.scenario_keys()} | {"fault[]"}
    assert tables == set(sd.TABLE_NOTES)


def test_description_names_exactly_the_keys_the_fault_validator_accepts():
    accepted = {"kind", "sensor", "t_start_s", "t_end_s"}
    for _sensors, spec in hf.KIND_SPECS.values():
        accepted |= set(spec)
    for keys in hf.VALUE_KEYS.values():
        accepted |= set(keys)
    assert sorted(sd.documented_fault_keys()) == sorted(accepted)
    assert [f["kind"] for f in sd.fault_kinds()] == list(hf.KINDS)


# ---- every documented key and range, fed to the validator ----------------------------------------------

NUMERIC = [r for r in sd.scenario_keys() if r["type"] in ("number", "integer")]
STRINGS = [r for r in sd.scenario_keys() if r["type"] == "string"]


@pytest.mark.parametrize("row", NUMERIC, ids=[r["path"] for r in NUMERIC])
def test_numeric_key_accepted_on_its_documented_range_and_rejected_outside(tmp_path, row):
    integer = row["type"] == "integer"
    for vehicle, lo, hi in _vehicle_ranges(row):
        for v in (lo, hi):
            _load(tmp_path, _with(vehicle, row["path"], v))
        for v, down in ((lo, True), (hi, False)):
            with pytest.raises(hs.ScenarioError, match=re.escape(row["path"].rsplit(".", 1)[-1])):
                _load(tmp_path, _with(vehicle, row["path"], _outside(v, down, integer)))
        for bad in ("1", True) + ((1.5,) if integer else ()):
            with pytest.raises(hs.ScenarioError, match="must be"):
                _load(tmp_path, _with(vehicle, row["path"], bad))


@pytest.mark.parametrize("row", STRINGS, ids=[r["path"] for r in STRINGS])
def test_string_key_accepts_its_documented_values(tmp_path, row):
    vehicles = hs.VEHICLES if row["path"] == "vehicle" else ("c172x",)
    # a free string, but for sensor_profile, which must name a known profile (or a profile file)
    free = ["pixhawk6x_like"] if row["path"] == "sensor_profile" else ["anything"]
    if row["path"] == "sensor_profile":
        with pytest.raises(hs.ScenarioError, match="unknown sensor profile 'anything'"):
            _load(tmp_path, _with("c172x", row["path"], "anything"))
    for value in row["allowed"] or free:
        if row["path"] == "vehicle":
            _load(tmp_path, copy.deepcopy(BASE[value]))
        else:
            _load(tmp_path, _with(vehicles[0], row["path"], value))
    if row["allowed"]:
        with pytest.raises(hs.ScenarioError, match="no_such_value"):
            _load(tmp_path, _with("c172x", row["path"], "no_such_value"))
    with pytest.raises(hs.ScenarioError, match="must be a str"):
        _load(tmp_path, _with("c172x", row["path"], 5))


@pytest.mark.parametrize("table", [t for t in sd.TABLE_NOTES if t != "fault[]"])
def test_an_unknown_key_is_rejected_in_every_documented_table(tmp_path, table):
    path = f"{table}.bogus_key" if table else "bogus_key"
    with pytest.raises(hs.ScenarioError, match="unknown key .*bogus_key"):
        _load(tmp_path, _with("c172x", path, 1.0))


def test_documented_required_keys_are_required(tmp_path):
    required = [r["path"] for r in sd.scenario_keys() if r["required"]]
    assert set(required) == {"name", "vehicle", "duration_s", "home.lat_deg", "home.lon_deg", "home.alt_m",
                             "manoeuvre[].t_s"}
    for path in required:
        d = copy.deepcopy(BASE["c172x"])
        if path == "manoeuvre[].t_s":
            d["manoeuvre"] = [{"heading_deg": 10.0}]
        else:
            *tables, key = path.split(".")
            t = d
            for name in tables:
                t = t[name]
            del t[key]
        with pytest.raises(hs.ScenarioError, match="missing required key"):
            _load(tmp_path, d)
    for table in ("home", "initial"):
        d = copy.deepcopy(BASE["static"])
        del d[table]
        with pytest.raises(hs.ScenarioError, match=f"missing required key '{table}'"):
            _load(tmp_path, d)


def test_documented_defaults_are_the_ones_the_loaders_fill_in(tmp_path):
    rows = {r["path"]: r for r in sd.scenario_keys()}
    sc = _load(tmp_path, copy.deepcopy(BASE["c172x"]))
    for key in ("sensor_profile", "convergence_s"):
        assert rows[key]["default"].strip('"') == str(sc[key]), key
    # the seed is not filled in by the loader: resolve_seed applies --seed, else the file's, else the default
    assert "seed" not in sc
    assert hs.resolve_seed(sc, None) == (int(rows["seed"]["default"]), "default")
    chan = ChannelConfig()
    for path, row in rows.items():
        if path.startswith(("links.hil.", "links.can.")):
            v = getattr(chan, path.split(".")[-1])
            assert row["default"] == (f'"{v}"' if isinstance(v, str) else f"{v:g}"), path


# ---- fault kinds: every documented key, range and default ----------------------------------------------

KIND_BASE = {"dropout": {"sensor": "imu"}, "frozen": {"sensor": "mag"}, "nan_burst": {"sensor": "imu"},
             "spike": {"sensor": "baro", "height_m": 1.0}, "bias_step": {"sensor": "baro", "height_m": 1.0},
             "gnss_outage": {}, "mag_disturbance": {"field_gauss": [0.1, 0.0, 0.0]},
             "vibration": {"accel_amplitude_g": 1.0, "gyro_amplitude_dps": 1.0},
             "timestamp_jump": {"sensor": "gnss", "offset_ms": 5.0}}
_RANGE = re.compile(r"^(each in )?([\[(])(-?[\d.e+]+), (-?[\d.e+]+)([\])])$")


def _fault(kind: str, **kw) -> dict:
    return {"kind": kind, "t_start_s": 1.0, "t_end_s": 2.0, **KIND_BASE[kind], **kw}


def _parse(d: dict):
    return hf.FaultSchedule.from_config([d]).faults[0]


def _check_range(base: dict, row: dict) -> None:
    """``row["key"]`` added to ``base``: accepted on its documented range, rejected just outside."""
    m = _RANGE.match(row["range"])
    assert m, row
    vec, lo_open, hi_open = m.group(1), m.group(2) == "(", m.group(5) == ")"
    lo, hi = float(m.group(3)), float(m.group(4))
    integer = row["type"] == "integer"

    def wrap(x):
        return [x, 0.0, 0.0] if vec else int(x) if integer else x

    inside = [v for v, is_open in ((lo, lo_open), (hi, hi_open)) if not is_open]
    inside += [math.nextafter(lo, math.inf)] if lo_open else []
    for v in inside:
        _parse({**base, row["key"]: wrap(v)})
    for v, down, is_open in ((lo, True, lo_open), (hi, False, hi_open)):
        bad = v if is_open else _outside(v, down, integer)
        with pytest.raises(ValueError, match=re.escape(row["key"])):
            _parse({**base, row["key"]: wrap(bad)})


@pytest.mark.parametrize("kind", hf.KINDS)
def test_fault_kind_keys_ranges_and_defaults_as_documented(kind):
    entry = next(f for f in sd.fault_kinds() if f["kind"] == kind)
    assert set(entry["sensors"]) == set(hf.KIND_SPECS[kind][0])
    _parse(_fault(kind))
    with pytest.raises(ValueError, match="unknown key 'bogus_key'"):
        _parse(_fault(kind, bogus_key=1))
    for row in entry["keys"]:
        key = row["key"]
        if "sensor" in row:          # a value key of spike / bias_step, alone on its sensor
            assert row["default"] == "unset"
            _check_range({"kind": kind, "sensor": row["sensor"], "t_start_s": 1.0, "t_end_s": 2.0}, row)
            continue
        omitted = {k: v for k, v in _fault(kind).items() if k != key}
        if "allowed" in row:
            for v in row["allowed"]:
                assert _parse({**omitted, key: v}).params[key] == v
            with pytest.raises(ValueError, match=re.escape(key)):
                _parse({**omitted, key: "no_such_value"})
        else:
            _check_range(omitted, row)
        if row["default"] == "required":
            with pytest.raises(ValueError, match=f"missing key '{key}'"):
                _parse(omitted)
        else:
            want = row["default"].strip('"') if row["type"] == "string" else float(row["default"])
            assert _parse(omitted).params[key] == want, (kind, key)


def test_fault_common_keys_as_documented():
    rows = {r["key"]: r for r in sd.fault_common_keys()}
    assert rows["kind"]["allowed"] == list(hf.KINDS) and rows["sensor"]["allowed"] == list(hf.SENSORS)
    _parse({"kind": "gnss_outage", "t_start_s": 0.0, "t_end_s": hf.T_MAX_S})   # both ends, sensor implied
    for bad in ({"t_start_s": -1e-9}, {"t_end_s": math.nextafter(hf.T_MAX_S, math.inf)}, {"t_end_s": 1.0}):
        with pytest.raises(ValueError, match="t_"):
            _parse({"kind": "gnss_outage", "t_start_s": 1.0, "t_end_s": 2.0, **bad})
    with pytest.raises(ValueError, match="'sensor' = None"):
        _parse({"kind": "dropout", "t_start_s": 1.0, "t_end_s": 2.0})
    for kind in ("spike", "bias_step"):
        for sensor in hf.SENSORS:
            with pytest.raises(ValueError, match="needs"):
                _parse({"kind": kind, "sensor": sensor, "t_start_s": 1.0, "t_end_s": 2.0})


# ---- docs/scenarios.md ---------------------------------------------------------------------------------

def _sections(text: str, level: str) -> dict[str, str]:
    parts = re.split(rf"^{level} (.+)$", text, flags=re.M)
    return {parts[i].strip(): parts[i + 1] for i in range(1, len(parts) - 1, 2)}


def test_docs_file_is_up_to_date_with_the_schema():
    text = DOC.read_text()
    assert sorted(scenario_docs.block_names(text)) == sorted(scenario_docs.BLOCKS)
    assert scenario_docs.render(text) == text, "docs/scenarios.md is stale: run python -m tools.scenario_docs"


def test_docs_lists_every_key_the_validator_accepts_with_unit_and_default():
    secs = _sections(DOC.read_text(), "###")
    units = {r["path"]: (r["unit"] or "–", r["default"]) for r in sd.scenario_keys()}
    for path in sd.validator_key_paths():
        table, _, key = path.rpartition(".")
        head = "top level" if not table else f"`[[{table[:-2]}]]`" if table.endswith("[]") else f"`[{table}]`"
        assert head in secs, head
        row = next((ln for ln in secs[head].splitlines() if ln.startswith(f"| `{key}` |")), None)
        assert row is not None, f"docs/scenarios.md has no row for {path}"
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", row)[1:-1]]
        assert (cells[3], cells[4]) == units[path], path


def test_docs_lists_every_fault_kind_with_its_keys_and_every_profile():
    text = DOC.read_text()
    kinds = _sections(text.split("## Fault kinds", 1)[1].split("## Sensor profiles", 1)[0], "####")
    assert list(kinds) == [f"`{k}`" for k in hf.KINDS]
    for kind, (_sensors, spec) in hf.KIND_SPECS.items():
        keys = set(spec) | ({k for v in hf.VALUE_KEYS.values() for k in v} if kind in ("spike", "bias_step") else set())
        for key in keys:
            assert f"| `{key}`" in kinds[f"`{kind}`"], (kind, key)
    common = text.split("## Fault kinds", 1)[1].split("####", 1)[0]
    for key in ("kind", "sensor", "t_start_s", "t_end_s"):
        assert f"| `{key}` |" in common
    header = next(ln for ln in text.splitlines() if ln.startswith("| profile |"))
    assert [c.strip() for c in header.split("|")[2:-1]] == [f"`{p}`" for p in known_profiles()]


def _examples() -> list[str]:
    blocks = re.findall(r"```toml\n(.*?)```", DOC.read_text(), flags=re.S)
    return [b for b in blocks if re.search(r"^vehicle = ", b, flags=re.M)]


def test_docs_examples_load_through_the_validator_one_per_vehicle(tmp_path):
    vehicles = []
    for i, block in enumerate(_examples()):
        p = tmp_path / f"example{i}.toml"
        p.write_text(block)
        sc = hs.load_scenario(str(p))
        load_profile(sc["sensor_profile"])
        vehicles.append(sc["vehicle"])
    assert sorted(vehicles) == sorted(hs.VEHICLES)


# ---- the commands --------------------------------------------------------------------------------------

def test_kfsitl_scenarios_schema_lists_every_key_by_table():
    r = kfsitl("scenarios", "--schema", timeout=120)
    assert r.returncode == 0, r.stderr
    sections = re.split(r"^(\S.*)$", r.stdout, flags=re.M)
    by_head = {sections[i].split("  ")[0]: sections[i + 1] for i in range(1, len(sections) - 1, 2)}
    for path in sd.validator_key_paths():
        table, _, key = path.rpartition(".")
        head = "top level" if not table else f"[[{table[:-2]}]]" if table.endswith("[]") else f"[{table}]"
        assert re.search(rf"^  {re.escape(key)}\s", by_head[head], flags=re.M), path
    assert re.search(r"^  t_start_s\s", by_head["[[fault]]"], flags=re.M)


def test_kfsitl_scenarios_schema_json_and_the_plain_list(capsys):
    assert main(["scenarios", "--schema", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [r["path"] for r in data["keys"]] == sd.validator_key_paths()
    assert [k["kind"] for k in data["fault"]["kinds"]] == list(hf.KINDS)
    assert main(["scenarios"]) == 0
    names = [ln.split()[0] for ln in capsys.readouterr().out.splitlines()]
    assert names == [n for n, _ in hs.list_scenarios()]


def test_kfsitl_faults_lists_every_kind_and_key(capsys):
    assert main(["faults"]) == 0
    out = capsys.readouterr().out
    blocks = re.split(r"^(\w+)  \(sensor: ", out, flags=re.M)
    kinds = {blocks[i]: blocks[i + 1] for i in range(1, len(blocks) - 1, 2)}
    assert list(kinds) == list(hf.KINDS)
    for kind, (_sensors, spec) in hf.KIND_SPECS.items():
        for key in spec:
            assert re.search(rf"^    {key}\s", kinds[kind], flags=re.M), (kind, key)
    for sensor, keys in hf.VALUE_KEYS.items():
        for key in keys:
            assert f"{key} ({sensor})" in kinds["spike"] and f"{key} ({sensor})" in kinds["bias_step"]


def test_kfsitl_sensor_profiles_prints_the_headline_figures_of_each_profile(capsys):
    assert main(["sensor-profiles"]) == 0
    out = capsys.readouterr().out
    blocks = re.split(r"^(\S+)  ", out, flags=re.M)
    profs = {blocks[i]: blocks[i + 1] for i in range(1, len(blocks) - 1, 2) if blocks[i] in known_profiles()}
    assert sorted(profs) == known_profiles()

    def fig(block, key):
        line = next(ln for ln in block.splitlines() if ln.rstrip().endswith(key))
        return line

    for name in known_profiles():
        p = load_profile(name)
        for sec, key, scale, unit in (("imu", "gyro_noise_dps_rthz", 1, "°/s/√Hz"),
                                      ("imu", "accel_noise_ug_rthz", 1, "µg/√Hz"),
                                      ("imu", "gyro_bias_instability_dph", 1, "°/h"),
                                      ("imu", "accel_bias_instability_ug", 1, "µg"),
                                      ("mag", "noise_gauss", 1000, "mG"), ("gnss", "rate_hz", 1, "Hz"),
                                      ("gnss", "latency_ms", 1, "ms"), ("gnss", "pos_sigma_h_m", 1, "m"),
                                      ("gnss", "pos_sigma_v_m", 1, "m")):
            line = fig(profs[name], f"{sec}.{key}")
            v = p[sec][key] * scale
            want = "off (not modelled)" if v == 0 else f"{v:.4g} {unit}"
            assert f"  {want}  " in line, (name, key, line)
        baro = [fig(profs[name], f"baro.{k}") for k in ("noise_m", "noise_pa")]
        assert any("off" not in ln for ln in baro), name
    assert "off (not modelled)" in out and "the model adds no such term" in out
