"""Run the kfsitl CLI on a pseudo-terminal, as in a user's shell, and read what it printed there.

Shared by the progress-bar tests (tests/test_progress.py) and the campaign bar test
(tests/test_campaign_dask.py). The loop is bounded by ``timeout``; the child runs in its own session
and is killed by its process group if it outlives it.
"""

from __future__ import annotations

import os
import pty
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cli_on_a_terminal(args: list[str], env: dict, timeout: float, stderr_on_terminal: bool = True,
                      wait_s: float = 30) -> tuple[int, bytes]:
    """(exit code, the bytes written to the terminal); stderr goes there too unless ``stderr_on_terminal``
    is False (then it is piped and dropped)."""
    master, slave = pty.openpty()
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", *args], cwd=ROOT, stdin=subprocess.DEVNULL,
                         stdout=slave, stderr=slave if stderr_on_terminal else subprocess.DEVNULL, env=env,
                         start_new_session=True)
    os.close(slave)
    chunks, deadline = [], time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            r, _, _ = select.select([master], [], [], 0.5)
            if r:
                try:
                    data = os.read(master, 65536)
                except OSError:             # the child closed the terminal
                    break
                if not data:
                    break
                chunks.append(data)
            elif p.poll() is not None:
                break
        p.wait(timeout=wait_s)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        os.close(master)
    return p.returncode, b"".join(chunks)
