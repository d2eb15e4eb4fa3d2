"""First-use compile notice: warm a filter's numba kernels before a run, visibly.

numba compiles a filter's kernels on their first use per filter and dtype in each checkout and
caches the machine code (``__pycache__``, or ``NUMBA_CACHE_DIR``); later runs load it in well
under a second. ``warm_kernels`` runs the filter's warm-up (``EstimatorTask.warmup``) and, only
if numba actually compiles something, tells the user on stderr::

    kfsitl: compiling kernels for eskf/float64 (first use only) …......... compiled in 14.2 s (43 kernels)

one dot per kernel as it finishes. A cold cache is detected exactly, not guessed: numba fires
its ``numba:compile`` event only on a cache miss (``Dispatcher.compile`` tries the disk cache
first), so a warm cache prints nothing. The kernels are compiled in this process before the run
starts, so the run's own warm-up finds them loaded and its "start-up" figure excludes the compile.

``python -m tools.compile_notice [FILTER [DTYPE]]`` warms one filter (``make setup``: the default).
"""

from __future__ import annotations

import sys
import time

from numba.core import event

DEFAULT_FILTER = "eskf"
DEFAULT_DTYPE = "float64"


class _CompileProgress(event.Listener):
    """Prints the notice at the first compile, a dot per compiled kernel; counts them."""

    def __init__(self, label: str, stream):
        self.label = label
        self.stream = stream
        self.n_done = 0
        self.t_first = None

    def on_start(self, ev) -> None:
        if self.t_first is None:
            self.t_first = time.perf_counter()
            if self.stream is not None:
                print(f"kfsitl: compiling kernels for {self.label} (first use only) …", end="",
                      file=self.stream, flush=True)

    def on_end(self, ev) -> None:
        self.n_done += 1
        if self.stream is not None:
            print(".", end="", file=self.stream, flush=True)


def warm_kernels(filter_name: str, dtype: str, quiet: bool = False, stream=None) -> float:
    """Compile (or load from numba's cache) every kernel ``filter_name`` uses in ``dtype``.

    Prints the notice to ``stream`` (default stderr) when something compiles, unless ``quiet``.
    Returns the seconds (wall) spent from the first compile to the end, 0.0 if all was cached.
    """
    import numpy as np

    from estimator.eskf.filter import EskfConfig
    from firmware_sim.estimator_task import EstimatorTask

    out = None if quiet else (stream if stream is not None else sys.stderr)
    progress = _CompileProgress(f"{filter_name}/{dtype}", out)
    with event.install_listener("numba:compile", progress):
        EstimatorTask(filter_name, np.dtype(dtype), EskfConfig()).warmup()
    if progress.t_first is None:
        return 0.0
    took_s = time.perf_counter() - progress.t_first
    if out is not None:
        print(f" compiled in {took_s:.1f} s ({progress.n_done} kernels)", file=out, flush=True)
    return took_s


def main(argv=None) -> int:
    from firmware_sim.estimator_task import FILTERS

    argv = sys.argv[1:] if argv is None else argv
    filter_name = argv[0] if argv else DEFAULT_FILTER
    dtype = argv[1] if len(argv) > 1 else DEFAULT_DTYPE
    if filter_name not in FILTERS or dtype not in ("float32", "float64") or len(argv) > 2:
        print(f"kfsitl: error: usage: python -m tools.compile_notice [FILTER [DTYPE]] "
              f"(FILTER one of {', '.join(sorted(FILTERS))}; DTYPE float32 or float64)", file=sys.stderr)
        return 2
    print(f"kfsitl: warming the numba kernel cache for {filter_name}/{dtype} (once per checkout)", flush=True)
    took_s = warm_kernels(filter_name, dtype)
    if took_s == 0.0:
        print(f"kfsitl: kernels for {filter_name}/{dtype} already cached", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
