"""The user edge (issue 17): every bad input gives one line ``kfsitl: error: ...`` naming the problem, exit 2.

One table of rows: CLI flags (argparse's own errors included), scenario TOML (unknown key, wrong type,
bad value, not text), budget files, params files (run and replay), campaign specs, logs (empty,
truncated, not a ULog, a directory), sensor streams, MAVLink signing key files, a ``--zenoh-listen``
endpoint already taken (a loopback TCP port this test holds), a ``--px4-sim`` port that refuses or a
host that does not resolve, and an unresolvable ``--mavlink-out`` host for replay.

Each row: exit code 2; stderr is exactly one line, starting ``kfsitl: error:`` and holding the row's
keyword; no traceback; no file left half-written (no temporary file in the out dir, and for the rows
checked before the run no out dir at all). The rows of tests/test_cli_contract.py (unknown scenario /
filter, --duration, --seed, --out, --json) are not repeated here.
"""

from __future__ import annotations

import socket

import pytest

from tests.conftest import ROOT, SHARED_DATA, kfsitl

CRUISE = (ROOT / "hil" / "scenarios" / "cruise.toml").read_text()
ULOG = SHARED_DATA / "ulog" / "sitl_pyulog_tagged_with_groundtruth.ulg"


def _files() -> dict[str, bytes]:
    """The bad input files, by name (written into the test's tmp_path)."""
    import re

    def sc(pattern, repl):
        text, n = re.subn(pattern, repl, CRUISE, flags=re.M)
        assert n == 1
        return text.encode()

    return {
        "unknown_key.toml": CRUISE.encode() + b"\nbogus_key = 1\n",
        "wrong_type.toml": sc(r"^duration_s = .*$", 'duration_s = "long"'),
        "bad_value.toml": sc(r"^duration_s = .*$", "duration_s = -5"),
        "binary.toml": b"\xff\xfe\x00 not text",
        "bad_profile.toml": sc(r'^sensor_profile = .*$', 'sensor_profile = "bad_profile_part.toml"'),
        "bad_profile_part.toml": b"\xff\xfe\x00",
        "budget_type.toml": b'[tasks]\nestimator = "fast"\n',
        "budget_section.toml": b"[nosuch]\nx = 1\n",
        "budget_task.toml": b"[tasks]\nno_such_task = 100\n",
        "budget_syntax.toml": b"x = = 1\n",
        "params_unknown.txt": b"EKF_NOSUCH 1\n",
        "params_type.txt": b"EKF_GYR_NOISE abc\n",
        "params_line.txt": b"three words here\n",
        "params_binary.txt": b"\xff\xfe\x00",
        "campaign_key.toml": b'scenarios = ["cruise"]\nfilters = ["eskf"]\nseeds = "1-2"\nbogus = 1\n',
        "campaign_filter.toml": b'scenarios = ["cruise"]\nfilters = ["kalman9000"]\nseeds = "1-2"\n',
        "campaign_seeds.toml": b'scenarios = ["cruise"]\nfilters = ["eskf"]\nseeds = "2-1"\n',
        "campaign_binary.toml": b"\xff\xfe\x00",
        "empty.ulg": b"",
        "truncated.ulg": ULOG.read_bytes()[:3000] if ULOG.is_file() else b"ULog\x01\x12\x35\x01",
        "not_a_ulog.ulg": b"hello, this is not a ULog file at all\n" * 10,
        "not_a_stream.npz": b"PK\x03\x04 not a zip",
        "key_empty.key": b"",
        "key_binary.key": b"\xff\xfe\x00\x01",
    }


OUT = ("--out", "{tmp}/out")
RUN = ("run", "--mavlink-out", "none", "--zenoh", "none", "--duration", "2", *OUT)
# (id, arguments, keyword the one error line must hold, checked before the out dir is made)
ROWS = [
    # CLI flags: argparse's errors are the same one line
    ("flag-unknown", ["run", "--no-such-flag"], "--no-such-flag", True),
    ("flag-duration-nan", ["run", "--duration", "nan"], "--duration", True),
    ("flag-replay-from", ["replay", "x.ulg", "--from", "-1"], "--from", True),
    ("flag-replay-window", ["replay", str(ULOG), "--from", "5", "--to", "3"], "--to", True),
    ("flag-workers", ["campaign", "--scenarios", "cruise", "--seeds", "1", "--workers", "0"], "--workers", True),
    ("flag-target-scale", ["profile", "--target-scale", "0"], "--target-scale", True),
    ("flag-hours", ["allan", "--hours", "-1"], "--hours", True),
    ("flag-no-command", [], "required", True),
    ("flag-zenoh-vehicle", [*RUN, "--zenoh-vehicle", "a/b*"], "zenoh vehicle", True),
    ("flag-zenoh-none-listen", ["run", "--zenoh", "none", "--zenoh-listen", "tcp/127.0.0.1:7447"], "--zenoh none",
     True),
    ("flag-zenoh-listen-syntax", ["run", "--zenoh-listen", "tcp/127.0.0.1:99999", *OUT], "--zenoh-listen", True),
    ("flag-mavlink-out-port", ["run", "--mavlink-out", "udpout:127.0.0.1:99999", *OUT], "--mavlink-out", True),
    ("flag-px4-sim-syntax", [*RUN, "--links", "hil_tcp", "--px4-sim", "nohost"], "HOST:PORT", False),
    # scenario files
    ("scenario-unknown-key", [*RUN, "--scenario", "{tmp}/unknown_key.toml"], "bogus_key", True),
    ("scenario-wrong-type", [*RUN, "--scenario", "{tmp}/wrong_type.toml"], "'duration_s' must be a number", True),
    ("scenario-bad-value", [*RUN, "--scenario", "{tmp}/bad_value.toml"], "out of range", True),
    ("scenario-not-text", [*RUN, "--scenario", "{tmp}/binary.toml"], "not a UTF-8 text file", True),
    ("scenario-profile-not-text", [*RUN, "--scenario", "{tmp}/bad_profile.toml"], "bad_profile_part.toml", True),
    # budget files
    ("budget-wrong-type", ["profile", "--budget", "{tmp}/budget_type.toml", *OUT], "estimator", True),
    ("budget-unknown-section", ["profile", "--budget", "{tmp}/budget_section.toml", *OUT], "[nosuch]", True),
    ("budget-unknown-task", ["profile", "--budget", "{tmp}/budget_task.toml", *OUT], "no_such_task", True),
    ("budget-bad-toml", ["profile", "--budget", "{tmp}/budget_syntax.toml", *OUT], "not valid TOML", True),
    ("budget-missing", ["profile", "--budget", "{tmp}/nope.toml", *OUT], "nope.toml", True),
    # params files
    ("params-unknown-name", [*RUN, "--params", "{tmp}/params_unknown.txt"], "EKF_NOSUCH", True),
    ("params-not-a-number", [*RUN, "--params", "{tmp}/params_type.txt"], "not a number", True),
    ("params-bad-line", [*RUN, "--params", "{tmp}/params_line.txt"], "line 1", True),
    ("params-not-text", [*RUN, "--params", "{tmp}/params_binary.txt"], "not a UTF-8 text file", True),
    ("params-directory", [*RUN, "--params", "{tmp}"], "--params", True),
    ("replay-params-bad-line", ["replay", str(ULOG), "--params", "{tmp}/params_line.txt", *OUT], "line 1", True),
    # campaign specs
    ("campaign-unknown-key", ["campaign", "{tmp}/campaign_key.toml", *OUT], "bogus", True),
    ("campaign-unknown-filter", ["campaign", "{tmp}/campaign_filter.toml", *OUT], "kalman9000", True),
    ("campaign-bad-seeds", ["campaign", "{tmp}/campaign_seeds.toml", *OUT], "seed range", True),
    ("campaign-not-text", ["campaign", "{tmp}/campaign_binary.toml", *OUT], "not valid TOML", True),
    ("campaign-directory", ["campaign", "{tmp}", *OUT], "is a directory", True),
    # logs and recorded sensor streams
    ("log-empty", ["replay", "{tmp}/empty.ulg", *OUT], "empty file", True),
    ("log-truncated", ["replay", "{tmp}/truncated.ulg", *OUT], "truncated", True),
    ("log-not-a-ulog", ["replay", "{tmp}/not_a_ulog.ulg", *OUT], "not a ULog", True),
    ("log-directory", ["replay", "{tmp}", *OUT], "is a directory", True),
    ("log-missing", ["replay", "{tmp}/nope.ulg", *OUT], "no such file", True),
    ("stream-not-npz", ["run", "--sensors", "{tmp}/not_a_stream.npz", "--mavlink-out", "none", "--zenoh", "none",
                        *OUT], "not a readable .npz", True),
    # MAVLink 2 signing key files (--mavlink-key)
    ("key-empty", [*RUN, "--mavlink-key", "{tmp}/key_empty.key"], "empty", True),
    ("key-not-text", [*RUN, "--mavlink-key", "{tmp}/key_binary.key"], "not a UTF-8 text file", True),
    ("key-missing", [*RUN, "--mavlink-key", "{tmp}/nope.key"], "nope.key", True),
    # endpoints: a port already taken, a port that refuses, a host that does not resolve
    ("zenoh-listen-taken", ["run", "--mavlink-out", "none", "--duration", "2", "--zenoh-listen",
                            "tcp/127.0.0.1:{taken}", *OUT], "127.0.0.1:{taken}: Address already in use", False),
    ("px4-sim-refused", [*RUN, "--links", "hil_tcp", "--px4-sim", "127.0.0.1:{refused}"],
     "cannot connect to the simulator at tcp 127.0.0.1:{refused}", False),
    ("px4-sim-unresolvable", [*RUN, "--links", "hil_tcp", "--px4-sim", "no-such-host.invalid:4560"],
     "cannot resolve host 'no-such-host.invalid'", False),
    ("replay-mavlink-out-unresolvable", ["replay", str(ULOG), "--mavlink-out", "udpout:no-such-host.invalid:14550",
                                         *OUT], "cannot resolve host 'no-such-host.invalid'", True),
]


@pytest.fixture
def ports():
    """{taken}: a loopback TCP port this test listens on; {refused}: one nobody listens on."""
    taken = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    probe.bind(("127.0.0.1", 0))
    refused = probe.getsockname()[1]
    probe.close()
    try:
        yield {"{taken}": str(taken.getsockname()[1]), "{refused}": str(refused)}
    finally:
        taken.close()


@pytest.mark.parametrize("args, keyword, before_out", [r[1:] for r in ROWS], ids=[r[0] for r in ROWS])
def test_bad_input_is_one_line_naming_the_problem_and_exit_2(args, keyword, before_out, tmp_path, ports):
    if any(str(ULOG) in a for a in args) and not ULOG.is_file():
        pytest.skip(f"the shared PX4 log {ULOG} is not on this machine")
    for name, data in _files().items():
        (tmp_path / name).write_bytes(data)
    subst = {"{tmp}": str(tmp_path), **ports}

    def fill(s: str) -> str:
        for k, v in subst.items():
            s = s.replace(k, v)
        return s

    r = kfsitl(*[fill(a) for a in args], timeout=240)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("kfsitl: error: "), r.stderr
    assert fill(keyword) in lines[0], lines[0]
    out = tmp_path / "out"
    if before_out:
        assert not out.exists(), "the input was checked after the out dir was made"
    elif out.exists():                       # failed inside the run: nothing half-written is left
        assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []
