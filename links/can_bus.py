"""Classic CAN bus model in simulation time: frame lengths with bit stuffing, serialisation, arbitration by
priority, bounded TX queues, error frames and retransmission, bus load.

Frame length (29-bit identifier, classic CAN 2.0B data frame, ``n`` = DLC data bytes)::

    SOF 1 | ID-A 11 | SRR 1 | IDE 1 | ID-B 18 | RTR 1 | r1 r0 2 | DLC 4 | data 8n | CRC 15     (54 + 8n, stuffed)
    CRC delimiter 1 | ACK slot 1 | ACK delimiter 1 | EOF 7                                      (10, not stuffed)
    intermission 3                                                                             (3)

so ``67 + 8n`` bits before stuffing (``131`` for a full 8-byte frame), plus the stuff bits: after five equal
bits the transmitter inserts the complement, over SOF..CRC. ``stuffing`` chooses how they are counted:

* ``"exact"`` (default): the real count for this identifier and these bytes, CRC-15 included (table-driven,
  a few µs per frame in CPython);
* ``"typical"``: the expected count when the identifier, data and CRC bits are fair coin flips and the fixed
  bits keep their values (a Markov-chain expectation computed once, rounded to whole bits: 4 for 8 bytes;
  real sensor payloads stuff more: RawIMU frames average ~6.5 bits, see ``tests/test_can_bus.py``);
* ``"worst"``: ``floor((54 + 8n - 1)/4)``, the worst-case bound of CAN schedulability analysis (Davis, Burns,
  Bril, Lukkien, "Controller Area Network (CAN) schedulability analysis: Refuted, revisited and revised",
  Real-Time Systems 35(3), 2007, correcting Tindell's ``/5``; 29 bits for 8 bytes);
* ``"none"``.

At 1 Mbit/s a 1 kHz RawIMU stream (7 frames of 8 bytes) is 91.7 % of the bus unstuffed, 94.5 % with ``typical``,
~96.3 % with ``exact`` (sensor payloads) and 112 % with ``worst``; the default-profile mag/baro/GNSS/NodeStatus
traffic adds 25.4 kbit/s (2.5 %) unstuffed-to-typical, so RawIMU plus that mix overflows the bus only under the
worst-case bound (115 %); with ``typical``/``exact`` it runs at 97-99 % with the low-priority frames starved but
nothing dropped (hand count and measurements in ``tests/test_can_bus.py``).

Bus (all times integer ns internally, µs at the interface; one bit lasts ``1e9/bitrate`` ns):

* Each transmitting node has a TX queue ordered by CAN identifier (a lower identifier is sent first, FIFO among
  equal identifiers, so a transfer's frames keep their order). A transfer enters when it becomes ready, whole
  or not at all: if its frames do not fit into what is left of ``tx_queue_frames`` then, the transfer is
  dropped and counted (``overflow_*``).
* Whenever the bus is idle, every node with a frame ready competes and the lowest identifier wins
  (arbitration). The bus then stays busy for the frame's bit time; transmissions are never pre-empted.
* A transfer whose first frame has waited longer than ``tx_timeout_us`` (if set) is discarded before it
  starts (``expired_*``), as libuavcan's TX deadline does. Once started, a transfer is sent to the end.
* Bit errors (``channel.frame_hit``): every receiver detects them (CRC-15 / stuff / form errors; CAN's
  residual error rate is ~1e-11 of that and is not modelled). The frame is aborted at the end of its ACK
  delimiter, an error frame (6-bit flag + 8-bit delimiter) and the intermission follow, and the frame is
  retransmitted (it competes again in the next arbitration). Counted: ``corrupted`` (frames hit),
  ``retransmitted``, ``error_frames``. Error counters and bus-off are not modelled.
* A frame is delivered to the receivers when its last bit (end of EOF) has gone; ``advance(t)`` returns
  every frame that has ended by ``t``.

The bus is simulated lazily, by ``advance(t)`` only: ``enqueue`` records a transfer and its ready time (in any
order), and an arbitration at time ``s`` is decided once the caller has moved past ``s`` (``s < t``), so every
frame ready at ``s`` takes part. A transfer enqueued with a ready time the bus has already passed is treated
as ready now and counted (``clamped_enqueues``).

Load: ``load_percent()`` = busy time (frames, error frames) / elapsed time since the first call;
``offered_load_percent()`` = bits asked for / capacity, which goes past 100 % when the bus is driven beyond
what it can carry (then the queues grow, ``queued_frames`` and ``max_queue_frames`` show it, and once the
TX queues are full transfers are dropped).
"""

from __future__ import annotations

import heapq

__all__ = ["CanBus", "frame_bits", "stuff_bits_exact", "stuff_bits_bitwise", "typical_stuff_bits",
           "worst_stuff_bits", "to_can_message", "from_can_message", "STUFFING_MODES"]

STUFFING_MODES = ("exact", "typical", "worst", "none")
_CRC15_POLY = 0x4599
_OVERHEAD_BITS = 67          # 64 frame bits + 3 intermission, for a 29-bit identifier, before stuffing
_STUFFED_FIXED = 54          # SOF..DLC (39) + CRC (15)
_ERROR_FRAME_BITS = 6 + 8 + 3  # error flag, error delimiter, intermission
_NEVER_US = 1 << 62


# ---------------- bit stuffing ----------------
def _header_bits(can_id: int, dlc: int) -> list[int]:
    id_a = (can_id >> 18) & 0x7FF
    id_b = can_id & 0x3FFFF
    bits = [0]
    bits += [(id_a >> (10 - i)) & 1 for i in range(11)]
    bits += [1, 1]                                   # SRR, IDE (recessive)
    bits += [(id_b >> (17 - i)) & 1 for i in range(18)]
    bits += [0, 0, 0]                                # RTR (data frame), r1, r0
    bits += [(dlc >> (3 - i)) & 1 for i in range(4)]
    return bits


def _crc15_bits(bits) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= _CRC15_POLY
    return crc


def stuffable_bits(can_id: int, data: bytes) -> list[int]:
    """SOF..CRC of an extended data frame, as a bit list (the part that is bit-stuffed)."""
    bits = _header_bits(can_id, len(data))
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    crc = _crc15_bits(bits)
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    return bits


def stuff_bits_bitwise(can_id: int, data: bytes) -> int:
    """Reference implementation (bit by bit) of the exact stuff-bit count."""
    n = 0
    run = 0
    last = -1
    for b in stuffable_bits(can_id, data):
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            n += 1
            last, run = 1 - b, 1                     # the stuff bit starts a run of the other value
    return n


# state = last_bit*4 + (run-1), run in 1..4 (a run of 5 is stuffed at once)
def _fsm_step(state: int, bits: int, width: int) -> tuple[int, int]:
    last, run = state >> 2, (state & 3) + 1
    n = 0
    for i in range(width - 1, -1, -1):
        b = (bits >> i) & 1
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            n += 1
            last, run = 1 - b, 1
    return last * 4 + run - 1, n


_FSM8 = [0] * (8 * 256)
_FSM7 = [0] * (8 * 128)
for _s in range(8):
    for _v in range(256):
        _ns, _n = _fsm_step(_s, _v, 8)
        _FSM8[_s * 256 + _v] = _n * 8 + _ns
    for _v in range(128):
        _ns, _n = _fsm_step(_s, _v, 7)
        _FSM7[_s * 128 + _v] = _n * 8 + _ns

_CRC15_T = [0] * 256
for _v in range(256):
    _c = _v << 7
    for _ in range(8):
        _c = ((_c << 1) ^ _CRC15_POLY) if (_c & 0x4000) else (_c << 1)
        _c &= 0x7FFF
    _CRC15_T[_v] = _c

_HDR_CACHE: dict[int, tuple[int, int, int]] = {}


def _header_state(can_id: int, dlc: int) -> tuple[int, int, int]:
    key = (can_id << 4) | dlc
    hs = _HDR_CACHE.get(key)
    if hs is None:
        bits = _header_bits(can_id, dlc)
        crc = _crc15_bits(bits)
        n = 0
        last, run = 0, 1                              # after SOF (dominant)
        for b in bits[1:]:
            if b == last:
                run += 1
            else:
                last, run = b, 1
            if run == 5:
                n += 1
                last, run = 1 - b, 1
        hs = (crc, last * 4 + run - 1, n)
        if len(_HDR_CACHE) < 65536:
            _HDR_CACHE[key] = hs
    return hs


def stuff_bits_exact(can_id: int, data: bytes) -> int:
    """Exact stuff-bit count of an extended data frame (header cached per identifier, tables for the rest)."""
    crc, st, n = _header_state(can_id, len(data))
    fsm, tab = _FSM8, _CRC15_T
    for b in data:
        crc = ((crc << 8) & 0x7FFF) ^ tab[((crc >> 7) ^ b) & 0xFF]
        e = fsm[st * 256 + b]
        n += e >> 3
        st = e & 7
    e = _FSM7[st * 128 + (crc >> 8)]
    n += e >> 3
    st = e & 7
    e = fsm[st * 256 + (crc & 0xFF)]
    return n + (e >> 3)


def _expected_stuff_bits(dlc: int) -> float:
    """Expected stuff bits of an extended frame whose identifier, data and CRC bits are i.i.d. fair bits while
    the fixed bits keep their values (SOF 0, SRR/IDE 1, RTR/r1/r0 0, DLC): a Markov chain over (value, run)."""
    template = [0] + [None] * 11 + [1, 1] + [None] * 18 + [0, 0, 0] + [(dlc >> (3 - i)) & 1 for i in range(4)]
    template += [None] * (8 * dlc + 15)
    p = {(0, 1): 1.0}                                  # after SOF
    expected = 0.0
    for fixed in template[1:]:
        q: dict = {}
        for (last, run), pr in p.items():
            for b, pb in ((0, 0.5), (1, 0.5)) if fixed is None else ((fixed, 1.0),):
                w = pr * pb
                if b == last:
                    if run == 4:                       # fifth equal bit: a stuff bit follows and starts a run of 1
                        expected += w
                        key = (1 - b, 1)
                    else:
                        key = (b, run + 1)
                else:
                    key = (b, 1)
                q[key] = q.get(key, 0.0) + w
        p = q
    return expected


_TYPICAL = [_expected_stuff_bits(n) for n in range(9)]


def typical_stuff_bits(dlc: int) -> float:
    return _TYPICAL[dlc]


def worst_stuff_bits(dlc: int) -> int:
    return (_STUFFED_FIXED + 8 * dlc - 1) // 4


def frame_bits(can_id: int, data: bytes, stuffing: str = "exact") -> int:
    """Bits on the wire for one extended data frame, intermission included."""
    n = len(data)
    base = _OVERHEAD_BITS + 8 * n
    if stuffing == "exact":
        return base + stuff_bits_exact(can_id, data)
    if stuffing == "typical":
        return base + int(round(_TYPICAL[n]))
    if stuffing == "worst":
        return base + worst_stuff_bits(n)
    if stuffing == "none":
        return base
    raise ValueError(f"CAN bus: stuffing must be one of {', '.join(STUFFING_MODES)}, got {stuffing!r}")


# ---------------- python-can conversion ----------------
def to_can_message(can_id: int, data: bytes, t_us: int | None = None):
    """A python-can ``can.Message`` (extended id) for one frame; ``timestamp`` is sim time in s."""
    import can

    return can.Message(arbitration_id=can_id, is_extended_id=True, data=data,
                       timestamp=0.0 if t_us is None else t_us * 1e-6)


def from_can_message(msg) -> tuple[int, bytes]:
    return int(msg.arbitration_id), bytes(msg.data)


# ---------------- the bus ----------------
class _Node:
    __slots__ = ("node_id", "count")

    def __init__(self, node_id):
        self.node_id = node_id
        self.count = 0             # frames queued at this node (waiting or pending admission)


class _Transfer:
    """Book-keeping shared by the frames of one transfer."""

    __slots__ = ("tag", "t_ready_ns", "started", "dropped", "node")

    def __init__(self, tag, t_ready_ns, node):
        self.tag = tag
        self.t_ready_ns = t_ready_ns
        self.started = False
        self.dropped = False
        self.node = node


_STAT_KEYS = ("frames", "bits", "stuff_bits", "transfers", "error_frames", "corrupted", "retransmitted",
              "queued_frames", "max_queue_frames", "overflow_transfers", "overflow_frames", "expired_transfers",
              "expired_frames", "clamped_enqueues")


class CanBus:
    """One classic CAN bus. ``channel`` (a :class:`links.channel.Channel`) supplies bit errors.

    ``on_drop(tag, reason)`` is called when a transfer is dropped (``"overflow"``: its node's TX queue had no
    room when it became ready; ``"expired"``: it waited longer than ``tx_timeout_us``); ``on_error(tag)`` when
    one of its frames is hit by a bit error (and will be retransmitted).

    Time order: ``enqueue`` only records a transfer with its ready time; nothing is decided then. ``advance(t)``
    simulates the bus up to ``t``: transfers enter their node's TX queue when the bus reaches their ready time
    (that is when the queue bound is checked), and an arbitration at time ``s`` is decided only for ``s < t``.
    So transfers may be enqueued in any order (a whole block of samples ahead of time, sensor by sensor), as
    long as everything ready before ``t`` has been enqueued when ``advance(t)`` is called. A transfer enqueued
    with a ready time the bus has already passed is treated as ready now (``clamped_enqueues``).

    Arbitration needs no per-node scan: every node's controller offers its lowest identifier, and the bus
    takes the lowest of those, which is the lowest identifier of all queued frames; so one heap of queued
    frames ordered by (identifier, enqueue order) is the whole arbitration."""

    def __init__(self, bitrate: int = 1_000_000, stuffing: str = "exact", tx_queue_frames: int = 64,
                 tx_timeout_us: int | None = None, channel=None, name: str = "can0", on_drop=None, on_error=None):
        if bitrate <= 0 or 10**9 % bitrate:
            raise ValueError(f"CAN bus {name}: bitrate must divide 1e9 (e.g. 1000000, 500000, 250000, 125000)")
        if stuffing not in STUFFING_MODES:
            raise ValueError(f"CAN bus {name}: stuffing must be one of {', '.join(STUFFING_MODES)}")
        if tx_queue_frames < 1:
            raise ValueError(f"CAN bus {name}: tx_queue_frames must be >= 1")
        self.name = name
        self.bitrate = int(bitrate)
        self.bit_ns = 10**9 // self.bitrate
        self.stuffing = stuffing
        self.tx_queue_frames = int(tx_queue_frames)
        self.tx_timeout_ns = None if tx_timeout_us is None else int(tx_timeout_us) * 1000
        self.channel = channel
        self.on_drop = on_drop
        self.on_error = on_error
        self._nodes: dict[int, _Node] = {}
        # transfers enqueued, not yet ready: (t_ready_ns, seq, transfer, [(can_id, data, nbits), ...])
        self._pending: list = []
        self._heap: list = []              # queued frames: (can_id, seq, t_ready_ns, data, transfer, last, nbits)
        self._seq = 0
        self._free_ns = 0                  # bus idle from
        self._in_flight = None             # (t_end_ns, can_id, data, transfer, last)
        self._done: list = []              # frames ended, not yet handed out
        self._t_first_ns = None
        self._t_now_ns = 0
        self.busy_ns = 0
        self.offered_bits = 0
        self.max_wait_ns = 0
        self._c = dict.fromkeys(_STAT_KEYS, 0)
        self._frames = self._bits = self._data_bytes = self._queued = 0

    @property
    def stats(self) -> dict:
        c = self._c
        c["frames"] = self._frames
        c["bits"] = self._bits
        c["stuff_bits"] = self._bits - _OVERHEAD_BITS * self._frames - 8 * self._data_bytes
        c["queued_frames"] = self._queued
        return c

    # ---------------- interface ----------------
    def frame_bits(self, can_id: int, data: bytes) -> int:
        return frame_bits(can_id, data, self.stuffing)

    def enqueue(self, t_us: int, node_id: int, frames, tag=None) -> None:
        """Offer one transfer (a list of ``(can_id, data)`` classic frames) from node ``node_id``, ready at
        ``t_us``. Whether it fits the node's TX queue is decided when the bus reaches ``t_us``."""
        t_ns = t_us * 1000
        if t_ns < self._t_now_ns:
            t_ns = self._t_now_ns
            self._c["clamped_enqueues"] += 1
        if self._t_first_ns is None or t_ns < self._t_first_ns:
            self._t_first_ns = t_ns
        node = self._nodes.get(node_id)
        if node is None:
            node = self._nodes[node_id] = _Node(node_id)
        stuffing = self.stuffing
        if stuffing == "exact":
            fr = [(i, d, _OVERHEAD_BITS + 8 * len(d) + stuff_bits_exact(i, d)) for i, d in frames]
        else:
            fr = [(i, d, frame_bits(i, d, stuffing)) for i, d in frames]
        for f in fr:
            self.offered_bits += f[2]                # demand, carried or not
        self._seq += 1
        heapq.heappush(self._pending, (t_ns, self._seq, _Transfer(tag, t_ns, node), fr))

    def advance(self, t_now_us: int) -> list:
        """Run the bus to ``t_now_us``; return the frames whose last bit has gone by then, in bus order:
        ``(t_end_us, can_id, data, tag, last_frame_of_transfer)`` with ``t_end_us`` rounded up."""
        t_ns = t_now_us * 1000
        if self._t_first_ns is None:
            self._t_first_ns = t_ns
        if t_ns > self._t_now_ns:
            self._t_now_ns = t_ns
        if self._in_flight is None and not self._heap and not self._done and (
                not self._pending or self._pending[0][0] > t_ns):
            return []                     # idle bus, nothing ready yet: the common 1 kHz case
        self._run()
        out, self._done = self._done, []
        return out

    def next_event_us(self) -> int:
        """The first tick time (µs) at which ``advance`` has work: the frame on the wire ends or the next
        transfer is ready (0 while frames wait for arbitration or to be handed out). Before it, ``advance``
        returns ``[]`` and only moves the clock (``move_clock``)."""
        if self._heap or self._done:
            return 0
        fl = self._in_flight
        if fl is not None:
            t_ns = fl[0]
        elif self._pending:
            t_ns = self._pending[0][0]
        else:
            return _NEVER_US
        return -(-t_ns // 1000)

    def move_clock(self, t_now_us: int) -> None:
        """What ``advance(t_now_us)`` does when nothing is due by then (see ``next_event_us``)."""
        t_ns = t_now_us * 1000
        if self._t_first_ns is None:
            self._t_first_ns = t_ns
        if t_ns > self._t_now_ns:
            self._t_now_ns = t_ns

    def queued(self) -> int:
        """Frames waiting in all TX queues (the one on the wire excluded; transfers not yet ready excluded)."""
        return sum(n.count for n in self._nodes.values())

    def pending_frames(self) -> int:
        """Frames of transfers enqueued whose ready time the bus has not reached yet."""
        return sum(len(e[3]) for e in self._pending)

    def elapsed_ns(self) -> int:
        return 0 if self._t_first_ns is None else self._t_now_ns - self._t_first_ns

    def load_percent(self) -> float:
        el = self.elapsed_ns()
        return 100.0 * self.busy_ns / el if el > 0 else 0.0

    def offered_load_percent(self) -> float:
        """Bits asked for (frames enqueued with a ready time so far, error frames included) / capacity since
        the first call; meaningful once the caller has advanced past the traffic it enqueued."""
        el = self.elapsed_ns()
        return 100.0 * self.offered_bits * self.bit_ns / el if el > 0 else 0.0

    def summary(self) -> dict:
        d = dict(self.stats)
        d.update(bitrate=self.bitrate, stuffing=self.stuffing, load_percent=round(self.load_percent(), 3),
                 offered_load_percent=round(self.offered_load_percent(), 3), max_wait_us=-(-self.max_wait_ns // 1000),
                 queued_now=self.queued())
        return d

    # ---------------- simulation ----------------
    def _admit(self, s: int) -> None:
        """Transfers whose ready time has come enter their node's TX queue, whole or not at all."""
        pend = self._pending
        heap = self._heap
        c = self._c
        cap = self.tx_queue_frames
        while pend and pend[0][0] <= s:
            t_ready, _s, tr, fr = heapq.heappop(pend)
            node = tr.node
            n = len(fr)
            if node.count + n > cap:
                c["overflow_transfers"] += 1
                c["overflow_frames"] += n
                tr.dropped = True
                if self.on_drop is not None:
                    self.on_drop(tr.tag, "overflow")
                continue
            node.count += n
            if node.count > c["max_queue_frames"]:
                c["max_queue_frames"] = node.count
            c["transfers"] += 1
            seq = self._seq = self._seq + n
            last_i = n - 1
            for i, (can_id, data, nb) in enumerate(fr):
                heapq.heappush(heap, (can_id, seq - n + i, t_ready, data, tr, i == last_i, nb))

    def _run(self) -> None:
        t_now_ns = self._t_now_ns
        done = self._done
        fl = self._in_flight
        if fl is not None:
            if fl[0] > t_now_ns:
                return
            done.append((-(-fl[0] // 1000), fl[1], fl[2], fl[3].tag, fl[4]))
            self._in_flight = None
        pend = self._pending
        heap = self._heap
        bit_ns = self.bit_ns
        ch = self.channel
        timeout = self.tx_timeout_ns
        pop = heapq.heappop
        s = self._free_ns
        frames = bits = nbytes = queued = busy = 0
        max_wait = self.max_wait_ns
        try:
            while True:
                if pend and pend[0][0] <= s:
                    self._admit(s)
                if not heap:
                    if not pend:
                        return
                    if pend[0][0] > s:
                        s = pend[0][0]                  # the bus idles until the next transfer is ready
                    if s >= t_now_ns:
                        return
                    continue
                if s >= t_now_ns:                       # arbitration at s not decided until the caller is past s
                    return
                can_id, _seq, t_ready, data, tr, last, nb = heap[0]
                if not tr.started:
                    if timeout is not None and s - tr.t_ready_ns > timeout:
                        self._expire(tr)
                        continue
                    tr.started = True
                if ch is not None and ch.frame_hit(nb):
                    # aborted at the end of the ACK delimiter (EOF 7 + intermission 3 not sent),
                    # then error flag + error delimiter + intermission
                    cost = (nb - 10 + _ERROR_FRAME_BITS) * bit_ns
                    s += cost
                    busy += cost
                    self.offered_bits += nb - 10 + _ERROR_FRAME_BITS
                    c = self._c
                    c["error_frames"] += 1
                    c["corrupted"] += 1
                    c["retransmitted"] += 1
                    if self.on_error is not None:
                        self.on_error(tr.tag)
                    continue
                pop(heap)
                tr.node.count -= 1
                wait = s - t_ready
                if wait > 0:
                    queued += 1
                    if wait > max_wait:
                        max_wait = wait
                dur = nb * bit_ns
                end = s + dur
                s = end
                busy += dur
                frames += 1
                bits += nb
                nbytes += len(data)
                if end > t_now_ns:
                    self._in_flight = (end, can_id, data, tr, last)
                    return
                done.append((-(-end // 1000), can_id, data, tr.tag, last))
        finally:
            self._free_ns = s
            self.busy_ns += busy
            self._frames += frames
            self._bits += bits
            self._data_bytes += nbytes
            self._queued += queued
            self.max_wait_ns = max_wait

    def _expire(self, tr: _Transfer) -> None:
        heap = self._heap
        keep = [e for e in heap if e[4] is not tr]
        n = len(heap) - len(keep)
        heapq.heapify(keep)
        heap[:] = keep
        tr.node.count -= n
        tr.dropped = True
        self._c["expired_transfers"] += 1
        self._c["expired_frames"] += n
        if self.on_drop is not None:
            self.on_drop(tr.tag, "expired")
