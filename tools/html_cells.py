"""Table cells of report.html that carry their source: each number names the JSON path it was read from.

A cell shown from a file's JSON (report.json, compare.json, campaign.json) has ``data-path`` = its dotted
path in that file (list items by index: ``groups.0.rmse.roll.median``) and the page's ``data-source``
names the file; the browser test reads every such cell back and compares it with the file. A number the
page computes (χ² bounds from a dof and a count) has ``data-derived`` saying how, and no path. A page
built from several files (a replay set: one compare.json per filter) also gives each cell ``data-file``,
the file's path relative to the page (``eskf/compare.json``), which overrides the page's ``data-source``.
A cell may link to another page of the directory (``href``, relative, never a URL).

Numbers are shown with :func:`fmt`: integers as they are, floats with 6 significant digits (``{:.6g}``),
None as ``n/a``, booleans as ``yes`` / ``no``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

MISSING = object()


@dataclass
class Cell:
    text: str
    path: str | None = None        # dotted JSON path of the shown value
    derived: str | None = None     # how a computed value was computed
    cls: str | None = None         # "ok" | "bad" | "num"
    file: str | None = None        # the file ``path`` is in, relative to the page (default: data-source)
    href: str | None = None        # a relative link (another page of the directory)


def fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else "n/a"
    return str(v)


def lookup(doc, path: str):
    """The value at dotted ``path`` of ``doc`` (list items by index), or MISSING."""
    cur = doc
    for part in path.split("."):
        if isinstance(cur, dict) and part in cur:
            cur = cur[part]
        elif isinstance(cur, list) and part.isdigit() and int(part) < len(cur):
            cur = cur[int(part)]
        else:
            return MISSING
    return cur


def num(doc, path: str, file: str | None = None) -> Cell:
    """The cell of ``doc``'s value at ``path`` (``n/a`` without a path when the key is absent); ``file``
    names ``doc``'s file when it is not the page's data-source."""
    v = lookup(doc, path)
    if v is MISSING:
        return Cell("n/a")
    return Cell(fmt(v), path=path, cls="num", file=file)


def text(s) -> Cell:
    return Cell(fmt(s))


def derived(v, how: str) -> Cell:
    return Cell(fmt(v), derived=how, cls="num")


def verdict(value, lower, upper) -> Cell:
    """inside / below / above the bounds (``n/a`` when a side is missing)."""
    if value is None or lower is None or upper is None:
        return Cell("n/a")
    if value < lower:
        return Cell("below the bounds", cls="bad")
    if value > upper:
        return Cell("above the bounds", cls="bad")
    return Cell("inside", cls="ok")


@dataclass
class Table:
    title: str
    headers: list
    rows: list                     # list of lists of Cell
    id: str = ""
    note: str = ""


def kv_table(title: str, doc: dict, prefix: str, id: str = "") -> Table | None:
    """Every scalar leaf under ``prefix`` of ``doc`` as (field, value) rows (nested names dotted)."""
    node = lookup(doc, prefix)
    if not isinstance(node, dict):
        return None
    rows = []

    def walk(d: dict, path: str, label: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{path}.{k}", f"{label}{k}.")
            elif not isinstance(v, list):
                rows.append([text(label + k), num(doc, f"{path}.{k}")])

    walk(node, prefix, "")
    return Table(title, ["field", "value"], rows, id=id) if rows else None
