"""Ctrl-C during a run: end the loop and keep what was simulated, rather than lose everything."""

from __future__ import annotations

import signal
import threading


class StopOnCtrlC:
    """Ctrl-C during a run's loop ends the loop after the current block (1 s of simulation), so that
    the outputs cover what was simulated (the CLI exits 130); before the loop (start-up, compiling),
    or a second time, it aborts with KeyboardInterrupt as usual.

    Use as a context manager around ``run(cfg)`` with ``cfg.stop = this.requested``: the loop asks it
    once per block, and its first call marks the loop as started. ``stopped`` tells the caller that
    the run was cut short. Outside the main thread (no signal handlers there) it does nothing.
    """

    def __init__(self):
        self.stopped = False
        self._in_loop = False
        self._old = None

    def requested(self) -> bool:
        self._in_loop = True
        return self.stopped

    def _on_sigint(self, signum, frame) -> None:
        if self.stopped or not self._in_loop:
            raise KeyboardInterrupt
        self.stopped = True

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._on_sigint)
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None
