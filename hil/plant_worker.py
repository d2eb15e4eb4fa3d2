"""The plant in its own process, a block ahead of the firmware (as PX4 SITL runs its simulator).

The plant is open loop: JSBSim's own autopilot (or our multirotor controller, which reads the
plant's own truth) flies it, and nothing the firmware computes feeds back into it. Its truth
therefore depends on the scenario, the tick and the seed only, and the firmware may consume it
from another process without changing a single bit of any result. Running it there puts JSBSim
(~20 µs of a ~70 µs tick on this host) on the machine's second core, in parallel with the
firmware, like PX4's SITL where the simulator is a separate process stepped in lockstep.

``PlantWorker`` has the interface the run loop uses (``start()``, ``step_block(n)`` →
:class:`~hil.truth.TruthBlock`). The worker steps the same ``make_plant`` object in the block
sizes the run asks for (``block_sizes``, known in advance), and pipes each block as a dict of
arrays. The pipe's kernel buffer (64 KiB, a third of a block) is the backpressure: the worker
is at most about one block ahead. An error in the worker (JSBSim stops, the model fails to
load) comes back as a ``RuntimeError`` with the worker's message; the worker is terminated
when the plant is closed or garbage collected.

``mode``: ``"process"`` (the worker), ``"inline"`` (the plant in this process, as before), or
``"auto"``: the worker when this process may use two or more CPUs.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path

from .truth import TruthBlock

MODES = ("auto", "process", "inline")
_FIELDS = tuple(f.name for f in fields(TruthBlock))
_REPO = str(Path(__file__).resolve().parents[1])


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def resolve_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"plant mode must be one of {', '.join(MODES)}, got {mode!r}")
    if mode == "auto":
        return "process" if _cpus() >= 2 else "inline"
    return mode


def _worker_main(args_in, out) -> None:
    """Build, start and step the plant; pickle ``(tag, payload, ns)`` records to ``out``.

    ``("started", None, 0)``, then ``("block", {field: array}, step_ns)`` per block, then
    ``("done", cpu_s, 0)``; any exception ends the stream with ``("error", message, 0)``.
    """
    dump = pickle.dump
    try:
        sc, dt_us, seed, block_sizes = pickle.load(args_in)
        from .vehicle import make_plant

        plant = make_plant(sc, dt_us, seed)
        plant.start()
        dump(("started", None, 0), out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()
        clock = time.perf_counter_ns
        for n in block_sizes:
            c0 = clock()
            tb = plant.step_block(n)
            dump(("block", {k: getattr(tb, k) for k in _FIELDS}, clock() - c0), out, protocol=pickle.HIGHEST_PROTOCOL)
            out.flush()
        dump(("done", time.process_time(), 0), out)
        out.flush()
    except (BrokenPipeError, EOFError):      # the run went away: nothing left to tell
        return
    except Exception as e:                   # noqa: BLE001 — forwarded to the run, which raises it
        try:
            dump(("error", f"{type(e).__name__}: {e}", 0), out)
            out.flush()
        except OSError:
            pass


class PlantWorker:
    """``make_plant(sc, dt_us, seed)`` stepped in a worker process; blocks of ``block_sizes``, in order.

    The worker is a fresh interpreter (``python -m hil.plant_worker``), not a fork: this process
    may run numba, zenoh or socket threads that a fork would copy in an undefined state, and
    multiprocessing's spawn would re-import the caller's ``__main__``.
    """

    def __init__(self, sc: dict, dt_us: int, seed: int, block_sizes: list[int]):
        self._args = (dict(sc), int(dt_us), int(seed), [int(n) for n in block_sizes])
        self._sizes = list(self._args[3])
        self._next = 0
        self._proc = None
        self._rd = None
        self._started = False
        self.step_ns = 0          # the worker's host time in step_block (on its own core)
        self.worker_cpu_s = 0.0   # the worker's CPU time, known once the last block is read

    def start(self) -> None:
        """Launch the worker (it loads and trims the model while this process goes on)."""
        r, w = os.pipe()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (_REPO, os.environ.get("PYTHONPATH")) if p)}
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", "hil.plant_worker", str(w)], stdin=subprocess.PIPE,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, pass_fds=(w,),
                                          env=env, cwd=_REPO)
        finally:
            os.close(w)
        self._rd = os.fdopen(r, "rb", buffering=1 << 20)
        pickle.dump(self._args, self._proc.stdin)
        self._proc.stdin.close()

    def _expect(self, kind: str):
        try:
            tag, payload, ns = pickle.load(self._rd)
        except (EOFError, pickle.UnpicklingError):
            code = self._proc.wait(timeout=5.0) if self._proc is not None else None
            self.close()
            raise RuntimeError(f"plant worker exited unexpectedly (exit code {code})") from None
        if tag == "error":
            self.close()
            raise RuntimeError(f"plant worker: {payload}")
        if tag != kind:
            self.close()
            raise RuntimeError(f"plant worker: expected {kind}, got {tag}")
        return payload, ns

    def wait_started(self) -> None:
        """Block until the worker has loaded and trimmed the model (start-up, not the loop's time)."""
        if self._rd is None:
            raise RuntimeError("plant worker is not running (start() it first)")
        if not self._started:
            self._expect("started")
            self._started = True

    def step_block(self, n: int) -> TruthBlock:
        self.wait_started()
        if self._next >= len(self._sizes) or n != self._sizes[self._next]:
            raise ValueError(f"plant worker was started for {len(self._sizes)} blocks; block {self._next} "
                             f"of {n} ticks asked")
        payload, ns = self._expect("block")
        self._next += 1
        self.step_ns += ns
        if self._next == len(self._sizes):
            self.worker_cpu_s, _ = self._expect("done")
            self.close()
        return TruthBlock(**payload)

    def close(self) -> None:
        if self._rd is not None:
            self._rd.close()
            self._rd = None
        if self._proc is not None:
            if self._next < len(self._sizes):      # stopped early: the worker may be blocked on the pipe
                self._proc.kill()
            try:
                self._proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=5.0)
            self._proc = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 — interpreter shutdown
            pass


def open_plant(sc: dict, dt_us: int, seed: int, block_sizes: list[int], mode: str = "auto"):
    """The run's plant, started: in a worker process or inline (``mode``, see the module docstring)."""
    if resolve_mode(mode) == "process":
        plant = PlantWorker(sc, dt_us, seed, block_sizes)
    else:
        from .vehicle import make_plant

        plant = make_plant(sc, dt_us, seed)
    plant.start()
    return plant


if __name__ == "__main__":
    # a terminal's Ctrl-C reaches the whole process group, and so does a SIGTERM sent to the group (a
    # service manager's stop): the run ends its loop and closes (kills) this worker itself, and a worker
    # dying under it mid-block would turn that into a crash. A run killed outright closes the pipe: the
    # worker's next write fails and it ends (BrokenPipeError above).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with os.fdopen(int(sys.argv[1]), "wb", buffering=1 << 20) as _out:
        _worker_main(sys.stdin.buffer, _out)
