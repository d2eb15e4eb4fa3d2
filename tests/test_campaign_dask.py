"""Campaigns on Dask (issue 15's checks), short runs (30 s, a few seeds) to keep the suite quick.

* 2 scenarios × 3 filters × 4 seeds on a 2-worker local cluster complete, and the ESKF's ANEES is inside
  its χ² bounds for 4 runs;
* the same runs on 1 worker, and on an explicit scheduler with two workers started here as processes on
  loopback (torn down by PID), give bit-identical metrics and series;
* a run that raises is recorded with its error and the others complete;
* SIGINT to a running campaign, then ``--resume``: it finishes without redoing the finished runs;
* ``campaign compare`` does not flag a rerun of the same code.
* an override the firmware rejects fails its runs and the rest complete; a 3× gyro noise override is
  flagged by ``campaign compare``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT, kfsitl
from tests.pty_cli import cli_on_a_terminal
from tools.campaign_spec import spec_from_flags
from tools.campaign_store import ResultStore, read_parquet
from tools.campaign_task import is_host_time

DURATION_S = 30.0


def _spec(scenarios: str, filters: str, seeds: str):
    s = spec_from_flags(scenarios, filters, seeds, None)
    s.duration_s = DURATION_S
    return s


def _results(out: Path) -> dict:
    return {r["key"]: r for r in read_parquet(out / "runs.parquet")}


def _same_results(a_out: Path, b_out: Path, keys) -> None:
    """Every column that is not host time, and every series array, bit for bit."""
    a, b = _results(a_out), _results(b_out)
    for k in keys:
        ra, rb = a[k], b[k]
        cols = {c for c in (*ra, *rb) if not is_host_time(c)}
        diff = [c for c in cols if ra.get(c) != rb.get(c)]
        assert not diff, (k, [(c, ra.get(c), rb.get(c)) for c in diff[:5]])
        sa, sb = ResultStore(a_out).load_series(k), ResultStore(b_out).load_series(k)
        assert sa.keys() == sb.keys()
        for name in sa:
            assert np.array_equal(sa[name], sb[name], equal_nan=True), (k, name)


@pytest.fixture(scope="module")
def main_campaign(tmp_path_factory):
    from tools.campaign import run_campaign

    out = tmp_path_factory.mktemp("campaign-2x3x4")
    doc = run_campaign(_spec("cruise,turns", "eskf,inekf,mekf", "1-4"), out, workers=2, quiet=True)
    return out, doc


@pytest.mark.timeout(1200)
def test_campaign_2_scenarios_3_filters_4_seeds(main_campaign):
    out, doc = main_campaign
    assert doc["runs"] == doc["ok"] == 24 and doc["failed"] == 0
    rows = read_parquet(out / "runs.parquet")
    assert len(rows) == 24
    for col in ("scenario", "filter", "seed", "dtype", "overrides", "key", "wall_s", "cpu_s", "error",
                "attitude_rmse_deg.roll", "position_rmse_m.horizontal", "nis.mag.mean"):
        assert col in rows[0], col
    # plant once, filters many: per (scenario, seed) one plant run, the other filters replay its stream
    for sc in ("cruise", "turns"):
        for seed in range(1, 5):
            kinds = sorted(r["source.kind"] for r in rows if r["scenario"] == sc and r["seed"] == seed)
            assert kinds == ["plant", "sensor_stream", "sensor_stream"]
    eskf = [g for g in doc["groups"] if g["filter"] == "eskf"]
    assert len(eskf) == 2
    for g in eskf:
        for subset in ("9dof", "core15", "full"):
            a = g["anees"][subset]
            assert a["runs"] == 4
            assert a["lower"] <= a["value"] <= a["upper"], (g["scenario"], subset, a)
        assert g["rmse"]["roll"]["median"] < 0.5 and g["rmse"]["horizontal"]["median"] < 3.0
        assert set(g["nis"]) >= {"gnss_pos", "gnss_vel", "baro", "mag"}
    j = json.loads((out / "campaign.json").read_text())
    assert j["totals"]["runs_per_hour"] > 0 and len(j["groups"]) == 6
    md = (out / "campaign.md").read_text()
    assert "| cruise | eskf | float64 | none |" in md and "## ANEES" in md
    for name in ("anees_cruise.png", "envelope_turns.png", "rmse_box.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


@pytest.mark.timeout(900)
def test_one_worker_gives_the_two_worker_results_bit_for_bit(main_campaign, tmp_path):
    from tools.campaign import run_campaign

    out2, _ = main_campaign
    out1 = tmp_path / "one"
    run_campaign(_spec("cruise", "eskf,mekf", "1-2"), out1, workers=1, quiet=True)
    keys = list(_results(out1))
    assert len(keys) == 4 and set(keys) <= set(_results(out2))
    _same_results(out1, out2, keys)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def dask_cluster(tmp_path):
    """``dask scheduler`` and ``dask worker --nworkers 2`` as processes on loopback; killed by PID after."""
    dask = str(Path(sys.executable).parent / "dask")
    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    procs = []
    try:
        procs.append(subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--no-dashboard"], cwd=tmp_path, env=env, start_new_session=True,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        procs.append(subprocess.Popen([dask, "worker", f"tcp://127.0.0.1:{port}", "--nworkers", "2", "--nthreads",
                                       "1", "--no-dashboard", "--host", "127.0.0.1"], cwd=tmp_path, env=env,
                                      start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        deadline = time.monotonic() + 120
        while True:
            try:
                with Client(f"tcp://127.0.0.1:{port}", timeout="5s") as c:
                    c.wait_for_workers(2, timeout=120)
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(1)
        yield f"tcp://127.0.0.1:{port}"
    finally:
        for p in reversed(procs):          # each was started in its own session: its group is its PID
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)


@pytest.mark.timeout(900)
def test_explicit_scheduler_gives_the_local_cluster_results(main_campaign, dask_cluster, tmp_path):
    out_local, _ = main_campaign
    out = tmp_path / "sched"
    r = kfsitl("campaign", "--scenarios", "cruise", "--filters", "eskf,mekf", "--seeds", "3-4", "--duration",
               str(DURATION_S), "--scheduler", dask_cluster, "--out", str(out), timeout=900)
    assert r.returncode == 0, r.stderr
    assert "on tcp://127.0.0.1:" in r.stdout and "4 ok, 0 failed" in r.stdout
    keys = list(_results(out))
    assert len(keys) == 4
    _same_results(out, out_local, keys)
    # a rerun of the same code moves nothing
    c = kfsitl("campaign", "compare", str(out_local), str(out))
    assert c.returncode == 0, c.stderr
    assert "no metric moved beyond its run-to-run spread" in c.stdout


@pytest.mark.timeout(600)
def test_a_run_that_raises_is_recorded_and_the_others_complete(tmp_path):
    from tools.campaign import run_campaign

    spec = _spec("cruise", "eskf,mekf", "1")
    good = spec.scenarios[0]
    broken = dataclasses.replace(good, name="broken", scenario={**good.scenario, "name": "broken",
                                                                  "sensor_profile": "no_such_profile"})
    spec.scenarios = [broken, good]
    spec.duration_s = 8.0
    doc = run_campaign(spec, tmp_path, workers=1, quiet=True)
    assert doc["runs"] == 4 and doc["ok"] == 2 and doc["failed"] == 2
    rows = read_parquet(tmp_path / "runs.parquet")
    bad = [r for r in rows if r["scenario"] == "broken"]
    assert all(not r["ok"] and "no_such_profile" in r["error"] for r in bad)
    assert all(r["ok"] and r["attitude_rmse_deg.roll"] is not None for r in rows if r["scenario"] == "cruise")
    assert {f["scenario"] for f in doc["failures"]} == {"broken"}
    assert "## Failures" in (tmp_path / "campaign.md").read_text()


@pytest.mark.timeout(900)
def test_sigint_then_resume_finishes_without_redoing_runs(tmp_path):
    out = tmp_path / "c"
    args = [sys.executable, "-m", "tools.cli", "campaign", "--scenarios", "cruise", "--filters", "eskf",
            "--seeds", "1-6", "--duration", "8", "--workers", "1", "--out", str(out)]
    p = subprocess.Popen(args, cwd=ROOT, env=dict(os.environ, MPLBACKEND="Agg"), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 600
        while len(list((out / "results").glob("*.json"))) < 2:
            assert p.poll() is None and time.monotonic() < deadline, p.communicate()
            time.sleep(0.2)
        os.kill(p.pid, signal.SIGINT)
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 130, stderr
    assert "run again with --resume" in stderr and "Traceback" not in stderr
    done = {f.stem: f.stat().st_mtime_ns for f in (out / "results").glob("*.json")}
    assert 2 <= len(done) < 6
    assert "━" not in stdout                       # no progress bar when stdout is not a terminal
    r = kfsitl("campaign", "--scenarios", "cruise", "--filters", "eskf", "--seeds", "1-6", "--duration", "8",
               "--workers", "1", "--out", str(out), "--resume")
    assert r.returncode == 0, r.stderr
    assert f"{len(done)} done already" in r.stdout and "6 ok, 0 failed" in r.stdout
    for key, mtime in done.items():
        assert (out / "results" / f"{key}.json").stat().st_mtime_ns == mtime      # not run again
    assert len(read_parquet(out / "runs.parquet")) == 6


@pytest.mark.timeout(900)
def test_rejected_override_fails_its_runs_and_compare_flags_3x_gyro_noise(main_campaign, tmp_path):
    """Overrides reach the firmware as RunConfig.firmware_overrides (the [firmware] keys, origin "override")."""
    from tools.campaign import run_campaign
    from tools.campaign_compare import compare

    out_local, _ = main_campaign
    spec = _spec("cruise", "eskf", "1-4")
    spec.overrides = {"gyro_noise_scale": [3.0, -1.0]}       # -1: a value the firmware must reject
    doc = run_campaign(spec, tmp_path / "ov", workers=2, quiet=True)
    rows = read_parquet(tmp_path / "ov" / "runs.parquet")
    assert all(not r["ok"] and r["error"] for r in rows if r["overrides"] == "gyro_noise_scale=-1.0")
    assert all(r["ok"] for r in rows if r["overrides"] == "gyro_noise_scale=3.0")
    assert doc["failed"] == 4
    spec.overrides = {"gyro_noise_scale": [3.0]}
    run_campaign(spec, tmp_path / "gyro3", workers=2, quiet=True)
    cmp = compare(str(out_local), str(tmp_path / "gyro3"), alpha=0.2)
    assert any(m["filter"] == "eskf" and m["scenario"] == "cruise" for m in cmp["moved"])


def _on_a_terminal(args: list[str], timeout: float = 600) -> tuple[int, str]:
    """Run the CLI with stdout on a pseudo-terminal; (exit code, what it printed there)."""
    rc, out = cli_on_a_terminal(args, dict(os.environ, MPLBACKEND="Agg", COLUMNS="120"), timeout,
                                stderr_on_terminal=False, wait_s=60)
    return rc, out.decode(errors="replace")


@pytest.mark.timeout(600)
def test_progress_bar_on_a_terminal_and_silent_with_quiet(tmp_path):
    args = ["campaign", "--scenarios", "cruise", "--filters", "eskf", "--duration", "3", "--workers", "1"]
    rc, text = _on_a_terminal([*args, "--seeds", "1", "--out", str(tmp_path / "a")])
    assert rc == 0, text
    assert "━" in text and "1 done, 0 failed, 0 remaining" in text and "ETA" in text
    assert "1/1 runs" in text and re.search(r"RTF [0-9.]+×", text), text       # tools/progress.py (issue 16)
    rc, text = _on_a_terminal([*args, "--seeds", "2", "--out", str(tmp_path / "b"), "--quiet"])
    assert rc == 0 and text.strip() == "", text
    assert len(read_parquet(tmp_path / "b" / "runs.parquet")) == 1


@pytest.mark.timeout(600)
def test_campaign_metrics_and_anees_equal_the_serial_seed_loop(main_campaign):
    """Cross-check against tools/seeds.py (direct runs in this process, its own ANEES): the campaign API can
    replace it (the accuracy and ANEES tests' migration)."""
    from tools.campaign_summary import group_anees
    from tools.seeds import anees, run_seeds

    out, _ = main_campaign
    serial = run_seeds("cruise", "eskf", [1, 2], duration_s=DURATION_S)
    rows = [r for r in read_parquet(out / "runs.parquet")
            if r["scenario"] == "cruise" and r["filter"] == "eskf" and r["seed"] in (1, 2)]
    rows.sort(key=lambda r: r["seed"])
    for s, r in zip(serial, rows, strict=True):
        assert s["seed"] == r["seed"]
        for ax in ("roll", "pitch", "yaw"):
            assert r[f"attitude_rmse_deg.{ax}"] == s["attitude_rmse_deg"][ax]
        assert r["position_rmse_m.horizontal"] == s["position_rmse_m"]["horizontal"]
    ours, theirs = group_anees(rows, ResultStore(out)), anees(serial)
    for subset in ("9dof", "core15", "full"):
        assert ours[subset] == pytest.approx(theirs[subset], rel=1e-12), subset


@pytest.mark.timeout(600)
def test_bench_campaign_filters_case_shape():
    """The bench's shared-plant case runs (its figures are measured by `kfsitl bench campaign`, not asserted)."""
    from tools.bench_campaign import FIVE, bench_filters

    f = bench_filters(5.0)
    assert set(f["per_filter_cpu_s_shared"]) == set(FIVE) == set(f["per_filter_cpu_s_full"])
    assert f["eskf_run_cpu_s"] > 0 and f["five_filters_shared_plant_cpu_s"] > 0
    assert f["ratio_shared_vs_one_eskf"] == f["five_filters_shared_plant_cpu_s"] / f["eskf_run_cpu_s"]
