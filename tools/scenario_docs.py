"""The generated tables of ``docs/scenarios.md``: ``python -m tools.scenario_docs [--check]``.

The file is hand-written prose with generated blocks between ``<!-- generated: NAME -->`` and
``<!-- end generated: NAME -->``; this module rewrites those blocks from :mod:`hil.scenario_doc` (the
same rows ``kfsitl scenarios --schema``, ``kfsitl faults`` and ``kfsitl sensor-profiles`` print).
``--check`` exits 1 when the checked-in file differs from what it would write (tests do the same).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

DOC_PATH = Path(__file__).resolve().parents[1] / "docs" / "scenarios.md"
_BLOCK = re.compile(r"(<!-- generated: (?P<name>[a-z-]+) -->\n)(?P<body>.*?)(<!-- end generated: (?P=name) -->)",
                    re.S)


def _md(cell: str) -> str:
    return cell.replace("|", "\\|")


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(_md(c) for c in r) + " |" for r in rows]
    return out


def _code_list(values) -> str:
    return ", ".join(f"`{v}`" for v in values)


def _allowed(row: dict) -> str:
    from tools.info_cli import key_range

    if row["allowed"]:
        return _code_list(row["allowed"])
    return key_range(row).replace("`kfsitl faults`", "[fault kinds](#fault-kinds)")


def scenario_keys_md() -> list[str]:
    from hil.scenario_doc import TABLE_NOTES, scenario_keys

    rows = scenario_keys()
    out = []
    for table, note in TABLE_NOTES.items():
        if table == "fault[]":
            continue
        name = "top level" if table == "" else f"`[[{table[:-2]}]]`" if table.endswith("[]") else f"`[{table}]`"
        out += [f"### {name}", ""] + ([note[0].upper() + note[1:] + ".", ""] if table else [])
        cells = []
        for r in (r for r in rows if r["table"] == table):
            key = r["path"].rsplit(".", 1)[-1]
            vehicles = f" Vehicles: {', '.join(r['vehicles'])}." if r.get("vehicles") else ""
            cells.append([f"`{key}`", r["type"], _allowed(r), r["unit"] or "–", r["default"],
                          r["meaning"] + "." + vehicles])
        out += _md_table(["key", "type", "allowed", "unit", "default", "meaning"], cells) + [""]
    return out[:-1]


def _fault_rows(keys: list[dict]) -> list[list[str]]:
    rows = []
    for k in keys:
        allowed = _code_list(k["allowed"]) if "allowed" in k else k["range"]
        key = f"`{k['key']}`" + (f" ({k['sensor']})" if "sensor" in k else "")
        rows.append([key, k["type"], allowed, k["unit"] or "–", k["default"], k["meaning"] + "."])
    return rows


def fault_kinds_md() -> list[str]:
    from hil.scenario_doc import fault_common_keys, fault_kinds

    header = ["key", "type", "allowed", "unit", "default", "meaning"]
    out = ["Every `[[fault]]` table has these keys:", ""] + _md_table(header, _fault_rows(fault_common_keys()))
    for f in fault_kinds():
        how = "added before quantisation and clipping" if f["additive"] else "acts on the finished samples"
        out += ["", f"#### `{f['kind']}`", "",
                f"Sensors: {_code_list(f['sensors'])}; {how}. {f['effect'][0].upper() + f['effect'][1:]}."]
        if f["kind"] in ("spike", "bias_step"):
            out.append("Needs at least one value key of its sensor (the sensor is in brackets).")
        if f["keys"]:
            out += [""] + _md_table(header, _fault_rows(f["keys"]))
        else:
            out.append("No keys beyond the common ones.")
    return out


def sensor_profiles_md() -> list[str]:
    from hil.scenario_doc import OFF, sensor_profiles

    profs = [p for p in sensor_profiles() if "error" not in p]
    out = ["| profile | " + " | ".join(f"`{p['name']}`" for p in profs) + " |", "|" + "---|" * (len(profs) + 1)]
    out.append("| description | " + " | ".join(_md(p["description"]) or "–" for p in profs) + " |")
    out.append("| parts | " + " | ".join(", ".join(f"`{n}`" for n in p["parts"].values()) or "–" for p in profs)
               + " |")
    for i, fig in enumerate(profs[0]["figures"]):
        cells = [OFF if p["figures"][i]["off"] else f"{p['figures'][i]['value']:.4g}" for p in profs]
        out.append(f"| {fig['label']} ({fig['unit']}) | " + " | ".join(cells) + " |")
    bad = [p for p in sensor_profiles() if "error" in p]
    out += [f"\n`{p['name']}` does not load: {_md(p['error'])}" for p in bad]
    return out


BLOCKS = {"scenario-keys": scenario_keys_md, "fault-kinds": fault_kinds_md, "sensor-profiles": sensor_profiles_md}


def render(text: str) -> str:
    """``text`` with every generated block rewritten; an unknown block name is a ValueError."""

    def sub(m: re.Match) -> str:
        name = m.group("name")
        if name not in BLOCKS:
            raise ValueError(f"docs: unknown generated block {name!r} (known: {', '.join(BLOCKS)})")
        return m.group(1) + "\n".join(BLOCKS[name]()) + "\n" + m.group(4)

    return _BLOCK.sub(sub, text)


def block_names(text: str) -> list[str]:
    return [m.group("name") for m in _BLOCK.finditer(text)]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = DOC_PATH.read_text()
    new = render(text)
    if "--check" in argv:
        if new != text:
            print(f"{DOC_PATH} is out of date: run python -m tools.scenario_docs", file=sys.stderr)
            return 1
        return 0
    if new != text:
        DOC_PATH.write_text(new)
        print(f"updated {DOC_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
