"""Lockstep determinism and real-time pacing of the whole SITL loop."""

from __future__ import annotations

import json

import pytest

from tests.conftest import kfsitl


def test_same_seed_gives_byte_identical_outputs(tmp_path):
    outs = []
    for i in range(2):
        out = tmp_path / f"r{i}"
        r = kfsitl("run", "--duration", "6", "--seed", "7", "--out", str(out), "--mavlink-out", "none", "--quiet")
        assert r.returncode == 0, r.stderr
        assert r.stdout.startswith("  simulated 6.0 s\n")   # --quiet: the summary only (issue 16)
        outs.append(out)
    for name in ("estimate.csv", "truth.csv", "telemetry.tlog"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name
    # a different seed changes the noise, hence the estimate
    out = tmp_path / "other"
    assert kfsitl("run", "--duration", "6", "--seed", "8", "--out", str(out), "--mavlink-out", "none",
                  "--quiet").returncode == 0
    assert (out / "estimate.csv").read_bytes() != (outs[0] / "estimate.csv").read_bytes()
    assert (out / "truth.csv").read_bytes() == (outs[0] / "truth.csv").read_bytes()


def test_realtime_paces_at_wall_clock(tmp_path):
    out = tmp_path / "rt"
    r = kfsitl("run", "--duration", "3", "--realtime", "--out", str(out), "--mavlink-out", "none", "--quiet")
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "report.json").read_text())
    # stepping 3 simulated seconds takes 3 wall seconds ±5 % (start-up excluded)
    assert rep["loop_wall_s"] == pytest.approx(3.0, rel=0.05)
    assert rep["realtime_factor"] == pytest.approx(1.0, rel=0.05)
    # and the estimate equals lockstep's
    lock = tmp_path / "lock"
    assert kfsitl("run", "--duration", "3", "--out", str(lock), "--mavlink-out", "none", "--quiet").returncode == 0
    assert (out / "estimate.csv").read_bytes() == (lock / "estimate.csv").read_bytes()
