"""Sensors from an external simulator over PX4's simulator interface (TCP 4560), as a link of the run.

PX4 SITL's simulator interface: the simulator (Gazebo Classic's MAVLink plugin, jMAVSim, a Simulink model, ...)
is the TCP **server**, by default on port 4560; the autopilot connects to it as a client, receives
``HIL_SENSOR`` (IMU, with mag and baro by their ``fields_updated`` bits) and ``HIL_GPS``, and answers every
sensor step with ``HIL_ACTUATOR_CONTROLS``. In lockstep the simulator advances one step per answer, and the
autopilot's clock is the ``time_usec`` of the sensor messages. ``Px4SimLink`` is that autopilot side as a link
with the interface of the other links (``receive(t_us)``, ``last_arrival_us``, ``port("imu")`` /
``port("sensors")``, ``send``, ``flush``, ``report``), built on ``links.hil_tcp.Px4SimulatorClient``.

Lockstep by the simulator's clock
    ``receive(t)`` (the first of the two ports polled at a tick) makes the simulator's clock reach ``t``:
    while the newest ``HIL_SENSOR`` IMU time is before ``t`` it answers that step with
    ``HIL_ACTUATOR_CONTROLS`` (``time_usec`` = the step's time; the bench's firmware has no control outputs,
    so the 16 controls are 0) and waits for the next step, at most ``wait_s`` of host time. A sample is
    handed out once the run's clock reaches its arrival time: its own ``time_usec`` for ``HIL_SENSOR``
    data, and the simulator time at which it came for ``HIL_GPS`` (a fix is sent after the receiver's
    latency but stamped with its sample time). A simulator that steps every 4 ms is answered at the first
    1 ms tick after each step, so it simply runs at its own step.

    A simulator whose clock starts more than 1 s away from the run's (e.g. at host time) gets a fixed
    offset, taken at its first step (``time_offset_us`` in the summary); every ``t_us`` is shifted by it.

Ground truth
    ``HIL_STATE_QUATERNION`` from the simulator (``links.hil_tcp.SimTruth``, on the run's time axis: the same
    offset applies) is kept for the composer: ``truth_at(t)`` returns the newest record at or before ``t``
    (None before the first), dropping older ones, so the composer can score against the simulator's truth
    (hil/external_truth.py). ``truth_received`` counts the records taken in; the summary's ``client`` holds
    ``truth_msgs`` / ``truth_rejected``.

Not deterministic by nature: the data come from another process. With a deterministic simulator in
lockstep the samples and their simulation arrival times are reproducible, but nothing here can prove it;
``late`` counts ticks whose sensor step did not come within ``wait_s``. After ``stall_after`` consecutive
timeouts, or when the simulator closes the connection, the link stops waiting (``stalled``,
``closed_by_simulator``) and the run goes on without sensor data. The samples the run's own plant sends
into this link are not used (counted in ``ignored``): the firmware sees only the external simulator.

``stats`` (report.json ``links.px4_sim``): ``sent`` samples decoded from the simulator's messages, ``delivered``
samples handed to the firmware, ``rejected`` frames the parser refused, ``late`` ticks whose step did not come in
time; ``dropped``, ``corrupted``, ``retransmitted`` are 0 (TCP). ``summary()`` adds samples per kind, the HIL
message counters, bytes in/out, actuator answers, ``ignored``, ``stalled``, ``time_offset_us``, host wait time.

Bounded: connect gives up after ``connect_timeout_s`` (``SimulatorLinkError``, one line); ``close()`` closes the
socket (idempotent).

Imports: stdlib, numpy, pymavlink and ``links`` only.
"""

from __future__ import annotations

import time
from collections import deque

from .hil_tcp import PX4_SIM_PORT, Px4SimulatorClient, SimulatorLinkError
from .messages import GnssFix, ImuSample
from .ports import SharedLink

__all__ = ["Px4SimLink", "parse_sim_address", "PX4_SIM_PORT"]

_STAT_KEYS = ("sent", "delivered", "dropped", "corrupted", "rejected", "retransmitted", "late")
_OFFSET_THRESHOLD_US = 1_000_000


def parse_sim_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``PORT`` (host 127.0.0.1) of the simulator's TCP server; ValueError names the problem."""
    s = str(text).strip()
    host, _, port = s.rpartition(":")
    host = host or "127.0.0.1"
    if not port.isdigit() or not 0 < int(port) < 65536 or not host.replace(".", "").replace("-", "").isalnum():
        raise ValueError(f"bad simulator address {text!r}: expected HOST:PORT, e.g. 127.0.0.1:{PX4_SIM_PORT}")
    return host, int(port)


class Px4SimLink(SharedLink):
    def __init__(self, name: str = "px4_sim", host: str = "127.0.0.1", port: int = PX4_SIM_PORT, *,
                 connect_timeout_s: float = 10.0, wait_s: float = 2.0, stall_after: int = 3,
                 gnss_speed_acc_mps: float = 0.3):
        if not (wait_s > 0 and stall_after >= 1):
            raise ValueError(f"link {name}: wait_s must be > 0 and stall_after >= 1")
        self.name = name
        self.wait_s = float(wait_s)
        self.stall_after = int(stall_after)
        self.client = Px4SimulatorClient(host, port, connect_timeout_s=connect_timeout_s,
                                         gnss_speed_acc_mps=gnss_speed_acc_mps)
        self.client.heartbeat()
        self._answered = -1               # raw simulator time of the last step answered
        self._offset = None
        self._t_synced = None
        self._timeouts = 0
        self._rx_imu: list = []           # (t_arrival, n, sample), not yet handed out
        self._rx_other: list = []
        self._n = 0
        self.stalled = False
        self.closed_by_simulator = False
        self.ignored = 0
        self.wait_host_s = 0.0
        self.last_arrival_us: list[int] = []
        self.stats = dict.fromkeys(_STAT_KEYS, 0)
        self._truth: deque = deque()      # SimTruth on the run's time axis, not yet passed by truth_at
        self._truth_last = None
        self.truth_received = 0

    # ---------------- interface ----------------
    def send(self, t_send_us: int, msg) -> None:
        """The run's own plant samples are not used: the external simulator provides the sensors."""
        self.ignored += 1

    def flush(self, t_until_us: int) -> None:
        pass

    def receive(self, t_now_us: int) -> list:
        a, ta = self._take(int(t_now_us), True)
        b, tb = self._take(int(t_now_us), False)
        ready = sorted(zip(ta + tb, range(len(a) + len(b)), a + b, strict=True))
        self.last_arrival_us = [e[0] for e in ready]
        return [e[2] for e in ready]

    def truth_at(self, t_us: int):
        """The simulator's newest ground truth (``SimTruth``) at or before ``t_us``, None if none yet."""
        buf = self._truth
        while buf and buf[0].t_us <= t_us:
            self._truth_last = buf.popleft()
        return self._truth_last

    def _take_truth(self) -> None:
        c = self.client
        if not c.truth or self._offset is None:
            return
        off = self._offset
        for rec in c.truth:
            rec.t_us -= off
            self._truth.append(rec)
        self.truth_received += len(c.truth)
        c.truth.clear()

    def pending(self) -> int:
        return len(self._rx_imu) + len(self._rx_other)

    def summary(self) -> dict:
        c = self.client
        return {"stats": dict(self.stats), "samples": {k: dict(v) for k, v in c.hil.samples.items()},
                "messages_in": dict(c.hil.stats), "refused": dict(c.hil.refused), "client": dict(c.stats),
                "ignored": self.ignored,
                "stalled": self.stalled, "closed_by_simulator": self.closed_by_simulator,
                "time_offset_us": self._offset or 0, "truth_received": self.truth_received,
                "wait_host_s": round(self.wait_host_s, 6),
                "simulator": f"tcp {c.host}:{c.port}"}

    def close(self) -> None:
        self.client.close()

    # ---------------- lockstep ----------------
    def _sim_now(self) -> int:
        """The simulator's clock on the run's time axis (newest HIL_SENSOR IMU time), -1 before the first."""
        raw = self.client.t_sim_us
        if self._offset is None:
            return -1
        return raw - self._offset

    def _recv(self, timeout_s: float, t_now: int) -> None:
        c = self.client
        try:
            got = c.recv(timeout_s)
        except SimulatorLinkError:
            self.closed_by_simulator = self.stalled = True
            return
        except OSError:
            self.closed_by_simulator = self.stalled = True
            return
        if not got:
            self._take_truth()
            return
        if self._offset is None:
            first = min((m.t_us for m in got if type(m) is ImuSample), default=None)
            if first is None:
                first = c.t_sim_us
            self._offset = first - t_now if abs(first - t_now) > _OFFSET_THRESHOLD_US else 0
        off = self._offset
        t_sim = c.t_sim_us - off
        st = self.stats
        st["sent"] += len(got)
        st["rejected"] = c.hil.stats["rejected"]
        for m in got:
            if off:
                m.t_us -= off
            self._n += 1
            if type(m) is ImuSample:
                self._rx_imu.append((m.t_us, self._n, m))
            else:
                t_arr = max(m.t_us, t_sim) if type(m) is GnssFix else m.t_us
                self._rx_other.append((t_arr, self._n, m))
        self._take_truth()

    def _sync(self, t: int) -> None:
        if self._t_synced is not None and t <= self._t_synced:
            return
        self._t_synced = t
        if self.stalled:
            self._recv(0.0, t)                 # take what is there, never wait again
            return
        c = self.client
        t0 = time.perf_counter()
        deadline = t0 + self.wait_s
        while self._sim_now() < t:
            raw = c.t_sim_us
            if self._offset is not None and raw > self._answered:
                try:
                    c.send_actuators(raw, ())
                except OSError:
                    self.closed_by_simulator = self.stalled = True
                    break
                self._answered = raw
            left = deadline - time.perf_counter()
            if left <= 0:
                self.stats["late"] += 1
                self._timeouts += 1
                if self._timeouts >= self.stall_after:
                    self.stalled = True
                break
            self._recv(left, t)
            if self.stalled:
                break
        else:
            self._timeouts = 0
        self.wait_host_s += time.perf_counter() - t0

    def _take(self, t_now_us: int, imu: bool) -> tuple[list, list]:
        self._sync(t_now_us)
        buf = self._rx_imu if imu else self._rx_other
        if not buf:
            return [], []
        buf.sort()
        k = 0
        while k < len(buf) and buf[k][0] <= t_now_us:
            k += 1
        if k == 0:
            return [], []
        mine = buf[:k]
        del buf[:k]
        n = len(mine)
        self.stats["delivered"] += n
        return [e[2] for e in mine], [e[0] for e in mine]
