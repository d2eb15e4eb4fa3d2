"""The soak (issue 17): a 2-minute lockstep flight per dtype meets every criterion; the checker fails on bad figures.

The hour-long soak is `make soak` (tools/soak.py); here it is 2 simulated minutes, so the memory criterion
counts after the first 30 s and the p99 windows are the first and last 20 % (24 s each).
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from hil.scenario import load_scenario
from tests.conftest import kfsitl
from tools import soak


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_two_minute_soak_meets_every_criterion(dtype):
    """Every criterion on 2 simulated minutes; with ``KFSITL_BENCH=1`` also the p99 drift, on up to 4 runs of
    the same flight (host time is a benchmark's figure: `make soak` judges it on the hour).

    At ~30× real time a 24 s window is under a second of host time, so one burst of another process on this
    shared 2-core host moves a window's p99 by 30 % or more. The drift passes when one run passes it, or when
    the lowest first-window and the lowest last-window p99 over the runs do (the flight is the same bit for
    bit): a burst raises one run's window, a task that really slows down over the flight raises the last
    window of every run, and fails both.
    """
    r = soak.soak_one(load_scenario("soak"), dtype, 2.0, seed=1)
    assert r["simulated_s"] == 120.0 and r["samples"] == 120
    assert r["samples_before_alignment"] < 10      # aligned within seconds: the checks cover the flight
    assert r["memory"]["settle_s"] == 30.0 and r["p99_window_s"] == 24.0
    verdicts = {v["criterion"]: v for v in r["verdicts"]}
    assert set(verdicts) == {"no NaN", "P symmetric", "P positive definite", "quaternion norm", "memory",
                             "task p99 drift"}
    failed = [f"{k}: {v['figure']}" for k, v in verdicts.items() if not v["pass"] and k != "task p99 drift"]
    assert not failed, failed
    # the figures themselves, against the limits
    assert r["min_eig"] > 0.0
    assert r["max_q_norm_err"] <= 1e-6
    assert r["max_asymmetry_rel"] <= 1e-6
    assert r["memory"]["net_mb"] <= 5.0
    rated = {k for k, v in r["p99_us"].items() if v["runs_first"] >= soak.MIN_RUNS_PER_S * v["seconds_first"]}
    assert rated == {"drivers", "estimator", "telemetry"}
    if not os.environ.get("KFSITL_BENCH"):    # host time: a benchmark's to judge (make soak), not CI's shared host
        return
    attempts = [r]
    while not _p99_ok(attempts, rated)[0] and len(attempts) < 4:
        attempts.append(soak.soak_one(load_scenario("soak"), dtype, 2.0, seed=1))
    ok, drift = _p99_ok(attempts, rated)
    assert ok, (drift, [a["verdicts"][-1]["figure"] for a in attempts])


def _p99_ok(attempts: list, rated: set) -> tuple[bool, dict]:
    """(passes, drifts): each run's drift per rated task (checked against its verdict), and the drift between the
    lowest first-window and the lowest last-window p99 over the runs."""
    def within(drift: dict) -> bool:
        return all(abs(d) <= 0.20 for d in drift.values())

    runs = [{k: a["p99_us"][k]["last_us"] / a["p99_us"][k]["first_us"] - 1.0 for k in rated} for a in attempts]
    for a, d in zip(attempts, runs, strict=True):
        assert {v["criterion"]: v for v in a["verdicts"]}["task p99 drift"]["pass"] == within(d)
    lowest = {k: min(a["p99_us"][k]["last_us"] for a in attempts) / min(a["p99_us"][k]["first_us"] for a in attempts)
              - 1.0 for k in rated}
    return any(within(d) for d in runs) or within(lowest), {"runs": runs, "lowest": lowest}


def _good(n: int = 120) -> dict:
    """Figures of a healthy soak: per-second series and the summaries ``check`` takes."""
    t = np.arange(1.0, n + 1.0)
    rss = (300e6 + 1e5 * np.sin(t)).tolist()              # flat, 0.1 MB of noise
    memory = soak.mem_growth(t.tolist(), rss, [0.0] * n, 30.0, 24.0)
    win = {"runs_first": 24000, "runs_last": 24000, "seconds_first": 24, "seconds_last": 24}
    p99 = {"estimator": {"first_us": 50.0, "last_us": 52.0, **win},
           "housekeeping": {"first_us": 10.0, "last_us": 90.0, **win, "runs_first": 24, "runs_last": 24}}
    return {"finite": [None] + [True] * (n - 1), "asymmetry_rel": [None] + [0.0] * (n - 1),
            "min_eig": [None] + [1e-9] * (n - 1), "q_norm_err": [None] + [1e-12] * (n - 1),
            "memory": memory, "p99": p99}


def _failed(fig: dict) -> set:
    return {name for name, ok, _ in soak.check(**fig) if not ok}


def test_checker_passes_a_healthy_soak_and_ignores_tasks_too_rare_for_a_p99():
    assert _failed(_good()) == set()


def test_checker_fails_each_bad_figure():
    fig = _good()
    fig["min_eig"][60] = -1e-12                            # P not positive definite at one sample
    assert _failed(fig) == {"P positive definite"}

    fig = _good()
    fig["q_norm_err"][90] = 1e-5                           # ‖q‖ off by 1e-5
    assert _failed(fig) == {"quaternion norm"}

    fig = _good()
    fig["finite"][100] = False                             # a NaN somewhere in the state
    fig["min_eig"][100] = float("nan")
    assert _failed(fig) == {"no NaN", "P positive definite"}

    fig = _good()
    fig["asymmetry_rel"][10] = 1e-3
    assert _failed(fig) == {"P symmetric"}

    n = 120                                                # RSS growing 10 MB between the two windows
    t = np.arange(1.0, n + 1.0)
    fig = _good()
    fig["memory"] = soak.mem_growth(t.tolist(), (300e6 + np.clip(t - 54.0, 0, 42.0) / 42.0 * 10e6).tolist(),
                                    [0.0] * n, 30.0, 24.0)
    assert fig["memory"]["net_mb"] == pytest.approx(10.0)
    assert _failed(fig) == {"memory"}

    fig = _good()                                          # estimator p99 drifting 30 %
    fig["p99"]["estimator"]["last_us"] = 65.0
    assert _failed(fig) == {"task p99 drift"}
    fig["p99"]["estimator"]["last_us"] = 35.0              # and downwards
    assert _failed(fig) == {"task p99 drift"}


def test_memory_growth_is_counted_net_of_the_run_records_and_ignores_a_passing_spike():
    """Growth that is exactly the run's by-design records is not a leak; 10 MB beyond them is; a spike is neither."""
    n = 120
    t = np.arange(1.0, n + 1.0)
    records = (t / n * 12e6).tolist()                      # 0.1 MB/s of records
    rss = 300e6 + t / n * 12e6
    m = soak.mem_growth(t.tolist(), rss.tolist(), records, 30.0, 24.0)
    # medians at t = 42.5 and 108.5 s: 66 s of 0.1 MB/s
    assert m["raw_mb"] == pytest.approx(m["records_mb"]) and m["raw_mb"] == pytest.approx(6.65)
    assert abs(m["net_mb"]) < 1e-6
    spiked = rss.copy()
    spiked[70:73] += 20e6                                  # a reallocation's moment: old and new buffer resident
    m = soak.mem_growth(t.tolist(), spiked.tolist(), records, 30.0, 24.0)
    assert abs(m["net_mb"]) < 1e-6 and m["net_peak_mb"] == pytest.approx(20.0, abs=0.5)
    leak = rss + np.clip(t - 54.0, 0, 42.0) / 42.0 * 10e6
    assert soak.mem_growth(t.tolist(), leak.tolist(), records, 30.0, 24.0)["net_mb"] == pytest.approx(10.0)


def test_p99_windows_cut_the_task_durations_at_the_sample_times():
    s = soak.Sampler()
    s.t_s = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    s.task_runs = {"estimator": [1000, 2000, 3000, 4000, 5000, 6000]}
    sec = [np.full(1000, v) for v in (10_000, 10_000, 10_000, 50_000, 20_000, 20_000)]   # µs: 10, 10, 10, 50, 20, 20
    sec[1][:50] = 900_000                           # second 2: the host was busy (5 % of its runs at 900 µs)
    w = soak.p99_windows({"estimator": np.concatenate(sec)}, s, 3.0)["estimator"]
    assert w["median_first_us"] == 10.0 and w["first_us"] == 900.0      # median of 10, 900, 10 µs; pooled
    assert w["median_last_us"] == 20.0 and w["last_us"] == 50.0         # seconds 4-6: 50, 20, 20 µs
    assert (w["runs_first"], w["runs_last"], w["seconds_first"], w["seconds_last"]) == (3000, 3000, 3, 3)


@pytest.mark.parametrize("args, names", [
    (["--minutes", "0"], "--minutes"),
    (["--minutes", "abc"], "--minutes"),
    (["--scenario", "no_such_scenario"], "no_such_scenario"),
    (["--dtype", "float16"], "--dtype"),
])
def test_bad_soak_input_is_one_error_line_and_exit_2(args, names):
    r = kfsitl("soak", *args, timeout=120)
    assert r.returncode == 2, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1 and names in errors[0], r.stderr
    assert "Traceback" not in r.stderr


def test_sampling_leaves_the_run_bit_identical():
    """The soak's per-second sampling only reads: the estimate and truth rows equal a plain run's, bit for bit."""
    from hil.run import RunConfig, run

    sc = load_scenario("soak")
    kw = {"scenario": sc, "dtype": "float64", "seed": 1, "duration_s": 20.0, "mavlink_out": None, "quiet": True,
          "consistency": False}
    sampler = soak.Sampler()
    watched, plain = run(RunConfig(**kw, observe=sampler)), run(RunConfig(**kw))
    assert len(sampler.t_s) == 20 and sampler.n_before_alignment < 20
    for part in ("estimate", "truth"):
        for k, a in getattr(plain, part).items():
            assert np.array_equal(getattr(watched, part)[k], a, equal_nan=True), (part, k)
    assert np.array_equal(watched.valid, plain.valid)
