"""What a user sees from ``kfsitl run``/``profile``/``bench``: the seed used, a reused out dir,
Ctrl-C, short runs, the header and outputs line, --version and per-target help (issue 12, items 2, 4, 6, 9)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import pytest

from tests.conftest import ROOT, kfsitl

CRUISE = (ROOT / "hil" / "scenarios" / "cruise.toml").read_text()
QUICK = ("--mavlink-out", "none", "--zenoh", "none")


def _scenario(path: Path, seed: int | None, duration_s: float | None = None) -> Path:
    """cruise.toml renamed 'seedtest', with ``seed`` set or removed (and optionally its duration)."""
    text = re.sub(r'(?m)^name = .*$', 'name = "seedtest"', CRUISE)
    assert re.search(r"(?m)^seed = 1$", text)
    text = re.sub(r"(?m)^seed = 1\n", "" if seed is None else f"seed = {seed}\n", text)
    if duration_s is not None:
        text, n = re.subn(r"(?m)^duration_s = .*$", f"duration_s = {duration_s}", text)
        assert n == 1
    path.write_text(text)
    return path


def _run_in(cwd: Path, *args) -> subprocess.CompletedProcess:
    """The CLI from another working directory (the default out dir is relative to it)."""
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True,
                          timeout=600, cwd=cwd, env=env)


# ---- item 2: the scenario's seed is honoured, --seed overrides it, report.json says which ----

def test_scenario_seed_is_used_and_seed_flag_overrides_it(tmp_path):
    s7 = _scenario(tmp_path / "s7.toml", 7)
    s99 = _scenario(tmp_path / "s99.toml", 99)
    none = _scenario(tmp_path / "none.toml", None)
    runs = {}
    for key, sc, extra in (("s7", s7, []), ("s99", s99, []), ("s7+flag99", s7, ["--seed", "99"]),
                           ("none", none, [])):
        r = _run_in(tmp_path, "run", "--scenario", str(sc), "--duration", "2", *QUICK, *extra)
        assert r.returncode == 0, r.stderr
        runs[key] = r
    out = tmp_path / "runs"
    # the default out dir is named by the seed actually used
    assert sorted(p.name for p in out.iterdir()) == ["seedtest-eskf-1", "seedtest-eskf-7", "seedtest-eskf-99"]
    rep7 = json.loads((out / "seedtest-eskf-7" / "report.json").read_text())
    assert (rep7["seed"], rep7["seed_source"]) == (7, "scenario")
    assert "seed 7 (scenario)" in runs["s7"].stdout
    # the seed=99 folder was written last by the --seed 99 run over the seed=7 file
    rep99 = json.loads((out / "seedtest-eskf-99" / "report.json").read_text())
    assert (rep99["seed"], rep99["seed_source"]) == (99, "--seed")
    rep1 = json.loads((out / "seedtest-eskf-1" / "report.json").read_text())
    assert (rep1["seed"], rep1["seed_source"]) == (1, "default")
    # different seeds give different noise; --seed 99 over seed = 7 is exactly the seed = 99 run
    est7 = (out / "seedtest-eskf-7" / "estimate.csv").read_bytes()
    r = _run_in(tmp_path, "run", "--scenario", str(s99), "--duration", "2", *QUICK, "--out", "scenario99")
    assert r.returncode == 0, r.stderr
    est99_scenario = (tmp_path / "scenario99" / "estimate.csv").read_bytes()
    est99_flag = (out / "seedtest-eskf-99" / "estimate.csv").read_bytes()
    assert est7 != est99_scenario
    assert est99_flag == est99_scenario


# ---- items 4, 6, 9: a reused out dir, a run that ends before convergence_s, header and outputs line ----

STALE = {"report.json": '{"stale": true}\n', "smoothed.csv": "old\n", "profile.json": "{}\n",
         "profile.png": "x", "params.txt": "OLD 1\n"}


@pytest.fixture(scope="module")
def short3(tmp_path_factory):
    """A 3 s run into a folder holding an earlier run's files and one file of the user's."""
    out = tmp_path_factory.mktemp("reused")
    for name, text in STALE.items():
        (out / name).write_text(text)
    (out / "notes.txt").write_text("mine\n")
    r = kfsitl("run", "--duration", "3", "--out", str(out), *QUICK, timeout=600)
    assert r.returncode == 0, r.stderr
    return out, r


def test_reused_out_dir_keeps_only_this_runs_files(short3):
    out, _ = short3
    names = {p.name for p in out.iterdir()}
    assert "smoothed.csv" not in names and "profile.json" not in names and "profile.png" not in names
    assert (out / "notes.txt").read_text() == "mine\n"        # not kfsitl's: left alone
    assert "stale" not in json.loads((out / "report.json").read_text())
    assert "OLD" not in (out / "params.txt").read_text()


def test_outputs_line_lists_every_file_written(short3):
    out, r = short3
    line = next(ln for ln in r.stdout.splitlines() if "outputs in" in ln)
    listed = set(re.search(r"\((.*)\)", line).group(1).split(", "))
    assert listed == {p.name for p in out.iterdir()} - {"notes.txt"}
    assert {"report.json", "estimate.csv", "truth.csv", "telemetry.tlog", "params.txt"} <= listed


def test_outputs_line_of_a_smoothed_run_names_smoothed_csv(tmp_path):
    r = kfsitl("run", "--duration", "7", "--smooth", "--out", str(tmp_path), *QUICK, timeout=600)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if "outputs in" in ln)
    assert set(re.search(r"\((.*)\)", line).group(1).split(", ")) == {p.name for p in tmp_path.iterdir()}
    assert "smoothed.csv" in line and "smoothed (RTS)" in r.stdout
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["smoothed_attitude_rmse_deg"]["roll"] is not None


def test_header_names_link_mapping_and_sensor_profile(short3):
    _, r = short3
    header = r.stdout.splitlines()[0]
    assert header.startswith("kfsitl run:")
    assert "links default" in header and "sensor profile default" in header
    assert "seed 1 (scenario)" in header


def test_run_ending_before_convergence_says_so(short3):
    out, r = short3
    rep = json.loads((out / "report.json").read_text())
    assert rep["convergence_s"] == 5.0 and rep["duration_s"] == pytest.approx(3.0)
    assert rep["scored_samples"] == 0 and rep["scored_window_s"] is None
    assert "convergence_s" in rep["score_note"]
    assert "not scored" in r.stdout and "convergence_s = 5" in r.stdout
    assert "RMSE" not in r.stdout and "n/a" not in r.stdout


def test_run_ending_at_convergence_is_not_scored_on_one_sample(tmp_path):
    r = kfsitl("run", "--duration", "5", "--out", str(tmp_path), *QUICK, timeout=600)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["scored_samples"] == 0 and rep["attitude_rmse_deg"]["roll"] is None
    assert "not scored" in r.stdout and "RMSE" not in r.stdout


def test_scored_run_prints_samples_and_window(slice10):
    rep = json.loads((slice10 / "report.json").read_text())
    # rows every 10 ms from convergence_s = 5.0 s to the last row at 10.0 s
    assert rep["scored_window_s"] == [pytest.approx(5.0), pytest.approx(10.0)]
    assert rep["scored_samples"] == 501 and rep["score_note"] is None
    from tools.run_cli import print_summary

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        print_summary(rep, slice10)
    assert "scored 501 samples (10 ms rows) over 5.00–10.00 s" in buf.getvalue()


# ---- item 4: Ctrl-C keeps what was simulated ----

def test_ctrl_c_writes_what_was_simulated(tmp_path):
    env = dict(os.environ, MPLBACKEND="Agg")
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--realtime", "--duration", "60",
                          "--out", str(tmp_path), *QUICK], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        from links.atomic_file import stale_temp_files

        deadline = time.monotonic() + 300
        # the loop has started: the tlog (under its temporary name until the run closes it) is being written
        while not any(f.stat().st_size > 0 for f in stale_temp_files(tmp_path, "telemetry.tlog")):
            assert p.poll() is None and time.monotonic() < deadline, "run ended or never started"
            time.sleep(0.2)
        time.sleep(3.0)
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["interrupted"] is True
    assert 1.0 <= rep["duration_s"] < 30.0
    rows = (tmp_path / "estimate.csv").read_text().splitlines()[1:]
    assert len(rows) == round(rep["duration_s"] * 1e6) // 10_000     # stopped at a tick: the 10 ms rows up to it
    assert (tmp_path / "truth.csv").is_file() and (tmp_path / "params.txt").is_file()
    assert "(interrupted)" in stdout


# ---- item 9: profile's duration, per-target bench help, --version ----

def test_profile_defaults_to_the_scenarios_duration(tmp_path):
    sc = _scenario(tmp_path / "short.toml", None, duration_s=3)
    r = kfsitl("profile", "--scenario", str(sc), "--out", str(tmp_path / "prof"), timeout=600)
    assert r.returncode in (0, 1), r.stderr          # 1: a budget broken on this loaded host
    prof = json.loads((tmp_path / "prof" / "profile.json").read_text())
    assert prof["duration_s"] == pytest.approx(3.0)
    assert (prof["seed"], prof["seed_source"]) == (1, "default")


@pytest.mark.parametrize("target, word", [("kernels", "FilterPy"), ("links", "DroneCAN"), ("sim", "JSBSim"),
                                          ("sitl", "real-time factor")])
def test_each_bench_target_help_describes_it(target, word):
    r = kfsitl("bench", target, "--help", timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"usage: kfsitl bench {target}")
    text = " ".join(r.stdout.split())
    assert word in text and "--json" in text and "--quick" in text
    others = {"kernels": "FilterPy", "links": "DroneCAN", "sim": "JSBSim", "sitl": "real-time factor"}
    assert all(w not in text for t, w in others.items() if t != target and w != word)


def test_version():
    r = kfsitl("--version", timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"kfsitl {version('kfsitl')}")


def test_prepare_out_removes_only_kfsitl_files(tmp_path):
    from tools.cli_common import UsageError, prepare_out
    from tools.outputs import kfsitl_files

    for name in kfsitl_files():
        (tmp_path / name).write_text("old")
    (tmp_path / "mine.csv").write_text("keep")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "report.json").write_text("keep")     # only the folder's own files are kfsitl's
    assert prepare_out(tmp_path) == tmp_path
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.csv", "sub"]
    assert (tmp_path / "sub" / "report.json").read_text() == "keep"
    (tmp_path / "report.json").mkdir()
    with pytest.raises(UsageError, match="report.json is in the way"):
        prepare_out(tmp_path)
