"""A recorded sensor stream: what reached the firmware's two link ports, tick by tick, plus the truth.

``kfsitl run --record-sensors`` wraps the firmware's IMU and sensor ports in ``RecordingPort``s: each
receive that returned messages is kept (the tick ``t_us`` it was called at, the messages, the port's
``last_arrival_us``). ``kfsitl run --sensors FILE`` builds ``ReplayPort``s from the file: at each tick they
return exactly the messages the recorded ports returned at that tick, with the same ``last_arrival_us``,
so the firmware sees the same inputs (no plant, no JSBSim, no links).

File: ``numpy.savez_compressed``, loadable with ``allow_pickle=False`` (strings are unicode arrays).
Keys (µs are integer simulation time):

* ``format`` ("kfsitl-sensor-stream"), ``version`` (int, ``VERSION``);
* ``scenario_name``, ``scenario_json`` (the scenario dict as JSON text), ``seed``, ``links_mapping``,
  ``duration_s``, ``tick_us``, ``recorded_filter``;
* ``firmware_json``: the firmware's inputs the harness derived (home, world field, the vehicle's declared
  parts as a sensor-profile dict, the links' nominal latency, MAV_TYPE; the ``[firmware]`` overrides come
  from the scenario and the replaying run), ``links_json``: the recording run's link report;
* per port P in ``imu``, ``sensors`` (one entry per message, in the order the port returned them):
  ``port/P/tick_us`` (the tick whose receive returned it), ``port/P/arrival_us`` (its ``last_arrival_us``
  value), ``port/P/kind`` (index into ``KINDS``), ``port/P/row`` (its row in that kind's table);
* per kind K (``KINDS``): ``msg/K/<field>`` columns of the ``links.messages`` record fields;
* truth: ``truth/t_us``, ``truth/q_nb``, ``truth/v_ned_mps``, ``truth/p_ned_m`` (every 1 ms tick; the
  10 ms rows of truth.csv are its ticks on the 10 ms grid) and the sensor-error truth of
  hil/error_truth.py: ``error/t_us``, ``error/values`` (block ends × 13), ``error/baro_offset_pa``,
  ``error/home_alt_m``.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from links.atomic_file import atomic_write
from links.messages import BaroSample, GnssFix, ImuSample, MagSample

from .error_truth import ErrorTruthLog, RecordedErrorTruth

FORMAT = "kfsitl-sensor-stream"
VERSION = 2            # 2: the firmware's inputs carry the declared parts (sensor_profile), not its GNSS figures
PORTS = ("imu", "sensors")
# kind name → (record type, ((field, dtype, per-message shape), ...)) in the record's field order
KINDS = {
    "imu": (ImuSample, (("t_us", np.int64, ()), ("gyro_b_rps", np.float64, (3,)),
                        ("accel_b_mps2", np.float64, (3,)), ("stamped", np.bool_, ()))),
    "mag": (MagSample, (("t_us", np.int64, ()), ("m_b_gauss", np.float64, (3,)), ("stamped", np.bool_, ()))),
    "baro": (BaroSample, (("t_us", np.int64, ()), ("pressure_pa", np.float64, ()),
                          ("temperature_c", np.float64, ()), ("stamped", np.bool_, ()))),
    "gnss": (GnssFix, (("t_us", np.int64, ()), ("lat_deg", np.float64, ()), ("lon_deg", np.float64, ()),
                       ("alt_m", np.float64, ()), ("v_ned_mps", np.float64, (3,)), ("fix_type", np.int64, ()),
                       ("num_sats", np.int64, ()), ("h_acc_m", np.float64, ()), ("v_acc_m", np.float64, ()),
                       ("s_acc_mps", np.float64, ()), ("stamped", np.bool_, ()))),
}
KIND_NAMES = tuple(KINDS)
_KIND_OF = {rec: i for i, (rec, _) in enumerate(KINDS.values())}
META_KEYS = ("format", "version", "scenario_name", "scenario_json", "seed", "links_mapping", "duration_s",
             "tick_us", "recorded_filter", "firmware_json", "links_json")
TRUTH_KEYS = ("truth/t_us", "truth/q_nb", "truth/v_ned_mps", "truth/p_ned_m")
ERROR_KEYS = ("error/t_us", "error/values", "error/baro_offset_pa", "error/home_alt_m")
_EMPTY: list = []


class SensorStreamError(ValueError):
    """A sensor-stream file that cannot be replayed; ``str`` is one line."""


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def to_json(o) -> str:
    return json.dumps(o, default=_json_default, sort_keys=True)


# ---------------------------------------------------------------- recording
class RecordingPort:
    """A link receive port that keeps what the real port returned (tick, messages, arrivals)."""

    def __init__(self, port):
        self._port = port
        self.last_arrival_us: list[int] = _EMPTY
        self.calls: list[tuple[int, list, list]] = []      # drained into columns by ``take`` per block

    def receive(self, t_now_us: int) -> list:
        msgs = self._port.receive(t_now_us)
        arr = self.last_arrival_us = self._port.last_arrival_us
        if msgs:
            self.calls.append((t_now_us, msgs, list(arr)))
        return msgs

    def take(self) -> list:
        out, self.calls = self.calls, []
        return out


class _Columns:
    """Growing column chunks of one kind's table and of each port's entry list."""

    def __init__(self):
        self.kind_rows = {k: [] for k in KIND_NAMES}                  # per kind: list of records
        self.kind_n = dict.fromkeys(KIND_NAMES, 0)
        self.kind_chunks = {k: {f: [] for f, _, _ in KINDS[k][1]} for k in KIND_NAMES}
        self.port_chunks = {p: {"tick_us": [], "arrival_us": [], "kind": [], "row": []} for p in PORTS}

    def add(self, port: str, calls: list) -> None:
        tick, arrival, kind, row = [], [], [], []
        rows, n = self.kind_rows, self.kind_n
        for t, msgs, arr in calls:
            for m, a in zip(msgs, arr, strict=True):
                k = _KIND_OF.get(type(m))
                if k is None:
                    raise TypeError(f"--record-sensors: port {port!r} delivered a {type(m).__name__}, which a sensor "
                                    f"stream cannot hold (kinds: {', '.join(KIND_NAMES)})")
                name = KIND_NAMES[k]
                tick.append(t)
                arrival.append(a)
                kind.append(k)
                row.append(n[name])
                n[name] += 1
                rows[name].append(m)
        pc = self.port_chunks[port]
        pc["tick_us"].append(np.array(tick, np.int64))
        pc["arrival_us"].append(np.array(arrival, np.int64))
        pc["kind"].append(np.array(kind, np.int8))
        pc["row"].append(np.array(row, np.int64))

    def flush_kinds(self) -> None:
        for name, (_, fields) in KINDS.items():
            recs = self.kind_rows[name]
            if not recs:
                continue
            for f, dt, shape in fields:
                vals = [getattr(m, f) for m in recs]
                self.kind_chunks[name][f].append(np.array(vals, dt).reshape((len(recs), *shape)))
            self.kind_rows[name] = []

    def arrays(self) -> dict:
        out = {}
        for name, (_, fields) in KINDS.items():
            for f, dt, shape in fields:
                ch = self.kind_chunks[name][f]
                out[f"msg/{name}/{f}"] = np.concatenate(ch) if ch else np.zeros((0, *shape), dt)
        for p, cols in self.port_chunks.items():
            for c, ch in cols.items():
                dt = np.int8 if c == "kind" else np.int64
                out[f"port/{p}/{c}"] = np.concatenate(ch) if ch else np.zeros(0, dt)
        return out


class StreamRecorder:
    """Wraps the firmware's two ports; after each plant block drains them into columns and keeps the truth."""

    def __init__(self, imu_rx, sensor_rx, sensors):
        self.ports = {"imu": RecordingPort(imu_rx), "sensors": RecordingPort(sensor_rx)}
        self.imu_rx, self.sensor_rx = self.ports["imu"], self.ports["sensors"]
        self.truth = ErrorTruthLog(sensors)
        self._cols = _Columns()

    def after_block(self, tb) -> None:
        """Called once the firmware has ticked through block ``tb`` (its receives are all in)."""
        for name, port in self.ports.items():
            self._cols.add(name, port.take())
        self._cols.flush_kinds()
        self.truth.after_block(tb)

    def write(self, path: Path, meta: dict) -> None:
        """Write the file; ``meta``: scenario (dict), seed, links_mapping, duration_s, tick_us,
        recorded_filter, firmware (dict), links (the link report)."""
        tr = self.truth.arrays()
        n = int(round(float(meta["duration_s"]) * 1e6 / int(meta["tick_us"])))
        t, q, v, p = (a[:n] for a in tr["trajectory"])   # a run stopped mid-block: its ticks, not the block's
        sc = meta["scenario"]
        arrays = {
            "format": np.array(FORMAT), "version": np.array(VERSION, np.int64),
            "scenario_name": np.array(str(sc["name"])), "scenario_json": np.array(to_json(sc)),
            "seed": np.array(int(meta["seed"]), np.int64), "links_mapping": np.array(meta["links_mapping"]),
            "duration_s": np.array(float(meta["duration_s"])), "tick_us": np.array(int(meta["tick_us"]), np.int64),
            "recorded_filter": np.array(meta["recorded_filter"]),
            "firmware_json": np.array(to_json(meta["firmware"])), "links_json": np.array(to_json(meta["links"])),
            **self._cols.arrays(),
            "truth/t_us": np.asarray(t, np.int64), "truth/q_nb": q, "truth/v_ned_mps": v, "truth/p_ned_m": p,
            "error/t_us": tr["t_us"], "error/values": tr["values"],
            "error/baro_offset_pa": np.array(tr["baro_offset_pa"]), "error/home_alt_m": np.array(tr["home_alt_m"]),
        }
        with atomic_write(path, "wb") as f:
            np.savez_compressed(f, **arrays)


# ---------------------------------------------------------------- reading and replay
@dataclass
class TruthBlock:
    """The truth of one block of ticks, as the plant's block has it (what the recorder reads)."""

    t_us: np.ndarray
    q_nb: np.ndarray
    v_ned_mps: np.ndarray
    p_ned_m: np.ndarray


def _maker(name: str, cols: dict):
    rec, fields = KINDS[name]
    # scalars back as Python numbers (as the links deliver them), vectors as float64 rows
    per = [cols[f].tolist() if not shape else cols[f] for f, _, shape in fields]
    return lambda r: rec(*[c[r] for c in per])


def record_makers(tables: dict) -> list:
    """Per kind index (``KIND_NAMES``): ``row -> links.messages record`` over that kind's columns."""
    return [_maker(name, tables[name]) for name in KIND_NAMES]


class ReplayPort:
    """Returns, at each tick, the messages the recorded port returned at that tick (``last_arrival_us`` too)."""

    def __init__(self, tick_us: np.ndarray, arrival_us: np.ndarray, kind: np.ndarray, row: np.ndarray,
                 makers: list):
        """One port's columns (``port/P/*``); ``makers``: ``record_makers`` of the kinds' tables (shared)."""
        self._tick = tick_us.tolist()
        self._arr = arrival_us.tolist()
        self._make = makers
        self._kind = kind.tolist()
        self._row = row.tolist()
        self._i = 0
        self._n = len(self._tick)
        self.last_arrival_us: list[int] = _EMPTY

    def receive(self, t_now_us: int) -> list:
        i, tick = self._i, self._tick
        if i >= self._n or tick[i] > t_now_us:
            self.last_arrival_us = _EMPTY
            return _EMPTY
        out = []
        arr = self.last_arrival_us = []
        make, kind, row, arrival = self._make, self._kind, self._row, self._arr
        while i < self._n and tick[i] <= t_now_us:
            out.append(make[kind[i]](row[i]))
            arr.append(arrival[i])
            i += 1
        self._i = i
        return out


@dataclass
class SensorStream:
    """A loaded stream: its description, the replay ports' arrays and the truth."""

    path: Path
    scenario: dict
    seed: int
    links_mapping: str
    duration_s: float
    tick_us: int
    recorded_filter: str
    firmware: dict
    links: dict
    arrays: dict

    @property
    def n_ticks(self) -> int:
        return int(self.arrays["truth/t_us"].size)

    def ports(self) -> tuple[ReplayPort, ReplayPort]:
        """Fresh (imu_rx, sensor_rx) replay ports."""
        a = self.arrays
        tables = record_makers({k: {f: a[f"msg/{k}/{f}"] for f, _, _ in KINDS[k][1]} for k in KIND_NAMES})
        return tuple(ReplayPort(a[f"port/{p}/tick_us"], a[f"port/{p}/arrival_us"], a[f"port/{p}/kind"],
                                a[f"port/{p}/row"], tables) for p in PORTS)

    def truth_block(self, start: int, n: int) -> TruthBlock:
        a, s = self.arrays, slice(start, start + n)
        return TruthBlock(a["truth/t_us"][s], a["truth/q_nb"][s], a["truth/v_ned_mps"][s], a["truth/p_ned_m"][s])

    def error_truth(self) -> RecordedErrorTruth:
        a = self.arrays
        return RecordedErrorTruth(a["error/t_us"], a["error/values"], float(a["error/baro_offset_pa"]),
                                  float(a["error/home_alt_m"]), tuple(a[k] for k in TRUTH_KEYS))


def _expected_keys() -> list[str]:
    keys = [*META_KEYS, *TRUTH_KEYS, *ERROR_KEYS]
    keys += [f"port/{p}/{c}" for p in PORTS for c in ("tick_us", "arrival_us", "kind", "row")]
    keys += [f"msg/{k}/{f}" for k in KIND_NAMES for f, _, _ in KINDS[k][1]]
    return keys


def _read_arrays(path: Path) -> dict:
    if not path.is_file():
        raise SensorStreamError(f"--sensors {str(path)!r}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            names = set(z.files)
            if "format" not in names or str(z["format"]) != FORMAT:
                raise SensorStreamError(f"--sensors {str(path)!r}: not a kfsitl sensor stream (no format "
                                        f"{FORMAT!r})")
            version = int(z["version"]) if "version" in names else None
            if version != VERSION:
                raise SensorStreamError(f"--sensors {str(path)!r}: format version {version}, this kfsitl reads "
                                        f"version {VERSION}")
            missing = [k for k in _expected_keys() if k not in names]
            if missing:
                raise SensorStreamError(f"--sensors {str(path)!r}: missing key {missing[0]!r}"
                                        + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
            return {k: z[k] for k in _expected_keys()}
    except SensorStreamError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zipfile.LargeZipFile) as e:
        raise SensorStreamError(f"--sensors {str(path)!r}: not a readable .npz sensor stream "
                                f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'truncated'})") from None


def _check_shapes(path: Path, a: dict) -> None:
    """Column lengths and indices agree (a file cut or edited by hand fails here, not in the firmware)."""
    def bad(what: str):
        raise SensorStreamError(f"--sensors {str(path)!r}: inconsistent stream: {what}")

    for k in KIND_NAMES:
        cols = [a[f"msg/{k}/{f}"] for f, _, _ in KINDS[k][1]]
        for (f, _, shape), c in zip(KINDS[k][1], cols, strict=True):
            if c.shape[1:] != shape or c.shape[0] != cols[0].shape[0]:
                bad(f"msg/{k}/{f} has shape {c.shape}")
    for p in PORTS:
        cols = [a[f"port/{p}/{c}"] for c in ("tick_us", "arrival_us", "kind", "row")]
        if any(c.ndim != 1 or c.size != cols[0].size for c in cols):
            bad(f"port/{p} columns differ in length")
        tick, _, kind, row = cols
        if tick.size and np.any(np.diff(tick) < 0):
            bad(f"port/{p}/tick_us is not in tick order")
        if np.any((kind < 0) | (kind >= len(KIND_NAMES))):
            bad(f"port/{p}/kind out of range")
        for i, k in enumerate(KIND_NAMES):
            n = a[f"msg/{k}/t_us"].shape[0]
            r = row[kind == i]
            if r.size and (r.min() < 0 or r.max() >= n):
                bad(f"port/{p}/row points past msg/{k}")
    t = a["truth/t_us"]
    n_ticks = int(round(float(a["duration_s"]) * 1e6 / int(a["tick_us"])))
    if t.ndim != 1 or t.size != n_ticks:
        bad(f"{t.size} truth ticks for duration_s = {float(a['duration_s']):g}")
    for k, w in zip(TRUTH_KEYS[1:], (4, 3, 3), strict=True):
        if a[k].shape != (t.size, w):
            bad(f"{k} has shape {a[k].shape}")
    if a["error/values"].ndim != 2 or a["error/values"].shape != (a["error/t_us"].size, 13):
        bad(f"error/values has shape {a['error/values'].shape}")


def load_stream(path) -> SensorStream:
    """Read and check a stream file; any problem is a ``SensorStreamError`` (one line)."""
    path = Path(path)
    a = _read_arrays(path)
    _check_shapes(path, a)
    try:
        sc, fw, links = (json.loads(str(a[k])) for k in ("scenario_json", "firmware_json", "links_json"))
    except json.JSONDecodeError as e:
        raise SensorStreamError(f"--sensors {str(path)!r}: bad JSON in the stream's description ({e})") from None
    return SensorStream(path, sc, int(a["seed"]), str(a["links_mapping"]), float(a["duration_s"]),
                        int(a["tick_us"]), str(a["recorded_filter"]), fw, links, a)
