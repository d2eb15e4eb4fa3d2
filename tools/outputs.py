"""Where kfsitl writes: the out dir (prepared and cleaned before a run) and single output files.

Checked before any work starts, so that a bad path fails at once, not after a long run or benchmark.
Every output file is written atomically (``atomic_write``, links/atomic_file.py: a temporary name in
the same folder, renamed when complete), so an interrupted or killed run leaves no half-written file.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from links.atomic_file import AtomicFile, atomic_write, stale_temp_files, write_bytes, write_text

__all__ = ["AtomicFile", "OutputPathError", "atomic_write", "check_out_file", "clean_out_dir", "kfsitl_files",
           "prepare_out_dir", "write_bytes", "write_text"]


class OutputPathError(ValueError):
    """An out dir or output file that cannot be written (one line, for ``kfsitl: error:``)."""


def kfsitl_files() -> tuple[str, ...]:
    """Every file name kfsitl writes into an out dir (run and profile), from the writers' own lists."""
    from tools.html_report import REPORT_FILE
    from tools.profile import PROFILE_FILES
    from tools.report import RUN_FILES
    from tools.report_data import DATA_FILES

    return RUN_FILES + DATA_FILES + (REPORT_FILE,) + PROFILE_FILES


def clean_out_dir(out_dir: Path, names) -> list[str]:
    """Remove the files ``names`` from ``out_dir`` (an earlier run's outputs); return those removed.

    Only these names (and their temporary files, left by a run killed while writing them), only
    regular files or links: anything else in the folder is the user's. A folder in the way of one
    of them raises IsADirectoryError (the run could not write that file).
    """
    removed = []
    for name in names:
        for tmp in stale_temp_files(out_dir, name):
            tmp.unlink()
            removed.append(tmp.name)
        f = Path(out_dir) / name
        if f.is_file() or f.is_symlink():
            f.unlink()
            removed.append(name)
        elif f.exists():
            raise IsADirectoryError(errno.EISDIR, f"{name} is in the way (not a file)", str(f))
    return removed


def prepare_out_dir(path: Path) -> Path:
    """Create the out dir, check that it is writable and remove an earlier run's outputs from it.

    Only kfsitl's own file names are removed (kfsitl_files); a used folder is never refused.
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".kfsitl-write-test"
        probe.write_text("")
        probe.unlink()
        clean_out_dir(path, kfsitl_files())
    except OSError as e:
        raise OutputPathError(f"cannot write to output directory {str(path)!r}: {e.strerror or e}") from None
    return path


def check_out_file(path: str | None, flag: str) -> None:
    """An output file (``--json FILE``) must be writable: its folder exists and takes a new file."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise OutputPathError(f"cannot write {flag} {path!r}: it is a directory")
    if not p.parent.is_dir():
        raise OutputPathError(f"cannot write {flag} {path!r}: no such directory {str(p.parent)!r}")
    if not os.access(p.parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise OutputPathError(f"cannot write {flag} {path!r}: permission denied")
