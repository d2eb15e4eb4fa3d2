"""``kfsitl allan FILE`` (issue 16): the Allan deviation of a real log's static stretch, N/B/K per axis.

A synthetic CSV with a known white-noise density N and rate random walk K (and a motion segment before and
after the still part) must give N and K back. The tolerances are from the Monte Carlo spread of the whole
pipeline (static stretch, then the fit) on this very record (600 s still at 200 Hz), measured over 20 seeds
× 6 axes = 120 estimates: N −0.15 % ± 0.32 % (worst 1.04 %), K −2.6 % ± 5.8 % (worst 18 %). The test takes
one fixed seed (deterministic) and allows N ± 2 % (6 σ) and K ± 25 % (4.3 σ, above the worst of 120).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tests.conftest import SHARED_DATA, kfsitl

pytest.importorskip("allantools", reason="allantools computes the Allan deviations")

RATE_HZ = 200.0
STILL_S = 600.0
MOVE_S = 20.0
GYRO_N, GYRO_K = 2e-4, 5e-4          # rad/s/√Hz, rad/s/√s: the valley at √3 N/K = 0.7 s, 1.6 decades below T/20
ACCEL_N, ACCEL_K = 1e-3, 2e-3        # m/s²/√Hz, m/s²/√s: the valley at 0.87 s
DEG = math.pi / 180.0
G0 = 9.80665


def synthetic(seed: int = 11) -> np.ndarray:
    """Rows t_us, gyro xyz (rad/s), accel xyz (m/s²): 20 s of hand-like motion, 600 s still, 20 s of motion."""
    rng = np.random.default_rng(seed)
    n_move, n_still = int(MOVE_S * RATE_HZ), int(STILL_S * RATE_HZ)
    n = 2 * n_move + n_still
    t_us = np.arange(n, dtype=np.int64) * int(1e6 / RATE_HZ) + 1_234_567
    dt = 1.0 / RATE_HZ

    def noisy(n_density, k_rw, offset):
        white = n_density * math.sqrt(RATE_HZ) * rng.standard_normal((n, 3))
        walk = np.cumsum(k_rw * math.sqrt(dt) * rng.standard_normal((n, 3)), axis=0)
        return white + walk + offset

    gyro = noisy(GYRO_N, GYRO_K, np.array([0.01, -0.02, 0.005]))
    accel = noisy(ACCEL_N, ACCEL_K, np.array([0.1, -0.2, -G0]))
    tt = np.arange(n) * dt
    for sl in (slice(0, n_move), slice(n_move + n_still, n)):   # motion: turns of 1 rad/s, tilting gravity
        gyro[sl] += np.column_stack([np.sin(2.0 * tt[sl]), np.cos(1.3 * tt[sl]), 0.5 * np.sin(tt[sl])])
        accel[sl] += 3.0 * np.column_stack([np.sin(1.7 * tt[sl]), np.cos(0.9 * tt[sl]), np.sin(2.3 * tt[sl])])
    return np.column_stack([t_us, gyro, accel])


def write_csv(path, rows, header="t_us,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z"):
    with open(path, "w") as f:
        f.write(header + "\n")
        for r in rows:
            f.write(f"{int(r[0])}," + ",".join(f"{v:.9g}" for v in r[1:]) + "\n")


@pytest.fixture(scope="module")
def synthetic_report(tmp_path_factory):
    d = tmp_path_factory.mktemp("allan_file")
    csv = d / "imu.csv"
    write_csv(csv, synthetic())
    r = kfsitl("allan", str(csv), "--json", str(d / "a.json"), timeout=300)
    assert r.returncode == 0, r.stderr
    return r, json.loads((d / "a.json").read_text()), d


def test_static_stretch_is_the_still_part(synthetic_report):
    r, rep, _ = synthetic_report
    a, b = rep["stretch_s"]
    # the still part is [20, 620] s; 1 s blocks, a block with motion in it is out
    assert MOVE_S <= a <= MOVE_S + 1.0 and STILL_S + MOVE_S - 1.0 <= b <= STILL_S + MOVE_S, (a, b)
    assert rep["stretch_auto"] and "found automatically" in r.stdout
    assert rep["rate_hz"] == pytest.approx(RATE_HZ, rel=1e-9)


def test_noise_density_and_random_walk_come_back(synthetic_report):
    _, rep, _ = synthetic_report
    for sensor, n_true, k_true, n_unit in (("gyro", GYRO_N / DEG, GYRO_K / DEG, 1.0),
                                          ("accel", ACCEL_N * 1e6 / G0, ACCEL_K, 1.0)):
        for row in rep[sensor]:
            assert row["N"] == pytest.approx(n_true * n_unit, rel=0.02), (sensor, row["axis"], row["N"], n_true)
            assert row["K"] is not None and row["K"] == pytest.approx(k_true, rel=0.25), \
                (sensor, row["axis"], row["K"], k_true)
            # white + random walk, no flicker: B is the valley floor σ_min/0.664 with σ²_min = 2 N K/√3
            valley = math.sqrt(2.0 * n_true * k_true * (1e6 / G0 if sensor == "accel" else 1.0) / math.sqrt(3.0))
            scale = 3600.0 if sensor == "gyro" else 1.0
            assert row["B"] == pytest.approx(valley / 0.664 * scale, rel=0.3), (sensor, row["B"])


def test_the_plot_is_written_next_to_the_json(synthetic_report):
    r, rep, d = synthetic_report
    png = d / "a.png"
    assert rep["plot"] == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"plot: {png}" in r.stdout
    for unit in ("°/s/√Hz", "°/h", "°/s/√s", "µg/√Hz", "µg", "m/s²/√s"):
        assert unit in r.stdout


def test_from_to_chooses_the_window(tmp_path, synthetic_report):
    _, _, d = synthetic_report
    r = kfsitl("allan", str(d / "imu.csv"), "--from", "100", "--to", "300", "--plot", str(tmp_path / "p.png"),
               "--json", str(tmp_path / "w.json"), timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "w.json").read_text())
    assert rep["stretch_s"] == pytest.approx([100.0, 300.0], abs=0.01)
    assert not rep["stretch_auto"] and "chosen with --from/--to" in r.stdout
    assert (tmp_path / "p.png").is_file()


ULOG = SHARED_DATA / "ulog" / "sitl_pyulog_px4_events_takeoff.ulg"


@pytest.mark.skipif(not ULOG.is_file(), reason=f"shared log absent: {ULOG} (needs ../shared/data/ulog/)")
def test_a_real_ulog_reports_its_static_stretch(tmp_path):
    """The SITL takeoff log sits still on the ground before it takes off (about 18 s in)."""
    r = kfsitl("allan", str(ULOG), "--json", str(tmp_path / "u.json"), timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "u.json").read_text())
    a, b = rep["stretch_s"]
    assert b - a >= 10.0 and b < rep["log_span_s"], rep["stretch_s"]
    assert rep["source"].startswith("ULog ") and 240.0 < rep["rate_hz"] < 260.0
    assert "static stretch" in r.stdout
    for sensor in ("gyro", "accel"):
        assert [row["axis"] for row in rep[sensor]] == ["x", "y", "z"]
        assert all(row["N"] > 0 and row["B"] > 0 and math.isfinite(row["N"]) for row in rep[sensor])
    assert (tmp_path / "u.png").is_file()


def _bad(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("make,needle", [
    (lambda d: str(d / "absent.csv"), "no such file"),
    (lambda d: _bad(d, "empty.csv", ""), "empty"),
    (lambda d: _bad(d, "cols.csv", "t,gx,gy,gz\n1,2,3,4\n"), "header needs"),
    (lambda d: _bad(d, "rows.csv", "t_us,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z\n"), "no data rows"),
    (lambda d: _bad(d, "text.csv", "t_us,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z\n1,a,b,c,d,e,f\n"),
     "unreadable CSV row"),
    (lambda d: _bad(d, "nan.csv", "t_us,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z\n"
                    + "".join(f"{i * 5000},0,0,{'nan' if i == 7 else 0},0,0,-9.8\n" for i in range(3000))), "NaN"),
    (lambda d: _bad(d, "moving.csv", "t_us,gyro_x,gyro_y,gyro_z,accel_x,accel_y,accel_z\n"
                    + "".join(f"{i * 5000},{math.sin(i / 20):.4f},0,0,{3 * math.cos(i / 30):.4f},0,-9.8\n"
                              for i in range(4000))), "no static stretch"),
    (lambda d: _bad(d, "bad.ulg", "ULog? no"), "bad.ulg"),
])
def test_bad_files_are_one_line_and_exit_2(tmp_path, make, needle):
    r = kfsitl("allan", make(tmp_path), "--plot", str(tmp_path / "x.png"), timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("kfsitl: error: ") and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""


@pytest.mark.parametrize("args,needle", [
    (["--hours", "1"], "--hours is for the simulated profile"),
    (["--from", "5", "--to", "2"], "must be after --from"),
    (["--to", "nan"], "--to: must be >= 0 s"),
    (["--from", "600", "--to", "602"], "at least 4 s"),
])
def test_flag_mistakes_with_a_file(tmp_path, synthetic_report, args, needle):
    _, _, d = synthetic_report
    r = kfsitl("allan", str(d / "imu.csv"), *args, "--plot", str(tmp_path / "x.png"), timeout=120)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_log_flags_without_a_file_are_an_error():
    r = kfsitl("allan", "--plot", "x.png", timeout=120)
    assert r.returncode == 2 and "--plot is for a log" in r.stderr, r.stderr


def test_a_slow_tilt_ends_the_stretch():
    """30 s still, then a tilt at 0.005 rad/s (0.3°/s: the norms stay put and each 1 s step is ~0.05 m/s²), then
    the tilted board still again for 10 s: the stretch ends a few seconds into the tilt (the drift from its
    start ends it), not at 70 s."""
    from tools.allan_log import ACCEL_DRIFT_MAX_MPS2, ImuRecord, static_stretch

    rng = np.random.default_rng(3)
    n = int(70 * RATE_HZ)
    t_s = np.arange(n) / RATE_HZ
    tilt = np.clip(t_s - 30.0, 0.0, 30.0) * 0.005            # rad about x
    gyro = 1e-3 * rng.standard_normal((n, 3))
    gyro[:, 0] += np.where((t_s >= 30.0) & (t_s < 60.0), 0.005, 0.0)
    accel = np.column_stack([np.zeros(n), G0 * np.sin(tilt), -G0 * np.cos(tilt)]) + 0.02 * rng.standard_normal((n, 3))
    rec = ImuRecord("tilt", "csv", (t_s * 1e6).astype(np.int64), gyro, accel)
    i0, i1 = static_stretch(rec)
    # the tilt reaches the drift limit (≈ 1.2°) about 4 s after it starts; blocks are 1 s
    t_limit = 30.0 + ACCEL_DRIFT_MAX_MPS2 / (G0 * 0.005)
    assert t_s[i0] == 0.0 and 29.0 <= t_s[i1 - 1] <= t_limit + 1.0, (t_s[i0], t_s[i1 - 1], t_limit)
