"""What every ``kfsitl`` subcommand shares: exit codes, the usage error, argument types, the out checks.

Bad user input ends with exit code ``EXIT_USAGE`` (2) and one ``kfsitl: error: ...`` line on
stderr, never a traceback: a subcommand raises :class:`UsageError` and :func:`guarded` prints it.
This module sits below tools/cli.py and the subcommand modules (tools/run_cli.py, ...), so a
subcommand that runs another (``bench sitl`` runs ``run``) needs nothing from tools/cli.py.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130          # 128 + SIGINT (tools/interrupt.py)
EXIT_TERMINATED = 143           # 128 + SIGTERM


class UsageError(Exception):
    pass


def positive_float(s: str) -> float:
    """An argparse type: seconds in (0, 1e6)."""
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {s!r}") from None
    if not (v > 0 and v < 1e6):
        raise argparse.ArgumentTypeError(f"must be > 0 and < 1e6 s, got {s!r}")
    return v


def seed_arg(s: str) -> int:
    """An argparse type: a seed in [0, 2^63)."""
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {s!r}") from None
    if v < 0 or v >= 2**63:
        raise argparse.ArgumentTypeError(f"must be in [0, 2^63), got {s!r}")
    return v


class Parser(argparse.ArgumentParser):
    """argparse whose errors are the CLI's one line, ``kfsitl: error: ...``, pointing at the help (no usage block)."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"kfsitl: error: {message} (see {self.prog} --help)\n")


def prepare_out(path: Path) -> Path:
    """tools.outputs.prepare_out_dir, its errors as UsageError (exit 2)."""
    from tools.outputs import OutputPathError, prepare_out_dir

    try:
        return prepare_out_dir(path)
    except OutputPathError as e:
        raise UsageError(str(e)) from None


def check_out_file(path: str | None, flag: str) -> None:
    """tools.outputs.check_out_file, its errors as UsageError (exit 2)."""
    from tools.outputs import OutputPathError
    from tools.outputs import check_out_file as _check

    try:
        _check(path, flag)
    except OutputPathError as e:
        raise UsageError(str(e)) from None


def guarded(command, *args) -> int:
    """``command(*args)``'s exit code; a UsageError → one error line and 2, Ctrl-C → 130, an aborting
    SIGTERM (tools/interrupt.SignalAbort) → 143."""
    from tools.interrupt import SignalAbort

    try:
        return command(*args)
    except UsageError as e:
        print(f"kfsitl: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except SignalAbort as e:
        print(f"kfsitl: interrupted ({e})", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("kfsitl: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
