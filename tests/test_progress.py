"""Progress bars (issue 16): shown on a terminal with simulated time, ETA and RTF; silent with --quiet and when
stdout is not a terminal; the summary unchanged. Plus the formatting of tools/progress.py."""

from __future__ import annotations

import io
import os
import re

import pytest

from tests.conftest import ROOT, kfsitl
from tests.pty_cli import cli_on_a_terminal
from tools.progress import (
    ProgressBar,
    bar_enabled,
    eta_s,
    format_done,
    format_eta,
    format_rtf,
    realtime_factor,
    status_text,
)

RUN = ("run", "--duration", "12", "--mavlink-out", "none", "--zenoh", "none", "--seed", "3")
# the lines of the summary that depend on the host's speed: their numbers are masked before comparing
TIMED = ("  real-time factor", "  estimator step")


def on_a_terminal(args: list[str], timeout: float = 300) -> tuple[int, bytes]:
    """Run the CLI with stdout and stderr on one pseudo-terminal (as in a user's shell): (exit code, bytes)."""
    env = dict(os.environ, MPLBACKEND="Agg", COLUMNS="140", LINES="40", TERM="xterm-256color")
    env.pop("NO_COLOR", None)
    return cli_on_a_terminal(args, env, timeout)


def screen_lines(text: str) -> list[str]:
    """What a terminal would show of each line: escape sequences dropped, a line's last carriage return wins."""
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text.replace("\r\n", "\n"))
    return [s.rsplit("\r", 1)[-1] for s in text.split("\n")]


def summary_of(text: str) -> list[str]:
    """The summary lines (from "  simulated"), the host-timed lines' numbers masked."""
    lines = screen_lines(text)
    start = next(i for i, s in enumerate(lines) if s.startswith("  simulated "))
    return [re.sub(r"[0-9.]+", "#", s) if s.startswith(TIMED) else s for s in lines[start:]]


# ---- formatting (pure) ----

def test_rtf_and_eta_figures():
    assert realtime_factor(20.0, 4.0) == 5.0
    assert realtime_factor(0.0, 4.0) is None and realtime_factor(3.0, 0.0) is None
    assert eta_s(left=15.0, done=5.0, wall_s=2.0) == pytest.approx(6.0)    # 2.5 units/s
    assert eta_s(left=-1.0, done=5.0, wall_s=2.0) == 0.0
    assert eta_s(left=10.0, done=0.0, wall_s=2.0) is None


def test_formatting():
    assert format_eta(None) == "ETA --:--"
    assert format_eta(5.4) == "ETA 0:05"
    assert format_eta(125.0) == "ETA 2:05"
    assert format_eta(3725.0) == "ETA 1:02:05"
    assert format_rtf(None) == "RTF --"
    assert format_rtf(4.254) == "RTF 4.25×"
    assert format_rtf(42.54) == "RTF 42.5×"
    assert format_rtf(425.4) == "RTF 425×"
    assert format_rtf(12345.6) == "RTF 12346×"
    assert format_done(12.04, 20.0, "s") == "12.0/20.0 s"
    assert format_done(3, 10, "runs") == "3/10 runs"
    # 8 of 20 s done in 2 s of wall time since the first report (at 0 s): 4× real time, 12 s left = 3 s
    assert status_text(8.0, 20.0, "s", 2.0, 8.0, 8.0) == "8.0/20.0 s  ETA 0:03  RTF 4×"
    assert status_text(2, 5, "runs", 10.0, 2, 40.0, note="2 done, 0 failed") == \
        "2/5 runs  2 done, 0 failed  ETA 0:15  RTF 4×"
    assert status_text(3, 10, "cases", 6.0, 3, None) == "3/10 cases  ETA 0:14"     # nothing simulated: no RTF


def test_bar_enabled_decision(monkeypatch):
    class Tty(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setenv("TERM", "xterm")
    assert bar_enabled(False, Tty()) is True
    assert bar_enabled(True, Tty()) is False                 # --quiet
    assert bar_enabled(False, io.StringIO()) is False        # piped / redirected
    monkeypatch.setenv("TERM", "dumb")
    assert bar_enabled(False, Tty()) is False


def test_disabled_bar_is_inert(capsys):
    with ProgressBar("x", 10.0, enabled=False) as bar:
        bar.on_block(0.0, 10.0)
        bar.on_block(5.0, 10.0)
    assert capsys.readouterr() == ("", "")


# ---- the run command ----

@pytest.fixture(scope="module")
def piped(tmp_path_factory):
    """A run with stdout and stderr piped: (its out dir, the completed process)."""
    out = tmp_path_factory.mktemp("piped") / "a"
    r = kfsitl(*RUN, "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out, r


@pytest.mark.timeout(600)
def test_piped_run_has_no_control_codes_and_the_quiet_summary(tmp_path, piped):
    """stdout and stderr piped: no escape sequence, no carriage return; --quiet prints the same summary only."""
    a, r = piped
    both = r.stdout + r.stderr
    assert "\x1b" not in both and "\r" not in both
    q = kfsitl(*RUN, "--out", str(tmp_path / "b"), "--quiet")
    assert q.returncode == 0, q.stderr
    assert q.stderr == ""
    assert q.stdout.startswith("  simulated 12.0 s\n")      # only the summary: no start line
    assert "\x1b" not in q.stdout and "\r" not in q.stdout
    assert summary_of(r.stdout) == summary_of(q.stdout.replace(str(tmp_path / "b"), str(a)))


@pytest.mark.timeout(600)
def test_run_on_a_terminal_shows_simulated_time_eta_and_rtf(tmp_path, piped):
    a, r = piped
    rc, raw = on_a_terminal([*RUN, "--out", str(tmp_path / "t")])
    text = raw.decode(errors="replace")
    assert rc == 0, text
    assert "simulating" in text and "━" in text
    assert re.search(r"\d+\.\d/12\.0 s", text), text           # simulated time / total
    assert re.search(r"ETA \d+:\d\d", text), text
    assert re.search(r"RTF [0-9.]+×", text), text
    # the bar is transient: the summary after it is the piped run's
    assert summary_of(text) == summary_of(r.stdout.replace(str(a), str(tmp_path / "t")))
    # and the per-block hook changed no output
    for name in ("estimate.csv", "truth.csv", "telemetry.tlog"):
        assert (tmp_path / "t" / name).read_bytes() == (a / name).read_bytes(), name


@pytest.mark.timeout(600)
def test_quiet_run_on_a_terminal_prints_only_the_summary(tmp_path):
    rc, raw = on_a_terminal([*RUN, "--out", str(tmp_path / "q"), "--quiet"])
    text = raw.decode(errors="replace")
    assert rc == 0, text
    assert "\x1b" not in text and "simulating" not in text and "ETA" not in text
    assert text.replace("\r\n", "\n").startswith("  simulated 12.0 s\n"), text


# ---- replay ----

TAKEOFF = ROOT.parent / "shared" / "data" / "ulog" / "sitl_pyulog_px4_events_takeoff.ulg"
needs_log = pytest.mark.skipif(not TAKEOFF.is_file(), reason=f"shared log absent: {TAKEOFF} (../shared/data/ulog/)")


@needs_log
@pytest.mark.timeout(600)
def test_replay_bar_on_a_terminal_and_none_when_piped(tmp_path):
    args = ["replay", str(TAKEOFF), "--to", "12"]
    rc, raw = on_a_terminal([*args, "--out", str(tmp_path / "t")])
    text = raw.decode(errors="replace")
    assert rc == 0, text
    assert "replaying eskf" in text and re.search(r"\d+\.\d/1\d\.\d s", text), text
    assert re.search(r"ETA \d+:\d\d", text) and re.search(r"RTF [0-9.]+×", text), text
    shown = [s for s in screen_lines(text) if s.strip()]
    assert shown[-1].startswith("  done in "), shown          # the bar left nothing behind
    r = kfsitl(*args, "--out", str(tmp_path / "p"))
    assert r.returncode == 0, r.stderr
    assert "\x1b" not in r.stdout + r.stderr and "\r" not in r.stdout + r.stderr

    def summary(lines):        # the per-filter line and its notes; the speed (host-timed) masked
        return [re.sub(r"[0-9]+× log time", "#× log time", s) for s in lines if s.startswith("  ")
                and not s.startswith("  done in ")]
    assert summary(shown) == summary(s.replace(str(tmp_path / "p"), str(tmp_path / "t"))
                                     for s in r.stdout.splitlines())


# ---- allan (the simulated profile: a bar per simulated chunk) ----

@pytest.mark.timeout(300)
def test_allan_bar_on_a_terminal_silent_when_quiet_or_piped():
    rc, raw = on_a_terminal(["allan", "--hours", "0.1"])
    text = raw.decode(errors="replace")
    assert rc == 0, text
    assert "simulating the IMU" in text and "/360.0 s" in text and re.search(r"RTF [0-9.]+×", text), text
    assert "Allan deviation, profile default" in text
    rc, raw = on_a_terminal(["allan", "--hours", "0.05", "--quiet"])
    text = raw.decode(errors="replace")
    assert rc == 0 and "\x1b" not in text and "simulating" not in text, text
    assert text.startswith("Allan deviation, profile default"), text
    r = kfsitl("allan", "--hours", "0.05", timeout=300)
    assert r.returncode == 0 and "\x1b" not in r.stdout + r.stderr and "\r" not in r.stdout + r.stderr
    assert r.stdout == text.replace("\r\n", "\n")           # the report is the same with or without the bar


# ---- bench (a bar per measured repetition) ----

@pytest.mark.timeout(300)
def test_bench_sim_bar_per_repetition_and_none_when_piped():
    rc, raw = on_a_terminal(["bench", "sim", "--quick"])
    text = raw.decode(errors="replace")
    assert rc == 0, text
    assert "bench sim" in text and "3/3 repetitions" in text and re.search(r"RTF [0-9.]+×", text), text
    assert "plant + sensors (c172x):" in text
    r = kfsitl("bench", "sim", "--quick", timeout=300)
    assert r.returncode == 0 and "\x1b" not in r.stdout + r.stderr and "\r" not in r.stdout + r.stderr
    assert "repetitions" not in r.stdout and "plant + sensors (c172x):" in r.stdout
    rc, raw = on_a_terminal(["bench", "kernels", "--quick"])
    text = raw.decode(errors="replace")
    assert rc == 0 and "bench kernels" in text and "10/10 cases" in text and "RTF" not in text, text
    assert "eskf22_gnss_pos_update" in text
