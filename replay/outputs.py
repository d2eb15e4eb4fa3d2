"""A replay's files: estimate.csv, reference.csv (the ``run`` columns), ekf2.csv (the log's EKF2 on the same
rows, when the reference is ground truth), compare.json, the attitude overlay PNG, and for ``--filter all``
the side-by-side table compare.md.

CSV cells are empty where a side has no value (before alignment, a quantity it does not give). compare.json
is strict JSON (NaN → null).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from firmware_sim.mav_params import write_param_file
from links.atomic_file import atomic_write, write_text

from .compare import quat_to_euler_deg

TRUTH_COLS = ["t_us", "roll_deg", "pitch_deg", "yaw_deg", "qw", "qx", "qy", "qz",
              "pn_m", "pe_m", "pd_m", "vn_mps", "ve_mps", "vd_mps"]
EST_COLS = TRUTH_COLS + ["sigma_roll_deg", "sigma_pitch_deg", "sigma_yaw_deg", "sigma_pn_m", "sigma_pe_m", "sigma_pd_m"]
REPLAY_FILES = ("compare.json", "estimate.csv", "reference.csv", "ekf2.csv", "attitude.png", "telemetry.tlog",
                "params.txt", "innovations.csv")
TABLE_FILE = "compare.md"


def clean(o):
    """Strict JSON: NaN / Inf → None, numpy scalars and arrays → Python numbers and lists."""
    if isinstance(o, dict):
        return {str(k): clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return clean(o.tolist())
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, float | np.floating):
        f = float(o)
        return f if math.isfinite(f) else None
    return o


def write_csv(path: Path, cols: list[str], t_us: np.ndarray, data: np.ndarray) -> None:
    lines = [",".join(cols)]
    for i in range(len(t_us)):
        lines.append(str(int(t_us[i])) + "," + ",".join("" if not math.isfinite(v) else f"{v:.9g}" for v in data[i]))
    write_text(path, "\n".join(lines) + "\n")


def _nan(n: int, k: int) -> np.ndarray:
    return np.full((n, k), np.nan)


def write_replay(res, out_dir: Path, plot: bool = True) -> None:
    out_dir = Path(out_dir)
    n = len(res.t_us)
    est, ref = res.est, res.ref
    e_deg = quat_to_euler_deg(est["q"])
    sig_deg = np.degrees(est["sig_e"])
    est_rows = np.column_stack([e_deg, est["q"], est["p"], est["v"], sig_deg, est["sig_p"]])
    write_csv(out_dir / "estimate.csv", EST_COLS, res.t_us, est_rows)
    ref_rows = np.column_stack([quat_to_euler_deg(ref["q"]), ref["q"], ref.get("p", _nan(n, 3)),
                                ref.get("v", _nan(n, 3))])
    write_csv(out_dir / "reference.csv", TRUTH_COLS, res.t_us, ref_rows)
    if res.ekf2 is not None:            # the onboard estimate beside ours, for report.html's overlay
        e = res.ekf2
        write_csv(out_dir / "ekf2.csv", TRUTH_COLS, res.t_us,
                  np.column_stack([quat_to_euler_deg(e["q"]), e["q"], e.get("p", _nan(n, 3)), e.get("v", _nan(n, 3))]))
    write_text(out_dir / "compare.json", json.dumps(clean(res.compare), indent=1, allow_nan=False) + "\n")
    write_param_file(out_dir / "params.txt", res.fw_report["telemetry"]["params"])
    if res.innovations is not None:
        res.innovations.write_csv(out_dir / "innovations.csv")
    if plot:
        write_overlay(res, out_dir / "attitude.png")


def write_overlay(res, path: Path) -> None:
    """Roll, pitch, yaw of our filter over the reference (and EKF2 when the reference is ground truth)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.t_us * 1e-6
    series = [(res.compare["filter"], quat_to_euler_deg(res.est["q"]), "C0"),
              (res.compare["reference"], quat_to_euler_deg(res.ref["q"]), "k")]
    if res.ekf2 is not None:
        series.append(("ekf2", quat_to_euler_deg(res.ekf2["q"]), "C3"))
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for k, (ax, name) in enumerate(zip(axes, ("roll", "pitch", "yaw"), strict=True)):
        for label, e, color in series:
            ax.plot(t, e[:, k], color=color, lw=0.9, label=label)
        ax.set_ylabel(f"{name} (deg)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"{res.compare['log']}: {res.compare['filter']} vs {res.compare['reference']}")
    axes[-1].set_xlabel("firmware time (s)")
    fig.tight_layout()
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)


def _fmt(v, digits: int = 3) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def write_table(compares: list[dict], path: Path) -> str:
    """compare.md: one row per filter (and EKF2 against ground truth once, when there is one)."""
    head = ("| filter | reference | roll RMS ° | pitch RMS ° | yaw RMS ° | horiz. pos RMS m | rows | "
            "mean NIS per sensor |\n|---|---|---|---|---|---|---|---|")
    lines = [f"# Replay of {compares[0]['log']}", "", head]

    def row(name, c, ref):
        nis = ", ".join(f"{k} {_fmt(v.get('nis_mean'), 2)}" for k, v in c.get("sensors", {}).items())
        return (f"| {name} | {ref} | {_fmt(c['roll_rms_deg'])} | {_fmt(c['pitch_rms_deg'])} | "
                f"{_fmt(c['yaw_rms_deg'])} | {_fmt(c.get('position_horizontal_rms_m'))} | {c['samples']} | {nis} |")

    for c in compares:
        lines.append(row(c["filter"], c, c["reference"]))
    if "ekf2_vs_reference" in compares[0]:
        lines.append(row("ekf2 (onboard)", compares[0]["ekf2_vs_reference"], compares[0]["reference"]))
    notes = sorted({n for c in compares for n in c.get("notes", [])})
    if notes:
        lines += ["", *[f"- {n}" for n in notes]]
    text = "\n".join(lines) + "\n"
    write_text(path, text)
    return text
