"""MAVProxy, a real ground station, against a real ``kfsitl run --realtime``: it connects without a warning line.

The issue's check: ``mavproxy.py --master=udpin:... --daemon --non-interactive`` prints no "fence", "FTP" or
"timed out" line during a 20 s ``--realtime`` run. MAVProxy is started once the vehicle sends (its tlog has
data), so its link is up from the first check, and stopped (SIGTERM to its own process group, by PID) before
the vehicle's 20 s end, so no "link down" from the vehicle stopping belongs to the session either. Port: one
the OS gave as free (bound and released); every wait is bounded.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from firmware_sim.mav_params import specs_for
from links.atomic_file import stale_temp_files

pytest.importorskip("MAVProxy", reason="MAVProxy is a dev dependency (pip install -e .[dev])")
MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
ROOT = Path(__file__).resolve().parents[1]
WARNING = re.compile(r"fence|ftp|timed out|breach|link \d+ down|no link|warning|error|fail|Mode\(", re.IGNORECASE)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen) -> None:
    """End a process group we started (SIGTERM, then SIGKILL), by its leader's PID."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5)
    except ProcessLookupError:
        pass


@pytest.mark.timeout(180)
def test_mavproxy_connects_without_a_warning_line(tmp_path):
    if not MAVPROXY.exists():
        pytest.skip(f"{MAVPROXY} not installed")
    port = _free_udp_port()
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("MAVLINK20", None)
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run", "--realtime", "--duration", "20", "--mavlink-out",
         f"udpout:127.0.0.1:{port}", "--zenoh", "none", "--out", str(out), "--quiet"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    gcs = None
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 120          # start-up may include a first-use compile

        def sending() -> bool:                     # the tlog streams under its temporary name until the end
            return out.is_dir() and any(p.stat().st_size > 0 for p in stale_temp_files(out, "telemetry.tlog"))

        while not sending():
            assert vehicle.poll() is None, vehicle.communicate()[1]
            assert time.monotonic() < deadline, "the vehicle sent nothing"
            time.sleep(0.1)
        t_sending = time.monotonic()
        gcs_env = {**os.environ, "HOME": str(tmp_path), "PYTHONUNBUFFERED": "1"}
        gcs_env.pop("MAVLINK20", None)
        gcs = subprocess.Popen(
            [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}", "--daemon", "--non-interactive",
             "--no-state"],
            cwd=tmp_path, env=gcs_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            start_new_session=True)
        reader = threading.Thread(target=lambda: lines.extend(iter(gcs.stdout.readline, "")), daemon=True)
        reader.start()
        # the session: until 3 s before the vehicle's 20 s of real time end (it had sent ~1 s at t_sending)
        end = t_sending + 16.0
        while time.monotonic() < end and vehicle.poll() is None and gcs.poll() is None:
            time.sleep(0.2)
        assert vehicle.poll() is None, "the vehicle stopped before the session ended"
        _stop(gcs)
        reader.join(timeout=5)
        _, err = vehicle.communicate(timeout=60)
        assert vehicle.returncode == 0, err
    finally:
        if gcs is not None:
            _stop(gcs)
        _stop(vehicle)
    text = "".join(lines)
    session = [ln for ln in text.splitlines() if not ln.startswith("Unloading module")]
    assert any("Detected vehicle 1:1" in ln for ln in session), text
    assert any(ln.strip().endswith("Mode MANUAL") for ln in session), text
    n_params = len(specs_for("eskf"))
    # by the parameter protocol (MAVProxy says "(ftp)" otherwise), right after the FTP Nak
    assert any(ln.strip() == f"Received {n_params} parameters" for ln in session), text
    warnings = [ln for ln in session if WARNING.search(ln)]
    assert warnings == [], text
