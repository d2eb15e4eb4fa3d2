"""The campaign's figures (matplotlib, Agg), from the runs' stored series (tools/campaign_task.py).

* ``anees_<scenario>.png``: ANEES / dof against time per state subset, every filter × dtype × overrides
  of the scenario on one figure, with the 95 % χ² band for the run count (divided by the dof too);
* ``envelope_<scenario>.png``: attitude (roll, pitch, yaw, deg) and NED position (m) error envelopes:
  the RMS across runs (±, solid) beside the filter's mean ±3σ (dashed);
* ``rmse_box.png``: a box plot of each run's RMSE per filter (roll, pitch, yaw, horizontal), a row per scenario.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from links.atomic_file import atomic_write
from tools.campaign_summary import SUBSETS, group_key, rmse_value


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_png(fig, path) -> None:
    """The figure as PNG into ``path``: a file (written atomically) or a binary buffer (report.html's)."""
    if isinstance(path, io.IOBase):     # an in-memory buffer from tools/html_figures_campaign.py
        fig.savefig(path, format="png", dpi=90)
        return
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=90)


def _label(g: tuple) -> str:
    _, f, dt, ov = g
    return f + ("" if dt == "float64" else f"/{dt}") + ("" if ov == "none" else f" [{ov}]")


def _groups(rows: list[dict], scenario: str) -> dict:
    out: dict = {}
    for r in rows:
        if r["scenario"] == scenario and r.get("ok"):
            out.setdefault(group_key(r), []).append(r)
    return out


def _anees_figure(scenario: str, groups: dict, store, path: Path) -> bool:
    from estimator.smoothing.consistency import chi2_bounds

    plt = _plt()
    fig, axes = plt.subplots(len(SUBSETS), 1, figsize=(9, 8), sharex=True)
    drawn = False
    for g, rows in groups.items():
        series = [s for s in (store.load_series(r["key"]) for r in rows) if s is not None and "nees_t_s" in s]
        if not series or any(s["nees_t_s"].shape != series[0]["nees_t_s"].shape for s in series):
            continue
        t = series[0]["nees_t_s"]
        for ax, subset in zip(axes, SUBSETS, strict=True):
            dof = int(series[0][f"nees_dof_{subset}"])
            a = np.nanmean(np.stack([s[f"nees_{subset}"] for s in series]), axis=0) / dof
            line, = ax.plot(t, a, lw=0.9, label=f"{_label(g)} ({dof} dof)")
            lo, hi = chi2_bounds(dof, len(series))
            ax.fill_between(t, lo / dof, hi / dof, color=line.get_color(), alpha=0.12)
            drawn = True
    if drawn:
        for ax, subset in zip(axes, SUBSETS, strict=True):
            ax.set_yscale("log")
            ax.set_ylabel(f"ANEES/dof {subset}")
            ax.axhline(1.0, color="k", lw=0.5)
            ax.legend(fontsize=7, loc="upper right")
        axes[-1].set_xlabel("horizon time (s)")
        fig.suptitle(f"{scenario}: ANEES against time, 95 % χ² band for the run count")
        fig.tight_layout()
        _save_png(fig, path)
    plt.close(fig)
    return drawn


def _envelope_figure(scenario: str, groups: dict, store, path: Path) -> bool:
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.5), sharex=True)
    names = (("att_err_deg", "sig_att_deg", ("roll", "pitch", "yaw"), "°"),
             ("pos_err_m", "sig_pos_m", ("north", "east", "down"), "m"))
    drawn = False
    for g, rows in groups.items():
        series = [s for s in (store.load_series(r["key"]) for r in rows) if s is not None]
        if not series or any(s["t_s"].shape != series[0]["t_s"].shape for s in series):
            continue
        t = series[0]["t_s"]
        for row_axes, (err, sig, axes_names, unit) in zip(axes, names, strict=True):
            e = np.stack([s[err] for s in series])
            rms = np.sqrt(np.nanmean(e * e, axis=0))
            s3 = 3.0 * np.nanmean(np.stack([s[sig] for s in series]), axis=0)
            for k, ax in enumerate(row_axes):
                line, = ax.plot(t, rms[:, k], lw=0.9, label=f"{_label(g)} RMS")
                ax.plot(t, -rms[:, k], lw=0.9, color=line.get_color())
                ax.plot(t, s3[:, k], lw=0.7, ls="--", color=line.get_color())
                ax.plot(t, -s3[:, k], lw=0.7, ls="--", color=line.get_color())
                ax.set_title(f"{axes_names[k]} ({unit})", fontsize=9)
            drawn = True
    if drawn:
        axes[0][0].legend(fontsize=7)
        for ax in axes[1]:
            ax.set_xlabel("time (s)")
        fig.suptitle(f"{scenario}: error RMS across runs (solid) and the filter's mean ±3σ (dashed)")
        fig.tight_layout()
        _save_png(fig, path)
    plt.close(fig)
    return drawn


def _box_figure(scenarios: list[str], rows: list[dict], path: Path) -> bool:
    plt = _plt()
    metrics = ("roll", "pitch", "yaw", "horizontal")
    fig, axes = plt.subplots(len(scenarios), len(metrics), figsize=(13, 3.2 * len(scenarios)), squeeze=False)
    drawn = False
    for i, sc in enumerate(scenarios):
        groups = _groups(rows, sc)
        for j, m in enumerate(metrics):
            data = [[v for v in (rmse_value(r, m) for r in rs) if v is not None] for rs in groups.values()]
            labels = [_label(g) for g in groups]
            if any(data):
                axes[i][j].boxplot(data, tick_labels=labels)
                axes[i][j].tick_params(axis="x", labelrotation=30, labelsize=7)
                drawn = True
            axes[i][j].set_title(f"{sc}: {m} RMSE ({'m' if m == 'horizontal' else '°'})", fontsize=9)
    if drawn:
        fig.tight_layout()
        _save_png(fig, path)
    plt.close(fig)
    return drawn


def write_figures(spec, rows: list[dict], store, out: Path) -> list[str]:
    """Write the PNGs; returns the file names written."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)     # all-NaN epochs before alignment: gaps in the lines
        return _write_figures(spec, rows, store, out)


def _write_figures(spec, rows: list[dict], store, out: Path) -> list[str]:
    written = []
    names = [s.name for s in spec.scenarios]
    for sc in names:
        groups = _groups(rows, sc)
        if _anees_figure(sc, groups, store, out / f"anees_{sc}.png"):
            written.append(f"anees_{sc}.png")
        if _envelope_figure(sc, groups, store, out / f"envelope_{sc}.png"):
            written.append(f"envelope_{sc}.png")
    if _box_figure(names, rows, out / "rmse_box.png"):
        written.append("rmse_box.png")
    return written
