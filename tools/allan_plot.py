"""The Allan-deviation figure of ``kfsitl allan FILE``: gyro and accelerometer, one curve per axis, log-log.

Each axis's measured overlapping Allan deviation with its fitted −½ (white noise, N at τ = 1 s) and +½ (rate
random walk, K at τ = 3 s) lines, in the report's units (gyro °/s, accelerometer µg; the curves are plotted in
the units of B). A matplotlib figure on the Agg backend, written as PNG.
"""

from __future__ import annotations

from pathlib import Path

COLOURS = {"x": "tab:red", "y": "tab:green", "z": "tab:blue"}


def plot_allan(rep: dict, path: Path) -> Path:
    """Write the figure of a :func:`tools.allan_cli.file_report` dict to ``path``; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from hil.sensors import DEG, G0

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    for ax, sensor, unit, scale, n_to, k_to in (
            (axes[0], "gyro", "°/s", 1.0 / DEG, 1.0, 1.0),              # N °/s/√Hz, K °/s/√s: already °/s
            (axes[1], "accel", "µg", 1e6 / G0, 1.0, 1e6 / G0)):          # N µg/√Hz; K m/s²/√s → µg/√s
        for r in rep[sensor]:
            t = np.asarray(r["taus_s"])
            ad = np.asarray(r["adev"]) * scale
            c = COLOURS[r["axis"]]
            ax.loglog(t, ad, "-", color=c, label=f"{r['axis']}  N {r['N']:.3g}" +
                      ("" if r["K"] is None else f"  K {r['K']:.3g}"))
            ax.loglog(t, r["N"] * n_to / np.sqrt(t), ":", color=c, lw=0.8)
            if r["K"] is not None:
                ax.loglog(t, r["K"] * k_to * np.sqrt(t / 3.0), "--", color=c, lw=0.8)
        ax.set_title(f"{sensor}: overlapping Allan deviation ({unit})")
        ax.set_xlabel("τ (s)")
        ax.set_ylabel(f"σ(τ) ({unit})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    a, b = rep["stretch_s"]
    fig.suptitle(f"{Path(rep['file']).name}: static stretch {a:.1f}–{b:.1f} s at {rep['rate_hz']:.0f} Hz "
                 "(dotted: −½ white noise, dashed: +½ rate random walk)", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
