"""Nothing a simulator sends can crash a running scheduler (issue 17): a hostile PX4-interface simulator.

``tests/hostile_sim_peer.py`` (another process) serves a lockstep ``hil_tcp`` run the run's own sensor
frames and, in one step of five, hostile frames before them: random bytes, corrupted frames, and valid
frames with NaN / ±inf / float32-max values, ``time_usec`` of 0, beyond int64 and in the past, lat/lon
out of range, over-long payloads, bad quaternions. The run must end normally, with every refusal counted.
Found: a negative pressure made the baro driver's altitude complex (TypeError in the data validator), and
a HIL_GPS with ``eph`` = 65535 ("unknown", also legitimate) crashed GPS_RAW_INT (round(NaN)).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PEER = Path(__file__).with_name("hostile_sim_peer.py")


@pytest.mark.timeout(240)
def test_hostile_simulator_cannot_crash_the_run(monkeypatch):
    from hil.run import RunConfig, run
    from hil.scenario import load_scenario

    dur, seed = 6.0, 4
    sim = subprocess.Popen([sys.executable, str(PEER), "cruise", str(seed), str(dur), "17", "30"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        line = sim.stdout.readline().split()
        assert line and line[0] == "PORT", sim.stderr.read()
        monkeypatch.setenv("KFSITL_PX4_SIM", f"127.0.0.1:{line[1]}")
        res = run(RunConfig(scenario=load_scenario("cruise"), duration_s=dur, seed=seed, mavlink_out=None,
                            links="hil_tcp"))
        out, err = sim.communicate(timeout=60)
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.communicate(timeout=10)
    peer = json.loads(out.strip().splitlines()[-1])
    link = res.links["px4_sim_link"]
    print(json.dumps({"peer": peer, "px4_sim": res.links["px4_sim"],
                      "link": {k: link[k] for k in ("refused", "messages_in")}}))
    assert peer["hostile_frames"] > 1000 and peer["steps"] >= 5999
    assert res.links["px4_sim"]["rejected"] > 0 and link["refused"]["bad_time"] > 0
    assert res.t_us[-1] >= int(dur * 1e6) - 20_000
    assert np.any(res.valid)
