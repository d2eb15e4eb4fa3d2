"""The innovation log (issue 16): every fusion attempt, fused or rejected, in OUT/innovations.csv.

* the attempt ring (estimator/core/attempts.py): wrap, batched drain, overflow and unlogged counts, the
  fields an attempt did not reach blanked;
* several attempts inside one filter call all land in the ring (what sampling the status array after
  each call would miss), for every filter ``kfsitl run`` offers;
* per filter, a 20 s ``kfsitl run``: the CSV's rows per kind are report.json's fused + rejected, the mean
  NIS of its fused rows is report.json's NIS summary, rejected rows carry a reason, and test ratios above
  1 are exactly the gate rejections;
* ``kfsitl replay`` writes it too.
The cost (≤ 5 % of the real-time factor) is a benchmark: ``kfsitl bench innovations``.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from estimator.core.attempts import AH_OVERFLOW, AH_UNLOGGED, AttemptRing
from estimator.core.status import (
    FUSE_REJECT_GATE,
    FUSE_REJECT_NONFINITE,
    FUSE_REJECT_NOT_PD,
    MEAS,
    MEAS_DIM,
    MEAS_KINDS,
    attempt_dtype,
    new_status,
)
from estimator.eskf.filter import EskfConfig
from firmware_sim.estimator_task import FILTERS, make_filter
from firmware_sim.innovation_log import HEADER, InnovationLog, reason_name

REASONS = {"nonfinite", "gate", "not_pd", "numeric", "accel_norm"}
ULOG = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "ulog"
CUBE = ULOG / "pyulog_sample_log_small_cubeorange.ulg"


# ------------------------------------------------------------------------------------------ the ring
def _attempt(st, kind, t_us, nis, flags=0):
    """Make the status record of ``kind`` look like one more attempt (as a kernel leaves it)."""
    rec = st[MEAS[kind]]
    rec["t_us"], rec["dim"], rec["flags"], rec["nis"], rec["test_ratio"] = t_us, MEAS_DIM[kind], flags, nis, nis / 9
    rec["innov"][:] = nis
    rec["innov_var"][:] = 2 * nis
    rec["fused"] = flags == 0
    if flags == 0:
        rec["n_fused"] += 1
    else:
        rec["n_rejected"] += 1


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_ring_wraps_drains_in_batches_and_counts_overflow(dtype):
    ring = AttemptRing(dtype, capacity=8)
    st = new_status(dtype)
    out = np.zeros(5, attempt_dtype(dtype))          # smaller than the ring: a drain takes what fits
    got = []
    t = 0
    for batch in (3, 6, 7, 2):                        # 18 attempts through an 8-record ring: it wraps twice
        for _ in range(batch):
            t += 1
            _attempt(st, "baro" if t % 3 else "gnss_pos", t, float(t))
            ring.capture(st)
        while (n := ring.drain(out)) > 0:
            got.extend(out[:n].tolist())
    assert [r[4] for r in got] == list(range(1, 19))                       # t_us in attempt order
    assert [MEAS_KINDS[r[5]] for r in got] == ["baro" if k % 3 else "gnss_pos" for k in range(1, 19)]
    assert [r[3] for r in got] == [float(k) for k in range(1, 19)]       # nis
    assert ring.ah[AH_OVERFLOW] == 0 and ring.ah[AH_UNLOGGED] == 0
    # a ring nobody drains: full at 8, the rest counted, never overwritten
    for _ in range(11):
        t += 1
        _attempt(st, "mag", t, 1.0)
        ring.capture(st)
    assert ring.ah[AH_OVERFLOW] == 3
    assert ring.drain(np.zeros(16, attempt_dtype(dtype))) == 8
    # two attempts between two captures: one row, the other counted as unlogged
    _attempt(st, "mag", t + 1, 1.0)
    _attempt(st, "mag", t + 2, 2.0)
    ring.capture(st)
    assert ring.ah[AH_UNLOGGED] == 1 and ring.drain(out) == 1


def test_ring_blanks_what_an_attempt_did_not_reach():
    ring = AttemptRing(np.float64, capacity=4)
    st = new_status(np.float64)
    _attempt(st, "gnss_vel", 1, 4.0)                                    # fused: everything set
    ring.capture(st)
    st[MEAS["gnss_vel"]]["flags"] = FUSE_REJECT_NONFINITE               # the record keeps the stale values
    st[MEAS["gnss_vel"]]["fused"] = False
    st[MEAS["gnss_vel"]]["n_rejected"] += 1
    ring.capture(st)
    st[MEAS["gnss_vel"]]["flags"] = FUSE_REJECT_NOT_PD
    st[MEAS["gnss_vel"]]["n_rejected"] += 1
    ring.capture(st)
    out = np.zeros(4, attempt_dtype(np.float64))
    assert ring.drain(out) == 3
    ok, nonfinite, not_pd = out[:3]
    assert ok["nis"] == 4.0 and ok["fused"] == 1 and np.all(ok["innov"] == 4.0)
    assert math.isnan(nonfinite["nis"]) and math.isnan(nonfinite["test_ratio"]) and np.all(np.isnan(nonfinite["innov"]))
    assert not_pd["innov"][0] == 4.0 and math.isnan(not_pd["nis"]) and math.isnan(not_pd["test_ratio"])
    assert reason_name(int(nonfinite["flags"])) == "nonfinite" and reason_name(FUSE_REJECT_GATE | 8) == "gate"


# ------------------------------------------------------------------ several attempts in one filter call
def _aligned(name, dtype=np.float64):
    f = make_filter(name, dtype, EskfConfig())
    g = np.array([0.0, 0.0, -9.80665])
    mag = np.asarray(EskfConfig().mag_ned_gauss, float)
    for k in range(60):
        f.imu(k * 1000, np.zeros(3), g)
    f.initialise(59_000, g, mag, np.zeros(3), np.zeros(3))
    return f, g, mag


@pytest.mark.parametrize("name", sorted(FILTERS))
def test_every_attempt_of_one_call_reaches_the_ring(name):
    """Five measurements sampled at one instant are fused inside one ``imu`` call: five rows, in order,
    each with its own innovation (the status record only keeps the last)."""
    f, g, mag = _aligned(name)
    out = np.zeros(64, attempt_dtype(f.x.dtype))
    f.drain_attempts(out)
    before = {k: int(f.status[MEAS[k]]["n_fused"] + f.status[MEAS[k]]["n_rejected"]) for k in MEAS_KINDS}
    t_s = 60_000                 # the MEKF adapter fuses a magnetometer sample as a magnetic heading
    for j in range(5):
        assert f.push("mag", t_s, mag + 0.01 * (j + 1), np.full(3, 1e-4)) == 0
    for k in range(60, 400):
        f.imu(k * 1000, np.zeros(3), g)
    n = f.drain_attempts(out)
    rows = out[:n]
    moved = {k: int(f.status[MEAS[k]]["n_fused"] + f.status[MEAS[k]]["n_rejected"]) - before[k] for k in MEAS_KINDS}
    for k in MEAS_KINDS:
        assert int(np.sum(rows["kind"] == MEAS[k])) == moved[k], (k, moved)
    fused_kind = MEAS["heading"] if name == "mekf" else MEAS["mag"]
    ours = rows[(rows["kind"] == fused_kind) & (rows["t_us"] == t_s)]
    assert len(ours) == 5, rows[["t_us", "kind", "fused", "flags"]]
    assert len({float(r["innov"][0]) for r in ours}) == 5            # five different innovations, not one copied
    assert f.counters()["n_attempt_overflow"] == 0 and f.counters()["n_attempt_unlogged"] == 0


def _moved(f) -> np.ndarray:
    return np.array([int(r["n_fused"] + r["n_rejected"]) for r in f.status])


@pytest.mark.parametrize("name", sorted(FILTERS))
def test_each_call_leaves_its_own_attempts_in_the_ring(name):
    """A static vehicle fed at the firmware's rates (IMU 1 kHz, mag and baro 50 Hz, GNSS 5 Hz): after
    every ``imu`` and every ``push`` the ring holds exactly the attempts that call made, kind by kind
    (an attempt path that did not capture would show up one call late, or merged)."""
    f, g, mag = _aligned(name)
    out = np.zeros(64, attempt_dtype(f.x.dtype))
    f.drain_attempts(out)
    calls = {"imu": 0, "push": 0}
    total = 0

    def check(call):
        nonlocal before, total
        n = f.drain_attempts(out)
        now = _moved(f)
        got = np.bincount(out["kind"][:n], minlength=len(MEAS_KINDS))
        assert np.array_equal(got, now - before), (call, got, now - before)
        if n:
            calls[call] += 1
        total += n
        before = now

    before = _moved(f)
    for k in range(60, 3000):
        t = k * 1000
        f.imu(t, np.zeros(3), g)
        check("imu")
        if k % 20 == 0:
            f.push("mag", t, mag, np.full(3, 1e-4))
            check("push")
            f.push("baro", t, (0.0,), (0.25,))
            check("push")
        if k % 200 == 0:
            f.push("gnss_pos", t, np.zeros(3), np.full(3, 0.25))
            check("push")
            f.push("gnss_vel", t, np.zeros(3), np.full(3, 0.01))
            check("push")
    assert total > 100 and calls["imu"] > 50
    if name == "mekf":                  # its GNSS-velocity tilt reference fuses inside ``push``
        assert calls["push"] >= 5
    assert f.counters()["n_attempt_overflow"] == 0 and f.counters()["n_attempt_unlogged"] == 0


# --------------------------------------------------------------------------------- whole runs, per filter
def _read(path: Path) -> list[dict]:
    with path.open() as fh:
        head = fh.readline().rstrip("\n")
        assert head == HEADER
        return list(csv.DictReader([head + "\n", *fh]))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from tools.run_cli import run_command

    done = {}

    def get(name: str):
        if name not in done:
            d = tmp_path_factory.mktemp(f"innov-{name}")
            rc = run_command(["--filter", name, "--duration", "20", "--out", str(d), "--quiet",
                              "--mavlink-out", "none"])
            assert rc == 0
            done[name] = (json.loads((d / "report.json").read_text()), _read(d / "innovations.csv"))
        return done[name]
    return get


@pytest.mark.parametrize("name", sorted(FILTERS))
def test_run_innovation_log_agrees_with_report(runs, name):
    rep, rows = runs(name)
    fusion, nis = rep["fusion"], rep["nis"]
    assert rows and fusion
    assert rep["counters"]["n_attempt_overflow"] == 0 and rep["counters"]["n_attempt_unlogged"] == 0
    kinds = {r["kind"] for r in rows}
    assert kinds == set(fusion), (kinds, set(fusion))
    for kind, f in fusion.items():
        mine = [r for r in rows if r["kind"] == kind]
        fused = [r for r in mine if r["fused"] == "1"]
        assert len(mine) == f["fused"] + f["rejected"], kind
        assert len(fused) == f["fused"], kind
        if f["fused"]:
            mean = sum(float(r["nis"]) for r in fused) / len(fused)
            assert mean == pytest.approx(nis[kind]["mean"], rel=1e-9, abs=1e-12), kind
    t_prev = {}
    for r in rows:
        dim = int(r["dim"])
        assert dim == MEAS_DIM[r["kind"]] or (r["kind"], dim) == ("heading", 1)
        assert dim <= 3
        assert all(r[f"innov_{k}"] == "" for k in range(dim, 3))
        if r["fused"] == "1":
            assert r["reason"] == ""
            assert all(r[f"innov_{k}"] != "" and r[f"innov_var_{k}"] != "" for k in range(dim))
            assert float(r["test_ratio"]) <= 1.0
        else:
            assert r["fused"] == "0" and r["reason"] in REASONS, r
        ratio = float(r["test_ratio"]) if r["test_ratio"] else math.nan
        # test ratios above 1 are exactly the gate rejections (the MEKF's norm gate has its own ratio)
        assert (ratio > 1.0) == (r["reason"] in ("gate", "accel_norm")), r
        # attempt order: on the delayed horizon every measurement is fused at its sample time, oldest first
        # (the MEKF fuses a velocity fix when it arrives, against its past attitude: per kind only)
        key = r["kind"] if name == "mekf" else "all"
        assert int(r["t_us"]) >= t_prev.get(key, -1), r
        t_prev[key] = int(r["t_us"])


def test_run_writes_float32_repr_exact(tmp_path):
    """float32: %.9g cells read back as float32 are the filter's numbers (the NIS sum in float32 agrees)."""
    from tools.run_cli import run_command

    assert run_command(["--filter", "eskf", "--dtype", "float32", "--duration", "12", "--out", str(tmp_path),
                        "--quiet", "--mavlink-out", "none"]) == 0
    rep = json.loads((tmp_path / "report.json").read_text())
    rows = _read(tmp_path / "innovations.csv")
    for kind, f in rep["fusion"].items():
        fused = [r for r in rows if r["kind"] == kind and r["fused"] == "1"]
        assert len(fused) == f["fused"]
        vals = [np.float32(r["nis"]) for r in fused]
        assert all("%.9g" % float(v) == r["nis"] for v, r in zip(vals, fused, strict=True))   # round trip
        total = np.float32(0.0)
        for v in vals:                           # the kernel's own float32 running sum, bit for bit
            total = np.float32(total + v)
        assert float(total) / len(vals) == rep["nis"][kind]["mean"], kind


def test_innovation_log_writer_formats(tmp_path):
    log = InnovationLog(np.float64, 4)
    b = log.buffer
    b[0]["t_us"], b[0]["kind"], b[0]["dim"], b[0]["fused"], b[0]["flags"] = 5, MEAS["baro"], 1, 1, 0
    b[0]["innov"][:] = [0.1, 9, 9, 9, 9, 9]
    b[0]["innov_var"][:] = [1 / 3, 9, 9, 9, 9, 9]
    b[0]["nis"], b[0]["test_ratio"] = 0.03, 0.001
    b[1] = b[0]
    b[1]["fused"], b[1]["flags"], b[1]["nis"], b[1]["test_ratio"] = 0, FUSE_REJECT_NONFINITE, np.nan, np.nan
    b[1]["innov"][:] = np.nan
    log.take(2)
    assert log.write_csv(tmp_path / "i.csv") == 2
    lines = (tmp_path / "i.csv").read_text().splitlines()
    assert lines[0] == HEADER
    assert lines[1] == "5,baro,1,,0.001,0.029999999999999999,1,0.10000000000000001,,,0.33333333333333331,,"
    assert lines[2] == "5,baro,0,nonfinite,,,1,,,,0.33333333333333331,,"


# -------------------------------------------------------------------------------------------- bench
def test_bench_innovations_alternates_on_and_off(tmp_path):
    """The cost bench's shape (the figure itself is measured on the bench, not asserted here): the off
    runs write no innovation log, the ratio is the median of the pairs'."""
    from tools.bench_innovations import run_bench_innovations

    out = tmp_path / "b.json"
    assert run_bench_innovations(str(out), duration_s=4.0, n_pairs=2) == 0
    (c,) = json.loads(out.read_text())["cases"]
    assert c["filter"] == "eskf" and len(c["pairs"]) == 2 and c["rows"] > 100 and c["rows_off"] == 0
    assert c["ratio_median"] == pytest.approx(float(np.median([a / b for a, b in c["pairs"]])))
    assert set(c["parts_ns"]) == {"imu_check", "push_step", "kernel_capture", "drain_half_ring"}
    assert all(v > 0 for v in c["parts_ns"].values()) and 0 < c["accounted_pct"] < 100
    assert 0.5 < c["task_cpu_ratio"] < 2 and c["task_rows"] > 500     # 12 s of samples, ~110 attempts/s


# ------------------------------------------------------------------------------------------- replay
def test_replay_writes_innovations(tmp_path):
    if not CUBE.is_file():
        pytest.skip(f"shared PX4 log not present: {CUBE}")
    from tools.cli import main

    assert main(["replay", str(CUBE), "--to", "15", "--out", str(tmp_path), "--quiet"]) == 0
    rows = _read(tmp_path / "innovations.csv")
    cmp = json.loads((tmp_path / "compare.json").read_text())
    assert rows
    for kind, s in cmp["sensors"].items():
        mine = [r for r in rows if r["kind"] == kind]
        assert len(mine) == s["fused"] + s["rejected"], kind
        assert s["recorded"] == s["fused"] == sum(r["fused"] == "1" for r in mine)
