"""The fault table of issue 17: each row a short run through the CLI, asserting the row's pass criterion.

Every run is the default cruise (c172x, 300 m AGL, 100 kt, a 30° bank turn from t = 2 s; seed 1) or the
``turns`` scenario, cut to a short duration, with ``--mavlink-out none``; each run is a module-scoped
fixture shared by the tests that read it. The measured figures are in RELIABILITY.md ("Fault table").
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import kfsitl

SCENARIOS = Path(__file__).resolve().parents[1] / "hil" / "scenarios"


def _fault(kind: str, sensor: str, t0: float, t1: float, **keys) -> str:
    lines = ["", "[[fault]]", f'kind = "{kind}"', f'sensor = "{sensor}"', f"t_start_s = {t0}", f"t_end_s = {t1}"]
    for k, v in keys.items():
        lines.append(f"{k} = {json.dumps(v)}")
    return "\n".join(lines) + "\n"


def _run(tmp: Path, name: str, faults: str, duration: float, base: str = "cruise", extra: str = "",
         args: tuple = ()) -> tuple[Path, dict]:
    """Run scenario ``base`` renamed ``name`` with ``faults`` (TOML) appended; (output dir, report)."""
    text = (SCENARIOS / f"{base}.toml").read_text()
    text = text.replace(f'name = "{base}"', f'name = "{name}"', 1)
    sc = tmp / f"{name}.toml"
    sc.write_text(text + extra + faults)
    out = tmp / name
    r = kfsitl("run", "--scenario", str(sc), "--duration", str(duration), "--out", str(out), "--mavlink-out", "none",
               "--quiet", *args)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    return out, json.loads((out / "report.json").read_text())


def _csv(path: Path) -> np.ndarray:
    return np.genfromtxt(path, delimiter=",", names=True)


# --------------------------------------------------------------------------------------------------
# Row: NaN/Inf bursts on every sensor → rejected and counted; the state bit-identical to dropping them
# --------------------------------------------------------------------------------------------------
# (sensor, window s, nan_burst keys): every sensor, NaN and ±Inf, the IMU's channels one at a time and both
NONFINITE = (
    ("imu", (6.0, 6.1), {"channel": "gyro"}),
    ("imu", (6.5, 6.55), {"channel": "accel", "value": "inf"}),
    ("imu", (7.0, 7.02), {"value": "-inf"}),
    ("mag", (8.0, 8.5), {}),
    ("mag", (9.0, 9.2), {"value": "inf"}),
    ("baro", (10.0, 10.5), {}),
    ("baro", (11.0, 11.2), {"value": "-inf"}),
    ("gnss", (12.0, 13.0), {}),
    ("gnss", (14.0, 14.4), {"value": "inf"}),
)
NONFINITE_S = 18.0


@pytest.fixture(scope="module")
def nonfinite_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nonfinite")
    bursts = "".join(_fault("nan_burst", s, *w, **k) for s, w, k in NONFINITE)
    drops = "".join(_fault("dropout", s, *w) for s, w, _k in NONFINITE)
    return _run(tmp, "nan_bursts", bursts, NONFINITE_S), _run(tmp, "dropped", drops, NONFINITE_S)


def test_nonfinite_bursts_leave_the_state_bit_identical_to_dropping_those_samples(nonfinite_runs):
    (burst_dir, _), (drop_dir, _) = nonfinite_runs
    for name in ("estimate.csv", "truth.csv"):
        assert (burst_dir / name).read_bytes() == (drop_dir / name).read_bytes(), name


def test_nonfinite_bursts_are_rejected_and_counted(nonfinite_runs):
    """Counts from the windows: IMU 1 kHz, mag and baro 50 Hz, GNSS 5 Hz. A non-finite GNSS position cannot
    travel (Fix2 and HIL_GPS carry integers): the node sends "no fix", which the driver rejects and counts."""
    (_, rep), (_, rep_drop) = nonfinite_runs
    n = {s: 0 for s in ("imu", "mag", "baro", "gnss")}
    rate = {"imu": 1000, "mag": 50, "baro": 50, "gnss": 5}
    for s, (t0, t1), _k in NONFINITE:
        n[s] += round((t1 - t0) * rate[s])
    assert rep["counters"]["imu_rejected_by_task"] == rep["counters"]["n_bad_imu"] == n["imu"] == 170
    sensors = rep["health"]["sensors"]
    # an Inf magnetometer value travels as the float16 saturation, 65504 G: out of range
    assert sensors["mag"]["nonfinite"] == 25 and sensors["mag"]["out_of_range"] == 10
    assert sensors["baro"]["nonfinite"] == n["baro"] and sensors["baro"]["out_of_range"] == 0
    assert n["mag"] == 35 and n["baro"] == 35 and n["gnss"] == 7
    assert rep["counters"]["gnss_no_fix_by_driver"] == n["gnss"] and rep_drop["counters"]["gnss_no_fix_by_driver"] == 0
    assert rep["health"]["counters"]["numeric_faults"] == n["imu"] + n["mag"] + n["baro"]
    # rejected before the filter: nothing non-finite reached a fusion, and the checks saw exactly the
    # samples of the run that dropped them
    assert all(f["nonfinite"] == 0 for f in rep["fusion"].values())
    assert rep["fusion"] == rep_drop["fusion"]
    for s in ("mag", "baro", "gnss"):
        a, b = dict(sensors[s]), dict(rep_drop["health"]["sensors"][s])
        for k in ("nonfinite", "out_of_range"):
            a.pop(k)
            b.pop(k)
        assert a == b, s
    assert rep["numeric"]["nonfinite_checks"] == 0
    assert any("nonfinite_input" in t["flags"] for t in rep["health"]["transitions"])
