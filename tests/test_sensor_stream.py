"""Recorded sensor streams (hil/sensor_stream.py): the ports' round trip, replay into another filter bit for bit,
the same RMSE and NEES, and the bad files and flag mismatches that exit 2 with one line."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from hil.sensor_stream import (
    FORMAT,
    VERSION,
    RecordingPort,
    ReplayPort,
    SensorStreamError,
    _Columns,
    load_stream,
    record_makers,
)
from links.messages import BaroSample, GnssFix, ImuSample, MagSample
from tests.conftest import kfsitl

RUN = ("--mavlink-out", "none", "--zenoh", "none", "--quiet")
FILES = ("estimate.csv", "truth.csv", "telemetry.tlog")


class _HandPort:
    """A link port returning hand-made messages at given ticks."""

    def __init__(self, script: dict):
        self.script = script
        self.last_arrival_us: list = []

    def receive(self, t_us: int) -> list:
        msgs, arr = self.script.get(t_us, ([], []))
        self.last_arrival_us = list(arr)
        return list(msgs)


def _fields(m) -> tuple:
    return tuple((type(v), v.tolist() if isinstance(v, np.ndarray) else v)
                 for v in (getattr(m, f) for f in m.__slots__))


def test_recorded_ports_replay_the_same_messages_arrivals_and_types():
    g = np.array([0.1, -0.2, 0.3])
    script = {
        1000: ([ImuSample(1000, g, g * 2)], [1000]),
        3000: ([ImuSample(2000, g + 1, g, False), ImuSample(3000, g - 1, g)], [2500, 3000]),
    }
    other = {
        2000: ([MagSample(1800, np.array([0.2, 0.0, 0.4]), False), BaroSample(1900, 101000.5, 21.5, False)],
               [1950, 1990]),
        4000: ([GnssFix(3100, 47.1, 8.5, 500.25, np.array([1.0, 2.0, -0.5]), 3, 12, 1.5, 2.5, 0.3),
                MagSample(3900, np.array([0.1, 0.1, 0.1]))], [3990, 4000]),
    }
    rec = {"imu": RecordingPort(_HandPort(script)), "sensors": RecordingPort(_HandPort(other))}
    seen = {"imu": {}, "sensors": {}}
    ticks = range(1000, 6000, 1000)
    for t in ticks:
        for name, port in rec.items():
            msgs = port.receive(t)
            seen[name][t] = ([_fields(m) for m in msgs], list(port.last_arrival_us))
    cols = _Columns()
    for name, port in rec.items():
        cols.add(name, port.take())
    cols.flush_kinds()
    a = cols.arrays()
    tables = {k: {f: a[key] for key in a if key.startswith(f"msg/{k}/") for f in [key.split("/")[2]]}
              for k in ("imu", "mag", "baro", "gnss")}
    for name in ("imu", "sensors"):
        rp = ReplayPort(a[f"port/{name}/tick_us"], a[f"port/{name}/arrival_us"], a[f"port/{name}/kind"],
                        a[f"port/{name}/row"], record_makers(tables))
        for t in ticks:
            msgs = rp.receive(t)
            assert ([_fields(m) for m in msgs], list(rp.last_arrival_us)) == seen[name][t], (name, t)
    assert seen["sensors"][2000][1] == [1950, 1990] and seen["imu"][2000] == ([], [])


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 20 s cruise recorded under eskf on the default mapping, seed 3."""
    d = tmp_path_factory.mktemp("stream")
    r = kfsitl("run", "--duration", "20", "--seed", "3", "--out", str(d / "rec"), "--record-sensors", *RUN)
    assert r.returncode == 0, r.stderr
    return d


def _pair(d, name: str, *flags: str, stream=None):
    """(direct run dir, replay dir) of ``--filter name`` with ``flags``."""
    direct, replay = d / f"direct-{name}", d / f"replay-{name}"
    r = kfsitl("run", "--duration", "20", "--seed", "3", "--out", str(direct), *flags, *RUN)
    assert r.returncode == 0, r.stderr
    r = kfsitl("run", "--sensors", str(stream or d / "rec" / "sensors.npz"), "--out", str(replay), *flags, *RUN)
    assert r.returncode == 0, r.stderr
    return direct, replay


def _scores(out) -> dict:
    rep = json.loads((out / "report.json").read_text())
    return {k: rep[k] for k in ("attitude_rmse_deg", "position_rmse_m", "velocity_rmse_mps", "nees", "nis",
                                "fusion", "counters", "scored_samples")}


def test_stream_is_self_describing(recorded):
    s = load_stream(recorded / "rec" / "sensors.npz")
    assert (s.seed, s.links_mapping, s.duration_s, s.recorded_filter) == (3, "default", 20.0, "eskf")
    assert s.scenario["name"] == "cruise" and s.n_ticks == 20_000
    with np.load(recorded / "rec" / "sensors.npz", allow_pickle=False) as z:
        assert str(z["format"]) == FORMAT and int(z["version"]) == VERSION
        assert json.loads(str(z["scenario_json"]))["vehicle"] == s.scenario["vehicle"]
        assert z["msg/imu/t_us"].size >= 19_900 and z["msg/gnss/t_us"].size > 0


@pytest.mark.parametrize("name", ["inekf", "mekf", "ukfm"])
def test_replay_into_another_filter_equals_its_direct_run(recorded, name):
    direct, replay = _pair(recorded, name, "--filter", name)
    for f in FILES:
        assert (direct / f).read_bytes() == (replay / f).read_bytes(), f
    assert _scores(direct) == _scores(replay)
    src = json.loads((replay / "report.json").read_text())["source"]
    assert src["kind"] == "sensor_stream" and src["recorded_filter"] == "eskf"
    assert json.loads((direct / "report.json").read_text())["source"]["kind"] == "plant"
    if name == "ukfm":                     # a filter with NEES, recorded under another one
        assert _scores(replay)["nees"]["9dof"]["epochs"] > 100


def test_replay_of_the_hil_mapping_equals_its_direct_run(tmp_path):
    r = kfsitl("run", "--duration", "20", "--seed", "3", "--links", "hil", "--out", str(tmp_path / "rec"),
               "--record-sensors", *RUN)
    assert r.returncode == 0, r.stderr
    direct, replay = _pair(tmp_path, "inekf", "--filter", "inekf", "--links", "hil")
    for f in FILES:
        assert (direct / f).read_bytes() == (replay / f).read_bytes(), f
    assert _scores(direct) == _scores(replay)


def _rewrite(src, dst, drop=(), change=None):
    with np.load(src, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files if k not in drop}
    a.update(change or {})
    np.savez(dst, **a)


def _bad_files(tmp, src) -> dict:
    (tmp / "text.npz").write_text("not a zip\n")
    data = src.read_bytes()
    (tmp / "cut.npz").write_bytes(data[: len(data) // 2])
    _rewrite(src, tmp / "v99.npz", change={"version": np.array(99)})
    _rewrite(src, tmp / "nokey.npz", drop=("msg/baro/pressure_pa",))
    _rewrite(src, tmp / "short.npz", change={"truth/t_us": np.arange(10)})
    with np.load(src, allow_pickle=False) as z:
        row = z["port/sensors/row"].copy()
    row[-1] = 10**9
    _rewrite(src, tmp / "row.npz", change={"port/sensors/row": row})
    _rewrite(src, tmp / "pickled.npz", change={"scenario_json": np.array([{"a": 1}], dtype=object)})
    with zipfile.ZipFile(tmp / "other.npz", "w") as z:
        z.writestr("x.npy", b"")
    return {"missing.npz": "no such file", "text.npz": "not a readable .npz", "cut.npz": "not a readable .npz",
            "v99.npz": "format version 99", "nokey.npz": "missing key 'msg/baro/pressure_pa'",
            "short.npz": "inconsistent stream", "row.npz": "row points past", "pickled.npz": "not a readable",
            "other.npz": "not a kfsitl sensor stream"}


def test_bad_stream_files_raise_one_line(recorded, tmp_path):
    for name, needle in _bad_files(tmp_path, recorded / "rec" / "sensors.npz").items():
        with pytest.raises(SensorStreamError) as e:
            load_stream(tmp_path / name)
        assert needle in str(e.value) and "\n" not in str(e.value), (name, str(e.value))


def _one_error_line(r, needle: str) -> None:
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("kfsitl: error:") and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_bad_files_and_mismatched_flags_exit_2(recorded, tmp_path):
    stream = str(recorded / "rec" / "sensors.npz")
    bad = _bad_files(tmp_path, recorded / "rec" / "sensors.npz")
    for name in ("missing.npz", "cut.npz", "v99.npz", "nokey.npz"):
        _one_error_line(kfsitl("run", "--sensors", str(tmp_path / name), "--out", str(tmp_path / "o"), *RUN,
                               timeout=120), bad[name])
    cases = [
        (["--seed", "4"], "--seed 4: the sensor stream"),
        (["--duration", "10"], "--duration 10: the sensor stream"),
        (["--links", "hil"], "--links hil: the sensor stream"),
        (["--scenario", "turns"], "--scenario turns: the sensor stream"),
        (["--record-sensors"], "--record-sensors cannot be combined with --sensors"),
    ]
    for flags, needle in cases:
        _one_error_line(kfsitl("run", "--sensors", stream, "--out", str(tmp_path / "o"), *flags, *RUN,
                               timeout=120), needle)
    assert not (tmp_path / "o").exists()
    # the run would remove OUT/sensors.npz before it starts: replaying it from there is refused
    _one_error_line(kfsitl("run", "--sensors", stream, "--out", str(recorded / "rec"), *RUN, timeout=120),
                    "choose another --out")
    assert (recorded / "rec" / "sensors.npz").is_file()


def test_matching_flags_are_accepted(recorded, tmp_path):
    out = tmp_path / "same"
    out.mkdir()
    (out / "sensors.npz").write_bytes(b"an earlier run's stream")     # a kfsitl output: removed first
    r = kfsitl("run", "--sensors", str(recorded / "rec" / "sensors.npz"), "--seed", "3", "--duration", "20",
               "--scenario", "cruise", "--links", "default", "--out", str(out), *RUN)
    assert r.returncode == 0, r.stderr
    for f in FILES:
        assert (recorded / "rec" / f).read_bytes() == (out / f).read_bytes(), f
    assert not (out / "sensors.npz").exists()
