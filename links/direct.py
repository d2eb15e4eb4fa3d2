"""Direct link: a point-to-point wire (SPI/I²C-like) into a receive FIFO, with fixed latency and seeded jitter.

Messages are delivered in sim time: ``send(t_send_us, msg)`` puts the message in the receiver's
FIFO at ``t_send + latency + jitter`` (jitter ≥ 0, uniform, integer µs, from the link's own RNG
stream); ``receive(t_now_us)`` drains every message that has arrived by then, oldest first, as an
IMU driver reads its sensor's FIFO. Their arrival times are left in ``last_arrival_us`` (same
order) for latency profiling.

FIFO jitter: a sample that arrives after the reader's tick waits for the next read, so with
latency + jitter beyond a read period some reads find the FIFO empty and the next finds two
samples. Each keeps its own sample time (a FIFO sensor's samples are stamped from its output data
rate), so the filter's ``dt`` never sees the read jitter. ``fifo`` counts reads, empty reads and
the deepest read. A wire keeps order: a message never overtakes the one before it, which is why a
deque (arrival times non-decreasing) is enough. Nothing is lost on this link.
"""

from __future__ import annotations

from collections import deque

import numpy as np

_EMPTY: list = []     # returned (never mutated) by reads that find nothing


class DirectLink:
    def __init__(self, name: str, latency_us: int = 0, jitter_us: int = 0, rng: np.random.Generator | None = None):
        if latency_us < 0 or jitter_us < 0:
            raise ValueError(f"link {name}: latency and jitter must be ≥ 0 µs")
        self.name = name
        self.latency_us = int(latency_us)
        self.jitter_us = int(jitter_us)
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._fifo: deque = deque()
        self._last_arrival = 0
        self.last_arrival_us: list[int] = _EMPTY
        self.stats = {"sent": 0, "delivered": 0, "dropped": 0, "corrupted": 0, "rejected": 0,
                      "retransmitted": 0, "late": 0}
        self.fifo = {"reads": 0, "empty_reads": 0, "max_depth": 0}

    def send(self, t_send_us: int, msg) -> None:
        t_arr = t_send_us + self.latency_us
        if self.jitter_us:
            t_arr += int(self._rng.integers(0, self.jitter_us + 1))
        if t_arr < self._last_arrival:        # in order on the wire
            t_arr = self._last_arrival
        self._last_arrival = t_arr
        self._fifo.append((t_arr, msg))
        self.stats["sent"] += 1

    def send_block(self, t_send_us: list[int], msgs: list) -> None:
        """``send`` for each (time, message) pair, in order: the same arrivals, the same RNG draws."""
        if len(t_send_us) != len(msgs):
            raise ValueError(f"link {self.name}: {len(t_send_us)} times for {len(msgs)} messages")
        lat = self.latency_us
        arrivals = [t + lat for t in t_send_us]
        if (self.jitter_us or (arrivals and arrivals[0] < self._last_arrival)
                or any(b < a for a, b in zip(arrivals, arrivals[1:], strict=False))):
            for t, m in zip(t_send_us, msgs, strict=True):     # jitter or reordering: one by one
                self.send(t, m)
            return
        if arrivals:
            self._last_arrival = arrivals[-1]
        self._fifo.extend(zip(arrivals, msgs, strict=True))
        self.stats["sent"] += len(msgs)

    def receive(self, t_now_us: int) -> list:
        fifo = self._fifo
        fs = self.fifo
        fs["reads"] += 1
        if not fifo or fifo[0][0] > t_now_us:
            fs["empty_reads"] += 1
            self.last_arrival_us = _EMPTY
            return _EMPTY
        if len(fifo) == 1 or fifo[1][0] > t_now_us:       # one sample: the usual 1 kHz read
            t_arr, msg = fifo.popleft()
            self.last_arrival_us = [t_arr]
            self.stats["delivered"] += 1
            if not fs["max_depth"]:
                fs["max_depth"] = 1
            return [msg]
        out = []
        arr = self.last_arrival_us = []
        while fifo and fifo[0][0] <= t_now_us:
            t_arr, msg = fifo.popleft()
            out.append(msg)
            arr.append(t_arr)
        n = len(out)
        if n > fs["max_depth"]:
            fs["max_depth"] = n
        self.stats["delivered"] += n
        return out

    def pending(self) -> int:
        return len(self._fifo)
