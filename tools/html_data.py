"""Reading a kfsitl output directory's files for report.html (tools/html_report.py): CSVs and JSON.

CSV cells that are empty (a value a side does not give) become NaN in numeric columns; text columns
(innovations.csv ``kind`` and ``reason``) stay strings ('' for empty). Times stay integer µs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


class ReportInputError(ValueError):
    """A file of the directory cannot be read (one line, for ``kfsitl: error:``)."""


def read_json(path: Path) -> dict:
    try:
        doc = json.loads(Path(path).read_text())
    except OSError as e:
        raise ReportInputError(f"cannot read {path}: {e.strerror or e}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ReportInputError(f"{path} is not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ReportInputError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    return doc


def read_csv(path: Path, text_columns: tuple[str, ...] = (), required: tuple[str, ...] = ("t_us",)) -> dict:
    """``{column: array}``: float64 (NaN for empty) except ``t_us`` (int64) and ``text_columns`` (str).

    A file without one of the ``required`` columns (or ``text_columns``) is a ReportInputError."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    path = Path(path)
    try:
        types = {c: pa.string() for c in text_columns}
        table = pacsv.read_csv(path, convert_options=pacsv.ConvertOptions(column_types=types,
                                                                         strings_can_be_null=False))
    except (OSError, pa.ArrowInvalid) as e:
        raise ReportInputError(f"cannot read {path}: {str(e).splitlines()[0]}") from None
    missing = [c for c in (*required, *text_columns) if c not in table.column_names]
    if missing:
        raise ReportInputError(f"{path}: no column {missing[0]!r} (columns: {', '.join(table.column_names)})")
    out = {}
    for name in table.column_names:
        col = table.column(name)
        if name in text_columns:
            out[name] = np.array([v if v is not None else "" for v in col.to_pylist()], dtype=object)
        elif name == "t_us":
            out[name] = np.asarray(col.fill_null(0).to_numpy(), np.int64)
        else:
            try:
                out[name] = np.asarray(col.cast(pa.float64()).fill_null(float("nan")).to_numpy(), np.float64)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
                raise ReportInputError(f"{path}: column {name!r} is not numeric") from None
    return out


def columns(table: dict, names) -> np.ndarray:
    """(n, k) float array of ``names`` (NaN where a column is missing)."""
    n = len(table["t_us"])
    return np.column_stack([table[c] if c in table else np.full(n, np.nan) for c in names])
