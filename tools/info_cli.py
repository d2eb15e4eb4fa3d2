"""Reference commands: ``kfsitl scenarios --schema [--json]``, ``kfsitl sensor-profiles``, ``kfsitl faults``.

Everything printed comes from :mod:`hil.scenario_doc`, which reads types and ranges from the validators'
own tables, so what these commands print is what the validators accept. ``docs/scenarios.md`` is built
from the same rows (tools/scenario_docs.py).

Registration in tools/cli.py: ``add_info_commands(sub)`` adds ``--schema``/``--json`` to the existing
``scenarios`` parser and the ``sensor-profiles`` and ``faults`` commands; ``run_info(args)`` runs one of
them and returns its exit code, or None when ``args`` is not one of them (plain ``kfsitl scenarios``).
"""

from __future__ import annotations

import json

INFO_COMMANDS = ("sensor-profiles", "faults")


def add_info_commands(sub) -> None:
    """Add the reference commands to the ``kfsitl`` subparsers (``sub``, which already has ``scenarios``)."""
    sc = sub.choices["scenarios"]
    sc.add_argument("--schema", action="store_true",
                    help="print every scenario key: type, range, unit, default, meaning (see docs/scenarios.md)")
    sc.add_argument("--json", action="store_true", help="print the list (or with --schema, the schema) as JSON")
    sp = sub.add_parser("sensor-profiles", help="list the sensor profiles with their headline noise figures")
    sp.add_argument("--json", action="store_true", help="print the profiles as JSON")
    fa = sub.add_parser("faults", help="list the [[fault]] kinds of a scenario with their keys")
    fa.add_argument("--json", action="store_true", help="print the fault kinds as JSON")


def run_info(args) -> int | None:
    """Run a reference command; None when ``args`` names none (the caller goes on)."""
    if args.cmd == "scenarios" and args.schema:
        print_schema(as_json=args.json)
        return 0
    if args.cmd == "scenarios" and args.json:
        from hil.scenario import list_scenarios

        print(json.dumps([{"name": n, "description": d} for n, d in list_scenarios()], indent=2, ensure_ascii=False))
        return 0
    if args.cmd == "sensor-profiles":
        print_sensor_profiles(as_json=args.json)
        return 0
    if args.cmd == "faults":
        print_faults(as_json=args.json)
        return 0
    return None


def _table(rows: list[list[str]], indent: str = "  ") -> list[str]:
    """Left-aligned columns (the last one unpadded)."""
    if not rows:
        return []
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    return [indent + "  ".join(c.ljust(w) for c, w in zip(r[:-1], widths, strict=True)) + "  " + r[-1]
            for r in rows]


def _g(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def key_range(row: dict) -> str:
    """The allowed values of a scenario key row, as the validator checks them."""
    if row["allowed"]:
        return " | ".join(row["allowed"])
    if row.get("by_vehicle"):
        return "; ".join(f"{v} [{_g(lo)}, {_g(hi)}]" for v, (lo, hi) in row["by_vehicle"].items())
    if row["min"] is not None:
        return f"[{_g(row['min'])}, {_g(row['max'])}]"
    return "any" if row["type"] == "string" else "see `kfsitl faults`"


SCHEMA_HEADER = ["key", "type", "allowed", "unit", "default", "meaning"]


def schema_text() -> str:
    from hil.scenario_doc import TABLE_NOTES, fault_common_keys, scenario_keys

    rows = scenario_keys()
    out = ["Scenario file (TOML): every key the validator accepts. Ranges are inclusive.",
           "Prose and an example per vehicle: docs/scenarios.md. The fault kinds and their keys: `kfsitl faults`."]
    for table, note in TABLE_NOTES.items():
        name = "top level" if table == "" else f"[[{table[:-2]}]]" if table.endswith("[]") else f"[{table}]"
        out += ["", f"{name}  {note}" if table else name]
        if table == "fault[]":
            out += _table([SCHEMA_HEADER] + fault_key_cells(fault_common_keys()) +
                          [["...", "", "", "", "", "the keys of the kind (`kfsitl faults`)"]])
            continue
        cells = [SCHEMA_HEADER]
        for r in (r for r in rows if r["table"] == table):
            key = r["path"].rsplit(".", 1)[-1]
            extra = f" (vehicles: {', '.join(r['vehicles'])})" if r.get("vehicles") else ""
            cells.append([key, r["type"], key_range(r), r["unit"] or "-", r["default"], r["meaning"] + extra])
        out += _table(cells)
    return "\n".join(out)


def print_schema(as_json: bool = False) -> None:
    from hil.scenario_doc import TABLE_NOTES, fault_common_keys, fault_kinds, scenario_keys

    if as_json:
        print(json.dumps({"tables": TABLE_NOTES, "keys": scenario_keys(),
                          "fault": {"common": fault_common_keys(), "kinds": fault_kinds()}}, indent=2,
                         ensure_ascii=False))
    else:
        print(schema_text())


def fault_key_cells(keys: list[dict]) -> list[list[str]]:
    cells = []
    for k in keys:
        allowed = " | ".join(k["allowed"]) if "allowed" in k else k["range"]
        where = f" ({k['sensor']})" if "sensor" in k else ""
        cells.append([k["key"] + where, k["type"], allowed, k["unit"] or "-", k["default"], k["meaning"]])
    return cells


def faults_text() -> str:
    from hil.scenario_doc import fault_common_keys, fault_kinds

    out = ["Fault kinds of a scenario's [[fault]] tables (hil/faults.py). Every fault has:"]
    out += _table([SCHEMA_HEADER] + fault_key_cells(fault_common_keys()))
    for f in fault_kinds():
        how = "added before quantisation and clipping" if f["additive"] else "acts on the finished samples"
        out += ["", f"{f['kind']}  (sensor: {' | '.join(f['sensors'])}; {how})", f"  {f['effect']}"]
        if f["kind"] in ("spike", "bias_step"):
            out.append("  needs at least one value key of its sensor:")
        if f["keys"]:
            out += _table([SCHEMA_HEADER] + fault_key_cells(f["keys"]), indent="    ")
    return "\n".join(out)


def print_faults(as_json: bool = False) -> None:
    from hil.scenario_doc import fault_common_keys, fault_kinds

    if as_json:
        print(json.dumps({"common": fault_common_keys(), "kinds": fault_kinds()}, indent=2, ensure_ascii=False))
    else:
        print(faults_text())


def figure_text(fig: dict) -> str:
    """One headline figure: value and unit, or what a 0 means."""
    from hil.scenario_doc import OFF

    return OFF if fig["off"] else f"{fig['value']:.4g} {fig['unit']}"


def sensor_profiles_text() -> str:
    from hil.scenario_doc import sensor_profiles

    out = ["Sensor profiles (hil/profiles/; a scenario names one with sensor_profile). N: noise density, "
           "B: bias instability, K: bias random walk; σ: 1-σ per axis.",
           "A figure shown as \"off (not modelled)\" is 0 in the profile: the model adds no such term."]
    for p in sensor_profiles():
        out.append("")
        if "error" in p:
            out.append(f"{p['name']}  (invalid: {p['error']})")
            continue
        parts = ", ".join(f"{s} {n}" for s, n in p["parts"].items())
        out.append(f"{p['name']}  {p['description'] or '(no description)'}" + (f"  [parts: {parts}]" if parts else ""))
        out += _table([[f["label"], figure_text(f), f"{f['section']}.{f['key']}"] for f in p["figures"]],
                      indent="    ")
    return "\n".join(out)


def print_sensor_profiles(as_json: bool = False) -> None:
    from hil.scenario_doc import sensor_profiles

    if as_json:
        print(json.dumps(sensor_profiles(), indent=2, ensure_ascii=False))
    else:
        print(sensor_profiles_text())
