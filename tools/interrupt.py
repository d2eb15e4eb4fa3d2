"""Ctrl-C or SIGTERM during a run: end the loop at the next tick and keep what was simulated.

Exit codes follow the shell's 128 + signal number: 130 for SIGINT (Ctrl-C), 143 for SIGTERM.
"""

from __future__ import annotations

import signal
import threading


class SignalAbort(KeyboardInterrupt):
    """A signal that ends the command at once (before the loop, or a second signal): exit ``128 + signum``."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)
        self.exit_code = 128 + int(signum)


class StopOnSignal:
    """SIGINT or SIGTERM during a run's loop ends the loop before the next tick, so that the outputs
    cover what was simulated (the CLI exits ``exit_code``: 130 or 143); before the loop (input checks,
    start-up, compiling), or a second time, it aborts with :class:`SignalAbort` (a KeyboardInterrupt).
    One that comes after the loop, while the outputs are written, is noted (``stopped``) and the
    writing finishes.

    Use as a context manager around the whole command with ``stop = this.requested``: the loop asks
    it before every tick (a call, an attribute store and a read: well under 1 µs against a tick's tens
    of µs), and its first call marks the loop as started. ``stopped`` tells the caller that a signal
    came. Outside the main thread (no signal handlers there) it does nothing.
    """

    def __init__(self, signals=(signal.SIGINT, signal.SIGTERM)):
        self.stopped = False
        self.signum: int | None = None
        self._signals = tuple(signals)
        self._in_loop = False
        self._old: dict = {}

    @property
    def exit_code(self) -> int:
        """128 + the signal that stopped the run (130 for SIGINT, 143 for SIGTERM); 0 if none did."""
        return 128 + self.signum if self.signum is not None else 0

    @property
    def signame(self) -> str:
        """``SIGINT`` / ``SIGTERM``: the signal that stopped the run ("" if none did)."""
        return signal.Signals(self.signum).name if self.signum is not None else ""

    def requested(self) -> bool:
        self._in_loop = True
        return self.stopped

    def _on_signal(self, signum, frame) -> None:
        if self.stopped or not self._in_loop:
            raise SignalAbort(signum)
        self.stopped = True
        self.signum = int(signum)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in self._signals:
                self._old[s] = signal.signal(s, self._on_signal)
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old = {}


class StopOnCtrlC(StopOnSignal):
    """:class:`StopOnSignal` for SIGINT only (a campaign: SIGTERM keeps its default and ends the process)."""

    def __init__(self):
        super().__init__((signal.SIGINT,))
