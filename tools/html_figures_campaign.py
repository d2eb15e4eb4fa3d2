"""report.html figures of a campaign, from its runs.parquet rows, series/*.npz and campaign.json groups.

The per-scenario ANEES-against-time and error-envelope figures and the RMSE box plot are the campaign's own
(tools/campaign_plots.py) drawn into the page instead of a PNG file; the group figures here read
campaign.json's ``groups`` (tools/campaign_summary.py): ANEES / dof per subset with its χ² bounds, mean NIS
/ dof per sensor with its bounds, the estimator's step cost, and each seed's RMSE per group.
"""

from __future__ import annotations

import io

import numpy as np

from tools.html_figures import PageFigure, page_figure, plt


def _group_label(g: dict) -> str:
    return (f"{g['scenario']} {g['filter']}" + ("" if g["dtype"] == "float64" else f"/{g['dtype']}")
            + ("" if g["overrides"] == "none" else f" [{g['overrides']}]"))


def campaign_plot(name: str, title: str, draw, *args) -> PageFigure | None:
    """One of tools/campaign_plots.py's figures (``draw(..., path) -> drawn``) into a data URI."""
    import base64

    buf = io.BytesIO()
    if not draw(*args, buf):
        return None
    return PageFigure(f"fig-{name}", title, "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode())


def bounds_figure(name: str, title: str, groups: list, section: str, value_key: str) -> PageFigure | None:
    """Per group and key of ``group[section]``: value / dof (dot) and its [lower, upper] / dof (bar)."""
    items = [(f"{_group_label(g)}: {k} ({v['dof']})", v) for g in groups for k, v in (g.get(section) or {}).items()
             if v.get(value_key) is not None and v.get("dof")]
    if not items:
        return None
    fig, ax = plt().subplots(figsize=(9, 0.4 * len(items) + 1.6))
    for i, (_, v) in enumerate(items):
        d = v["dof"]
        ax.plot([v["lower"] / d, v["upper"] / d], [i, i], color="C2", lw=7, alpha=0.4,
                label="95 % χ² bounds" if i == 0 else None)
        inside = v["lower"] <= v[value_key] <= v["upper"]
        ax.plot(v[value_key] / d, i, "o", color="C0" if inside else "C3", label="value / dof" if i == 0 else None)
    ax.set_yticks(np.arange(len(items)), [s for s, _ in items], fontsize=8)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.axvline(1.0, color="k", lw=0.5)
    ax.set_xlabel("/ dof (red: outside its bounds)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return page_figure(name, title, fig)


def cost_figure(groups: list) -> PageFigure | None:
    rows = [(g, g.get("cost") or {}) for g in groups]
    rows = [(g, c) for g, c in rows if c.get("estimator_step_p50_us") is not None]
    if not rows:
        return None
    fig, (ax1, ax2) = plt().subplots(1, 2, figsize=(11, 0.45 * len(rows) + 1.8))
    y = np.arange(len(rows))
    p50 = [c["estimator_step_p50_us"] for _, c in rows]
    p99 = [c["estimator_step_p99_us"] or 0.0 for _, c in rows]
    ax1.barh(y - 0.2, p50, height=0.4, color="C0", label="p50")
    ax1.barh(y + 0.2, p99, height=0.4, color="C1", label="p99")
    ax1.set_yticks(y, [_group_label(g) for g, _ in rows], fontsize=8)
    ax1.invert_yaxis()
    ax1.set_xlabel("estimator step (µs, median over runs)")
    ax1.legend(fontsize=8)
    ax2.barh(y, [c.get("run_cpu_s") or 0.0 for _, c in rows], color="C2")
    ax2.set_yticks(y, [""] * len(rows))
    ax2.invert_yaxis()
    ax2.set_xlabel("CPU s per run (median)")
    fig.suptitle("Cost per group", fontsize=10)
    fig.tight_layout()
    return page_figure("cost", "Cost per group", fig)


def seed_rmse_figure(rows: list) -> PageFigure | None:
    """Each run's attitude and horizontal RMSE against its seed, one line per group."""
    from tools.campaign_summary import group_key, rmse_value

    ok = [r for r in rows if r.get("ok")]
    if not ok:
        return None
    metrics = (("roll", "°"), ("pitch", "°"), ("yaw", "°"), ("horizontal", "m"))
    fig, axes = plt().subplots(1, len(metrics), figsize=(13, 3.6))
    groups: dict = {}
    for r in ok:
        groups.setdefault(group_key(r), []).append(r)
    for (sc, f, dt, ov), rs in groups.items():
        rs = sorted(rs, key=lambda r: r["seed"])
        label = f"{sc} {f}" + ("" if dt == "float64" else f"/{dt}") + ("" if ov == "none" else f" [{ov}]")
        for ax, (m, _) in zip(axes, metrics, strict=True):
            v = [rmse_value(r, m) for r in rs]
            ax.plot([r["seed"] for r in rs], [np.nan if x is None else x for x in v], "o-", ms=3, lw=0.8, label=label)
    for ax, (m, unit) in zip(axes, metrics, strict=True):
        ax.set_title(f"{m} RMSE ({unit})", fontsize=9)
        ax.set_xlabel("seed")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("RMSE of each run against its seed", fontsize=10)
    fig.tight_layout()
    return page_figure("rmse-seeds", "RMSE per seed", fig)
