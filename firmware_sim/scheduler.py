"""Deterministic scheduler: a virtual clock in integer µs and a fixed-order task table.

Each task runs when ``(t_us - offset_us) % period_us == 0``, in the order it was added, unless it
has a ``due`` callable (``add(..., due=...)``: the sim time of its next work, e.g. the telemetry stream
table's next message) and that time is still ahead: a task that would find nothing to do is not called
(counted in ``idle``; it costs one ``due()`` call instead of a timed run). Every run is timed with
``perf_counter_ns``; timings never influence what is computed, so a run is
reproducible whatever the host does. Two pacings share this code: lockstep (as fast as
possible) and real time (sleep until the wall clock catches up; never skip work).

Emulated target timing
    A frame is one tick (1 ms). Within a frame the tasks run back to back, so a task's emulated
    start is the tick time plus ``K ×`` the host time spent since the frame began, where ``K`` is
    ``target_scale`` (``--target-scale``): "the target is K times slower than this host".
    ``emulated_now_us()`` gives that clock to the latency probes. Overruns (a task's scaled
    duration over its budget; a frame's scaled total over the tick period) and the CPU load per
    frame are counted from the recorded host durations when the report is made, so they never
    change what is computed.

    The approximation: a Python-hosted task × K is not a microcontroller. The interpreter's
    overhead, caches and the host's other load all scale by the same K, and preemption by
    interrupts is not modelled. The figures rank tasks and catch regressions; they do not
    predict a given MCU's timing.

Host durations are integer ns internally (``array('q')``, appended without allocation per run)
and reported as float µs. One clock read per task: a task's duration runs from the end of the
previous task in the frame (or the frame start) to its own end, so the few tens of ns of
dispatch between tasks are charged to the task that follows.

Dispatch: the due tasks of every tick within the hyperperiod (the least common multiple of the
periods) are listed once when the run starts, so a tick costs one list lookup instead of one
modulo test per task.
"""

from __future__ import annotations

import math
import time
from array import array
from dataclasses import dataclass, field

import numpy as np


def _pct(d: np.ndarray) -> dict:
    if d.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(d, 50)), "p99": float(np.percentile(d, 99)), "max": float(d.max())}


@dataclass
class Task:
    name: str
    period_us: int
    fn: object
    offset_us: int = 0
    budget_us: float | None = None
    due: object = None           # callable () -> sim time µs of the next work (None: every slot is run)
    idle: int = 0                # slots skipped because nothing was due
    durations_ns: array = field(default_factory=lambda: array("q"))
    starts_ns: array = field(default_factory=lambda: array("q"))   # host ns from the frame start

    def stats_us(self, target_scale: float = 1.0, frame_us: float | None = None) -> dict:
        """p50/p99/max of the scaled duration (µs), start offset and jitter, overruns and load.

        ``budget_us`` None: overruns are counted against the frame period ``frame_us``.
        ``load_pct`` is the task's share of the CPU over the run, in % of the frame time; ``runs`` counts
        the runs, ``idle`` the slots skipped with nothing due (a task with ``due``).
        """
        k = float(target_scale)
        d = np.frombuffer(self.durations_ns, dtype=np.int64) * (k / 1000.0)
        s = np.frombuffer(self.starts_ns, dtype=np.int64) * (k / 1000.0)
        out = {**_pct(d), "runs": int(d.size), "idle": int(self.idle)}
        limit = self.budget_us if self.budget_us is not None else frame_us
        out["budget_us"] = self.budget_us
        out["overruns"] = int(np.count_nonzero(d > limit)) if (limit is not None and d.size) else 0
        if s.size:
            p50 = float(np.percentile(s, 50))
            out["start_offset_p50_us"] = p50
            out["start_jitter_us"] = float(np.percentile(s, 99)) - p50
        else:
            out["start_offset_p50_us"] = out["start_jitter_us"] = None
        slots = d.size + self.idle
        out["load_pct"] = (float(d.sum()) / (slots * self.period_us) * 100.0) if d.size else 0.0
        return out


class Scheduler:
    def __init__(self, tick_us: int = 1000, realtime: bool = False, target_scale: float = 1.0):
        if tick_us <= 0:
            raise ValueError("tick must be positive")
        if not (target_scale > 0):
            raise ValueError(f"target scale must be > 0, got {target_scale!r}")
        self.tick_us = tick_us
        self.realtime = realtime
        self.target_scale = float(target_scale)
        self.tasks: list[Task] = []
        self.frame_ns = array("q")          # host ns of each whole frame (all tasks of one tick)
        self._wall0_ns: int | None = None
        self._t0_us = 0
        # the current frame, for the emulated clock (emulated_now_us; read by the firmware's 1 kHz path)
        self.clock = time.perf_counter_ns   # the host clock of every timing (ns)
        self.frame_t_us = 0                 # sim time of the frame
        self.frame_start_ns = 0             # host time at its start
        self._table: list[tuple] | None = None   # due tasks per tick of the hyperperiod (built on first tick)

    def add(self, name: str, rate_hz: float, fn, offset_us: int = 0, budget_us: float | None = None,
            due=None) -> Task:
        """Add a task; ``due``: a callable () -> the sim time (µs) of the task's next work, asked at each of
        its slots; the task runs only when that time has come (it must never be later than the task's next
        work, or that work is delayed)."""
        period = int(round(1e6 / rate_hz))
        if period % self.tick_us:
            raise ValueError(f"task {name}: period {period} µs is not a multiple of the {self.tick_us} µs tick")
        if any(t.name == name for t in self.tasks):
            raise ValueError(f"task {name!r} is already in the table")
        task = Task(name, period, fn, offset_us, budget_us, due)
        self.tasks.append(task)
        self._table = None
        return task

    def _build_table(self) -> list[tuple]:
        tick = self.tick_us
        hyper = 1
        for t in self.tasks:
            hyper = math.lcm(hyper, t.period_us // tick)
        return [tuple((t.fn, t.due, t, t.durations_ns.append, t.starts_ns.append) for t in self.tasks
                      if (k * tick - t.offset_us) % t.period_us == 0) for k in range(hyper)]

    @property
    def task_names(self) -> list[str]:
        return [t.name for t in self.tasks]

    def start(self, t0_us: int) -> None:
        """Anchor real-time pacing: sim time t0_us corresponds to 'now' on the wall clock."""
        self._wall0_ns = time.perf_counter_ns()
        self._t0_us = t0_us

    def pace(self, t_us: int) -> None:
        """In real time, sleep until the wall clock reaches sim time t_us. Lockstep: no-op."""
        if not self.realtime:
            return
        if self._wall0_ns is None:
            self.start(t_us)
            return
        target_ns = self._wall0_ns + (t_us - self._t0_us) * 1000
        ahead_ns = target_ns - time.perf_counter_ns()
        if ahead_ns > 200_000:
            time.sleep(ahead_ns * 1e-9)

    def tick(self, t_us: int) -> None:
        """Run the tasks due at ``t_us`` (a multiple of the tick) in table order, timing each."""
        table = self._table
        if table is None:
            table = self._table = self._build_table()
        if t_us % self.tick_us:
            raise ValueError(f"tick at {t_us} µs is off the {self.tick_us} µs grid")
        clock = self.clock
        f0 = t0 = clock()
        self.frame_t_us = t_us
        self.frame_start_ns = f0
        for fn, due, task, add_duration, add_start in table[(t_us // self.tick_us) % len(table)]:
            if due is not None and t_us < due():
                task.idle += 1            # nothing to do: not run, not timed (the check is charged to the next task)
                continue
            fn(t_us)
            t1 = clock()
            add_duration(t1 - t0)
            add_start(t0 - f0)
            t0 = t1
        self.frame_ns.append(t0 - f0)

    def emulated_now_us(self) -> float:
        """The emulated target's clock inside the current frame: tick time + K × host time since its start."""
        return self.frame_t_us + self.target_scale * (self.clock() - self.frame_start_ns) * 1e-3

    def timing_report(self) -> dict:
        k = self.target_scale
        return {t.name: t.stats_us(k, float(self.tick_us)) for t in self.tasks}

    def frame_report(self) -> dict:
        """CPU load per frame (scaled host time / tick period, %) and frame overruns (load > 100 %)."""
        load = np.frombuffer(self.frame_ns, dtype=np.int64) * (self.target_scale / 1000.0 / self.tick_us * 100.0)
        return {"frames": int(load.size), "target_scale": self.target_scale,
                "load_pct": _pct(load), "overruns": int(np.count_nonzero(load > 100.0))}
