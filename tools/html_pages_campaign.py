"""The content of a campaign's report.html, from campaign.json, runs.parquet and series/ alone.

Summary tables are campaign.json's (tools/campaign_summary.py): per group (scenario × filter × dtype ×
overrides) the RMSE medians and p90s, ANEES per subset against its bounds, mean NIS per sensor against its
bounds, and the failures. Figures: tools/campaign_plots.py's per-scenario ANEES-against-time, error
envelopes and RMSE box plot, and tools/html_figures_campaign.py's group figures.
"""

from __future__ import annotations

from pathlib import Path

from tools.html_cells import Cell, Table, num, text, verdict
from tools.html_data import ReportInputError, read_json
from tools.html_figures_campaign import bounds_figure, campaign_plot, cost_figure, seed_rmse_figure


def _gname(g: dict) -> list:
    return [text(g.get("scenario")), text(g.get("filter")), text(g.get("dtype")), text(g.get("overrides"))]


GROUP_HEAD = ["scenario", "filter", "dtype", "overrides"]


def campaign_tables(doc: dict) -> list:
    from tools.campaign_summary import RMSE, UNITS

    head = [[text(label), num(doc, path)] for label, path in
            (("campaign", "campaign"), ("code version", "code_version"), ("runs", "runs"), ("ok", "ok"),
             ("failed", "failed"), ("resumed", "resumed"), ("wall s", "totals.wall_s"),
             ("CPU s in runs", "totals.runs_cpu_s"), ("simulated s", "totals.sim_s"),
             ("runs per hour", "totals.runs_per_hour"))]
    rmse_rows, anees_rows, nis_rows = [], [], []
    for i, g in enumerate(doc.get("groups") or []):
        p = f"groups.{i}"
        rmse_rows.append(_gname(g) + [num(doc, f"{p}.runs"), num(doc, f"{p}.failed")]
                         + [c for m in RMSE for c in (num(doc, f"{p}.rmse.{m}.median"), num(doc, f"{p}.rmse.{m}.p90"))])
        for s, a in (g.get("anees") or {}).items():
            anees_rows.append(_gname(g) + [text(s), num(doc, f"{p}.anees.{s}.value"), num(doc, f"{p}.anees.{s}.lower"),
                                           num(doc, f"{p}.anees.{s}.upper"), num(doc, f"{p}.anees.{s}.dof"),
                                           num(doc, f"{p}.anees.{s}.runs"), num(doc, f"{p}.anees.{s}.epochs_inside"),
                                           verdict(a.get("value"), a.get("lower"), a.get("upper"))])
        for s, n in (g.get("nis") or {}).items():
            nis_rows.append(_gname(g) + [text(s), num(doc, f"{p}.nis.{s}.mean"), num(doc, f"{p}.nis.{s}.lower"),
                                         num(doc, f"{p}.nis.{s}.upper"), num(doc, f"{p}.nis.{s}.dof"),
                                         num(doc, f"{p}.nis.{s}.count"),
                                         verdict(n.get("mean"), n.get("lower"), n.get("upper"))])
    rmse_head = GROUP_HEAD + ["runs", "failed"] + [f"{m} ({UNITS[m]}) {q}" for m in RMSE for q in ("median", "p90")]
    fail_rows = [[text(f.get("scenario")), text(f.get("filter")), num(doc, f"failures.{i}.seed"), text(f.get("dtype")),
                  text(f.get("overrides")), Cell(str(f.get("error")))] for i, f in enumerate(doc.get("failures") or [])]
    return [Table("Campaign", ["", "value"], head, id="summary-campaign"),
            Table("RMSE per group (median and p90 over seeds)", rmse_head, rmse_rows, id="summary-rmse"),
            Table("ANEES per group (95 % χ² bounds for the run count)",
                  GROUP_HEAD + ["subset", "ANEES", "lower", "upper", "dof", "runs", "epochs inside", "verdict"],
                  anees_rows, id="summary-anees"),
            Table("Mean NIS per group and sensor (pooled)",
                  GROUP_HEAD + ["sensor", "mean", "lower", "upper", "dof", "count", "verdict"], nis_rows,
                  id="summary-nis"),
            Table("Failures", ["scenario", "filter", "seed", "dtype", "overrides", "error"], fail_rows,
                  id="summary-failures")]


def campaign_figures(d: Path, doc: dict) -> list:
    from tools.campaign_plots import _anees_figure, _box_figure, _envelope_figure, _groups
    from tools.campaign_store import ResultStore, read_parquet

    try:
        rows = read_parquet(d / "runs.parquet")
    except (OSError, ValueError) as e:
        raise ReportInputError(f"cannot read {d / 'runs.parquet'}: {str(e).splitlines()[0]}") from None
    store = ResultStore(d)
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    figs = []
    for sc in scenarios:
        groups = _groups(rows, sc)
        figs.append(campaign_plot(f"anees-{sc}", f"{sc}: ANEES against time", _anees_figure, sc, groups, store))
        figs.append(campaign_plot(f"envelope-{sc}", f"{sc}: error envelopes", _envelope_figure, sc, groups, store))
    figs.append(campaign_plot("rmse-box", "RMSE per filter (box plots over seeds)", _box_figure, scenarios, rows))
    groups = doc.get("groups") or []
    figs.append(bounds_figure("anees-groups", "ANEES / dof per group and subset against its bounds", groups,
                              "anees", "value"))
    figs.append(bounds_figure("nis-groups", "Mean NIS / dof per group and sensor against its bounds", groups,
                              "nis", "mean"))
    figs.append(cost_figure(groups))
    figs.append(seed_rmse_figure(rows))
    return [f for f in figs if f is not None]


def campaign_context(d: Path) -> dict:
    doc = read_json(d / "campaign.json")
    figs = campaign_figures(d, doc)
    absent = [] if (d / "series").is_dir() else ["series/ is not in this directory: no ANEES or envelope figures"]
    return {"kind": "campaign", "source": "campaign.json", "title": f"kfsitl campaign: {doc.get('campaign')}",
            "summary": campaign_tables(doc), "warnings": [], "figures": figs, "stats": [], "absent": absent}
