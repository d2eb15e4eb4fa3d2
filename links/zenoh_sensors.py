"""zenoh sensor link: sensor samples published on ``kfsitl/<vehicle>/in/<kind>`` and subscribed by the firmware.

Same interface as the other links (``DirectLink``, ``HilLink``): ``send(t_send_us, msg)`` takes an
``ImuSample``, ``MagSample``, ``BaroSample`` or ``GnssFix`` as it leaves the simulator; ``receive(t_now_us)``
returns the samples that have arrived by then, in arrival order, with their arrival times in
``last_arrival_us``; ``port("imu")`` and ``port("sensors")`` (mag, baro, GNSS) split the stream for the
firmware's two tasks. Payloads are the version-1 layouts of ``links.zenoh_link`` (8-byte header with magic,
version, type and sequence, then little-endian fixed fields; key expressions there too).

Transport (real zenoh, two peer sessions in this process, multicast and gossip scouting off)
    * The **firmware session** listens on a loopback endpoint (``listen``; default a free
      ``tcp/127.0.0.1`` port, named in ``report()``) and subscribes to ``kfsitl/<vehicle>/in/*``.
    * The **simulator session** connects to it and publishes each sample on its kind's key
      (congestion control ``BLOCK``: a burst of samples is never dropped by zenoh's queues). Its payloads
      carry a zenoh attachment (an 8-byte token of this link) so the firmware side can tell them from
      another publisher's.
    * Opening waits (bounded by ``open_timeout_s``) until a probe put on ``kfsitl/<vehicle>/link/probe``
      has crossed, so the routes exist before the first sample; if it never crosses, ``ZenohError``.
    * Another process may publish on the same keys by connecting to the firmware session's endpoint.

Determinism in lockstep
    A sample of our own gets its **simulation** arrival time at ``send``: ``t_send + latency_us`` (a fixed
    nominal latency, default 0; zenoh over loopback TCP loses, corrupts and reorders nothing). What zenoh
    does at host time only decides *whether* it is there when needed: ``receive(t)`` first waits, bounded,
    for every own sample due by ``t`` to have come through the sessions (each is identified by its type
    and sequence number). So with nothing late, a run over this link delivers the same samples at the
    same simulation times as an in-process queue: same seed, same estimate. The wait is at most
    ``wait_s`` per ``receive`` call; a sample still missing then is counted ``late`` and delivered at the
    first ``receive`` after it turns up (arrival time = that call's time): such a run is no longer
    reproducible, and ``late`` says so. After ``stall_after`` consecutive timed-out calls the link stops
    waiting (``stalled`` in the summary) so a dead session cannot hang a run for long.

External publishers (non-deterministic by nature)
    A valid sample without our token (another process publishing on ``kfsitl/<vehicle>/in/<kind>``) is
    handed to the next ``receive`` with arrival time = that call's ``t_now_us`` and counted in
    ``external``; its ``t_us`` is what the publisher put in the payload (its own sample time, on its own
    clock). A payload that does not decode is counted in ``rejected`` (reasons in ``codec_errors``).

``stats`` (report.json ``links``): ``sent`` own samples published, ``delivered`` samples handed out (own and
external), ``dropped`` (own samples published but never received, counted by ``close``), ``corrupted`` and
``retransmitted`` (0: no bit errors on zenoh/TCP), ``rejected``, ``late``. ``summary()`` adds per-kind counts,
bytes, host time spent waiting, the endpoints and the session open times.

Imports: stdlib, numpy, zenoh and ``links`` only.
"""

from __future__ import annotations

import heapq
import os
import socket
import threading
import time

from .messages import BaroSample, GnssFix, ImuSample, MagSample
from .ports import SharedLink
from .zenoh_link import (
    BARO,
    DEFAULT_VEHICLE,
    GNSS,
    IMU,
    MAG,
    PayloadCodec,
    StateMsg,
    ZenohError,
    ZenohNode,
    check_vehicle,
    key_sensor,
    parse_endpoint,
)

__all__ = ["ZenohSensorLink", "KINDS"]

KINDS = ("imu", "mag", "baro", "gnss")
_KIND_OF = {ImuSample: "imu", MagSample: "mag", BaroSample: "baro", GnssFix: "gnss"}
_MTYPE = {"imu": IMU, "mag": MAG, "baro": BARO, "gnss": GNSS}
_KIND_OF_MTYPE = {v: k for k, v in _MTYPE.items()}
_STAT_KEYS = ("sent", "delivered", "dropped", "corrupted", "rejected", "retransmitted", "late")


def _free_loopback_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class ZenohSensorLink(SharedLink):
    def __init__(self, name: str = "zenoh", vehicle: str = DEFAULT_VEHICLE, *, listen: str | None = None,
                 latency_us: int = 0, wait_s: float = 1.0, stall_after: int = 3, open_timeout_s: float = 5.0):
        if isinstance(latency_us, bool) or not isinstance(latency_us, int) or latency_us < 0:
            raise ValueError(f"link {name}: latency_us must be an integer >= 0, got {latency_us!r}")
        if not (wait_s > 0 and stall_after >= 1 and open_timeout_s > 0):
            raise ValueError(f"link {name}: wait_s and open_timeout_s must be > 0 and stall_after >= 1")
        import zenoh

        self.name = name
        self.vehicle = check_vehicle(vehicle)
        self.latency_us = latency_us
        self.wait_s = float(wait_s)
        self.stall_after = int(stall_after)
        self.listen = parse_endpoint(listen, "zenoh sensor listen") if listen else _free_loopback_endpoint()
        self._token = os.urandom(8)
        self._enc = PayloadCodec()
        self._dec = PayloadCodec()
        self._cv = threading.Condition()
        self._arrived: dict = {}            # (mtype, seq) → sample, own samples come through, not yet due
        self._external: list = []           # samples from other publishers, in arrival order
        self._due: list = []                # (t_arrival, n, mtype, seq, kind): own samples sent, not yet due
        self._late: dict = {}               # (mtype, seq) → kind: due, not there after the wait
        self._rx_imu: list = []             # (t_arrival, n, sample) ready for the imu port
        self._rx_other: list = []
        self._n = 0
        self._t_synced = -1
        self._timeouts = 0
        self.stalled = False
        self.last_arrival_us: list[int] = []
        self.stats = dict.fromkeys(_STAT_KEYS, 0)
        self.kinds = {k: {"sent": 0, "delivered": 0, "late": 0, "external": 0} for k in KINDS}
        self.external = 0
        self.bytes_sent = 0
        self.wait_host_s = 0.0
        self.max_wait_host_s = 0.0
        self._closed = False
        self.fw = self.sim = None
        try:
            self.fw = ZenohNode(listen=[self.listen], connect=[])
            self._sub = self.fw.session.declare_subscriber(f"kfsitl/{self.vehicle}/in/*", self._on_sample)
            probe_seen = threading.Event()
            probe_key = f"kfsitl/{self.vehicle}/link/probe"
            probe_sub = self.fw.session.declare_subscriber(probe_key, lambda _s: probe_seen.set())
            self.sim = ZenohNode(listen=[], connect=[self.listen])
            block = zenoh.CongestionControl.BLOCK
            self._pubs = {k: self.sim.session.declare_publisher(key_sensor(self.vehicle, k), congestion_control=block)
                          for k in KINDS}
            probe = self.sim.session.declare_publisher(probe_key)
            t0 = time.perf_counter()
            while not probe_seen.is_set() and time.perf_counter() - t0 < open_timeout_s:
                probe.put(b"probe")
                probe_seen.wait(0.01)
            probe.undeclare()
            probe_sub.undeclare()
            self.route_s = time.perf_counter() - t0
            if not probe_seen.is_set():
                raise ZenohError(f"zenoh sensor link: no route from the simulator session to {self.listen} "
                                 f"within {open_timeout_s:g} s")
        except BaseException:
            self.close()
            raise

    # ---------------- zenoh thread ----------------
    def _on_sample(self, sample) -> None:
        data = sample.payload.to_bytes()
        att = sample.attachment
        own = att is not None and att.to_bytes() == self._token
        with self._cv:
            h = self._dec.header(data)
            if h is None or h[0] not in _KIND_OF_MTYPE:
                self.stats["rejected"] += 1
                if h is not None:
                    self._dec.errors["type"] += 1
                return
            msg = self._dec.decode(data)
            if msg is None or isinstance(msg, StateMsg):
                self.stats["rejected"] += 1
                return
            if own:
                self._arrived[h] = msg
            else:
                self._external.append((_KIND_OF_MTYPE[h[0]], msg))
            self._cv.notify_all()

    # ---------------- interface ----------------
    def send(self, t_send_us: int, msg) -> None:
        kind = _KIND_OF.get(type(msg))
        if kind is None:
            raise TypeError(f"link {self.name}: cannot carry {type(msg).__name__}")
        mtype = _MTYPE[kind]
        seq = self._enc.seq[mtype]
        payload = self._enc.pack_sample(msg)
        self._n += 1
        with self._cv:
            heapq.heappush(self._due, (int(t_send_us) + self.latency_us, self._n, mtype, seq, kind))
        self._pubs[kind].put(payload, attachment=self._token)
        self.stats["sent"] += 1
        self.kinds[kind]["sent"] += 1
        self.bytes_sent += len(payload)

    def flush(self, t_until_us: int) -> None:
        """Nothing to do: every sample is published when it is sent."""

    def receive(self, t_now_us: int) -> list:
        """Every sample ready by ``t_now_us``, all kinds, in arrival order."""
        self._sync(int(t_now_us))
        ready = sorted(self._rx_imu + self._rx_other)
        self._rx_imu, self._rx_other = [], []
        self.last_arrival_us = [e[0] for e in ready]
        return [e[2] for e in ready]

    def pending(self) -> int:
        return len(self._due) + len(self._late)

    def summary(self) -> dict:
        return {"stats": dict(self.stats), "kinds": {k: dict(v) for k, v in self.kinds.items()},
                "external": self.external, "bytes": self.bytes_sent, "codec_errors": dict(self._dec.errors),
                "wait_host_s": round(self.wait_host_s, 6), "max_wait_host_ms": round(self.max_wait_host_s * 1e3, 3),
                "stalled": self.stalled, "latency_us": self.latency_us, "listen": self.listen,
                "keys": f"kfsitl/{self.vehicle}/in/{{{','.join(KINDS)}}}",
                "open_ms": round(((self.fw.open_s if self.fw else 0) + (self.sim.open_s if self.sim else 0)) * 1e3, 3)}

    def close(self) -> None:
        """Undeclare and close both sessions (idempotent); own samples never received count as dropped."""
        if self._closed:
            return
        self._closed = True
        for node in (self.sim, self.fw):
            if node is not None:
                node.close()
        with self._cv:
            missing = [k for k in self._late if k not in self._arrived]
            missing += [(e[2], e[3]) for e in self._due if (e[2], e[3]) not in self._arrived]
            self.stats["dropped"] += len(missing)
            self._late.clear()
            self._due.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---------------- receiving side ----------------
    def _sync(self, t: int) -> None:
        """Move what is due by ``t`` to the ports: own samples (waiting, bounded, for the ones not yet there),
        late ones that have turned up, external ones."""
        if t <= self._t_synced and not self._external:
            return
        self._t_synced = max(t, self._t_synced)
        cv = self._cv
        with cv:
            due = self._due
            arrived = self._arrived
            if due and due[0][0] <= t:
                wanted = []
                while due and due[0][0] <= t:
                    wanted.append(heapq.heappop(due))
                missing = [e for e in wanted if (e[2], e[3]) not in arrived]
                if missing and not self.stalled:
                    t0 = time.perf_counter()
                    cv.wait_for(lambda: all((e[2], e[3]) in arrived for e in missing), timeout=self.wait_s)
                    w = time.perf_counter() - t0
                    self.wait_host_s += w
                    self.max_wait_host_s = max(self.max_wait_host_s, w)
                    if any((e[2], e[3]) not in arrived for e in missing):
                        self._timeouts += 1
                        if self._timeouts >= self.stall_after:
                            self.stalled = True
                    else:
                        self._timeouts = 0
                for t_arr, n, mtype, seq, kind in wanted:
                    msg = arrived.pop((mtype, seq), None)
                    if msg is None:
                        self._late[(mtype, seq)] = kind
                        self.stats["late"] += 1
                        self.kinds[kind]["late"] += 1
                        continue
                    self._ready(kind, t_arr, n, msg)
            if self._late:
                for key in [k for k in self._late if k in arrived]:
                    kind = self._late.pop(key)
                    self._n += 1
                    self._ready(kind, t, self._n, arrived.pop(key))
            if self._external:
                for kind, msg in self._external:
                    self._n += 1
                    self.external += 1
                    self.kinds[kind]["external"] += 1
                    self._ready(kind, t, self._n, msg)
                self._external = []

    def _ready(self, kind: str, t_arr: int, n: int, msg) -> None:
        self.stats["delivered"] += 1
        self.kinds[kind]["delivered"] += 1
        (self._rx_imu if kind == "imu" else self._rx_other).append((t_arr, n, msg))

    def _take(self, t_now_us: int, imu: bool) -> tuple[list, list]:
        self._sync(t_now_us)
        if imu:
            mine, self._rx_imu = self._rx_imu, []
        else:
            mine, self._rx_other = self._rx_other, []
        if not mine:
            return [], []
        mine.sort()
        return [e[2] for e in mine], [e[0] for e in mine]
