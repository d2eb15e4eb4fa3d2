"""Output files written atomically: under a temporary name in the same folder, renamed into place when complete.

A reader (a user, a script, a second run) sees either no file or a complete one, never a half-written
one: not when a run is interrupted, not when it crashes or is killed while writing. The temporary name
is ``.<name>.<pid>.<n>.tmp`` next to the final file (same file system, so ``os.replace`` is atomic);
``commit`` flushes, fsyncs, closes and renames; ``discard`` (or an exception inside ``atomic_write``)
removes it. ``stale_temp_files`` finds the leftovers of a process that was killed outright (SIGKILL),
for the out-dir cleaning (tools/outputs.py).

It lives in the bottom layer (links) because every layer writes output files, down to the tlog writer
here (links/mavlink_out.py); firmware_sim, hil, replay and tools import it from here.
"""

from __future__ import annotations

import itertools
import os
import weakref
from contextlib import contextmanager
from pathlib import Path

TMP_SUFFIX = ".tmp"
_counter = itertools.count()


def temp_name(path: Path) -> Path:
    """A fresh temporary name for ``path``, in its folder: ``.<name>.<pid>.<n>.tmp``."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{next(_counter)}{TMP_SUFFIX}")


def stale_temp_files(folder: Path, name: str) -> list[Path]:
    """Temporary files of ``name`` left in ``folder`` (by a process killed while writing it)."""
    return sorted(p for p in Path(folder).glob(f".{name}.*{TMP_SUFFIX}") if p.is_file())


class AtomicFile:
    """One output file, open under a temporary name until :meth:`commit` renames it to ``path``.

    ``file`` is the open file object (``mode`` ``"w"`` / ``"wb"``; text is UTF-8). For a file written
    over a whole run (the tlog) keep the object and commit at close; for one written at once use
    :func:`atomic_write`.
    """

    def __init__(self, path, mode: str = "wb"):
        if mode not in ("w", "wb"):
            raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
        self.path = Path(path)
        self.tmp_path = temp_name(self.path)
        # "x": never reuse a name; the permissions are the umask's, as for a plain open()
        self.file = open(self.tmp_path, "x" if mode == "w" else "xb",
                         **({"encoding": "utf-8"} if mode == "w" else {}))
        self.done = False
        # never committed (an abort, an exception past the writer): the temporary file goes at exit
        self._cleanup = weakref.finalize(self, _remove_temp, self.file, self.tmp_path)

    def commit(self) -> None:
        """Flush, fsync, close and rename to ``path`` (replacing an older file). Idempotent."""
        if self.done:
            return
        self.done = True
        self._cleanup.detach()
        f = self.file
        try:
            f.flush()
            os.fsync(f.fileno())
        finally:
            f.close()
        os.replace(self.tmp_path, self.path)
        _fsync_dir(self.path.parent)

    def discard(self) -> None:
        """Close and remove the temporary file; ``path`` is left as it was. Idempotent."""
        if self.done:
            return
        self.done = True
        self._cleanup.detach()
        _remove_temp(self.file, self.tmp_path)


@contextmanager
def atomic_write(path, mode: str = "w"):
    """``with atomic_write(path, "w") as f: f.write(...)``: ``path`` appears, complete, when the block ends;
    an exception (or a KeyboardInterrupt) inside the block leaves ``path`` untouched and no temporary file."""
    af = AtomicFile(path, mode)
    try:
        yield af.file
    except BaseException:
        af.discard()
        raise
    af.commit()


def write_text(path, text: str) -> None:
    """``Path.write_text``, atomically (UTF-8)."""
    with atomic_write(path, "w") as f:
        f.write(text)


def write_bytes(path, data: bytes) -> None:
    """``Path.write_bytes``, atomically."""
    with atomic_write(path, "wb") as f:
        f.write(data)


def _remove_temp(file, tmp_path: Path) -> None:
    try:
        file.close()
    finally:
        tmp_path.unlink(missing_ok=True)


def _fsync_dir(folder: Path) -> None:
    """Make the rename itself durable (best effort: not every file system lets a folder be fsynced)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
