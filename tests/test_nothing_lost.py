"""Nothing lost (issue 17): atomic output files, and SIGINT / SIGTERM ending a run or a replay at a tick boundary.

* ``links/atomic_file.py``: a file appears complete or not at all; no temporary file survives an error.
* A run stopped by ``cfg.stop`` after N ticks ends exactly there, and its files are the first N ms of
  the uninterrupted run's, byte for byte (estimate.csv and truth.csv rows, the tlog's records).
* A ``kfsitl run --duration 120`` subprocess sent SIGINT (to its process group, as a terminal's Ctrl-C
  is) exits 130, SIGTERM (to its PID, as ``kill`` does) exits 143; then every output file is read:
  CSVs (their 10 ms rows up to the time reached), report.json (strict JSON, ``interrupted``,
  ``sim_time_reached_s``), the tlog record by record and by pymavlink, params.txt by the param reader.
  The same for ``kfsitl replay`` on a shared PX4 log.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT, SHARED_DATA

RUN_FILES = {"report.json", "estimate.csv", "truth.csv", "telemetry.tlog", "params.txt",
             "nees.csv", "timing.json", "report.html", "innovations.csv"}
REPLAY_FILES = {"compare.json", "estimate.csv", "reference.csv", "attitude.png", "telemetry.tlog", "params.txt",
                "report.html", "innovations.csv"}
REPLAY_LOG = SHARED_DATA / "ulog" / "pyulog_sample_auavx21_2016.ulg"      # 69 s of log


# ---------------------------------------------------------------- the atomic file helper

def test_atomic_write_appears_complete_or_not_at_all(tmp_path):
    from links.atomic_file import AtomicFile, atomic_write, stale_temp_files

    target = tmp_path / "report.json"
    target.write_text("old\n")
    with atomic_write(target, "w") as f:
        f.write("new")
        assert target.read_text() == "old\n"          # the old file until the block ends
        assert len(stale_temp_files(tmp_path, "report.json")) == 1
    assert target.read_text() == "new" and stale_temp_files(tmp_path, "report.json") == []
    with pytest.raises(KeyboardInterrupt):
        with atomic_write(target, "w") as f:
            f.write("half")
            raise KeyboardInterrupt
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]
    # the permissions of a plain open() (the umask's), not mkstemp's 0600
    plain = tmp_path / "plain"
    plain.write_text("")
    assert target.stat().st_mode == plain.stat().st_mode
    # a streaming file (the tlog) never committed: its temporary file goes with the object
    af = AtomicFile(tmp_path / "t.tlog", "wb")
    af.file.write(b"x" * 10)
    tmp = af.tmp_path
    assert tmp.parent == tmp_path and tmp.is_file()
    del af
    assert not tmp.exists() and not (tmp_path / "t.tlog").exists()


def test_prepare_out_dir_removes_a_killed_runs_temporary_files(tmp_path):
    from links.atomic_file import temp_name
    from tools.outputs import prepare_out_dir

    left = temp_name(tmp_path / "telemetry.tlog")
    left.write_bytes(b"half a tlog")
    mine = tmp_path / ".mine.tmp"
    mine.write_text("the user's")
    prepare_out_dir(tmp_path)
    assert not left.exists() and mine.exists()


# ---------------------------------------------------------------- a stop at a tick, in process

def _stopped_after(n_ticks: int):
    calls = [0]

    def stop() -> bool:
        calls[0] += 1
        return calls[0] > n_ticks

    return stop


def _run_into(out: Path, duration_s: float, stop=None):
    from hil.run import RunConfig, run
    from hil.scenario import load_scenario
    from tools.report import write_outputs

    out.mkdir()
    res = run(RunConfig(scenario=load_scenario("cruise"), duration_s=duration_s, out_dir=out, mavlink_out=None,
                        plant="inline", stop=stop))
    return res, write_outputs(res, out, time.perf_counter(), interrupted=res.stopped_early)


def test_a_stop_ends_the_run_at_that_tick_and_keeps_the_first_part_byte_for_byte(tmp_path):
    n = 2345                                               # mid-block (blocks are 1000 ticks), mid-row
    res, rep = _run_into(tmp_path / "stopped", 4.0, _stopped_after(n))
    assert res.stopped_early and rep["interrupted"] is True
    assert rep["sim_time_reached_s"] == pytest.approx(n * 1e-3) and rep["sim_time_requested_s"] == 4.0
    full, rep_full = _run_into(tmp_path / "full", 4.0)
    assert not full.stopped_early and rep_full["interrupted"] is False and rep_full["sim_time_reached_s"] == 4.0
    for name in ("estimate.csv", "truth.csv"):
        part = (tmp_path / "stopped" / name).read_text().splitlines()
        whole = (tmp_path / "full" / name).read_text().splitlines()
        assert len(part) == 1 + n // 10                    # the header, then a row per 10 ms tick run
        assert part == whole[:len(part)]
    part = (tmp_path / "stopped" / "telemetry.tlog").read_bytes()
    whole = (tmp_path / "full" / "telemetry.tlog").read_bytes()
    stamps = [t for t, _ in _tlog_records(part)]
    assert 0 < len(part) < len(whole) and whole.startswith(part)
    assert stamps[-1] <= n * 1000 and any(t > n * 1000 for t, _ in _tlog_records(whole))


# ---------------------------------------------------------------- reading every output file

def _tlog_records(data: bytes) -> list[tuple[int, bytes]]:
    """(stamp µs, MAVLink 2 frame) per record; the file must end exactly at a record's end."""
    out, i = [], 0
    while i < len(data):
        assert len(data) - i >= 8 + 12, f"a partial record at byte {i}"
        (t_us,) = struct.unpack_from(">Q", data, i)
        assert data[i + 8] == 0xFD, f"no MAVLink 2 frame at byte {i + 8}"
        n = 12 + data[i + 9] + (13 if data[i + 10] & 1 else 0)
        assert i + 8 + n <= len(data), f"a partial frame at byte {i + 8}"
        out.append((t_us, data[i + 8:i + 8 + n]))
        i += 8 + n
    return out


def _check_tlog(path: Path, reached_us: int) -> None:
    from pymavlink import mavutil

    records = _tlog_records(path.read_bytes())
    assert records and all(t <= reached_us for t, _ in records)
    mlog = mavutil.mavlink_connection(str(path))
    kinds = {}
    while (m := mlog.recv_msg()) is not None:
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
    assert "BAD_DATA" not in kinds and sum(kinds.values()) == len(records)
    assert kinds.get("HEARTBEAT", 0) >= int(reached_us // 1_000_000) - 1           # 1 Hz
    last_att = max(t for t, f in records if int.from_bytes(f[7:10], "little") == 30)   # ATTITUDE
    assert reached_us - last_att <= 20_000 + 1000                                     # 50 Hz to the end


def _check_rows(path: Path, reached_us: int, n_cols: int) -> np.ndarray:
    with path.open() as fh:
        rows = list(csv.reader(fh))
    assert len(rows[0]) == n_cols and all(len(r) == n_cols for r in rows[1:])
    t = np.array([int(r[0]) for r in rows[1:]])
    assert t.size == reached_us // 10_000                 # every 10 ms row up to the time reached
    assert np.all(np.diff(t) == 10_000) and t[0] == 10_000 and 0 <= reached_us - t[-1] < 10_000
    return t


def _check_params(path: Path) -> None:
    from firmware_sim.mav_params import read_param_file, specs_for

    assert len(read_param_file(str(path), specs_for("eskf"))) > 5


def _check_page(out: Path) -> None:
    """report.html is whole: written after the other files, it ends with the page's last tag."""
    page = (out / "report.html").read_text(encoding="utf-8")
    assert page.rstrip().endswith("</html>")


def _no_temporary_files(out: Path, expected: set) -> None:
    names = {p.name for p in out.iterdir()}
    assert names == expected, f"left: {sorted(names - expected)}, missing: {sorted(expected - names)}"


def _wait_in_loop(p: subprocess.Popen, out: Path, min_bytes: int, timeout_s: float = 420) -> None:
    """Until the run's (temporary) tlog holds ``min_bytes``: the loop is running and has flown a while."""
    from links.atomic_file import stale_temp_files

    deadline = time.monotonic() + timeout_s
    while True:
        assert p.poll() is None, "the run ended before it was signalled"
        assert time.monotonic() < deadline, "the run never reached its loop"
        tmp = stale_temp_files(out, "telemetry.tlog") if out.is_dir() else []
        if tmp and tmp[0].stat().st_size >= min_bytes:
            return
        time.sleep(0.1)


def _signal_and_wait(cmd: list[str], out: Path, sig: int, min_bytes: int, tmp_path: Path):
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(ROOT))
    with open(tmp_path / "stdout", "w") as so, open(tmp_path / "stderr", "w") as se:
        p = subprocess.Popen([sys.executable, "-m", "tools.cli", *cmd], cwd=ROOT, env=env, stdout=so, stderr=se,
                             start_new_session=True)
        try:
            _wait_in_loop(p, out, min_bytes)
            if sig == signal.SIGINT:
                os.killpg(p.pid, sig)          # a terminal's Ctrl-C: the whole group (the plant worker too)
            else:
                p.send_signal(sig)             # `kill PID`
            p.wait(timeout=120)
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    return p.returncode, (tmp_path / "stdout").read_text(), (tmp_path / "stderr").read_text()


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signalled_run_stops_and_every_output_file_is_complete(tmp_path, sig, code):
    out = tmp_path / "out"
    rc, stdout, stderr = _signal_and_wait(["run", "--duration", "120", "--mavlink-out", "none", "--out", str(out)],
                                          out, sig, 24 * 1024, tmp_path)
    assert rc == code, stderr
    assert "Traceback" not in stderr and f"interrupted ({signal.Signals(sig).name})" in stderr
    assert "(interrupted)" in stdout
    _no_temporary_files(out, RUN_FILES)
    rep = json.loads((out / "report.json").read_text(),
                     parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    reached_s = rep["sim_time_reached_s"]
    assert rep["interrupted"] is True and rep["sim_time_requested_s"] == 120.0
    assert 1.0 < reached_s < 120.0 and rep["duration_s"] == reached_s
    reached_us = round(reached_s * 1e6)
    assert reached_us % 1000 == 0                         # a tick boundary
    t_est = _check_rows(out / "estimate.csv", reached_us, 20)
    t_tru = _check_rows(out / "truth.csv", reached_us, 14)
    assert np.array_equal(t_est, t_tru)
    truth = np.genfromtxt(out / "truth.csv", delimiter=",", skip_header=1)
    assert np.all(np.isfinite(truth))
    est = np.genfromtxt(out / "estimate.csv", delimiter=",", skip_header=1)
    assert np.all(np.isfinite(est[-1]))                   # aligned and published to the last row
    _check_tlog(out / "telemetry.tlog", reached_us)
    _check_params(out / "params.txt")
    _check_page(out)
    json.loads((out / "timing.json").read_text())
    nees = np.genfromtxt(out / "nees.csv", delimiter=",", names=True)
    assert nees.size > 0 and nees["t_us"][-1] <= reached_us


@pytest.mark.skipif(not REPLAY_LOG.is_file(), reason=f"the shared PX4 log {REPLAY_LOG} is not on this machine")
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signalled_replay_stops_and_every_output_file_is_complete(tmp_path, sig, code):
    out = tmp_path / "out"
    rc, _, stderr = _signal_and_wait(["replay", str(REPLAY_LOG), "--realtime", "--out", str(out)],
                                     out, sig, 16 * 1024, tmp_path)
    assert rc == code, stderr
    assert "Traceback" not in stderr and f"interrupted ({signal.Signals(sig).name})" in stderr
    _no_temporary_files(out, REPLAY_FILES)
    _check_page(out)
    cmp = json.loads((out / "compare.json").read_text())
    assert cmp["interrupted"] is True
    reached_s, requested_s = cmp["sim_time_reached_s"], cmp["sim_time_requested_s"]
    assert 0.5 < reached_s < requested_s - 10.0 and requested_s > 60.0
    t_est = np.array([int(r[0]) for r in list(csv.reader((out / "estimate.csv").open()))[1:]])
    t_ref = np.array([int(r[0]) for r in list(csv.reader((out / "reference.csv").open()))[1:]])
    assert np.array_equal(t_est, t_ref) and np.all(np.diff(t_est) == 10_000)
    # the rows run on the firmware clock to the last tick replayed (the log's first IMU sample is 0 s)
    t0_us = cmp["inputs"]["time_origin_us"]
    assert t0_us is not None and cmp["window_s"][1] <= reached_s + 1e-6
    assert reached_s - cmp["window_s"][1] < 0.010 + 1e-6
    from matplotlib.image import imread

    assert imread(out / "attitude.png").shape[2] in (3, 4)
    records = _tlog_records((out / "telemetry.tlog").read_bytes())
    assert len(records) > 50
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(out / "telemetry.tlog"))
    n = 0
    while (m := mlog.recv_msg()) is not None:
        assert m.get_type() != "BAD_DATA"
        n += 1
    assert n == len(records)
    _check_params(out / "params.txt")


def test_a_stopped_run_records_a_sensor_stream_that_loads_and_replays(tmp_path):
    """--record-sensors of a run stopped mid-block: the stream holds the ticks run (its truth too), so it loads."""
    from hil.run import RunConfig, run
    from hil.scenario import load_scenario
    from hil.sensor_stream import load_stream

    path = tmp_path / "sensors.npz"
    res = run(RunConfig(scenario=load_scenario("cruise"), duration_s=3.0, mavlink_out=None, plant="inline",
                        record_sensors=path, stop=_stopped_after(1500)))
    assert res.stopped_early and res.duration_s == pytest.approx(1.5)
    stream = load_stream(path)
    assert stream.n_ticks == 1500 and stream.duration_s == pytest.approx(1.5)
    again = run(RunConfig(scenario=stream.scenario, duration_s=stream.duration_s, mavlink_out=None, sensors=stream))
    assert np.array_equal(again.t_us, res.t_us)
    assert np.array_equal(again.estimate["q"], res.estimate["q"], equal_nan=True)


def test_sigterm_during_start_up_exits_143_and_leaves_no_temporary_file(tmp_path):
    """Before the loop a signal aborts at once (SignalAbort): exit 143, one line, nothing half-written."""
    out = tmp_path / "out"
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--duration", "120", "--mavlink-out", "none",
                          "--out", str(out)], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        header = p.stdout.readline()                 # printed once the input is checked, before the start-up
        assert header.startswith("kfsitl run:"), header
        p.send_signal(signal.SIGTERM)
        _, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 143, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr.splitlines()[-1]
    assert [f.name for f in out.iterdir() if f.name.startswith(".")] == []
    if (out / "report.json").exists():               # the signal came after the loop had started
        assert json.loads((out / "report.json").read_text())["interrupted"] is True


def test_stop_on_signal_first_signal_stops_the_loop_a_second_aborts():
    from tools.interrupt import SignalAbort, StopOnSignal

    before = signal.getsignal(signal.SIGTERM)
    with StopOnSignal() as s:
        with pytest.raises(SignalAbort) as e:          # before the loop: abort at once
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
        assert e.value.exit_code == 143 and not s.stopped
    with StopOnSignal() as s:
        assert s.requested() is False                  # the loop has started
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert s.requested() is True and (s.exit_code, s.signame) == (130, "SIGINT")
        with pytest.raises(SignalAbort) as e:          # a second signal aborts
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
        assert e.value.exit_code == 143
    assert signal.getsignal(signal.SIGTERM) is before  # the handlers are put back
