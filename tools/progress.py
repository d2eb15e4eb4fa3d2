"""The progress bar every long ``kfsitl`` command shares (run, replay, campaign, bench, allan).

One object, :class:`ProgressBar`: a ``rich`` live bar on stdout showing work done / total, the ETA and
the real-time factor so far (simulated seconds per wall second). It is a context manager; the work
reports to it with :meth:`ProgressBar.update` (or :meth:`ProgressBar.on_block`, the
``RunConfig.progress`` / ``ReplayOptions.progress`` hook: ``callable(done_s, total_s)`` once per block).

When it is shown is decided once, by :func:`bar_enabled`: never with ``--quiet``, never when stdout is
not a terminal (piped or redirected output gets no control codes at all), never on ``TERM=dumb``.
``NO_COLOR`` only drops the colours (rich honours it). The bar is transient, like pip's: it is erased
when the work ends, so what the command prints afterwards (the summary) is the same text as without it.
A disabled bar does nothing and costs one attribute test per call.

Rates are measured from the bar's first :meth:`update` (the loops report once before their first block),
so start-up and compiling are not charged to the real-time factor or the ETA.
"""

from __future__ import annotations

import os
import sys
import time

REFRESH_PER_S = 2.0          # one refresh costs ~0.7 ms of CPU (rich): 0.14 % of a core at 2 Hz


def bar_enabled(quiet: bool, stream=None) -> bool:
    """Whether a command shows its bar: not ``quiet``, ``stream`` (default stdout) a terminal, TERM not dumb."""
    if quiet or os.environ.get("TERM", "") == "dumb":
        return False
    stream = sys.stdout if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):        # a closed or non-file stream
        return False


def realtime_factor(sim_s: float, wall_s: float) -> float | None:
    """Simulated seconds per wall second; None before there is anything to divide."""
    return sim_s / wall_s if wall_s > 0.0 and sim_s > 0.0 else None


def eta_s(left: float, done: float, wall_s: float) -> float | None:
    """Wall seconds for ``left`` units at the mean rate so far (``done`` units in ``wall_s``); None before any."""
    if done <= 0.0 or wall_s <= 0.0:
        return None
    return max(0.0, left) * wall_s / done


def format_eta(s: float | None) -> str:
    """``ETA m:ss`` (``h:mm:ss`` from an hour), ``ETA --:--`` when unknown."""
    if s is None:
        return "ETA --:--"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"ETA {h}:{m:02d}:{sec:02d}" if h else f"ETA {m}:{sec:02d}"


def format_rtf(x: float | None) -> str:
    """``RTF 4.25×`` / ``RTF 42.5×`` / ``RTF 425×`` (three significant figures), ``RTF --`` when unknown."""
    if x is None:
        return "RTF --"
    return f"RTF {x:.3g}×" if x < 1000.0 else f"RTF {x:.0f}×"


def format_done(done: float, total: float, unit: str) -> str:
    """``12.0/20.0 s`` for simulated seconds, ``3/10 runs`` for counted units."""
    if unit == "s":
        return f"{done:.1f}/{total:.1f} s"
    return f"{done:.0f}/{total:.0f} {unit}"


def status_text(done: float, total: float, unit: str, wall_s: float, rate_done: float, rate_sim_s: float | None,
                note: str = "") -> str:
    """The text beside the bar: done / total, a note, the ETA and the RTF.

    ``rate_done`` units and ``rate_sim_s`` simulated seconds were done in the last ``wall_s`` wall seconds (since
    the bar's first report): the ETA and the RTF are those mean rates. ``rate_sim_s`` None: work that simulates
    nothing (a kernel benchmark), no RTF.
    """
    parts = [format_done(done, total, unit)]
    if note:
        parts.append(note)
    parts.append(format_eta(eta_s(total - done, rate_done, wall_s)))
    if rate_sim_s is not None:
        parts.append(format_rtf(realtime_factor(rate_sim_s, wall_s)))
    return "  ".join(parts)


class ProgressBar:
    """A transient bar for ``total`` units of work (``unit`` "s": simulated seconds; else a count, e.g. "runs").

    ``update(done, sim_s=None, note=None)``: ``done`` units so far (absolute), ``sim_s`` simulated seconds so
    far (default ``done`` when the unit is seconds, else 0). ``rtf`` False: work that simulates nothing, no RTF
    shown. ``enabled`` False: every call is a no-op.
    """

    def __init__(self, label: str, total: float, enabled: bool, unit: str = "s", rtf: bool = True):
        self.label, self.total, self.unit, self.enabled, self.rtf = label, float(total), unit, enabled, rtf
        self._live = None
        self._t0 = None               # wall clock and amounts at the first update
        self._done0 = self._sim0 = 0.0
        self.done = self.sim_s = 0.0
        self.note = ""

    # ---- lifecycle ----
    def __enter__(self) -> ProgressBar:
        if self.enabled:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn

            # what the command prints while the bar is up goes above it, as printed: no wrapping, markup or
            # highlighting; stderr only when it is the terminal too (else it stays where the user sent it)
            console = Console(file=sys.stdout, soft_wrap=True, markup=False, emoji=False, highlight=False)
            self._live = Progress(TextColumn(self.label), BarColumn(), _status_column(self), console=console,
                                  transient=True, refresh_per_second=REFRESH_PER_S, redirect_stdout=True,
                                  redirect_stderr=bar_enabled(False, sys.stderr))
            self._task = self._live.add_task(self.label, total=max(self.total, 1e-9))
            self._live.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None

    # ---- reports ----
    def update(self, done: float, sim_s: float | None = None, note: str | None = None) -> None:
        if self._live is None:
            return
        sim = (done if self.unit == "s" else 0.0) if sim_s is None else sim_s
        if self._t0 is None:
            self._t0, self._done0, self._sim0 = time.perf_counter(), done, sim
        self.done, self.sim_s = done, sim
        if note is not None:
            self.note = note
        self._live.update(self._task, completed=done)

    def on_block(self, done_s: float, total_s: float) -> None:
        """The run and replay loops' per-block hook (``RunConfig.progress``): simulated seconds done / total."""
        if self._live is None:
            return
        if total_s != self.total:
            self.total = float(total_s)
            self._live.update(self._task, total=max(self.total, 1e-9))
        self.update(done_s)

    def text(self) -> str:
        """The status text as it stands (what the bar shows beside itself)."""
        wall = time.perf_counter() - self._t0 if self._t0 is not None else 0.0
        return status_text(self.done, self.total, self.unit, wall, self.done - self._done0,
                           self.sim_s - self._sim0 if self.rtf else None, self.note)


def _status_column(bar: ProgressBar):
    """A rich column that shows ``bar.text()`` (rich imported here: a silent command never loads it)."""
    from rich.progress import ProgressColumn
    from rich.text import Text

    class StatusColumn(ProgressColumn):
        def render(self, task) -> Text:
            return Text(bar.text())

    return StatusColumn()
