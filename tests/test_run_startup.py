"""A run that fails while it is being built closes what it opened (plant worker, zenoh sessions) and ends.

Seen: a start-up error after the zenoh sensor link had opened its two sessions left the process
alive for good (the sessions' threads), so a campaign worker or a script would hang instead of failing.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = """
from hil.run import RunConfig, run
from hil.scenario import load_scenario
try:
    run(RunConfig(scenario=load_scenario("cruise"), filter="no_such_filter", duration_s=2, links="zenoh",
                  mavlink_out=None, plant="process"))
except ValueError as e:
    print("raised:", e)
"""


def test_a_failed_build_with_zenoh_links_and_a_plant_worker_exits():
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "raised: unknown filter 'no_such_filter'" in r.stdout
