"""A campaign's out folder: one result per run as it finishes, then runs.parquet.

Layout of ``OUT/``: ``results/<key>.json`` (the run's flat row, written as soon as the run's task
finishes, so an interrupted campaign keeps every finished run for ``--resume``), ``series/<key>.npz``
(the arrays of its figures), and the campaign's own files (runs.parquet, campaign.json, campaign.md,
the PNGs). A run is done for ``--resume`` when its result exists and succeeded; failed runs are run again.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from links.atomic_file import atomic_write, write_text

CAMPAIGN_FILES = ("runs.parquet", "campaign.json", "campaign.md")
FIGURE_GLOBS = ("anees_*.png", "envelope_*.png", "rmse_box.png")


class ResultStore:
    def __init__(self, out: Path):
        self.out = Path(out)
        self.results = self.out / "results"
        self.series = self.out / "series"

    def prepare(self, resume: bool) -> None:
        """Create the folders; without ``resume``, remove an earlier campaign's files (only ours)."""
        self.out.mkdir(parents=True, exist_ok=True)
        if not resume:
            for d in (self.results, self.series):
                if d.is_dir():
                    shutil.rmtree(d)
        for name in CAMPAIGN_FILES:
            (self.out / name).unlink(missing_ok=True)
        for g in FIGURE_GLOBS:
            for f in self.out.glob(g):
                f.unlink()
        self.results.mkdir(exist_ok=True)
        self.series.mkdir(exist_ok=True)

    def done_keys(self) -> set[str]:
        done = set()
        for f in self.results.glob("*.json"):
            try:
                row = json.loads(f.read_text())
            except (OSError, json.JSONDecodeError):
                continue                   # a half-written file (killed mid-write): run it again
            if row.get("ok"):
                done.add(f.stem)
        return done

    def put(self, row: dict, series: dict | None) -> None:
        """Write the run's series, then its row (atomically: the row marks the run done)."""
        key = row["key"]
        if series is not None:
            with atomic_write(self.series / f"{key}.npz", "wb") as f:
                np.savez(f, **series)
        write_text(self.results / f"{key}.json", json.dumps(row, allow_nan=False, default=_json_default) + "\n")

    def row(self, key: str) -> dict | None:
        f = self.results / f"{key}.json"
        return json.loads(f.read_text()) if f.is_file() else None

    def load_series(self, key: str) -> dict | None:
        f = self.series / f"{key}.npz"
        if not f.is_file():
            return None
        with np.load(f, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"{type(o).__name__} is not JSON")


def _column(values: list):
    import pyarrow as pa

    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pa.array(values, pa.bool_())
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.array(values, pa.int64())
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pa.array([None if v is None else float(v) for v in values], pa.float64())
    return pa.array([None if v is None else (v if isinstance(v, str) else json.dumps(v)) for v in values],
                    pa.string())


def write_parquet(rows: list[dict], path: Path) -> None:
    """One row per run; the identity columns first, then every other column in first-seen order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    first = ["scenario", "filter", "seed", "dtype", "overrides", "key", "ok", "error", "wall_s", "cpu_s"]
    cols = list(first)
    seen = set(cols)
    for r in rows:
        for k in r:
            if k not in seen:
                seen.add(k)
                cols.append(k)
    table = pa.table({c: _column([r.get(c) for r in rows]) for c in cols})
    with atomic_write(path, "wb") as f:
        pq.write_table(table, f)


def read_parquet(path: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()
