"""What every report.html figure shares: the Agg backend, one figure → one ``data:image/png;base64`` URI.

A page figure is a :class:`PageFigure`: its element id (``fig-<name>``), a title, the PNG as a data URI
and a caption. Figures are drawn at a small DPI (the page is read on a screen) and closed at once.
"""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass

import numpy as np

DPI = 80
MAX_POINTS = 4000          # a longer series is thinned to this many points per line (the page stays small)


@dataclass
class PageFigure:
    id: str                # element id, "fig-<name>"
    title: str
    uri: str               # data:image/png;base64,...
    caption: str = ""


def plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot


def to_uri(fig) -> str:
    """Render ``fig`` to PNG, close it, return the data URI."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    plt().close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def page_figure(name: str, title: str, fig, caption: str = "") -> PageFigure:
    return PageFigure(f"fig-{name}", title, to_uri(fig), caption)


def thin(n: int) -> slice:
    """Every k-th row so that at most MAX_POINTS of ``n`` are drawn."""
    return slice(0, None, max(1, -(-n // MAX_POINTS)))


def finite_any(*arrays) -> bool:
    return any(a is not None and np.isfinite(np.asarray(a, float)).any() for a in arrays)


def fixed_margins(fig, left_in: float = 0.9, right_in: float = 0.2, bottom_in: float = 0.55, top_in: float = 0.45,
                  hspace: float = 0.25) -> None:
    """Margins in inches for a figure of stacked time-series panels: tight_layout's cost (an extra draw of
    every tick label) without its benefit when the labels are short numbers."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left_in / w, right=1 - right_in / w, bottom=bottom_in / h, top=1 - top_in / h,
                        hspace=hspace)
