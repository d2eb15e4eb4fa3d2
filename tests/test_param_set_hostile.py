"""PARAM_SET out of range, of the wrong type, NaN/Inf, unknown name (issue 17 fault table row).

A real pymavlink ground station (tests/param_peer.py, another process) against the real MavlinkOut /
MavlinkIn / Gcs objects over loopback UDP: every bad set is rejected, the old value is kept in the live
tunables array, a STATUSTEXT names the parameter and the problem, and a PARAM_VALUE echoes the old
value (an unknown name: STATUSTEXT only, no PARAM_VALUE, as the parameter protocol says). A good set in
the same session is applied, so the peer and the path are shown to work. Signed, the same holds.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from estimator.core.params import PRM, new_params
from firmware_sim.gcs import Gcs
from firmware_sim.mav_params import SPECS, ParamTable, f32
from links.mavlink_in import MavlinkIn
from links.mavlink_out import MavlinkOut

PEER = Path(__file__).with_name("param_peer.py")
REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
INT32 = mavlink2.MAV_PARAM_TYPE_INT32
KEY = bytes(range(32))
CASES = [
    ("EKF_GPS_P_GATE", "500", REAL32, "out of range"),
    ("EKF_GPS_P_GATE", "0.5", REAL32, "out of range"),
    ("EKF_GPS_P_GATE", "nan", REAL32, "out of range"),
    ("EKF_GPS_P_GATE", "inf", REAL32, "out of range"),
    ("EKF_GPS_P_GATE", "-inf", REAL32, "out of range"),
    ("EKF_GPS_P_GATE", "7", INT32, "not REAL32"),
    ("EKF_GPS_P_GATE", "7", mavlink2.MAV_PARAM_TYPE_UINT8, "not REAL32"),
    ("EKF_MAG_GATE", "3.4e38", REAL32, "out of range"),      # the largest float32s
    ("EKF_NO_SUCH", "1", REAL32, "unknown"),
]


def _run(tmp_path: Path, key: bytes | None) -> tuple[dict, Gcs, np.ndarray]:
    cases = [f"{n}:{v}:{t}" for n, v, t, _ in CASES] + ["EKF_GPS_P_GATE:7.25:9"]
    args = ["--timeout", "25"] + (["--key", key.hex()] if key else []) + cases
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    proc = subprocess.Popen([sys.executable, str(PEER), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    out = None
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 20.0)
        assert ready, "peer did not report its port"
        port = int(proc.stdout.readline().split()[1])
        out = MavlinkOut(f"udpout:127.0.0.1:{port}", tlog_path=tmp_path / "v.tlog", signing_key=key)
        prm = new_params(np.float64)
        prm[PRM["gate_gnss_pos"]] = 5.0
        prm[PRM["gate_mag"]] = 5.0
        gcs = Gcs(out, MavlinkIn(out), None, ParamTable(prm, SPECS))
        t_us = 0
        deadline = time.monotonic() + 40.0
        while proc.poll() is None and time.monotonic() < deadline:
            if t_us % 200_000 == 0:
                out.heartbeat(t_us)
            gcs.poll(t_us)
            t_us += 20_000
            time.sleep(0.01)
        stdout, stderr = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=5)
        if out is not None:
            out.close()
    assert stdout.strip(), stderr
    got = json.loads(stdout.strip().splitlines()[-1])
    assert "error" not in got, (got, stderr)
    return got, gcs, prm


@pytest.mark.timeout(120)
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_bad_param_sets_are_rejected_old_value_kept_statustext_and_echo(tmp_path, signed):
    got, gcs, prm = _run(tmp_path, KEY if signed else None)
    texts = got["statustext"]
    for name, value, ptype, why in CASES:
        reply = got[f"{name}:{value}:{ptype}"]
        if why == "unknown":
            assert reply["param_value"] is None                       # no PARAM_VALUE for an unknown name
        else:
            assert reply["param_value"] == 5.0 and reply["param_type"] == REAL32, (name, value, ptype, reply)
        assert any(name in t and why in t for t in texts), (name, why, texts)
    # the good set after all of them is applied: the path works, and the bad ones changed nothing before it
    assert got["EKF_GPS_P_GATE:7.25:9"]["param_value"] == f32(7.25)
    assert prm[PRM["gate_gnss_pos"]] == f32(7.25) and prm[PRM["gate_mag"]] == 5.0
    st = gcs.stats
    assert st["param_sets_rejected"] >= len(CASES) - 1 and st["param_type_mismatch"] >= 2 and st["param_unknown"] >= 1
    assert gcs.params.n_set == 1
    if signed:
        assert gcs.inp.stats["signed_accepted"] == gcs.inp.stats["accepted"] > 0
