"""The content of a replay set's report.html (``kfsitl replay LOG --filter all``), from OUT's files alone.

A replay set is OUT/compare.md plus one replay directory per filter it lists, ``OUT/<filter>/`` with its own
compare.json (and estimate.csv, reference.csv, ekf2.csv, report.html). The page holds the side-by-side
table of compare.md, every number read from ``<filter>/compare.json`` (each cell names its file in
``data-file`` and its key in ``data-path``, tools/html_cells.py), a relative link to each filter's own
report.html (when it is there: ``kfsitl report OUT`` does not rewrite the filters' pages), and figures:
every filter's attitude error against the reference on one set of axes (with EKF2's when the log has it
beside a ground truth), horizontal position error likewise, RMS per filter as bars and mean NIS / dof
per filter and sensor against its bounds.

Errors are estimate − reference on each filter's own rows (angles wrapped to ±180°), time in s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tools.html_cells import Cell, Table, num, text, verdict
from tools.html_data import ReportInputError, read_csv, read_json
from tools.html_figures import finite_any, fixed_margins, page_figure, plt, thin
from tools.html_figures_run import EULER, POS, _error, _limits

COMPARE = "compare.json"
TABLE = "compare.md"
PAGE = "report.html"
EKF2 = "EKF2 (onboard)"
SCORES = (("roll RMS (deg)", "roll_rms_deg"), ("pitch RMS (deg)", "pitch_rms_deg"), ("yaw RMS (deg)", "yaw_rms_deg"),
          ("horiz. pos RMS (m)", "position_horizontal_rms_m"), ("rows", "samples"))


def set_members(d: Path) -> list[str]:
    """The filters of replay set ``d`` in compare.md's order: the first cell of each of its table rows that
    names a subdirectory holding a compare.json (a directory left from an earlier replay into the same OUT,
    which this one's compare.md does not list, is not a member)."""
    d = Path(d)
    try:
        lines = (d / TABLE).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ReportInputError(f"cannot read {d / TABLE}: {getattr(e, 'strerror', None) or e}") from None
    names = [ln.split("|")[1].strip() for ln in lines if ln.startswith("|") and ln.count("|") > 2]
    return [n for n in dict.fromkeys(names) if n and "/" not in n and (d / n / COMPARE).is_file()]


def _sensors(docs: dict) -> list[str]:
    return list(dict.fromkeys(k for c in docs.values() for k in (c.get("sensors") or {})))


def _nis_cells(c: dict, file: str, sensor: str) -> list:
    v = (c.get("sensors") or {}).get(sensor)
    if v is None:
        return [Cell("n/a"), Cell("n/a")]
    b = v.get("nis_bounds_95") or [None, None]
    return [num(c, f"sensors.{sensor}.nis_mean", file), verdict(v.get("nis_mean"), b[0], b[1])]


def set_tables(d: Path, docs: dict) -> list:
    """The side-by-side table: one row per filter (and EKF2 against the reference once, when there is one),
    then the NIS bounds each verdict is against."""
    sensors = _sensors(docs)
    head = ["filter", "reference", *[label for label, _ in SCORES]]
    for s in sensors:
        head += [f"{s} mean NIS", f"{s} verdict"]
    rows, bound_rows = [], []
    ekf2_from = next((f for f, c in docs.items() if "ekf2_vs_reference" in c), None)
    for f, c in docs.items():
        file = f"{f}/{COMPARE}"
        page = f"{f}/{PAGE}"
        name = Cell(f, href=page) if (d / page).is_file() else Cell(f"{f} (no {PAGE})")
        rows.append([name, text(c.get("reference")), *[num(c, k, file) for _, k in SCORES],
                     *[x for s in sensors for x in _nis_cells(c, file, s)]])
        for s, v in (c.get("sensors") or {}).items():
            p = f"sensors.{s}"
            bound_rows.append([text(f), text(s), num(c, f"{p}.nis_mean", file), num(c, f"{p}.nis_bounds_95.0", file),
                               num(c, f"{p}.nis_bounds_95.1", file), num(c, f"{p}.nis_dof", file),
                               num(c, f"{p}.fused", file), num(c, f"{p}.rejected", file),
                               verdict(v.get("nis_mean"), *(v.get("nis_bounds_95") or [None, None]))])
    if ekf2_from is not None:
        c, file = docs[ekf2_from], f"{ekf2_from}/{COMPARE}"
        rows.append([text(EKF2), text(c.get("reference")),
                     *[num(c, f"ekf2_vs_reference.{k}", file) for _, k in SCORES],
                     *[Cell("n/a") for _ in sensors for _ in range(2)]])
    log = next(iter(docs.values())).get("log")
    notes = sorted({n for c in docs.values() for n in c.get("notes") or []})
    return [Table(f"Replay of {log}: every filter side by side", head, rows, id="summary-set",
                  note="; ".join(notes)),
            Table("Mean NIS per filter and sensor against its 95 % χ² bounds",
                  ["filter", "sensor", "mean", "lower", "upper", "dof", "fused", "rejected", "verdict"], bound_rows,
                  id="summary-nis")]


def _series(d: Path, filters: list[str]) -> tuple[list, tuple | None]:
    """[(filter, estimate, reference)] and (ekf2, its reference) from the first filter that has ekf2.csv."""
    out, ekf2 = [], None
    for f in filters:
        est, ref = read_csv(d / f / "estimate.csv"), read_csv(d / f / "reference.csv")
        out.append((f, est, ref))
        if ekf2 is None and (d / f / "ekf2.csv").is_file():
            ekf2 = (read_csv(d / f / "ekf2.csv"), ref)
    return out, ekf2


def _error_lines(name: str, title: str, series: list, ekf2: tuple | None, ref_name: str, cols: tuple,
                 panels: list[tuple[str, object]], unit: str):
    """One panel per (label, error(e) → (n,) array) of ``panels``; each filter a line, EKF2 dashed black."""
    lines = [(f, est["t_us"] * 1e-6, _error(est, ref, cols)) for f, est, ref in series]
    if ekf2 is not None:
        lines.append((EKF2, ekf2[0]["t_us"] * 1e-6, _error(ekf2[0], ekf2[1], cols)))
    if not any(finite_any(e) for _, _, e in lines):
        return None
    fig, axes = plt().subplots(len(panels), 1, figsize=(9, 2.2 * len(panels) + 0.9), sharex=True, squeeze=False)
    fig.suptitle(title, fontsize=10)
    for ax, (label, pick) in zip(axes[:, 0], panels, strict=True):
        ys = []
        for i, (f, t, e) in enumerate(lines):
            y = pick(e)
            s = thin(len(t))
            style = dict(color="k", ls="--", lw=1.0) if f == EKF2 else dict(color=f"C{i}", lw=0.9)
            ax.plot(t[s], y[s], label=f, **style)
            ys.append((t, y))
        lim = _limits(ys[0][0], None, *[y for _, y in ys]) if ys else None
        if lim is not None:
            ax.set_ylim(*lim)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(f"{label} ({unit})")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=4)
    axes[-1, 0].set_xlabel("time (s)")
    fixed_margins(fig)
    return page_figure(name, title, fig, caption=f"estimate − {ref_name}, every filter on the same axes")


def rms_figure(docs: dict):
    """Roll, pitch, yaw RMS (deg) per filter as grouped bars, EKF2's beside them; horizontal position RMS (m)
    in a second panel."""
    rows = [(f, c) for f, c in docs.items()]
    e2 = next((c["ekf2_vs_reference"] for c in docs.values() if "ekf2_vs_reference" in c), None)
    if e2 is not None:
        rows.append((EKF2, e2))
    fig, (ax, axp) = plt().subplots(1, 2, figsize=(10, 0.45 * len(rows) + 2.0), width_ratios=(3, 1.3))
    y = np.arange(len(rows))
    width = 0.27
    for k, key in enumerate(("roll_rms_deg", "pitch_rms_deg", "yaw_rms_deg")):
        vals = [c.get(key) if c.get(key) is not None else np.nan for _, c in rows]
        ax.barh(y + (k - 1) * width, vals, height=width, color=f"C{k}", label=key.split("_")[0])
    ax.set_yticks(y, [f for f, _ in rows])
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("attitude RMS (deg)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    pos = [c.get("position_horizontal_rms_m") if c.get("position_horizontal_rms_m") is not None else np.nan
           for _, c in rows]
    axp.barh(y, pos, color="C4")
    axp.set_yticks(y, [])
    axp.invert_yaxis()
    axp.set_xlabel("horiz. position RMS (m)")
    axp.grid(alpha=0.3)
    fig.suptitle("RMS against the reference per filter", fontsize=10)
    fig.tight_layout()
    return page_figure("rms", "RMS per filter", fig)


def nis_set_figure(docs: dict):
    """Mean NIS / dof per filter (markers) and sensor (rows), over the sensor's 95 % bounds / dof."""
    sensors = _sensors(docs)
    if not sensors:
        return None
    fig, ax = plt().subplots(figsize=(9, 0.6 * len(sensors) + 1.8))
    n, labelled = len(docs), set()
    for j, s in enumerate(sensors):
        for i, (f, c) in enumerate(docs.items()):
            v = (c.get("sensors") or {}).get(s) or {}
            dof, b = v.get("nis_dof"), v.get("nis_bounds_95") or [None, None]
            if not dof or v.get("nis_mean") is None:
                continue
            yy = j + (i - (n - 1) / 2) * 0.6 / max(n, 1)
            if b[0] is not None and b[1] is not None:
                ax.plot([b[0] / dof, b[1] / dof], [yy, yy], color="C2", lw=3, alpha=0.4,
                        label="95 % bounds" if (i, j) == (0, 0) else None)
            ax.plot(v["nis_mean"] / dof, yy, "o", ms=4, color=f"C{i}", label=None if f in labelled else f)
            labelled.add(f)
    ax.set_yticks(np.arange(len(sensors)), sensors)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.axvline(1.0, color="k", lw=0.5)
    ax.set_xlabel("mean NIS / dof")
    ax.legend(fontsize=7, ncol=4)
    ax.grid(alpha=0.3)
    fig.suptitle("Mean NIS per filter and sensor against its 95 % χ² bounds", fontsize=10)
    fig.tight_layout()
    return page_figure("nis-set", "Mean NIS per filter and sensor", fig)


def replay_set_context(d: Path) -> dict:
    filters = set_members(d)
    if not filters:
        raise ReportInputError(f"report: {str(d)!r} has compare.md but no <filter>/compare.json")
    docs = {f: read_json(d / f / COMPARE) for f in filters}
    series, ekf2 = _series(d, filters)
    ref_name = str(next(iter(docs.values())).get("reference"))
    absent = []
    if ekf2 is None and ref_name != "ekf2":
        absent.append("no filter directory has ekf2.csv: the log has no EKF2 beside a ground truth, so no EKF2 lines")
    figs = [_error_lines("attitude-error", f"Attitude error of every filter against {ref_name}", series, ekf2,
                         ref_name, EULER, [(n, (lambda e, k=k: e[:, k])) for k, n in enumerate(("roll", "pitch",
                                                                                                 "yaw"))], "deg"),
            _error_lines("position-error", f"Horizontal position error of every filter against {ref_name}", series,
                         ekf2, ref_name, POS, [("horizontal", lambda e: np.hypot(e[:, 0], e[:, 1]))], "m"),
            rms_figure(docs), nis_set_figure(docs)]
    if figs[1] is None:
        absent.append(f"no position error figure: the reference ({ref_name}) has no position on the replay's rows")
    missing = [f for f in filters if not (d / f / PAGE).is_file()]
    if missing:
        absent.append(f"no {PAGE} in {', '.join(missing)}: `kfsitl report {d}/<filter>` writes it")
    log = docs[filters[0]].get("log")
    ekf2_dir = next((f for f in filters if (d / f / "ekf2.csv").is_file()), None)      # the one _series reads
    files = [TABLE] + [f"{f}/{n}" for f in filters for n in (COMPARE, "estimate.csv", "reference.csv")]
    files += [f"{ekf2_dir}/ekf2.csv"] if ekf2_dir else []
    return {"kind": "replay-set", "source": TABLE, "files": files,
            "title": f"kfsitl replay: {log}, {len(filters)} filters against {ref_name}",
            "summary": set_tables(d, docs), "warnings": [], "figures": [f for f in figs if f is not None],
            "stats": [], "absent": absent}
