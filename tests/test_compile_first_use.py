"""First-use compile (issue 12 item 3): a filter compiles only the kernels it uses, each once per
dtype, and the user is told on stderr when (and only when) something compiles.

Both tests run fresh interpreters on one empty NUMBA_CACHE_DIR (module-scoped): the first
compiles the plain ESKF cold, then the iterated one on top; the second finds the ESKF cached.
numba's ``numba:compile`` event fires once per compiled (dispatcher, signature), on cache misses
only, so the recorded list is exactly what was compiled.
"""

import json
import os
import re
import subprocess
import sys
from collections import Counter

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

RECORD = r"""
import contextlib, io, json, sys
from numba.core import event
from tools.compile_notice import warm_kernels

compiled = []
class Rec(event.Listener):
    def on_start(self, ev):
        pass
    def on_end(self, ev):
        f = ev.data["dispatcher"].py_func
        compiled.append([f.__module__, f.__name__, str(ev.data["args"])])
event.register("numba:compile", Rec())
out = {}
for filt, quiet in json.loads(sys.argv[1]):
    compiled.clear()
    err = io.StringIO()
    warm_kernels(filt, "float64", quiet=quiet, stream=err)
    out[filt] = {"compiled": list(compiled), "stderr": err.getvalue()}
print(json.dumps(out))
"""

# kernels of the iterated update only (estimator/eskf/iterated_update.py, iterated.py): a plain ESKF
# never calls them
ITERATED_ONLY = {"iekf_fuse", "_relinearise", "_lin_cost", "_step", "_gain", "_prior_norm2", "_meas_norm2",
                 "accept_trial", "quat_log_s", "_jr", "_minus", "_transform_att"}


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("numba-cache")


def _warm(cache_dir, plan):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir), PYTHONPATH=ROOT)
    r = subprocess.run([sys.executable, "-c", RECORD, json.dumps(plan)], capture_output=True, text=True,
                       timeout=1200, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_cold_warmup_compiles_only_the_used_kernels_once_and_says_so(cache_dir):
    res = _warm(cache_dir, [["eskf", False], ["iekf", True]])
    eskf = res["eskf"]
    ours = [(m, n, a) for m, n, a in eskf["compiled"] if m.startswith("estimator.")]
    names = {n for m, n, a in ours}
    assert {"eskf_imu", "fuse_one", "kalman_update", "nav_snapshot"} <= names, sorted(names)   # the chain is seen
    # the plain ESKF does not compile the iterated update
    assert not ITERATED_ONLY & names, sorted(ITERATED_ONLY & names)
    # one signature per kernel: no per-literal or per-layout specialisations
    per_kernel = Counter(f"{m}.{n}" for m, n, a in ours)
    assert all(c == 1 for c in per_kernel.values()), {k: c for k, c in per_kernel.items() if c > 1}
    # the notice: header, one dot per kernel, the time it took
    err = eskf["stderr"]
    assert err.startswith("kfsitl: compiling kernels for eskf/float64 (first use only) …"), err
    m = re.search(r"…(\.+) compiled in (\d+\.\d) s \((\d+) kernels\)\n$", err)
    assert m, err
    assert len(m.group(1)) == int(m.group(3)) == len(eskf["compiled"])
    # the iterated ESKF on top: its extra kernels do compile (iterated is an int there), silently
    iekf = res["iekf"]
    extra = {n for m, n, a in iekf["compiled"]}
    assert {"iekf_fuse", "fuse_one", "eskf_imu"} <= extra, sorted(extra)
    assert iekf["stderr"] == ""


def test_warm_cache_compiles_nothing_and_prints_nothing(cache_dir):
    if not any(cache_dir.iterdir()):
        _warm(cache_dir, [["eskf", True]])          # this test alone: fill the cache first
    res = _warm(cache_dir, [["eskf", False]])
    assert res["eskf"]["compiled"] == []
    assert res["eskf"]["stderr"] == ""
